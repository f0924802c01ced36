//! Training data for the two stages: scenes with the ground-truth futures of their agents,
//! batched into [`BatchTensors`] and [`TrainingTargets`]; k-means endpoint intentions for
//! the MTR-style baseline; codebook health (codes in use, perplexity).
//!
//! A [`SceneSample`] holds one scene (history up to "now"), the world-frame future of each
//! of its agents where known, and its lane graph. [`collate`] featurises a list of
//! [`TargetRef`]s, puts every future in its target's agent frame, and (LAMP) computes the
//! lane-prior distances d_k of the intentions to the target's reachable lanes, those it
//! can reach in 6 s between braking at `reach_brake` and speed x 6 s + `reach_margin`
//! ([`crate::lane_graph`], [`min_travel`]). For the scene backbone it also builds the
//! tokens of each scene of the batch once, with its targets' contexts ([`crate::scene`]).

use std::borrow::Cow;
use std::sync::Arc;

use burn::prelude::*;
use lamp_map::LaneGraph;
use lamp_shared::Scene;
use lamp_shared::limits::FUTURE_STEPS;
use rand::Rng;

use crate::config::{Backbone, ModelConfig};
use crate::features::{
    BatchTensors, FeatureError, POSITION_SCALE, SharedIntentions, TargetFeatures, batch_tensors,
    featurise_target,
};
use crate::frame::AgentFrame;
use crate::lane_graph::{lane_aligned_intentions, reachable_lane_distances, reachable_lane_points};
use crate::loss::{LanePoints, TrainingTargets};
use crate::scene::{SceneFeatures, featurise_scene, scene_tensors};

/// Horizon of the reachable-lane search, seconds: budget = speed x horizon, plus the
/// model config's `reach_margin`.
pub const REACH_HORIZON_S: f64 = 6.0;

/// Acceleration (m/s^2) that the lane-adherence loss's reachable lanes allow for: they
/// reach as far as accelerating this hard from the current speed for
/// [`REACH_HORIZON_S`] takes the agent, plus the config's `reach_margin`.
pub const LANE_POINT_ACCELERATION: f64 = 2.0;

/// The budget (metres along the lanes) of the lane-adherence loss's reachable lanes for
/// an agent at `speed` (see [`LANE_POINT_ACCELERATION`]).
pub fn lane_point_budget(speed: f64, margin: f64) -> f64 {
    let t = REACH_HORIZON_S;
    speed * t + 0.5 * LANE_POINT_ACCELERATION * t * t + margin
}

/// How far along its lanes an agent at `speed` gets in [`REACH_HORIZON_S`] at the least,
/// braking at `brake` m/s^2 (0: no bound).
pub fn min_travel(speed: f64, brake: f64) -> f64 {
    if brake <= 0.0 {
        return 0.0;
    }
    let t = REACH_HORIZON_S;
    if speed > brake * t {
        speed * t - 0.5 * brake * t * t
    } else {
        speed * speed / (2.0 * brake)
    }
}

/// The future of one agent: 60 world-frame points and which are observed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AgentFuture {
    /// Positions, world frame, metres.
    pub points: [[f32; 2]; FUTURE_STEPS],
    /// Which steps are observed.
    pub valid: [bool; FUTURE_STEPS],
}

/// One training scene: the scene at "now", the future of each agent, and the lane graph.
#[derive(Debug, Clone)]
pub struct SceneSample {
    /// The scene (histories up to now).
    pub scene: Scene,
    /// The future of `scene.agents[i]`, where known.
    pub futures: Vec<Option<AgentFuture>>,
    /// The map of the scene.
    pub map: Arc<LaneGraph>,
}

/// One target of a [`SceneSample`] list: scene index and agent index in that scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct TargetRef {
    /// Index of the scene.
    pub scene: usize,
    /// Index of the agent in the scene.
    pub agent: usize,
}

/// Why a batch could not be built.
#[derive(Debug, thiserror::Error)]
pub enum CollateError {
    /// A target ref points outside the scene list or the scene.
    #[error("target ref {scene}/{agent} does not exist")]
    NoSuchTarget {
        /// Scene index.
        scene: usize,
        /// Agent index.
        agent: usize,
    },
    /// A target has no future.
    #[error("target {track_id} of scene {scene} has no future")]
    NoFuture {
        /// Scene index.
        scene: usize,
        /// Track id.
        track_id: u64,
    },
    /// A target could not be featurised.
    #[error("scene {scene}: {source}")]
    Feature {
        /// Scene index.
        scene: usize,
        /// Why.
        source: FeatureError,
    },
    /// The batch is empty.
    #[error("empty batch")]
    Empty,
}

impl SceneSample {
    /// The future of agent `agent` in that agent's frame at its last observed step.
    pub fn local_future(
        &self,
        agent: usize,
    ) -> Option<([[f32; 2]; FUTURE_STEPS], [bool; FUTURE_STEPS])> {
        let a = self.scene.agents.get(agent)?;
        let (_, last) = a.last_valid()?;
        let future = self.futures.get(agent)?.as_ref()?;
        let frame = AgentFrame::of_state(last);
        Some((future.points.map(|p| frame.to_local(p)), future.valid))
    }

    /// The targets of this scene: agents flagged `predict` whose future is observed at
    /// the last step.
    pub fn targets(&self) -> impl Iterator<Item = usize> + '_ {
        self.scene.agents.iter().enumerate().filter_map(|(i, a)| {
            let f = self.futures.get(i)?.as_ref()?;
            (a.predict && f.valid[FUTURE_STEPS - 1] && a.last_valid().is_some()).then_some(i)
        })
    }
}

/// The agent-frame futures (metres) of every agent of `scenes` whose whole future is
/// observed and whose history is observed now: the stage-1 training set.
pub fn complete_local_futures(scenes: &[SceneSample]) -> Vec<[[f32; 2]; FUTURE_STEPS]> {
    let mut out = Vec::new();
    for s in scenes {
        for i in 0..s.scene.agents.len() {
            if let Some((points, valid)) = s.local_future(i)
                && valid.iter().all(|&v| v)
            {
                out.push(points);
            }
        }
    }
    out
}

/// Futures `[N, 60, 2]` as a tensor.
pub fn futures_tensor(futures: &[[[f32; 2]; FUTURE_STEPS]], device: &Device) -> Tensor<3> {
    let data: Vec<f32> = futures.iter().flatten().flatten().copied().collect();
    Tensor::from_data(
        TensorData::new(data, [futures.len(), FUTURE_STEPS, 2]),
        device,
    )
}

/// A batch: the features (for reading modes back) and the tensors.
#[derive(Debug, Clone)]
pub struct Batch {
    /// The featurised targets.
    pub features: Vec<TargetFeatures>,
    /// The model inputs.
    pub inputs: BatchTensors,
    /// The ground truth.
    pub targets: TrainingTargets,
    /// Ground-truth futures of the targets, metres, agent frame.
    pub futures: Vec<([[f32; 2]; FUTURE_STEPS], [bool; FUTURE_STEPS])>,
}

/// Builds a batch of `refs`. `prior_points` (agent frame, metres; LAMP; see
/// [`crate::loss::intention_prior_points`]) gives the lane-prior distances; `None` leaves
/// them out (MTR). `intentions` (the model's, see [`SharedIntentions`]) gives each target
/// its lane-aligned intentions, as serving does where the config aligns them; `None`:
/// the shared paths.
pub fn collate(
    config: &ModelConfig,
    scenes: &[SceneSample],
    refs: &[TargetRef],
    prior_points: Option<&[[f32; 2]]>,
    intentions: Option<&SharedIntentions>,
    device: &Device,
) -> Result<Batch, CollateError> {
    if refs.is_empty() {
        return Err(CollateError::Empty);
    }
    let a_slots = config.n_agents_ctx;
    let mut features = Vec::with_capacity(refs.len());
    let mut futures = Vec::with_capacity(refs.len());
    let mut future: Vec<f32> = Vec::with_capacity(refs.len() * FUTURE_STEPS * 2);
    let mut future_valid = Vec::with_capacity(refs.len() * FUTURE_STEPS);
    let mut agent_futures = vec![0.0f32; refs.len() * a_slots * FUTURE_STEPS * 2];
    let mut agent_valid = vec![0.0f32; refs.len() * a_slots * FUTURE_STEPS];
    let mut distances: Vec<f32> = Vec::new();
    let mut lane_points = Vec::new();
    for (b, r) in refs.iter().enumerate() {
        let missing = CollateError::NoSuchTarget {
            scene: r.scene,
            agent: r.agent,
        };
        let sample = scenes.get(r.scene).ok_or(missing)?;
        let mut f = featurise_target(config, &sample.scene, r.agent, sample.map.as_ref()).map_err(
            |source| CollateError::Feature {
                scene: r.scene,
                source,
            },
        )?;
        let speed = sample.scene.agents[r.agent].speed() as f64;
        if let Some(shared) = intentions {
            let own = shared.for_speed(speed as f32);
            f.intentions = Some(if config.align_intentions {
                lane_aligned_intentions(
                    &sample.map,
                    &f.frame,
                    sample.scene.agents[r.agent].agent_type,
                    &own,
                )
            } else {
                own.unaligned()
            });
        }
        let (points, valid) = sample.local_future(r.agent).ok_or(CollateError::NoFuture {
            scene: r.scene,
            track_id: f.track_id,
        })?;
        future.extend(points.iter().flatten());
        future_valid.extend(valid.iter().map(|&v| v as u8 as f32));
        // Context agents: match each slot to a scene agent by its last observed position.
        for slot in 0..a_slots {
            if !f.agent_valid[slot] {
                continue;
            }
            let pos = [f.agent_pos[slot * 2], f.agent_pos[slot * 2 + 1]];
            let found = sample.scene.agents.iter().enumerate().find(|(_, a)| {
                a.last_valid().is_some_and(|(_, s)| {
                    let p = f.frame.to_local([s.x, s.y]);
                    (p[0] * POSITION_SCALE - pos[0]).abs() < 1e-4
                        && (p[1] * POSITION_SCALE - pos[1]).abs() < 1e-4
                })
            });
            let Some(fut) = found.and_then(|(j, _)| sample.futures.get(j)?.as_ref()) else {
                continue;
            };
            for t in 0..FUTURE_STEPS {
                if fut.valid[t] {
                    let p = f.frame.to_local(fut.points[t]);
                    let at = ((b * a_slots + slot) * FUTURE_STEPS + t) * 2;
                    agent_futures[at] = p[0];
                    agent_futures[at + 1] = p[1];
                    agent_valid[(b * a_slots + slot) * FUTURE_STEPS + t] = 1.0;
                }
            }
        }
        let budget = speed * REACH_HORIZON_S + config.reach_margin as f64;
        if config.lambda_lane > 0.0 {
            lane_points.push(reachable_lane_points(
                &sample.map,
                &f.frame,
                lane_point_budget(speed, config.reach_margin as f64),
            ));
        }
        if let Some(points) = prior_points {
            let points = match intentions {
                Some(shared) => {
                    shared.prior_points_for_speed(points, config.prior_points, speed as f32)
                }
                None => Cow::Borrowed(points),
            };
            distances.extend(reachable_lane_distances(
                &sample.map,
                &f.frame,
                &points,
                config.prior_points,
                budget,
                min_travel(speed, config.reach_brake as f64),
            ));
        }
        futures.push((points, valid));
        features.push(f);
    }
    let n = refs.len();
    let mut inputs = batch_tensors(config, &features, device);
    if config.backbone == Backbone::Scene {
        // Each scene of the batch once, with its targets in batch order.
        let mut scene_of: Vec<usize> = Vec::new();
        let mut targets_of: Vec<Vec<usize>> = Vec::new();
        let mut rows: Vec<(usize, usize)> = Vec::with_capacity(n);
        for r in refs {
            let part = match scene_of.iter().position(|&s| s == r.scene) {
                Some(p) => p,
                None => {
                    scene_of.push(r.scene);
                    targets_of.push(Vec::new());
                    scene_of.len() - 1
                }
            };
            rows.push((part, targets_of[part].len()));
            targets_of[part].push(r.agent);
        }
        let mut parts = Vec::with_capacity(scene_of.len());
        for (&scene, targets) in scene_of.iter().zip(&targets_of) {
            let sample = &scenes[scene];
            parts.push(
                featurise_scene(config, &sample.scene, targets, sample.map.as_ref())
                    .map_err(|source| CollateError::Feature { scene, source })?,
            );
        }
        let parts: Vec<&SceneFeatures> = parts.iter().collect();
        inputs.scene = Some(scene_tensors(config, &parts, &rows, device));
    }
    let lane_distances = prior_points.map(|points| {
        let k = points.len() / config.prior_points.max(1);
        Tensor::from_data(TensorData::new(distances, [n, k]), device)
    });
    let targets = TrainingTargets {
        future: Tensor::from_data(TensorData::new(future, [n, FUTURE_STEPS, 2]), device),
        future_valid: Tensor::from_data(TensorData::new(future_valid, [n, FUTURE_STEPS]), device),
        lane_distances,
        lane_points: (config.lambda_lane > 0.0).then(|| LanePoints::new(&lane_points, device)),
        agent_futures: Tensor::from_data(
            TensorData::new(agent_futures, [n, a_slots, FUTURE_STEPS, 2]),
            device,
        ),
        agent_futures_valid: Tensor::from_data(
            TensorData::new(agent_valid, [n, a_slots, FUTURE_STEPS]),
            device,
        ),
    };
    Ok(Batch {
        features,
        inputs,
        targets,
        futures,
    })
}

/// K-means (Lloyd, `iterations` rounds, k-means++ seeding from `rng`) of 2-D points;
/// returns `k` centres (fewer distinct points: repeats). Empty input gives no centres.
pub fn kmeans(
    points: &[[f32; 2]],
    k: usize,
    iterations: usize,
    rng: &mut impl Rng,
) -> Vec<[f32; 2]> {
    if points.is_empty() || k == 0 {
        return Vec::new();
    }
    let d2 = |a: [f32; 2], b: [f32; 2]| (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2);
    let mut centres = vec![points[rng.random_range(0..points.len())]];
    let mut nearest: Vec<f32> = points.iter().map(|&p| d2(p, centres[0])).collect();
    while centres.len() < k {
        let total: f32 = nearest.iter().sum();
        let next = if total <= 0.0 {
            points[rng.random_range(0..points.len())]
        } else {
            let mut pick = rng.random_range(0.0..total);
            let i = nearest
                .iter()
                .position(|&w| {
                    if pick < w {
                        true
                    } else {
                        pick -= w;
                        false
                    }
                })
                .unwrap_or(points.len() - 1);
            points[i]
        };
        for (n, &p) in nearest.iter_mut().zip(points) {
            *n = n.min(d2(p, next));
        }
        centres.push(next);
    }
    for _ in 0..iterations {
        let mut sums = vec![[0.0f64; 3]; k];
        for &p in points {
            let (c, _) = centres
                .iter()
                .enumerate()
                .map(|(i, &c)| (i, d2(p, c)))
                .fold((0, f32::INFINITY), |b, x| if x.1 < b.1 { x } else { b });
            sums[c][0] += p[0] as f64;
            sums[c][1] += p[1] as f64;
            sums[c][2] += 1.0;
        }
        for (c, s) in centres.iter_mut().zip(&sums) {
            if s[2] > 0.0 {
                *c = [(s[0] / s[2]) as f32, (s[1] / s[2]) as f32];
            }
        }
    }
    centres
}

/// Codebook health from code usage counts: (codes in use, perplexity exp(H(p))).
pub fn codebook_health(usage: &[u64]) -> (usize, f64) {
    let total: u64 = usage.iter().sum();
    let in_use = usage.iter().filter(|&&u| u > 0).count();
    if total == 0 {
        return (0, 0.0);
    }
    let entropy: f64 = usage
        .iter()
        .filter(|&&u| u > 0)
        .map(|&u| {
            let p = u as f64 / total as f64;
            -p * p.ln()
        })
        .sum();
    (in_use, entropy.exp())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn min_travel_brakes_to_a_stop_or_for_the_whole_horizon() {
        assert_eq!(min_travel(10.0, 0.0), 0.0);
        // 10 m/s at 4 m/s^2 stops after 12.5 m, within the 6 s.
        assert!((min_travel(10.0, 4.0) - 12.5).abs() < 1e-9);
        // 30 m/s at 4 m/s^2 still moves at 6 m/s after 6 s: 180 - 72 m.
        assert!((min_travel(30.0, 4.0) - 108.0).abs() < 1e-9);
        assert_eq!(min_travel(0.0, 4.0), 0.0);
    }

    #[test]
    fn kmeans_finds_two_clusters() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut points = Vec::new();
        for i in 0..50 {
            let e = (i % 5) as f32 * 0.1;
            points.push([e, 0.0]);
            points.push([40.0 + e, 10.0]);
        }
        let mut c = kmeans(&points, 2, 10, &mut rng);
        c.sort_by(|a, b| a[0].total_cmp(&b[0]));
        assert!(
            (c[0][0] - 0.2).abs() < 1e-3 && c[0][1].abs() < 1e-3,
            "{c:?}"
        );
        assert!(
            (c[1][0] - 40.2).abs() < 1e-3 && (c[1][1] - 10.0).abs() < 1e-3,
            "{c:?}"
        );
    }

    #[test]
    fn perplexity_counts_codes_evenly_used() {
        assert_eq!(codebook_health(&[0, 0, 0]), (0, 0.0));
        let (n, p) = codebook_health(&[5, 5, 5, 5, 0]);
        assert_eq!(n, 4);
        assert!((p - 4.0).abs() < 1e-9);
        let (n, p) = codebook_health(&[97, 1, 1, 1]);
        assert_eq!(n, 4);
        assert!(p > 1.0 && p < 1.5, "{p}");
    }

    #[test]
    fn collate_puts_futures_in_the_agent_frame() {
        let config = ModelConfig::lamp_s();
        let map = Arc::new(LaneGraph::default_map());
        // A target on the first lane of the default synthetic map, driving along it.
        let lane = map.lanes().first().expect("the default map has lanes");
        let c = &lane.centerline;
        let (p0, p1) = (c[0], c[1]);
        let heading = ((p1.y - p0.y).atan2(p1.x - p0.x)) as f32;
        let (hx, hy) = (heading.cos(), heading.sin());
        let history = (0..50)
            .map(|t| {
                let s = (t as f32 - 49.0) * 0.1 * 5.0;
                lamp_shared::AgentState {
                    x: p0.x as f32 + 20.0 * hx + s * hx,
                    y: p0.y as f32 + 20.0 * hy + s * hy,
                    heading,
                    vx: 5.0 * hx,
                    vy: 5.0 * hy,
                    valid: true,
                }
            })
            .collect::<Vec<_>>();
        let last = history[49];
        let scene = Scene {
            agents: vec![lamp_shared::Agent {
                track_id: 3,
                agent_type: lamp_shared::AgentType::Vehicle,
                predict: true,
                history,
            }],
            ..Scene::default()
        };
        let future = AgentFuture {
            points: std::array::from_fn(|t| {
                let s = (t as f32 + 1.0) * 0.5;
                [last.x + s * hx, last.y + s * hy]
            }),
            valid: [true; FUTURE_STEPS],
        };
        let sample = SceneSample {
            scene,
            futures: vec![Some(future)],
            map,
        };
        let scenes = vec![sample];
        assert_eq!(scenes[0].targets().collect::<Vec<_>>(), vec![0]);
        let device = Device::flex();
        let ends = [[30.0, 0.0], [0.0, 50.0]];
        let batch = collate(
            &config,
            &scenes,
            &[TargetRef { scene: 0, agent: 0 }],
            Some(&ends),
            None,
            &device,
        )
        .expect("collates");
        assert!(batch.inputs.intentions.is_none());
        let f = batch
            .targets
            .future
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert!(
            (f[118] - 30.0).abs() < 1e-3 && f[119].abs() < 1e-3,
            "{:?}",
            &f[118..]
        );
        let d = batch
            .targets
            .lane_distances
            .expect("lamp distances")
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert!(d[0] < d[1], "{d:?}");
        let av = batch.targets.agent_futures_valid.sum().into_scalar::<f32>();
        assert_eq!(av, 60.0, "the target's own future in slot 0");
        // With the model's intention paths, each target gets its own intentions.
        let straight: Vec<[f32; 2]> = (1..=FUTURE_STEPS).map(|t| [t as f32 * 0.5, 0.0]).collect();
        let own = collate(
            &config,
            &scenes,
            &[TargetRef { scene: 0, agent: 0 }],
            Some(&ends[..1]),
            Some(&SharedIntentions::new(straight)),
            &device,
        )
        .expect("collates")
        .inputs
        .intentions
        .expect("aligned intentions");
        assert_eq!(own.paths.dims(), [1, 1, FUTURE_STEPS, 2]);
        assert!(collate(&config, &scenes, &[], None, None, &device).is_err());
        assert!(
            collate(
                &config,
                &scenes,
                &[TargetRef { scene: 1, agent: 0 }],
                None,
                None,
                &device
            )
            .is_err()
        );
    }
}
