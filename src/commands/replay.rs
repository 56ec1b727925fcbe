//! `boxtrack replay TLOG --config FILE [--json] [--what-if]`: re-runs the estimator from a
//! flight's tlog and says whether it reproduces the recorded estimates (exit 1 if not,
//! unless `--what-if` asks for the comparison on purpose). Must never: hold replay logic (that
//! is `crate::replay`); this only loads, runs and prints.

use std::path::PathBuf;

use anyhow::Context;

use crate::replay::{replay, ReplayReport};
use crate::tlog::TlogReader;

/// Arguments of `boxtrack replay`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The flight record written by `boxtrack run`.
    pub tlog: PathBuf,
    /// The configuration the flight ran with (its `[estimator]`, `[camera]`, `[autopilot]`).
    #[arg(long)]
    pub config: PathBuf,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
    /// A comparison on purpose (another config, a changed estimator): exit 0 even when the
    /// replay differs. Without it a replay that does not reproduce the flight exits 1.
    #[arg(long)]
    pub what_if: bool,
}

pub fn main(args: Args) -> anyhow::Result<()> {
    let cfg = super::check_config::load(&args.config)?;
    let reader = TlogReader::open(&args.tlog).with_context(|| format!("cannot open {}", args.tlog.display()))?;
    let report = replay(&cfg, reader).with_context(|| format!("replaying {}", args.tlog.display()))?;
    if args.json {
        println!("{}", json(&report));
    } else {
        print!("{}", text(&report));
    }
    if !report.identical() && !args.what_if {
        eprintln!(
            "boxtrack replay: the replay does not reproduce the flight's estimates; replay with the flight's own \
             config, or pass --what-if for a comparison on purpose"
        );
        std::process::exit(1);
    }
    Ok(())
}

fn json(r: &ReplayReport) -> serde_json::Value {
    serde_json::json!({
        "records": r.records,
        "undecodable": r.undecodable,
        "detections": r.detections,
        "selected": r.selected,
        "no_pose": r.no_pose,
        "resets": r.resets,
        "recorded_steps": r.recorded_steps,
        "replayed_steps": r.replayed_steps,
        "matched_steps": r.matched.len(),
        "only_recorded": r.only_recorded.len(),
        "only_replayed": r.only_replayed.len(),
        // Infinity (NaN on one side only) is not JSON: null then.
        "max_abs_diff": r.max_abs_diff().is_finite().then(|| r.max_abs_diff()),
        "identical": r.identical(),
    })
}

fn text(r: &ReplayReport) -> String {
    format!(
        "records {} ({} undecodable), detections {} ({} with a box, {} without a pose), resets {}\n\
         steps: recorded {}, replayed {}, matched {}, only recorded {}, only replayed {}\n\
         max abs difference {:e}\n\
         {}\n",
        r.records,
        r.undecodable,
        r.detections,
        r.selected,
        r.no_pose,
        r.resets,
        r.recorded_steps,
        r.replayed_steps,
        r.matched.len(),
        r.only_recorded.len(),
        r.only_replayed.len(),
        r.max_abs_diff(),
        if r.identical() { "bit-identical" } else { "NOT identical" }
    )
}
