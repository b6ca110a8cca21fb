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

pub(crate) use crate::ingest::rejection::Rejection;
use crate::storage::StorageError;

/// Errors of the HTTP layer; each maps to one status.
#[derive(Debug, Error)]
pub(crate) enum ApiError {
    #[error(transparent)]
    Rejected(#[from] Rejection),
    #[error("{0}")]
    NotFound(String),
    /// A query string that does not parse (`400`, with the parameter named).
    #[error("invalid query string: parameter {field}: {problem}")]
    BadQuery { field: String, problem: String },
    /// A request to a WebSocket route that is not a WebSocket upgrade (`426`).
    #[error("this route is a WebSocket: {0} (send a WebSocket upgrade, RFC 6455)")]
    NotWebSocket(String),
}

impl From<axum::extract::ws::rejection::WebSocketUpgradeRejection> for ApiError {
    fn from(e: axum::extract::ws::rejection::WebSocketUpgradeRejection) -> Self {
        ApiError::NotWebSocket(e.body_text())
    }
}

impl From<StorageError> for ApiError {
    fn from(e: StorageError) -> Self {
        ApiError::Rejected(e.into())
    }
}

impl ApiError {
    pub(crate) fn status(&self) -> StatusCode {
        match self {
            ApiError::Rejected(r) => status_of(r),
            ApiError::NotFound(_) => StatusCode::NOT_FOUND,
            ApiError::BadQuery { .. } => StatusCode::BAD_REQUEST,
            ApiError::NotWebSocket(_) => StatusCode::UPGRADE_REQUIRED,
        }
    }

    /// A 422 for one problem.
    pub(crate) fn invalid(index: Option<usize>, field: &str, problem: impl Into<String>, reason: &'static str) -> Self {
        ApiError::Rejected(Rejection::invalid(index, field, problem, reason))
    }

    /// A 422 for a refused query parameter value ([`Rejection::invalid_param`]).
    pub(crate) fn invalid_param(field: &str, problem: impl Into<String>, reason: &'static str) -> Self {
        ApiError::Rejected(Rejection::invalid_param(field, problem, reason))
    }

    /// The JSON body.
    pub(crate) fn body(&self) -> serde_json::Value {
        match self {
            ApiError::Rejected(r) => r.body(),
            ApiError::BadQuery { field, problem } => serde_json::json!({
                "error": self.to_string(),
                "details": [{"field": field, "problem": problem, "reason": "bad_query"}],
            }),
            e => serde_json::json!({"error": e.to_string(), "details": []}),
        }
    }
}

/// The HTTP status of a rejection.
pub(crate) fn status_of(r: &Rejection) -> StatusCode {
    match r {
        Rejection::Malformed(_) => StatusCode::BAD_REQUEST,
        Rejection::Invalid { .. } => StatusCode::UNPROCESSABLE_ENTITY,
        Rejection::TooManyUavs { .. } => StatusCode::TOO_MANY_REQUESTS,
        Rejection::TooLarge => StatusCode::PAYLOAD_TOO_LARGE,
        Rejection::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
        Rejection::Unavailable
        | Rejection::Starting
        | Rejection::StorageFull
        | Rejection::StorageGone(_)
        | Rejection::DatabaseUnreachable(_)
        | Rejection::BusUnavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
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

/// Query-string extractor with the server's JSON error body (`400`, the parameter named)
/// instead of the framework's plain text.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct AppQuery<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> axum::extract::FromRequestParts<S> for AppQuery<T> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut axum::http::request::Parts, _: &S) -> Result<Self, Self::Rejection> {
        match axum::extract::Query::<T>::try_from_uri(&parts.uri) {
            Ok(axum::extract::Query(v)) => Ok(AppQuery(v)),
            Err(e) => {
                // "Failed to deserialize query string: from: invalid float literal"
                let text = e.body_text();
                let detail = text.split_once(": ").map_or(text.as_str(), |(_, d)| d);
                let (field, problem) = match detail.split_once(": ") {
                    Some((f, p)) if !f.contains(' ') => (f.to_owned(), p.to_owned()),
                    _ => ("query".to_owned(), detail.to_owned()),
                };
                Err(ApiError::BadQuery { field, problem: crate::ingest::rejection::cap_echo(&problem) })
            }
        }
    }
}

/// JSON body extractor with the server's error body. The request must say
/// `Content-Type: application/json` (`415` otherwise: a cross-site form or `text/plain` post
/// cannot), and the body must be a JSON object: every body of the API is one.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct AppJson<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> FromRequest<S> for AppJson<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        let ct = req.headers().get(axum::http::header::CONTENT_TYPE).map(|v| v.to_str().unwrap_or("(not text)"));
        let essence = ct.map(|c| c.split(';').next().unwrap_or("").trim().to_ascii_lowercase());
        if essence.as_deref() != Some("application/json") {
            let got = match ct {
                Some(c) => format!("is {}", crate::ingest::rejection::cap_echo(&format!("{c:?}"))),
                None => "is missing".to_owned(),
            };
            return Err(ApiError::Rejected(Rejection::UnsupportedMediaType(format!(
                "Content-Type {got}; this route takes application/json"
            ))));
        }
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
        Ok(AppJson(crate::ingest::rejection::parse_json_object(&bytes)?))
    }
}

impl<T: Serialize> IntoResponse for AppJson<T> {
    fn into_response(self) -> Response {
        axum::Json(self.0).into_response()
    }
}
