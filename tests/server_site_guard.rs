//! Tokenless mode against web pages (issue 9 item 8), on a real server: a cross-site `text/plain`
//! (or form, or untyped) POST is 415 and stores nothing; a foreign `Origin` on a POST or a
//! WebSocket upgrade is 403; a `Host` that is not a name of the server (DNS rebinding) is 421;
//! the built-in web map (same origin), clients that send no Origin, `--allowed-hosts` and
//! `--allowed-origins` keep working; with tokens the Host and Origin checks are off.

mod server_support;

use serde_json::{Value, json};
use server_support::*;
use swarmloc::server::auth::{Auth, RateLimit, Role};
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

const ADMIN: &str = "admin-token-0123456789abcdef";

fn report_body() -> String {
    json!({"reports": [{"t": now() - 1.0, "uav": "u1", "node": "gs-a", "rssi_dbm": -60}]}).to_string()
}

async fn ws_status(s: &TestServer, path: &str, origin: Option<&str>, host: Option<&str>) -> u16 {
    let mut req = s.ws_url(path).into_client_request().unwrap();
    if let Some(o) = origin {
        req.headers_mut().insert("origin", o.parse().unwrap());
    }
    if let Some(h) = host {
        req.headers_mut().insert("host", h.parse().unwrap());
    }
    match tokio_tungstenite::connect_async(req).await {
        Ok((_ws, resp)) => resp.status().as_u16(),
        Err(tokio_tungstenite::tungstenite::Error::Http(resp)) => resp.status().as_u16(),
        Err(e) => panic!("{path}: {e}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cross_site_requests_are_refused_without_tokens() {
    let s = TestServer::start(|c| {
        c.allowed_hosts = vec!["ops.example".into()];
        c.allowed_origins = vec!["https://dash.example".into()];
    })
    .await;
    assert_eq!(s.put_node("gs-a", &json!({"x": 0, "y": 0, "z": 1})).await.0, 200);
    let url = s.url("/api/v1/reports");
    let own = format!("http://{}", s.addr);

    // The body a cross-site form or fetch can send without a preflight: not JSON by type.
    for ct in [Some("text/plain"), Some("application/x-www-form-urlencoded"), Some("multipart/form-data"), None] {
        let mut r = s.client.post(&url).body(report_body());
        if let Some(ct) = ct {
            r = r.header("content-type", ct);
        }
        let r = r.send().await.unwrap();
        assert_eq!(r.status(), 415, "{ct:?}");
        let b: Value = r.json().await.unwrap();
        assert!(b["error"].as_str().unwrap().contains("application/json"), "{b}");
    }
    let r = s.client.put(s.url("/api/v1/nodes/gs-b")).header("content-type", "text/plain").body("{}").send().await;
    assert_eq!(r.unwrap().status(), 415, "PUT too");
    // With a foreign Origin (what a browser adds), refused before anything else.
    let r = s
        .client
        .post(&url)
        .header("origin", "http://evil.example")
        .header("content-type", "text/plain")
        .body(report_body())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 403);
    let b: Value = r.json().await.unwrap();
    assert_eq!(b["details"][0]["field"], "Origin", "{b}");
    let r = s.client.post(&url).header("origin", "null").header("content-type", "application/json").body(report_body());
    assert_eq!(r.send().await.unwrap().status(), 403, "an opaque origin");
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM rssi").await, 0, "nothing stored by a refused request");

    // Allowed: no Origin (curl, load, demo), the server's own origin, a listed one.
    let json_post = |origin: Option<&str>| {
        let mut r = s.client.post(&url).header("content-type", "application/json; charset=utf-8").body(report_body());
        if let Some(o) = origin {
            r = r.header("origin", o);
        }
        r.send()
    };
    assert_eq!(json_post(None).await.unwrap().status(), 200);
    assert_eq!(json_post(Some(&own)).await.unwrap().status(), 200);
    assert_eq!(json_post(Some("https://dash.example")).await.unwrap().status(), 200);

    // WebSockets: a foreign Origin is refused on both endpoints; the map's own origin is not.
    for path in ["/api/v1/ingest", "/api/v1/live"] {
        assert_eq!(ws_status(&s, path, Some("http://evil.example"), None).await, 403, "{path}");
        assert_eq!(ws_status(&s, path, Some(&own), None).await, 101, "{path}");
        assert_eq!(ws_status(&s, path, None, None).await, 101, "{path}");
    }
    assert_eq!(ws_status(&s, "/api/v1/ingest", Some("https://dash.example"), None).await, 101);

    // DNS rebinding: the page's name in Host.
    let port = s.addr.port();
    let get = |host: String, path: &'static str| s.client.get(s.url(path)).header("host", host).send();
    let r = get(format!("evil.example:{port}"), "/api/v1/nodes").await.unwrap();
    assert_eq!(r.status(), 421);
    let b: Value = r.json().await.unwrap();
    assert_eq!(b["details"][0]["field"], "Host", "{b}");
    assert!(b["error"].as_str().unwrap().contains("--allowed-hosts"), "{b}");
    assert_eq!(get(format!("evil.example:{port}"), "/").await.unwrap().status(), 421, "the map too");
    assert_eq!(ws_status(&s, "/api/v1/live", None, Some(&format!("evil.example:{port}"))).await, 421);
    for host in [format!("localhost:{port}"), format!("127.0.0.1:{port}"), format!("ops.example:{port}")] {
        assert_eq!(get(host.clone(), "/api/v1/nodes").await.unwrap().status(), 200, "{host}");
    }

    // The built-in web map: its page, modules and API calls, all same-origin.
    for path in ["/", "/static/app.js", "/static/api.js", "/api/v1/nodes", "/api/v1/uavs"] {
        let r = s.client.get(s.url(path)).header("origin", &own).send().await.unwrap();
        assert_eq!(r.status(), 200, "{path}");
    }
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_tokens_host_and_origin_are_not_checked() {
    let auth = Auth::from_tokens(vec![(Role::Admin, ADMIN.into())], RateLimit::default()).unwrap();
    let s = TestServer::start(move |c| c.auth = auth).await;
    let r = s.client.get(s.url("/api/v1/nodes")).header("host", "dash.example").bearer_auth(ADMIN).send().await;
    assert_eq!(r.unwrap().status(), 200);
    let r = s
        .client
        .put(s.url("/api/v1/nodes/gs-a"))
        .header("origin", "https://dash.example")
        .header("content-type", "application/json")
        .bearer_auth(ADMIN)
        .body(r#"{"x": 0, "y": 0, "z": 1}"#)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    // The content type is required in every mode.
    let r = s.client.put(s.url("/api/v1/nodes/gs-a")).bearer_auth(ADMIN).body(r#"{"x": 0, "y": 0, "z": 1}"#).send();
    assert_eq!(r.await.unwrap().status(), 415);
    s.stop().await;
}
