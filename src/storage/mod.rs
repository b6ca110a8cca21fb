//! SQLite storage through sqlx: the one narrow interface the server uses. (Skeleton: to be written.)
