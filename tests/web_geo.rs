//! The web map's geodesy (`static/geo.js`) is the server's (`estimation::geodesy`): the page's
//! modules, as the binary embeds them, run under Node.js and must reproduce the IOGP worked
//! examples to the millimetre, agree with the Rust conversion on a grid of points, recover the
//! origin from a fix exactly, and turn a fix's velocity into the arrow's displacement.
//!
//! Needs `node` (the browser tier needs it too; `.ci/run` has it). Without it the test says so
//! and passes only when `SWARMLOC_REQUIRE_NODE` is unset.

use std::process::Command;

use swarmloc::estimation::geodesy::{enu_to_wgs84, wgs84_to_enu};
use swarmloc::model::Origin;
use swarmloc::server::web;

fn node_available() -> bool {
    Command::new("node").arg("--version").output().is_ok_and(|o| o.status.success())
}

/// Run `script` (an ES module) next to the embedded static modules; its stdout as JSON.
fn run_js(script: &str) -> Option<serde_json::Value> {
    if !node_available() {
        assert!(std::env::var_os("SWARMLOC_REQUIRE_NODE").is_none(), "node is required but not found");
        eprintln!("SKIPPED: node (Node.js) is not installed; static/geo.js was not checked");
        return None;
    }
    let dir = tempfile::tempdir().unwrap();
    for a in web::ASSETS.iter().filter(|a| a.name.ends_with(".js")) {
        std::fs::write(dir.path().join(a.name), a.body).unwrap();
    }
    std::fs::write(dir.path().join("package.json"), r#"{"type": "module"}"#).unwrap();
    std::fs::write(dir.path().join("check.js"), script).unwrap();
    let out = Command::new("node").arg(dir.path().join("check.js")).output().unwrap();
    assert!(out.status.success(), "node failed: {}", String::from_utf8_lossy(&out.stderr));
    Some(serde_json::from_slice(&out.stdout).unwrap())
}

fn f(v: &serde_json::Value) -> f64 {
    v.as_f64().unwrap()
}

#[test]
fn the_map_uses_the_exact_wgs84_formulas() {
    let origins = [[52.2297, 21.0122, 110.0], [0.0, 0.0, 0.0], [-33.86, 151.21, 50.0], [64.1, -21.9, 30.0]];
    let points = [[1000.0, 0.0, 0.0], [0.0, 1000.0, 0.0], [-2500.0, 1800.0, 120.0], [15.0, -7.0, 3.0]];
    let script = format!(
        r#"
import {{ geodeticToEcef, ecefToGeodetic, enuToLatLon, latLonToEnu, originFromFix }} from './geo.js';
import {{ velocityArrow, ARROW_SECONDS }} from './map.js';
const dms = (d, m, s) => d + m / 60 + s / 3600;
const out = {{}};
out.ecef = geodeticToEcef(dms(53, 48, 33.82), dms(2, 7, 46.38), 73.0);
out.back = ecefToGeodetic([3771793.968, 140253.342, 5124304.349]);
out.topo = latLonToEnu({{ lat: 55, lon: 5, alt: 200 }}, dms(53, 48, 33.82), dms(2, 7, 46.38), 73.0);
const origins = {origins:?}.map(([lat, lon, alt]) => ({{ lat, lon, alt }}));
const points = {points:?};
out.grid = origins.map((o) => points.map(([x, y, z]) => enuToLatLon(o, x, y, z)));
out.origin = origins.map((o) => {{
  const [x, y, z] = points[2];
  const g = enuToLatLon(o, x, y, z);
  return originFromFix({{ x, y, z, lat: g.lat, lon: g.lon, alt: g.alt }});
}});
out.arrow = velocityArrow([2, -1, 0.5]);
out.noArrow = [velocityArrow(null), velocityArrow([1, NaN, 0])];
out.seconds = ARROW_SECONDS;
console.log(JSON.stringify(out));
"#
    );
    let Some(v) = run_js(&script) else { return };
    // IOGP 7-2 examples (EPSG 9602 and 9836), as in src/estimation/geodesy.rs.
    for (k, want) in [3_771_793.968, 140_253.342, 5_124_304.349].iter().enumerate() {
        assert!((f(&v["ecef"][k]) - want).abs() < 0.5e-3, "{}", v["ecef"]);
    }
    assert!((f(&v["back"]["alt"]) - 73.0).abs() < 1e-3, "{}", v["back"]);
    for (k, want) in [-189_013.869, -128_642.040, -4_220.171].iter().enumerate() {
        assert!((f(&v["topo"][k]) - want).abs() < 1e-3, "{}", v["topo"]);
    }
    // The same numbers as the server's conversion, everywhere on the grid (1e-9° ≈ 0.1 mm).
    for (i, &[lat, lon, alt]) in origins.iter().enumerate() {
        let o = Origin { lat, lon, alt };
        for (j, p) in points.iter().enumerate() {
            let (la, lo, h) = enu_to_wgs84(&o, *p);
            let g = &v["grid"][i][j];
            assert!((f(&g["lat"]) - la).abs() < 1e-9 && (f(&g["lon"]) - lo).abs() < 1e-9, "{g} vs {la},{lo}");
            assert!((f(&g["alt"]) - h).abs() < 1e-4, "{g} vs {h}");
        }
        // The origin recovered from one fix is the origin (to 1e-9° and 0.1 mm).
        let r = &v["origin"][i];
        assert!((f(&r["lat"]) - lat).abs() < 1e-9 && (f(&r["lon"]) - lon).abs() < 1e-9, "{r}");
        assert!((f(&r["alt"]) - alt).abs() < 1e-4, "{r}");
        let back = wgs84_to_enu(&o, f(&v["grid"][i][2]["lat"]), f(&v["grid"][i][2]["lon"]), f(&v["grid"][i][2]["alt"]));
        assert!((back[0] - points[2][0]).abs() < 1e-4, "{back:?}");
    }
    // The arrow: east and north displacement over ARROW_SECONDS; none without a velocity.
    let s = f(&v["seconds"]);
    assert!(s > 0.0);
    assert_eq!((f(&v["arrow"]["dx"]), f(&v["arrow"]["dy"])), (2.0 * s, -s));
    assert!(v["noArrow"][0].is_null() && v["noArrow"][1].is_null(), "{}", v["noArrow"]);
}
