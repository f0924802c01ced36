//! `lampd` subcommand module `plot_primitives` (being written).

/// Arguments of this subcommand.
#[derive(Debug, clap::Args)]
pub struct PlotPrimitivesArgs {}

/// Runs the subcommand.
pub fn run(_args: PlotPrimitivesArgs) -> anyhow::Result<()> {
    anyhow::bail!("`plot_primitives` is not built yet")
}
