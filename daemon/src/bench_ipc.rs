//! `lampd` subcommand module `bench_ipc` (being written).

/// Arguments of this subcommand.
#[derive(Debug, clap::Args)]
pub struct BenchIpcArgs {}

/// Runs the subcommand.
pub fn run(_args: BenchIpcArgs) -> anyhow::Result<()> {
    anyhow::bail!("`bench_ipc` is not built yet")
}
