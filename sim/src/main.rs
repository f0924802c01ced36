//! `lamp-sim`: synthetic data sets, perception publisher and planner listener.
use clap::{Parser, Subcommand};

/// Synthetic traffic, data sets, and synthetic perception and planner processes.
#[derive(Debug, Parser)]
#[command(name = "lamp-sim", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Print a summary of a scenario parquet file.
    Inspect {
        /// The scenario parquet file.
        path: std::path::PathBuf,
    },
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Inspect { path } => {
            let s = lamp_sim::read_scenario(&path)?;
            println!(
                "scenario {} city {} focal {} steps {} tracks {}",
                s.scenario_id,
                s.city,
                s.focal_track_id,
                s.num_timestamps,
                s.tracks.len()
            );
            Ok(())
        }
    }
}
