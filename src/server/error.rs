//! The HTTP error of the server and the `AppJson` extractor that gives JSON rejections the same
//! body as every other transport (`crate::ingest::rejection`): the HTTP status of each
//! [`Rejection`] is decided here, at the edge.

use axum::body::Bytes;
use axum::extract::{FromRequest, Request};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use serde::de::DeserializeOwned;
use thiserror::Error;

pub use crate::ingest::rejection::{MAX_DETAILS, Problem, Rejection, parse_json, sentence};
use crate::storage::StorageError;

/// Errors of the HTTP layer; each maps to one status.
#[derive(Debug, Error)]
pub enum ApiError {
    #[error(transparent)]
    Rejected(#[from] Rejection),
    #[error("{0}")]
    NotFound(String),
}

impl From<StorageError> for ApiError {
    fn from(e: StorageError) -> Self {
        ApiError::Rejected(e.into())
    }
}

impl ApiError {
    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::Rejected(r) => status_of(r),
            ApiError::NotFound(_) => StatusCode::NOT_FOUND,
        }
    }

    /// A 422 for one problem.
    pub fn invalid(index: Option<usize>, field: &str, problem: impl Into<String>, reason: &'static str) -> Self {
        ApiError::Rejected(Rejection::invalid(index, field, problem, reason))
    }

    /// The metric label of this error.
    pub fn reason(&self) -> &'static str {
        match self {
            ApiError::Rejected(r) => r.reason(),
            ApiError::NotFound(_) => "not_found",
        }
    }

    /// The JSON body.
    pub fn body(&self) -> serde_json::Value {
        match self {
            ApiError::Rejected(r) => r.body(),
            e => serde_json::json!({"error": e.to_string(), "details": []}),
        }
    }
}

/// The HTTP status of a rejection.
pub fn status_of(r: &Rejection) -> StatusCode {
    match r {
        Rejection::Malformed(_) => StatusCode::BAD_REQUEST,
        Rejection::Invalid { .. } => StatusCode::UNPROCESSABLE_ENTITY,
        Rejection::TooLarge => StatusCode::PAYLOAD_TOO_LARGE,
        Rejection::Unavailable | Rejection::StorageFull => StatusCode::SERVICE_UNAVAILABLE,
        Rejection::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let mut r = (self.status(), axum::Json(self.body())).into_response();
        if let ApiError::Rejected(rej) = &self
            && let Some(s) = rej.retry_after_s()
        {
            r.headers_mut().insert(axum::http::header::RETRY_AFTER, s.into());
        }
        r
    }
}

/// JSON body extractor with the server's error body (any content type is accepted).
#[derive(Debug, Clone, Copy, Default)]
pub struct AppJson<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> FromRequest<S> for AppJson<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        let bytes = match Bytes::from_request(req, state).await {
            Ok(b) => b,
            Err(rejection) => {
                let status = rejection.status();
                return Err(ApiError::Rejected(if status == StatusCode::PAYLOAD_TOO_LARGE {
                    Rejection::TooLarge
                } else {
                    Rejection::Malformed(format!("could not read the request body: {}", rejection.body_text()))
                }));
            }
        };
        Ok(AppJson(parse_json(&bytes)?))
    }
}

impl<T: Serialize> IntoResponse for AppJson<T> {
    fn into_response(self) -> Response {
        axum::Json(self.0).into_response()
    }
}
