//! `lampd` subcommand module `bench_infer` (being written).

/// Arguments of this subcommand.
#[derive(Debug, clap::Args)]
pub struct BenchInferArgs {}

/// Runs the subcommand.
pub fn run(_args: BenchInferArgs) -> anyhow::Result<()> {
    anyhow::bail!("`bench_infer` is not built yet")
}
