//! `boxtrack check-config` (to be written).

/// Arguments of `boxtrack check-config`.
#[derive(Debug, clap::Args)]
pub struct Args {}

pub fn main(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`check-config` is not implemented yet")
}
