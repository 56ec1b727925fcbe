//! `boxtrack sim`: the closed loop in-process on a scenario, deterministic for a seed.
//!
//! Prints a metrics table (or, with `--json`, exactly one JSON object on stdout and nothing
//! else), and writes the time series (`timeseries.csv`) and the paper-style figures (SVG) to
//! `--out`. Several seeds (`--seeds 1-5`) give one row per seed and their mean; `--compare`
//! runs adaptive vs constant Q in the level and the camera frame on the same seeds, writes
//! each variant's files to its own sub-directory and the variants' errors overlaid in one
//! figure (`record::COMPARISON_FIGURE`). `--out` holds only the last run's files: what the
//! run before wrote there is removed first, and nothing else is (`out_dir`).

use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context};
use serde::Serialize;

use crate::controller::DofSet;
use crate::estimator::config::Shape;
use crate::geometry::Frame;
use crate::out_dir::OutDir;
use crate::sim::closed_loop::{run, RunOutput, Variant};
use crate::sim::metrics::{anees_band, Metrics, Sample};
use crate::sim::record;
use crate::sim::scenario::Scenario;

/// Arguments of `boxtrack sim`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// A built-in scenario (paper, figure8, stop-and-go, occlusions, sprint, u-turn, slalom,
    /// brake, head-on, pedestrian) or a TOML file.
    #[arg(long, default_value = "paper")]
    pub scenario: String,
    /// Seed (default: the scenario's).
    #[arg(long, conflicts_with = "seeds")]
    pub seed: Option<u64>,
    /// Several seeds, `A-B` or `A,B,C`: one row each, and their mean.
    #[arg(long)]
    pub seeds: Option<String>,
    /// Directory for the CSV and the SVG figures.
    #[arg(long, default_value = "out")]
    pub out: PathBuf,
    /// Write no files.
    #[arg(long)]
    pub no_files: bool,
    /// Print one JSON object (and nothing else) on stdout.
    #[arg(long)]
    pub json: bool,
    /// Constant process noise Q = Q0 (adaptive Q off).
    #[arg(long)]
    pub constant_q: bool,
    /// Estimator frame: the level virtual camera or the real camera (the paper's).
    #[arg(long, value_enum)]
    pub frame: Option<Frame>,
    /// Controller degrees of freedom.
    #[arg(long, value_enum)]
    pub dof: Option<DofArg>,
    /// Estimator target shape model.
    #[arg(long, value_enum)]
    pub shape: Option<ShapeArg>,
    /// Scale Q0 by this factor.
    #[arg(long)]
    pub q0_scale: Option<f64>,
    /// Run adaptive vs constant Q, level vs camera frame, side by side on the same seed(s).
    #[arg(long)]
    pub compare: bool,
    /// Detection latency (ms): each frame reaches the flight core this long after its
    /// capture, stamped with its capture time (as in `run`; SITL's fake detector: 40 ms).
    #[arg(long, default_value_t = 0.0)]
    pub latency_ms: f64,
    /// Run only the first this many seconds of the scenario.
    #[arg(long)]
    pub duration: Option<f64>,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum DofArg {
    Multirotor,
    Paper,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum ShapeArg {
    Flat,
    Box,
}

/// `A-B` or `A,B,C`.
pub fn parse_seeds(text: &str) -> anyhow::Result<Vec<u64>> {
    let text = text.trim();
    if let Some((a, b)) = text.split_once('-') {
        let (a, b): (u64, u64) = (a.trim().parse().context("--seeds: start")?, b.trim().parse().context("--seeds: end")?);
        if b < a || b - a > 10_000 {
            bail!("--seeds: `{text}` is not a range A-B with A ≤ B (at most 10000 seeds)");
        }
        return Ok((a..=b).collect());
    }
    text.split(',').map(|s| s.trim().parse::<u64>().with_context(|| format!("--seeds: `{s}` is not a seed"))).collect()
}

/// One variant's runs over the seeds.
#[derive(Debug, Serialize)]
struct VariantResult {
    label: String,
    runs: Vec<Metrics>,
    mean: Metrics,
    /// 95% band of the ANEES averaged over the runs (χ²(6M)/M).
    anees_band: (f64, f64),
    /// Percentage of counted frames whose ANEES across the runs lies inside that band.
    anees_in_band_pct: f64,
}

pub fn main(args: Args) -> anyhow::Result<()> {
    let (mut scenario, source) = Scenario::load(&args.scenario).map_err(anyhow::Error::from)?;
    if let Some(d) = args.duration {
        anyhow::ensure!(d.is_finite() && d > 0.0, "--duration: must be a positive number of seconds, got {d}");
        scenario.duration_s = scenario.duration_s.min(d);
    }
    if let crate::sim::scenario::Source::File(path) = &source {
        // The scenario parsed, so it reads; a user's scenario that tunes is measured as asked,
        // with the same warning `check-config` gives.
        let text = std::fs::read_to_string(path).unwrap_or_default();
        for key in crate::tuning::tuning_overrides(&text) {
            eprintln!("{}", crate::tuning::warning(&path.display().to_string(), &key));
        }
    }
    let seeds = match (&args.seeds, args.seed) {
        (Some(s), _) => parse_seeds(s)?,
        (None, Some(s)) => vec![s],
        (None, None) => vec![scenario.seed],
    };
    let base = Variant {
        seed: None,
        frame: args.frame,
        constant_q: args.constant_q,
        q0_scale: args.q0_scale,
        dofs: args.dof.map(|d| match d {
            DofArg::Multirotor => DofSet::Multirotor,
            DofArg::Paper => DofSet::Paper,
        }),
        shape: args.shape.map(|s| match s {
            ShapeArg::Flat => Shape::Flat,
            ShapeArg::Box => Shape::Box,
        }),
        reverse_angle_law: false,
        latency_s: args.latency_ms * 1e-3,
    };
    let variants: Vec<Variant> = if args.compare {
        [(false, Frame::Level), (true, Frame::Level), (false, Frame::Camera), (true, Frame::Camera)]
            .into_iter()
            .map(|(constant_q, frame)| Variant { constant_q, frame: Some(frame), ..base })
            .collect()
    } else {
        vec![base]
    };

    let mut out_dir =
        if args.no_files { None } else { Some(OutDir::open(&args.out).with_context(|| format!("preparing {}", args.out.display()))?) };
    let mut progress = Progress::new(variants.len() * seeds.len());
    let mut results = Vec::new();
    // The first seed's samples of each variant, for the comparison figure.
    let mut first_runs: Vec<(String, Vec<Sample>)> = Vec::new();
    for v in &variants {
        let mut outputs: Vec<RunOutput> = Vec::new();
        for &seed in &seeds {
            let out = run(&scenario, &Variant { seed: Some(seed), ..*v }, &mut |f| progress.update(f))?;
            progress.next_run();
            outputs.push(out);
        }
        let label = v.label(&outputs[0].setup.estimator);
        if let Some(dir) = out_dir.as_mut() {
            let prefix = if variants.len() > 1 { format!("{}/", slug(&label)) } else { String::new() };
            write_files(dir, &prefix, &outputs[0], &format!("{} seed {} ({label})", scenario.name, outputs[0].setup.seed))?;
        }
        results.push(summarise_variant(label.clone(), &outputs, scenario.metrics.settle_s));
        if variants.len() > 1 && out_dir.is_some() {
            first_runs.push((label, outputs.swap_remove(0).samples));
        }
    }
    progress.finish();
    if let Some(dir) = out_dir.as_mut().filter(|_| !first_runs.is_empty()) {
        write_comparison(dir, &first_runs, &format!("{} seed {}", scenario.name, seeds[0]))?;
    }

    if args.json {
        let stdout = std::io::stdout();
        let mut lock = stdout.lock();
        if results.len() == 1 && seeds.len() == 1 {
            serde_json::to_writer(&mut lock, &results[0].runs[0])?;
        } else if results.len() == 1 {
            serde_json::to_writer(&mut lock, &results[0])?;
        } else {
            serde_json::to_writer(&mut lock, &serde_json::json!({ "scenario": scenario.name, "variants": results }))?;
        }
        writeln!(lock)?;
        return Ok(());
    }
    let mut text = tables(&scenario, &results);
    if !args.no_files {
        text.push_str(&format!("\nwrote {}\n", args.out.display()));
    }
    // A closed pipe (`| head`) is not an error worth a panic.
    match std::io::stdout().lock().write_all(text.as_bytes()) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(e.into()),
        _ => Ok(()),
    }
}

fn slug(label: &str) -> String {
    label.chars().map(|c| if c.is_ascii_alphanumeric() { c.to_ascii_lowercase() } else { '-' }).collect()
}

/// One run's CSV, figures and metrics, named `prefix` + file name in `dir`.
fn write_files(dir: &mut OutDir, prefix: &str, out: &RunOutput, title: &str) -> anyhow::Result<()> {
    let mut write = |name: &str, text: &str| {
        let name = format!("{prefix}{name}");
        dir.write(&name, text).map(|_| ()).with_context(|| format!("writing {name}"))
    };
    write("timeseries.csv", &record::csv(&out.samples))?;
    for (name, svg) in record::figures(&out.samples, title) {
        write(name, &svg)?;
    }
    write("metrics.json", &serde_json::to_string_pretty(&out.metrics)?)?;
    Ok(())
}

/// `--compare`'s figure of the variants (each one's first seed), next to their directories.
fn write_comparison(dir: &mut OutDir, first_runs: &[(String, Vec<Sample>)], title: &str) -> anyhow::Result<()> {
    let runs: Vec<(&str, &[Sample])> = first_runs.iter().map(|(label, samples)| (label.as_str(), samples.as_slice())).collect();
    dir.write(record::COMPARISON_FIGURE, &record::comparison_figure(&runs, title)).map(|_| ()).context("writing the comparison figure")
}

/// Mean of each figure over the runs (wall_s summed; counts summed).
fn mean_metrics(runs: &[Metrics]) -> Metrics {
    let n = runs.len() as f64;
    let avg = |f: fn(&Metrics) -> f64| runs.iter().map(f).sum::<f64>() / n;
    Metrics {
        scenario: runs[0].scenario.clone(),
        seed: 0,
        pos_err_pct_mean: avg(|m| m.pos_err_pct_mean),
        pos_err_pct_p95: avg(|m| m.pos_err_pct_p95),
        vel_rmse: avg(|m| m.vel_rmse),
        in_fov_pct: avg(|m| m.in_fov_pct),
        full_view_pct: avg(|m| m.full_view_pct),
        dist_err_rms: avg(|m| m.dist_err_rms),
        anees: avg(|m| m.anees),
        nees_out_pct: avg(|m| m.nees_out_pct),
        anees9: avg(|m| m.anees9),
        anees_feat: avg(|m| m.anees_feat),
        nis_mean: avg(|m| m.nis_mean),
        nis_out_pct: avg(|m| m.nis_out_pct),
        detected_pct: avg(|m| m.detected_pct),
        no_estimate_pct: avg(|m| m.no_estimate_pct),
        occlusions: runs.iter().map(|m| m.occlusions).sum(),
        reacquired: runs.iter().map(|m| m.reacquired).sum(),
        max_reacquire_s: runs.iter().map(|m| m.max_reacquire_s).fold(0.0, f64::max),
        max_tilt_deg: runs.iter().map(|m| m.max_tilt_deg).fold(0.0, f64::max),
        estimator_resets: runs.iter().map(|m| m.estimator_resets).sum(),
        steps: runs.iter().map(|m| m.steps).sum(),
        frames: runs.iter().map(|m| m.frames).sum(),
        wall_s: runs.iter().map(|m| m.wall_s).sum(),
    }
}

fn summarise_variant(label: String, outputs: &[RunOutput], settle_s: f64) -> VariantResult {
    let runs: Vec<Metrics> = outputs.iter().map(|o| o.metrics.clone()).collect();
    let band = anees_band(outputs.len());
    // Per counted frame, the NEES averaged over the runs (same time grid in every run).
    let per_run: Vec<Vec<Option<f64>>> =
        outputs.iter().map(|o| o.samples.iter().filter(|s| s.is_frame && s.t_s >= settle_s).map(|s| s.nees).collect()).collect();
    let n_frames = per_run.iter().map(Vec::len).min().unwrap_or(0);
    let mut inside = 0;
    let mut total = 0;
    for k in 0..n_frames {
        let vals: Option<Vec<f64>> = per_run.iter().map(|r| r[k]).collect();
        if let Some(vals) = vals {
            let a = vals.iter().sum::<f64>() / vals.len() as f64;
            total += 1;
            inside += (a >= band.0 && a <= band.1) as usize;
        }
    }
    let anees_in_band_pct = if total == 0 { f64::NAN } else { 100.0 * inside as f64 / total as f64 };
    VariantResult { label, mean: mean_metrics(&runs), runs, anees_band: band, anees_in_band_pct }
}

/// The rows of the table: name, unit, getter, decimals.
type Row = (&'static str, fn(&Metrics) -> f64, usize);

const ROWS: &[Row] = &[
    ("pos err mean (% range)", |m| m.pos_err_pct_mean, 2),
    ("pos err p95 (% range)", |m| m.pos_err_pct_p95, 2),
    ("vel RMSE horiz (m/s)", |m| m.vel_rmse, 3),
    ("in FOV (% frames)", |m| m.in_fov_pct, 2),
    ("fully in view (% frames)", |m| m.full_view_pct, 2),
    ("distance err RMS (m)", |m| m.dist_err_rms, 3),
    ("ANEES (n=6)", |m| m.anees, 2),
    ("NEES outside 95% (%)", |m| m.nees_out_pct, 1),
    ("ANEES (n=9)", |m| m.anees9, 2),
    ("ANEES features (n=3)", |m| m.anees_feat, 2),
    ("NIS mean (m=3)", |m| m.nis_mean, 2),
    ("NIS outside 95% (%)", |m| m.nis_out_pct, 1),
    ("detected (% frames)", |m| m.detected_pct, 1),
    ("no estimate (% frames)", |m| m.no_estimate_pct, 2),
    ("occlusions re-acquired", |m| m.reacquired as f64, 0),
    ("occlusions", |m| m.occlusions as f64, 0),
    ("longest re-acquire (s)", |m| m.max_reacquire_s, 2),
    ("max tilt (deg)", |m| m.max_tilt_deg, 1),
    ("estimator resets", |m| m.estimator_resets as f64, 0),
    ("steps", |m| m.steps as f64, 0),
    ("wall (s)", |m| m.wall_s, 3),
];

fn tables(scenario: &Scenario, results: &[VariantResult]) -> String {
    use std::fmt::Write as _;
    let mut o = String::new();
    let _ = writeln!(o, "scenario `{}`: {}", scenario.name, scenario.description);
    // Columns: one per variant (its mean); with one variant and several seeds, one per seed
    // and the mean.
    let (headers, columns): (Vec<String>, Vec<&Metrics>) = if results.len() == 1 && results[0].runs.len() > 1 {
        let r = &results[0];
        let mut h: Vec<String> = r.runs.iter().map(|m| format!("seed {}", m.seed)).collect();
        h.push("mean".into());
        let mut c: Vec<&Metrics> = r.runs.iter().collect();
        c.push(&r.mean);
        (h, c)
    } else if results.len() == 1 {
        (vec![format!("{} seed {}", results[0].label, results[0].runs[0].seed)], vec![&results[0].runs[0]])
    } else {
        (results.iter().map(|r| r.label.clone()).collect(), results.iter().map(|r| if r.runs.len() > 1 { &r.mean } else { &r.runs[0] }).collect())
    };
    let w = headers.iter().map(|h| h.len()).max().unwrap_or(8).max(9);
    let _ = write!(o, "{:<26}", "");
    for h in &headers {
        let _ = write!(o, " {h:>w$}");
    }
    let _ = writeln!(o);
    for (name, get, dec) in ROWS {
        let _ = write!(o, "{name:<26}");
        for m in &columns {
            let _ = write!(o, " {:>w$.dec$}", get(m), dec = *dec);
        }
        let _ = writeln!(o);
    }
    for r in results.iter().filter(|r| r.runs.len() > 1) {
        let _ = writeln!(
            o,
            "{}: ANEES over {} runs {:.2}, 95% band [{:.2}, {:.2}], per-frame ANEES inside the band {:.1}% of frames",
            r.label,
            r.runs.len(),
            r.mean.anees,
            r.anees_band.0,
            r.anees_band.1,
            r.anees_in_band_pct
        );
    }
    o
}

/// A progress bar on stderr, only when stderr is a terminal and the work has taken more than
/// a second.
struct Progress {
    enabled: bool,
    started: Instant,
    runs: usize,
    done: usize,
    shown: bool,
}

impl Progress {
    fn new(runs: usize) -> Self {
        Self { enabled: std::io::stderr().is_terminal(), started: Instant::now(), runs, done: 0, shown: false }
    }

    fn update(&mut self, fraction_of_run: f64) {
        if !self.enabled || self.started.elapsed().as_secs_f64() < 1.0 {
            return;
        }
        let total = (self.done as f64 + fraction_of_run) / self.runs as f64;
        let filled = (total * 40.0).round() as usize;
        eprint!("\r[{}{}] {:3.0}%  run {}/{}", "#".repeat(filled), ".".repeat(40 - filled.min(40)), 100.0 * total, (self.done + 1).min(self.runs), self.runs);
        self.shown = true;
    }

    fn next_run(&mut self) {
        self.done += 1;
    }

    fn finish(&self) {
        if self.shown {
            eprint!("\r{}\r", " ".repeat(64));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_parse_as_ranges_and_lists() {
        assert_eq!(parse_seeds("1-5").unwrap(), vec![1, 2, 3, 4, 5]);
        assert_eq!(parse_seeds("3,7, 9").unwrap(), vec![3, 7, 9]);
        assert!(parse_seeds("5-1").is_err());
        assert!(parse_seeds("x").is_err());
    }
}
