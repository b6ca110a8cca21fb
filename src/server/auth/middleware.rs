//! The role-checking middlewares (use with `axum::middleware::from_fn_with_state(auth, ..)`).
//!
//! Where tokens are configured, the token is taken from the first of these that is present:
//! 1. `Authorization: Bearer <token>`;
//! 2. on a WebSocket upgrade only (`GET` with `Upgrade: websocket`), the query parameter `token`
//!    (percent-encoded; it is removed from the URI before the request goes on, so inner layers and
//!    handlers never see it — on any request);
//! 3. on a WebSocket upgrade only, a `Sec-WebSocket-Protocol` entry `bearer.<token>` (browsers
//!    cannot set headers on a WebSocket). The offered entry is then put in the extensions as [`BearerSubprotocol`]; the
//!    WebSocket handler must echo it (`ws.set_selected_protocol(p.0.clone())`) or the browser drops
//!    the connection.
//!
//! The candidate is compared in constant time with every configured token (all of them, no early
//! exit; tokens are padded to one length). Answers: 401 + `WWW-Authenticate: Bearer` when the
//! token is missing or wrong, 403 when its role is too low, 429 + `Retry-After` when its bucket is
//! empty — each with the API error body `{"error": "...", "details": []}`. On success the
//! [`Role`] and the [`Caller`] are in the request extensions (`Role::Admin` when auth is
//! disabled); a WebSocket handler can charge each frame with [`Auth::charge`]`(&caller)`.

use std::net::{IpAddr, SocketAddr};
use std::time::Instant;

use axum::Json;
use axum::extract::{ConnectInfo, Request, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, Uri, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use subtle::{ConditionallySelectable, ConstantTimeEq};

use super::tokens::{MAX_TOKEN_LEN, pad};
use super::{Auth, Role};

/// The `Sec-WebSocket-Protocol` entry (`bearer.<token>`) that carried the token; the WebSocket
/// handler must select it in its upgrade answer. Marked sensitive, so `Debug` does not show it.
#[derive(Clone)]
pub struct BearerSubprotocol(pub HeaderValue);

impl std::fmt::Debug for BearerSubprotocol {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("BearerSubprotocol(redacted)")
    }
}

/// Middleware: the request needs a token of at least [`Role::Read`].
pub async fn require_read(State(auth): State<Auth>, req: Request, next: Next) -> Response {
    require(auth, Role::Read, req, next).await
}

/// Middleware: the request needs a token of at least [`Role::Ingest`].
pub async fn require_ingest(State(auth): State<Auth>, req: Request, next: Next) -> Response {
    require(auth, Role::Ingest, req, next).await
}

/// Middleware: the request needs a token of [`Role::Admin`].
pub async fn require_admin(State(auth): State<Auth>, req: Request, next: Next) -> Response {
    require(auth, Role::Admin, req, next).await
}

async fn require(auth: Auth, needed: Role, mut req: Request, next: Next) -> Response {
    match auth.authorize(needed, &mut req, Instant::now()) {
        Ok(()) => next.run(req).await,
        Err(rejection) => rejection.into_response(),
    }
}

/// Why a request was refused.
#[derive(Debug, PartialEq)]
pub(super) enum Rejection {
    Missing,
    /// A token in the query string or the subprotocol of a request that is no WebSocket upgrade.
    NotAnUpgrade,
    Invalid,
    Forbidden {
        have: Role,
        needed: Role,
    },
    Limited {
        retry_after_s: u64,
    },
    /// Too many failed authentications from this address (`RateLimit::auth_failures_per_min`).
    Throttled {
        retry_after_s: u64,
        limit: u32,
    },
}

/// Where the token came from.
enum Carrier {
    Header,
    Query,
    Subprotocol(HeaderValue),
}

/// Who made a request, put in the request extensions next to its [`Role`]: a WebSocket handler
/// keeps it to charge each frame to the same rate-limit bucket with [`Auth::charge`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Caller {
    /// The token's role (`Admin` when auth is disabled).
    pub role: Role,
    /// Index of the token in the configuration (not the token).
    token: Option<usize>,
    /// The client IP, used as the bucket key when auth is disabled.
    ip: Option<IpAddr>,
}

impl Auth {
    /// Takes one request from `caller`'s bucket (its token's, or its IP's when auth is disabled),
    /// or says how many whole seconds (≥ 1) to wait: for per-frame limits of a WebSocket.
    pub fn charge(&self, caller: &Caller) -> Result<(), u64> {
        self.charge_at(caller, Instant::now())
    }

    fn charge_at(&self, caller: &Caller, now: Instant) -> Result<(), u64> {
        let rate = &self.inner.rate;
        match (caller.token.and_then(|i| self.inner.entries.get(i)), caller.ip) {
            (Some(entry), _) => entry.bucket.lock().unwrap_or_else(|e| e.into_inner()).take(rate, now),
            (None, Some(ip)) if !self.enabled() => self.inner.per_ip.take(ip, rate, now),
            _ => Ok(()),
        }
    }

    /// The whole check: token, role, rate; on success the request carries its role and caller.
    /// A request already checked by an outer middleware (it carries a [`Caller`], which only the
    /// server can insert) is only checked for its role again, not charged twice.
    pub(super) fn authorize(&self, needed: Role, req: &mut Request, now: Instant) -> Result<(), Rejection> {
        if let Some(caller) = req.extensions().get::<Caller>() {
            return if caller.role >= needed {
                Ok(())
            } else {
                Err(Rejection::Forbidden { have: caller.role, needed })
            };
        }
        let ip = req.extensions().get::<ConnectInfo<SocketAddr>>().map(|ConnectInfo(peer)| peer.ip());
        let limited = |retry_after_s| Rejection::Limited { retry_after_s };
        if !self.enabled() {
            let caller = Caller { role: Role::Admin, token: None, ip };
            self.charge_at(&caller, now).map_err(limited)?;
            req.extensions_mut().insert(caller);
            req.extensions_mut().insert(Role::Admin);
            return Ok(());
        }
        // An address that failed too often is refused before its token is even looked at.
        if let Some(ip) = ip {
            let limit = self.inner.rate.auth_failures_per_min;
            self.inner
                .auth_failures
                .check(ip, now, limit)
                .map_err(|retry_after_s| Rejection::Throttled { retry_after_s, limit })?;
        }
        let websocket = is_websocket_upgrade(req);
        let found = find_token(req.headers(), req.uri(), websocket).and_then(|(candidate, carrier)| {
            Ok((self.lookup(candidate.as_bytes()).ok_or(Rejection::Invalid)?, carrier))
        });
        let (index, carrier) = match found {
            Ok(f) => f,
            Err(e) => {
                // Every 401 counts towards the address's failures.
                if let Some(ip) = ip {
                    self.inner.auth_failures.record(ip, now);
                }
                return Err(e);
            }
        };
        let role = self.inner.entries[index].role;
        if role < needed {
            return Err(Rejection::Forbidden { have: role, needed });
        }
        let caller = Caller { role, token: Some(index), ip };
        self.charge_at(&caller, now).map_err(limited)?;
        if let Carrier::Subprotocol(value) = carrier {
            req.extensions_mut().insert(BearerSubprotocol(value));
        }
        // Whatever carried the token, a `token` parameter never reaches the handlers.
        if query_pairs(req.uri()).any(|(k, _)| k == b"token") {
            let stripped = strip_token_param(req.uri());
            *req.uri_mut() = stripped;
        }
        req.extensions_mut().insert(caller);
        req.extensions_mut().insert(role);
        Ok(())
    }

    /// The index of the configured token equal to `candidate`, compared in constant time.
    pub(super) fn lookup(&self, candidate: &[u8]) -> Option<usize> {
        self.lookup_counted(candidate).0
    }

    /// [`Auth::lookup`] and how many configured tokens were compared (always all of them).
    pub(super) fn lookup_counted(&self, candidate: &[u8]) -> (Option<usize>, usize) {
        if candidate.len() > MAX_TOKEN_LEN {
            return (None, 0); // no configured token is this long; says nothing about them
        }
        let (buf, len) = pad(candidate);
        let mut found = subtle::Choice::from(0u8);
        let mut index = 0u64;
        let mut compared = 0;
        for (i, entry) in self.inner.entries.iter().enumerate() {
            let same = entry.secret[..].ct_eq(&buf[..]) & entry.len.ct_eq(&len);
            index.conditional_assign(&(i as u64), same);
            found |= same;
            compared += 1;
        }
        (bool::from(found).then_some(index as usize), compared)
    }
}

/// A WebSocket upgrade request (`GET` with `Upgrade: websocket`): the only requests that may
/// carry their token in the query string or the subprotocol (browsers cannot set a header on a
/// WebSocket; everywhere else a token in a URL ends up in logs and histories).
fn is_websocket_upgrade(req: &Request) -> bool {
    req.method() == axum::http::Method::GET
        && req
            .headers()
            .get_all(header::UPGRADE)
            .iter()
            .any(|v| v.to_str().is_ok_and(|v| v.split(',').any(|p| p.trim().eq_ignore_ascii_case("websocket"))))
}

/// The presented token and its carrier, or `Missing`/`Invalid`; the query parameter and the
/// subprotocol are looked at only for a WebSocket upgrade (`websocket`).
fn find_token(headers: &HeaderMap, uri: &Uri, websocket: bool) -> Result<(String, Carrier), Rejection> {
    if let Some(value) = headers.get(header::AUTHORIZATION) {
        let value = value.to_str().map_err(|_| Rejection::Invalid)?.trim();
        let (scheme, token) = value.split_once(' ').ok_or(Rejection::Invalid)?;
        if !scheme.eq_ignore_ascii_case("bearer") {
            return Err(Rejection::Invalid);
        }
        return Ok((token.trim().to_string(), Carrier::Header));
    }
    if !websocket {
        let in_url = query_pairs(uri).any(|(k, _)| k == b"token");
        let in_proto = headers
            .get_all(header::SEC_WEBSOCKET_PROTOCOL)
            .iter()
            .any(|v| v.to_str().is_ok_and(|l| l.split(',').any(|p| p.trim().starts_with("bearer."))));
        return Err(if in_url || in_proto { Rejection::NotAnUpgrade } else { Rejection::Missing });
    }
    let mut in_query = query_pairs(uri).filter(|(k, _)| k == b"token").map(|(_, v)| v);
    if let Some(token) = in_query.next() {
        if in_query.next().is_some() {
            return Err(Rejection::Invalid); // two tokens: refuse rather than guess
        }
        let token = String::from_utf8(token).map_err(|_| Rejection::Invalid)?;
        return Ok((token, Carrier::Query));
    }
    for value in headers.get_all(header::SEC_WEBSOCKET_PROTOCOL) {
        let Ok(list) = value.to_str() else { continue };
        for proto in list.split(',').map(str::trim) {
            if let Some(token) = proto.strip_prefix("bearer.") {
                let mut echoed = HeaderValue::from_str(proto).map_err(|_| Rejection::Invalid)?;
                echoed.set_sensitive(true);
                return Ok((token.to_string(), Carrier::Subprotocol(echoed)));
            }
        }
    }
    Err(Rejection::Missing)
}

/// The decoded `(key, value)` pairs of the query string.
fn query_pairs(uri: &Uri) -> impl Iterator<Item = (Vec<u8>, Vec<u8>)> + '_ {
    uri.query().unwrap_or("").split('&').filter(|p| !p.is_empty()).map(|pair| {
        let (k, v) = pair.split_once('=').unwrap_or((pair, ""));
        (percent_decode(k), percent_decode(v))
    })
}

/// `application/x-www-form-urlencoded` decoding: `+` is a space, `%XX` a byte; a malformed
/// escape is kept as written.
fn percent_decode(s: &str) -> Vec<u8> {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        let hex = |c: u8| (c as char).to_digit(16).map(|d| d as u8);
        match b[i] {
            b'+' => out.push(b' '),
            b'%' if i + 2 < b.len() => match (hex(b[i + 1]), hex(b[i + 2])) {
                (Some(h), Some(l)) => {
                    out.push(h * 16 + l);
                    i += 2;
                }
                _ => out.push(b'%'),
            },
            c => out.push(c),
        }
        i += 1;
    }
    out
}

/// `uri` without its `token` query parameter(s).
fn strip_token_param(uri: &Uri) -> Uri {
    let Some(query) = uri.query() else { return uri.clone() };
    let kept: Vec<&str> = query
        .split('&')
        .filter(|p| !p.is_empty() && percent_decode(p.split_once('=').map_or(*p, |(k, _)| k)) != b"token")
        .collect();
    let path_and_query =
        if kept.is_empty() { uri.path().to_string() } else { format!("{}?{}", uri.path(), kept.join("&")) };
    let mut parts = uri.clone().into_parts();
    match path_and_query.parse() {
        Ok(pq) => {
            parts.path_and_query = Some(pq);
            Uri::from_parts(parts).unwrap_or_else(|_| uri.clone())
        }
        Err(_) => uri.clone(),
    }
}

impl IntoResponse for Rejection {
    fn into_response(self) -> Response {
        let (status, message, challenge) = match self {
            Rejection::Missing => (
                StatusCode::UNAUTHORIZED,
                "a token is required: send `Authorization: Bearer <token>` (or, for WebSockets, the query \
                 parameter `token` or the subprotocol `bearer.<token>`)"
                    .to_string(),
                Some(r#"Bearer realm="swarmloc""#),
            ),
            Rejection::NotAnUpgrade => (
                StatusCode::UNAUTHORIZED,
                "a token in the query string or the subprotocol is accepted on WebSocket upgrades only; \
                 send `Authorization: Bearer <token>`"
                    .to_string(),
                Some(r#"Bearer realm="swarmloc""#),
            ),
            Rejection::Invalid => (
                StatusCode::UNAUTHORIZED,
                "the token is not valid for this server".to_string(),
                Some(r#"Bearer realm="swarmloc", error="invalid_token""#),
            ),
            Rejection::Forbidden { have, needed } => (
                StatusCode::FORBIDDEN,
                format!("this token has the role `{have}`; this request needs `{needed}`"),
                Some(r#"Bearer realm="swarmloc", error="insufficient_scope""#),
            ),
            Rejection::Limited { retry_after_s } => {
                let body = Json(serde_json::json!({
                    "error": format!("too many requests for this client; retry in {retry_after_s} s"),
                    "details": [],
                }));
                return (StatusCode::TOO_MANY_REQUESTS, [(header::RETRY_AFTER, retry_after_s.to_string())], body)
                    .into_response();
            }
            Rejection::Throttled { retry_after_s, limit } => {
                let body = Json(serde_json::json!({
                    "error": format!(
                        "too many failed authentications from this address ({limit} in {} s, --auth-failures-per-min); retry in {retry_after_s} s",
                        super::rate::AUTH_FAILURE_WINDOW_S
                    ),
                    "details": [],
                }));
                return (StatusCode::TOO_MANY_REQUESTS, [(header::RETRY_AFTER, retry_after_s.to_string())], body)
                    .into_response();
            }
        };
        let body = Json(serde_json::json!({ "error": message, "details": [] }));
        let mut response = (status, body).into_response();
        if let Some(challenge) = challenge {
            response.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_static(challenge));
        }
        response
    }
}

#[cfg(test)]
#[path = "middleware_tests.rs"]
mod tests;
