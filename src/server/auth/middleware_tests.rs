//! Tests of the middlewares on a small router of their own, through `tower::ServiceExt::oneshot`.

use std::net::SocketAddr;

use axum::Router;
use axum::body::{Body, to_bytes};
use axum::extract::{ConnectInfo, Request};
use axum::http::{StatusCode, Uri, header};
use axum::middleware::from_fn_with_state;
use axum::routing::get;
use tower::ServiceExt;

use super::*;
use crate::server::auth::{RateLimit, Role};

const ADMIN: &str = "admin-token-0123456789";
const INGEST: &str = "ingest-token-0123456789";
const READ: &str = "read-token-0123456789";

fn auth(rate: RateLimit) -> Auth {
    Auth::from_tokens(vec![(Role::Admin, ADMIN.into()), (Role::Ingest, INGEST.into()), (Role::Read, READ.into())], rate)
        .unwrap()
}

/// Answers with the role, the URI the handler saw and the subprotocol to echo.
async fn echo(req: Request) -> String {
    let role = req.extensions().get::<Role>().map_or("none".to_string(), |r| r.to_string());
    let proto = req.extensions().get::<BearerSubprotocol>().map_or("-".to_string(), |p| {
        assert!(p.0.is_sensitive());
        p.0.to_str().unwrap().to_string()
    });
    format!("{role} {} {proto}", req.uri())
}

fn app(auth: Auth) -> Router {
    let r = Router::new().route("/read", get(echo)).layer(from_fn_with_state(auth.clone(), require_read));
    let i = Router::new().route("/ingest", get(echo)).layer(from_fn_with_state(auth.clone(), require_ingest));
    let a = Router::new().route("/admin", get(echo)).layer(from_fn_with_state(auth, require_admin));
    r.merge(i).merge(a)
}

struct Answer {
    status: StatusCode,
    headers: axum::http::HeaderMap,
    body: String,
}

impl Answer {
    fn json(&self) -> serde_json::Value {
        serde_json::from_str(&self.body).unwrap()
    }
}

async fn call(app: &Router, req: Request<Body>) -> Answer {
    let res = app.clone().oneshot(req).await.unwrap();
    let status = res.status();
    let headers = res.headers().clone();
    let body = String::from_utf8(to_bytes(res.into_body(), 1 << 20).await.unwrap().to_vec()).unwrap();
    Answer { status, headers, body }
}

/// A WebSocket upgrade request for `path` (the only kind that may carry a query or subprotocol
/// token).
fn upgrade(path: impl AsRef<str>) -> axum::http::request::Builder {
    Request::get(path.as_ref()).header(header::UPGRADE, "websocket").header(header::CONNECTION, "Upgrade")
}

fn bearer(path: &str, token: &str) -> Request<Body> {
    Request::get(path).header(header::AUTHORIZATION, format!("Bearer {token}")).body(Body::empty()).unwrap()
}

fn assert_error_body(a: &Answer) {
    let v = a.json();
    assert!(v["error"].as_str().is_some_and(|s| !s.is_empty()), "{}", a.body);
    assert_eq!(v["details"], serde_json::json!([]), "{}", a.body);
    for t in [ADMIN, INGEST, READ] {
        assert!(!a.body.contains(t), "a token leaked into {}", a.body);
    }
}

#[tokio::test]
async fn missing_token_is_401_with_challenge() {
    let app = app(auth(RateLimit::default()));
    for path in ["/read", "/ingest", "/admin"] {
        let a = call(&app, Request::get(path).body(Body::empty()).unwrap()).await;
        assert_eq!(a.status, StatusCode::UNAUTHORIZED, "{path}");
        assert_eq!(a.headers[header::WWW_AUTHENTICATE], r#"Bearer realm="swarmloc""#);
        assert_error_body(&a);
    }
}

#[tokio::test]
async fn wrong_or_malformed_token_is_401() {
    let app = app(auth(RateLimit::default()));
    let near_miss = format!("{}X", &ADMIN[..ADMIN.len() - 1]);
    let prefix = &ADMIN[..ADMIN.len() - 1];
    let longer = format!("{ADMIN}0");
    for token in [near_miss.as_str(), prefix, longer.as_str(), "", &"a".repeat(300)] {
        let a = call(&app, bearer("/read", token)).await;
        assert_eq!(a.status, StatusCode::UNAUTHORIZED, "{token:?}");
        assert!(a.headers[header::WWW_AUTHENTICATE].to_str().unwrap().contains("invalid_token"));
        assert_error_body(&a);
    }
    // not a Bearer scheme
    let req = Request::get("/read").header(header::AUTHORIZATION, format!("Basic {READ}")).body(Body::empty()).unwrap();
    assert_eq!(call(&app, req).await.status, StatusCode::UNAUTHORIZED);
    // a wrong header token is not rescued by a right query token
    let req = upgrade(format!("/read?token={READ}"))
        .header(header::AUTHORIZATION, "Bearer nope-nope-nope-nope")
        .body(Body::empty())
        .unwrap();
    assert_eq!(call(&app, req).await.status, StatusCode::UNAUTHORIZED);
}

#[tokio::test]
async fn roles_are_enforced_with_403() {
    let app = app(auth(RateLimit::default()));
    let cases = [
        (READ, "/read", StatusCode::OK),
        (READ, "/ingest", StatusCode::FORBIDDEN),
        (READ, "/admin", StatusCode::FORBIDDEN),
        (INGEST, "/read", StatusCode::OK),
        (INGEST, "/ingest", StatusCode::OK),
        (INGEST, "/admin", StatusCode::FORBIDDEN),
        (ADMIN, "/read", StatusCode::OK),
        (ADMIN, "/ingest", StatusCode::OK),
        (ADMIN, "/admin", StatusCode::OK),
    ];
    for (token, path, want) in cases {
        let a = call(&app, bearer(path, token)).await;
        assert_eq!(a.status, want, "{path} with {}", &token[..5]);
        if want == StatusCode::FORBIDDEN {
            assert_error_body(&a);
            assert!(a.json()["error"].as_str().unwrap().contains("needs `"), "{}", a.body);
        } else {
            let role = if token == READ {
                "read"
            } else if token == INGEST {
                "ingest"
            } else {
                "admin"
            };
            assert_eq!(a.body, format!("{role} {path} -"));
        }
    }
}

#[tokio::test]
async fn bearer_scheme_is_case_insensitive() {
    let app = app(auth(RateLimit::default()));
    let req =
        Request::get("/read").header(header::AUTHORIZATION, format!("bearer  {READ} ")).body(Body::empty()).unwrap();
    assert_eq!(call(&app, req).await.status, StatusCode::OK);
}

#[tokio::test]
async fn query_token_is_accepted_and_removed_from_the_uri() {
    let app = app(auth(RateLimit::default()));
    let a = call(&app, upgrade(format!("/read?uav=a,b&token={READ}&x=1")).body(Body::empty()).unwrap()).await;
    assert_eq!(a.status, StatusCode::OK);
    assert_eq!(a.body, "read /read?uav=a,b&x=1 -");
    let a = call(&app, upgrade(format!("/ingest?token={INGEST}")).body(Body::empty()).unwrap()).await;
    assert_eq!(a.body, "ingest /ingest -");
    // percent-encoded token (a `+` must be sent as %2B)
    let encoded: String = READ.bytes().map(|b| format!("%{b:02X}")).collect();
    let a = call(&app, upgrade(format!("/read?token={encoded}")).body(Body::empty()).unwrap()).await;
    assert_eq!(a.status, StatusCode::OK);
    // two tokens: refused
    let a = call(&app, upgrade(format!("/read?token={READ}&token={ADMIN}")).body(Body::empty()).unwrap()).await;
    assert_eq!(a.status, StatusCode::UNAUTHORIZED);
    // role still checked
    let a = call(&app, upgrade(format!("/admin?token={READ}")).body(Body::empty()).unwrap()).await;
    assert_eq!(a.status, StatusCode::FORBIDDEN);
}

#[tokio::test]
async fn subprotocol_token_is_accepted_and_marked_for_echo() {
    let app = app(auth(RateLimit::default()));
    let req = upgrade("/read")
        .header(header::SEC_WEBSOCKET_PROTOCOL, format!("swarmloc.v1, bearer.{READ}"))
        .body(Body::empty())
        .unwrap();
    let a = call(&app, req).await;
    assert_eq!(a.status, StatusCode::OK);
    assert_eq!(a.body, format!("read /read bearer.{READ}"));
    let req = upgrade("/ingest")
        .header(header::SEC_WEBSOCKET_PROTOCOL, format!("bearer.{READ}"))
        .body(Body::empty())
        .unwrap();
    assert_eq!(call(&app, req).await.status, StatusCode::FORBIDDEN);
    let req = upgrade("/read").header(header::SEC_WEBSOCKET_PROTOCOL, "swarmloc.v1").body(Body::empty()).unwrap();
    assert_eq!(call(&app, req).await.status, StatusCode::UNAUTHORIZED);
}

#[tokio::test]
async fn query_and_subprotocol_tokens_are_refused_on_plain_http_requests() {
    let app = app(auth(RateLimit::default()));
    let a = call(&app, Request::get(format!("/read?token={READ}")).body(Body::empty()).unwrap()).await;
    assert_eq!(a.status, StatusCode::UNAUTHORIZED, "a query token on a plain request");
    assert_error_body(&a);
    assert!(a.json()["error"].as_str().unwrap().contains("WebSocket upgrades only"), "{}", a.body);
    let req =
        Request::get("/read").header(header::SEC_WEBSOCKET_PROTOCOL, format!("bearer.{READ}")).body(Body::empty());
    assert_eq!(
        call(&app, req.unwrap()).await.status,
        StatusCode::UNAUTHORIZED,
        "a subprotocol token on a plain request"
    );
    // POST with an Upgrade header is no WebSocket upgrade either.
    let req = Request::post(format!("/read?token={READ}")).header(header::UPGRADE, "websocket").body(Body::empty());
    assert_eq!(call(&app, req.unwrap()).await.status, StatusCode::UNAUTHORIZED);
    // With the header, a stray token parameter is still removed before the handler.
    let req = Request::get(format!("/read?token={ADMIN}&x=1"))
        .header(header::AUTHORIZATION, format!("Bearer {READ}"))
        .body(Body::empty())
        .unwrap();
    let a = call(&app, req).await;
    assert_eq!((a.status, a.body.as_str()), (StatusCode::OK, "read /read?x=1 -"));
}

#[test]
fn every_token_is_compared_in_constant_time() {
    let a = auth(RateLimit::default());
    // a hit on the first entry still compares all three; so does a miss
    assert_eq!(a.lookup_counted(ADMIN.as_bytes()), (Some(0), 3));
    assert_eq!(a.lookup_counted(READ.as_bytes()), (Some(2), 3));
    assert_eq!(a.lookup_counted(b"admin-token-012345678X"), (None, 3));
    assert_eq!(a.lookup_counted(b"admin-token-0123456789\0"), (None, 3), "zero padding is not a match");
    assert_eq!(a.lookup_counted(&[b'a'; MAX_TOKEN_LEN + 1]), (None, 0), "too long to be any token");
}

#[tokio::test]
async fn rate_limit_answers_429_with_retry_after() {
    let app = app(auth(RateLimit { requests_per_s: 0.01, burst: 2, ..RateLimit::default() }));
    for _ in 0..2 {
        assert_eq!(call(&app, bearer("/read", READ)).await.status, StatusCode::OK);
    }
    let a = call(&app, bearer("/read", READ)).await;
    assert_eq!(a.status, StatusCode::TOO_MANY_REQUESTS);
    assert_eq!(a.headers[header::RETRY_AFTER], "100", "1 request at 0.01/s");
    assert_error_body(&a);
    // the bucket is per token: another token is not affected
    assert_eq!(call(&app, bearer("/read", INGEST)).await.status, StatusCode::OK);
    // refused requests (wrong role) do not use the bucket
    let app2 = self::app(auth(RateLimit { requests_per_s: 0.01, burst: 1, ..RateLimit::default() }));
    assert_eq!(call(&app2, bearer("/admin", READ)).await.status, StatusCode::FORBIDDEN);
    assert_eq!(call(&app2, bearer("/read", READ)).await.status, StatusCode::OK);
}

fn from_peer(path: &str, peer: &str) -> Request<Body> {
    let mut req = Request::get(path).body(Body::empty()).unwrap();
    req.extensions_mut().insert(ConnectInfo(peer.parse::<SocketAddr>().unwrap()));
    req
}

#[tokio::test]
async fn disabled_allows_all_as_admin_and_limits_per_client_ip() {
    let auth = Auth::disabled_with_rate(RateLimit { requests_per_s: 0.01, burst: 1, ..RateLimit::default() }).unwrap();
    let app = app(auth);
    let a = call(&app, Request::get("/admin?token=ignored").body(Body::empty()).unwrap()).await;
    assert_eq!((a.status, a.body.as_str()), (StatusCode::OK, "admin /admin?token=ignored -"));
    // without ConnectInfo there is no client to key on: no limit
    assert_eq!(call(&app, Request::get("/read").body(Body::empty()).unwrap()).await.status, StatusCode::OK);
    // with ConnectInfo: one bucket per IP (ports do not matter)
    assert_eq!(call(&app, from_peer("/read", "10.0.0.1:5000")).await.status, StatusCode::OK);
    let a = call(&app, from_peer("/ingest", "10.0.0.1:5001")).await;
    assert_eq!(a.status, StatusCode::TOO_MANY_REQUESTS);
    assert_eq!(a.headers[header::RETRY_AFTER], "100");
    assert_eq!(call(&app, from_peer("/read", "[::1]:5000")).await.status, StatusCode::OK);
}

#[test]
fn strip_and_decode_helpers() {
    let u: Uri = "/x?token=a&b=c&tok%65n=d".parse().unwrap();
    assert_eq!(strip_token_param(&u), "/x?b=c");
    let u: Uri = "/x?token=a".parse().unwrap();
    assert_eq!(strip_token_param(&u), "/x");
    assert_eq!(percent_decode("a+b%2Bc%zz%4"), b"a b+c%zz%4");
}

/// A real server on an ephemeral port with a WebSocket route wired the way the server should:
/// the handler echoes the [`BearerSubprotocol`] when there is one.
async fn ws_server(auth: Auth, echo_protocol: bool) -> (SocketAddr, tokio::task::JoinHandle<()>) {
    use axum::extract::ws::{Message, WebSocketUpgrade};
    use axum::response::IntoResponse;
    let handler = move |mut ws: WebSocketUpgrade, req: axum::http::Extensions| async move {
        if echo_protocol && let Some(p) = req.get::<BearerSubprotocol>() {
            ws.set_selected_protocol(p.0.clone());
        }
        let role = req.get::<Role>().copied();
        ws.on_upgrade(move |mut socket| async move {
            let _ = socket.send(Message::Text(format!("{role:?}").into())).await;
        })
        .into_response()
    };
    let app = Router::new().route("/ws", get(handler)).layer(from_fn_with_state(auth, require_read));
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let task = tokio::spawn(async move {
        axum::serve(listener, app.into_make_service_with_connect_info::<SocketAddr>()).await.unwrap();
    });
    (addr, task)
}

async fn ws_connect(
    url: String,
    protocols: Option<String>,
) -> Result<(String, Option<String>), tokio_tungstenite::tungstenite::Error> {
    use futures_util::StreamExt;
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let mut req = url.into_client_request().unwrap();
    if let Some(p) = protocols {
        req.headers_mut().insert(header::SEC_WEBSOCKET_PROTOCOL, p.parse().unwrap());
    }
    let (mut ws, res) = tokio_tungstenite::connect_async(req).await?;
    let chosen = res.headers().get(header::SEC_WEBSOCKET_PROTOCOL).map(|v| v.to_str().unwrap().to_string());
    let first = ws.next().await.unwrap()?.into_text()?.to_string();
    Ok((first, chosen))
}

#[tokio::test]
async fn websocket_tokens_over_a_real_socket() {
    let (addr, task) = ws_server(auth(RateLimit::default()), true).await;
    // subprotocol: the server selects the offered `bearer.<token>`, as browsers require
    let (first, chosen) = ws_connect(format!("ws://{addr}/ws"), Some(format!("bearer.{INGEST}"))).await.unwrap();
    assert_eq!((first.as_str(), chosen), ("Some(Ingest)", Some(format!("bearer.{INGEST}"))));
    // query parameter
    let (first, chosen) = ws_connect(format!("ws://{addr}/ws?token={READ}"), None).await.unwrap();
    assert_eq!((first.as_str(), chosen), ("Some(Read)", None));
    // wrong token: the upgrade is refused with 401
    let err = ws_connect(format!("ws://{addr}/ws?token=wrong-wrong-wrong-wrong"), None).await.unwrap_err();
    match err {
        tokio_tungstenite::tungstenite::Error::Http(res) => assert_eq!(res.status(), StatusCode::UNAUTHORIZED),
        e => panic!("expected an HTTP 401, got {e}"),
    }
    task.abort();

    // a handler that forgets the echo: the client (like a browser) drops the connection
    let (addr, task) = ws_server(auth(RateLimit::default()), false).await;
    let err = ws_connect(format!("ws://{addr}/ws"), Some(format!("bearer.{READ}"))).await.unwrap_err();
    assert!(matches!(err, tokio_tungstenite::tungstenite::Error::Protocol(_)), "{err}");
    task.abort();
}

#[tokio::test]
async fn websocket_frames_are_charged_to_the_callers_bucket() {
    let auth = auth(RateLimit { requests_per_s: 0.01, burst: 3, ..RateLimit::default() });
    let mut req = bearer("/read", READ);
    auth.authorize(Role::Read, &mut req, std::time::Instant::now()).unwrap();
    let caller = *req.extensions().get::<Caller>().unwrap();
    assert_eq!(caller.role, Role::Read);
    // the upgrade took one request of 3: two frames more, then the limit
    assert_eq!(auth.charge(&caller), Ok(()));
    assert_eq!(auth.charge(&caller), Ok(()));
    assert_eq!(auth.charge(&caller), Err(100));
    assert_eq!(call(&app(auth.clone()), bearer("/read", READ)).await.status, StatusCode::TOO_MANY_REQUESTS);

    let disabled =
        Auth::disabled_with_rate(RateLimit { requests_per_s: 0.01, burst: 1, ..RateLimit::default() }).unwrap();
    let mut req = from_peer("/read", "10.9.9.9:1");
    disabled.authorize(Role::Read, &mut req, std::time::Instant::now()).unwrap();
    let caller = *req.extensions().get::<Caller>().unwrap();
    assert_eq!(disabled.charge(&caller), Err(100), "same per-IP bucket as the upgrade");
}

#[tokio::test]
async fn nested_middlewares_check_once_and_charge_once() {
    let auth = auth(RateLimit { requests_per_s: 0.01, burst: 2, ..RateLimit::default() });
    let inner = Router::new().route("/x", get(echo)).layer(from_fn_with_state(auth.clone(), require_ingest));
    let app = inner.layer(from_fn_with_state(auth, require_read));
    // the outer layer strips the query token; the inner one must not then answer 401
    let a = call(&app, upgrade(format!("/x?token={INGEST}")).body(Body::empty()).unwrap()).await;
    assert_eq!((a.status, a.body.as_str()), (StatusCode::OK, "ingest /x -"));
    assert_eq!(call(&app, bearer("/x", INGEST)).await.status, StatusCode::OK, "second request of the burst of 2");
    assert_eq!(call(&app, bearer("/x", INGEST)).await.status, StatusCode::TOO_MANY_REQUESTS);
    // the inner layer still enforces its role
    assert_eq!(call(&app, bearer("/x", READ)).await.status, StatusCode::FORBIDDEN);
}
