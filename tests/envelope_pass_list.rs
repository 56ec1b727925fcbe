//! The envelope's regression gate: every cell in `tests/envelope/pass_list.txt` met every
//! one of its targets (worst of seeds 1–3, the defaults) when the list was written, and must
//! still. A change that makes a listed cell fail fails here with the cell and the metrics it
//! now misses; a cell that starts to pass is printed, to be added to the list.
//!
//! The whole grid takes ~30 s on 2 cores in release and many minutes in debug, so it runs on
//! the release build (`cargo test --release --test envelope_pass_list`, in `.ci/run`).
//! Rewrite the list after an improvement with
//! `BOXTRACK_WRITE_PASS_LIST=1 cargo test --release --test envelope_pass_list`.

use std::collections::BTreeSet;
use std::path::Path;

use boxtrack::sim::envelope::{grid, run_grid, CellResult};

const SEEDS: [u64; 3] = [1, 2, 3];

fn list_path() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/envelope/pass_list.txt")
}

fn read_list(text: &str) -> BTreeSet<String> {
    text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#')).map(str::to_owned).collect()
}

fn whole_grid() -> Vec<CellResult> {
    let cells = grid(None, f64::INFINITY).expect("the built-in grid loads");
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    run_grid(&cells, &SEEDS, threads, &|| {}).expect("every run completes")
}

#[test]
#[cfg_attr(debug_assertions, ignore = "runs the whole grid: cargo test --release --test envelope_pass_list")]
fn no_cell_on_the_pass_list_regresses() {
    let results = whole_grid();
    let passing: BTreeSet<String> = results.iter().filter(|r| r.meets_targets).map(|r| r.name.clone()).collect();
    if std::env::var_os("BOXTRACK_WRITE_PASS_LIST").is_some() {
        let mut text = String::from(
            "# Cells of `boxtrack envelope` (seeds 1-3, the defaults) that meet every one of their targets.\n\
             # tests/envelope_pass_list.rs fails if one of them stops; rewrite with\n\
             # BOXTRACK_WRITE_PASS_LIST=1 cargo test --release --test envelope_pass_list\n",
        );
        for name in &passing {
            text.push_str(name);
            text.push('\n');
        }
        std::fs::write(list_path(), text).expect("write the pass list");
        return;
    }
    let listed = read_list(&std::fs::read_to_string(list_path()).expect("tests/envelope/pass_list.txt"));
    assert!(!listed.is_empty(), "an empty pass list guards nothing");
    let names: BTreeSet<&str> = results.iter().map(|r| r.name.as_str()).collect();
    let unknown: Vec<&String> = listed.iter().filter(|n| !names.contains(n.as_str())).collect();
    assert!(unknown.is_empty(), "the pass list names cells the grid no longer has: {unknown:?}");
    let regressed: Vec<String> = results
        .iter()
        .filter(|r| listed.contains(&r.name) && !r.meets_targets)
        .map(|r| {
            let misses: Vec<String> = r.misses.iter().map(|k| format!("{k} {:.3} (target {:?})", r.worst[k], r.targets.get(k))).collect();
            format!("{}: {}", r.name, misses.join(", "))
        })
        .collect();
    let new: Vec<&String> = passing.difference(&listed).collect();
    if !new.is_empty() {
        println!("{} cells now pass and are not on the list (add them): {new:?}", new.len());
    }
    assert!(regressed.is_empty(), "{} of {} listed cells regressed:\n{}", regressed.len(), listed.len(), regressed.join("\n"));
}

#[test]
fn the_pass_list_parses_and_names_grid_cells() {
    let listed = read_list(&std::fs::read_to_string(list_path()).expect("tests/envelope/pass_list.txt"));
    let cells = grid(None, 1.0).expect("the built-in grid loads");
    for name in &listed {
        assert!(cells.iter().any(|c| &c.name == name), "{name} is not a cell of the grid");
    }
    assert!(read_list("# comment\n\npaper:base\n  u-turn:base  \n").len() == 2);
}
