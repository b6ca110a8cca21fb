//! Geodesy and velocity on a real server (issue 11 items 3 and 4): nodes declared by latitude and
//! longitude land where the WGS84 conversion puts them (and are refused, naming the field, without
//! an origin); GeoJSON is RFC 7946 WGS84 with `coordTimes` (a 422 without an origin, the local
//! variant on request); GPX; every fix of `tight` carries its ENU velocity and covariance (in the
//! database, the JSON, CSV and GeoJSON tracks and the live latest fix), close to the simulated
//! truth's; a range method leaves it null.

mod server_support;

use std::time::Duration;

use serde_json::{Value, json};
use server_support::*;
use swarmloc::engine::MethodKind;
use swarmloc::estimation::geodesy::{enu_to_wgs84, wgs84_to_enu};
use swarmloc::model::Origin;

const ORIGIN: Origin = Origin { lat: 52.2297, lon: 21.0122, alt: 110.0 };

async fn get_text(s: &TestServer, path: &str) -> (u16, String, String) {
    let r = s.client.get(s.url(path)).send().await.unwrap();
    let status = r.status().as_u16();
    let ct = r.headers().get("content-type").map(|v| v.to_str().unwrap().to_owned()).unwrap_or_default();
    (status, ct, r.text().await.unwrap())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn nodes_by_latitude_and_longitude() {
    let s = TestServer::start(|c| c.origin = Some(ORIGIN)).await;
    // A node 1 km east and 500 m north of the origin, 30 m above it, given in WGS84.
    let (lat, lon, alt) = enu_to_wgs84(&ORIGIN, [1000.0, 500.0, 30.0]);
    let (st, b) = s.put_node("gs-geo", &json!({"lat": lat, "lon": lon, "alt": alt, "p0_dbm": -40, "gamma": 2})).await;
    assert_eq!(st, 200, "{b}");
    let nodes = s.get("/api/v1/nodes").await;
    let n = nodes.as_array().unwrap().iter().find(|n| n["node"] == "gs-geo").unwrap();
    for (k, want) in ["x", "y", "z"].iter().zip([1000.0, 500.0, 30.0]) {
        let got = n[k].as_f64().unwrap();
        assert!((got - want).abs() < 1e-6, "{k}: {got} vs {want}: {n}");
    }

    // Both kinds at once, a missing altitude, an impossible latitude: 422 naming the field.
    let (st, b) = s.put_node("gs-x", &json!({"x": 1, "y": 2, "z": 3, "lat": lat, "lon": lon, "alt": alt})).await;
    assert_eq!((st, b["details"][0]["field"].as_str()), (422, Some("lat")), "{b}");
    let (st, b) = s.put_node("gs-x", &json!({"lat": lat, "lon": lon})).await;
    assert_eq!((st, b["details"][0]["field"].as_str()), (422, Some("alt")), "{b}");
    let (st, b) = s.put_node("gs-x", &json!({"lat": 95.0, "lon": lon, "alt": 0})).await;
    assert_eq!((st, b["details"][0]["field"].as_str()), (422, Some("lat")), "{b}");
    // Far away in WGS84 is far away in ENU: the site radius (100 km) applies.
    let (st, b) = s.put_node("gs-x", &json!({"lat": 48.85, "lon": 2.35, "alt": 0})).await;
    assert_eq!(st, 422, "{b}");
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM nodes WHERE name = 'gs-x'").await, 0);
    s.stop().await;

    // Without an origin a latitude cannot be placed: a clear 422, nothing stored.
    let s = TestServer::start(|_| {}).await;
    let (st, b) = s.put_node("gs-geo", &json!({"lat": lat, "lon": lon, "alt": alt})).await;
    assert_eq!(st, 422, "{b}");
    assert_eq!(b["details"][0]["field"], "lat", "{b}");
    assert!(b["details"][0]["problem"].as_str().unwrap().contains("--origin"), "{b}");
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM nodes").await, 0);
    s.stop().await;
}

/// Post `tr` and wait until `uav` has at least `n` stored fixes.
async fn fly(s: &TestServer, tr: &swarmloc::trace::Trace, n: i64) {
    declare_nodes(s, tr).await;
    for (path, body) in bodies(tr, 0.5) {
        let (st, b) = s.post(&path, &body).await;
        assert_eq!(st, 200, "{path}: {b}");
    }
    wait_for("fixes", Duration::from_secs(30), || async {
        (s.db_scalar("SELECT COUNT(*) FROM fixes").await >= n).then_some(())
    })
    .await;
}

/// The true ENU velocity of UAV `id` at `t` (central difference of the truth track).
fn true_velocity(tr: &swarmloc::trace::Trace, id: u32, t: f64) -> Option<[f64; 3]> {
    let rows: Vec<_> = tr.truth.iter().filter(|r| r.id == id).collect();
    let k = rows.iter().position(|r| r.t >= t)?;
    let (a, b) = (rows.get(k.checked_sub(1)?)?, rows.get(k + 1)?);
    let dt = b.t - a.t;
    Some([(b.pos[0] - a.pos[0]) / dt, (b.pos[1] - a.pos[1]) / dt, (b.pos[2] - a.pos[2]) / dt])
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tracks_in_wgs84_and_velocity_in_every_tight_fix() {
    let s = TestServer::start(|c| c.origin = Some(ORIGIN)).await;
    let tr = flight(1, 40.0, 7);
    let uav = tr.uavs[0].clone();
    fly(&s, &tr, 200).await;

    // JSON: every fix of tight has a finite velocity and a positive definite covariance.
    let fixes = s.get(&format!("/api/v1/uavs/{uav}/track")).await;
    let fixes = fixes.as_array().unwrap();
    assert!(fixes.len() >= 200, "{}", fixes.len());
    // The engine goes on storing fixes: every format below asks for the same time span.
    let to = fixes.last().unwrap()["t"].as_f64().unwrap();
    let mut errs = Vec::new();
    let mut nees = Vec::new();
    for f in fixes {
        assert_eq!(f["method"], "tight");
        let v: Vec<f64> = f["vel"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
        let c: Vec<f64> = f["vel_cov"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
        assert!(c[0] > 0.0 && c[1] > 0.0 && c[2] > 0.0 && c[3] * c[3] < c[0] * c[1], "{f}");
        let t = f["t"].as_f64().unwrap();
        // The second half of the flight: the filter has converged.
        if t > fixes[0]["t"].as_f64().unwrap() + 20.0
            && let Some(tv) = true_velocity(&tr, 0, t)
        {
            let (ex, ey) = (v[0] - tv[0], v[1] - tv[1]);
            errs.push(ex.hypot(ey));
            // Horizontal NEES with the 2×2 block.
            let det = c[0] * c[1] - c[3] * c[3];
            nees.push((c[1] * ex * ex - 2.0 * c[3] * ex * ey + c[0] * ey * ey) / det);
        }
        // lat/lon/alt are the WGS84 conversion of x, y, z.
        let enu =
            wgs84_to_enu(&ORIGIN, f["lat"].as_f64().unwrap(), f["lon"].as_f64().unwrap(), f["alt"].as_f64().unwrap());
        for (k, ax) in ["x", "y", "z"].iter().enumerate() {
            assert!((enu[k] - f[ax].as_f64().unwrap()).abs() < 1e-6, "{f}");
        }
    }
    errs.sort_by(f64::total_cmp);
    let median = errs[errs.len() / 2];
    nees.sort_by(f64::total_cmp);
    let nees_median = nees[nees.len() / 2];
    eprintln!(
        "velocity error median {median:.3} m/s over {} fixes; horizontal NEES median {nees_median:.2}",
        errs.len()
    );
    // The simulated UAV flies at a few m/s with an IMU: its velocity is known to well under 1 m/s.
    assert!(median < 0.5, "median horizontal velocity error {median} m/s");
    // χ²₂'s median is 1.39: a consistent covariance is neither far too small nor far too large.
    assert!(nees_median > 0.05 && nees_median < 10.0, "NEES median {nees_median}");
    // Stored: the database has the velocity columns filled.
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM fixes WHERE vx IS NULL OR svyz IS NULL").await, 0);

    // The latest fix (GET /api/v1/uavs) carries it too.
    let latest = s.get("/api/v1/uavs").await;
    assert!(latest[0]["vel"].is_array() && latest[0]["vel_cov"].is_array(), "{latest}");

    // CSV: the velocity columns after lat, lon, alt.
    let (st, _, csv) = get_text(&s, &format!("/api/v1/uavs/{uav}/track?format=csv&to={to}")).await;
    assert_eq!(st, 200);
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(&header[14..], ["lat", "lon", "alt", "vx", "vy", "vz", "svxx", "svyy", "svzz", "svxy", "svxz", "svyz"]);
    let row: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(row.len(), header.len());
    assert_eq!(row[17].parse::<f64>().unwrap(), fixes[0]["vel"][0].as_f64().unwrap());

    // GeoJSON: RFC 7946 [lon, lat, alt], ISO 8601 coordTimes, one per coordinate.
    let (st, ct, body) = get_text(&s, &format!("/api/v1/uavs/{uav}/track?format=geojson&to={to}")).await;
    assert_eq!((st, ct.as_str()), (200, "application/geo+json"));
    let g: Value = serde_json::from_str(&body).unwrap();
    let feat = &g["features"][0];
    let coords = feat["geometry"]["coordinates"].as_array().unwrap();
    let times = feat["properties"]["coordTimes"].as_array().unwrap();
    assert_eq!((coords.len(), times.len()), (fixes.len(), fixes.len()));
    assert_eq!(coords[0][0].as_f64(), fixes[0]["lon"].as_f64());
    assert_eq!(coords[0][1].as_f64(), fixes[0]["lat"].as_f64());
    assert_eq!(feat["properties"]["crs"], "wgs84");
    let t0 = fixes[0]["t"].as_f64().unwrap();
    let iso = times[0].as_str().unwrap();
    assert!(iso.ends_with('Z') && iso.len() == 24, "{iso}");
    let secs_of_day = (t0 * 1000.0).round() / 1000.0 % 86_400.0;
    let hms: Vec<f64> = iso[11..23].split(':').map(|x| x.parse().unwrap()).collect();
    assert!((hms[0] * 3600.0 + hms[1] * 60.0 + hms[2] - secs_of_day).abs() < 1e-6, "{iso} vs {t0}");

    // GPX 1.1: a trkpt per fix with the same latitude and longitude, ele and time.
    let (st, ct, gpx) = get_text(&s, &format!("/api/v1/uavs/{uav}/track?format=gpx&to={to}")).await;
    assert_eq!((st, ct.as_str()), (200, "application/gpx+xml"));
    assert!(gpx.starts_with("<?xml") && gpx.contains("<gpx version=\"1.1\""), "{}", &gpx[..200]);
    let pts: Vec<&str> = gpx.lines().filter(|l| l.trim_start().starts_with("<trkpt")).collect();
    assert_eq!(pts.len(), fixes.len());
    let attr = |l: &str, name: &str| -> f64 {
        let i = l.find(&format!("{name}=\"")).unwrap() + name.len() + 2;
        l[i..i + l[i..].find('"').unwrap()].parse().unwrap()
    };
    assert!((attr(pts[0], "lat") - fixes[0]["lat"].as_f64().unwrap()).abs() < 1e-9);
    assert!((attr(pts[0], "lon") - fixes[0]["lon"].as_f64().unwrap()).abs() < 1e-9);
    assert!(pts[0].contains(&format!("<time>{iso}</time>")), "{}", pts[0]);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_an_origin_geojson_is_refused_and_the_local_variant_is_explicit() {
    let s = TestServer::start(|c| c.engine.method = MethodKind::EkfColored).await;
    let tr = flight(1, 20.0, 8);
    let uav = tr.uavs[0].clone();
    fly(&s, &tr, 20).await;
    for format in ["geojson", "gpx"] {
        let (st, _, body) = get_text(&s, &format!("/api/v1/uavs/{uav}/track?format={format}")).await;
        assert_eq!(st, 422, "{format}: {body}");
        let b: Value = serde_json::from_str(&body).unwrap();
        assert_eq!(b["details"][0]["field"], "format", "{b}");
        assert!(b["details"][0]["problem"].as_str().unwrap().contains("--origin"), "{b}");
    }
    let (st, _, body) = get_text(&s, &format!("/api/v1/uavs/{uav}/track?format=geojson-local")).await;
    assert_eq!(st, 200, "{body}");
    let g: Value = serde_json::from_str(&body).unwrap();
    let p = &g["features"][0]["properties"];
    assert_eq!(p["crs"], "local-enu");
    assert_eq!(
        p["coordTimes"].as_array().unwrap().len(),
        g["features"][0]["geometry"]["coordinates"].as_array().unwrap().len()
    );

    // A range method estimates no velocity: null, not zero; in the database too.
    let fixes = s.get(&format!("/api/v1/uavs/{uav}/track")).await;
    for f in fixes.as_array().unwrap() {
        assert_eq!(f["method"], "ekf-colored");
        assert!(f["vel"].is_null() && f["vel_cov"].is_null(), "{f}");
    }
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM fixes WHERE vx IS NOT NULL").await, 0);
    let (_, _, csv) = get_text(&s, &format!("/api/v1/uavs/{uav}/track?format=csv")).await;
    assert!(csv.lines().nth(1).unwrap().ends_with(",,,,,,,,,"), "{csv:.300}");
    s.stop().await;
}
