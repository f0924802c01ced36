//! `lampd` subcommand module `serve` (being written).

/// Arguments of this subcommand.
#[derive(Debug, clap::Args)]
pub struct ServeArgs {}

/// Runs the subcommand.
pub fn run(_args: ServeArgs) -> anyhow::Result<()> {
    anyhow::bail!("`serve` is not built yet")
}
