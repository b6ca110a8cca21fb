//! The embedded web map (files of `static/`). (Skeleton: to be written.)
