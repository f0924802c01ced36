//! `lampd` subcommand module `demo` (being written).

/// Arguments of this subcommand.
#[derive(Debug, clap::Args)]
pub struct DemoArgs {}

/// Runs the subcommand.
pub fn run(_args: DemoArgs) -> anyhow::Result<()> {
    anyhow::bail!("`demo` is not built yet")
}
