//! The document parses, is OpenAPI 3.1, matches [`ROUTES`] both ways, is internally consistent,
//! follows the server's configuration, and states the validation's own bounds.

use std::collections::BTreeSet;

use axum::body::{Body, to_bytes};
use axum::http::{Request, StatusCode, header};
use tower::ServiceExt;

use super::*;
use crate::model::{GAMMA_MAX, ID_PATTERN, MAX_COORD_M, MAX_ID_CHARS, RSSI_MAX_DBM, RSSI_MIN_DBM, check_id};

const METHODS: &[&str] = &["get", "put", "post", "delete", "patch", "head", "options", "trace"];

fn cfg(tokens: bool, origin: bool) -> DocConfig {
    DocConfig {
        tokens,
        origin,
        site_radius_m: 5_000.0,
        future_margin_s: 5.0,
        max_age_s: 3600.0,
        max_body_bytes: 1 << 22,
    }
}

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
fn document_parses_and_is_openapi_3_1() {
    let text = document(&cfg(false, false)).to_string();
    let doc: Value = serde_json::from_str(&text).unwrap();
    assert_eq!(doc["openapi"], "3.1.0");
    assert_eq!(doc["info"]["version"], env!("CARGO_PKG_VERSION"));
    assert!(doc["info"]["title"].is_string());
    assert_eq!(doc["components"]["securitySchemes"]["bearerAuth"]["scheme"], "bearer");
    assert_eq!(doc["x-swarmloc-beyond-schema-reasons"], json!(BEYOND_SCHEMA_REASONS));
}

#[test]
fn routes_and_document_match_both_ways() {
    let doc = document(&cfg(true, true));
    let in_doc: BTreeSet<(String, String)> = operations(&doc).into_iter().map(|(m, p, _)| (m, p)).collect();
    let listed: BTreeSet<(String, String)> = ROUTES.iter().map(|(m, p)| (m.to_string(), p.to_string())).collect();
    assert_eq!(listed.len(), ROUTES.len(), "ROUTES has duplicates");
    assert_eq!(in_doc, listed);
    let with_roles: Vec<(&str, &str)> = ROUTE_ROLES.iter().map(|(m, p, _)| (*m, *p)).collect();
    assert_eq!(with_roles, ROUTES, "ROUTE_ROLES lists the same routes in the same order");
}

#[test]
fn every_reference_resolves() {
    for c in [cfg(false, false), cfg(true, true)] {
        let doc = document(&c);
        let mut refs = Vec::new();
        collect_refs(&doc, &mut refs);
        assert!(refs.len() > 30, "{}", refs.len());
        for r in refs {
            let pointer = r.strip_prefix('#').unwrap_or_else(|| panic!("external ref {r}"));
            assert!(doc.pointer(pointer).is_some(), "dangling $ref {r}");
        }
    }
}

#[test]
fn operations_are_complete_and_security_follows_the_configuration() {
    for tokens in [false, true] {
        let doc = document(&cfg(tokens, false));
        let mut ids = BTreeSet::new();
        for (method, path, op) in operations(&doc) {
            let at = format!("{method} {path} (tokens {tokens})");
            assert!(ids.insert(op["operationId"].as_str().unwrap().to_string()), "{at}: operationId reused");
            assert!(op["summary"].is_string() && op["description"].is_string(), "{at}");
            assert!(op.get("parameters").is_none_or(Value::is_array), "{at}: parameters must be a list");
            let responses = op["responses"].as_object().unwrap();
            assert!(responses.keys().any(|c| c.starts_with('2') || c == "101"), "{at}: no success answer");
            for name in path.split('/').filter_map(|s| s.strip_prefix('{')?.strip_suffix('}')) {
                let declared = op["parameters"].as_array().is_some_and(|ps| {
                    ps.iter().any(|p| p["name"] == name && p["in"] == "path" && p["required"] == true)
                });
                assert!(declared, "{at}: path parameter {name} not declared");
            }
            let role = ROUTE_ROLES.iter().find(|r| r.0 == method && r.1 == path).unwrap().2;
            assert_eq!(op["x-swarmloc-role"], json!(role.map(Role::as_str)), "{at}");
            match (role, tokens) {
                (Some(_), true) => {
                    assert!(op["security"].as_array().unwrap().iter().any(|s| s.get("bearerAuth").is_some()), "{at}");
                    for code in ["401", "403", "429"] {
                        assert!(responses.contains_key(code), "{at}: no {code}");
                    }
                }
                (Some(_), false) => {
                    assert_eq!(op["security"], json!([]), "{at}: a tokenless server requires no token");
                    assert!(!responses.contains_key("401") && responses.contains_key("429"), "{at}");
                }
                (None, _) => assert_eq!(op["security"], json!([]), "{at}"),
            }
            if op.get("requestBody").is_some() {
                for code in ["400", "413", "415", "422"] {
                    assert!(responses.contains_key(code), "{at}: a body route needs {code}");
                }
            }
        }
    }
}

/// The bounds of the document are the validation's constants, read from the types.
#[test]
fn schemas_state_the_validation_bounds() {
    let doc = document(&cfg(false, false));
    let s = &doc["components"]["schemas"];
    let report = &s["RssiReport"];
    assert_eq!(report["required"], json!(["t", "uav", "node", "rssi_dbm"]));
    assert_eq!(report["properties"]["rssi_dbm"]["minimum"].as_f64(), Some(RSSI_MIN_DBM));
    assert_eq!(report["properties"]["rssi_dbm"]["maximum"].as_f64(), Some(RSSI_MAX_DBM));
    for id in [&report["properties"]["uav"], &report["properties"]["node"], &s["ImuSample"]["properties"]["uav"]] {
        assert_eq!(id["maxLength"], json!(MAX_ID_CHARS));
        assert_eq!(id["pattern"], json!(ID_PATTERN));
    }
    assert_eq!(report["properties"]["node"]["x-swarmloc-declared-node"], true);
    assert_eq!(
        report["properties"]["t"]["x-swarmloc-time-window"],
        json!({"future_margin_s": 5.0, "max_age_s": 3600.0})
    );
    assert_eq!(s["ReportBatch"]["properties"]["reports"]["items"]["$ref"], "#/components/schemas/RssiReport");
    assert_eq!(s["ReportBatch"]["then"]["required"], json!(["until"]), "quiet needs until");
    let decl = &s["NodeDeclaration"]["allOf"];
    assert_eq!(decl[0]["properties"]["gamma"]["exclusiveMinimum"].as_f64(), Some(0.0));
    assert_eq!(decl[0]["properties"]["gamma"]["maximum"].as_f64(), Some(GAMMA_MAX));
    assert_eq!(decl[0]["properties"]["p0_dbm"]["minimum"].as_f64(), Some(RSSI_MIN_DBM));
    let branches: Vec<&str> =
        decl[1]["anyOf"].as_array().unwrap().iter().map(|b| b["title"].as_str().unwrap()).collect();
    assert_eq!(branches, ["fixed", "moving", "wgs84"], "which fields go together");
    let x = &decl[0]["properties"]["x"];
    assert_eq!((x["minimum"].as_f64(), x["maximum"].as_f64()), (Some(-MAX_COORD_M), Some(MAX_COORD_M)));
    assert_eq!(x["x-swarmloc-site"], json!({"radius_m": 5000.0, "center": "nodes-median"}));
    assert_eq!(s["Fix"]["properties"]["cov"]["minItems"], 6);
    assert_eq!(s["Fix"]["properties"]["vel_cov"]["minItems"], 6);
    let methods: Vec<&str> = crate::engine::MethodKind::ALL.iter().map(|m| m.name()).collect();
    assert_eq!(s["Fix"]["properties"]["method"]["enum"], json!(methods));
    assert_eq!(s["UavConfig"]["required"], json!(["mavlink_sysid"]));
    assert!(doc["components"]["responses"]["TooManyRequests"]["headers"]["Retry-After"].is_object());
    let track = &doc["paths"]["/api/v1/uavs/{uav}/track"]["get"];
    let formats = track["parameters"].as_array().unwrap().iter().find(|p| p["name"] == "format").unwrap();
    assert_eq!(formats["schema"]["enum"], json!(crate::server::read::TRACK_FORMATS));
}

/// With an origin, the site's centre is (0, 0, 0): its radius bounds every coordinate.
#[test]
fn an_origin_bounds_the_coordinates_by_the_site_radius() {
    let doc = document(&cfg(false, true));
    let gps = &doc["components"]["schemas"]["GpsFix"]["properties"];
    for k in ["x", "y", "z"] {
        assert_eq!(gps[k]["minimum"].as_f64(), Some(-5000.0), "{k}");
        assert_eq!(gps[k]["maximum"].as_f64(), Some(5000.0), "{k}");
        assert_eq!(gps[k]["x-swarmloc-site"]["center"], "origin");
    }
}

/// `ID_PATTERN` says what `check_id` says, string by string.
#[test]
fn the_id_pattern_is_the_id_rule() {
    // ECMA-262 `\uXXXX` escapes are the regex crate's too.
    let re = regex::Regex::new(ID_PATTERN).unwrap();
    let long = "x".repeat(MAX_ID_CHARS);
    let cases = [
        "gs-a",
        "a",
        "uav 1",
        " u1",
        "u1 ",
        "u\u{3000}",
        "\u{a0}u",
        "a,b",
        "a\"b",
        "a\tb",
        "a\u{7f}b",
        "a\u{85}b",
        "a\u{9f}",
        "é",
        "ü ü",
        "🚁",
        "a\u{2028}",
        "\u{feff}a",
        "a\nb",
        "",
        long.as_str(),
    ];
    for id in cases {
        // The length is maxLength's; the pattern is every other rule.
        let by_schema = re.is_match(id) && id.chars().count() <= MAX_ID_CHARS;
        assert_eq!(by_schema, check_id(id).is_ok(), "{id:?}: pattern and check_id disagree");
    }
    for c in (0..0x3100u32).filter_map(char::from_u32) {
        for id in [format!("a{c}b"), format!("{c}"), format!("{c}a"), format!("a{c}")] {
            assert_eq!(re.is_match(&id), check_id(&id).is_ok(), "{id:?} (U+{:04X})", c as u32);
        }
    }
}

#[tokio::test]
async fn router_serves_the_document_and_the_viewer() {
    let c = cfg(true, false);
    let res = router(&c).oneshot(Request::get("/api/v1/openapi.json").body(Body::empty()).unwrap()).await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    assert_eq!(res.headers()[header::CONTENT_TYPE], "application/json");
    let body = to_bytes(res.into_body(), 1 << 22).await.unwrap();
    assert_eq!(serde_json::from_slice::<Value>(&body).unwrap(), document(&c));

    let res = router(&c).oneshot(Request::get("/api/v1/docs").body(Body::empty()).unwrap()).await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    assert!(res.headers()[header::CONTENT_TYPE].to_str().unwrap().starts_with("text/html"));
    let page = String::from_utf8(to_bytes(res.into_body(), 1 << 20).await.unwrap().to_vec()).unwrap();
    assert!(page.contains("fetch('openapi.json')"));
    assert!(!page.contains("http://") && !page.contains("https://"), "the viewer downloads nothing");
}
