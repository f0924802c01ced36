//! The loss terms of DESIGN.md section 6 and the lane prior, for stage 1 (primitive
//! autoencoder) and stage 2 (backbone, selector and decoder, primitives frozen).
//!
//! Ground truth enters in metres in the target's agent frame (as [`crate::frame::AgentFrame::to_local`]
//! gives it) and is scaled like the features inside.

use burn::prelude::*;
use burn::tensor::activation::{log_softmax, softmax};

use lamp_shared::limits::FUTURE_STEPS;

use crate::config::PositiveMode;
use crate::features::{BatchTensors, POSITION_SCALE};
use crate::frame::AgentFrame;
use crate::model::{LampModel, LayerPrediction};
use crate::primitives::PrimitiveAutoencoder;

/// The lane prior P_lane = softmax(-alpha d_k) over the K intentions, `d [B, K]` in metres.
pub fn lane_prior(distances: Tensor<2>, alpha: f32) -> Tensor<2> {
    softmax(distances.mul_scalar(-alpha), 1)
}

/// KL(P_lane || P_pred) averaged over the batch, `prior [B, K]` probabilities and
/// `logits [B, K]` of the selector.
pub fn selector_kl(prior: Tensor<2>, logits: Tensor<2>) -> Tensor<1> {
    let b = prior.dims()[0];
    let log_prior = prior.clone().clamp_min(1e-12).log();
    (prior * (log_prior - log_softmax(logits, 1)))
        .sum()
        .div_scalar(b as f32)
}

/// Where a padded lane point lies, metres from the agent: never the nearest.
const PADDING_DISTANCE_M: f32 = 1000.0;

/// Every `LANE_STEP_STRIDE`-th step of a mode (ending at the last) is judged by
/// [`lane_adherence`].
const LANE_STEP_STRIDE: usize = 3;

/// The points of each target's reachable lanes, for [`lane_adherence`].
#[derive(Debug, Clone)]
pub struct LanePoints {
    /// Centerline points `[B, R, 2]`, metres, agent frame (padding far away).
    pub points: Tensor<3>,
    /// Radius of each point `[B, R]`, metres: within it a position is on that lane.
    pub radius: Tensor<2>,
    /// Whether the target has any reachable lane `[B]` (1 or 0).
    pub present: Tensor<1>,
}

impl LanePoints {
    /// Stacks per-target points `[x, y, radius]` (agent frame, metres; see
    /// [`crate::lane_graph::reachable_lane_points`]), padded to the longest.
    pub fn new(per_target: &[Vec<[f32; 3]>], device: &Device) -> LanePoints {
        let b = per_target.len();
        let r = per_target.iter().map(Vec::len).max().unwrap_or(0).max(1);
        let mut points = Vec::with_capacity(b * r * 2);
        let mut radius = Vec::with_capacity(b * r);
        let mut present = Vec::with_capacity(b);
        for target in per_target {
            for i in 0..r {
                let [x, y, rad] =
                    target
                        .get(i)
                        .copied()
                        .unwrap_or([PADDING_DISTANCE_M, PADDING_DISTANCE_M, 0.0]);
                points.extend_from_slice(&[x, y]);
                radius.push(rad);
            }
            present.push(if target.is_empty() { 0.0 } else { 1.0 });
        }
        LanePoints {
            points: Tensor::from_data(TensorData::new(points, [b, r, 2]), device),
            radius: Tensor::from_data(TensorData::new(radius, [b, r]), device),
            present: Tensor::from_data(TensorData::new(present, [b]), device),
        }
    }
}

/// The lane-adherence loss `[1]`: the mean distance (metres) by which the points of the
/// modes `mu [B, L, 60, 2]` (scaled agent frame; every third step) lie outside the
/// target's reachable lanes (outside the radius of every lane point), over the modes
/// that `weight [B, L]` (1 or 0) keeps and the targets that have reachable lanes.
pub fn lane_adherence(mu: Tensor<4>, lanes: &LanePoints, weight: Tensor<2>) -> Tensor<1> {
    let [b, l, t, _] = mu.dims();
    let steps: Vec<i64> = (0..t)
        .filter(|s| (t - 1 - s) % LANE_STEP_STRIDE == 0)
        .map(|s| s as i64)
        .collect();
    let n = steps.len();
    let device = mu.device();
    let idx = Tensor::<1, Int>::from_data(TensorData::new(steps, [n]), &device);
    let p = mu
        .select(2, idx)
        .reshape([b, l * n, 2])
        .div_scalar(POSITION_SCALE);
    let q = lanes.points.clone();
    let p2 = p.clone().powf_scalar(2.0).sum_dim(2); // [B, LN, 1]
    let q2 = q.clone().powf_scalar(2.0).sum_dim(2).swap_dims(1, 2); // [B, 1, R]
    let cross = p.matmul(q.swap_dims(1, 2)); // [B, LN, R]
    let d = (p2 + q2 - cross.mul_scalar(2.0)).clamp_min(1e-6).sqrt();
    let excess = d - lanes.radius.clone().unsqueeze_dim::<3>(1);
    let outside = excess.min_dim(2).clamp_min(0.0).reshape([b, l, n]);
    let per_mode = outside.mean_dim(2).reshape([b, l]);
    let kept = weight * lanes.present.clone().unsqueeze_dim::<2>(1);
    (per_mode * kept.clone()).sum() / kept.sum().clamp_min(1.0)
}

/// The distances d_k `[K]` (metres) from the endpoint of each primitive (agent frame,
/// metres) to the reachable-lane set, given `distance_to` of a world-frame point.
pub fn endpoint_distances(
    frame: &AgentFrame,
    primitive_endpoints: &[[f32; 2]],
    distance_to: impl Fn([f32; 2]) -> f32,
) -> Vec<f32> {
    primitive_endpoints
        .iter()
        .map(|p| distance_to(frame.to_world(*p)))
        .collect()
}

/// The points of every intention that the lane prior judges (`prior_points` of the model
/// config per intention, evenly spaced in time, the last at the endpoint), `[K x n]`
/// intention by intention, metres, agent frame.
pub fn intention_prior_points(model: &LampModel) -> Vec<[f32; 2]> {
    intention_points(model, model.config.prior_points)
}

/// Every point of the model's K intention paths (agent frame, metres, path by path): the
/// paths that lane alignment starts from.
pub fn intention_path_points(model: &LampModel) -> Vec<[f32; 2]> {
    intention_points(model, FUTURE_STEPS)
}

/// `n` points (1 to 60) of each intention path, evenly spaced in time, the last at the
/// endpoint.
fn intention_points(model: &LampModel, n: usize) -> Vec<[f32; 2]> {
    let n = n.clamp(1, FUTURE_STEPS);
    let (_, paths) = model.intention_queries();
    let [k, t, _] = paths.dims();
    let Ok(values) = paths.into_data().try_to_vec::<f32>() else {
        return Vec::new();
    };
    (0..k)
        .flat_map(|i| {
            let values = &values;
            (1..=n).map(move |j| {
                let step = t * j / n - 1;
                let at = (i * t + step) * 2;
                [values[at] / POSITION_SCALE, values[at + 1] / POSITION_SCALE]
            })
        })
        .collect()
}

/// A stage-2 training batch: features and the ground truth of every target.
#[derive(Debug, Clone)]
pub struct TrainingTargets {
    /// Ground-truth future of each target `[B, 60, 2]`, metres, agent frame.
    pub future: Tensor<3>,
    /// Which future steps are observed `[B, 60]` (1 or 0).
    pub future_valid: Tensor<2>,
    /// Lane-prior distances d_k of each intention (its prior points) to the target's
    /// reachable lanes `[B, K]`, metres (LAMP only; ignored for MTR).
    pub lane_distances: Option<Tensor<2>>,
    /// The target's reachable-lane points for the lane-adherence loss (when the config
    /// weights it).
    pub lane_points: Option<LanePoints>,
    /// Ground-truth futures of every context agent `[B, A, 60, 2]`, metres, target frame.
    pub agent_futures: Tensor<4>,
    /// Which of those steps are observed `[B, A, 60]` (1 or 0).
    pub agent_futures_valid: Tensor<3>,
}

/// The terms of the stage-2 loss (each `[1]`).
#[derive(Debug, Clone)]
pub struct Stage2Loss {
    /// Everything, weighted: what to call `backward` on.
    pub total: Tensor<1>,
    /// GMM negative log-likelihood of the best-matching mode, summed over decoder layers.
    pub nll: Tensor<1>,
    /// Cross-entropy of the mode scores against the best-matching mode, summed over layers.
    pub score_ce: Tensor<1>,
    /// KL(P_lane || P_pred) of the selector (zero for MTR).
    pub selector_kl: Tensor<1>,
    /// Dense future prediction loss L_DMP.
    pub dmp: Tensor<1>,
    /// Lane-adherence loss of the modes, summed over decoder layers (zero without lane
    /// points).
    pub lane: Tensor<1>,
}

/// Bivariate Gaussian NLL per step `[B, 60]` of the modes picked by `best [B]`.
fn gmm_nll_of(layer: &LayerPrediction, best: Tensor<1, Int>, gt: Tensor<3>) -> Tensor<2> {
    let [b, _, t, _] = layer.mu.dims();
    let pick4 = |x: Tensor<4>| {
        let idx = best.clone().reshape([b, 1, 1, 1]).expand([b, 1, t, 2]);
        x.gather(1, idx).reshape([b, t, 2])
    };
    let mu = pick4(layer.mu.clone());
    let log_sigma = pick4(layer.log_sigma.clone());
    let rho = layer
        .rho
        .clone()
        .gather(1, best.reshape([b, 1, 1]).expand([b, 1, t]))
        .reshape([b, t]);
    let diff = gt - mu;
    let dx = diff.clone().narrow(2, 0, 1).reshape([b, t]);
    let dy = diff.narrow(2, 1, 1).reshape([b, t]);
    let lsx = log_sigma.clone().narrow(2, 0, 1).reshape([b, t]);
    let lsy = log_sigma.narrow(2, 1, 1).reshape([b, t]);
    let sx = lsx.clone().exp();
    let sy = lsy.clone().exp();
    let one_minus = rho
        .clone()
        .powi_scalar(2)
        .neg()
        .add_scalar(1.0)
        .clamp_min(1e-6);
    let zx = dx / sx;
    let zy = dy / sy;
    let quad =
        zx.clone().powi_scalar(2) + zy.clone().powi_scalar(2) - (rho * zx * zy).mul_scalar(2.0);
    lsx + lsy + one_minus.clone().log().mul_scalar(0.5) + quad / one_minus.mul_scalar(2.0)
}

/// The positive mode of each target `[B]` under [`PositiveMode::Predicted`]: the mode of
/// `layer` whose path is nearest the ground truth `gt [B, 60, 2]` (scaled), mean distance
/// over the observed steps `valid [B, 60]` (`valid_count [B, 1]` of them).
fn nearest_predicted(
    layer: &LayerPrediction,
    gt: Tensor<3>,
    valid: Tensor<2>,
    valid_count: Tensor<2>,
) -> Tensor<1, Int> {
    let [b, l, t, _] = layer.mu.dims();
    let dist = (layer.mu.clone().detach() - gt.reshape([b, 1, t, 2]))
        .powi_scalar(2)
        .sum_dim(3)
        .add_scalar(1e-9)
        .sqrt()
        .reshape([b, l, t]);
    let ade = (dist * valid.reshape([b, 1, t])).sum_dim(2).reshape([b, l]) / valid_count;
    ade.argmin(1).reshape([b])
}

/// The positive mode of each target `[B]` under [`PositiveMode::Intention`]: the
/// decoded intention whose path (`intention_paths [B, L, 60, 2]`, as
/// [`crate::model::ModelOutput::intention_paths`]), at the ground truth's last observed step, is nearest
/// the ground truth there (`gt [B, 60, 2]`, the same units, `valid [B, 60]`; the first
/// step when nothing is observed, which the loss masks anyway).
pub fn intention_positive(
    intention_paths: Tensor<4>,
    gt: Tensor<3>,
    valid: Tensor<2>,
) -> Tensor<1, Int> {
    let [b, l, t, _] = intention_paths.dims();
    let device = gt.device();
    let steps: Vec<f32> = (1..=t).map(|s| s as f32).collect();
    let steps = Tensor::<2>::from_data(TensorData::new(steps, [1, t]), &device);
    // The last observed step: the largest step number among the observed ones.
    let last = (valid * steps).argmax(1); // [B, 1]
    let gt_end = gt.gather(1, last.clone().reshape([b, 1, 1]).expand([b, 1, 2])); // [B, 1, 2]
    let ends = intention_paths
        .detach()
        .gather(2, last.reshape([b, 1, 1, 1]).expand([b, l, 1, 2]))
        .reshape([b, l, 2]);
    (ends - gt_end)
        .powi_scalar(2)
        .sum_dim(2)
        .reshape([b, l])
        .argmin(1)
        .reshape([b])
}

/// The stage-2 loss: for each decoder layer the GMM NLL of the positive mode
/// ([`PositiveMode`]: the mode nearest the ground truth, or the mode of the intention
/// nearest it) and the score cross-entropy towards it; the
/// selector KL to the lane prior (weight `lambda_is`, LAMP only); the dense future loss
/// (weight `lambda_dmp`). Call on the autodiff device.
pub fn stage2_loss(
    model: &LampModel,
    batch: &BatchTensors,
    targets: &TrainingTargets,
) -> Stage2Loss {
    let config = &model.config;
    let out = model.forward(batch);
    let device = targets.future.device();
    let gt = targets.future.clone().mul_scalar(POSITION_SCALE);
    let b = gt.dims()[0];
    let valid = targets.future_valid.clone();
    let valid_count = valid.clone().sum_dim(1).clamp_min(1.0); // [B, 1]
    let mut nll = Tensor::<1>::zeros([1], &device);
    let mut score_ce = Tensor::<1>::zeros([1], &device);
    let mut lane = Tensor::<1>::zeros([1], &device);
    let intention_best = match config.positive_mode {
        PositiveMode::Intention => Some(intention_positive(
            out.intention_paths.clone(),
            gt.clone(),
            valid.clone(),
        )),
        PositiveMode::Predicted => None,
    };
    for layer in &out.layers {
        let best = match &intention_best {
            Some(best) => best.clone(),
            None => nearest_predicted(layer, gt.clone(), valid.clone(), valid_count.clone()),
        };
        let step_nll = gmm_nll_of(layer, best.clone(), gt.clone());
        nll = nll + ((step_nll * valid.clone()).sum_dim(1) / valid_count.clone()).mean();
        let log_p = log_softmax(layer.scores.clone(), 1);
        let picked = log_p.gather(1, best.clone().reshape([b, 1]));
        score_ce = score_ce - picked.mean();
        if let Some(points) = &targets.lane_points {
            // Every mode but the positive one, which the NLL already draws to the truth.
            let l = layer.scores.dims()[1];
            let others = best.clone().one_hot::<2>(l).float().neg().add_scalar(1.0);
            lane = lane + lane_adherence(layer.mu.clone(), points, others);
        }
    }
    let selector = match (&out.selector_logits, &targets.lane_distances) {
        (Some(logits), Some(d)) => selector_kl(lane_prior(d.clone(), config.alpha), logits.clone()),
        _ => Tensor::zeros([1], &device),
    };
    let agent_gt = targets.agent_futures.clone().mul_scalar(POSITION_SCALE);
    let agent_valid = targets.agent_futures_valid.clone();
    let dmp_err = (out.dense_future - agent_gt)
        .abs()
        .sum_dim(3)
        .squeeze_dim::<3>(3);
    let dmp = (dmp_err * agent_valid.clone()).sum() / agent_valid.sum().clamp_min(1.0);
    let total = nll.clone()
        + score_ce.clone()
        + selector.clone().mul_scalar(config.lambda_is)
        + dmp.clone().mul_scalar(config.lambda_dmp)
        + lane.clone().mul_scalar(config.lambda_lane);
    Stage2Loss {
        total,
        nll,
        score_ce,
        selector_kl: selector,
        dmp,
        lane,
    }
}

/// The terms of the stage-1 loss (each `[1]`).
#[derive(Debug, Clone)]
pub struct Stage1Loss {
    /// Reconstruction plus the quantizer's own loss.
    pub total: Tensor<1>,
    /// Mean squared reconstruction error (scaled units).
    pub reconstruction: Tensor<1>,
    /// Which code each trajectory used `[N]` (for dead-code replacement).
    pub indices: Tensor<1, Int>,
}

/// The stage-1 loss of the primitive autoencoder over ground-truth futures `[N, 60, 2]`
/// (metres, agent frame), quantized as in training. Call on the autodiff device.
pub fn stage1_loss(autoencoder: &PrimitiveAutoencoder, futures: Tensor<3>) -> Stage1Loss {
    let x = futures.mul_scalar(POSITION_SCALE);
    let out = autoencoder.forward(x.clone(), true);
    let reconstruction = (out.reconstruction - x).powi_scalar(2).mean();
    Stage1Loss {
        total: reconstruction.clone() + out.quantized.loss,
        reconstruction,
        indices: out.quantized.indices,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;
    use crate::features::tests::straight_road_scene;
    use crate::features::{batch_tensors, featurise_target};
    use lamp_shared::limits::FUTURE_STEPS;

    #[test]
    fn lane_adherence_is_the_distance_outside_the_nearest_lane_point() {
        let device = Device::flex();
        // One target, lane points along x every metre with radius 2; a second target
        // without lanes.
        let along: Vec<[f32; 3]> = (0..120).map(|i| [i as f32, 0.0, 2.0]).collect();
        let lanes = LanePoints::new(&[along, Vec::new()], &device);
        let mode = |y: f32| -> Vec<f32> {
            (0..60)
                .flat_map(|t| [t as f32 * POSITION_SCALE, y * POSITION_SCALE])
                .collect()
        };
        let mu = |y0: f32, y1: f32| {
            let mut v = mode(y0);
            v.extend(mode(y1));
            v.extend(mode(50.0));
            v.extend(mode(50.0));
            Tensor::<4>::from_data(TensorData::new(v, [2, 2, 60, 2]), &device)
        };
        // On the lane: nothing; the target without lanes never counts.
        let all = Tensor::<2>::ones([2, 2], &device);
        let on = lane_adherence(mu(0.0, 1.5), &lanes, all.clone()).into_scalar::<f32>();
        assert!(on.abs() < 1e-4, "{on}");
        // One mode 5 m to the side: 3 m outside the radius, half of the modes.
        let off = lane_adherence(mu(0.0, 5.0), &lanes, all).into_scalar::<f32>();
        assert!((off - 1.5).abs() < 1e-3, "{off}");
        // Weighted out, the mode off the lane does not count.
        let first = Tensor::<2>::from_data(
            TensorData::new(vec![1.0f32, 0.0, 1.0, 1.0], [2, 2]),
            &device,
        );
        let kept = lane_adherence(mu(0.0, 5.0), &lanes, first).into_scalar::<f32>();
        assert!(kept.abs() < 1e-4, "{kept}");
    }

    #[test]
    fn the_intention_positive_is_the_intention_nearest_the_last_observed_point() {
        let device = Default::default();
        let t = FUTURE_STEPS;
        let ends = [[10.0f32, 0.0], [0.0, 10.0], [-10.0, 0.0]];
        // Straight lines from the origin to each intention's endpoint, for 2 targets.
        let mut paths = Vec::new();
        for _ in 0..2 {
            for end in ends {
                for s in 1..=t {
                    let f = s as f32 / t as f32;
                    paths.extend([end[0] * f, end[1] * f]);
                }
            }
        }
        let paths = Tensor::<4>::from_data(TensorData::new(paths, [2, 3, t, 2]), &device);
        // Target 0 heads for intention 1 and is observed for 30 steps; the unobserved
        // rest lies on intention 0 and must not count. Target 1 heads for intention 2.
        let mut gt = Vec::new();
        let mut valid = Vec::new();
        for s in 1..=t {
            let f = s as f32 / t as f32;
            if s <= 30 {
                gt.extend([0.5 * f, 9.0 * f]);
            } else {
                gt.extend([10.0, 0.0]);
            }
            valid.push(if s <= 30 { 1.0f32 } else { 0.0 });
        }
        for s in 1..=t {
            let f = s as f32 / t as f32;
            gt.extend([-9.0 * f, 1.0 * f]);
            valid.push(1.0);
        }
        let gt = Tensor::<3>::from_data(TensorData::new(gt, [2, t, 2]), &device);
        let valid = Tensor::<2>::from_data(TensorData::new(valid, [2, t]), &device);
        let best = intention_positive(paths, gt, valid)
            .into_data()
            .convert::<i64>()
            .try_to_vec::<i64>()
            .unwrap();
        assert_eq!(best, vec![1, 2]);
    }

    #[test]
    fn lane_prior_puts_more_mass_near_reachable_lanes() {
        // Reachable lane: the x axis of the world. Primitive endpoints in an agent frame
        // turned by 90 degrees: ahead (on the lane), left and right (off it).
        let frame = AgentFrame::new(5.0, 0.0, 0.0);
        let endpoints = [[30.0, 0.0], [20.0, 8.0], [10.0, -15.0], [25.0, 1.0]];
        let d = endpoint_distances(&frame, &endpoints, |p| p[1].abs());
        assert_eq!(d, vec![0.0, 8.0, 15.0, 1.0]);
        let device = Device::flex();
        let prior = lane_prior(Tensor::from_data(TensorData::new(d, [1, 4]), &device), 1.0)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert!(
            prior[0] > prior[3] && prior[3] > prior[1] && prior[1] > prior[2],
            "{prior:?}"
        );
        assert!((prior.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    }

    #[test]
    fn selector_kl_is_zero_at_the_prior_and_positive_elsewhere() {
        let device = Device::flex();
        let d = Tensor::<2>::from_data(
            TensorData::new(vec![0.0f32, 1.0, 4.0, 2.0], [1, 4]),
            &device,
        );
        let prior = lane_prior(d.clone(), 1.0);
        let at_prior = selector_kl(prior.clone(), d.clone().neg()).into_scalar::<f32>();
        assert!(at_prior.abs() < 1e-5, "{at_prior}");
        let elsewhere = selector_kl(prior, d).into_scalar::<f32>();
        assert!(elsewhere > 0.1, "{elsewhere}");
    }

    /// Whether a parameter got a gradient with some nonzero entry.
    fn has_gradient(grad: Option<Tensor<2>>) -> bool {
        grad.is_some_and(|g| g.abs().sum().into_scalar::<f32>() > 0.0)
    }

    #[test]
    fn stage_losses_are_finite_and_give_gradients() {
        let device = Device::flex().autodiff();
        let config = ModelConfig::lamp_s();
        let model = LampModel::new(&config, &device);
        let (scene, map) = straight_road_scene(3);
        let feats: Vec<_> = (0..2)
            .map(|i| featurise_target(&config, &scene, i, &map).unwrap())
            .collect();
        let batch = batch_tensors(&config, &feats, &device);
        let future: Vec<f32> = (0..2)
            .flat_map(|_| (1..=60).flat_map(|t| [t as f32 * 0.8, 0.0]))
            .collect();
        let a = config.n_agents_ctx;
        let targets = TrainingTargets {
            future: Tensor::from_data(TensorData::new(future.clone(), [2, 60, 2]), &device),
            future_valid: Tensor::ones([2, 60], &device),
            lane_distances: Some(Tensor::random(
                [2, config.k],
                burn::tensor::Distribution::Uniform(0.0, 10.0),
                &device,
            )),
            lane_points: None,
            agent_futures: Tensor::zeros([2, a, 60, 2], &device),
            agent_futures_valid: Tensor::ones([2, a, 60], &device),
        };
        let loss = stage2_loss(&model, &batch, &targets);
        let total = loss.total.clone().into_scalar::<f32>();
        assert!(total.is_finite(), "{total}");
        assert!(loss.selector_kl.clone().into_scalar::<f32>() > 0.0);
        // The same batch with MTR's assignment: finite, and gradients reach the head.
        let mut by_intention = model.clone();
        by_intention.config.positive_mode = PositiveMode::Intention;
        let other = stage2_loss(&by_intention, &batch, &targets);
        let other_total = other.total.clone().into_scalar::<f32>();
        assert!(other_total.is_finite(), "{other_total}");
        let other_grads = other.total.backward();
        assert!(has_gradient(
            by_intention.heads[0].weight.val().grad(&other_grads)
        ));
        let grads = loss.total.backward();
        let g = model.encoder[0]
            .attn
            .query
            .weight
            .val()
            .grad(&grads)
            .expect("encoder gradient");
        assert!(g.abs().sum().into_scalar::<f32>() > 0.0);
        let s1 = stage1_loss(
            &model.primitives,
            Tensor::from_data(TensorData::new(future, [2, 60, 2]), &device),
        );
        assert!(s1.total.into_scalar::<f32>().is_finite());
        assert_eq!(s1.indices.dims(), [2]);
        // With lane points far to the side and a weight: a positive lane term whose
        // gradient reaches the decoder heads.
        let mut with_lane = model.clone();
        with_lane.config.lambda_lane = 2.0;
        let side: Vec<[f32; 3]> = (0..40).map(|i| [i as f32 * 2.0, 30.0, 2.5]).collect();
        let lane_targets = TrainingTargets {
            lane_points: Some(LanePoints::new(&[side.clone(), side], &device)),
            ..targets
        };
        let lane = stage2_loss(&with_lane, &batch, &lane_targets);
        let lane_term = lane.lane.clone().into_scalar::<f32>();
        assert!(lane_term > 1.0 && lane_term.is_finite(), "{lane_term}");
        let lane_grads = lane.total.backward();
        assert!(has_gradient(
            with_lane.heads[1].weight.val().grad(&lane_grads)
        ));
    }

    #[test]
    fn stage1_training_with_adamw_lowers_the_reconstruction_error() {
        use burn::optim::{AdamWConfig, GradientsParams};
        let device = Device::flex().autodiff();
        device.seed(3);
        let config = ModelConfig::lamp_s();
        let mut ae = PrimitiveAutoencoder::new(&config, &device);
        // Futures: arcs of different speeds and curvatures, agent frame, metres.
        let futures: Vec<f32> = (0..64)
            .flat_map(|i| {
                let speed = 2.0 + (i % 8) as f32 * 2.0;
                let curvature = ((i / 8) as f32 - 3.5) * 0.01;
                (1..=FUTURE_STEPS).flat_map(move |t| {
                    let s = speed * t as f32 * 0.1;
                    let h = curvature * s;
                    if curvature.abs() < 1e-6 {
                        [s, 0.0]
                    } else {
                        [h.sin() / curvature, (1.0 - h.cos()) / curvature]
                    }
                })
            })
            .collect();
        let batch =
            Tensor::<3>::from_data(TensorData::new(futures, [64, FUTURE_STEPS, 2]), &device);
        let mut optim = AdamWConfig::new().init();
        let first = stage1_loss(&ae, batch.clone())
            .reconstruction
            .into_scalar::<f32>();
        for _ in 0..150 {
            let loss = stage1_loss(&ae, batch.clone());
            let grads = GradientsParams::from_grads(loss.total.backward(), &ae);
            ae = optim.step(3e-3, ae, grads);
        }
        let last = stage1_loss(&ae, batch).reconstruction.into_scalar::<f32>();
        assert!(last < 0.5 * first, "reconstruction {first} -> {last}");
    }
}
