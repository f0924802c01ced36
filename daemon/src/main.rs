//! `lampd`: the LAMP prediction daemon and its tools.

use clap::{Parser, Subcommand};
use lamp_daemon::{
    bench_infer, bench_ipc, demo, eval, plot_map, plot_primitives, plot_scene, serve, soak, status,
    train,
};

/// LAMP prediction daemon: serves multimodal trajectory predictions over shared memory.
#[derive(Debug, Parser)]
#[command(name = "lampd", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Serve predictions over iceoryx2 shared memory until SIGINT/SIGTERM.
    Serve(serve::ServeArgs),
    /// Print the live heartbeat of a namespace; exit non-zero when no daemon answers.
    Status(status::StatusArgs),
    /// Run the daemon, a synthetic perception publisher and a planner for a few seconds.
    Demo(demo::DemoArgs),
    /// Benchmarks that print latency percentiles.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Evaluate predictors on a data set in the Argoverse 2 layout.
    Eval(eval::EvalArgs),
    /// Train the LAMP model (stage 1 primitives, stage 2 end to end).
    Train(train::TrainArgs),
    /// Draw maps, scenes and primitives to PNG.
    #[command(subcommand)]
    Plot(PlotCommand),
    /// Run lampd, a synthetic publisher and two planners for minutes; report drops,
    /// latency and memory.
    Soak(soak::SoakArgs),
}

#[derive(Debug, Subcommand)]
enum BenchCommand {
    /// Shared-memory round trip against a serde + bincode Unix-socket baseline.
    Ipc(bench_ipc::BenchIpcArgs),
    /// Learned-model inference latency per scene for several target counts.
    Infer(bench_infer::BenchInferArgs),
}

#[derive(Debug, Subcommand)]
enum PlotCommand {
    /// Lanes, lane directions, drivable area, and a reachable set.
    Map(plot_map::PlotMapArgs),
    /// A scenario with histories, ground truth and predicted modes.
    Scene(plot_scene::PlotSceneArgs),
    /// The decoded motion primitives of a model's codebook.
    Primitives(plot_primitives::PlotPrimitivesArgs),
}

fn run() -> anyhow::Result<()> {
    // Before any thread starts: keep the model's tensor buffers in the heap.
    lamp_daemon::allocator::tune_for_tensors();
    let cli = Cli::parse();
    match cli.command {
        Command::Serve(args) => serve::run(args),
        Command::Status(args) => status::run(args),
        Command::Demo(args) => demo::run(args),
        Command::Bench(BenchCommand::Ipc(args)) => bench_ipc::run(args),
        Command::Bench(BenchCommand::Infer(args)) => bench_infer::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Train(args) => train::run(args),
        Command::Plot(PlotCommand::Map(args)) => plot_map::run(args),
        Command::Plot(PlotCommand::Scene(args)) => plot_scene::run(args),
        Command::Plot(PlotCommand::Primitives(args)) => plot_primitives::run(args),
        Command::Soak(args) => soak::run(args),
    }
}

fn main() -> std::process::ExitCode {
    lamp_shared::exit_code(run())
}
