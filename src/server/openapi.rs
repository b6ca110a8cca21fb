//! The OpenAPI 3 document of the API. (Skeleton: to be written.)

use axum::Router;

/// `GET /api/v1/openapi.json`.
pub fn router() -> Router {
    Router::new()
}
