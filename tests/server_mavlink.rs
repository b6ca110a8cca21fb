//! MAVLink out with a real peer (issue 11 item 5): `pymavlink` (PyPI, installed into a virtual
//! environment by `tests/mavlink/setup.sh` when missing) listens on UDP as a ground-station tool
//! would, while a real server with `--mavlink-out udp:127.0.0.1:PORT` positions a simulated
//! flight of two mapped UAVs. Checked on what pymavlink decoded: message ids and senders
//! (HEARTBEAT of the ground station, GPS_INPUT and ODOMETRY in each vehicle's name), the rates
//! (1 Hz heartbeat, 5 Hz fixes in fix time), lat/lon against the simulated truth within the
//! fix's stated accuracy, the accuracy fields against the covariance of the stored fix, NED
//! signs of the velocity and of ODOMETRY, and no message for a mapped UAV without a fix. And
//! MAVLink in: pymavlink sends SYSTEM_TIME, ALTITUDE and LOCAL_POSITION_NED as autopilots do;
//! they become the same IMU samples as over HTTP, with the same effect on `tight`.
//!
//! Without python3 (with venv) or PyPI the test says it SKIPPED, unless
//! `SWARMLOC_REQUIRE_PYMAVLINK=1` (set by `.ci/run`), which makes that a failure.

mod server_support;

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;

use serde_json::{Value, json};
use server_support::*;
use swarmloc::estimation::geodesy::wgs84_to_enu;
use swarmloc::model::Origin;
use swarmloc::server::mavlink::{Endpoint, MavlinkConfig, Messages};

const ORIGIN: Origin = Origin { lat: 52.2297, lon: 21.0122, alt: 110.0 };

/// The venv's python with pymavlink, or `None` (the test is skipped) when it cannot be had.
/// Set up once for the tests of this binary, which run in parallel (`setup.sh` also locks).
fn pymavlink() -> Option<PathBuf> {
    static PYTHON: std::sync::OnceLock<Option<PathBuf>> = std::sync::OnceLock::new();
    PYTHON.get_or_init(install_pymavlink).clone()
}

fn install_pymavlink() -> Option<PathBuf> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let venv = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("pymavlink-venv");
    let out = Command::new("bash").arg(root.join("tests/mavlink/setup.sh")).arg(&venv).output();
    match out {
        Ok(o) if o.status.success() => Some(PathBuf::from(String::from_utf8_lossy(&o.stdout).trim())),
        r => {
            let why = match r {
                Ok(o) => String::from_utf8_lossy(&o.stderr).into_owned(),
                Err(e) => e.to_string(),
            };
            let missing = format!("pymavlink could not be installed ({why})");
            skip("the MAVLink peer test", "SWARMLOC_REQUIRE_PYMAVLINK", &missing);
            None
        }
    }
}

fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// The truth of UAV `id` at `t`, linearly interpolated: position and velocity (ENU).
fn truth_at(tr: &swarmloc::trace::Trace, id: u32, t: f64) -> Option<([f64; 3], [f64; 3])> {
    let rows: Vec<_> = tr.truth.iter().filter(|r| r.id == id).collect();
    let k = rows.iter().position(|r| r.t >= t)?;
    let (a, b) = (rows.get(k.checked_sub(1)?)?, rows[k]);
    let w = (t - a.t) / (b.t - a.t);
    let dt = b.t - a.t;
    let p = [0, 1, 2].map(|i| a.pos[i] + w * (b.pos[i] - a.pos[i]));
    let v = [0, 1, 2].map(|i| (b.pos[i] - a.pos[i]) / dt);
    Some((p, v))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pymavlink_receives_gps_input_odometry_and_heartbeats() {
    let Some(python) = pymavlink() else { return };
    let port = free_udp_port();
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/mavlink/receive.py");
    let mut rx = Command::new(&python)
        .arg(&script)
        // Idle 10 s: the server releases a flight's last fixes once no input has arrived for
        // `max_hold_s` (5 s in `test_config`); the receiver must outlive that, or the metric
        // counts GPS_INPUT sent after it quit.
        .args([port.to_string(), "10".into(), "120".into()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut err = BufReader::new(rx.stderr.take().unwrap());
    let mut line = String::new();
    err.read_line(&mut line).unwrap();
    assert_eq!(line.trim(), "ready", "receiver did not start: {line}");

    let endpoint: Endpoint = format!("udp:127.0.0.1:{port}").parse().unwrap();
    let s = TestServer::start(|c| {
        c.origin = Some(ORIGIN);
        c.mavlink = Some(MavlinkConfig {
            endpoints: vec![endpoint],
            sysid: 255,
            compid: 190,
            rate_hz: 5.0,
            messages: Messages { gps_input: true, odometry: true },
        });
    })
    .await;
    let tr = flight(2, 30.0, 5);
    let sysid: BTreeMap<u8, u32> = [(1, 0), (2, 1)].into();
    for (&sid, &i) in &sysid {
        let (st, b) = put_uav(&s, &tr.uavs[i as usize], json!({"mavlink_sysid": sid})).await;
        assert_eq!(st, 200, "{b}");
    }
    // A mapped UAV that never has a fix must get no message; a bad id and a taken id are refused.
    assert_eq!(put_uav(&s, "ghost", json!({"mavlink_sysid": 9})).await.0, 200);
    let (st, b) = put_uav(&s, "other", json!({"mavlink_sysid": 1})).await;
    assert_eq!((st, b["details"][0]["field"].as_str()), (422, Some("mavlink_sysid")), "{b}");
    let (st, b) = put_uav(&s, "other", json!({"mavlink_sysid": 300})).await;
    assert_eq!(st, 422, "{b}");
    let (st, b) = put_uav(&s, "other", json!({"sysid": 3})).await;
    assert_eq!(st, 422, "{b}");
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM uav_mavlink").await, 3);

    declare_nodes(&s, &tr).await;
    // In real time (0.5 s slices every 0.5 s) for the first 8 s of wall clock, so that the
    // heartbeat rate can be measured against the flight; the rest as fast as it goes.
    let started = std::time::Instant::now();
    for (k, (path, body)) in bodies(&tr, 0.5).into_iter().enumerate() {
        let (st, b) = s.post(&path, &body).await;
        assert_eq!(st, 200, "{path}: {b}");
        if k % 3 == 2 && started.elapsed() < Duration::from_secs(8) {
            tokio::time::sleep(Duration::from_millis(500)).await;
        }
    }
    // The receiver ends 10 s after the last GPS_INPUT.
    let out = tokio::task::spawn_blocking(move || rx.wait_with_output()).await.unwrap().unwrap();
    assert!(out.status.success(), "receiver failed");
    let got: Value = serde_json::from_slice(&out.stdout).unwrap();
    let msgs = got["messages"].as_array().unwrap();
    assert_eq!(got["bad_data"], 0, "pymavlink saw frames it could not decode");

    // Senders and ids: HEARTBEAT (0) of the ground station (255, 190) as a GCS; GPS_INPUT (232)
    // from (vehicle, 220); ODOMETRY (331) from (vehicle, 197); nothing else.
    let by = |name: &'static str| msgs.iter().filter(move |m| m["name"] == name);
    let beats: Vec<&Value> = by("HEARTBEAT").collect();
    assert!(!beats.is_empty());
    for b in &beats {
        assert_eq!((b["id"].as_u64(), b["sysid"].as_u64(), b["compid"].as_u64()), (Some(0), Some(255), Some(190)));
        assert_eq!(b["fields"]["type"], 6, "MAV_TYPE_GCS");
        assert_eq!(b["fields"]["autopilot"], 8, "MAV_AUTOPILOT_INVALID");
    }
    for m in msgs {
        assert!(["HEARTBEAT", "GPS_INPUT", "ODOMETRY"].contains(&m["name"].as_str().unwrap()), "{m}");
        if m["name"] == "GPS_INPUT" {
            assert_eq!((m["id"].as_u64(), m["compid"].as_u64()), (Some(232), Some(220)));
        }
        if m["name"] == "ODOMETRY" {
            assert_eq!((m["id"].as_u64(), m["compid"].as_u64()), (Some(331), Some(197)));
        }
        assert_ne!(m["sysid"], 9, "a UAV without a fix got a message: {m}");
    }
    // Heartbeat about 1 Hz of wall clock over the receiver's lifetime.
    let (t0, t1) = (f(&beats[0]["rx"]), f(&beats[beats.len() - 1]["rx"]));
    let hz = (beats.len() - 1) as f64 / (t1 - t0);
    eprintln!("heartbeats: {} over {:.1} s = {hz:.2} Hz", beats.len(), t1 - t0);
    assert!(beats.len() >= 5 && (hz - 1.0).abs() < 0.15, "{hz} Hz");

    // Every GPS_INPUT against the stored fix of the same time, and against the truth.
    s.wait_fixes_stored().await;
    let mut errs_in_sigma = Vec::new();
    let mut sign_checks = (0, 0);
    for (&sid, &i) in &sysid {
        let uav = &tr.uavs[i as usize];
        let track = s.get(&format!("/api/v1/uavs/{uav}/track")).await;
        let fixes: BTreeMap<i64, &Value> =
            track.as_array().unwrap().iter().map(|x| ((f(&x["t"]) * 1e6).round() as i64, x)).collect();
        let gps: Vec<&Value> = by("GPS_INPUT").filter(|m| m["sysid"] == sid).collect();
        let odo: Vec<&Value> = by("ODOMETRY").filter(|m| m["sysid"] == sid).collect();
        assert!(gps.len() > 50, "UAV {uav}: {} GPS_INPUT", gps.len());
        assert_eq!(gps.len(), odo.len(), "one ODOMETRY per GPS_INPUT");
        // 5 Hz in fix time: consecutive fixes 0.2 s apart (the 10 Hz grid, every other fix).
        let times: Vec<f64> = gps.iter().map(|m| f(&m["fields"]["time_usec"]) / 1e6).collect();
        let gaps: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
        assert!(gaps.iter().all(|g| *g > 0.199), "a gap below 0.2 s: {gaps:?}");
        let at_rate = gaps.iter().filter(|g| (**g - 0.2).abs() < 1e-3).count();
        assert!(at_rate as f64 >= 0.95 * gaps.len() as f64, "{at_rate} of {} gaps are 0.2 s", gaps.len());
        eprintln!(
            "UAV {uav} (sysid {sid}): {} GPS_INPUT, {at_rate} of {} gaps exactly 0.2 s of fix time",
            gps.len(),
            gaps.len()
        );

        for (g, o) in gps.iter().zip(&odo) {
            let gf = &g["fields"];
            let usec = f(&gf["time_usec"]) as i64;
            let fix = fixes.get(&usec).unwrap_or_else(|| panic!("no stored fix at {usec} µs"));
            let c: Vec<f64> = fix["cov"].as_array().unwrap().iter().map(f).collect();
            // The accuracy fields are the covariance's (f32 in the message).
            let (a, b, d) = (c[0], c[3], c[1]);
            let lmax = (a + d) / 2.0 + (((a - d) / 2.0).powi(2) + b * b).sqrt();
            let close = |x: f64, y: f64| (x - y).abs() <= 1e-5 * y.abs().max(1e-3);
            assert!(close(f(&gf["horiz_accuracy"]), lmax.sqrt()), "{gf} vs {fix}");
            assert!(close(f(&gf["vert_accuracy"]), c[2].sqrt()), "{gf}");
            assert!(close(f(&gf["hdop"]), (c[0] + c[1]).sqrt()), "{gf}");
            assert!(close(f(&gf["vdop"]), c[2].sqrt()), "{gf}");
            assert_eq!(gf["fix_type"], 3);
            assert_eq!(gf["satellites_visible"].as_u64(), fix["links"].as_u64());
            assert!(gf["time_week"].as_u64().unwrap() > 2300, "{gf}");
            // Latitude and longitude are the fix's, to the 1e-7° of the message.
            assert!((f(&gf["lat"]) / 1e7 - f(&fix["lat"])).abs() < 1e-7);
            assert!((f(&gf["lon"]) / 1e7 - f(&fix["lon"])).abs() < 1e-7);
            // NED velocity: vn = ENU y, ve = ENU x, vd = −ENU z; ODOMETRY likewise.
            let v: Vec<f64> = fix["vel"].as_array().unwrap().iter().map(f).collect();
            assert!(close(f(&gf["vn"]), v[1]) && close(f(&gf["ve"]), v[0]) && close(f(&gf["vd"]), -v[2]), "{gf}");
            let of = &o["fields"];
            assert_eq!(f(&of["time_usec"]) as i64, usec);
            assert_eq!(of["frame_id"], 1, "MAV_FRAME_LOCAL_NED");
            assert!(close(f(&of["x"]), f(&fix["y"])) && close(f(&of["y"]), f(&fix["x"])), "{of}");
            assert!(close(f(&of["z"]), -f(&fix["z"])), "{of}");
            assert!(close(f(&of["vx"]), v[1]) && close(f(&of["vy"]), v[0]), "{of}");
            let pc: Vec<f64> = of["pose_covariance"].as_array().unwrap().iter().map(f).collect();
            assert!(close(pc[0], c[1]) && close(pc[6], c[0]) && close(pc[11], c[2]), "{pc:?}");
            // cov(N, D) = −cov(n, u): a sign the NED change must flip.
            assert!(close(pc[2], -c[5]), "{pc:?} vs {c:?}");

            // Against the truth of the simulated flight.
            let t = usec as f64 / 1e6;
            if let Some((tp, tv)) = truth_at(&tr, i, t) {
                let enu = wgs84_to_enu(&ORIGIN, f(&gf["lat"]) / 1e7, f(&gf["lon"]) / 1e7, f(&gf["alt"]));
                let e = (enu[0] - tp[0]).hypot(enu[1] - tp[1]);
                errs_in_sigma.push(e / f(&gf["horiz_accuracy"]));
                let speed = tv[0].hypot(tv[1]);
                if speed > 1.0 {
                    sign_checks.1 += 1;
                    // The reported velocity points the way the UAV flies (north and east).
                    let dot = f(&gf["vn"]) * tv[1] + f(&gf["ve"]) * tv[0];
                    if dot > 0.0 {
                        sign_checks.0 += 1;
                    }
                }
            }
        }
    }
    errs_in_sigma.sort_by(f64::total_cmp);
    let n = errs_in_sigma.len();
    let within = |k: f64| errs_in_sigma.iter().filter(|x| **x <= k).count() as f64 / n as f64;
    eprintln!(
        "horizontal error / horiz_accuracy over {n} GPS_INPUT: median {:.2}, within 1σ {:.2}, 2σ {:.2}, 3σ {:.2}; velocity along the true motion {} of {}",
        errs_in_sigma[n / 2],
        within(1.0),
        within(2.0),
        within(3.0),
        sign_checks.0,
        sign_checks.1
    );
    // horiz_accuracy is the 1σ of the worst horizontal axis; the 2-D error within 3 of it for
    // nearly every message (χ²₂: 98.9 % within 3σ for a consistent covariance).
    assert!(within(3.0) >= 0.9, "{:.2} within 3σ", within(3.0));
    assert!(sign_checks.1 > 20 && sign_checks.0 as f64 >= 0.9 * sign_checks.1 as f64, "{sign_checks:?}");
    // Counted: every GPS_INPUT pymavlink got was counted as sent, none dropped.
    let metrics = s.client.get(s.url("/metrics")).send().await.unwrap().text().await.unwrap();
    let count = |name: &str| -> f64 {
        metrics.lines().find(|l| l.starts_with(name)).map_or(0.0, |l| l.rsplit(' ').next().unwrap().parse().unwrap())
    };
    assert_eq!(count("swarmloc_mavlink_out_total{message=\"gps_input\"}") as usize, by("GPS_INPUT").count());
    assert_eq!(count("swarmloc_mavlink_out_total{message=\"dropped\"}"), 0.0);
    s.stop().await;
}

async fn put_uav(s: &TestServer, uav: &str, body: Value) -> (u16, Value) {
    let r = s.client.put(s.url(&format!("/api/v1/uavs/{uav}"))).json(&body).send().await.unwrap();
    let st = r.status().as_u16();
    (st, r.json().await.unwrap_or(Value::Null))
}

/// Horizontal position errors (m) of the stored fixes of `tr`'s UAVs against the truth, after
/// the first 10 s of each track.
async fn horizontal_errors(s: &TestServer, tr: &swarmloc::trace::Trace) -> Vec<f64> {
    let mut out = Vec::new();
    for (i, uav) in tr.uavs.iter().enumerate() {
        let track = s.get(&format!("/api/v1/uavs/{uav}/track")).await;
        let fixes = track.as_array().unwrap();
        let t0 = f(&fixes[0]["t"]);
        for x in fixes.iter().filter(|x| f(&x["t"]) > t0 + 10.0) {
            if let Some((p, _)) = truth_at(tr, i as u32, f(&x["t"])) {
                out.push((f(&x["x"]) - p[0]).hypot(f(&x["y"]) - p[1]));
            }
        }
    }
    out.sort_by(f64::total_cmp);
    out
}

fn p80(v: &[f64]) -> f64 {
    v[(v.len() * 8) / 10]
}

/// MAVLink in: pymavlink sends each vehicle's SYSTEM_TIME, ALTITUDE and LOCAL_POSITION_NED (the
/// simulated IMU, as NED) to `--mavlink-in`; they are stored as IMU samples (ENU, on the
/// vehicle's clock) and `tight` uses them as it uses the same samples posted over HTTP.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn vehicle_telemetry_over_mavlink_becomes_imu_like_http_imu() {
    let Some(python) = pymavlink() else { return };
    let tr = flight(2, 40.0, 9);
    let reports_only: Vec<(String, Value)> = bodies(&tr, 0.5).into_iter().filter(|(p, _)| p != "/api/v1/imu").collect();

    // Without the vehicles' telemetry.
    let s = TestServer::start(|c| c.origin = Some(ORIGIN)).await;
    declare_nodes(&s, &tr).await;
    for (path, body) in &reports_only {
        let (st, b) = s.post(path, body).await;
        assert_eq!(st, 200, "{path}: {b}");
    }
    settle(&s, &tr).await;
    let without = horizontal_errors(&s, &tr).await;
    s.stop().await;

    // With the same telemetry over HTTP (POST /api/v1/imu), the reference.
    let s = TestServer::start(|c| c.origin = Some(ORIGIN)).await;
    declare_nodes(&s, &tr).await;
    for (path, body) in bodies(&tr, 0.5) {
        let (st, b) = s.post(&path, &body).await;
        assert_eq!(st, 200, "{path}: {b}");
    }
    settle(&s, &tr).await;
    let http = horizontal_errors(&s, &tr).await;
    s.stop().await;

    // With them, over MAVLink.
    let port = free_udp_port();
    let s = TestServer::start(|c| {
        c.origin = Some(ORIGIN);
        c.mavlink_in = Some(format!("127.0.0.1:{port}").parse().unwrap());
    })
    .await;
    let t_first = tr.imu.iter().map(|r| r.t).fold(f64::INFINITY, f64::min);
    let mut decl = Vec::new();
    for (i, uav) in tr.uavs.iter().enumerate() {
        let sid = (i + 1) as u8;
        let (st, b) = put_uav(&s, uav, json!({"mavlink_sysid": sid})).await;
        assert_eq!(st, 200, "{b}");
        decl.push(json!({"sysid": sid, "boot": t_first - 100.0, "now": t_first - 1.0}));
    }
    declare_nodes(&s, &tr).await;
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/mavlink/send.py");
    let mut tx = Command::new(&python)
        .arg(&script)
        .arg(port.to_string())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = tx.stdin.take().unwrap();
    let mut stdout = BufReader::new(tx.stdout.take().unwrap());
    let mut say = |v: Value| -> u64 {
        use std::io::Write;
        writeln!(stdin, "{v}").unwrap();
        let mut l = String::new();
        stdout.read_line(&mut l).unwrap();
        serde_json::from_str::<Value>(&l).unwrap()["sent"].as_u64().unwrap()
    };
    assert_eq!(say(json!({ "vehicles": decl })), 2);
    // As it flies: each 0.5 s slice's telemetry over MAVLink (waiting until it is stored, as
    // it would be long before the slower radio reports of the same time), then its reports.
    let mut stored = 0i64;
    for (path, body) in bodies(&tr, 0.5) {
        if path == "/api/v1/imu" {
            let samples: Vec<Value> = body["imu"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| {
                    let sid = 1 + tr.uavs.iter().position(|u| *u == x["uav"]).unwrap();
                    json!({"sysid": sid, "t": x["t"], "vn": x["vy"], "ve": x["vx"],
                           "vd": -f(&x["vz"]), "alt_amsl": x["alt"].as_f64().map(|a| a + ORIGIN.alt)})
                })
                .collect();
            stored += samples.len() as i64;
            say(json!({ "samples": samples }));
            wait_for("IMU rows from MAVLink", Duration::from_secs(10), || async {
                (s.db_scalar("SELECT COUNT(*) FROM imu").await == stored).then_some(())
            })
            .await;
            continue;
        }
        let (st, b) = s.post(&path, &body).await;
        assert_eq!(st, 200, "{path}: {b}");
    }
    drop(stdin);
    let _ = tx.wait();
    let n_imu = tr.imu.len() as i64;
    assert_eq!(stored, n_imu);
    // ENU again, on the vehicle's clock (to the millisecond of time_boot_ms), the altitude
    // above the origin (f32 in the messages).
    let (t_min, vx_sum, alt_sum) = {
        use sqlx::ConnectOptions;
        let mut c = sqlx::sqlite::SqliteConnectOptions::new().filename(&s.db).read_only(true).connect().await.unwrap();
        let row: (f64, f64, f64) =
            sqlx::query_as("SELECT MIN(t), SUM(vx), TOTAL(alt) FROM imu").fetch_one(&mut c).await.unwrap();
        row
    };
    assert!((t_min - t_first).abs() < 1e-3, "{t_min} vs {t_first}");
    let want_vx: f64 = tr.imu.iter().map(|r| r.vel[0]).sum();
    let want_alt: f64 = tr.imu.iter().filter_map(|r| r.alt).sum();
    assert!((vx_sum - want_vx).abs() < 1e-3 * n_imu as f64, "{vx_sum} vs {want_vx}");
    assert!((alt_sum - want_alt).abs() < 1e-3 * n_imu as f64, "{alt_sum} vs {want_alt}");
    settle(&s, &tr).await;
    let with = horizontal_errors(&s, &tr).await;
    let metrics = s.client.get(s.url("/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(metrics.contains(&format!("swarmloc_mavlink_in_total{{outcome=\"accepted\"}} {n_imu}")), "{metrics:.3000}");
    let late = s.get("/healthz").await["late_reports"].clone();
    assert_eq!(late, 0, "inputs arrived behind the release point");
    s.stop().await;
    eprintln!(
        "tight p80 horizontal error: reports only {:.2} m ({} fixes); with IMU over HTTP {:.2} m ({}); with the same IMU over MAVLink {:.2} m ({})",
        p80(&without),
        without.len(),
        p80(&http),
        http.len(),
        p80(&with),
        with.len()
    );
    assert!(with.len() > 100 && without.len() > 100 && http.len() > 100);
    // MAVLink in is the same input as POST /api/v1/imu: the same accuracy (the sample times
    // differ by the rounding of time_boot_ms to 1 ms, the values by f32).
    assert!((p80(&with) - p80(&http)).abs() <= 0.05 * p80(&http) + 0.2, "{} vs {}", p80(&with), p80(&http));
}

/// Wait until every UAV of `tr` has a fix within 1 s of the flight's last report (60 s at most),
/// and every fix emitted so far is stored.
async fn settle(s: &TestServer, tr: &swarmloc::trace::Trace) {
    let t_end = tr.rssi.iter().map(|r| r.t).fold(f64::NEG_INFINITY, f64::max);
    wait_for("fixes up to the end of the flight", Duration::from_secs(60), || async {
        let uavs = s.get("/api/v1/uavs").await;
        let done = uavs.as_array().unwrap().len() == tr.uavs.len()
            && uavs.as_array().unwrap().iter().all(|u| f(&u["t"]) >= t_end - 1.0);

        done.then_some(())
    })
    .await;
    s.wait_fixes_stored().await;
}

/// The other transports, read with the `mavlink` crate's own decoder: `tcp:` (the server
/// connects to a listener here) and `udpin:` (the server listens; a peer that sent it one datagram
/// gets the stream), each with `?sysid=` keeping only its vehicle's fixes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tcp_and_udpin_endpoints_deliver_their_vehicle_only() {
    use ::mavlink::dialects::common::MavMessage;
    let tcp = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let udpin_port = free_udp_port();
    let endpoints: Vec<Endpoint> = [
        format!("tcp:127.0.0.1:{}?sysid=1", tcp.local_addr().unwrap().port()),
        format!("udpin:127.0.0.1:{udpin_port}?sysid=2"),
    ]
    .iter()
    .map(|e| e.parse().unwrap())
    .collect();
    let s = TestServer::start(|c| {
        c.origin = Some(ORIGIN);
        c.mavlink = Some(MavlinkConfig {
            endpoints,
            sysid: 250,
            compid: 190,
            rate_hz: 0.0,
            messages: Messages { gps_input: true, odometry: false },
        });
    })
    .await;
    let tr = flight(2, 15.0, 3);
    for (i, uav) in tr.uavs.iter().enumerate() {
        assert_eq!(put_uav(&s, uav, json!({"mavlink_sysid": i + 1})).await.0, 200);
    }
    // The udpin peer announces itself (any datagram).
    let peer = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    peer.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    peer.send_to(b"hello", ("127.0.0.1", udpin_port)).unwrap();
    let (conn, _) = tcp.accept().unwrap();
    conn.set_read_timeout(Some(Duration::from_secs(10))).unwrap();

    declare_nodes(&s, &tr).await;
    for (path, body) in bodies(&tr, 0.5) {
        assert_eq!(s.post(&path, &body).await.0, 200, "{path}");
    }
    let read = tokio::task::spawn_blocking(move || {
        let mut tcp_reader = ::mavlink::MavlinkReader::new(conn);
        let mut by_tcp = Vec::new();
        while by_tcp.iter().filter(|(_, m)| matches!(m, MavMessage::GPS_INPUT(_))).count() < 30 {
            let (h, m) = tcp_reader.read_message::<MavMessage>(::mavlink::MavlinkVersion::V2).unwrap();
            by_tcp.push((h, m));
        }
        let mut by_udp = Vec::new();
        let mut buf = [0u8; 2048];
        while by_udp.iter().filter(|(_, m)| matches!(m, MavMessage::GPS_INPUT(_))).count() < 30 {
            let n = peer.recv(&mut buf).unwrap();
            let mut r = ::mavlink::MavlinkReader::new(&buf[..n]);
            while let Ok((h, m)) = r.read_message::<MavMessage>(::mavlink::MavlinkVersion::V2) {
                by_udp.push((h, m));
            }
        }
        (by_tcp, by_udp)
    });
    let (by_tcp, by_udp) = read.await.unwrap();
    for (name, got, sid) in [("tcp", &by_tcp, 1u32), ("udpin", &by_udp, 2)] {
        let mut beats = 0;
        for (h, m) in got.iter() {
            match m {
                MavMessage::GPS_INPUT(g) => {
                    assert_eq!((h.system_id, h.component_id), (sid, 220), "{name}");
                    assert_eq!(g.fix_type as u8, 3);
                }
                MavMessage::HEARTBEAT(_) => {
                    assert_eq!(h.system_id, 250, "{name}");
                    beats += 1;
                }
                other => panic!("{name}: unexpected {other:?}"),
            }
        }
        // Rate 0: every fix (the 10 Hz grid).
        let times: Vec<u64> = got
            .iter()
            .filter_map(|(_, m)| if let MavMessage::GPS_INPUT(g) = m { Some(g.time_usec) } else { None })
            .collect();
        let gaps: Vec<u64> = times.windows(2).map(|w| w[1] - w[0]).collect();
        assert!(gaps.iter().all(|g| g % 100_000 == 0 && *g > 0), "{name}: {times:?}");
        let steps = gaps.iter().filter(|g| **g == 100_000).count();
        assert!(steps as f64 >= 0.9 * gaps.len() as f64, "{name}: {gaps:?}");
        eprintln!("{name}: {} GPS_INPUT of system {sid} every 0.1 s, {beats} heartbeats", times.len());
    }
    s.stop().await;
}
