//! `boxtrack run --config FILE [--link URL] [--detections udp:HOST:PORT] [--tlog PATH]
//! [--dry-run]`: the live runtime next to the autopilot. Command-line values override the
//! file. Must never: hold runtime logic (that is `runtime`); this only loads, overrides,
//! installs the signal handlers and prints the summary.

use std::path::PathBuf;

use anyhow::Context;


/// Arguments of `boxtrack run`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub setup: super::check_config::ConfigArgs,
    /// Write the tlog here (overrides `[tlog] path`).
    #[arg(long)]
    pub tlog: Option<PathBuf>,
    /// Run everything, but send no setpoint and no mode command (they go to the tlog only).
    #[arg(long)]
    pub dry_run: bool,
}

pub fn main(args: Args) -> anyhow::Result<()> {
    init_logging();
    let cfg = args.setup.load(args.tlog, args.dry_run)?;
    // Before the runtime and the tlog thread exist, so they inherit it.
    crate::runtime::realtime::apply_and_log(cfg.runtime.realtime_priority);
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().context("tokio runtime")?;
    let summary = rt.block_on(crate::runtime::run(cfg, shutdown_signal()))?;
    let us = |v: Option<u32>| v.map_or("–".to_owned(), |v| format!("{v} µs"));
    let latency = if summary.latency.count() == 0 {
        "no box-triggered setpoint".to_owned()
    } else {
        format!(
            "detection→setpoint p50 {}, p99 {}, max {} (n = {})",
            us(summary.latency_quantile_us(0.5)),
            us(summary.latency_quantile_us(0.99)),
            us(summary.latency.max_us()),
            summary.latency.count()
        )
    };
    eprintln!(
        "boxtrack run: {} setpoints sent ({} dry run, {} proof of life), {} mode requests, {} frames in \
         ({} garbage bytes, {} CRC failures), {latency}; tlog {}",
        summary.setpoints_sent,
        summary.setpoints_dry_run,
        summary.proof_of_life_sent,
        summary.mode_requests_sent,
        summary.frames_in,
        summary.link_garbage_bytes,
        summary.link_crc_errors,
        summary.tlog_path.as_ref().map_or("none".to_owned(), |p| p.display().to_string()),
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

/// Logs to stderr; colour only on a terminal and never with `NO_COLOR` set (no-color.org),
/// so redirected logs and the journal get plain text.
pub(crate) fn init_logging() {
    use std::io::IsTerminal;
    let filter = tracing_subscriber::EnvFilter::try_from_env("BOXTRACK_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let ansi = use_colour(std::io::stderr().is_terminal(), std::env::var_os("NO_COLOR").as_deref());
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_ansi(ansi).with_writer(std::io::stderr).try_init();
}

/// Colour only on a terminal, and not when `NO_COLOR` is set to anything but the empty string
/// (no-color.org).
fn use_colour(stderr_is_terminal: bool, no_color: Option<&std::ffi::OsStr>) -> bool {
    stderr_is_terminal && no_color.is_none_or(|v| v.is_empty())
}

#[cfg(test)]
mod tests {
    use super::use_colour;
    use std::ffi::OsStr;

    #[test]
    fn colour_only_on_a_terminal_and_never_with_no_color() {
        assert!(use_colour(true, None));
        assert!(!use_colour(false, None), "a pipe or a file gets plain text");
        assert!(!use_colour(true, Some(OsStr::new("1"))), "NO_COLOR=1 on a terminal");
        assert!(use_colour(true, Some(OsStr::new(""))), "an empty NO_COLOR is unset (no-color.org)");
        assert!(!use_colour(false, Some(OsStr::new("1"))));
    }
}
