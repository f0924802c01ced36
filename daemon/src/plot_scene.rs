//! `lampd` subcommand module `plot_scene` (being written).

/// Arguments of this subcommand.
#[derive(Debug, clap::Args)]
pub struct PlotSceneArgs {}

/// Runs the subcommand.
pub fn run(_args: PlotSceneArgs) -> anyhow::Result<()> {
    anyhow::bail!("`plot_scene` is not built yet")
}
