//! Cross-site guards of tokenless mode (issue 9 item 8): without tokens, anything that can reach
//! the port may use the API, and a web page in the operator's browser can reach a loopback port.
//! So, when no token is configured:
//!
//! - **Host** (against DNS rebinding: a page at `evil.example` whose name is re-pointed at
//!   127.0.0.1 is same-origin with the server for the browser, but its requests carry
//!   `Host: evil.example`): allowed are an IP literal that is loopback, the bound address, or any
//!   IP when bound to the unspecified address (an IP literal cannot be rebound); the names
//!   `localhost` and `*.localhost`; and the names of `--allowed-hosts` (`*` = any). Otherwise
//!   `421 Misdirected Request`. A request without `Host` (HTTP/1.0; no browser sends one) passes.
//! - **Origin** on WebSocket upgrades and on every request other than GET, HEAD and OPTIONS:
//!   when present it must be the same origin as `Host` (the built-in web map), or one of
//!   `--allowed-origins` (`*` = any); `null` never is. Otherwise `403`. Clients that send no
//!   `Origin` (curl, `swarmloc load`, `demo`, scripts) are not browsers and pass.
//!
//! With tokens configured, both checks are off: a foreign page cannot know a token. The JSON
//! content type (`415` otherwise) is required in both modes, by `error::AppJson`.

use std::net::{IpAddr, SocketAddr};
use std::sync::Arc;

use axum::extract::{Request, State};
use axum::http::{HeaderMap, Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use serde_json::json;

use crate::ingest::rejection::cap_echo;

/// What the guard lets through.
#[derive(Debug, Clone, Default)]
pub(crate) struct SiteGuard {
    /// Off when tokens are configured.
    pub enabled: bool,
    /// The listening address.
    pub bound: Option<SocketAddr>,
    /// `--allowed-hosts`, lower case, without port.
    pub allowed_hosts: Vec<String>,
    /// `--allowed-origins`, lower case, without a trailing slash.
    pub allowed_origins: Vec<String>,
}

/// `host[:port]` or `[v6]:port` → the host part, without brackets, lower case, without a final dot.
fn host_part(authority: &str) -> String {
    let a = authority.trim();
    let host = if let Some(rest) = a.strip_prefix('[') {
        rest.split(']').next().unwrap_or("")
    } else if a.matches(':').count() == 1 {
        a.split(':').next().unwrap_or("")
    } else {
        a
    };
    host.trim_end_matches('.').to_ascii_lowercase()
}

/// Normalised `--allowed-hosts` and `--allowed-origins` entries.
pub(crate) fn normalise_hosts(v: &[String]) -> Vec<String> {
    v.iter().map(|h| if h == "*" { h.clone() } else { host_part(h) }).filter(|h| !h.is_empty()).collect()
}

pub(crate) fn normalise_origins(v: &[String]) -> Vec<String> {
    v.iter().map(|o| o.trim().trim_end_matches('/').to_ascii_lowercase()).filter(|o| !o.is_empty()).collect()
}

fn refuse(status: StatusCode, field: &str, problem: String) -> Response {
    let error = format!("{field}: {problem}");
    (status, axum::Json(json!({"error": error, "details": [{"field": field, "problem": problem}]}))).into_response()
}

fn is_websocket_upgrade(headers: &HeaderMap) -> bool {
    headers
        .get(header::UPGRADE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.split(',').any(|p| p.trim().eq_ignore_ascii_case("websocket")))
}

impl SiteGuard {
    fn host_allowed(&self, host: &str) -> bool {
        if self.allowed_hosts.iter().any(|h| h == "*" || h == host) {
            return true;
        }
        if let Ok(ip) = host.parse::<IpAddr>() {
            let ip = ip.to_canonical();
            return ip.is_loopback()
                || self.bound.is_some_and(|b| b.ip().is_unspecified() || b.ip().to_canonical() == ip);
        }
        host == "localhost" || host.ends_with(".localhost")
    }

    fn origin_allowed(&self, origin: &str, host: Option<&str>) -> bool {
        let o = origin.trim().trim_end_matches('/').to_ascii_lowercase();
        if o == "null" {
            return false;
        }
        if self.allowed_origins.iter().any(|a| a == "*" || *a == o) {
            return true;
        }
        // Same origin as Host: the origin's authority is the Host header.
        let authority = o.split_once("://").map(|(_, a)| a);
        matches!((authority, host), (Some(a), Some(h)) if a == h.trim().to_ascii_lowercase())
    }

    /// The refusal of `req`, if any.
    pub(crate) fn check(&self, method: &Method, headers: &HeaderMap, uri_host: Option<&str>) -> Option<Response> {
        if !self.enabled {
            return None;
        }
        let host = match headers.get(header::HOST) {
            Some(v) => match v.to_str() {
                Ok(h) => Some(h),
                Err(_) => {
                    return Some(refuse(StatusCode::MISDIRECTED_REQUEST, "Host", "is not valid text".into()));
                }
            },
            None => uri_host,
        };
        if let Some(h) = host
            && !self.host_allowed(&host_part(h))
        {
            let problem = format!(
                "{} is not a name of this server (without tokens, only localhost, an IP address of this \
                 server, or a name of --allowed-hosts is served: this guards against DNS rebinding)",
                cap_echo(&format!("{h:?}"))
            );
            return Some(refuse(StatusCode::MISDIRECTED_REQUEST, "Host", problem));
        }
        let state_changing = !matches!(*method, Method::GET | Method::HEAD | Method::OPTIONS);
        if (state_changing || is_websocket_upgrade(headers))
            && let Some(origin) = headers.get(header::ORIGIN)
        {
            let o = origin.to_str().unwrap_or("null");
            if !self.origin_allowed(o, host) {
                let problem = format!(
                    "{} may not use this server (without tokens, a web page may only if it is served by \
                     this server or listed in --allowed-origins)",
                    cap_echo(&format!("{o:?}"))
                );
                return Some(refuse(StatusCode::FORBIDDEN, "Origin", problem));
            }
        }
        None
    }
}

/// The middleware (`from_fn_with_state`).
pub(crate) async fn guard(State(g): State<Arc<SiteGuard>>, req: Request, next: Next) -> Response {
    let uri_host = req.uri().authority().map(|a| a.as_str().to_owned());
    if let Some(r) = g.check(req.method(), req.headers(), uri_host.as_deref()) {
        return r;
    }
    next.run(req).await
}

#[cfg(test)]
mod tests {
    use super::*;

    fn g() -> SiteGuard {
        SiteGuard {
            enabled: true,
            bound: Some("127.0.0.1:8080".parse().unwrap()),
            allowed_hosts: normalise_hosts(&["Ops.Example.com".into()]),
            allowed_origins: normalise_origins(&["https://dash.example.com/".into()]),
        }
    }

    #[test]
    fn hosts() {
        let g = g();
        for ok in ["127.0.0.1:8080", "localhost:8080", "LOCALHOST", "[::1]:8080", "a.localhost", "ops.example.com:9"] {
            assert!(g.host_allowed(&host_part(ok)), "{ok}");
        }
        for bad in ["evil.example:8080", "10.0.0.5:8080", "localhost.evil.example", ""] {
            assert!(!g.host_allowed(&host_part(bad)), "{bad}");
        }
        let any = SiteGuard { bound: Some("0.0.0.0:8080".parse().unwrap()), ..g.clone() };
        assert!(any.host_allowed(&host_part("10.0.0.5:8080")));
        assert!(!any.host_allowed(&host_part("evil.example")));
    }

    #[test]
    fn origins() {
        let g = g();
        assert!(g.origin_allowed("http://127.0.0.1:8080", Some("127.0.0.1:8080")));
        assert!(g.origin_allowed("https://dash.example.com", Some("127.0.0.1:8080")));
        assert!(!g.origin_allowed("http://evil.example", Some("127.0.0.1:8080")));
        assert!(!g.origin_allowed("http://127.0.0.1:9999", Some("127.0.0.1:8080")));
        assert!(!g.origin_allowed("null", Some("127.0.0.1:8080")));
        let mut h = HeaderMap::new();
        h.insert(header::HOST, "127.0.0.1:8080".parse().unwrap());
        h.insert(header::ORIGIN, "http://evil.example".parse().unwrap());
        assert!(g.check(&Method::GET, &h, None).is_none(), "a plain GET is not checked for Origin");
        assert_eq!(g.check(&Method::POST, &h, None).unwrap().status(), StatusCode::FORBIDDEN);
        h.insert(header::UPGRADE, "websocket".parse().unwrap());
        assert_eq!(g.check(&Method::GET, &h, None).unwrap().status(), StatusCode::FORBIDDEN);
        let off = SiteGuard { enabled: false, ..g };
        assert!(off.check(&Method::POST, &h, None).is_none());
    }
}
