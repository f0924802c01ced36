//! `lampd` subcommand module `train` (being written).

/// Arguments of this subcommand.
#[derive(Debug, clap::Args)]
pub struct TrainArgs {}

/// Runs the subcommand.
pub fn run(_args: TrainArgs) -> anyhow::Result<()> {
    anyhow::bail!("`train` is not built yet")
}
