//! `lampd` subcommand module `plot_map` (being written).

/// Arguments of this subcommand.
#[derive(Debug, clap::Args)]
pub struct PlotMapArgs {}

/// Runs the subcommand.
pub fn run(_args: PlotMapArgs) -> anyhow::Result<()> {
    anyhow::bail!("`plot_map` is not built yet")
}
