//! `boxtrack run` (to be written).

/// Arguments of `boxtrack run`.
#[derive(Debug, clap::Args)]
pub struct Args {}

pub fn main(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`run` is not implemented yet")
}
