//! `boxtrack envelope`: the built-in grid of conditions × scenarios (`sim::envelope`), each
//! cell over several seeds, on all cores.
//!
//! Prints a table (worst seed per cell) and the summary on stdout, or with `--json` exactly
//! one JSON object (`cells`, `summary`) and nothing else; a progress bar on stderr; with
//! `--out DIR`, the heat map `DIR/envelope.svg`. Exits 0 whatever the targets show: it
//! reports, it does not judge.

use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use serde::Serialize;

use crate::commands::sim::parse_seeds;
use crate::sim::envelope::{columns, fmt, grid_with, heat_map, run_grid, summarise, CellResult, Summary};

/// Arguments of `boxtrack envelope`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Seeds for every cell, `A-B` or `A,B,C`.
    #[arg(long, default_value = "1-3")]
    pub seeds: String,
    /// Only the cells whose name (`scenario:condition`) contains this.
    #[arg(long)]
    pub filter: Option<String>,
    /// Print one JSON object (and nothing else) on stdout.
    #[arg(long)]
    pub json: bool,
    /// Directory for the heat map (`envelope.svg`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Worker threads (default: the number of cores). The result does not depend on it.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Cut each scenario to this many simulated seconds (default: each runs its whole length;
    /// the whole grid then takes about 20 s on 2 cores).
    #[arg(long)]
    pub duration: Option<f64>,
    /// A candidate tuning to measure: a TOML file with only `[estimator]` and `[controller]`
    /// tables, laid key by key over every scenario (the defaults elsewhere). For comparing a
    /// configuration over the whole grid before it becomes the default.
    #[arg(long)]
    pub tuning: Option<PathBuf>,
}

#[derive(Serialize)]
struct Report<'a> {
    seeds: &'a [u64],
    /// The cut (s), `null` for whole scenarios.
    duration_cap_s: Option<f64>,
    threads: usize,
    wall_s: f64,
    cells: &'a [CellResult],
    summary: &'a Summary,
}

pub fn main(args: Args) -> anyhow::Result<()> {
    let wall = Instant::now();
    let seeds = parse_seeds(&args.seeds)?;
    let cap_s = args.duration.unwrap_or(f64::INFINITY);
    anyhow::ensure!(cap_s >= 1.0, "--duration: must be at least 1 s, got {cap_s}");
    let tuning = match &args.tuning {
        None => None,
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?;
            Some(text.parse::<toml::Table>().with_context(|| format!("--tuning {}", p.display()))?)
        }
    };
    let cells = grid_with(args.filter.as_deref(), cap_s, tuning.as_ref())?;
    anyhow::ensure!(!cells.is_empty(), "--filter {:?}: no cell matches", args.filter.as_deref().unwrap_or(""));
    let threads = args.threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())).max(1);
    let bar = indicatif::ProgressBar::with_draw_target(Some((cells.len() * seeds.len()) as u64), indicatif::ProgressDrawTarget::stderr());
    bar.set_style(
        indicatif::ProgressStyle::with_template("envelope {bar:40} {pos}/{len} runs, {elapsed} (eta {eta})")
            .expect("valid template"),
    );
    let results = run_grid(&cells, &seeds, threads, &|| bar.inc(1))?;
    bar.finish_and_clear();
    let summary = summarise(&results);
    let wall_s = wall.elapsed().as_secs_f64();
    if let Some(dir) = &args.out {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let path = dir.join("envelope.svg");
        std::fs::write(&path, heat_map(&results)).with_context(|| format!("writing {}", path.display()))?;
    }
    let mut stdout = std::io::stdout().lock();
    if args.json {
        let report = Report { seeds: &seeds, duration_cap_s: args.duration, threads, wall_s, cells: &results, summary: &summary };
        writeln!(stdout, "{}", serde_json::to_string(&report)?)?;
    } else {
        write!(stdout, "{}", table(&results, &summary))?;
        let cut = args.duration.map_or(String::new(), |d| format!(", cut to {d} s"));
        writeln!(stdout, "{} runs ({} cells × {} seeds{cut}) in {wall_s:.1} s on {threads} threads", summary.runs, summary.cells, seeds.len())?;
        if let Some(dir) = &args.out {
            writeln!(stdout, "heat map: {}", dir.join("envelope.svg").display())?;
        }
    }
    Ok(())
}

/// The table: worst seed per cell, then the summary.
pub fn table(results: &[CellResult], summary: &Summary) -> String {
    let cols = columns();
    let name_w = results.iter().map(|r| r.name.chars().count()).max().unwrap_or(4).max(4);
    let mut s = format!("{:<name_w$}", "cell (worst seed)");
    for c in &cols {
        s.push_str(&format!(" {:>8}", c.header));
    }
    s.push_str("  misses\n");
    s.push_str(&format!("{:<name_w$}", "target"));
    for c in &cols {
        let t = c.target.map(|t| format!("{}{}", if c.better == crate::sim::envelope::Better::Higher { "≥" } else { "≤" }, fmt(c, t)));
        s.push_str(&format!(" {:>8}", t.unwrap_or_default()));
    }
    s.push('\n');
    for r in results {
        s.push_str(&format!("{:<name_w$}", r.name));
        for c in &cols {
            let v = r.worst[c.key];
            let mark = if r.meets(c) { " " } else { "*" };
            s.push_str(&format!(" {:>7}{mark}", fmt(c, v)));
        }
        s.push_str(&format!("  {}\n", if r.misses.is_empty() { "-".to_owned() } else { r.misses.join(",") }));
    }
    s.push_str(&format!(
        "\n{} of {} cells meet every target (* marks a miss of the cell's target: blackouts ≥ {} s loosen pos% to ≤3, p95% to ≤15 and vel to ≤0.5; a steady target ({}) with noise ≤ {} px tightens vel to ≤0.15; blackouts ask reacq% 100).",
        summary.meeting_targets,
        summary.cells,
        crate::sim::envelope::LONG_BLACKOUT_S,
        crate::sim::envelope::MANOEUVRE_FREE.join(", "),
        crate::sim::envelope::TIGHT_VELOCITY_MAX_NOISE_PX,
    ));
    let by: Vec<String> = summary.meeting_by_metric.iter().map(|(k, n)| format!("{k} {n}")).collect();
    s.push_str(&format!(" Cells meeting each: {}.\n", by.join(", ")));
    s.push_str("Worst cell per metric:");
    for w in &summary.worst {
        let c = cols.iter().find(|c| c.key == w.metric).expect("a column");
        s.push_str(&format!(" {} {} ({});", w.metric, fmt(c, w.value), w.cell));
    }
    s.push('\n');
    s
}
