//! Scenario files and the `boxtrack sim` command line: every built-in parses and loads by
//! name, a file with a mistake names the key, and `--json` prints exactly one JSON object with
//! the documented metrics, the same for the same seed.

use std::path::PathBuf;
use std::process::Command;

use boxtrack::sim::scenario::{Scenario, ScenarioError, BUILTIN};

fn temp_file(name: &str, text: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("boxtrack-sim-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

fn paper_text() -> &'static str {
    BUILTIN.iter().find(|(n, _)| *n == "paper").unwrap().1
}

#[test]
fn every_builtin_loads_by_name_and_runs_below_4_mps_except_the_sprint() {
    for (name, _) in BUILTIN {
        let (s, _) = Scenario::load(name).unwrap_or_else(|e| panic!("{name}: {e}"));
        let v = s.trajectory().max_speed_mps(s.duration_s);
        let limit = if *name == "sprint" { 4.0 + 1e-9 } else { 4.0 };
        assert!(v <= limit, "{name}: {v} m/s");
    }
}

#[test]
fn a_file_with_a_mistake_names_the_key() {
    let cases = [
        ("dropout = 0.05", "dropout = 1.5", "detector.dropout"),
        ("yaw_deg = 180.0", "yaw_deg = 180.0\nyaw_dgr = 1.0", "vehicle.yaw_dgr"),
        ("[estimator.target]", "[estimator.target]\nshape = \"round\"", "estimator.target.shape"),
        ("max_distance_from_home_m = 2000.0", "max_distance_from_home_m = 0.0", "envelope.max_distance_from_home_m"),
        ("[estimator.target]", "[estimator]\nnis_gate_box = -1.0\n[estimator.target]", "estimator.nis_gate_box"),
    ];
    for (from, to, key) in cases {
        assert!(paper_text().contains(from), "fixture `{from}`");
        let path = temp_file("bad.toml", &paper_text().replacen(from, to, 1));
        match Scenario::load(path.to_str().unwrap()) {
            Err(ScenarioError::Config { source, .. }) => assert_eq!(source.keys(), [key], "{source}"),
            other => panic!("{key}: expected a config error, got {other:?}"),
        }
    }
}

fn sim_json(args: &[&str]) -> serde_json::Value {
    let out = Command::new(env!("CARGO_BIN_EXE_boxtrack")).arg("sim").args(args).output().expect("run boxtrack");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8(out.stdout).unwrap();
    assert_eq!(stdout.trim().lines().count(), 1, "one JSON object, nothing else: {stdout}");
    serde_json::from_str(stdout.trim()).expect("JSON")
}

#[test]
fn json_output_is_one_object_with_the_metrics_and_is_deterministic() {
    let path = temp_file("short.toml", &paper_text().replacen("duration_s = 223.0", "duration_s = 6.0", 1));
    let p = path.to_str().unwrap();
    let mut a = sim_json(&["--scenario", p, "--seed", "3", "--json", "--no-files"]);
    let mut b = sim_json(&["--scenario", p, "--seed", "3", "--json", "--no-files"]);
    for key in ["pos_err_pct_mean", "pos_err_pct_p95", "vel_rmse", "in_fov_pct", "dist_err_rms", "anees", "nis_out_pct", "steps", "wall_s"] {
        assert!(a.get(key).is_some_and(|v| v.is_number()), "missing `{key}` in {a}");
    }
    assert_eq!(a["steps"], 300);
    a.as_object_mut().unwrap().remove("wall_s");
    b.as_object_mut().unwrap().remove("wall_s");
    assert_eq!(a, b);
}

#[test]
fn files_are_written_to_out() {
    let path = temp_file("short2.toml", &paper_text().replacen("duration_s = 223.0", "duration_s = 2.0", 1));
    let out_dir = path.parent().unwrap().join("out");
    let _ = sim_json(&["--scenario", path.to_str().unwrap(), "--json", "--out", out_dir.to_str().unwrap()]);
    for f in ["timeseries.csv", "trajectory_xy.svg", "velocity_xy.svg", "position_error.svg", "metrics.json"] {
        let text = std::fs::read_to_string(out_dir.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert!(text.len() > 100, "{f}");
    }
    let csv = std::fs::read_to_string(out_dir.join("timeseries.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 100, "header + one row per tick");
}
