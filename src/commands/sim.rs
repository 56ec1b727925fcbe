//! `boxtrack sim` (to be written).

/// Arguments of `boxtrack sim`.
#[derive(Debug, clap::Args)]
pub struct Args {}

pub fn main(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`sim` is not implemented yet")
}
