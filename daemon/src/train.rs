//! `lampd train --config FILE`: trains a LAMP (or MTR-style) model on a data set in the
//! Argoverse 2 or LAMP synthetic layout, in two stages:
//!
//! 1. the primitive autoencoder over the ground-truth futures of the training set (LAMP
//!    only; dead codes replaced after each epoch; codes in use and perplexity logged);
//!    the MTR-style model instead takes K k-means endpoint intentions of those futures;
//! 2. backbone, selector and decoder end to end with [`stage2_loss`], codebook and
//!    primitive decoder frozen.
//!
//! Each epoch: validation loss and minADE6 / minFDE6 (lamp-metrics) on the validation
//! split, a checkpoint (`model.bpk`, the optimizer record, `state.json`). `--resume`
//! carries on from the last checkpoint (mid-epoch checkpoints too: the shuffled order of an
//! epoch depends on the seed and the epoch only). Curves go to `curves.jsonl`.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, bail};
use burn::module::Param;
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use indicatif::{ProgressBar, ProgressStyle};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use lamp_metrics::{GroundTruth, Modes, accuracy};
use lamp_model::checkpoint;
use lamp_model::config::{Backbone, IntentionKind, ModelConfig};
use lamp_model::features::{POSITION_SCALE, SharedIntentions};
use lamp_model::loss::{intention_path_points, intention_prior_points, stage1_loss, stage2_loss};
use lamp_model::model::LampModel;
use lamp_model::nms::nms_endpoints;
use lamp_model::primitives::{PrimitiveAutoencoder, code_usage};
use lamp_model::train::{
    AgentFuture, SceneSample, TargetRef, codebook_health, collate, complete_local_futures,
    futures_tensor, kmeans,
};
use lamp_shared::limits::{FUTURE_STEPS, MODES};
use lamp_sim::{Dataset, NOW_STEP, Scenario, Split, Targets, track_id_to_u64};

/// Arguments of `lampd train`.
#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// Training config (TOML; see configs/train.toml).
    #[arg(long)]
    pub config: PathBuf,
    /// Carry on from the checkpoint in the output folder.
    #[arg(long)]
    pub resume: bool,
    /// Override the config's data set root.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Override the config's output folder.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Override the config's model config (e.g. one of `configs/ablations/`).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Fine-tune from this checkpoint of the model config (the config's `init`): stage 1
    /// skipped, stage 2 from its parameters.
    #[arg(long)]
    pub init: Option<PathBuf>,
}

/// Settings of one stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageConfig {
    /// Passes over the training set.
    pub epochs: usize,
    /// Targets (stage 2) or futures (stage 1) per step.
    pub batch_size: usize,
    /// AdamW learning rate.
    pub lr: f64,
    /// At most this many steps per epoch (0: the whole training set).
    #[serde(default)]
    pub steps_per_epoch: usize,
    /// Gradient norm clipping (0: none).
    #[serde(default)]
    pub grad_clip: f32,
    /// Stop the stage after this many minutes of wall time (0: no limit). Breaks exact
    /// reproducibility when it triggers; the log says where it stopped.
    #[serde(default)]
    pub time_limit_minutes: f64,
    /// How the learning rate changes over the stage's steps.
    #[serde(default)]
    pub lr_schedule: LrSchedule,
    /// AdamW's decoupled weight decay (at least 0; default [`DEFAULT_WEIGHT_DECAY`]).
    #[serde(default = "default_weight_decay")]
    pub weight_decay: f32,
}

/// AdamW's weight decay where a stage does not set `weight_decay`.
pub const DEFAULT_WEIGHT_DECAY: f32 = 1e-4;

fn default_weight_decay() -> f32 {
    DEFAULT_WEIGHT_DECAY
}

/// Learning-rate schedule of a stage.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    /// `lr` at every step.
    #[default]
    Constant,
    /// Half a cosine from `lr` down to 5 % of it at the stage's last step.
    Cosine,
}

impl StageConfig {
    /// Steps per epoch over `items` training items: all batches, or `steps_per_epoch`
    /// when that is set and fewer.
    pub fn epoch_steps(&self, items: usize) -> usize {
        let full = items.div_ceil(self.batch_size);
        if self.steps_per_epoch > 0 {
            full.min(self.steps_per_epoch)
        } else {
            full
        }
    }

    /// The learning rate of step `step` (0-based) of a stage of `total` steps.
    pub fn lr_at(&self, step: u64, total: u64) -> f64 {
        match self.lr_schedule {
            LrSchedule::Constant => self.lr,
            LrSchedule::Cosine => {
                let progress = (step as f64 / total.max(1) as f64).clamp(0.0, 1.0);
                let floor = 0.05;
                self.lr
                    * (floor
                        + (1.0 - floor) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos()))
            }
        }
    }
}

/// A training config (`configs/train.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Model config file (relative to the current directory), e.g. `configs/lamp-s.toml`.
    pub model: PathBuf,
    /// Data set root (lamp-sim dataset output, or the Argoverse 2 layout).
    pub data: PathBuf,
    /// Output folder: checkpoints, state, curves.
    pub out: PathBuf,
    /// Seed of initialisation, shuffling, noise.
    pub seed: u64,
    /// At most this many training scenarios (0: all).
    #[serde(default)]
    pub max_train_scenarios: usize,
    /// At most this many validation scenarios (0: all).
    #[serde(default)]
    pub max_val_scenarios: usize,
    /// Save a mid-epoch checkpoint every this many steps (0: only at epoch ends).
    #[serde(default)]
    pub checkpoint_every_steps: usize,
    /// Further data sets mixed into training (real recordings, typically): every
    /// scenario of each that its filter keeps, used `repeat` times per epoch. They are
    /// training data only; validation stays on the main data set's val split.
    #[serde(default)]
    pub mix: Vec<MixedData>,
    /// Which stage-2 checkpoint the run ends with: `"last"` (the default: its last epoch)
    /// or `"best"` (the epoch of lowest validation minFDE6, kept as `best.bpk` when it
    /// comes). Validation decides only as well as it is large: set `max_val_scenarios`
    /// to a few hundred.
    #[serde(default)]
    pub keep: KeepCheckpoint,
    /// Stage 2: average the parameters of its last this many epochs (0: none), kept as
    /// `average-N.bpk` (N: the epochs in it so far) and validated at the end of the stage
    /// beside the best epoch; `keep = "average"` ends the run with it.
    #[serde(default)]
    pub average_epochs: usize,
    /// A checkpoint (`.bpk`) of the model config to start from, for a fine-tune (another
    /// data set, or another context size: a model's weights do not depend on how many
    /// agents and polylines a target sees). Stage 1 is skipped, so the checkpoint's
    /// primitives (or MTR anchors) are kept, and stage 2 starts from its parameters with a
    /// fresh optimizer. Unset: train from scratch.
    #[serde(default)]
    pub init: Option<PathBuf>,
    /// Moving traffic oversampled: each training target of the main data set whose
    /// future travel ([`lamp_metrics::future_travel`], straight line) is at least this
    /// many metres is used `moving_repeat` times per epoch. 0 (the default): no target is
    /// repeated. `[[mix]]` data sets keep their own `repeat`.
    #[serde(default)]
    pub moving_travel_m: f64,
    /// How many times per epoch a target travelling at least `moving_travel_m` is used
    /// (at least 1; 1, the default, uses it once as every other target).
    #[serde(default = "one")]
    pub moving_repeat: usize,
    /// Stage 1: the primitive autoencoder (LAMP).
    pub stage1: StageConfig,
    /// Stage 2: end to end.
    pub stage2: StageConfig,
}

impl TrainConfig {
    /// Reads and checks a config file.
    pub fn from_file(path: &Path) -> anyhow::Result<TrainConfig> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let config: TrainConfig =
            toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        if let Some(m) = config.mix.iter().find(|m| m.repeat == 0) {
            bail!(
                "{}: [[mix]] {} needs repeat >= 1",
                path.display(),
                m.data.display()
            );
        }
        if let Some(m) = config.mix.iter().find(|m| {
            m.now_steps.is_empty()
                || m.now_steps
                    .iter()
                    .any(|&n| !(MIN_MIX_NOW_STEP..=NOW_STEP).contains(&n))
        }) {
            bail!(
                "{}: [[mix]] {} needs now_steps, each from {MIN_MIX_NOW_STEP} to {NOW_STEP}, got {:?}",
                path.display(),
                m.data.display(),
                m.now_steps
            );
        }
        if config.moving_repeat == 0
            || !(config.moving_travel_m.is_finite() && config.moving_travel_m >= 0.0)
        {
            bail!(
                "{}: moving_repeat needs to be at least 1 and moving_travel_m a distance of 0 or more, got {} and {}",
                path.display(),
                config.moving_repeat,
                config.moving_travel_m
            );
        }
        if config.average_epochs > config.stage2.epochs {
            bail!(
                "{}: average_epochs = {} is more than the {} epochs of [stage2]",
                path.display(),
                config.average_epochs,
                config.stage2.epochs
            );
        }
        if config.keep == KeepCheckpoint::Average && config.average_epochs == 0 {
            bail!(
                "{}: keep = \"average\" needs average_epochs >= 1",
                path.display()
            );
        }
        for (name, s) in [("stage1", &config.stage1), ("stage2", &config.stage2)] {
            if s.batch_size == 0 || !(s.lr.is_finite() && s.lr > 0.0) {
                bail!(
                    "{}: [{name}] needs batch_size > 0 and lr > 0",
                    path.display()
                );
            }
            if !(s.weight_decay.is_finite() && s.weight_decay >= 0.0) {
                bail!(
                    "{}: [{name}] needs weight_decay >= 0, got {}",
                    path.display(),
                    s.weight_decay
                );
            }
        }
        Ok(config)
    }
}

/// A data set mixed into training (`[[mix]]` of a training config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MixedData {
    /// Data set root in the AV2 layout (or a LAMP synthetic set: then its train split).
    pub data: PathBuf,
    /// Only scenarios whose id starts with one of these (empty: all). Lets a config
    /// keep some real windows out of training, for measuring.
    #[serde(default)]
    pub include: Vec<String>,
    /// How many times each of its targets and futures is used per epoch (at least 1).
    #[serde(default = "one")]
    pub repeat: usize,
    /// The steps each of its scenarios is seen at as "now" (default: [`NOW_STEP`] alone,
    /// as the scenarios are evaluated). An earlier now is the same recording a little
    /// sooner, with a shorter history and a future that ends before the scenario does:
    /// more distinct samples of scarce real traffic. Each step is at least
    /// [`MIN_MIX_NOW_STEP`] (a second of history) and at most [`NOW_STEP`] (the latest
    /// with a whole future in a 110-step scenario); a scenario too short for a step is
    /// skipped at it.
    #[serde(default = "default_now_steps")]
    pub now_steps: Vec<usize>,
    /// Which of its agents are training targets: `"scored"` (the default: the
    /// benchmark's scored and focal tracks) or `"full-tracks"` (also every other road
    /// user tracked at the step and through the whole future, parked cars included;
    /// `lampd eval --targets`).
    #[serde(default)]
    pub targets: Targets,
}

fn one() -> usize {
    1
}

fn default_now_steps() -> Vec<usize> {
    vec![NOW_STEP]
}

/// The earliest "now" a `[[mix]]` may use: a second of history (10 steps).
pub const MIN_MIX_NOW_STEP: usize = 9;

impl MixedData {
    /// The scenarios of this mix, as its filter keeps them.
    pub fn dataset(&self) -> anyhow::Result<Dataset> {
        let dataset = Dataset::open(&self.data)
            .with_context(|| format!("opening the mixed data set {}", self.data.display()))?;
        let has_splits = dataset.entries().iter().any(|e| e.split.is_some());
        let dataset = if has_splits {
            dataset.with_split(Split::Train)
        } else {
            dataset
        };
        let include = self.include.clone();
        let dataset = dataset.filtered(|e| {
            include.is_empty()
                || include
                    .iter()
                    .any(|p| e.scenario_id.starts_with(p.as_str()))
        });
        anyhow::ensure!(
            !dataset.is_empty(),
            "the mixed data set {} has no scenario its include filter keeps",
            self.data.display()
        );
        Ok(dataset)
    }
}

/// Which stage-2 checkpoint a run ends with (`keep` of the training config).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum KeepCheckpoint {
    /// The last epoch's.
    #[default]
    Last,
    /// The epoch of lowest validation minFDE6.
    Best,
    /// The mean of the parameters of the last `average_epochs` epochs.
    Average,
}

/// Where training stands (`state.json`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// 1 or 2: the stage in progress (3: done).
    pub stage: u32,
    /// Completed epochs of that stage.
    pub epoch: usize,
    /// Steps done within the current epoch (a mid-epoch checkpoint).
    pub step_in_epoch: usize,
    /// Optimizer steps of that stage so far.
    pub step: u64,
    /// Wall seconds spent training so far, all stages.
    pub elapsed_s: f64,
    /// The stage-2 epoch of lowest validation minFDE6 so far and that minFDE6 (metres),
    /// whose model is `best.bpk`.
    #[serde(default)]
    pub best: Option<(usize, f64)>,
    /// Stage-2 epochs in the parameter average so far (`average-N.bpk`, N this count).
    #[serde(default)]
    pub averaged: usize,
}

/// One line of `curves.jsonl`.
#[derive(Debug, Clone, Default, Serialize)]
struct CurvePoint {
    stage: u32,
    epoch: usize,
    step: u64,
    kind: &'static str,
    loss: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    val_loss: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    reconstruction_ade_m: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    codes_in_use: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    perplexity: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    min_ade6: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    min_fde6: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    nll: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    selector_kl: Option<f64>,
    /// Lane-adherence loss (metres, summed over decoder layers), when weighted.
    #[serde(skip_serializing_if = "Option::is_none")]
    lane: Option<f64>,
    elapsed_s: f64,
}

/// The files of a run folder.
struct RunFiles {
    dir: PathBuf,
}

impl RunFiles {
    fn model(&self) -> PathBuf {
        self.dir.join("model.bpk")
    }
    fn optimizer(&self, stage: u32) -> PathBuf {
        self.dir.join(format!("optimizer-stage{stage}.bpk"))
    }
    fn state(&self) -> PathBuf {
        self.dir.join("state.json")
    }
    fn best(&self) -> PathBuf {
        self.dir.join("best.bpk")
    }
    /// The mean of the last `epochs` stage-2 epochs' parameters.
    fn average(&self, epochs: usize) -> PathBuf {
        self.dir.join(format!("average-{epochs}.bpk"))
    }
    fn curves(&self) -> PathBuf {
        self.dir.join("curves.jsonl")
    }
}

/// A scenario as a training scene: the scene at step `now` ([`NOW_STEP`] as evaluated)
/// and each agent's future (the [`FUTURE_STEPS`] steps after it, where recorded), the
/// agents that `targets` includes marked for prediction (training targets).
pub fn scene_sample(
    scenario: &Scenario,
    now: usize,
    map_id: u32,
    map: Arc<lamp_map::LaneGraph>,
    targets: Targets,
) -> anyhow::Result<SceneSample> {
    anyhow::ensure!(
        now + FUTURE_STEPS < scenario.num_timestamps,
        "scenario {}: now step {now} leaves less than {FUTURE_STEPS} future steps of its {}",
        scenario.scenario_id,
        scenario.num_timestamps
    );
    let scene = scenario
        .to_scene_for(now, map_id, targets)
        .with_context(|| format!("scenario {}", scenario.scenario_id))?;
    let futures = scene
        .agents
        .iter()
        .map(|agent| {
            let track = scenario
                .tracks
                .iter()
                .find(|t| track_id_to_u64(&t.track_id) == agent.track_id)?;
            let mut f = AgentFuture {
                points: [[0.0; 2]; FUTURE_STEPS],
                valid: [false; FUTURE_STEPS],
            };
            for s in &track.object_states {
                if s.timestep > now && s.timestep <= now + FUTURE_STEPS {
                    let t = s.timestep - now - 1;
                    let p = [s.position[0] as f32, s.position[1] as f32];
                    if p[0].is_finite() && p[1].is_finite() {
                        f.points[t] = p;
                        f.valid[t] = true;
                    }
                }
            }
            f.valid.iter().any(|&v| v).then_some(f)
        })
        .collect();
    Ok(SceneSample {
        scene,
        futures,
        map,
    })
}

/// Loads the scenarios of `dataset` (at most `max`, 0: all) as training scenes at
/// [`NOW_STEP`]; scenarios that fail to load are skipped with a warning.
pub fn load_scenes(dataset: &Dataset, max: usize) -> Vec<SceneSample> {
    load_scenes_at(dataset, max, &[NOW_STEP], Targets::Scored)
}

/// [`load_scenes`] with each scenario seen at each step of `nows` (a scene per scenario
/// and step, scenario by scenario; `max` counts the scenarios that gave a scene), the
/// agents that `targets` includes marked for prediction. A
/// scenario that fails to load, or to become a scene at one of the steps, is skipped
/// there with a warning.
pub fn load_scenes_at(
    dataset: &Dataset,
    max: usize,
    nows: &[usize],
    targets: Targets,
) -> Vec<SceneSample> {
    let mut out = Vec::new();
    let mut taken = 0;
    for item in dataset.iter() {
        if max > 0 && taken >= max {
            break;
        }
        let loaded = match item {
            Ok(l) => l,
            Err(e) => {
                eprintln!("warning: skipping a scenario: {e:#}");
                continue;
            }
        };
        let before = out.len();
        for &now in nows {
            match scene_sample(
                &loaded.scenario,
                now,
                loaded.entry.map_id,
                loaded.map.clone(),
                targets,
            ) {
                Ok(s) => out.push(s),
                Err(e) => eprintln!("warning: skipping a scenario at step {now}: {e:#}"),
            }
        }
        if out.len() > before {
            taken += 1;
        }
    }
    out
}

/// Targets of a scene list that featurise (the rest are dropped).
fn target_refs(config: &ModelConfig, scenes: &[SceneSample]) -> Vec<TargetRef> {
    let device = Device::flex();
    // Whether a target featurises is the per-target features' answer (the scene backbone
    // builds those too); the scene's own tokens never refuse a target that has them.
    let config = &ModelConfig {
        backbone: Backbone::Target,
        ..config.clone()
    };
    let mut refs = Vec::new();
    for (i, s) in scenes.iter().enumerate() {
        for agent in s.targets() {
            let r = TargetRef { scene: i, agent };
            if collate(config, scenes, &[r], None, None, &device).is_ok() {
                refs.push(r);
            }
        }
    }
    refs
}

/// The targets of `refs` whose future travel ([`lamp_metrics::future_travel`]: the
/// straight line from the current position to the last observed future point) is at
/// least `min_travel_m`; targets without a current state or an observed future are left
/// out.
fn moving_targets(scenes: &[SceneSample], refs: &[TargetRef], min_travel_m: f64) -> Vec<TargetRef> {
    refs.iter()
        .copied()
        .filter(|r| {
            let Some(sample) = scenes.get(r.scene) else {
                return false;
            };
            let (Some(agent), Some(Some(future))) = (
                sample.scene.agents.get(r.agent),
                sample.futures.get(r.agent),
            ) else {
                return false;
            };
            let Some((_, now)) = agent.last_valid() else {
                return false;
            };
            let gt = lamp_metrics::GroundTruth {
                points: future.points,
                valid: future.valid,
            };
            lamp_metrics::future_travel([now.x, now.y], &gt).is_some_and(|d| d >= min_travel_m)
        })
        .collect()
}

/// Reorders shuffled targets so that the targets of one scene come together (the scene
/// backbone encodes each scene of a batch once): scenes in a random order, each copy of a
/// repeated target (a `[[mix]]` data set's `repeat`) in a scene group of its own, so the
/// copies of a target spread over the epoch instead of filling one batch.
fn group_by_scene(order: &mut [TargetRef], rng: &mut ChaCha8Rng) {
    use std::collections::HashMap;
    let mut copies: HashMap<TargetRef, u64> = HashMap::new();
    let mut groups: HashMap<(usize, u64), u64> = HashMap::new();
    let mut keyed: Vec<(u64, usize, TargetRef)> = order
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let copy = copies.entry(*r).or_insert(0);
            let group = (r.scene, *copy);
            *copy += 1;
            let key = *groups.entry(group).or_insert_with(|| rng.random());
            (key, i, *r)
        })
        .collect();
    keyed.sort_unstable_by_key(|&(key, i, _)| (key, i));
    for (slot, (_, _, r)) in order.iter_mut().zip(keyed) {
        *slot = r;
    }
}

fn progress(len: u64, prefix: String) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {msg} {per_sec} ETA {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_prefix(prefix);
    bar
}

fn scalar(t: Tensor<1>) -> f64 {
    t.into_scalar::<f32>() as f64
}

fn append_curve(path: &Path, point: &CurvePoint) -> anyhow::Result<()> {
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("opening {}", path.display()))?;
    writeln!(f, "{}", serde_json::to_string(point)?)?;
    Ok(())
}

fn save_state(files: &RunFiles, state: &TrainState) -> anyhow::Result<()> {
    let tmp = files.dir.join("state.json.tmp");
    std::fs::write(&tmp, serde_json::to_string_pretty(state)?)?;
    std::fs::rename(&tmp, files.state())?;
    Ok(())
}

fn save_checkpoint(
    files: &RunFiles,
    model: &LampModel,
    optim: &ModuleOptimizer,
    state: &TrainState,
) -> anyhow::Result<()> {
    checkpoint::save_file(model.clone(), &files.model())?;
    optim
        .save(files.optimizer(state.stage))
        .map_err(|e| anyhow::anyhow!("saving the optimizer record: {e:?}"))?;
    save_state(files, state)
}

fn new_optimizer(stage: &StageConfig) -> ModuleOptimizer {
    let mut c = AdamWConfig::new().with_weight_decay(stage.weight_decay);
    if stage.grad_clip > 0.0 {
        c = c.with_grad_clipping(Some(burn::grad_clipping::GradientClippingConfig::Norm(
            stage.grad_clip,
        )));
    }
    c.init()
}

/// Validation of stage 2: mean loss and minADE6 / minFDE6 (metres) over `refs`.
fn validate_stage2(
    model: &LampModel,
    scenes: &[SceneSample],
    refs: &[TargetRef],
    endpoints: Option<&[[f32; 2]]>,
    intentions: Option<&SharedIntentions>,
    batch_size: usize,
) -> anyhow::Result<(f64, f64, f64)> {
    let device = Device::flex();
    let model = model.valid();
    let (mut loss, mut batches) = (0.0, 0usize);
    let (mut ade, mut fde, mut n) = (0.0, 0.0, 0usize);
    for chunk in refs.chunks(batch_size.max(1)) {
        let batch = collate(&model.config, scenes, chunk, endpoints, intentions, &device)?;
        loss += scalar(stage2_loss(&model, &batch.inputs, &batch.targets).total);
        batches += 1;
        let modes = model.forward(&batch.inputs).final_modes()?;
        for (m, (points, valid)) in modes.iter().zip(&batch.futures) {
            let ends: Vec<[f32; 2]> = m.paths.iter().map(|p| p[FUTURE_STEPS - 1]).collect();
            let (chosen, probs) = nms_endpoints(&ends, &m.probs, model.config.nms_threshold, MODES);
            let Some(&first) = chosen.first() else {
                continue;
            };
            let mut out: Modes = [m.paths[first]; MODES];
            let mut p = [0.0f32; MODES];
            for (slot, (&i, &pi)) in chosen.iter().zip(&probs).enumerate() {
                out[slot] = m.paths[i];
                p[slot] = pi;
            }
            let gt = GroundTruth {
                points: *points,
                valid: *valid,
            };
            if let Ok(a) = accuracy(&out, &p, &gt) {
                ade += a.min_ade;
                fde += a.min_fde;
                n += 1;
            }
        }
    }
    let n = n.max(1) as f64;
    Ok((loss / batches.max(1) as f64, ade / n, fde / n))
}

/// Validation of stage 1: reconstruction loss (scaled units), mean reconstruction ADE
/// (metres, hard nearest code), and the code usage over `futures`.
fn validate_stage1(
    ae: &PrimitiveAutoencoder,
    futures: &[[[f32; 2]; FUTURE_STEPS]],
    k: usize,
) -> (f64, f64, Vec<u64>) {
    let device = Device::flex();
    let ae = ae.valid();
    let mut usage = vec![0u64; k];
    let (mut mse, mut ade, mut n) = (0.0, 0.0, 0usize);
    for chunk in futures.chunks(1024) {
        let x = futures_tensor(chunk, &device).mul_scalar(POSITION_SCALE);
        let out = ae.forward(x.clone(), false);
        let diff = out.reconstruction - x;
        mse += scalar(diff.clone().powi_scalar(2).mean()) * chunk.len() as f64;
        let d = diff
            .powi_scalar(2)
            .sum_dim(2)
            .sqrt()
            .mean()
            .div_scalar(POSITION_SCALE);
        ade += scalar(d) * chunk.len() as f64;
        n += chunk.len();
        for (u, v) in usage.iter_mut().zip(code_usage(out.quantized.indices, k)) {
            *u += v;
        }
    }
    let n = n.max(1) as f64;
    (mse / n, ade / n, usage)
}

fn elapsed(state: &TrainState, start: Instant) -> f64 {
    state.elapsed_s + start.elapsed().as_secs_f64()
}

/// Runs `lampd train`.
pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    let mut config = TrainConfig::from_file(&args.config)?;
    if let Some(d) = args.data {
        config.data = d;
    }
    if let Some(o) = args.out {
        config.out = o;
    }
    if let Some(m) = args.model {
        config.model = m;
    }
    if let Some(i) = args.init {
        config.init = Some(i);
    }
    train(&config, args.resume).map(|_| ())
}

/// Trains as `config` says; `resume` carries on from the run folder's checkpoint.
pub fn train(config: &TrainConfig, resume: bool) -> anyhow::Result<TrainState> {
    let model_config = ModelConfig::from_file(&config.model)?;
    let files = RunFiles {
        dir: config.out.clone(),
    };
    std::fs::create_dir_all(&files.dir)
        .with_context(|| format!("creating {}", files.dir.display()))?;
    let device = Device::flex().autodiff();
    device.seed(config.seed);
    // A checkpoint to fine-tune from is read first, so that a wrong one is said at once.
    let mut init_model = match &config.init {
        Some(init) => Some((
            checkpoint::load_file(&model_config, init, &device)
                .with_context(|| format!("init = {}", init.display()))?
                .0,
            init,
        )),
        None => None,
    };

    let dataset = Dataset::open(&config.data)
        .with_context(|| format!("opening the data set {}", config.data.display()))?;
    let val = dataset.clone().with_split(Split::Val);
    let (train_set, val_set) = if !val.is_empty() {
        (dataset.with_split(Split::Train), val)
    } else {
        eprintln!(
            "warning: {} has no val split: training and validating on all its scenarios",
            config.data.display()
        );
        (dataset.clone(), dataset)
    };
    let t0 = Instant::now();
    let mut train_scenes = load_scenes(&train_set, config.max_train_scenarios);
    let val_scenes = load_scenes(&val_set, config.max_val_scenarios);
    let mut train_refs = target_refs(&model_config, &train_scenes);
    let val_refs = target_refs(&model_config, &val_scenes);
    let mut train_futures = complete_local_futures(&train_scenes);
    let val_futures = complete_local_futures(&val_scenes);
    if config.moving_travel_m > 0.0 && config.moving_repeat > 1 {
        let moving = moving_targets(&train_scenes, &train_refs, config.moving_travel_m);
        println!(
            "moving traffic: {} of {} training targets travel {} m or more, each used {} times",
            moving.len(),
            train_refs.len(),
            config.moving_travel_m,
            config.moving_repeat
        );
        for _ in 1..config.moving_repeat {
            train_refs.extend_from_slice(&moving);
        }
    }
    for mix in &config.mix {
        let scenes = load_scenes_at(&mix.dataset()?, 0, &mix.now_steps, mix.targets);
        let refs = target_refs(&model_config, &scenes);
        let futures = complete_local_futures(&scenes);
        println!(
            "mix: {} scenes ({} targets, {} complete futures) of {} at now steps {:?}, each used {} times",
            scenes.len(),
            refs.len(),
            futures.len(),
            mix.data.display(),
            mix.now_steps,
            mix.repeat
        );
        let base = train_scenes.len();
        for _ in 0..mix.repeat {
            train_refs.extend(refs.iter().map(|r| TargetRef {
                scene: base + r.scene,
                agent: r.agent,
            }));
            train_futures.extend_from_slice(&futures);
        }
        train_scenes.extend(scenes);
    }
    println!(
        "data: {} train scenarios ({} targets, {} complete futures), {} val scenarios ({} targets), loaded in {:.1} s",
        train_scenes.len(),
        train_refs.len(),
        train_futures.len(),
        val_scenes.len(),
        val_refs.len(),
        t0.elapsed().as_secs_f64()
    );
    if train_refs.is_empty() || train_futures.is_empty() {
        bail!("no training targets in {}", config.data.display());
    }
    if val_refs.is_empty() {
        bail!("no validation targets in {}", config.data.display());
    }

    let mut state = TrainState {
        stage: 1,
        ..TrainState::default()
    };
    let mut model = LampModel::new(&model_config, &device);
    if resume && files.state().is_file() {
        state = serde_json::from_str(&std::fs::read_to_string(files.state())?)
            .with_context(|| format!("reading {}", files.state().display()))?;
        let (m, _) = checkpoint::load_file(&model_config, &files.model(), &device)?;
        model = m;
        println!(
            "resuming: stage {} after epoch {} (step {} in the epoch, {} steps)",
            state.stage, state.epoch, state.step_in_epoch, state.step
        );
    } else if !resume {
        let _ = std::fs::remove_file(files.curves());
    }
    let lamp = model_config.intention == IntentionKind::Lamp;

    if state.stage == 1 {
        if let Some((m, init)) = init_model.take() {
            // A fine-tune: the checkpoint's primitives (or anchors) and parameters.
            model = m;
            println!(
                "init: stage 2 starts from {}; stage 1 skipped (its primitives kept)",
                init.display()
            );
        } else if lamp {
            model = stage1(
                config,
                &files,
                model,
                &mut state,
                &train_futures,
                &val_futures,
            )?;
        } else {
            // MTR-style: K k-means endpoint intentions of the training futures.
            let ends: Vec<[f32; 2]> = train_futures.iter().map(|f| f[FUTURE_STEPS - 1]).collect();
            let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
            let centres = kmeans(&ends, model_config.k, 25, &mut rng);
            let flat: Vec<f32> = centres
                .iter()
                .flat_map(|c| [c[0] * POSITION_SCALE, c[1] * POSITION_SCALE])
                .collect();
            let anchors =
                Tensor::<2>::from_data(TensorData::new(flat, [model_config.k, 2]), &device);
            model.anchors = model
                .anchors
                .map(|p| p.map(|_| anchors.clone()))
                .or_else(|| Some(Param::from_tensor(anchors)));
            println!(
                "stage 1 (mtr): {} k-means endpoint intentions",
                centres.len()
            );
        }
        state.stage = 2;
        state.epoch = 0;
        state.step = 0;
        state.step_in_epoch = 0;
        checkpoint::save_file(model.clone(), &files.model())?;
        save_state(&files, &state)?;
    }
    if state.stage == 2 {
        model = stage2(
            config,
            &files,
            model,
            &mut state,
            &train_scenes,
            &train_refs,
            &val_scenes,
            &val_refs,
        )?;
        state.stage = 3;
        save_state(&files, &state)?;
    }
    let final_path = files.dir.join(format!("{}.bpk", model_config.name));
    match (config.keep, state.best) {
        (KeepCheckpoint::Best, Some((epoch, fde))) => {
            std::fs::copy(files.best(), &final_path).with_context(|| {
                format!(
                    "copying {} to {}",
                    files.best().display(),
                    final_path.display()
                )
            })?;
            println!("kept stage 2 epoch {epoch}, validation minFDE6 {fde:.3} m (keep = \"best\")");
        }
        (KeepCheckpoint::Average, _) if state.averaged > 0 => {
            let average = files.average(state.averaged);
            std::fs::copy(&average, &final_path).with_context(|| {
                format!("copying {} to {}", average.display(), final_path.display())
            })?;
            println!(
                "kept the mean of the last {} stage 2 epochs' parameters (keep = \"average\")",
                state.averaged
            );
        }
        (KeepCheckpoint::Average, _) => {
            println!(
                "keep = \"average\": the stage ended before its averaged epochs, kept the last epoch"
            );
            checkpoint::save_file(model.valid(), &final_path)?;
        }
        _ => checkpoint::save_file(model.valid(), &final_path)?,
    }
    println!(
        "done in {:.1} min: {}",
        state.elapsed_s / 60.0,
        final_path.display()
    );
    Ok(state)
}

fn stage1(
    config: &TrainConfig,
    files: &RunFiles,
    mut model: LampModel,
    state: &mut TrainState,
    train: &[[[f32; 2]; FUTURE_STEPS]],
    val: &[[[f32; 2]; FUTURE_STEPS]],
) -> anyhow::Result<LampModel> {
    let s = &config.stage1;
    let k = model.config.k;
    let device = Device::flex().autodiff();
    let mut optim = new_optimizer(s);
    if state.step > 0 && files.optimizer(1).is_file() {
        optim = optim
            .load(files.optimizer(1))
            .map_err(|e| anyhow::anyhow!("loading the stage-1 optimizer record: {e:?}"))?;
    }
    let start = Instant::now();
    let mut ae = model.primitives;
    let steps = s.epoch_steps(train.len());
    let total_steps = (s.epochs * steps) as u64;
    while state.epoch < s.epochs {
        let epoch = state.epoch;
        let mut order: Vec<usize> = (0..train.len()).collect();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(
            config.seed ^ (1 << 40) ^ epoch as u64,
        ));
        let bar = progress(
            steps as u64,
            format!("stage 1 epoch {}/{}", epoch + 1, s.epochs),
        );
        bar.set_position(state.step_in_epoch as u64);
        let mut usage = vec![0u64; k];
        let (mut sum, mut count) = (0.0, 0usize);
        for step in state.step_in_epoch..steps {
            let idx = &order[step * s.batch_size..((step + 1) * s.batch_size).min(order.len())];
            let batch: Vec<_> = idx.iter().map(|&i| train[i]).collect();
            let loss = stage1_loss(&ae, futures_tensor(&batch, &device));
            for (u, v) in usage.iter_mut().zip(code_usage(loss.indices.clone(), k)) {
                *u += v;
            }
            let grads = GradientsParams::from_grads(loss.total.backward(), &ae);
            let value = scalar(loss.reconstruction);
            ae = optim.step(s.lr_at(state.step, total_steps), ae, grads);
            state.step += 1;
            sum += value;
            count += 1;
            bar.set_message(format!("loss {:.5}", sum / count as f64));
            bar.inc(1);
            if config.checkpoint_every_steps > 0
                && state
                    .step
                    .is_multiple_of(config.checkpoint_every_steps as u64)
            {
                state.step_in_epoch = step + 1;
                model.primitives = ae.clone();
                let st = TrainState {
                    elapsed_s: elapsed(state, start),
                    ..state.clone()
                };
                save_checkpoint(files, &model, &optim, &st)?;
            }
        }
        bar.finish_and_clear();
        // Dead codes: replaced by jittered copies of used ones.
        let (q, replaced) = ae.quantizer.replace_dead_codes(
            &usage,
            &mut ChaCha8Rng::seed_from_u64(config.seed + epoch as u64),
            0.1,
        );
        ae.quantizer = q;
        let (val_loss, rec_ade, val_usage) = validate_stage1(&ae, val, k);
        let (in_use, perplexity) = codebook_health(&val_usage);
        state.epoch += 1;
        state.step_in_epoch = 0;
        let point = CurvePoint {
            stage: 1,
            epoch: state.epoch,
            step: state.step,
            kind: "epoch",
            loss: sum / count.max(1) as f64,
            val_loss: Some(val_loss),
            reconstruction_ade_m: Some(rec_ade),
            codes_in_use: Some(in_use),
            perplexity: Some(perplexity),
            elapsed_s: elapsed(state, start),
            ..CurvePoint::default()
        };
        append_curve(&files.curves(), &point)?;
        println!(
            "stage 1 epoch {}: loss {:.5} val {:.5} reconstruction ADE {:.2} m, codes in use {in_use}/{k}, perplexity {perplexity:.1}, {replaced} dead codes replaced, {:.0} s",
            state.epoch, point.loss, val_loss, rec_ade, point.elapsed_s
        );
        model.primitives = ae.clone();
        let st = TrainState {
            elapsed_s: elapsed(state, start),
            ..state.clone()
        };
        save_checkpoint(files, &model, &optim, &st)?;
        if s.time_limit_minutes > 0.0 && start.elapsed().as_secs_f64() > s.time_limit_minutes * 60.0
        {
            println!(
                "stage 1: time limit of {} min reached after epoch {}",
                s.time_limit_minutes, state.epoch
            );
            break;
        }
    }
    state.elapsed_s = elapsed(state, start);
    model.primitives = ae;
    Ok(model)
}

#[allow(clippy::too_many_arguments)]
fn stage2(
    config: &TrainConfig,
    files: &RunFiles,
    mut model: LampModel,
    state: &mut TrainState,
    train_scenes: &[SceneSample],
    train_refs: &[TargetRef],
    val_scenes: &[SceneSample],
    val_refs: &[TargetRef],
) -> anyhow::Result<LampModel> {
    let s = &config.stage2;
    let device = Device::flex().autodiff();
    let mut optim = new_optimizer(s);
    if state.step > 0 && files.optimizer(2).is_file() {
        optim = optim
            .load(files.optimizer(2))
            .map_err(|e| anyhow::anyhow!("loading the stage-2 optimizer record: {e:?}"))?;
    }
    let lamp = model.config.intention == IntentionKind::Lamp;
    let endpoints = lamp.then(|| intention_prior_points(&model));
    let ends = endpoints.as_deref();
    let aligned = model.config.own_intentions().then(|| {
        SharedIntentions::for_config(intention_path_points(&model), model.config.match_speed)
    });
    let aligned = aligned.as_ref();
    let start = Instant::now();
    let steps = s.epoch_steps(train_refs.len());
    let total_steps = (s.epochs * steps) as u64;
    while state.epoch < s.epochs {
        let epoch = state.epoch;
        let mut order: Vec<TargetRef> = train_refs.to_vec();
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ (2 << 40) ^ epoch as u64);
        order.shuffle(&mut rng);
        if model.config.backbone == Backbone::Scene {
            group_by_scene(&mut order, &mut rng);
        }
        let bar = progress(
            steps as u64,
            format!("stage 2 epoch {}/{}", epoch + 1, s.epochs),
        );
        bar.set_position(state.step_in_epoch as u64);
        let (mut sum, mut nll, mut kl, mut lane, mut count) = (0.0, 0.0, 0.0, 0.0, 0usize);
        let weighs_lane = model.config.lambda_lane > 0.0;
        let mut stopped = false;
        for step in state.step_in_epoch..steps {
            let chunk = &order[step * s.batch_size..((step + 1) * s.batch_size).min(order.len())];
            let batch = collate(&model.config, train_scenes, chunk, ends, aligned, &device)?;
            let loss = stage2_loss(&model, &batch.inputs, &batch.targets);
            let total = scalar(loss.total.clone());
            if !total.is_finite() {
                bail!("stage 2: non-finite loss at step {}", state.step);
            }
            nll += scalar(loss.nll.clone());
            kl += scalar(loss.selector_kl.clone());
            if weighs_lane {
                lane += scalar(loss.lane.clone());
            }
            let grads = GradientsParams::from_grads(loss.total.backward(), &model);
            model = optim.step(s.lr_at(state.step, total_steps), model, grads);
            state.step += 1;
            sum += total;
            count += 1;
            bar.set_message(format!("loss {:.3}", sum / count as f64));
            bar.inc(1);
            if state.step.is_multiple_of(50) {
                append_curve(
                    &files.curves(),
                    &CurvePoint {
                        stage: 2,
                        epoch,
                        step: state.step,
                        kind: "train",
                        loss: sum / count as f64,
                        nll: Some(nll / count as f64),
                        selector_kl: lamp.then_some(kl / count as f64),
                        lane: weighs_lane.then_some(lane / count as f64),
                        elapsed_s: elapsed(state, start),
                        ..CurvePoint::default()
                    },
                )?;
            }
            if config.checkpoint_every_steps > 0
                && state
                    .step
                    .is_multiple_of(config.checkpoint_every_steps as u64)
            {
                state.step_in_epoch = step + 1;
                let st = TrainState {
                    elapsed_s: elapsed(state, start),
                    ..state.clone()
                };
                save_checkpoint(files, &model, &optim, &st)?;
            }
            if s.time_limit_minutes > 0.0
                && start.elapsed().as_secs_f64() > s.time_limit_minutes * 60.0
            {
                stopped = true;
                break;
            }
        }
        bar.finish_and_clear();
        let (val_loss, ade, fde) =
            validate_stage2(&model, val_scenes, val_refs, ends, aligned, s.batch_size)?;
        state.epoch += 1;
        state.step_in_epoch = 0;
        let point = CurvePoint {
            stage: 2,
            epoch: state.epoch,
            step: state.step,
            kind: "epoch",
            loss: sum / count.max(1) as f64,
            val_loss: Some(val_loss),
            min_ade6: Some(ade),
            min_fde6: Some(fde),
            nll: Some(nll / count.max(1) as f64),
            selector_kl: lamp.then_some(kl / count.max(1) as f64),
            lane: weighs_lane.then_some(lane / count.max(1) as f64),
            elapsed_s: elapsed(state, start),
            ..CurvePoint::default()
        };
        append_curve(&files.curves(), &point)?;
        println!(
            "stage 2 epoch {}: loss {:.3} val {:.3} minADE6 {:.2} m minFDE6 {:.2} m, {} steps, {:.0} s",
            state.epoch, point.loss, val_loss, ade, fde, state.step, point.elapsed_s
        );
        if fde.is_finite() && state.best.is_none_or(|(_, best)| fde < best) {
            checkpoint::save_file(model.valid(), &files.best())?;
            state.best = Some((state.epoch, fde));
        }
        let averages = config.average_epochs > 0
            && state.epoch > s.epochs.saturating_sub(config.average_epochs);
        if averages {
            add_to_average(files, &model, state)?;
        }
        let st = TrainState {
            elapsed_s: elapsed(state, start),
            ..state.clone()
        };
        save_checkpoint(files, &model, &optim, &st)?;
        if averages && state.averaged > 1 {
            // The state now names the new average; the one before it is not needed.
            let _ = std::fs::remove_file(files.average(state.averaged - 1));
        }
        if stopped {
            println!(
                "stage 2: time limit of {} min reached in epoch {}",
                s.time_limit_minutes, state.epoch
            );
            break;
        }
    }
    if state.averaged > 0 {
        let (mean, _) = checkpoint::load_file(
            &model.config,
            &files.average(state.averaged),
            &Device::flex(),
        )?;
        let (val_loss, ade, fde) =
            validate_stage2(&mean, val_scenes, val_refs, ends, aligned, s.batch_size)?;
        append_curve(
            &files.curves(),
            &CurvePoint {
                stage: 2,
                epoch: state.epoch,
                step: state.step,
                kind: "average",
                loss: val_loss,
                val_loss: Some(val_loss),
                min_ade6: Some(ade),
                min_fde6: Some(fde),
                elapsed_s: elapsed(state, start),
                ..CurvePoint::default()
            },
        )?;
        println!(
            "stage 2: the mean of the last {} epochs' parameters: val {val_loss:.3} minADE6 {ade:.2} m minFDE6 {fde:.2} m",
            state.averaged
        );
    }
    state.elapsed_s = elapsed(state, start);
    Ok(model)
}

/// Adds the model at the end of a stage-2 epoch to the parameter average: writes
/// `average-N.bpk` with N = `state.averaged + 1` and counts it in `state` (saved by the
/// caller; a run cut off before that resumes from the previous average).
fn add_to_average(
    files: &RunFiles,
    model: &LampModel,
    state: &mut TrainState,
) -> anyhow::Result<()> {
    let model = model.valid();
    let mean = if state.averaged == 0 {
        model
    } else {
        let (mean, _) = checkpoint::load_file(
            &model.config,
            &files.average(state.averaged),
            &Device::flex(),
        )?;
        checkpoint::running_mean(mean, &model, state.averaged)?
    };
    checkpoint::save_file(mean, &files.average(state.averaged + 1))?;
    state.averaged += 1;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_schedule_falls_from_lr_to_its_floor() {
        let mut s = StageConfig {
            epochs: 1,
            batch_size: 1,
            lr: 0.01,
            steps_per_epoch: 0,
            grad_clip: 0.0,
            time_limit_minutes: 0.0,
            lr_schedule: LrSchedule::Constant,
            weight_decay: DEFAULT_WEIGHT_DECAY,
        };
        assert_eq!(s.lr_at(50, 100), 0.01);
        s.lr_schedule = LrSchedule::Cosine;
        assert!((s.lr_at(0, 100) - 0.01).abs() < 1e-12);
        assert!((s.lr_at(50, 100) - 0.01 * 0.525).abs() < 1e-9);
        assert!((s.lr_at(100, 100) - 0.0005).abs() < 1e-9);
        let lrs: Vec<f64> = (0..=100).map(|t| s.lr_at(t, 100)).collect();
        assert!(lrs.windows(2).all(|w| w[1] <= w[0]));
    }

    #[test]
    fn mixed_real_data_is_filtered_by_scenario_id_and_repeat_is_checked() {
        let Some(nuscenes) = nuscenes_dir() else {
            return;
        };
        let dir = tempfile::tempdir().unwrap();
        let write = |text: &str| config_from_text(dir.path(), text);
        let base = "model = \"m.toml\"\ndata = \"d\"\nout = \"o\"\nseed = 1\n";
        let stages = "[stage1]\nepochs = 1\nbatch_size = 1\nlr = 0.1\n[stage2]\nepochs = 1\nbatch_size = 1\nlr = 0.1\n";
        let mix = format!(
            "[[mix]]\ndata = {:?}\ninclude = [\"scene-0061\", \"scene-0103_w000\"]\nrepeat = 3\n",
            nuscenes.display().to_string()
        );
        let config = write(&format!("{base}{mix}{stages}")).unwrap();
        assert_eq!(config.mix.len(), 1);
        assert_eq!(config.mix[0].repeat, 3);
        let ids: Vec<String> = config.mix[0]
            .dataset()
            .unwrap()
            .entries()
            .iter()
            .map(|e| e.scenario_id.clone())
            .collect();
        assert_eq!(ids.len(), 4, "{ids:?}");
        assert!(
            ids.iter()
                .all(|i| i.starts_with("scene-0061") || i == "scene-0103_w000")
        );
        let err = write(&format!(
            "{base}{}{stages}",
            mix.replace("repeat = 3", "repeat = 0")
        ))
        .unwrap_err();
        assert!(format!("{err:#}").contains("repeat >= 1"), "{err:#}");
        assert_eq!(config.stage2.weight_decay, DEFAULT_WEIGHT_DECAY);
        // The config with one more line at the end of its stage 1.
        let with_stage1 = |line: &str| {
            write(&format!(
                "{base}{mix}{}",
                stages.replace("lr = 0.1\n[stage2]", &format!("lr = 0.1\n{line}\n[stage2]"))
            ))
        };
        let decayed = with_stage1("weight_decay = 0.01").unwrap();
        assert_eq!(decayed.stage1.weight_decay, 0.01);
        assert_eq!(decayed.stage2.weight_decay, DEFAULT_WEIGHT_DECAY);
        let err = with_stage1("weight_decay = -1.0").unwrap_err();
        assert!(format!("{err:#}").contains("weight_decay >= 0"), "{err:#}");
        let none = write(&format!(
            "{base}{}{stages}",
            mix.replace("scene-0061", "nothing-")
                .replace("scene-0103_w000", "nothing-")
        ))
        .unwrap();
        assert!(none.mix[0].dataset().is_err());
    }

    #[test]
    fn mixed_real_data_is_seen_at_each_of_its_now_steps() {
        let Some(nuscenes) = nuscenes_dir() else {
            return;
        };
        let dir = tempfile::tempdir().unwrap();
        let write = |now_steps: &str| {
            let text = format!(
                "model = \"m.toml\"\ndata = \"d\"\nout = \"o\"\nseed = 1\n\
                 [[mix]]\ndata = {:?}\ninclude = [\"scene-0061_w000\"]\n{now_steps}\n\
                 [stage1]\nepochs = 1\nbatch_size = 1\nlr = 0.1\n\
                 [stage2]\nepochs = 1\nbatch_size = 1\nlr = 0.1\n",
                nuscenes.display().to_string()
            );
            config_from_text(dir.path(), &text)
        };
        // Without the key: the step the scenarios are evaluated at, alone.
        assert_eq!(write("").unwrap().mix[0].now_steps, vec![NOW_STEP]);
        for bad in ["now_steps = []", "now_steps = [8, 49]", "now_steps = [50]"] {
            let err = write(bad).unwrap_err();
            assert!(
                format!("{err:#}").contains("needs now_steps"),
                "{bad}: {err:#}"
            );
        }
        let mix = write("now_steps = [29, 49]").unwrap().mix.remove(0);
        let dataset = mix.dataset().unwrap();
        let scenes = load_scenes_at(&dataset, 0, &mix.now_steps, mix.targets);
        assert_eq!(scenes.len(), 2);
        let scenario = &dataset.iter().next().unwrap().unwrap().scenario;
        for (scene, now) in scenes.iter().zip([29usize, 49]) {
            assert_eq!(scene.scene.sequence, now as u64);
            let targets: Vec<usize> = scene.targets().collect();
            assert!(!targets.is_empty(), "now {now}");
            for i in targets {
                let agent = &scene.scene.agents[i];
                let track = scenario
                    .tracks
                    .iter()
                    .find(|t| track_id_to_u64(&t.track_id) == agent.track_id)
                    .unwrap();
                let at = |step: usize| {
                    let s = track.state_at(step).unwrap();
                    [s.position[0] as f32, s.position[1] as f32]
                };
                // The history ends at `now`; the future is the 60 steps after it.
                let (_, last) = agent.last_valid().unwrap();
                assert_eq!([last.x, last.y], at(now));
                let future = scene.futures[i].as_ref().unwrap();
                assert!(future.valid.iter().all(|&v| v));
                assert_eq!(future.points[0], at(now + 1));
                assert_eq!(future.points[FUTURE_STEPS - 1], at(now + FUTURE_STEPS));
            }
        }
        // A scenario too short for a step is skipped at it, not at the others.
        let mut short = scenario.clone();
        short.num_timestamps = NOW_STEP + FUTURE_STEPS;
        let map = scenes[0].map.clone();
        assert!(scene_sample(&short, NOW_STEP, 0, map.clone(), Targets::Scored).is_err());
        assert!(scene_sample(&short, 29, 0, map, Targets::Scored).is_ok());
        // Every fully tracked road user as a target: the scored ones and more.
        assert_eq!(mix.targets, Targets::Scored);
        let full = write("targets = \"full-tracks\"").unwrap().mix.remove(0);
        assert_eq!(full.targets, Targets::FullTracks);
        let more = load_scenes_at(&dataset, 0, &[NOW_STEP], full.targets);
        let fewer = load_scenes_at(&dataset, 0, &[NOW_STEP], Targets::Scored);
        let ids = |s: &SceneSample| -> Vec<u64> {
            s.targets().map(|i| s.scene.agents[i].track_id).collect()
        };
        let (more, fewer) = (ids(&more[0]), ids(&fewer[0]));
        assert!(
            more.len() > fewer.len(),
            "{} against {}",
            more.len(),
            fewer.len()
        );
        assert!(fewer.iter().all(|id| more.contains(id)));
        assert!(write("targets = \"everyone\"").is_err());
    }

    #[test]
    fn moving_targets_are_those_travelling_far_enough_and_bad_keys_are_refused() {
        let Some(nuscenes) = nuscenes_dir() else {
            return;
        };
        let dir = tempfile::tempdir().unwrap();
        let write = |keys: &str| {
            let text = format!(
                "model = \"m.toml\"\ndata = {:?}\nout = \"o\"\nseed = 1\n{keys}\n\
                 [stage1]\nepochs = 1\nbatch_size = 1\nlr = 0.1\n\
                 [stage2]\nepochs = 1\nbatch_size = 1\nlr = 0.1\n",
                nuscenes.display().to_string()
            );
            config_from_text(dir.path(), &text)
        };
        let plain = write("").unwrap();
        assert_eq!((plain.moving_travel_m, plain.moving_repeat), (0.0, 1));
        for bad in [
            "moving_repeat = 0",
            "moving_travel_m = -1.0",
            "moving_travel_m = nan",
        ] {
            let err = write(bad).unwrap_err();
            assert!(
                format!("{err:#}").contains("moving_repeat"),
                "{bad}: {err:#}"
            );
        }
        let config = write("moving_travel_m = 30.0\nmoving_repeat = 3").unwrap();
        assert_eq!((config.moving_travel_m, config.moving_repeat), (30.0, 3));

        let dataset = Dataset::open(&nuscenes).unwrap();
        let scenes = load_scenes_at(&dataset, 0, &[NOW_STEP], Targets::FullTracks);
        let refs: Vec<TargetRef> = scenes
            .iter()
            .enumerate()
            .flat_map(|(scene, s)| s.targets().map(move |agent| TargetRef { scene, agent }))
            .collect();
        // The straight line from now to the last future point, computed here directly.
        let travel = |r: &TargetRef| {
            let sample = &scenes[r.scene];
            let (_, now) = sample.scene.agents[r.agent].last_valid().unwrap();
            let future = sample.futures[r.agent].as_ref().unwrap();
            let last = (0..FUTURE_STEPS).rev().find(|&t| future.valid[t]).unwrap();
            let [x, y] = future.points[last];
            f64::from(x - now.x).hypot(f64::from(y - now.y))
        };
        let moving = moving_targets(&scenes, &refs, 30.0);
        assert!(
            !moving.is_empty() && moving.len() < refs.len(),
            "{} of {}",
            moving.len(),
            refs.len()
        );
        let expected: Vec<TargetRef> = refs.iter().copied().filter(|r| travel(r) >= 30.0).collect();
        assert_eq!(moving, expected);
        // At 0 m every target with an observed future counts; a ref out of range never does.
        assert_eq!(moving_targets(&scenes, &refs, 0.0).len(), refs.len());
        let stray = TargetRef {
            scene: scenes.len(),
            agent: 0,
        };
        assert!(moving_targets(&scenes, &[stray], 0.0).is_empty());
    }

    /// The nuScenes windows in the AV2 layout, or `None` (and a note) where they are not.
    fn nuscenes_dir() -> Option<PathBuf> {
        let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/nuscenes-mini");
        if dir.is_dir() {
            Some(dir)
        } else {
            eprintln!("skipping: no nuScenes windows at {}", dir.display());
            None
        }
    }

    /// `text` written as `train.toml` in `dir`, read back as a checked training config.
    fn config_from_text(dir: &Path, text: &str) -> anyhow::Result<TrainConfig> {
        let path = dir.join("train.toml");
        std::fs::write(&path, text).unwrap();
        TrainConfig::from_file(&path)
    }

    fn sample_dir() -> Option<PathBuf> {
        let dir =
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/av2/forecasting");
        if dir.is_dir() {
            Some(dir)
        } else {
            eprintln!(
                "skipping: the real Argoverse 2 sample is not at {}",
                dir.display()
            );
            None
        }
    }

    fn tiny_config(data: PathBuf, out: PathBuf, model: &str, epochs: usize) -> TrainConfig {
        let stage = |epochs, lr| StageConfig {
            epochs,
            batch_size: 8,
            lr,
            steps_per_epoch: 3,
            grad_clip: 1.0,
            time_limit_minutes: 0.0,
            lr_schedule: LrSchedule::Constant,
            weight_decay: DEFAULT_WEIGHT_DECAY,
        };
        TrainConfig {
            model: PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("..")
                .join(model),
            data,
            out,
            seed: 5,
            max_train_scenarios: 0,
            mix: Vec::new(),
            max_val_scenarios: 0,
            checkpoint_every_steps: 0,
            keep: KeepCheckpoint::Last,
            average_epochs: 0,
            init: None,
            moving_travel_m: 0.0,
            moving_repeat: 1,
            stage1: stage(epochs, 1e-3),
            stage2: stage(epochs, 1e-3),
        }
    }

    fn curve(out: &Path, stage: u64) -> Vec<f64> {
        std::fs::read_to_string(out.join("curves.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
            .filter(|v| v["stage"].as_u64() == Some(stage) && v["kind"] == "epoch")
            .map(|v| v["loss"].as_f64().unwrap())
            .collect()
    }

    /// `train` seeds and draws from the backend's one random generator (NSVQ noise,
    /// initialisation): training tests in parallel would interleave their draws.
    static ONE_TRAINING_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

    fn training_lock() -> std::sync::MutexGuard<'static, ()> {
        ONE_TRAINING_AT_A_TIME
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    #[test]
    fn config_files_parse() {
        for f in [
            "configs/train.toml",
            "configs/train-mtr.toml",
            "configs/train-scene.toml",
            "configs/train-mtr-scene.toml",
            "configs/train-ablation.toml",
        ] {
            let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..").join(f);
            let c = TrainConfig::from_file(&path).unwrap();
            let m = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("..")
                .join(&c.model);
            ModelConfig::from_file(&m).unwrap();
        }
    }

    /// A few steps on the real sample (under a second): the losses of both stages go down, and a resumed
    /// run carries on from the saved step count.
    #[test]
    fn losses_decrease_and_resume_restores_the_step() {
        let _one = training_lock();
        let Some(data) = sample_dir() else { return };
        let out = tempfile::tempdir().unwrap();
        let config = tiny_config(
            data.clone(),
            out.path().to_path_buf(),
            "configs/lamp-s.toml",
            4,
        );
        let state = train(&config, false).unwrap();
        assert_eq!(state.stage, 3);
        for stage in [1, 2] {
            let c = curve(out.path(), stage);
            assert_eq!(c.len(), 4, "{c:?}");
            assert!(c[3] < c[0], "stage {stage} loss did not decrease: {c:?}");
        }
        // Resume: one more stage-2 epoch from the finished state's checkpoint.
        let mut st: TrainState =
            serde_json::from_str(&std::fs::read_to_string(out.path().join("state.json")).unwrap())
                .unwrap();
        assert_eq!(st.stage, 3);
        st.stage = 2;
        save_state(
            &RunFiles {
                dir: out.path().to_path_buf(),
            },
            &st,
        )
        .unwrap();
        let steps_before = st.step;
        let mut more = config.clone();
        more.stage2.epochs = 5;
        let resumed = train(&more, true).unwrap();
        assert_eq!(resumed.epoch, 5);
        assert_eq!(resumed.step - steps_before, steps_before / 4);
    }

    /// `init`: a fine-tune skips stage 1 and starts stage 2 from the checkpoint's
    /// parameters (with a step too small to move them, it ends with them); a checkpoint of
    /// another config is refused, naming the file.
    #[test]
    fn init_fine_tunes_from_a_checkpoint_and_keeps_its_primitives() {
        let _one = training_lock();
        let Some(data) = sample_dir() else { return };
        let first = tempfile::tempdir().unwrap();
        let config = tiny_config(
            data.clone(),
            first.path().to_path_buf(),
            "configs/lamp-s.toml",
            4,
        );
        train(&config, false).unwrap();
        let trained = first.path().join("lamp-s.bpk");
        let out = tempfile::tempdir().unwrap();
        let mut tune = tiny_config(
            data.clone(),
            out.path().to_path_buf(),
            "configs/lamp-s.toml",
            2,
        );
        tune.init = Some(trained.clone());
        // A step too small to move anything: what comes out is what went in.
        tune.stage2.lr = 1e-12;
        let state = train(&tune, false).unwrap();
        assert_eq!((state.stage, state.epoch), (3, 2));
        assert!(curve(out.path(), 1).is_empty(), "stage 1 ran");
        assert_eq!(curve(out.path(), 2).len(), 2);
        /// Every float parameter of a model, flattened in the module's order.
        struct Weights(Vec<f32>);
        impl burn::module::ModuleVisitor for Weights {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                self.0
                    .extend(param.val().into_data().try_into_vec::<f32>().unwrap());
            }
        }
        let device = Device::flex();
        let weights = |path: &Path| {
            let (m, _) = checkpoint::load_file(&ModelConfig::lamp_s(), path, &device).unwrap();
            let mut w = Weights(Vec::new());
            m.visit(&mut w);
            w.0
        };
        let largest_gap = |a: &[f32], b: &[f32]| {
            a.iter()
                .zip(b)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0f32, f32::max)
        };
        let (before, after) = (weights(&trained), weights(&out.path().join("lamp-s.bpk")));
        assert_eq!(before.len(), after.len());
        let moved = largest_gap(&before, &after);
        assert!(moved < 1e-6, "a parameter moved by {moved}");
        // A fresh model is nowhere near (so the check above can fail).
        let mut fresh = Weights(Vec::new());
        LampModel::new(&ModelConfig::lamp_s(), &device).visit(&mut fresh);
        let apart = largest_gap(&before, &fresh.0);
        assert!(apart > 1e-2, "{apart}");
        // Another config's checkpoint is refused.
        let mtr_out = tempfile::tempdir().unwrap();
        let mut wrong = tiny_config(data, mtr_out.path().to_path_buf(), "configs/mtr-s.toml", 1);
        wrong.init = Some(trained);
        let err = format!("{:#}", train(&wrong, false).unwrap_err());
        assert!(
            err.contains("init = ") && err.contains("lamp-s.bpk"),
            "{err}"
        );
    }

    /// The MTR-style config: k-means intentions, stage 2 only; the loss goes down.
    #[test]
    fn mtr_trains_on_the_sample() {
        let _one = training_lock();
        let Some(data) = sample_dir() else { return };
        let out = tempfile::tempdir().unwrap();
        let mut config = tiny_config(data, out.path().to_path_buf(), "configs/mtr-s.toml", 4);
        config.keep = KeepCheckpoint::Best;
        let state = train(&config, false).unwrap();
        let c = curve(out.path(), 2);
        assert!(c[3] < c[0], "{c:?}");
        // keep = "best": the run ends with the epoch of lowest validation minFDE6.
        let fdes: Vec<f64> = std::fs::read_to_string(out.path().join("curves.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
            .filter(|v| v["stage"].as_u64() == Some(2) && v["kind"] == "epoch")
            .map(|v| v["min_fde6"].as_f64().unwrap())
            .collect();
        let lowest = fdes.iter().copied().fold(f64::INFINITY, f64::min);
        let (epoch, fde) = state.best.unwrap();
        // (curves.jsonl rounds the last digit)
        assert!((fde - lowest).abs() < 1e-9, "{fde} {fdes:?}");
        assert!((fdes[epoch - 1] - lowest).abs() < 1e-9, "{epoch} {fdes:?}");
        assert_eq!(
            std::fs::read(out.path().join("mtr-s.bpk")).unwrap(),
            std::fs::read(out.path().join("best.bpk")).unwrap()
        );
        let (m, _) = checkpoint::load_file(
            &ModelConfig::mtr_s(),
            &out.path().join("mtr-s.bpk"),
            &Device::flex(),
        )
        .unwrap();
        let anchors = m.anchors.unwrap().val();
        let spread =
            anchors.clone().max().into_scalar::<f32>() - anchors.min().into_scalar::<f32>();
        assert!(spread > 0.0);
    }

    /// keep = "average": the run ends with the mean of its last epochs' parameters, which
    /// is validated, and only the latest average stays on disk.
    #[test]
    fn keep_average_ends_with_the_mean_of_the_last_epochs() {
        let _one = training_lock();
        let Some(data) = sample_dir() else { return };
        let out = tempfile::tempdir().unwrap();
        let mut config = tiny_config(data, out.path().to_path_buf(), "configs/mtr-s.toml", 4);
        config.keep = KeepCheckpoint::Average;
        config.average_epochs = 2;
        let state = train(&config, false).unwrap();
        assert_eq!(state.averaged, 2);
        assert!(!out.path().join("average-1.bpk").exists());
        let kept = std::fs::read(out.path().join("mtr-s.bpk")).unwrap();
        assert_eq!(
            kept,
            std::fs::read(out.path().join("average-2.bpk")).unwrap()
        );
        let device = Device::flex();
        let weights = |file: &str| {
            let (m, _) =
                checkpoint::load_file(&ModelConfig::mtr_s(), &out.path().join(file), &device)
                    .unwrap();
            m.encoder[0].attn.query.weight.val().into_data()
        };
        // Not the last epoch's parameters (the mean of the last two).
        assert_ne!(weights("mtr-s.bpk"), weights("model.bpk"));
        let averages = std::fs::read_to_string(out.path().join("curves.jsonl"))
            .unwrap()
            .lines()
            .filter(|l| l.contains("\"kind\":\"average\""))
            .count();
        assert_eq!(averages, 1);
    }

    #[test]
    fn keep_average_needs_averaged_epochs_within_the_stage() {
        let dir = tempfile::tempdir().unwrap();
        let write = |extra: &str| {
            let path = dir.path().join("t.toml");
            let stages = "[stage1]\nepochs = 1\nbatch_size = 1\nlr = 0.1\n[stage2]\nepochs = 4\nbatch_size = 1\nlr = 0.1\n";
            std::fs::write(
                &path,
                format!("model = \"m\"\ndata = \"d\"\nout = \"o\"\nseed = 1\n{extra}\n{stages}"),
            )
            .unwrap();
            TrainConfig::from_file(&path)
        };
        assert!(write("keep = \"average\"").is_err());
        assert!(write("keep = \"average\"\naverage_epochs = 5").is_err());
        let ok = write("keep = \"average\"\naverage_epochs = 4").unwrap();
        assert_eq!(ok.keep, KeepCheckpoint::Average);
    }
}
