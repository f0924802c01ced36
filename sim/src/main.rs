//! `lamp-sim`: synthetic data sets, a synthetic perception publisher and a synthetic
//! planner listener.
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::{Parser, Subcommand};

mod cmd;
use lamp_sim::{DatasetSpec, MapSource, ObservationConfig, Split, TrafficConfig};

/// Synthetic traffic, data sets, and synthetic perception and planner processes.
#[derive(Debug, Parser)]
#[command(name = "lamp-sim", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Write a synthetic data set in the AV2 scenario layout (shared maps + manifest).
    Dataset(DatasetArgs),
    /// Synthetic perception: replay scenarios into `<ns>/scene` at a rate, with faults.
    Publish(cmd::publish::PublishArgs),
    /// Synthetic planner: read predictions, check them against the scenes, report
    /// latency percentiles.
    Plan(cmd::plan::PlanArgs),
    /// Motion statistics of a data set (speeds, accelerations, headways, free-flow and
    /// junction speeds, travel of scored vehicles, lane changes, tracker noise), beside
    /// a second one, with a plot.
    Stats(cmd::stats::StatsArgs),
    /// Print a summary of a scenario parquet file or a data set.
    Inspect {
        /// A scenario parquet file or a data-set folder (either layout).
        path: PathBuf,
    },
}

/// Arguments of `lamp-sim dataset`.
#[derive(Debug, clap::Args)]
struct DatasetArgs {
    /// Maps, comma separated or repeated: AV2 map JSON files, `synthetic`,
    /// `synthetic:SEED` or `synthetic:CONFIG.toml:SEED`.
    #[arg(long, value_delimiter = ',', default_value = "synthetic")]
    maps: Vec<String>,
    /// Number of scenarios.
    #[arg(long, default_value_t = 1000)]
    scenarios: usize,
    /// Seed of everything random.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output folder.
    #[arg(long)]
    out: PathBuf,
    /// Consecutive scenarios cut from one simulated log.
    #[arg(long, default_value_t = 20)]
    scenarios_per_log: usize,
    /// TOML file with `[traffic]` and `[observation]` sections (defaults otherwise).
    #[arg(long)]
    config: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

#[derive(Debug, Default, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
struct SimConfigFile {
    traffic: TrafficConfig,
    observation: ObservationConfig,
}

fn dataset(args: DatasetArgs) -> anyhow::Result<()> {
    let maps = args
        .maps
        .iter()
        .map(|m| MapSource::parse(m).map_err(anyhow::Error::msg))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let config: SimConfigFile = match &args.config {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml::from_str(&text).with_context(|| format!("parsing {}", p.display()))?
        }
        None => SimConfigFile::default(),
    };
    let spec = DatasetSpec {
        maps,
        scenarios: args.scenarios,
        seed: args.seed,
        scenarios_per_log: args.scenarios_per_log,
        traffic: config.traffic,
        observation: config.observation,
    };
    let bar = if args.quiet {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(args.scenarios as u64)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} scenarios ({per_sec}, eta {eta})",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let started = Instant::now();
    let manifest = lamp_sim::write_dataset(&spec, &args.out, |n| bar.set_position(n as u64))?;
    bar.finish_and_clear();
    let secs = started.elapsed().as_secs_f64();
    let count = |s: Split| manifest.scenarios.iter().filter(|x| x.split == s).count();
    println!(
        "wrote {} scenarios to {} in {:.2} s ({:.0} scenarios/s, one thread): train {}, val {}, test {}; maps {}",
        manifest.scenarios.len(),
        args.out.display(),
        secs,
        manifest.scenarios.len() as f64 / secs.max(1e-9),
        count(Split::Train),
        count(Split::Val),
        count(Split::Test),
        manifest
            .maps
            .iter()
            .map(|m| m.name.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    );
    let leaks = lamp_sim::split_leaks(&manifest);
    anyhow::ensure!(leaks.is_empty(), "split leaks: {leaks:?}");
    Ok(())
}

fn inspect(path: PathBuf) -> anyhow::Result<()> {
    let ds = lamp_sim::Dataset::open(&path)?;
    println!("{} scenarios under {}", ds.len(), ds.root().display());
    for e in ds.entries().iter().take(20) {
        let s = lamp_sim::read_scenario(&e.scenario_path)?;
        let scored = s.tracks.iter().filter(|t| t.category.is_scored()).count();
        println!(
            "  {} split {:?} city {} focal {} steps {} tracks {} scored {} map {}",
            s.scenario_id,
            e.split.map(Split::as_str),
            s.city,
            s.focal_track_id,
            s.num_timestamps,
            s.tracks.len(),
            scored,
            e.map_path.display()
        );
    }
    Ok(())
}

fn run() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Dataset(args) => dataset(args),
        Command::Inspect { path } => inspect(path),
        Command::Publish(args) => cmd::publish::run(args),
        Command::Plan(args) => cmd::plan::run(args),
        Command::Stats(args) => cmd::stats::run(args),
    }
}

fn main() -> std::process::ExitCode {
    lamp_shared::exit_code(run())
}
