//! Scenario files and the `boxtrack sim` command line: every built-in parses and loads by
//! name, a file with a mistake names the key, and `--json` prints exactly one JSON object with
//! the documented metrics, the same for the same seed; `--out` holds only the last run's files,
//! and `--compare` plots its variants side by side.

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
            Err(ScenarioError::Config { errors, .. }) => assert_eq!(errors.keys(), [key], "{errors}"),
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
    // The axes are north and east, named N/E as the scenario text names them (never X/Y).
    let xy = std::fs::read_to_string(out_dir.join("trajectory_xy.svg")).unwrap();
    assert!(xy.contains(">E (m)</text>") && xy.contains(">N (m)</text>"), "{xy}");
    let vel = std::fs::read_to_string(out_dir.join("velocity_xy.svg")).unwrap();
    assert!(vel.contains(">v_N (m/s)</text>") && vel.contains(">v_E (m/s)</text>"), "{vel}");
    for svg in [&xy, &vel] {
        assert!(!svg.contains("(X)") && !svg.contains("(Y)") && !svg.contains("X (m)"), "{svg}");
    }
}

/// The regular files under `dir`, relative, sorted.
fn files_under(dir: &std::path::Path) -> Vec<String> {
    fn walk(root: &std::path::Path, dir: &std::path::Path, out: &mut Vec<String>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                out.push(p.strip_prefix(root).unwrap().display().to_string());
            }
        }
    }
    let mut out = Vec::new();
    walk(dir, dir, &mut out);
    out.sort();
    out
}

/// (top, bottom) of every plot area (`<rect … fill="none" stroke="#444"/>`) of an SVG.
fn plot_areas(svg: &str) -> Vec<(f64, f64)> {
    let attr = |tag: &str, name: &str| -> f64 {
        tag.split(&format!(" {name}=\"")).nth(1).unwrap().split('"').next().unwrap().parse().unwrap()
    };
    svg.lines().filter(|l| l.starts_with("<rect") && l.contains(r##"stroke="#444""##)).map(|l| (attr(l, "y"), attr(l, "y") + attr(l, "height"))).collect()
}

#[test]
fn compare_writes_only_fresh_files_and_plots_the_variants_side_by_side() {
    const SINGLE_RUN: [&str; 5] = ["metrics.json", "position_error.svg", "timeseries.csv", "trajectory_xy.svg", "velocity_xy.svg"];
    let dir = std::env::temp_dir().join(format!("boxtrack-sim-compare-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("notes.txt"), "the user's").unwrap();
    let out = dir.to_str().unwrap();
    let sim = |extra: &[&str]| sim_json(&[&["--duration", "3", "--json", "--out", out], extra].concat());

    // GIVEN a plain run's files.
    sim(&[]);
    let plain = files_under(&dir);
    for f in SINGLE_RUN {
        assert!(plain.contains(&f.to_owned()), "{f} not in {plain:?}");
    }
    // WHEN --compare runs into the same directory.
    sim(&["--compare"]);
    let compared = files_under(&dir);
    // THEN none of the plain run's files is left; the user's file is; each variant has its own.
    for f in SINGLE_RUN {
        assert!(!compared.contains(&f.to_owned()), "stale {f} left in {compared:?}");
    }
    assert_eq!(std::fs::read_to_string(dir.join("notes.txt")).unwrap(), "the user's");
    let variant_csvs: Vec<&String> = compared.iter().filter(|f| f.ends_with("/timeseries.csv")).collect();
    assert_eq!(variant_csvs.len(), 4, "{compared:?}");

    // AND one figure of the variants: two panels, four lines each with data, every legend
    // entry outside every plot area.
    let svg = std::fs::read_to_string(dir.join("compare.svg")).unwrap();
    let areas = plot_areas(&svg);
    assert_eq!(areas.len(), 2, "{svg}");
    let lines_with_data = svg.lines().filter(|l| l.starts_with("<path d=\"M")).count();
    assert_eq!(lines_with_data, 8, "4 variants × 2 panels");
    for label in ["adaptive-Q level", "constant-Q level", "adaptive-Q camera", "constant-Q camera"] {
        let ys: Vec<f64> = svg
            .lines()
            .filter(|l| l.starts_with("<text") && l.ends_with(&format!(">{label}</text>")))
            .map(|l| l.split(" y=\"").nth(1).unwrap().split('"').next().unwrap().parse().unwrap())
            .collect();
        assert_eq!(ys.len(), 2, "{label}: one legend entry per panel");
        for y in ys {
            assert!(areas.iter().all(|(top, bottom)| y < *top || y - 12.0 > *bottom), "{label} at y {y} is inside a plot {areas:?}");
        }
    }

    // AND a plain run after it leaves no variant directory or comparison behind.
    sim(&[]);
    let again = files_under(&dir);
    let mut expected: Vec<String> = SINGLE_RUN.iter().map(|f| f.to_string()).chain(["boxtrack-files.txt".into(), "notes.txt".into()]).collect();
    expected.sort();
    assert_eq!(again, expected);
    assert_eq!(std::fs::read_dir(&dir).unwrap().filter(|e| e.as_ref().unwrap().path().is_dir()).count(), 0);
}

#[test]
fn a_scenario_file_with_two_mistakes_lists_both_once_with_their_lines() {
    let text = paper_text().replacen("edge_noise_px = 2.0", "edge_noise_px = -2.0\nedge_nosie = 1", 1);
    let line = text.lines().position(|l| l == "edge_noise_px = -2.0").unwrap() + 1;
    let path = temp_file("two-mistakes.toml", &text);
    let p = path.to_str().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_boxtrack")).args(["sim", "--scenario", p, "--no-files"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    let range = format!("{p}: line {line}, column 17: `detector.edge_noise_px`: must be a finite number ≥ 0, got -2");
    let unknown = format!("{p}: line {}, column 1: `detector.edge_nosie`: unknown field `edge_nosie`", line + 1);
    assert!(err.contains(&format!("2 problems in {p}")), "{err}");
    assert_eq!(err.matches(&range).count(), 1, "{err}");
    assert_eq!(err.matches(&unknown).count(), 1, "{err}");
    assert_eq!(err.matches("edge_nosie").count(), 2, "named once in the key, once in the reason: {err}");
}
