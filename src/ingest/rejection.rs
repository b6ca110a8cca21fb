//! Why a submission is refused ([`Rejection`]: a reason, a sentence, and the problems of the
//! batch by item and field) and the JSON parsing every transport shares: the body
//! `{"error": "sentence", "details": [{"index": 3, "field": "rssi_dbm", "problem": ".."}]}`.
//!
//! Mapping of JSON problems:
//! - not JSON at all, truncated, bad syntax: `Malformed` (HTTP 400), the sentence names line and
//!   column;
//! - valid JSON of the wrong shape (wrong type such as `"rssi_dbm": "NaN"`, missing field):
//!   `Invalid` (422) with the item index and field taken from the serde path;
//! - a number that overflows f64 (`1e999`, the JSON spelling of ∞): `Invalid` on its field, like
//!   any other non-finite value.
//!
//! `Internal` is logged with `tracing` when its body is built; the body never carries internal text.

use serde::Serialize;
use serde::de::DeserializeOwned;
use thiserror::Error;

use crate::storage::StorageError;

/// Most problems listed in one error body.
pub(crate) const MAX_DETAILS: usize = 100;

/// `Retry-After` (s) of a batch refused because the database is full.
pub(crate) const STORAGE_FULL_RETRY_AFTER_S: u64 = 30;

/// The reasons of a 422 that no JSON schema can rule out, because they depend on the server's
/// state or configuration — the time window (the server's clock), a node not declared or not
/// moving, a position outside the site (around the declared nodes), a MAVLink system id held by
/// another UAV, a batch id already used for another batch, WGS84 input on a server without an
/// origin — or relate two parts of a request: `until` before the batch's own items, a body's
/// `batch_id` unlike its `Idempotency-Key` header. Every other reason is a rule that the OpenAPI
/// document states (its `x-swarmloc-beyond-schema-reasons` lists these).
pub const BEYOND_SCHEMA_REASONS: &[&str] = &[
    "time",
    "unknown_node",
    "not_moving",
    "out_of_site",
    "sysid_taken",
    "batch_id_reused",
    "no_origin",
    "until_before_items",
    "batch_id_mismatch",
];

/// One problem of a batch: which item (`index`), which field, and what is wrong.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Problem {
    /// Index of the item in the batch, when the problem is in one item.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 0)]
    pub index: Option<usize>,
    /// The JSON field (or query parameter, or header).
    pub field: String,
    /// What is wrong with it, as a sentence.
    pub problem: String,
    /// The kind of problem, a stable label (also that of `/metrics`' rejection counter):
    /// `invalid_value`, `invalid_id`, `wrong_type`, `invalid_batch_id`, `too_many_uavs`, or one of
    /// the reasons that no schema can rule out (`x-swarmloc-beyond-schema-reasons`).
    #[schema(value_type = String)]
    pub reason: &'static str,
}

/// Why a submission was refused, whatever carried it; the edges map it to an HTTP status, a
/// WebSocket ack or an MQTT error message.
#[derive(Debug, Error)]
pub enum Rejection {
    #[error("{0}")]
    Malformed(String),
    #[error("{message}")]
    Invalid { message: String, details: Vec<Problem> },
    /// The batch names UAVs beyond `--max-uavs` live at once (HTTP 429, `Retry-After`).
    #[error("{message}")]
    TooManyUavs { message: String, details: Vec<Problem>, retry_after_s: u64 },
    #[error("request body larger than the server's limit (--max-body-bytes)")]
    TooLarge,
    /// The body is not declared as JSON (HTTP 415).
    #[error("{0}")]
    UnsupportedMediaType(String),
    #[error("the server is shutting down")]
    Unavailable,
    /// The server is resuming its engine from stored inputs after a start (HTTP 503,
    /// `Retry-After: 1`); nothing of the batch was stored.
    #[error(
        "the server is starting (resuming the engine from stored inputs): nothing of this batch was stored; retry in 1 s"
    )]
    Starting,
    #[error(
        "the database is full (disk or --max-db-bytes): nothing of this batch was stored; retry in {STORAGE_FULL_RETRY_AFTER_S} s or after space is freed"
    )]
    StorageFull,
    #[error("the database cannot take writes: {0}; nothing of this batch was stored")]
    StorageGone(String),
    /// The database server does not answer (PostgreSQL down or restarting; HTTP 503,
    /// `Retry-After: 1`). The commit may or may not have reached it: a retry under the same
    /// batch id is stored once either way.
    #[error(
        "the database server cannot be reached ({0}): this batch may not have been stored; retry it in 1 s (with its batch id, a retry is stored once)"
    )]
    DatabaseUnreachable(String),
    /// Cluster mode: the NATS JetStream ingest bus did not acknowledge the batch (no quorum, no
    /// server; HTTP 503, `Retry-After: 1`). It may have reached the stream: a retry under the
    /// same batch id is stored once.
    #[error(
        "the ingest bus (NATS JetStream) did not take the batch ({0}): it may not have been stored; retry it in 1 s (with its batch id, a retry is stored once)"
    )]
    BusUnavailable(String),
    #[error("internal error: {0}")]
    Internal(String),
}

impl From<crate::cluster::bus::BusError> for Rejection {
    fn from(e: crate::cluster::bus::BusError) -> Self {
        match e {
            crate::cluster::bus::BusError::Unavailable(e) => Rejection::BusUnavailable(e),
            crate::cluster::bus::BusError::Encode(e) => Rejection::Internal(e),
        }
    }
}

impl From<StorageError> for Rejection {
    fn from(e: StorageError) -> Self {
        match e {
            StorageError::WriterGone => Rejection::Unavailable,
            e if e.is_full() => Rejection::StorageFull,
            StorageError::FileGone(p) => Rejection::StorageGone(p),
            e if e.is_unreachable() => Rejection::DatabaseUnreachable(e.to_string()),
            e => Rejection::Internal(e.to_string()),
        }
    }
}

/// Every 4xx/5xx body. `details` names each bad item of a batch (empty otherwise).
#[derive(Serialize, utoipa::ToSchema)]
#[schema(as = Error, example = json!({ "error": "invalid batch: item 3, field rssi_dbm: must be a finite number between -130 and 20 dBm",
    "details": [{ "index": 3, "field": "rssi_dbm", "problem": "must be a finite number between -130 and 20 dBm", "reason": "invalid_value" }] }))]
pub(crate) struct ErrorBody<'a> {
    /// A human sentence saying what is wrong.
    pub error: String,
    #[schema(value_type = Vec<Problem>)]
    pub details: &'a [Problem],
}

impl Rejection {
    /// One problem of one item (HTTP 422).
    pub fn invalid(index: Option<usize>, field: &str, problem: impl Into<String>, reason: &'static str) -> Self {
        let p = Problem { index, field: field.into(), problem: problem.into(), reason };
        Rejection::Invalid { message: sentence(std::slice::from_ref(&p)), details: vec![p] }
    }

    /// A 422 for a query parameter whose value is refused (it parsed, but the server does not
    /// take it): "invalid query parameter format: must be …".
    pub fn invalid_param(field: &str, problem: impl Into<String>, reason: &'static str) -> Self {
        let p = Problem { index: None, field: field.into(), problem: problem.into(), reason };
        Rejection::Invalid { message: format!("invalid query parameter {}: {}", p.field, p.problem), details: vec![p] }
    }

    /// Seconds after which a retry may succeed, for the rejections that say so (`Retry-After`).
    pub fn retry_after_s(&self) -> Option<u64> {
        match self {
            Rejection::StorageFull => Some(STORAGE_FULL_RETRY_AFTER_S),
            Rejection::Starting | Rejection::DatabaseUnreachable(_) | Rejection::BusUnavailable(_) => Some(1),
            Rejection::TooManyUavs { retry_after_s, .. } => Some(*retry_after_s),
            _ => None,
        }
    }

    /// The metric label of this rejection.
    pub fn reason(&self) -> &'static str {
        match self {
            Rejection::Malformed(_) => "malformed_json",
            Rejection::Invalid { details, .. } => details.first().map_or("invalid_value", |p| p.reason),
            Rejection::TooManyUavs { .. } => "too_many_uavs",
            Rejection::TooLarge => "too_large",
            Rejection::UnsupportedMediaType(_) => "unsupported_media_type",
            Rejection::Unavailable => "unavailable",
            Rejection::Starting => "starting",
            Rejection::StorageFull => "storage_full",
            Rejection::StorageGone(_) => "storage_gone",
            Rejection::DatabaseUnreachable(_) => "database_unreachable",
            Rejection::BusUnavailable(_) => "bus_unavailable",
            Rejection::Internal(_) => "internal",
        }
    }

    /// The JSON body (also used inside WebSocket error acks).
    pub fn body(&self) -> serde_json::Value {
        serde_json::to_value(self.error_body()).unwrap_or_default()
    }

    /// The error body of this rejection (an internal error is logged here, never sent).
    pub(crate) fn error_body(&self) -> ErrorBody<'_> {
        if let Rejection::Internal(e) = self {
            tracing::error!(error = %e, "internal error");
        }
        let (error, details): (String, &[Problem]) = match self {
            Rejection::Invalid { message, details } | Rejection::TooManyUavs { message, details, .. } => {
                (message.clone(), details)
            }
            Rejection::Internal(_) => ("internal server error; see the server log".into(), &[]),
            e => (e.to_string(), &[]),
        };
        ErrorBody { error, details }
    }
}

/// "item 3: rssi_dbm must be ..." for the first problem, with a count of the others.
pub(crate) fn sentence(details: &[Problem]) -> String {
    let Some(p) = details.first() else { return "invalid request".into() };
    let at = match p.index {
        Some(i) => format!("item {i}, field {}", p.field),
        None => format!("field {}", p.field),
    };
    // A batch's problems name their item; a single object (a node, a UAV's settings) has none.
    let what = if p.index.is_some() { "batch" } else { "request" };
    match details.len() {
        1 => format!("invalid {what}: {at}: {}", p.problem),
        n => format!("invalid {what}: {at}: {} (and {} more problems)", p.problem, n - 1),
    }
}

/// Most characters of a client's value echoed in an error (then `…`).
pub(crate) const MAX_ECHO_CHARS: usize = 64;

/// `text` with every quoted value longer than [`MAX_ECHO_CHARS`] cut to that many characters and
/// `…` (a 1 MB wrong-type string is not sent back), and the whole capped at 4 × as much.
pub(crate) fn cap_echo(text: &str) -> String {
    let mut out = String::with_capacity(text.len().min(4 * MAX_ECHO_CHARS + 64));
    let mut chars = text.chars().peekable();
    while let Some(c) = chars.next() {
        out.push(c);
        if c != '"' {
            continue;
        }
        // Inside a quoted value (serde prints it with Debug escapes: `\"` inside).
        let mut n = 0;
        let mut escaped = false;
        for c in chars.by_ref() {
            if !escaped && c == '"' {
                if n > MAX_ECHO_CHARS {
                    out.push('…');
                }
                out.push('"');
                break;
            }
            escaped = !escaped && c == '\\';
            n += 1;
            if n <= MAX_ECHO_CHARS {
                out.push(c);
            }
        }
    }
    if out.chars().count() > 4 * MAX_ECHO_CHARS + 64 {
        out = out.chars().take(4 * MAX_ECHO_CHARS + 64).collect::<String>() + "…";
    }
    out
}

/// [`parse_json`] for a body that must be a JSON object (every body and frame of the API).
pub(crate) fn parse_json_object<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, Rejection> {
    match bytes.iter().find(|b| !b.is_ascii_whitespace()) {
        Some(b'{') | None => parse_json(bytes),
        Some(b'[') => Err(Rejection::invalid(
            None,
            "body",
            "must be a JSON object such as {\"reports\": [...]}, not an array",
            "wrong_type",
        )),
        Some(_) => match serde_json::from_slice::<serde::de::IgnoredAny>(bytes) {
            Err(e) if !e.is_data() => Err(Rejection::Malformed(format!("malformed JSON: {e}"))),
            _ => Err(Rejection::invalid(None, "body", "must be a JSON object", "wrong_type")),
        },
    }
}

/// `deserialize_with` for a list of items that must each be a JSON object with named fields:
/// serde's derived structs also accept positional arrays (`[t, "u", "gs-a", -70]`), which the
/// API does not (a field order is no contract, and a missing field would shift the others).
pub(crate) fn objects<'de, D, T>(d: D) -> Result<Vec<T>, D::Error>
where
    D: serde::Deserializer<'de>,
    T: serde::Deserialize<'de>,
{
    d.deserialize_seq(ObjectsVisitor(std::marker::PhantomData))
}

/// [`objects`] for an optional list (use with `#[serde(default)]`).
pub(crate) fn objects_opt<'de, D, T>(d: D) -> Result<Option<Vec<T>>, D::Error>
where
    D: serde::Deserializer<'de>,
    T: serde::Deserialize<'de>,
{
    d.deserialize_option(OptionVisitor(std::marker::PhantomData))
}

const OBJECT_EXPECTED: &str = "an object with named fields (positional arrays are not accepted)";

struct ObjectsVisitor<T>(std::marker::PhantomData<T>);

impl<'de, T: serde::Deserialize<'de>> serde::de::Visitor<'de> for ObjectsVisitor<T> {
    type Value = Vec<T>;

    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("an array of objects")
    }

    fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<T>, A::Error> {
        let mut v = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(4096));
        while let Some(x) = seq.next_element_seed(ObjectSeed(std::marker::PhantomData))? {
            v.push(x);
        }
        Ok(v)
    }
}

struct OptionVisitor<T>(std::marker::PhantomData<T>);

impl<'de, T: serde::Deserialize<'de>> serde::de::Visitor<'de> for OptionVisitor<T> {
    type Value = Option<Vec<T>>;

    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("an array of objects or null")
    }

    fn visit_none<E: serde::de::Error>(self) -> Result<Self::Value, E> {
        Ok(None)
    }

    fn visit_unit<E: serde::de::Error>(self) -> Result<Self::Value, E> {
        Ok(None)
    }

    fn visit_some<D: serde::Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        objects(d).map(Some)
    }
}

struct ObjectSeed<T>(std::marker::PhantomData<T>);

impl<'de, T: serde::Deserialize<'de>> serde::de::DeserializeSeed<'de> for ObjectSeed<T> {
    type Value = T;

    fn deserialize<D: serde::Deserializer<'de>>(self, d: D) -> Result<T, D::Error> {
        d.deserialize_map(self)
    }
}

impl<'de, T: serde::Deserialize<'de>> serde::de::Visitor<'de> for ObjectSeed<T> {
    type Value = T;

    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str(OBJECT_EXPECTED)
    }

    fn visit_map<A: serde::de::MapAccess<'de>>(self, map: A) -> Result<T, A::Error> {
        T::deserialize(serde::de::value::MapAccessDeserializer::new(map))
    }
}

/// Parse `bytes` as `T`, mapping failures as the module documentation says.
///
/// The fast path is plain `serde_json::from_slice` (no path tracking: it costs about a fifth of
/// the parse on report batches); only a body that fails is parsed again with
/// `serde_path_to_error` to name the item and field, so the error is the same either way.
pub(crate) fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, Rejection> {
    if let Ok(v) = serde_json::from_slice::<T>(bytes) {
        return Ok(v);
    }
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let parsed: Result<T, _> = serde_path_to_error::deserialize(&mut de);
    let value = match parsed {
        Ok(v) => v,
        Err(e) => return Err(json_error(e)),
    };
    de.end().map_err(|e| Rejection::Malformed(format!("malformed JSON: {e}")))?;
    Ok(value)
}

fn json_error(e: serde_path_to_error::Error<serde_json::Error>) -> Rejection {
    use serde_json::error::Category;
    let path = e.path().clone();
    let inner = e.into_inner();
    let msg = inner.to_string();
    let overflow = msg.starts_with("number out of range");
    match inner.classify() {
        Category::Data => {}
        Category::Syntax if overflow => {}
        Category::Syntax | Category::Eof | Category::Io => {
            return Rejection::Malformed(format!("malformed JSON: {}", cap_echo(&msg)));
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
    let problem = cap_echo(&if overflow { format!("must be a finite number ({msg})") } else { msg });
    let field = field.unwrap_or_else(|| path.to_string());
    Rejection::invalid(index, &field, problem, "wrong_type")
}
