//! Wall time of whole simulated runs in release: `cargo bench --bench sim`.
//!
//! A plain timing harness (no criterion: one run is ~0.1 s, and the figure wanted is the
//! time of a whole 223-s run, not a per-iteration statistic). Runs each built-in scenario
//! `REPEATS` times on seed 1 and prints the minimum and median wall time, and the ratio of
//! simulated to wall time. Target: the 223-s `paper` run in ≤ 0.5 s.

use std::time::Instant;

use boxtrack::sim::closed_loop::{run, Variant};
use boxtrack::sim::scenario::{Scenario, BUILTIN};

const REPEATS: usize = 7;

fn main() {
    // `cargo bench` passes `--bench`; a filter argument selects scenarios by name.
    let filter: Option<String> = std::env::args().skip(1).find(|a| !a.starts_with('-'));
    println!("{:<12} {:>9} {:>10} {:>10} {:>12}", "scenario", "sim (s)", "min (s)", "median (s)", "sim/wall");
    for (name, _) in BUILTIN.iter().filter(|(n, _)| filter.as_deref().is_none_or(|f| n.contains(f))) {
        let (s, _) = Scenario::load(name).expect("built-in");
        let mut times: Vec<f64> = (0..REPEATS)
            .map(|_| {
                let t0 = Instant::now();
                let out = run(&s, &Variant { seed: Some(1), ..Variant::default() }, &mut |_| {}).expect("run");
                std::hint::black_box(out.metrics.pos_err_pct_mean);
                t0.elapsed().as_secs_f64()
            })
            .collect();
        times.sort_by(f64::total_cmp);
        let (min, median) = (times[0], times[REPEATS / 2]);
        println!("{name:<12} {:>9.0} {min:>10.4} {median:>10.4} {:>12.0}", s.duration_s, s.duration_s / median);
    }
}
