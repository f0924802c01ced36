//! `lampd bench infer`: per-scene latency of the learned model for several target counts,
//! its FLOPs per scene, and the achieved GFLOP/s beside a plain matrix multiply measured in
//! the same run.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use lamp_model::predictor::{BACKEND, Device, ScenePredictor, matmul_gflops};
use lamp_model::synthetic::straight_road_scene;
use lamp_shared::limits::MAX_AGENTS;

/// Arguments of this subcommand.
#[derive(Debug, clap::Args)]
pub struct BenchInferArgs {
    /// Target agents per scene, comma separated (each at most 128).
    #[arg(long, value_delimiter = ',', default_value = "1,8,32,64,128")]
    pub targets: Vec<usize>,
    /// Timed scenes per target count.
    #[arg(long, default_value_t = 100)]
    pub iterations: usize,
    /// Untimed scenes before timing each target count.
    #[arg(long, default_value_t = 5)]
    pub warmup: usize,
    /// Model config (TOML); the built-in lamp-s when absent.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Checkpoint (`.bpk`) of that config; the built-in one (lamp-s) or a fresh
    /// initialisation (other configs) when absent.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Most targets per forward pass (larger scenes run in several passes).
    #[arg(long, default_value_t = lamp_model::predictor::DEFAULT_MAX_BATCH)]
    pub max_batch: usize,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Latency of one target count.
#[derive(Debug, Clone, serde::Serialize)]
struct TargetRow {
    n: usize,
    p50_ms: f64,
    p99_ms: f64,
    gflop_per_scene: f64,
    achieved_gflops: f64,
}

/// The whole report (`--json`).
#[derive(Debug, Clone, serde::Serialize)]
struct Report {
    backend: String,
    model_id: String,
    matmul_gflops: f64,
    targets: Vec<TargetRow>,
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = ((sorted.len() as f64 - 1.0) * q).round() as usize;
    sorted[rank.min(sorted.len() - 1)]
}

/// Runs the subcommand.
pub fn run(args: BenchInferArgs) -> anyhow::Result<()> {
    let predictor = ScenePredictor::load(args.config.as_deref(), args.checkpoint.as_deref())
        .context("loading the model")?
        .with_max_batch(args.max_batch);
    let config = predictor.config().clone();
    let flops_per_target = config.flops_per_target() as f64;
    let matmul = matmul_gflops(&Device::flex(), 512, 20);
    let mut rows = Vec::new();
    for &n in &args.targets {
        anyhow::ensure!(
            (1..=MAX_AGENTS).contains(&n),
            "--targets {n}: must be 1..={MAX_AGENTS}"
        );
        let (scene, map) = straight_road_scene(n);
        let mut times = Vec::with_capacity(args.iterations);
        for i in 0..args.warmup + args.iterations {
            let start = Instant::now();
            let outcomes = predictor.predict_targets(&scene, &map)?;
            let elapsed = start.elapsed().as_secs_f64();
            anyhow::ensure!(
                outcomes.len() == n,
                "{} outcomes for {n} targets",
                outcomes.len()
            );
            if i >= args.warmup {
                times.push(elapsed);
            }
        }
        times.sort_by(f64::total_cmp);
        let p50 = percentile(&times, 0.5);
        let gflop = flops_per_target * n as f64 / 1e9;
        rows.push(TargetRow {
            n,
            p50_ms: p50 * 1e3,
            p99_ms: percentile(&times, 0.99) * 1e3,
            gflop_per_scene: gflop,
            achieved_gflops: gflop / p50,
        });
    }
    let report = Report {
        backend: BACKEND.to_string(),
        model_id: predictor.model_id().to_string(),
        matmul_gflops: matmul,
        targets: rows,
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "model {}  backend {}  params {}  matmul 512^3: {:.1} GFLOP/s",
            report.model_id,
            report.backend,
            predictor.model().parameter_count(),
            report.matmul_gflops
        );
        println!(
            "{:>8} {:>10} {:>10} {:>14} {:>12}",
            "targets", "p50 ms", "p99 ms", "GFLOP/scene", "GFLOP/s"
        );
        for r in &report.targets {
            println!(
                "{:>8} {:>10.2} {:>10.2} {:>14.4} {:>12.2}",
                r.n, r.p50_ms, r.p99_ms, r.gflop_per_scene, r.achieved_gflops
            );
        }
    }
    Ok(())
}
