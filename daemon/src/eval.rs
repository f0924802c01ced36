//! `lampd eval`: the paper's table (accuracy, feasibility, diversity) for one or more
//! predictors on a data set in the Argoverse 2 layout.
//!
//! For every scenario of the data set ([`lamp_sim::Dataset`]: the real AV2 layout or a
//! synthetic set of `lamp-sim dataset`), the scene observed up to the current step
//! ([`lamp_sim::NOW_STEP`]) goes to each predictor, and the prediction of every scored
//! agent is scored against its ground-truth future with [`lamp_metrics`] (DAC and FR
//! against the scenario's own map). The means over scored agents, for vehicles and for
//! all types, are printed as a markdown table and, with `--json`, written as JSON
//! ([`lamp_metrics::EvalReport`]).
//!
//! The same means split by how far the agent travels in the future (under 2 m, 2 to 10,
//! 10 to 30, 30 m or more; [`lamp_metrics::TravelBucket`]) and by agent type follow, as
//! a second table and as JSON rows with a `bucket` key.
//!
//! Scored agents without a usable prediction (a status without trajectories, or
//! trajectories that are not finite) are not averaged: they are counted and reported
//! under the table, so a predictor cannot improve its figures by declining agents
//! without it showing.

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context;
use lamp_map::LaneGraph;
use lamp_metrics::paired::{self, PairedRow, PairedScore};
use lamp_metrics::{
    AgentMetrics, Aggregator, EvalReport, GroundTruth, MetricsError, Subset, TravelBucket,
    agent_metrics, feasibility, normalised_probs, pose_of,
};
use lamp_predict::Predictor;
use lamp_shared::{
    AgentPrediction, AgentStatus, AgentType, FUTURE_STEPS, HISTORY_STEPS, MODES, Scene,
};
use lamp_sim::{Dataset, LoadedScenario, NOW_STEP, Targets};
use serde::Serialize;

use crate::config::ServeConfig;
use crate::predictors::build_predictor;

/// Arguments of `lampd eval`.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// Data set: a folder in the Argoverse 2 layout (or a split or scenario folder of
    /// one, or a LAMP synthetic set).
    #[arg(long)]
    pub data: PathBuf,
    /// Predictor to evaluate (`kinematic`, `lane`, ...); repeat for a row each.
    /// `ground-truth` (eval only) scores the real future itself as all six modes: its
    /// DAC and FR say how often the recorded traffic passes the feasibility tests on
    /// its own map. `lamp@CHECKPOINT[@MODEL_CONFIG]` (or `mtr@...`) is that learned
    /// predictor with its own checkpoint and model config, instead of `--model` and
    /// `--model-config`, so two checkpoints or two servings of one compare in one run
    /// (the paired table); the row is named by the whole argument.
    #[arg(long = "predictor", required = true)]
    pub predictors: Vec<String>,
    /// Checkpoint for a learned predictor (instead of its default one).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Model config (TOML) of that checkpoint, when it is not lamp-s or mtr-s.
    #[arg(long, requires = "model")]
    pub model_config: Option<PathBuf>,
    /// Weight of lane following's modes in the learned predictors' (0 to 1) instead of
    /// each model config's `lane_following_weight`; 0 leaves lane following's modes out.
    #[arg(long)]
    pub lane_following_weight: Option<f32>,
    /// Also write the table as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Write every scored prediction, with its ground truth, as JSON to this file.
    #[arg(long)]
    pub dump_predictions: Option<PathBuf>,
    /// Which agents to predict and score: `scored`, the Argoverse 2 benchmark's scored and
    /// focal tracks, or `full-tracks`, those and every other road user (vehicle,
    /// pedestrian, motorcyclist, cyclist, bus) tracked at the current step and through
    /// the whole future, such as parked cars: more agents from a small real set.
    #[arg(long, value_enum, default_value_t = Targets::Scored)]
    pub targets: Targets,
    /// Evaluate only the first N scenarios.
    #[arg(long)]
    pub limit: Option<usize>,
    /// Evaluate only one split (`train`, `val` or `test`) of a data set that has splits.
    #[arg(long)]
    pub split: Option<String>,
    /// No progress bar.
    #[arg(long)]
    pub no_progress: bool,
}

/// Counts of scored agents that were not averaged, per predictor.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Unscored {
    /// The predictor returned no prediction for the agent (no entry, or a status
    /// without trajectories).
    pub no_prediction: u64,
    /// The prediction was not usable (non-finite points or bad probabilities).
    pub invalid_prediction: u64,
    /// The agent's ground truth had no valid future step.
    pub no_ground_truth: u64,
}

/// Time spent per predictor.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PredictorTiming {
    /// Inside `Predictor::predict`.
    pub predict: Duration,
    /// Computing the metrics (accuracy, diversity, DAC, FR) of its predictions.
    pub metrics: Duration,
}

/// What an evaluation produced.
#[derive(Debug, Clone)]
pub struct EvalOutcome {
    /// The table.
    pub report: EvalReport,
    /// Scenarios evaluated.
    pub scenarios: usize,
    /// Per predictor (in argument order): scored agents not averaged.
    pub unscored: Vec<Unscored>,
    /// Per predictor (in argument order): time spent.
    pub timing: Vec<PredictorTiming>,
    /// Time spent reading scenarios and maps.
    pub load_time: Duration,
}

impl EvalOutcome {
    /// Scenarios per second of the metrics alone (all predictors' metrics time).
    pub fn metrics_scenarios_per_second(&self) -> f64 {
        let t: f64 = self.timing.iter().map(|t| t.metrics.as_secs_f64()).sum();
        if t > 0.0 {
            (self.scenarios * self.timing.len()) as f64 / t
        } else {
            f64::INFINITY
        }
    }
}

/// One scored prediction in the `--dump-predictions` file.
#[derive(Debug, Clone, Serialize)]
struct DumpedPrediction<'a> {
    scenario_id: &'a str,
    track_id: &'a str,
    predictor: &'a str,
    /// The agent's type, as the table's type rows name it.
    agent_type: &'static str,
    /// Whether the benchmark scores the track (scored or focal); `false` only for the
    /// agents that `--targets full-tracks` adds.
    scored: bool,
    /// How far the agent really travels over the future, metres (the bucket rows' measure);
    /// `null` where the ground truth has too many gaps to say.
    travel: Option<f64>,
    /// `MODES` x `FUTURE_STEPS` x [x, y], world frame.
    modes: Vec<Vec<[f32; 2]>>,
    /// The probabilities as scored (normalised).
    probs: Vec<f64>,
    /// `FUTURE_STEPS` x [x, y]; `null` where the ground truth has a gap.
    gt: Vec<Option<[f32; 2]>>,
}

/// Streams `{"scenarios": [...]}` to a file, one entry at a time.
struct PredictionDump {
    out: BufWriter<File>,
    path: PathBuf,
    first: bool,
}

impl PredictionDump {
    fn create(path: &Path) -> anyhow::Result<PredictionDump> {
        let file = File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let mut out = BufWriter::new(file);
        out.write_all(b"{\"scenarios\": [\n")?;
        Ok(PredictionDump {
            out,
            path: path.to_path_buf(),
            first: true,
        })
    }

    fn push(&mut self, entry: &DumpedPrediction<'_>) -> anyhow::Result<()> {
        if !self.first {
            self.out.write_all(b",\n")?;
        }
        self.first = false;
        serde_json::to_writer(&mut self.out, entry)
            .with_context(|| format!("writing {}", self.path.display()))?;
        Ok(())
    }

    fn finish(mut self) -> anyhow::Result<()> {
        self.out.write_all(b"\n]}\n")?;
        self.out
            .flush()
            .with_context(|| format!("writing {}", self.path.display()))
    }
}

/// Most predictor instances (one per map) kept per evaluated predictor: a data set in the
/// Argoverse 2 layout has a map per scenario, and an instance holds the model weights.
const MAX_MAP_INSTANCES: usize = 8;

/// One `--predictor` argument: `NAME`, or `NAME@CHECKPOINT[@MODEL_CONFIG]` for a learned
/// predictor with its own checkpoint and model config.
#[derive(Debug, Clone, PartialEq)]
pub struct PredictorSpec {
    /// The predictor's name (`lamp`, `lane`, ...).
    pub name: String,
    /// Its own checkpoint, instead of `--model`.
    pub model: Option<PathBuf>,
    /// Its own model config, instead of `--model-config`.
    pub model_config: Option<PathBuf>,
}

impl PredictorSpec {
    /// Parses one `--predictor` argument.
    pub fn parse(argument: &str) -> anyhow::Result<PredictorSpec> {
        let mut parts = argument.split('@');
        let name = parts.next().unwrap_or_default().to_string();
        let model = parts.next().map(PathBuf::from);
        let model_config = parts.next().map(PathBuf::from);
        anyhow::ensure!(
            parts.next().is_none(),
            "--predictor {argument}: expected NAME, NAME@CHECKPOINT or NAME@CHECKPOINT@MODEL_CONFIG"
        );
        anyhow::ensure!(
            !name.is_empty(),
            "--predictor {argument}: no predictor name"
        );
        for (what, path) in [("checkpoint", &model), ("model config", &model_config)] {
            anyhow::ensure!(
                path.as_ref().is_none_or(|p| !p.as_os_str().is_empty()),
                "--predictor {argument}: an empty {what}"
            );
        }
        Ok(PredictorSpec {
            name,
            model,
            model_config,
        })
    }
}

/// One predictor under evaluation: its instances (one per map, since map-aware
/// predictors are built for a map, at most [`MAX_MAP_INSTANCES`]), its sums and counts.
struct Evaluated {
    /// The row's name: the whole `--predictor` argument.
    name: String,
    spec: PredictorSpec,
    instances: HashMap<PathBuf, Box<dyn Predictor>>,
    tally: Tally,
    timing: PredictorTiming,
    out: Vec<AgentPrediction>,
}

/// What one predictor's scores add up to: the means, the agents not averaged, and each
/// scored agent's figures for the paired comparison.
#[derive(Default)]
struct Tally {
    aggregator: Aggregator,
    unscored: Unscored,
    /// (scenario number, track id) of each scored agent, its type, its band of future
    /// travel and its figures.
    agents: HashMap<(usize, u64), (AgentType, Option<TravelBucket>, PairedScore)>,
}

/// The name of the reference row that scores the real future itself (`--predictor
/// ground-truth`): not a predictor of the daemon, since only evaluation has the future.
pub const GROUND_TRUTH: &str = "ground-truth";

/// The state at the current step of the scene's agent `track_id`, where it has a valid one.
fn current_state(scene: &Scene, track_id: u64) -> Option<lamp_shared::AgentState> {
    scene
        .agents
        .iter()
        .find(|a| a.track_id == track_id)
        .map(|a| a.history[HISTORY_STEPS - 1])
        .filter(|s| s.valid)
}

/// The real futures as predictions: each scored agent with a valid current state gets
/// its future as all six modes, uniform probabilities. Steps not observed hold the last
/// observed position (the current one before the first), so a track that ends early
/// stands where it was last seen.
fn ground_truth_predictions(
    scene: &Scene,
    futures: &[lamp_sim::GroundTruth],
    out: &mut Vec<AgentPrediction>,
) {
    out.clear();
    for future in futures {
        let Some(current) = current_state(scene, future.track_id) else {
            continue;
        };
        let mut path = [[0.0f32; 2]; FUTURE_STEPS];
        let mut last = [current.x, current.y];
        for (t, point) in path.iter_mut().enumerate() {
            if future.valid[t] {
                last = future.points[t];
            }
            *point = last;
        }
        out.push(AgentPrediction {
            track_id: future.track_id,
            status: AgentStatus::Ok,
            modes: [path; MODES],
            probs: crate::predictors::UNIFORM_PROBS,
        });
    }
}

/// The daemon's predictor `name` for the map in `map_file`, through
/// [`build_predictor`] with the built-in config pointed at that map.
pub(crate) fn predictor_for_map(
    name: &str,
    map_file: &Path,
    model: Option<&Path>,
    model_config: Option<&Path>,
    lane_following_weight: Option<f32>,
) -> anyhow::Result<Box<dyn Predictor>> {
    let mut config = ServeConfig::builtin();
    config.predictor.name = name.to_string();
    config.map.file = map_file.to_string_lossy().into_owned();
    if let Some(model) = model {
        if name != "lamp" && name != "mtr" {
            anyhow::bail!(
                "--model {}: predictor {name} takes no checkpoint (only lamp and mtr do)",
                model.display()
            );
        }
        config.predictor.model = model.to_string_lossy().into_owned();
    }
    if let Some(model_config) = model_config {
        config.predictor.model_config = model_config.to_string_lossy().into_owned();
    }
    config.predictor.lane_following_weight = lane_following_weight;
    build_predictor(name, &config)
}

/// Scores the predictions `preds` of one predictor on one scenario (the `scenario`-th
/// evaluated).
#[allow(clippy::too_many_arguments)]
fn score(
    loaded: &LoadedScenario,
    scenario: usize,
    scene: &Scene,
    futures: &[lamp_sim::GroundTruth],
    preds: &[AgentPrediction],
    predictor: &str,
    tally: &mut Tally,
    dump: Option<&mut PredictionDump>,
) -> anyhow::Result<()> {
    let graph: &LaneGraph = &loaded.map;
    let Tally {
        aggregator,
        unscored,
        agents,
    } = tally;
    let mut dump = dump;
    for future in futures {
        let Some(pred) = preds
            .iter()
            .find(|p| p.track_id == future.track_id && p.status.has_prediction())
        else {
            unscored.no_prediction += 1;
            continue;
        };
        // Scored agents have a state at the current step (lamp-sim's ground_truth).
        let Some(current) = current_state(scene, future.track_id) else {
            unscored.no_prediction += 1;
            continue;
        };
        let gt = GroundTruth {
            points: future.points,
            valid: future.valid,
        };
        let feas = lamp_metrics::check_modes(&pred.modes)
            .ok()
            .map(|()| feasibility(graph, &pose_of(&current), &pred.modes));
        let metrics: AgentMetrics = match agent_metrics(&pred.modes, &pred.probs, &gt, feas) {
            Ok(m) => m,
            Err(MetricsError::NoValidGroundTruth) => {
                unscored.no_ground_truth += 1;
                continue;
            }
            Err(_) => {
                unscored.invalid_prediction += 1;
                continue;
            }
        };
        let travel = lamp_metrics::future_travel([current.x, current.y], &gt);
        aggregator.add(future.agent_type, travel, &metrics);
        agents.insert(
            (scenario, future.track_id),
            (
                future.agent_type,
                travel.map(TravelBucket::of),
                PairedScore {
                    min_fde: metrics.accuracy.min_fde,
                    fr: metrics.feasibility.map(|f| f.fr()),
                    dwf: metrics.dwf,
                },
            ),
        );
        if let Some(d) = dump.as_deref_mut() {
            d.push(&DumpedPrediction {
                scenario_id: &loaded.scenario.scenario_id,
                track_id: &future.track_id_str,
                predictor,
                agent_type: future.agent_type.av2_name(),
                scored: future.category.is_scored(),
                travel,
                modes: pred.modes.iter().map(|m| m.to_vec()).collect(),
                probs: normalised_probs(&pred.probs)?.to_vec(),
                gt: (0..FUTURE_STEPS)
                    .map(|t| future.valid[t].then_some(future.points[t]))
                    .collect(),
            })?;
        }
    }
    Ok(())
}

/// Runs the evaluation that `args` describe and returns its figures (the table is not
/// printed; [`run`] does that).
pub fn evaluate(args: &EvalArgs) -> anyhow::Result<EvalOutcome> {
    let mut dataset = Dataset::open(&args.data)
        .with_context(|| format!("opening the data set {}", args.data.display()))?;
    if let Some(split) = &args.split {
        let split = lamp_sim::Split::parse(split)
            .with_context(|| format!("--split {split}: expected train, val or test"))?;
        dataset = dataset.with_split(split);
    }
    if let Some(n) = args.limit {
        dataset = dataset.truncated(n);
    }
    anyhow::ensure!(
        !dataset.is_empty(),
        "the data set {} has no scenario to evaluate",
        args.data.display()
    );
    let mut evaluated: Vec<Evaluated> = Vec::with_capacity(args.predictors.len());
    for argument in &args.predictors {
        anyhow::ensure!(
            evaluated.iter().all(|e| &e.name != argument),
            "--predictor {argument} given twice: its rows could not be told apart"
        );
        evaluated.push(Evaluated {
            name: argument.clone(),
            spec: PredictorSpec::parse(argument)?,
            instances: HashMap::new(),
            tally: Tally::default(),
            timing: PredictorTiming::default(),
            out: Vec::new(),
        });
    }
    let mut dump = args
        .dump_predictions
        .as_deref()
        .map(PredictionDump::create)
        .transpose()?;
    let progress = if args.no_progress {
        indicatif::ProgressBar::hidden()
    } else {
        let bar = indicatif::ProgressBar::new(dataset.len() as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{prefix} [{bar:40}] {pos}/{len} scenarios, {per_sec}, eta {eta}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> "),
        );
        bar.set_prefix("eval");
        bar
    };
    let mut scenarios = 0usize;
    let mut load_time = Duration::ZERO;
    let mut loading = Instant::now();
    for item in dataset.iter() {
        let loaded = item.context("reading a scenario of the data set")?;
        let targets = args.targets;
        let scene = loaded
            .scenario
            .to_scene_for(NOW_STEP, loaded.entry.map_id, targets)
            .with_context(|| format!("scenario {}", loaded.entry.scenario_id))?;
        let futures = loaded.scenario.ground_truth_for(NOW_STEP, targets);
        load_time += loading.elapsed();
        for e in &mut evaluated {
            let t0 = if e.spec.name == GROUND_TRUTH && e.spec.model.is_none() {
                let t0 = Instant::now();
                ground_truth_predictions(&scene, &futures, &mut e.out);
                t0
            } else {
                let map_file = loaded.entry.map_path.clone();
                if !e.instances.contains_key(&map_file) {
                    let p = predictor_for_map(
                        &e.spec.name,
                        &map_file,
                        e.spec.model.as_deref().or(args.model.as_deref()),
                        e.spec
                            .model_config
                            .as_deref()
                            .or(args.model_config.as_deref()),
                        args.lane_following_weight,
                    )
                    .with_context(|| format!("building predictor {}", e.name))?;
                    if e.instances.len() >= MAX_MAP_INSTANCES {
                        e.instances.clear();
                    }
                    e.instances.insert(map_file.clone(), p);
                }
                let Some(predictor) = e.instances.get_mut(&map_file) else {
                    anyhow::bail!("predictor {} for {} vanished", e.name, map_file.display());
                };
                e.out.clear();
                let t0 = Instant::now();
                predictor.predict(&scene, &mut e.out).with_context(|| {
                    format!("predictor {} on {}", e.name, loaded.entry.scenario_id)
                })?;
                t0
            };
            let t1 = Instant::now();
            score(
                &loaded,
                scenarios,
                &scene,
                &futures,
                &e.out,
                &e.name,
                &mut e.tally,
                dump.as_mut(),
            )?;
            e.timing.predict += t1 - t0;
            e.timing.metrics += t1.elapsed();
        }
        scenarios += 1;
        progress.inc(1);
        loading = Instant::now();
    }
    progress.finish_and_clear();
    if let Some(d) = dump {
        d.finish()?;
    }
    let report = EvalReport {
        dataset: args.data.display().to_string(),
        targets: Some(args.targets.as_str().to_string()),
        rows: evaluated
            .iter()
            .flat_map(|e| e.tally.aggregator.rows(&e.name))
            .chain(
                evaluated
                    .iter()
                    .flat_map(|e| e.tally.aggregator.bucket_rows(&e.name)),
            )
            .collect(),
        paired: paired_rows(&evaluated),
    };
    Ok(EvalOutcome {
        report,
        scenarios,
        unscored: evaluated.iter().map(|e| e.tally.unscored).collect(),
        timing: evaluated.iter().map(|e| e.timing).collect(),
        load_time,
    })
}

/// Each predictor after the first against the first, for vehicles and for all types,
/// then for vehicles in each band of future travel, over the agents both scored
/// ([`lamp_metrics::paired::compare`]). A subset where no comparison can be made (fewer
/// than two such agents, or the first's errors all zero, as for `ground-truth`) has no
/// row.
fn paired_rows(evaluated: &[Evaluated]) -> Vec<PairedRow> {
    let Some((first, rest)) = evaluated.split_first() else {
        return Vec::new();
    };
    let groups = Subset::BOTH.iter().map(|&subset| (subset, None)).chain(
        TravelBucket::ALL
            .iter()
            .map(|&band| (Subset::Vehicles, Some(band))),
    );
    let mut rows = Vec::new();
    for other in rest {
        for (subset, band) in groups.clone() {
            // Agents in a fixed order (scenario, then track), so the draws repeat.
            let mut keys: Vec<(usize, u64)> = first
                .tally
                .agents
                .iter()
                .filter(|(k, (t, b, _))| {
                    subset.contains(*t)
                        && (band.is_none() || *b == band)
                        && other.tally.agents.contains_key(k)
                })
                .map(|(k, _)| *k)
                .collect();
            keys.sort_unstable();
            let scores = |e: &Evaluated| -> Vec<PairedScore> {
                keys.iter()
                    .filter_map(|k| e.tally.agents.get(k).map(|(_, _, s)| *s))
                    .collect()
            };
            if let Ok(comparison) = lamp_metrics::paired::compare(
                &scores(first),
                &scores(other),
                paired::DEFAULT_LEVEL,
                paired::DEFAULT_DRAWS,
                paired::DEFAULT_SEED,
            ) {
                rows.push(PairedRow {
                    predictor: other.name.clone(),
                    baseline: first.name.clone(),
                    subset,
                    bucket: band.map(|b| b.name().to_string()),
                    comparison,
                });
            }
        }
    }
    rows
}

/// Runs `lampd eval`: prints the table as markdown, then what was not scored and the
/// time spent; writes the JSON when asked.
pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    let outcome = evaluate(&args)?;
    println!(
        "{} scenarios of {}, agents scored: {}\n",
        outcome.scenarios,
        outcome.report.dataset,
        args.targets.as_str()
    );
    print!("{}", outcome.report.to_markdown());
    println!();
    let buckets = outcome.report.buckets_markdown();
    if !buckets.is_empty() {
        println!(
            "By future travel (straight line, current position to the last valid point) and by agent type:\n"
        );
        print!("{buckets}");
        println!();
    }
    let failures = outcome.report.fr_failures_markdown();
    if !failures.is_empty() {
        println!("Why modes fail FR (share of all modes, first rule broken):\n");
        print!("{failures}");
        println!();
    }
    let paired = outcome.report.paired_markdown();
    if !paired.is_empty() {
        println!(
            "Against {} on the agents both scored, with a {:.0} % bootstrap interval over the agents ({} draws):\n",
            args.predictors[0],
            paired::DEFAULT_LEVEL * 100.0,
            paired::DEFAULT_DRAWS
        );
        print!("{paired}");
        println!();
    }
    for ((name, u), t) in args
        .predictors
        .iter()
        .zip(&outcome.unscored)
        .zip(&outcome.timing)
    {
        if *u != Unscored::default() {
            println!(
                "{name}: scored agents not averaged: {} without prediction, {} with an invalid prediction, {} without ground truth",
                u.no_prediction, u.invalid_prediction, u.no_ground_truth
            );
        }
        let n = outcome.scenarios as f64;
        println!(
            "{name}: predict {:.1} scenarios/s, metrics {:.1} scenarios/s",
            n / t.predict.as_secs_f64().max(1e-9),
            n / t.metrics.as_secs_f64().max(1e-9),
        );
    }
    println!(
        "loading: {:.1} scenarios/s; metrics alone, all predictors: {:.1} scenarios/s",
        outcome.scenarios as f64 / outcome.load_time.as_secs_f64().max(1e-9),
        outcome.metrics_scenarios_per_second()
    );
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&outcome.report)?;
        std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))?;
        println!("wrote {}", path.display());
    }
    if let Some(path) = &args.dump_predictions {
        println!("wrote {}", path.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_predictor_argument_names_a_predictor_and_may_bring_its_own_checkpoint_and_config() {
        let plain = PredictorSpec::parse("lane").unwrap();
        assert_eq!(
            plain,
            PredictorSpec {
                name: "lane".into(),
                model: None,
                model_config: None
            }
        );
        let own =
            PredictorSpec::parse("lamp@runs/x/lamp-scene.bpk@configs/lamp-scene.toml").unwrap();
        assert_eq!(own.name, "lamp");
        assert_eq!(
            own.model.as_deref(),
            Some(Path::new("runs/x/lamp-scene.bpk"))
        );
        assert_eq!(
            own.model_config.as_deref(),
            Some(Path::new("configs/lamp-scene.toml"))
        );
        let checkpoint = PredictorSpec::parse("mtr@a.bpk").unwrap();
        assert_eq!(
            (checkpoint.model.is_some(), checkpoint.model_config),
            (true, None)
        );
        for bad in ["", "@a.bpk", "lamp@", "lamp@a.bpk@", "lamp@a@b@c"] {
            let err = PredictorSpec::parse(bad).unwrap_err().to_string();
            assert!(err.contains("--predictor"), "{bad:?}: {err}");
        }
    }
}
