//! `boxtrack bench`: times the estimator step on a deterministic synthetic stream.
//!
//! Owns: the timing loop and its report. Must never: be used as a test (timings are
//! machine- and load-dependent; the tests count, they do not time).
//!
//! Each timed step is a predict, a full update (box + camera position) and an adaptive-Q
//! sample, on the paper's geometry (`estimator::synthetic::bench_stream`), after a warm-up
//! that fills even a 1500-sample window. Reported: median and p99 ns per step, adaptive Q
//! on (N = 150), off, and on with N = 1500 — all with the default configuration — and the
//! paper's filter exactly (`EstimatorConfig::paper()`, N = 150), which is what filterpy can
//! replay (`--write-trace` records that run; `benches/filterpy_compare.py` compares them).

use std::io::Write as _;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{ensure, Context};

use crate::camera::Intrinsics;
use crate::estimator::synthetic::{bench_config, bench_stream, Sample, BENCH_WARMUP_STEPS};
use crate::estimator::{trace, EstimatorConfig, TargetEstimator};
use crate::geometry::CameraMount;

/// Arguments of `boxtrack bench`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Print exactly one JSON object (for scripts).
    #[arg(long)]
    pub json: bool,
    /// Timed steps per configuration.
    #[arg(long, default_value_t = 20_000)]
    pub steps: usize,
    /// Also write the trace of the paper-configuration run (the format
    /// `tests/golden/filterpy_ukf.py` replays) to this file, for `benches/filterpy_compare.py`.
    #[arg(long)]
    pub write_trace: Option<PathBuf>,
}

/// Timings of one configuration (ns per step).
struct Timing {
    median_ns: u64,
    p99_ns: u64,
    /// Share of timed steps that used the adaptive estimate of Q.
    adapted_share: f64,
}

fn percentile(sorted: &[u64], p: f64) -> u64 {
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i]
}

fn time(cfg: EstimatorConfig, samples: &[Sample]) -> anyhow::Result<Timing> {
    let mut est = TargetEstimator::new(cfg, Intrinsics::default(), CameraMount::default())?;
    let (warm, timed) = samples.split_at(BENCH_WARMUP_STEPS);
    for s in warm {
        est.step(s.t_s, &s.vehicle, s.bbox.as_ref())?;
    }
    let mut ns = Vec::with_capacity(timed.len());
    let mut adapted = 0usize;
    for s in timed {
        let t0 = Instant::now();
        let rep = est.step(s.t_s, &s.vehicle, s.bbox.as_ref());
        let dt = t0.elapsed();
        adapted += rep?.q_adapted as usize;
        ns.push(dt.as_nanos() as u64);
    }
    let c = est.counters();
    ensure!(c.resets_gap + c.resets_numerical + c.resets_coast == 0, "the bench stream reset the filter: {c:?}");
    ns.sort_unstable();
    Ok(Timing { median_ns: percentile(&ns, 0.5), p99_ns: percentile(&ns, 0.99), adapted_share: adapted as f64 / timed.len() as f64 })
}

pub fn main(args: Args) -> anyhow::Result<()> {
    ensure!(args.steps >= 100, "--steps must be at least 100");
    let samples = bench_stream(BENCH_WARMUP_STEPS + args.steps, &Intrinsics::default(), &CameraMount::default());
    let adaptive = time(bench_config(true, 150), &samples)?;
    let constant = time(bench_config(false, 150), &samples)?;
    let n1500 = time(bench_config(true, 1500), &samples)?;
    // The paper's filter (diagonal Q, windowed adaptive Q with N = 150): what filterpy replays.
    let paper_cfg = EstimatorConfig::paper();
    let paper = time(paper_cfg, &samples)?;
    if let Some(path) = &args.write_trace {
        let (text, _) = trace::record(&paper_cfg, &Intrinsics::default(), &CameraMount::default(), &samples)?;
        std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    let out = if args.json {
        let obj = serde_json::json!({
            "step_ns_median": adaptive.median_ns,
            "step_ns_p99": adaptive.p99_ns,
            "step_ns_median_constant_q": constant.median_ns,
            "step_ns_median_n1500": n1500.median_ns,
            "step_ns_median_paper": paper.median_ns,
            "steps": args.steps,
        });
        format!("{obj}\n")
    } else {
        let mut out = format!(
            "estimator step (predict + full update + adaptive Q), {} timed steps after {} warm-up\n",
            args.steps, BENCH_WARMUP_STEPS
        );
        for (name, t) in [
            ("adaptive Q, N = 150", &adaptive),
            ("constant Q", &constant),
            ("adaptive Q, N = 1500", &n1500),
            ("paper's filter", &paper),
        ] {
            out += &format!(
                "  {name:<22} median {:>6} ns   p99 {:>6} ns   (adaptive Q in use: {:.0}% of steps)\n",
                t.median_ns,
                t.p99_ns,
                100.0 * t.adapted_share
            );
        }
        out += &format!("  N = 1500 / N = 150: {:.3}\n", n1500.median_ns as f64 / adaptive.median_ns as f64);
        out
    };
    // A closed stdout (`| head`) is the reader's choice, not an error worth a panic.
    match std::io::stdout().write_all(out.as_bytes()) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => return Err(e.into()),
        _ => {}
    }
    Ok(())
}
