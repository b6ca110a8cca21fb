//! The OpenAPI 3 document of the API. (Skeleton: to be written.)
