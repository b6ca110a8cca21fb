//! Tokens, roles, rate limits and the bind policy. (Skeleton: to be written.)
