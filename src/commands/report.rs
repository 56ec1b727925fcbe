//! `boxtrack report TLOG [--out report.html] [--config FILE]`: a flight's tlog as one
//! self-contained HTML page (summary, plots, messages). Must never: fail on a log that lacks
//! records or ends mid-record (the page says what it did not find), or write over the tlog.

use std::path::PathBuf;

use anyhow::Context;

use crate::report::html::{page, PageOptions};
use crate::runtime::config::RunConfig;

/// Arguments of `boxtrack report`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The flight record written by `boxtrack run`.
    pub tlog: PathBuf,
    /// Where to write the page (default: the tlog's name with `.html`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// The configuration the flight ran with (for d_exp; default: the built-in default).
    #[arg(long)]
    pub config: Option<PathBuf>,
}

pub fn main(args: Args) -> anyhow::Result<()> {
    let (cfg, source) = match &args.config {
        Some(p) => (super::check_config::load(p)?, format!("from {}", p.display())),
        None => (RunConfig::default(), "the default; pass --config for the flight's".to_owned()),
    };
    let flight = crate::report::read(&args.tlog).with_context(|| format!("cannot read {}", args.tlog.display()))?;
    let out = args.out.clone().unwrap_or_else(|| args.tlog.with_extension("html"));
    anyhow::ensure!(out != args.tlog, "--out {} is the tlog itself", out.display());
    let html = page(&flight, &PageOptions { d_exp_m: cfg.controller.d_exp_m, d_exp_source: source });
    std::fs::write(&out, html).with_context(|| format!("cannot write {}", out.display()))?;
    let lacks = if flight.missing.is_empty() { String::new() } else { format!("; not found: {}", flight.missing.join(", ")) };
    eprintln!(
        "boxtrack report: {} ({} records, {:.1} s{}{}) -> {}",
        args.tlog.display(),
        flight.records,
        flight.duration_s(),
        if flight.truncated_tail { ", cut short" } else { "" },
        lacks,
        out.display()
    );
    Ok(())
}
