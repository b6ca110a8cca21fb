//! Prometheus metrics. (Skeleton: to be written.)
