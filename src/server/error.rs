//! The HTTP error of the server and the `AppJson` extractor that gives JSON rejections the same
//! body: `{"error": "sentence", "details": [{"index": 3, "field": "rssi_dbm", "problem": ".."}]}`.
//!
//! Mapping of JSON problems (documented in the API section of the README):
//! - not JSON at all, truncated, bad syntax: `400`, the sentence names line and column;
//! - valid JSON of the wrong shape (wrong type such as `"rssi_dbm": "NaN"`, missing field): `422`
//!   with the item index and field taken from the serde path;
//! - a number that overflows f64 (`1e999`, the JSON spelling of ∞): `422` on its field, like any
//!   other non-finite value;
//! - body over the limit: `413`.
//!
//! 5xx errors are logged with `tracing`; their body never carries internal text.

use axum::body::Bytes;
use axum::extract::{FromRequest, Request};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use serde::de::DeserializeOwned;
use thiserror::Error;

use crate::storage::StorageError;

/// Most problems listed in one error body.
pub const MAX_DETAILS: usize = 100;

/// One problem of a batch: which item (`index`), which field, and what is wrong.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Problem {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub index: Option<usize>,
    pub field: String,
    pub problem: String,
    /// Metric label of the rejection ("invalid_value", "unknown_node", "time", ...).
    #[serde(skip)]
    pub reason: &'static str,
}

/// Errors of the HTTP layer; each maps to one status.
#[derive(Debug, Error)]
pub enum ApiError {
    #[error("{0}")]
    Malformed(String),
    #[error("{message}")]
    Invalid { message: String, details: Vec<Problem> },
    #[error("request body larger than the server's limit (--max-body-bytes)")]
    TooLarge,
    #[error("{0}")]
    NotFound(String),
    #[error("the server is shutting down")]
    Unavailable,
    #[error("internal error: {0}")]
    Internal(String),
}

impl From<StorageError> for ApiError {
    fn from(e: StorageError) -> Self {
        match e {
            StorageError::WriterGone => ApiError::Unavailable,
            e => ApiError::Internal(e.to_string()),
        }
    }
}

#[derive(Serialize)]
pub struct ErrorBody<'a> {
    pub error: String,
    pub details: &'a [Problem],
}

impl ApiError {
    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::Malformed(_) => StatusCode::BAD_REQUEST,
            ApiError::Invalid { .. } => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::TooLarge => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::NotFound(_) => StatusCode::NOT_FOUND,
            ApiError::Unavailable => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    /// A 422 for one problem.
    pub fn invalid(index: Option<usize>, field: &str, problem: impl Into<String>, reason: &'static str) -> Self {
        let p = Problem { index, field: field.into(), problem: problem.into(), reason };
        ApiError::Invalid { message: sentence(std::slice::from_ref(&p)), details: vec![p] }
    }

    /// The metric label of this rejection.
    pub fn reason(&self) -> &'static str {
        match self {
            ApiError::Malformed(_) => "malformed_json",
            ApiError::Invalid { details, .. } => details.first().map_or("invalid_value", |p| p.reason),
            ApiError::TooLarge => "too_large",
            ApiError::NotFound(_) => "not_found",
            ApiError::Unavailable => "unavailable",
            ApiError::Internal(_) => "internal",
        }
    }

    /// The JSON body (also used inside WebSocket error acks).
    pub fn body(&self) -> serde_json::Value {
        if let ApiError::Internal(e) = self {
            tracing::error!(error = %e, "internal error");
        }
        let (error, details): (String, &[Problem]) = match self {
            ApiError::Invalid { message, details } => (message.clone(), details),
            ApiError::Internal(_) => ("internal server error; see the server log".into(), &[]),
            e => (e.to_string(), &[]),
        };
        serde_json::to_value(ErrorBody { error, details }).unwrap_or_default()
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        (self.status(), axum::Json(self.body())).into_response()
    }
}

/// "item 3: rssi_dbm must be ..." for the first problem, with a count of the others.
pub fn sentence(details: &[Problem]) -> String {
    let Some(p) = details.first() else { return "invalid request".into() };
    let at = match p.index {
        Some(i) => format!("item {i}, field {}", p.field),
        None => format!("field {}", p.field),
    };
    match details.len() {
        1 => format!("invalid batch: {at}: {}", p.problem),
        n => format!("invalid batch: {at}: {} (and {} more problems)", p.problem, n - 1),
    }
}

/// Parse `bytes` as `T`, mapping failures as the module documentation says.
///
/// The fast path is plain `serde_json::from_slice` (no path tracking: it costs about a fifth of
/// the parse on report batches); only a body that fails is parsed again with
/// `serde_path_to_error` to name the item and field, so the error is the same either way.
pub fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, ApiError> {
    if let Ok(v) = serde_json::from_slice::<T>(bytes) {
        return Ok(v);
    }
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let parsed: Result<T, _> = serde_path_to_error::deserialize(&mut de);
    let value = match parsed {
        Ok(v) => v,
        Err(e) => return Err(json_error(e)),
    };
    de.end().map_err(|e| ApiError::Malformed(format!("malformed JSON: {e}")))?;
    Ok(value)
}

fn json_error(e: serde_path_to_error::Error<serde_json::Error>) -> ApiError {
    use serde_json::error::Category;
    let path = e.path().clone();
    let inner = e.into_inner();
    let msg = inner.to_string();
    let overflow = msg.starts_with("number out of range");
    match inner.classify() {
        Category::Data => {}
        Category::Syntax if overflow => {}
        Category::Syntax | Category::Eof | Category::Io => {
            return ApiError::Malformed(format!("malformed JSON: {msg}"));
        }
    }
    let mut index = None;
    let mut field = None;
    for seg in path.iter() {
        match seg {
            serde_path_to_error::Segment::Seq { index: i } => {
                index = Some(*i);
                field = None;
            }
            serde_path_to_error::Segment::Map { key } => field = Some(key.clone()),
            _ => {}
        }
    }
    // "missing field `x`" has the path of the object, not of the field.
    if let Some(rest) = msg.strip_prefix("missing field `")
        && let Some(name) = rest.split('`').next()
    {
        field = Some(name.to_owned());
    }
    let problem = if overflow { format!("must be a finite number ({msg})") } else { msg };
    let field = field.unwrap_or_else(|| path.to_string());
    ApiError::invalid(index, &field, problem, "wrong_type")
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
                return Err(if status == StatusCode::PAYLOAD_TOO_LARGE {
                    ApiError::TooLarge
                } else {
                    ApiError::Malformed(format!("could not read the request body: {}", rejection.body_text()))
                });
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
