//! `boxtrack run --config FILE [--link URL] [--detections udp:HOST:PORT] [--tlog PATH]
//! [--dry-run]`: the live runtime next to the autopilot. Command-line values override the
//! file. Must never: hold runtime logic (that is `runtime`); this only loads, overrides,
//! installs the signal handlers and prints the summary.

use std::path::PathBuf;

use anyhow::Context;

use crate::runtime::config::Overrides;

/// Arguments of `boxtrack run`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The configuration file (TOML; `boxtrack check-config FILE` shows what it means).
    #[arg(long)]
    pub config: PathBuf,
    /// MAVLink link: udpin:HOST:PORT, udpout:HOST:PORT, tcpout:HOST:PORT, serial:DEVICE:BAUD.
    #[arg(long)]
    pub link: Option<String>,
    /// Detector datagrams: udp:HOST:PORT to bind (use 127.0.0.1 unless the detector is remote).
    #[arg(long)]
    pub detections: Option<String>,
    /// Write the tlog here (overrides `[tlog] path`).
    #[arg(long)]
    pub tlog: Option<PathBuf>,
    /// Run everything, but send no setpoint and no mode command (they go to the tlog only).
    #[arg(long)]
    pub dry_run: bool,
}

pub fn main(args: Args) -> anyhow::Result<()> {
    init_logging();
    let mut cfg = super::check_config::load(&args.config)?;
    let overrides = Overrides { link: args.link, detections: args.detections, tlog: args.tlog, dry_run: args.dry_run };
    cfg.apply(&overrides).map_err(|e| anyhow::anyhow!("bad command line: {e}"))?;
    // Before the runtime and the tlog thread exist, so they inherit it.
    crate::runtime::realtime::apply_and_log(cfg.runtime.realtime_priority);
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().context("tokio runtime")?;
    let summary = rt.block_on(crate::runtime::run(cfg, shutdown_signal()))?;
    eprintln!(
        "boxtrack run: {} setpoints sent ({} dry run, {} proof of life), {} mode requests, {} frames in, \
         detection→setpoint p50 {:?} µs, p99 {:?} µs, max {:?} µs (n = {}); tlog {:?}",
        summary.setpoints_sent,
        summary.setpoints_dry_run,
        summary.proof_of_life_sent,
        summary.mode_requests_sent,
        summary.frames_in,
        summary.latency_quantile_us(0.5),
        summary.latency_quantile_us(0.99),
        summary.latency.max_us(),
        summary.latency.count(),
        summary.tlog_path,
    );
    Ok(())
}

/// Completes on SIGINT or SIGTERM.
async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        let (Ok(mut term), Ok(mut int)) = (signal(SignalKind::terminate()), signal(SignalKind::interrupt())) else {
            // No handlers: Ctrl-C through the portable API is still there.
            let _ = tokio::signal::ctrl_c().await;
            return;
        };
        tokio::select! {
            _ = term.recv() => {}
            _ = int.recv() => {}
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_env("BOXTRACK_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).try_init();
}
