//! `boxtrack check-config FILE`: validates a `run` configuration and prints the effective
//! configuration (defaults filled in) as TOML. Must never: open the link or any socket.

use std::path::PathBuf;

use anyhow::Context;

use crate::runtime::config::RunConfig;

/// Arguments of `boxtrack check-config`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The configuration file (TOML).
    pub file: PathBuf,
}

pub fn main(args: Args) -> anyhow::Result<()> {
    let cfg = load(&args.file)?;
    print!("{}", cfg.to_toml());
    Ok(())
}

/// Reads and validates a configuration file; the error names the file, the key and why.
pub fn load(path: &std::path::Path) -> anyhow::Result<RunConfig> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let what = path.display().to_string();
    RunConfig::from_toml(&text, &what).map_err(|e| anyhow::anyhow!("bad configuration {what}: {e}"))
}
