//! `lampd bench infer`: per-scene latency of the learned model for several target counts,
//! where it goes (the stages of [`StageTimes`]), what the scene shares against what each
//! target adds, its FLOPs per scene, and the achieved GFLOP/s of the forward pass beside a
//! plain matrix multiply measured in the same run. The scene drives the lanes of the
//! default synthetic map, so lane-aligned intentions pay for their routes as they do in
//! the daemon. The report says which Cargo profile the binary was built with.
//!
//! The counts are timed in rounds, one scene of each count per round, so that the host's
//! speed, which drifts on shared machines, weighs on every count alike and their ratios
//! hold; the matmul is measured before and after the scenes.
//!
//! Shared and per-target parts: the per-target backbone encodes each target's own
//! agent-centric copy of the scene, so no stage of it is shared by the targets (the
//! intention queries, the one thing they share, are computed when the model is loaded:
//! `queries_ms`); the scene backbone encodes the scene once. The split comes from the
//! latencies themselves: at each target count n, one more target costs the slope of the
//! p50 between n and its neighbouring counts (`marginal_ms`), the per-target part is n
//! times that, and the shared part is what remains of the p50:
//! the cost of a scene that does not grow with its targets (passes, thread hand-offs,
//! fixed costs of each operation).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use lamp_map::LaneGraph;
use lamp_model::predictor::{
    ScenePredictor, StageTimes, cpu_backend_device, cpu_backends, matmul_gflops,
};
use lamp_model::synthetic::lane_graph_scene;
use lamp_shared::limits::MAX_AGENTS;

/// Arguments of this subcommand.
#[derive(Debug, clap::Args)]
pub struct BenchInferArgs {
    /// Target agents per scene, comma separated (each at most 128).
    #[arg(long, value_delimiter = ',', default_value = "1,8,32,64,128")]
    pub targets: Vec<usize>,
    /// Timed scenes per target count, taken in rounds of one scene of each count, so that
    /// a change in the host's speed during the run weighs on every count alike.
    #[arg(long, default_value_t = 100)]
    pub iterations: usize,
    /// Untimed rounds (one scene of each target count) before the timed ones.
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
    /// Weight of lane following's modes in the served ones (0 to 1) instead of the model
    /// config's `lane_following_weight`; 0 times no lane-following mode.
    #[arg(long)]
    pub lane_following_weight: Option<f32>,
    /// Agents in each scene (0: as many as its targets); the first of them are the
    /// targets, so a scene of 128 agents with 8 to 128 targets shows what a target costs
    /// in a dense scene.
    #[arg(long, default_value_t = 0)]
    pub scene_agents: usize,
    /// burn CPU backend: `flex` (what lampd serves with), or `ndarray` in a build with
    /// lamp-daemon's `ndarray` feature.
    #[arg(long, default_value = "flex")]
    pub backend: String,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// The Cargo profile a binary was built with, as the benchmarks report it.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct BuildProfile {
    /// Cargo's profile family: `release` (the release profile and those inheriting from
    /// it) or `debug` (dev, test).
    pub profile: &'static str,
    /// The opt-level of lamp-daemon in that profile (`0` to `3`, `s`, `z`); the
    /// dependencies (burn among them) follow their own `[profile.*.package]` settings.
    pub opt_level: &'static str,
    /// Whether lamp-daemon was built with debug assertions.
    pub debug_assertions: bool,
    /// Whether it is an optimised build (opt-level 2 or 3): figures of other builds do
    /// not describe the product.
    pub optimised: bool,
}

impl BuildProfile {
    /// The profile this binary was built with.
    pub fn current() -> BuildProfile {
        BuildProfile::new(
            env!("LAMPD_BUILD_PROFILE"),
            env!("LAMPD_BUILD_OPT_LEVEL"),
            cfg!(debug_assertions),
        )
    }

    fn new(profile: &'static str, opt_level: &'static str, debug_assertions: bool) -> Self {
        BuildProfile {
            profile,
            opt_level,
            debug_assertions,
            optimised: matches!(opt_level, "2" | "3"),
        }
    }

    /// One line: profile, opt-level and debug assertions.
    pub fn describe(&self) -> String {
        format!(
            "profile {}, opt-level {}, debug-assertions {}",
            self.profile,
            self.opt_level,
            if self.debug_assertions { "on" } else { "off" }
        )
    }

    /// Warns on stderr when the build is not optimised; returns whether it warned.
    pub fn warn_if_unoptimised(&self, bench: &str) -> bool {
        if !self.optimised {
            eprintln!(
                "warning: lampd bench {bench} was built without optimisation ({}): its \
                 figures do not describe the product; build with the dev profile of the \
                 workspace (opt-level 2) or --release",
                self.describe()
            );
        }
        !self.optimised
    }
}

/// Latency of one target count.
#[derive(Debug, Clone, serde::Serialize)]
struct TargetRow {
    n: usize,
    p50_ms: f64,
    p99_ms: f64,
    /// The part of the p50 scene that does not grow with its targets (see the module
    /// docs): `p50_ms - n * marginal_ms`.
    shared_ms: f64,
    /// The part that grows with its targets, per target (`marginal_ms`, the slope).
    per_target_ms: f64,
    /// What one more target costs: the slope of the p50 over the neighbouring counts.
    marginal_ms: f64,
    /// `marginal_ms` as a share of the p50 scene.
    marginal_share: f64,
    /// p50 of each stage of the scene.
    stages: StageRow,
    gflop_per_scene: f64,
    /// Agent tokens encoded (the scene's for the scene backbone; every target's context
    /// slots summed for the per-target backbone).
    agent_tokens: usize,
    /// Map tokens encoded, counted the same way.
    map_tokens: usize,
    /// GFLOP per scene over the p50 of the forward pass (encode and decode stages).
    forward_gflops: f64,
    /// `forward_gflops` as a share of the 512^3 matmul of the same run.
    forward_matmul_share: f64,
    /// GFLOP per scene over the p50 of the whole scene.
    achieved_gflops: f64,
    /// Where the slow scenes' time went: see [`SlowScenes`].
    slow: SlowScenes,
}

/// Median time of each stage of a scene ([`StageTimes`]), ms.
#[derive(Debug, Clone, Default, serde::Serialize)]
struct StageRow {
    features_ms: f64,
    intentions_ms: f64,
    tensors_ms: f64,
    encode_ms: f64,
    decode_ms: f64,
    output_ms: f64,
    /// Encode and decode of the same scenes.
    forward_ms: f64,
}

impl StageRow {
    fn of(times: &[StageTimes]) -> StageRow {
        let p50 = |get: fn(&StageTimes) -> std::time::Duration| {
            let mut v: Vec<f64> = times.iter().map(|t| get(t).as_secs_f64() * 1e3).collect();
            v.sort_by(f64::total_cmp);
            percentile(&v, 0.5)
        };
        StageRow {
            features_ms: p50(|t| t.features),
            intentions_ms: p50(|t| t.intentions),
            tensors_ms: p50(|t| t.tensors),
            encode_ms: p50(|t| t.encode),
            decode_ms: p50(|t| t.decode),
            output_ms: p50(|t| t.output),
            forward_ms: p50(|t| t.forward()),
        }
    }
}

/// The largest and the smallest target count measured and the ratio of their p50s (how
/// a scene's cost grows with its targets); `None` with a single count.
fn p50_scaling(p50s: &[(usize, f64)]) -> Option<(usize, usize, f64)> {
    let most = p50s.iter().max_by_key(|r| r.0)?;
    let fewest = p50s.iter().min_by_key(|r| r.0)?;
    (most.0 > fewest.0).then(|| (most.0, fewest.0, most.1 / fewest.1))
}

/// A straight line through the p50s of all target counts (least squares).
#[derive(Debug, Clone, Copy, serde::Serialize)]
struct LineFit {
    /// Intercept: a scene's cost that does not grow with its targets, ms.
    fixed_ms: f64,
    /// Slope: each target's, ms.
    per_target_ms: f64,
}

impl LineFit {
    /// The fit of `points` (target count, ms); `None` with fewer than two counts.
    fn of(points: &[(f64, f64)]) -> Option<LineFit> {
        let n = points.len() as f64;
        let mx = points.iter().map(|p| p.0).sum::<f64>() / n;
        let my = points.iter().map(|p| p.1).sum::<f64>() / n;
        let sxx: f64 = points.iter().map(|p| (p.0 - mx).powi(2)).sum();
        if points.len() < 2 || sxx <= 0.0 {
            return None;
        }
        let sxy: f64 = points.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
        let slope = sxy / sxx;
        Some(LineFit {
            fixed_ms: my - slope * mx,
            per_target_ms: slope,
        })
    }
}

/// What one more target costs at point `i` of `points` (target count, ms, sorted by
/// count): the slope to the previous and the next count, averaged where both exist; NaN
/// with a single count.
fn marginal_at(points: &[(f64, f64)], i: usize) -> f64 {
    let slope = |a: (f64, f64), b: (f64, f64)| (b.1 - a.1) / (b.0 - a.0);
    let before = i.checked_sub(1).map(|j| slope(points[j], points[i]));
    let after = points.get(i + 1).map(|&next| slope(points[i], next));
    match (before, after) {
        (Some(a), Some(b)) => 0.5 * (a + b),
        (Some(s), None) | (None, Some(s)) => s,
        (None, None) => f64::NAN,
    }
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
    build: BuildProfile,
    backend: String,
    model_id: String,
    /// Agents per scene (0: as many as its targets).
    scene_agents: usize,
    parameters: usize,
    /// The 512^3 matmul's GFLOP/s, the mean of `matmul_before_gflops` and
    /// `matmul_after_gflops` (what the forward pass is compared with).
    matmul_gflops: f64,
    /// The matmul measured before the scenes.
    matmul_before_gflops: f64,
    /// The matmul measured after the scenes.
    matmul_after_gflops: f64,
    /// The intention queries all targets share, computed once per model (median of 20), ms.
    queries_ms: f64,
    /// The straight line through the p50s of all counts (null with a single count).
    fit: Option<LineFit>,
    targets: Vec<TargetRow>,
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = ((sorted.len() as f64 - 1.0) * q).round() as usize;
    sorted[rank.min(sorted.len() - 1)]
}

/// Measured figures of one target count before the derived columns.
struct Measured {
    n: usize,
    /// GFLOP of the scene's forward pass.
    gflop: f64,
    /// Agent and map tokens encoded.
    tokens: [usize; 2],
    p50: f64,
    p99: f64,
    stages: StageRow,
    slow: SlowScenes,
}

/// The scene of one target count and what its timed scenes measured.
struct CountRun {
    n: usize,
    scene: lamp_shared::Scene,
    /// Agent and map tokens of its last scene.
    tokens: [usize; 2],
    /// Wall time (s) and counters of each timed scene.
    timed: Vec<(f64, Counters)>,
    stages: Vec<StageTimes>,
}

impl CountRun {
    /// Predicts the scene once; `timed`: its time is kept.
    fn scene_once(
        &mut self,
        predictor: &ScenePredictor,
        map: &LaneGraph,
        timed: bool,
    ) -> anyhow::Result<()> {
        let counters = Counters::now();
        let start = Instant::now();
        let (outcomes, times) = predictor.predict_targets_timed(&self.scene, map)?;
        let elapsed = start.elapsed().as_secs_f64();
        let counters = Counters::now().since(counters);
        anyhow::ensure!(
            outcomes.len() == self.n,
            "{} outcomes for {} targets",
            outcomes.len(),
            self.n
        );
        self.tokens = times.tokens;
        if timed {
            self.timed.push((elapsed, counters));
            self.stages.push(times);
        }
        Ok(())
    }

    /// Percentiles and stages of its timed scenes.
    fn measured(&self, config: &lamp_model::config::ModelConfig) -> Measured {
        let mut times: Vec<f64> = self.timed.iter().map(|(wall, _)| *wall).collect();
        times.sort_by(f64::total_cmp);
        let p50 = percentile(&times, 0.5);
        Measured {
            n: self.n,
            gflop: config.flops_per_scene(self.tokens[0], self.tokens[1], self.n) as f64 / 1e9,
            tokens: self.tokens,
            p50,
            p99: percentile(&times, 0.99),
            stages: StageRow::of(&self.stages),
            slow: SlowScenes::of(&self.timed, p50),
        }
    }
}

/// Runs the subcommand.
pub fn run(args: BenchInferArgs) -> anyhow::Result<()> {
    let build = BuildProfile::current();
    build.warn_if_unoptimised("infer");
    let Some((device, backend)) = cpu_backend_device(&args.backend) else {
        anyhow::bail!(
            "--backend {}: this build has {}",
            args.backend,
            cpu_backends().join(", ")
        );
    };
    let predictor = ScenePredictor::load_on(
        args.config.as_deref(),
        args.checkpoint.as_deref(),
        device.clone(),
    )
    .context("loading the model")?
    .with_max_batch(args.max_batch);
    let predictor = match args.lane_following_weight {
        Some(w) => predictor
            .with_lane_following_weight(w)
            .context("--lane-following-weight")?,
        None => predictor,
    };
    let config = predictor.config().clone();
    let matmul_before = matmul_gflops(&device, 512, 20);
    let queries_ms = {
        let mut times: Vec<f64> = (0..20)
            .map(|_| {
                let start = Instant::now();
                let shared = predictor.model().shared_queries();
                let _ = shared.queries.into_data();
                start.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        times.sort_by(f64::total_cmp);
        percentile(&times, 0.5)
    };
    let map = LaneGraph::default_map();
    let mut counts = args.targets.clone();
    counts.sort_unstable();
    counts.dedup();
    anyhow::ensure!(
        args.scene_agents <= MAX_AGENTS,
        "--scene-agents {}: must be at most {MAX_AGENTS}",
        args.scene_agents
    );
    let mut runs = Vec::with_capacity(counts.len());
    for &n in &counts {
        anyhow::ensure!(
            (1..=MAX_AGENTS).contains(&n),
            "--targets {n}: must be 1..={MAX_AGENTS}"
        );
        let mut scene = lane_graph_scene(&map, n.max(args.scene_agents));
        for (i, agent) in scene.agents.iter_mut().enumerate() {
            agent.predict = i < n;
        }
        runs.push(CountRun {
            n,
            scene,
            tokens: [0; 2],
            timed: Vec::with_capacity(args.iterations),
            stages: Vec::with_capacity(args.iterations),
        });
    }
    // Warm-up, then rounds of one scene of every count: a change in the host's speed
    // during the run weighs on every count alike, so their ratios hold.
    for round in 0..args.warmup + args.iterations {
        for run in &mut runs {
            run.scene_once(&predictor, &map, round >= args.warmup)?;
        }
    }
    let matmul_after = matmul_gflops(&device, 512, 20);
    let measured: Vec<Measured> = runs.iter().map(|run| run.measured(&config)).collect();
    let matmul = (matmul_before + matmul_after) / 2.0;
    let points: Vec<(f64, f64)> = measured.iter().map(|m| (m.n as f64, m.p50 * 1e3)).collect();
    let rows: Vec<TargetRow> = measured
        .into_iter()
        .enumerate()
        .map(|(i, m)| {
            let gflop = m.gflop;
            let marginal = marginal_at(&points, i);
            let p50_ms = m.p50 * 1e3;
            let forward_gflops = gflop / (m.stages.forward_ms * 1e-3);
            TargetRow {
                n: m.n,
                p50_ms,
                p99_ms: m.p99 * 1e3,
                shared_ms: p50_ms - m.n as f64 * marginal,
                per_target_ms: marginal,
                marginal_ms: marginal,
                marginal_share: marginal / p50_ms,
                stages: m.stages,
                gflop_per_scene: gflop,
                agent_tokens: m.tokens[0],
                map_tokens: m.tokens[1],
                forward_gflops,
                forward_matmul_share: forward_gflops / matmul,
                achieved_gflops: gflop / m.p50,
                slow: m.slow,
            }
        })
        .collect();
    let report = Report {
        build,
        backend: backend.to_string(),
        model_id: predictor.model_id().to_string(),
        scene_agents: args.scene_agents,
        parameters: predictor.model().parameter_count(),
        matmul_gflops: matmul,
        matmul_before_gflops: matmul_before,
        matmul_after_gflops: matmul_after,
        queries_ms,
        fit: LineFit::of(&points),
        targets: rows,
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_text(&report);
    }
    Ok(())
}

/// `value` with `decimals` decimals and `unit`, or `-` where it could not be measured (the
/// split into a shared and a per-target part needs two target counts).
fn fixed(value: f64, decimals: usize, unit: &str) -> String {
    if value.is_finite() {
        format!("{value:.decimals$}{unit}")
    } else {
        "-".to_string()
    }
}

fn print_text(report: &Report) {
    println!(
        "lampd bench infer: model {}  backend {}  params {}  build: {}",
        report.model_id,
        report.backend,
        report.parameters,
        report.build.describe()
    );
    println!(
        "matmul 512^3 (burn, this run): {:.1} GFLOP/s (before the scenes {:.1}, after {:.1}); \
         intention queries shared by every target: {:.2} ms, once per model",
        report.matmul_gflops,
        report.matmul_before_gflops,
        report.matmul_after_gflops,
        report.queries_ms
    );
    match report.scene_agents {
        0 => println!("scenes: every agent a target"),
        n => println!("scenes: {n} agents (or as many as the targets), the first ones targets"),
    }
    println!(
        "{:>7} {:>8} {:>8} {:>9} {:>10} {:>9} {:>7} {:>7} {:>9} {:>7} {:>9} {:>7}",
        "targets",
        "p50 ms",
        "p99 ms",
        "shared ms",
        "per-tgt ms",
        "+1 tgt ms",
        "+1 %",
        "fwd ms",
        "GFLOP/scn",
        "fwd GF/s",
        "of matmul",
        "GF/s"
    );
    for r in &report.targets {
        println!(
            "{:>7} {:>8.2} {:>8.2} {:>9} {:>10} {:>9} {:>7} {:>7.2} {:>9.4} {:>7.2} {:>8.1}% {:>7.2}",
            r.n,
            r.p50_ms,
            r.p99_ms,
            fixed(r.shared_ms, 2, ""),
            fixed(r.per_target_ms, 3, ""),
            fixed(r.marginal_ms, 3, ""),
            fixed(100.0 * r.marginal_share, 1, "%"),
            r.stages.forward_ms,
            r.gflop_per_scene,
            r.forward_gflops,
            100.0 * r.forward_matmul_share,
            r.achieved_gflops
        );
    }
    if let Some(fit) = report.fit {
        println!(
            "line through the p50s: {:.2} ms + {:.3} ms per target",
            fit.fixed_ms, fit.per_target_ms
        );
    }
    let p50s: Vec<(usize, f64)> = report.targets.iter().map(|r| (r.n, r.p50_ms)).collect();
    if let Some((most, fewest, ratio)) = p50_scaling(&p50s) {
        println!("{most} targets against {fewest} (p50): {ratio:.2} times");
    }
    println!(
        "stages, p50 ms (features, lane-aligned intentions, tensors, encoder, selector and \
         decoder, read-back and NMS):"
    );
    println!(
        "{:>7} {:>9} {:>10} {:>8} {:>8} {:>8} {:>8} {:>13}",
        "targets",
        "features",
        "intentions",
        "tensors",
        "encode",
        "decode",
        "output",
        "tokens a+map"
    );
    for r in &report.targets {
        let s = &r.stages;
        println!(
            "{:>7} {:>9.2} {:>10.2} {:>8.2} {:>8.2} {:>8.2} {:>8.2} {:>13}",
            r.n,
            s.features_ms,
            s.intentions_ms,
            s.tensors_ms,
            s.encode_ms,
            s.decode_ms,
            s.output_ms,
            format!("{}+{}", r.agent_tokens, r.map_tokens)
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_figure_that_could_not_be_measured_prints_as_a_dash() {
        assert_eq!(fixed(0.1361, 3, ""), "0.136");
        assert_eq!(fixed(1.43, 1, "%"), "1.4%");
        assert_eq!(fixed(f64::NAN, 2, ""), "-");
        assert_eq!(fixed(f64::NAN, 1, "%"), "-");
    }

    #[test]
    fn the_marginal_cost_is_the_slope_over_neighbouring_counts() {
        // 2 ms fixed and 0.5 ms per target, then 1 ms per target past 32.
        let points = [(1.0, 2.5), (8.0, 6.0), (32.0, 18.0), (64.0, 50.0)];
        assert!((marginal_at(&points, 0) - 0.5).abs() < 1e-12);
        assert!((marginal_at(&points, 1) - 0.5).abs() < 1e-12);
        assert!((marginal_at(&points, 2) - 0.75).abs() < 1e-12);
        assert!((marginal_at(&points, 3) - 1.0).abs() < 1e-12);
        assert!(marginal_at(&points[..1], 0).is_nan());
        let fit = LineFit::of(&points[..3]).unwrap();
        assert!((fit.fixed_ms - 2.0).abs() < 1e-9 && (fit.per_target_ms - 0.5).abs() < 1e-9);
        assert!(LineFit::of(&points[..1]).is_none());
        // 128 targets against 8, in any order of the counts; one count has no ratio.
        let p50s = [(32, 10.0), (128, 21.0), (8, 7.0)];
        assert_eq!(p50_scaling(&p50s), Some((128, 8, 3.0)));
        assert_eq!(p50_scaling(&p50s[..1]), None);
    }

    #[test]
    fn only_opt_levels_2_and_3_count_as_optimised() {
        assert!(BuildProfile::new("release", "3", false).optimised);
        assert!(BuildProfile::new("debug", "2", true).optimised);
        for level in ["0", "1", "s", "z"] {
            let profile = BuildProfile::new("debug", level, true);
            assert!(!profile.optimised, "{level}");
            assert!(profile.warn_if_unoptimised("infer"));
        }
        assert_eq!(
            BuildProfile::new("debug", "2", true).describe(),
            "profile debug, opt-level 2, debug-assertions on"
        );
        // The running test binary reports what it was built with.
        assert_eq!(
            BuildProfile::current().debug_assertions,
            cfg!(debug_assertions)
        );
    }
}
