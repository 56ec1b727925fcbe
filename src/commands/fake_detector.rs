//! `boxtrack fake-detector` (to be written).

/// Arguments of `boxtrack fake-detector`.
#[derive(Debug, clap::Args)]
pub struct Args {}

pub fn main(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`fake-detector` is not implemented yet")
}
