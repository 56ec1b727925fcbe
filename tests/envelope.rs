//! `boxtrack envelope` as a command, on a small `--filter` of the grid: one JSON object with
//! the cells and the summary, the same result on 1 and 2 threads, a table, a heat map. Not a
//! test of the targets (the envelope reports them; docs/envelope.md has the measured table).

use std::process::Command;

fn envelope(args: &[&str]) -> std::process::Output {
    let out = Command::new(env!("CARGO_BIN_EXE_boxtrack")).arg("envelope").args(args).output().expect("run boxtrack");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    out
}

fn json(args: &[&str]) -> serde_json::Value {
    let out = envelope(args);
    let stdout = String::from_utf8(out.stdout).unwrap();
    assert_eq!(stdout.trim().lines().count(), 1, "one JSON object, nothing else: {stdout}");
    serde_json::from_str(stdout.trim()).expect("JSON")
}

#[test]
fn a_filtered_grid_gives_one_object_and_does_not_depend_on_the_thread_count() {
    let one = json(&["--filter", "u-turn:noise", "--seeds", "1-2", "--json", "--threads", "1"]);
    let two = json(&["--filter", "u-turn:noise", "--seeds", "1-2", "--json", "--threads", "2"]);
    let cells = one["cells"].as_array().unwrap();
    // 0.5, 1, 3, 5, 8 px (2 px is u-turn's own: its base cell, which the filter leaves out).
    let names: Vec<&str> = cells.iter().map(|c| c["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["u-turn:noise-0.5px", "u-turn:noise-1px", "u-turn:noise-3px", "u-turn:noise-5px", "u-turn:noise-8px"]);
    for c in cells {
        assert_eq!(c["runs"].as_array().unwrap().len(), 2);
        assert_eq!(c["condition"]["kind"], "edge_noise");
        for key in ["in_view_pct", "pos_mean_pct", "pos_p95_pct", "vel_rmse", "anees", "resets_outside", "min_range", "max_tilt_deg"] {
            assert!(c["worst"].get(key).is_some() && c["mean"].get(key).is_some(), "{key} in {c}");
        }
    }
    assert_eq!(one["cells"], two["cells"], "the result must not depend on the thread count");
    let s = &one["summary"];
    assert_eq!(s["cells"], 5);
    assert_eq!(s["runs"], 10);
    assert!(s["meeting_targets"].as_u64().unwrap() <= 5);
    assert!(s["worst"].as_array().unwrap().iter().any(|w| w["metric"] == "vel_rmse"));
}

#[test]
fn the_table_names_every_cell_and_the_heat_map_has_a_row_per_cell() {
    let dir = std::env::temp_dir().join(format!("boxtrack-envelope-{}", std::process::id()));
    let out = envelope(&["--filter", "brake:latency", "--seeds", "1", "--out", dir.to_str().unwrap()]);
    let table = String::from_utf8(out.stdout).unwrap();
    assert!(table.contains("brake:latency-80ms"), "{table}");
    assert!(table.contains("of 1 cells meet every target"), "{table}");
    let svg = std::fs::read_to_string(dir.join("envelope.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("brake:latency-80ms"));
    // Nine metric squares and the verdict.
    assert_eq!(svg.matches("<rect x=").count(), 10);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_filter_that_matches_nothing_is_an_error() {
    let out = Command::new(env!("CARGO_BIN_EXE_boxtrack")).args(["envelope", "--filter", "no-such-cell"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no cell matches"));
}
