//! `lampd bench infer`: per-scene latency of the learned model for several target counts,
//! its FLOPs per scene, and the achieved GFLOP/s beside a plain matrix multiply measured in
//! the same run. The scene drives the lanes of the default synthetic map, so lane-aligned
//! intentions pay for their routes as they do in the daemon.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use lamp_map::LaneGraph;
use lamp_model::predictor::{BACKEND, Device, ScenePredictor, matmul_gflops};
use lamp_model::synthetic::lane_graph_scene;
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
    /// Where the slow scenes' time went: see [`SlowScenes`].
    slow: SlowScenes,
}

/// The scenes that took over twice the median, against the median scene: whether they
/// did more work (more CPU time) or waited (the same CPU time, more wall time, e.g. a
/// vCPU the hypervisor did not run, which `/proc/stat` counts as steal).
#[derive(Debug, Clone, Default, serde::Serialize)]
struct SlowScenes {
    /// Scenes over twice the p50 wall time.
    count: usize,
    /// Their mean wall time, ms.
    wall_ms: f64,
    /// Their mean CPU time (user + system, every thread of the process), ms.
    cpu_ms: f64,
    /// The system (kernel) part of it, ms.
    system_ms: f64,
    /// Median CPU time of all timed scenes, ms.
    median_cpu_ms: f64,
    /// Their mean steal time (all CPUs of the machine, `/proc/stat`), ms.
    steal_ms: f64,
    /// Their mean involuntary context switches (the process's).
    involuntary_switches: f64,
    /// Their mean minor page faults (the process's).
    page_faults: f64,
    /// Median minor page faults of all timed scenes.
    median_page_faults: f64,
}

/// CPU time of the process, steal time of the machine and involuntary context switches,
/// read before and after each scene.
#[derive(Debug, Clone, Copy, Default)]
struct Counters {
    cpu_s: f64,
    system_s: f64,
    page_faults: i64,
    steal_s: f64,
    involuntary_switches: i64,
}

impl Counters {
    /// Reads the counters now (zeros where the platform does not give them).
    fn now() -> Counters {
        let mut counters = Counters::default();
        #[cfg(target_os = "linux")]
        {
            // SAFETY: getrusage writes a plain struct that we own; sysconf takes a constant.
            let (usage, ok, ticks) = unsafe {
                let mut usage: libc::rusage = std::mem::zeroed();
                let ok = libc::getrusage(libc::RUSAGE_SELF, &mut usage) == 0;
                (usage, ok, libc::sysconf(libc::_SC_CLK_TCK))
            };
            if ok {
                let seconds = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
                counters.cpu_s = seconds(usage.ru_utime) + seconds(usage.ru_stime);
                counters.involuntary_switches = usage.ru_nivcsw;
                counters.system_s = seconds(usage.ru_stime);
                counters.page_faults = usage.ru_minflt;
            }
            // The aggregate line "cpu user nice system idle iowait irq softirq steal ...".
            let steal = std::fs::read_to_string("/proc/stat").ok().and_then(|stat| {
                stat.lines()
                    .next()?
                    .split_whitespace()
                    .nth(8)?
                    .parse::<f64>()
                    .ok()
            });
            if let (Some(steal), true) = (steal, ticks > 0) {
                counters.steal_s = steal / ticks as f64;
            }
        }
        counters
    }

    fn since(self, start: Counters) -> Counters {
        Counters {
            cpu_s: self.cpu_s - start.cpu_s,
            system_s: self.system_s - start.system_s,
            page_faults: self.page_faults - start.page_faults,
            steal_s: self.steal_s - start.steal_s,
            involuntary_switches: self.involuntary_switches - start.involuntary_switches,
        }
    }
}

impl SlowScenes {
    /// Summarises the scenes of `timed` (wall seconds and counters) slower than twice
    /// `p50` seconds.
    fn of(timed: &[(f64, Counters)], p50: f64) -> SlowScenes {
        let mut cpu: Vec<f64> = timed.iter().map(|(_, c)| c.cpu_s).collect();
        cpu.sort_by(f64::total_cmp);
        let mut faults: Vec<f64> = timed.iter().map(|(_, c)| c.page_faults as f64).collect();
        faults.sort_by(f64::total_cmp);
        let slow: Vec<&(f64, Counters)> = timed.iter().filter(|(w, _)| *w > 2.0 * p50).collect();
        let n = slow.len().max(1) as f64;
        SlowScenes {
            count: slow.len(),
            wall_ms: slow.iter().map(|(w, _)| w).sum::<f64>() / n * 1e3,
            cpu_ms: slow.iter().map(|(_, c)| c.cpu_s).sum::<f64>() / n * 1e3,
            system_ms: slow.iter().map(|(_, c)| c.system_s).sum::<f64>() / n * 1e3,
            median_cpu_ms: percentile(&cpu, 0.5) * 1e3,
            steal_ms: slow.iter().map(|(_, c)| c.steal_s).sum::<f64>() / n * 1e3,
            involuntary_switches: slow
                .iter()
                .map(|(_, c)| c.involuntary_switches as f64)
                .sum::<f64>()
                / n,
            page_faults: slow.iter().map(|(_, c)| c.page_faults as f64).sum::<f64>() / n,
            median_page_faults: percentile(&faults, 0.5),
        }
    }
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
    let map = LaneGraph::default_map();
    let mut rows = Vec::new();
    for &n in &args.targets {
        anyhow::ensure!(
            (1..=MAX_AGENTS).contains(&n),
            "--targets {n}: must be 1..={MAX_AGENTS}"
        );
        let scene = lane_graph_scene(&map, n);
        let mut timed = Vec::with_capacity(args.iterations);
        for i in 0..args.warmup + args.iterations {
            let counters = Counters::now();
            let start = Instant::now();
            let outcomes = predictor.predict_targets(&scene, &map)?;
            let elapsed = start.elapsed().as_secs_f64();
            let counters = Counters::now().since(counters);
            anyhow::ensure!(
                outcomes.len() == n,
                "{} outcomes for {n} targets",
                outcomes.len()
            );
            if i >= args.warmup {
                timed.push((elapsed, counters));
            }
        }
        let mut times: Vec<f64> = timed.iter().map(|(wall, _)| *wall).collect();
        times.sort_by(f64::total_cmp);
        let p50 = percentile(&times, 0.5);
        let gflop = flops_per_target * n as f64 / 1e9;
        rows.push(TargetRow {
            n,
            p50_ms: p50 * 1e3,
            p99_ms: percentile(&times, 0.99) * 1e3,
            gflop_per_scene: gflop,
            achieved_gflops: gflop / p50,
            slow: SlowScenes::of(&timed, p50),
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
        println!(
            "scenes over twice the p50: mean wall and CPU time (every thread) against the \
             median scene's CPU time, steal time of the machine and involuntary switches"
        );
        for r in &report.targets {
            let s = &r.slow;
            if s.count == 0 {
                println!("{:>8}: none (median CPU {:.1} ms)", r.n, s.median_cpu_ms);
            } else {
                println!(
                    "{:>8}: {} scenes, wall {:.1} ms, CPU {:.1} ms of which system {:.1} \
                     (median scene {:.1} ms), steal {:.1} ms, {:.1} involuntary switches, \
                     {:.0} page faults (median scene {:.0})",
                    r.n,
                    s.count,
                    s.wall_ms,
                    s.cpu_ms,
                    s.system_ms,
                    s.median_cpu_ms,
                    s.steal_ms,
                    s.involuntary_switches,
                    s.page_faults,
                    s.median_page_faults
                );
            }
        }
    }
    Ok(())
}
