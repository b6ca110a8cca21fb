//! The document parses, is OpenAPI 3, matches [`ROUTES`] both ways, and is internally consistent.

use std::collections::BTreeSet;

use axum::body::{Body, to_bytes};
use axum::http::{Request, StatusCode, header};
use tower::ServiceExt;

use super::*;

const METHODS: &[&str] = &["get", "put", "post", "delete", "patch", "head", "options", "trace"];

fn operations(doc: &Value) -> Vec<(String, String, Value)> {
    let mut ops = Vec::new();
    for (path, item) in doc["paths"].as_object().unwrap() {
        for (method, op) in item.as_object().unwrap() {
            assert!(METHODS.contains(&method.as_str()), "{path}: {method} is not an HTTP method");
            ops.push((method.to_uppercase(), path.clone(), op.clone()));
        }
    }
    ops
}

fn collect_refs(v: &Value, out: &mut Vec<String>) {
    match v {
        Value::Object(m) => {
            for (k, x) in m {
                if k == "$ref" {
                    out.push(x.as_str().unwrap().to_string());
                } else {
                    collect_refs(x, out);
                }
            }
        }
        Value::Array(a) => a.iter().for_each(|x| collect_refs(x, out)),
        _ => {}
    }
}

#[test]
fn document_parses_and_is_openapi_3() {
    let text = document().to_string();
    let doc: Value = serde_json::from_str(&text).unwrap();
    assert!(doc["openapi"].as_str().unwrap().starts_with("3."));
    assert_eq!(doc["info"]["version"], env!("CARGO_PKG_VERSION"));
    assert!(doc["info"]["title"].is_string());
    assert_eq!(doc["components"]["securitySchemes"]["bearerAuth"]["scheme"], "bearer");
}

#[test]
fn routes_and_document_match_both_ways() {
    let doc = document();
    let in_doc: BTreeSet<(String, String)> = operations(&doc).into_iter().map(|(m, p, _)| (m, p)).collect();
    let listed: BTreeSet<(String, String)> = ROUTES.iter().map(|(m, p)| (m.to_string(), p.to_string())).collect();
    assert_eq!(listed.len(), ROUTES.len(), "ROUTES has duplicates");
    assert_eq!(in_doc, listed);
    let with_roles: Vec<(&str, &str)> = ROUTE_ROLES.iter().map(|(m, p, _)| (*m, *p)).collect();
    assert_eq!(with_roles, ROUTES, "ROUTE_ROLES lists the same routes in the same order");
    for path in [
        "/api/v1/reports",
        "/api/v1/imu",
        "/api/v1/nodes/{node}",
        "/api/v1/nodes/{node}/positions",
        "/api/v1/nodes",
        "/api/v1/uavs",
        "/api/v1/uavs/{uav}/track",
        "/api/v1/live",
        "/api/v1/ingest",
        "/healthz",
        "/metrics",
        "/api/v1/openapi.json",
        "/",
    ] {
        assert!(listed.iter().any(|(_, p)| p == path), "API.md route {path} is missing");
    }
}

#[test]
fn every_reference_resolves() {
    let doc = document();
    let mut refs = Vec::new();
    collect_refs(&doc, &mut refs);
    assert!(refs.len() > 30, "{}", refs.len());
    for r in refs {
        let pointer = r.strip_prefix('#').unwrap_or_else(|| panic!("external ref {r}"));
        assert!(doc.pointer(pointer).is_some(), "dangling $ref {r}");
    }
}

#[test]
fn operations_are_complete() {
    let doc = document();
    let mut ids = BTreeSet::new();
    for (method, path, op) in operations(&doc) {
        let at = format!("{method} {path}");
        assert!(ids.insert(op["operationId"].as_str().unwrap().to_string()), "{at}: operationId reused");
        assert!(op["summary"].is_string() && op["description"].is_string(), "{at}");
        let responses = op["responses"].as_object().unwrap();
        assert!(responses.keys().any(|c| c.starts_with('2') || c == "101"), "{at}: no success answer");
        // path parameters declared
        for name in path.split('/').filter_map(|s| s.strip_prefix('{')?.strip_suffix('}')) {
            let declared = op["parameters"]
                .as_array()
                .is_some_and(|ps| ps.iter().any(|p| p["name"] == name && p["in"] == "path" && p["required"] == true));
            assert!(declared, "{at}: path parameter {name} not declared");
        }
        // security follows the role
        let role = ROUTE_ROLES.iter().find(|r| r.0 == method && r.1 == path).unwrap().2;
        match role {
            Some(r) => {
                assert_eq!(op["x-swarmloc-role"], r.as_str(), "{at}");
                assert!(op["security"].as_array().unwrap().iter().any(|s| s.get("bearerAuth").is_some()), "{at}");
                for code in ["401", "403", "429"] {
                    assert!(responses.contains_key(code), "{at}: no {code}");
                }
            }
            None => assert_eq!(op["security"], json!([]), "{at}"),
        }
        if op.get("requestBody").is_some() {
            for code in ["400", "413", "422"] {
                assert!(responses.contains_key(code), "{at}: a body route needs {code}");
            }
        }
    }
    let role = |m: &str, p: &str| ROUTE_ROLES.iter().find(|r| r.0 == m && r.1 == p).unwrap().2;
    assert_eq!(role("PUT", "/api/v1/nodes/{node}"), Some(Role::Admin));
    assert_eq!(role("POST", "/api/v1/reports"), Some(Role::Ingest));
    assert_eq!(role("GET", "/api/v1/ingest"), Some(Role::Ingest));
    assert_eq!(role("GET", "/api/v1/live"), Some(Role::Read));
}

#[test]
fn error_body_and_ingest_schemas_follow_api_md() {
    let doc = document();
    let s = &doc["components"]["schemas"];
    assert_eq!(s["Error"]["required"], json!(["error", "details"]));
    assert_eq!(s["RssiReport"]["required"], json!(["t", "uav", "node", "rssi_dbm"]));
    assert_eq!(s["RssiReport"]["properties"]["rssi_dbm"]["minimum"], -130);
    assert_eq!(s["ReportBatch"]["properties"]["reports"]["items"]["$ref"], "#/components/schemas/RssiReport");
    assert_eq!(s["Fix"]["properties"]["cov"]["minItems"], 6);
    assert!(doc["components"]["responses"]["TooManyRequests"]["headers"]["Retry-After"].is_object());
    let track = &doc["paths"]["/api/v1/uavs/{uav}/track"]["get"];
    let formats = track["parameters"].as_array().unwrap().iter().find(|p| p["name"] == "format").unwrap();
    assert_eq!(formats["schema"]["enum"], json!(["json", "csv", "geojson", "geojson-local", "gpx"]));
    assert_eq!(s["Fix"]["properties"]["vel_cov"]["minItems"], 6);
}

#[tokio::test]
async fn router_serves_the_document_and_the_viewer() {
    let res = router().oneshot(Request::get("/api/v1/openapi.json").body(Body::empty()).unwrap()).await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    assert_eq!(res.headers()[header::CONTENT_TYPE], "application/json");
    let body = to_bytes(res.into_body(), 1 << 22).await.unwrap();
    assert_eq!(serde_json::from_slice::<Value>(&body).unwrap(), document());

    let res = router().oneshot(Request::get("/api/v1/docs").body(Body::empty()).unwrap()).await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    assert!(res.headers()[header::CONTENT_TYPE].to_str().unwrap().starts_with("text/html"));
    let page = String::from_utf8(to_bytes(res.into_body(), 1 << 20).await.unwrap().to_vec()).unwrap();
    assert!(page.contains("fetch('openapi.json')"));
    assert!(!page.contains("http://") && !page.contains("https://"), "the viewer downloads nothing");
}
