//! The embedded web map (files of `static/`). (Skeleton: to be written.)

use axum::Router;

/// `GET /` and the page's assets.
pub fn router() -> Router {
    Router::new()
}
