//! `boxtrack check-config FILE`: validates a `run` configuration and prints the effective
//! configuration (defaults filled in) as TOML on stdout, then a verdict line on stderr. A bad
//! file exits 2 with every problem found on stderr, one a line (the file, the line and column,
//! the key, the reason: `config::parse_toml`), then the verdict line. Every key of the file that overrides a
//! tuning default (`crate::tuning::TUNING_KEYS`) gets a warning on stderr: the file is valid,
//! but it flies a configuration that `boxtrack envelope` did not measure. Also reads the
//! signing key file (if configured), since `run` would
//! fail on it. Must never: open the link or any socket, or print the signing key.

use std::path::PathBuf;

use anyhow::Context;

use crate::config::{ConfigError, ConfigErrors};
use crate::runtime::config::{Overrides, RunConfig};

/// Arguments of `boxtrack check-config`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The configuration file (TOML).
    pub file: PathBuf,
}

/// Ok(true) for a valid file, Ok(false) when it is not (exit 2; every problem and the
/// verdict are on stderr); Err when it cannot be read.
pub fn main(args: Args) -> anyhow::Result<bool> {
    let text = std::fs::read_to_string(&args.file).with_context(|| format!("cannot read {}", args.file.display()))?;
    let what = args.file.display().to_string();
    let cfg = match RunConfig::from_toml(&text, &what) {
        Ok(cfg) => cfg,
        Err(errors) => return Ok(refuse(&what, &errors)),
    };
    for key in crate::tuning::tuning_overrides(&text) {
        eprintln!("{}", crate::tuning::warning(&what, &key));
    }
    if let Err(e) = cfg.security.load_key() {
        let key = "security.signing_key_file";
        let e = ConfigError { at: crate::config::locate_key(&text, key), ..ConfigError::new(key, e.to_string()) };
        return Ok(refuse(&what, &e.into()));
    }
    if let Some(p) = cfg.tlog.path.as_ref().filter(|p| p.exists()) {
        eprintln!("note: [tlog] path {} exists; `run` will refuse to overwrite it", p.display());
    }
    print!("{}", cfg.to_toml());
    // The verdict on stderr: stdout stays a TOML file that can be saved and used.
    eprintln!(
        "check-config: {} is valid (link {}, autopilot {:?}, {:?} mode, engage {:?}, tlog {})",
        args.file.display(),
        cfg.link.url,
        cfg.autopilot.flavour,
        cfg.runtime.mode,
        cfg.runtime.engage,
        cfg.tlog.path.as_ref().map_or("none".to_owned(), |p| p.display().to_string())
    );
    Ok(true)
}

/// Prints every problem and the verdict; false, for `main`'s result.
fn refuse(what: &str, errors: &ConfigErrors) -> bool {
    eprintln!("{}", errors.listing(what));
    eprintln!("check-config: {what} is not valid: {}", errors.count());
    false
}

/// Reads and validates a configuration file; the error lists every problem, each with the
/// file, line and column, key and why.
pub fn load(path: &std::path::Path) -> anyhow::Result<RunConfig> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let what = path.display().to_string();
    RunConfig::from_toml(&text, &what).map_err(|e| anyhow::anyhow!("bad configuration: {}", e.report(&what)))
}

/// The configuration file and the command-line values that override it, for the commands
/// that talk to the autopilot (`run`, `doctor`).
#[derive(Debug, clap::Args)]
pub struct ConfigArgs {
    /// The configuration file (TOML; `boxtrack check-config FILE` shows what it means).
    #[arg(long)]
    pub config: PathBuf,
    /// MAVLink link (overrides `[link] url`): udpin:HOST:PORT, udpout:HOST:PORT,
    /// tcpout:HOST:PORT, serial:DEVICE:BAUD.
    #[arg(long)]
    pub link: Option<String>,
    /// Detector datagrams: udp:HOST:PORT to bind (overrides `[detection] bind`; use 127.0.0.1
    /// unless the detector is remote).
    #[arg(long)]
    pub detections: Option<String>,
}

impl ConfigArgs {
    /// The file's configuration with these values, `tlog` and `dry_run` applied over it.
    pub fn load(&self, tlog: Option<PathBuf>, dry_run: bool) -> anyhow::Result<RunConfig> {
        let mut cfg = load(&self.config)?;
        let overrides = Overrides { link: self.link.clone(), detections: self.detections.clone(), tlog, dry_run };
        cfg.apply(&overrides).map_err(|e| anyhow::anyhow!("bad command line: {e}"))?;
        Ok(cfg)
    }
}
