//! The rendered text is checked line by line against the text exposition format 0.0.4 by a
//! small independent parser, and the endpoint is called through its router.

use std::collections::{BTreeMap, HashSet};

use axum::body::{Body, to_bytes};
use axum::http::{Request, StatusCode, header};
use tower::ServiceExt;

use super::*;

/// One sample: metric name, labels, value.
#[derive(Debug, Clone, PartialEq)]
struct Sample {
    name: String,
    labels: BTreeMap<String, String>,
    value: f64,
}

fn valid_name(s: &str) -> bool {
    let mut c = s.chars();
    c.next().is_some_and(|f| f.is_ascii_alphabetic() || f == '_' || f == ':')
        && c.all(|ch| ch.is_ascii_alphanumeric() || ch == '_' || ch == ':')
}

fn parse_value(s: &str) -> f64 {
    match s {
        "+Inf" => f64::INFINITY,
        "-Inf" => f64::NEG_INFINITY,
        "NaN" => f64::NAN,
        _ => s.parse().unwrap_or_else(|_| panic!("bad value {s:?}")),
    }
}

/// Parses the labels after `{` up to the closing `}`; returns them and the text after `}`.
fn parse_labels<'a>(body: &'a str, line: &str) -> (BTreeMap<String, String>, &'a str) {
    let mut labels = BTreeMap::new();
    let mut i = 0;
    loop {
        if body[i..].starts_with('}') {
            return (labels, &body[i + 1..]);
        }
        let eq = body[i..].find('=').unwrap_or_else(|| panic!("label without = in {line:?}")) + i;
        let key = &body[i..eq];
        assert!(valid_name(key) && !key.starts_with("__"), "bad label name {key:?} in {line:?}");
        assert!(body[eq + 1..].starts_with('"'), "label value must be quoted: {line:?}");
        let mut j = eq + 2;
        let mut value = String::new();
        loop {
            let c = body[j..].chars().next().unwrap_or_else(|| panic!("unterminated label value in {line:?}"));
            j += c.len_utf8();
            match c {
                '\\' => {
                    let e = body[j..].chars().next().unwrap_or_else(|| panic!("dangling escape in {line:?}"));
                    j += e.len_utf8();
                    match e {
                        '\\' => value.push('\\'),
                        '"' => value.push('"'),
                        'n' => value.push('\n'),
                        e => panic!("bad escape \\{e} in {line:?}"),
                    }
                }
                '"' => break,
                c => value.push(c),
            }
        }
        assert!(labels.insert(key.to_string(), value).is_none(), "duplicate label in {line:?}");
        if body[j..].starts_with(',') {
            i = j + 1;
        } else if body[j..].starts_with('}') {
            i = j;
        } else {
            panic!("expected , or }} after a label value in {line:?}");
        }
    }
}

/// Parses `name{a="x",b="y"} value [timestamp]`, undoing the label escapes.
fn parse_sample(line: &str) -> Sample {
    let name_end = line.find(['{', ' ']).unwrap_or_else(|| panic!("no value: {line:?}"));
    let name = &line[..name_end];
    assert!(valid_name(name), "bad metric name in {line:?}");
    let (labels, rest) = match line[name_end..].strip_prefix('{') {
        Some(body) => parse_labels(body, line),
        None => (BTreeMap::new(), &line[name_end..]),
    };
    let rest = rest.strip_prefix(' ').unwrap_or_else(|| panic!("expected a space before the value: {line:?}"));
    let mut words = rest.split(' ');
    let value = parse_value(words.next().unwrap());
    if let Some(ts) = words.next() {
        ts.parse::<i64>().unwrap_or_else(|_| panic!("bad timestamp in {line:?}"));
    }
    assert!(words.next().is_none(), "trailing text in {line:?}");
    Sample { name: name.to_string(), labels, value }
}

/// Checks the whole exposition; returns every sample.
fn parse_exposition(text: &str) -> Vec<Sample> {
    assert!(text.ends_with('\n'), "the exposition ends with a newline");
    let mut types: BTreeMap<String, String> = BTreeMap::new();
    let mut helped = HashSet::new();
    let mut finished = HashSet::new();
    let mut current: Option<String> = None;
    let mut samples = Vec::new();
    for line in text.lines() {
        if let Some(rest) = line.strip_prefix("# HELP ") {
            let (name, _) = rest.split_once(' ').unwrap_or((rest, ""));
            assert!(valid_name(name) && helped.insert(name.to_string()), "HELP twice or bad: {line:?}");
        } else if let Some(rest) = line.strip_prefix("# TYPE ") {
            let (name, kind) = rest.split_once(' ').unwrap();
            assert!(["counter", "gauge", "histogram", "summary", "untyped"].contains(&kind), "{line:?}");
            assert!(types.insert(name.to_string(), kind.to_string()).is_none(), "TYPE twice: {line:?}");
            if let Some(prev) = current.replace(name.to_string()) {
                finished.insert(prev);
            }
        } else {
            assert!(!line.starts_with('#') && !line.is_empty(), "unexpected line {line:?}");
            let s = parse_sample(line);
            let family = ["_bucket", "_sum", "_count"]
                .iter()
                .find_map(|suf| s.name.strip_suffix(suf).filter(|f| types.get(*f).is_some_and(|k| k == "histogram")))
                .unwrap_or(&s.name)
                .to_string();
            assert!(types.contains_key(&family), "sample before its TYPE: {line:?}");
            assert_eq!(current.as_deref(), Some(family.as_str()), "family not contiguous: {line:?}");
            assert!(!finished.contains(&family));
            samples.push(s);
        }
    }
    for (name, kind) in &types {
        if kind == "histogram" {
            check_histogram(name, &samples);
        }
    }
    samples
}

fn check_histogram(name: &str, samples: &[Sample]) {
    let buckets: Vec<&Sample> = samples.iter().filter(|s| s.name == format!("{name}_bucket")).collect();
    assert!(!buckets.is_empty(), "{name} has no buckets");
    let les: Vec<f64> = buckets.iter().map(|s| parse_value(&s.labels["le"])).collect();
    assert!(les.windows(2).all(|w| w[0] < w[1]), "{name}: le must increase: {les:?}");
    assert_eq!(*les.last().unwrap(), f64::INFINITY, "{name}: +Inf bucket last");
    assert!(buckets.windows(2).all(|w| w[0].value <= w[1].value), "{name}: buckets must be cumulative");
    let count = samples.iter().find(|s| s.name == format!("{name}_count")).unwrap().value;
    assert_eq!(buckets.last().unwrap().value, count, "{name}: +Inf bucket = count");
    assert!(samples.iter().any(|s| s.name == format!("{name}_sum")));
}

fn value(samples: &[Sample], name: &str, labels: &[(&str, &str)]) -> f64 {
    let want: BTreeMap<String, String> = labels.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
    samples
        .iter()
        .find(|s| s.name == name && s.labels == want)
        .unwrap_or_else(|| panic!("no sample {name}{labels:?}"))
        .value
}

#[test]
fn empty_metrics_render_valid_text() {
    let samples = parse_exposition(&Metrics::default().render());
    assert_eq!(value(&samples, "swarmloc_reports_accepted_total", &[]), 0.0);
    assert_eq!(value(&samples, "swarmloc_batch_commit_seconds_count", &[]), 0.0);
    assert!(value(&samples, "process_resident_memory_bytes", &[]) > 1e6);
}

#[test]
fn counters_gauges_and_histograms_move() {
    let m = Metrics::default();
    m.reports_accepted(500);
    m.reports_accepted(20);
    m.reports_rejected("validation", 3);
    m.reports_rejected("validation", 1);
    m.reports_rejected("too_late", 2);
    m.batch_committed(500, 0.003);
    m.batch_committed(20, 0.0004);
    m.batch_committed(1, 3.0);
    m.engine_queue_depth(42);
    m.engine_queue_depth(7);
    m.fixes_emitted(9);
    m.live_subscribers(1);
    m.live_subscribers(1);
    m.live_subscribers(-1);
    m.live_dropped(5);
    m.database_bytes(123_456);
    let now = 1_765_620_000.0;
    for i in 0..10 {
        m.node_heard("gs-a", now - 3.0 + f64::from(i) * 0.1);
    }
    m.node_heard_n(r#"odd "name"\x"#, 4, now - 1.0);

    let samples = parse_exposition(&m.render_at(now));
    assert_eq!(value(&samples, "swarmloc_reports_accepted_total", &[]), 520.0);
    assert_eq!(value(&samples, "swarmloc_reports_rejected_total", &[("reason", "validation")]), 4.0);
    assert_eq!(value(&samples, "swarmloc_reports_rejected_total", &[("reason", "too_late")]), 2.0);
    let c = "swarmloc_batch_commit_seconds";
    assert_eq!(value(&samples, &format!("{c}_bucket"), &[("le", "0.0005")]), 1.0);
    assert_eq!(value(&samples, &format!("{c}_bucket"), &[("le", "0.0025")]), 1.0);
    assert_eq!(value(&samples, &format!("{c}_bucket"), &[("le", "0.005")]), 2.0);
    assert_eq!(value(&samples, &format!("{c}_bucket"), &[("le", "2")]), 2.0);
    assert_eq!(value(&samples, &format!("{c}_bucket"), &[("le", "+Inf")]), 3.0);
    assert!((value(&samples, &format!("{c}_sum"), &[]) - 3.0034).abs() < 1e-12);
    assert_eq!(value(&samples, "swarmloc_batch_items_bucket", &[("le", "500")]), 3.0);
    assert_eq!(value(&samples, "swarmloc_batch_items_bucket", &[("le", "200")]), 2.0);
    assert_eq!(value(&samples, "swarmloc_batch_items_sum", &[]), 521.0);
    assert_eq!(value(&samples, "swarmloc_engine_queue_depth", &[]), 7.0);
    assert_eq!(value(&samples, "swarmloc_fixes_emitted_total", &[]), 9.0);
    assert_eq!(value(&samples, "swarmloc_live_subscribers", &[]), 1.0);
    assert_eq!(value(&samples, "swarmloc_live_dropped_total", &[]), 5.0);
    assert_eq!(value(&samples, "swarmloc_database_bytes", &[]), 123_456.0);
    assert_eq!(value(&samples, "swarmloc_node_reports_total", &[("node", "gs-a")]), 10.0);
    let last = value(&samples, "swarmloc_node_last_heard_timestamp_seconds", &[("node", "gs-a")]);
    assert!((last - (now - 2.1)).abs() < 1e-6, "{last}");
    let age = value(&samples, "swarmloc_node_last_heard_age_seconds", &[("node", "gs-a")]);
    assert!((age - 2.1).abs() < 1e-6, "{age}");
    // the escaped label parses back to the original name
    assert_eq!(value(&samples, "swarmloc_node_reports_total", &[("node", r#"odd "name"\x"#)]), 4.0);
    assert!(value(&samples, "swarmloc_node_report_rate", &[("node", "gs-a")]) >= 0.0);
}

#[test]
fn node_stats_for_the_nodes_endpoint() {
    let m = Metrics::default();
    m.node_heard("b", 10.0);
    m.node_heard("a", 12.0);
    m.node_heard("a", 11.0);
    let stats = m.node_stats();
    assert_eq!(
        stats.iter().map(|s| (s.node.as_str(), s.reports, s.last_heard_t)).collect::<Vec<_>>(),
        [("a", 2, Some(12.0)), ("b", 1, Some(10.0))]
    );
    assert_eq!(m.node_stat("a").unwrap().reports, 2);
}

#[test]
fn clones_share_state() {
    let m = Metrics::default();
    let c = m.clone();
    c.reports_accepted(3);
    assert!(m.render().contains("swarmloc_reports_accepted_total 3\n"));
}

#[test]
fn the_parser_rejects_bad_text() {
    for bad in [
        "x 1\n",                                             // no TYPE
        "# TYPE x counter\nx{a=\"1} 1\n",                    // unterminated
        "# TYPE x counter\nx{a=\"\\q\"} 1\n",                // bad escape
        "# TYPE x counter\nx 1\n# TYPE y gauge\ny 1\nx 2\n", // not contiguous
        "# TYPE h histogram\nh_bucket{le=\"1\"} 2\nh_bucket{le=\"+Inf\"} 1\nh_sum 1\nh_count 1\n",
    ] {
        assert!(std::panic::catch_unwind(|| parse_exposition(bad)).is_err(), "accepted {bad:?}");
    }
}

#[tokio::test]
async fn endpoint_serves_text_format() {
    let m = Metrics::default();
    let app = crate::server::metrics_router(m.clone());
    m.reports_accepted(11);
    let res = app.oneshot(Request::get("/metrics").body(Body::empty()).unwrap()).await.unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    assert!(res.headers()[header::CONTENT_TYPE].to_str().unwrap().starts_with("text/plain; version=0.0.4"));
    let body = String::from_utf8(to_bytes(res.into_body(), 1 << 20).await.unwrap().to_vec()).unwrap();
    let samples = parse_exposition(&body);
    assert_eq!(value(&samples, "swarmloc_reports_accepted_total", &[]), 11.0);
}

#[test]
fn a_node_without_a_finite_time_has_no_timestamp_or_age() {
    let m = Metrics::default();
    m.node_heard("n", f64::NAN);
    let samples = parse_exposition(&m.render());
    assert_eq!(value(&samples, "swarmloc_node_reports_total", &[("node", "n")]), 1.0);
    assert!(!samples.iter().any(|s| s.name.starts_with("swarmloc_node_last_heard")));
}
