//! `lampd` subcommand module `eval` (being written).

/// Arguments of this subcommand.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {}

/// Runs the subcommand.
pub fn run(_args: EvalArgs) -> anyhow::Result<()> {
    anyhow::bail!("`eval` is not built yet")
}
