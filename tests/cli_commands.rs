//! The real binary on real data (small copies under tests/data): calibrate → evaluate --nodes,
//! the --json shape, --out files, allan.

mod common;

use std::process::{Command, Output};

use swarmloc::engine::MethodKind;

fn swarmloc(args: &[&std::ffi::OsStr]) -> Output {
    let out = Command::new(env!("CARGO_BIN_EXE_swarmloc")).args(args).output().unwrap();
    assert!(out.status.success(), "swarmloc {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    out
}

fn os<S: AsRef<std::ffi::OsStr> + ?Sized>(s: &S) -> &std::ffi::OsStr {
    s.as_ref()
}

#[test]
fn calibrate_then_evaluate_then_allan() {
    let tmp = tempfile::tempdir().unwrap();
    let nodes = tmp.path().join("nodes.csv");
    let static_trace = common::data("danis-static-30s");
    let out = swarmloc(&[os("calibrate"), os(&static_trace), os("--out"), os(&nodes)]);
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(table.contains("sensor10") && table.contains("places"), "{table}");
    // Nine static places: the standard errors count places, not the ~3 000 reports of each, so
    // they are several times the independent-report ones; implausible exponents are named.
    let out = swarmloc(&[os("calibrate"), os(&static_trace), os("--json")]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let fit = &v["nodes"][0]["fit"];
    assert_eq!(fit["clusters"], 9, "{fit}");
    assert!(fit["se_gamma"].as_f64().unwrap() > 2.0 * fit["se_gamma_iid"].as_f64().unwrap(), "{fit}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("warning: node sensor31: γ = 0.74") && err.contains("implausible"), "{err}");
    let cal = swarmloc::eval::nodes_file::read_nodes_file(&nodes).unwrap();
    assert_eq!(cal.len(), 12);
    for n in &cal {
        let g = n.gamma.unwrap_or_else(|| panic!("{} not calibrated", n.node));
        assert!(g.is_finite() && n.p0_dbm.unwrap().is_finite(), "{n:?}");
    }

    // evaluate with the calibration: JSON of the documented shape, identical twice (timing aside).
    let track = common::data("danis-straight-01");
    let run = || {
        let out = swarmloc(&[os("evaluate"), os(&track), os("--nodes"), os(&nodes), os("--json")]);
        serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap()
    };
    let (a, b) = (run(), run());
    common::assert_shape(&a, &MethodKind::ALL);
    let strip = |mut v: serde_json::Value| {
        for (_, m) in v["methods"].as_object_mut().unwrap() {
            m.as_object_mut().unwrap().remove("reports_per_s");
            m.as_object_mut().unwrap().remove("wall_s");
        }
        v
    };
    assert_eq!(strip(a.clone()), strip(b));
    // Every report of every link is scored by each method that produces ranges.
    let reports = std::fs::read_to_string(track.join("rssi.csv")).unwrap().lines().count() - 1;
    assert_eq!(a["methods"]["ekf-colored"]["reports"], reports);

    // --out writes the CSVs (each estimate with its truth and error) and the figures; the scored
    // rows of positions.csv give back the JSON's p80 and mean NEES.
    let dir = tmp.path().join("out");
    let evaluate_out = |extra: &[&std::ffi::OsStr]| {
        let mut args = vec![os("evaluate"), os(&track), os("--nodes"), os(&nodes), os("--methods"), os("ls,tight")];
        args.extend_from_slice(extra);
        swarmloc(&args)
    };
    let out = evaluate_out(&[os("--json"), os("--out"), os(&dir)]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let ranges = std::fs::read_to_string(dir.join("ranges.csv")).unwrap();
    assert!(ranges.starts_with("t,uav,node,method,d_m,sigma_m,true_d_m,err_m,scored\n"), "{}", &ranges[..80]);
    let positions = std::fs::read_to_string(dir.join("positions.csv")).unwrap();
    assert!(
        positions.starts_with("t,uav,method,x,y,z,sxx,syy,szz,sxy,sxz,syz,true_x,true_y,true_z,err_m,nees,scored\n"),
        "{}",
        &positions[..120]
    );
    for method in ["ls", "tight"] {
        let (mut err, mut nees) = (Vec::new(), Vec::new());
        for line in positions.lines().skip(1) {
            let c: Vec<&str> = line.split(',').collect();
            assert_eq!(c.len(), 18, "{line}");
            if c[2] == method && c[17] == "1" {
                let (x, y, z): (f64, f64, f64) = (c[3].parse().unwrap(), c[4].parse().unwrap(), c[5].parse().unwrap());
                let (tx, ty, tz): (f64, f64, f64) =
                    (c[12].parse().unwrap(), c[13].parse().unwrap(), c[14].parse().unwrap());
                let e: f64 = c[15].parse().unwrap();
                assert!((e - ((x - tx).powi(2) + (y - ty).powi(2) + (z - tz).powi(2)).sqrt()).abs() < 1e-9, "{line}");
                err.push(e);
                nees.push(c[16].parse::<f64>().unwrap());
            }
        }
        let scores = &v["methods"][method]["position"];
        assert_eq!(err.len() as u64, scores["n"].as_u64().unwrap(), "{method}");
        let s = swarmloc::eval::score::ErrorStats::from_errors(&mut err);
        assert!((s.p80_m.unwrap() - scores["p80_m"].as_f64().unwrap()).abs() < 1e-9, "{method}: {scores}");
        let mean = nees.iter().sum::<f64>() / nees.len() as f64;
        assert!((mean - scores["nees_mean"].as_f64().unwrap()).abs() < 1e-9 * mean, "{method}: {scores}");
    }
    let scored_ranges = ranges.lines().skip(1).filter(|l| l.ends_with(",1")).count();
    assert_eq!(
        scored_ranges as u64,
        v["methods"]["ls"]["range"]["n"].as_u64().unwrap() + v["methods"]["tight"]["range"]["n"].as_u64().unwrap()
    );
    for svg in ["cdf.svg", "tracks.svg"] {
        let s = std::fs::read_to_string(dir.join(svg)).unwrap();
        assert!(s.starts_with("<svg") && s.trim_end().ends_with("</svg>"), "{svg}");
    }
    // --out-files and --out-every: only positions.csv, every 5th fix of each UAV.
    let dir5 = tmp.path().join("out5");
    evaluate_out(&[os("--out"), os(&dir5), os("--out-files"), os("positions"), os("--out-every"), os("5")]);
    assert!(!dir5.join("ranges.csv").exists() && !dir5.join("cdf.svg").exists());
    let every5 = std::fs::read_to_string(dir5.join("positions.csv")).unwrap();
    let all: Vec<&str> = positions.lines().skip(1).collect();
    let kept: Vec<&str> = every5.lines().skip(1).collect();
    let ls_all: Vec<&str> = all.iter().copied().filter(|l| l.split(',').nth(2) == Some("ls")).collect();
    let ls_kept: Vec<&str> = kept.iter().copied().filter(|l| l.split(',').nth(2) == Some("ls")).collect();
    assert_eq!(
        ls_kept,
        ls_all.iter().copied().step_by(5).collect::<Vec<_>>(),
        "one UAV: every 5th row, the first kept"
    );

    // allan on the static subset with the calibration.
    let adir = tmp.path().join("allan");
    let out =
        swarmloc(&[os("allan"), os(&static_trace), os("--nodes"), os(&nodes), os("--out"), os(&adir), os("--json")]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(v["pooled"]["points"].as_array().is_some_and(|p| p.len() >= 4), "{}", v["pooled"]);
    assert!(v["pooled"]["fit"]["sigma_v"].is_number(), "{}", v["pooled"]["fit"]);
    assert!(v["links"].as_array().is_some_and(|l| l.len() > 12));
    // The shadowing between the nine places, which the fit over time cannot see.
    let between = &v["between_places"];
    assert_eq!(between["places"], 9, "{between}");
    let sigma = between["sigma_db"].as_f64().unwrap();
    assert!((2.0..5.0).contains(&sigma), "between-place σ {sigma} dB");
    assert!(v["pooled"]["fit"]["sigma_phi"].as_f64().unwrap() < 0.5, "the Allan fit sees no coloured noise");
    let csv = std::fs::read_to_string(adir.join("allan.csv")).unwrap();
    assert!(csv.starts_with("uav,node,m,tau_s,adev_db,adev_lo_db,adev_hi_db,dof,fit_adev_db\n"));
    assert!(std::fs::read_to_string(adir.join("allan.svg")).unwrap().contains("<polyline"));
}

#[test]
fn table_output_lists_every_method() {
    let out = swarmloc(&[os("evaluate"), os(&common::data("danis-straight-01"))]);
    let s = String::from_utf8_lossy(&out.stdout);
    for m in MethodKind::ALL {
        assert!(s.lines().any(|l| l.starts_with(m.name())), "{m} missing from:\n{s}");
    }
}

#[test]
fn options_come_from_the_config_file_and_the_environment() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("c.toml");
    std::fs::write(&cfg, "[evaluate]\nmethods = [\"ls\", \"tight\"]\nfix-rate-hz = 5\nfix-times = \"broadcast\"\n")
        .unwrap();
    let track = common::data("danis-straight-01");
    let out = swarmloc(&[os("--config"), os(&cfg), os("evaluate"), os(&track), os("--json")]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    common::assert_shape(&v, &[MethodKind::Ls, MethodKind::Tight]);
    assert_eq!((&v["fix_rate_hz"], &v["fix_times"]), (&serde_json::json!(5.0), &serde_json::json!("broadcast")));
    // The environment beats the file; the flag beats the environment.
    let out = Command::new(env!("CARGO_BIN_EXE_swarmloc"))
        .env("SWARMLOC_EVALUATE_METHODS", "ekf-white")
        .args([os("--config"), os(&cfg), os("evaluate"), os(&track), os("--json"), os("--fix-rate-hz"), os("2")])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    common::assert_shape(&v, &[MethodKind::EkfWhite]);
    assert_eq!(v["fix_rate_hz"], 2.0);
    // A mistyped choice names the choices.
    let out = Command::new(env!("CARGO_BIN_EXE_swarmloc"))
        .args([os("evaluate"), os(&track), os("--fix-times"), os("sometimes")])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("grid or broadcast"), "{err}");
}

#[test]
fn filter_json_options_name_a_mistyped_field_and_change_the_result() {
    let track = common::data("danis-straight-01");
    let run = |extra: &[&str]| {
        let mut args = vec![os("evaluate"), os(&track), os("--methods"), os("tight"), os("--json")];
        args.extend(extra.iter().map(os));
        Command::new(env!("CARGO_BIN_EXE_swarmloc")).args(&args).output().unwrap()
    };
    let bad = run(&["--tight", r#"{"self_calibrat": false}"#]);
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("unknown field `self_calibrat`") && err.contains("self_calibrate"), "{err}");
    let bad = run(&["--channel-prior", r#"{"unknown_p0_sigma_db": -1}"#]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("unknown_p0_sigma_db"));
    // A real change of a field changes the fixes.
    let p80 = |out: &Output| {
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        v["methods"]["tight"]["position"]["p80_m"].as_f64().unwrap()
    };
    assert_ne!(p80(&run(&[])), p80(&run(&["--tight", r#"{"accel_psd_h": 4.0}"#])));
}

#[test]
fn logs_to_a_pipe_carry_no_colour_codes() {
    use std::io::Read as _;
    let tmp = tempfile::tempdir().unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_swarmloc"))
        .args([os("serve"), os("--bind"), os("127.0.0.1:0"), os("--db"), os(&tmp.path().join("t.db"))])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut stderr = child.stderr.take().unwrap();
    let started = std::time::Instant::now();
    let mut log = Vec::new();
    let mut buf = [0u8; 4096];
    while !String::from_utf8_lossy(&log).contains("listening") && started.elapsed().as_secs() < 20 {
        match stderr.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => log.extend_from_slice(&buf[..n]),
        }
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let text = String::from_utf8_lossy(&log);
    assert!(text.contains("listening"), "{text}");
    assert!(!text.contains('\u{1b}'), "colour escape codes in a piped log: {text:?}");
}

#[test]
fn evaluate_warns_when_nothing_is_scored() {
    let track = common::data("danis-straight-01");
    let out =
        swarmloc(&[os("evaluate"), os(&track), os("--methods"), os("ls"), os("--calibrate-seconds"), os("100000")]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("warning") && err.contains("nothing is scored"), "{err}");
    // A normal run has no warning.
    let out = swarmloc(&[os("evaluate"), os(&track), os("--methods"), os("ls")]);
    assert!(!String::from_utf8_lossy(&out.stderr).contains("warning"));
}

/// `evaluate` checks the whiteness of `tight`'s RSS innovations: on a flight whose shadowing
/// (σφ 3 dB, T 20 s) the filter is told about, consecutive innovations of a link are
/// uncorrelated; told σφ = 0.1 dB, they are strongly correlated and the table says so.
#[test]
fn evaluate_flags_innovations_that_are_not_white() {
    let tmp = tempfile::tempdir().unwrap();
    let trace = tmp.path().join("flight");
    swarmloc(&[
        os("simulate"),
        os(&trace),
        os("--uavs"),
        os("2"),
        os("--nodes"),
        os("5"),
        os("--duration"),
        os("120"),
        os("--seed"),
        os("4"),
        os("--sigma-phi-db"),
        os("3"),
        os("--tau-s"),
        os("20"),
    ]);
    let run = |sigma_phi: &str, json: bool| {
        let mut args = vec![
            os("evaluate"),
            os(&trace),
            os("--methods"),
            os("tight,ls"),
            os("--sigma-phi-db"),
            os(sigma_phi),
            os("--tau-s"),
            os("20"),
        ];
        if json {
            args.push(os("--json"));
        }
        swarmloc(&args)
    };
    let rho = |sigma_phi: &str| {
        let v: serde_json::Value = serde_json::from_slice(&run(sigma_phi, true).stdout).unwrap();
        assert!(v["methods"]["ls"]["innovations"].is_null(), "ls has no RSS innovations: {v}");
        let i = &v["methods"]["tight"]["innovations"];
        assert!(i["pairs"].as_u64().unwrap() > 5000, "{i}");
        i["rho1"].as_f64().unwrap()
    };
    let matched = rho("3");
    assert!(matched.abs() < 0.05, "matched model: rho1 = {matched}");
    let missed = rho("0.1");
    assert!(missed > 0.3, "shadowing left out: rho1 = {missed}");
    let table = String::from_utf8_lossy(&run("0.1", false).stdout).into_owned();
    assert!(table.contains("warning: tight: consecutive RSS innovations of a link are correlated"), "{table}");
    let table = String::from_utf8_lossy(&run("3", false).stdout).into_owned();
    assert!(!table.contains("warning"), "{table}");

    // The correction for correlated innovations widens the covariance where the model missed the
    // shadowing, and leaves it alone where the model is right; the positions never change.
    let tight = |sigma_phi: &str, correct: bool| {
        let out = swarmloc(&[
            os("evaluate"),
            os(&trace),
            os("--methods"),
            os("tight"),
            os("--json"),
            os("--sigma-phi-db"),
            os(sigma_phi),
            os("--tau-s"),
            os("20"),
            os("--tight"),
            os(&format!(r#"{{"correlation_correction": {correct}}}"#)),
        ]);
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        v["methods"]["tight"]["position"].clone()
    };
    let (off, on) = (tight("0.1", false), tight("0.1", true));
    assert_eq!(off["p80_m"], on["p80_m"], "the state is not touched");
    let nees = |p: &serde_json::Value| p["nees_mean"].as_f64().unwrap();
    assert!(nees(&on) < 0.5 * nees(&off), "missed shadowing: NEES {} → {}", nees(&off), nees(&on));
    // White innovations: the check stays within its white bound nearly all the time (it leaves
    // it by chance now and then, 5 % of the time by construction), so the NEES hardly moves.
    let (off, on) = (tight("3", false), tight("3", true));
    assert_eq!(off["p80_m"], on["p80_m"]);
    assert!((nees(&on) / nees(&off) - 1.0).abs() < 0.02, "matched model: NEES {} → {}", nees(&off), nees(&on));
}

/// A typo in a config file is an error that names the key and the nearest valid one, never a
/// silently ignored setting.
#[test]
fn config_file_typos_are_errors_naming_the_key() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("c.toml");
    let track = common::data("danis-straight-01");
    for (text, expect) in [
        ("[evaluate]\nmethds = \"ls\"\n", "[evaluate] has no option \"methds\": did you mean `methods`?"),
        ("[evaluat]\nmethods = \"ls\"\n", "unknown table [evaluat]: did you mean `evaluate`?"),
        ("sigma_v_db = 9\n", "no subcommand has an option \"sigma_v_db\": did you mean `sigma-v-db`?"),
    ] {
        std::fs::write(&cfg, text).unwrap();
        let out = Command::new(env!("CARGO_BIN_EXE_swarmloc"))
            .args([os("--config"), os(&cfg), os("evaluate"), os(&track), os("--json")])
            .output()
            .unwrap();
        assert!(!out.status.success(), "{text:?} was accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(expect) && err.contains("c.toml"), "{text:?}: {err}");
    }
    // A key of the export table reaches export (its variables follow the naming rule).
    std::fs::write(&cfg, "[export]\ndb = \"/nonexistent/dir/x.db\"\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_swarmloc"))
        .args([os("--config"), os(&cfg), os("export"), os(&tmp.path().join("out"))])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("/nonexistent/dir/x.db"), "{err}");
}

/// MAVLink options are checked before anything starts, each error naming what is wrong.
#[test]
fn mavlink_options_are_checked_with_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("m.db");
    let run = |extra: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_swarmloc"))
            .args(["serve", "--bind", "127.0.0.1:0", "--db"])
            .arg(&db)
            .args(extra)
            .output()
            .unwrap();
        assert!(!out.status.success(), "{extra:?} must fail");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let e = run(&["--mavlink-out", "udp:127.0.0.1:14550"]);
    assert!(e.contains("--mavlink-out needs --origin"), "{e}");
    let e = run(&["--mavlink-out", "serial:/dev/ttyS0:57600", "--origin", "52,21,100"]);
    assert!(e.contains("unknown transport") && e.contains("serial"), "{e}");
    let e = run(&["--mavlink-out", "udp:h:1?sysid=300", "--origin", "52,21,100"]);
    assert!(e.contains("sysid") && e.contains("1…254"), "{e}");
    let e = run(&["--mavlink-out", "udp:127.0.0.1:1", "--mavlink-messages", "gps", "--origin", "52,21,100"]);
    assert!(e.contains("unknown MAVLink message \"gps\""), "{e}");
    let e = run(&["--mavlink-in", "udp:127.0.0.1:14560", "--origin", "52,21,100"]);
    assert!(e.contains("udpin:ADDR:PORT"), "{e}");
    let e = run(&["--mavlink-in", "udpin:127.0.0.1:14560"]);
    assert!(e.contains("--mavlink-in needs --origin"), "{e}");
}
