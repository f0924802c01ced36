//! `lampd` subcommand module `soak` (being written).

/// Arguments of this subcommand.
#[derive(Debug, clap::Args)]
pub struct SoakArgs {}

/// Runs the subcommand.
pub fn run(_args: SoakArgs) -> anyhow::Result<()> {
    anyhow::bail!("`soak` is not built yet")
}
