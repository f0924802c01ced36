//! The scene backbone (`backbone = "scene"` in the model config): the scene is encoded
//! once for all its targets, as the field's fast models do (HPTR, SIMPL, QCNet).
//!
//! - Every agent is a token, its history in its own frame (its last observed pose), and
//!   every map polyline piece near a target is a token, its points in its own frame (its
//!   middle point, along its direction there). A token's content does not depend on any
//!   target, so it is encoded once per scene.
//! - The scene encoder ([`SceneEncoderLayer`]) lets each token attend to its
//!   `scene_neighbours` nearest tokens (itself included); each neighbour's key and value
//!   carry its pose in the attending token's frame ([`relative_pose`], embedded by the
//!   model's relative-pose MLP), so the encoding is the same in any world frame.
//! - Each target then reads its context, the same slots as the per-target backbone
//!   (its context agents, [`crate::features::context_agents`], then its nearest map
//!   pieces), as the encoded tokens plus the embedding of their pose in the target's
//!   frame. From there the selector, the lane-aligned intentions, the decoder and NMS are
//!   LAMP's own (or the MTR-style baseline's), unchanged.
//!
//! [`featurise_scene`] builds a scene's [`SceneFeatures`] on the CPU (token features,
//! nearest neighbours and relative poses); [`scene_tensors`] stacks one or more scenes
//! (training batches hold several) into [`SceneTensors`].

use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use rayon::prelude::*;

use lamp_shared::Scene;
use lamp_shared::limits::HISTORY_STEPS;

use crate::config::{AGENT_STEP_FEATURES, MAP_POINT_FEATURES, ModelConfig, RELPOSE_FEATURES};
use crate::features::{
    FeatureError, MapContext, POSITION_SCALE, context_agents, target_frame, write_agent_steps,
    write_polyline_points,
};
use crate::frame::AgentFrame;
use crate::nn::{Attention, Mlp, dropout, linear_rows};

/// A token's pose: position (metres, world frame) and heading (radians).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TokenPose {
    /// Position, metres.
    pub at: [f32; 2],
    /// Heading, radians.
    pub heading: f32,
}

/// The pose of `other` in the frame of `of`: x, y (scaled by [`POSITION_SCALE`]), cos and
/// sin of the heading difference, and the distance (scaled).
pub fn relative_pose(of: &TokenPose, other: &TokenPose) -> [f32; RELPOSE_FEATURES] {
    let (dx, dy) = (other.at[0] - of.at[0], other.at[1] - of.at[1]);
    let (s, c) = of.heading.sin_cos();
    let x = (c * dx + s * dy) * POSITION_SCALE;
    let y = (-s * dx + c * dy) * POSITION_SCALE;
    let dh = other.heading - of.heading;
    [x, y, dh.cos(), dh.sin(), x.hypot(y)]
}

/// One scene's tokens and each of its targets' context, on the CPU (see the module docs).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SceneFeatures {
    /// `[A, T, AGENT_STEP_FEATURES]`: each agent token's history in its own frame.
    pub agents: Vec<f32>,
    /// `[A, T]`: which of those steps are observed.
    pub agent_step_valid: Vec<bool>,
    /// Scene index of each agent token.
    pub agent_indices: Vec<usize>,
    /// `[P, N, MAP_POINT_FEATURES]`: each map token's points in its own frame.
    pub map: Vec<f32>,
    /// `[P, N]`: which of those points are real.
    pub map_point_valid: Vec<bool>,
    /// Pose of every token: the A agents, then the P map pieces.
    pub poses: Vec<TokenPose>,
    /// `[A + P, K]`: the tokens each token attends to (indices into `poses`).
    pub neighbours: Vec<usize>,
    /// `[A + P, K, RELPOSE_FEATURES]`: each neighbour's pose in the token's frame.
    pub neighbour_pose: Vec<f32>,
    /// `[A + P, K]`: neighbour slots that hold no token (fewer than K tokens).
    pub neighbour_invalid: Vec<bool>,
    /// Each target's frame (its last observed pose), in the order asked for.
    pub frames: Vec<AgentFrame>,
    /// Track id of each target.
    pub track_ids: Vec<u64>,
    /// `[targets, M]`, M = `n_agents_ctx + n_polylines`: each target's context tokens,
    /// its context agents (itself first) in their slots, then its nearest map pieces.
    pub context: Vec<usize>,
    /// `[targets, M, RELPOSE_FEATURES]`: each context token's pose in the target's frame.
    pub context_pose: Vec<f32>,
    /// `[targets, M]`: context slots that hold no token.
    pub context_invalid: Vec<bool>,
    /// Map pieces in each target's context (0: off the map).
    pub map_context: Vec<usize>,
}

impl SceneFeatures {
    /// Agent tokens.
    pub fn agent_count(&self) -> usize {
        self.agent_indices.len()
    }

    /// Map tokens.
    pub fn map_count(&self) -> usize {
        self.poses.len() - self.agent_indices.len()
    }
}

/// Builds the tokens of `scene` for its targets `targets` (scene indices, in the order
/// their contexts are wanted; the same agent may come twice) with map pieces from `map`.
/// The tokens are every agent with a full history observed now within `map_radius` (or
/// `agent_radius`, the larger) of a target, and the map pieces within `map_radius` of a
/// target (at most `scene_polylines`, those nearest a target first). A target with no map
/// piece within `map_radius` gets a context of agents only and `map_context` 0.
pub fn featurise_scene(
    config: &ModelConfig,
    scene: &Scene,
    targets: &[usize],
    map: &dyn MapContext,
) -> Result<SceneFeatures, FeatureError> {
    let mut frames = Vec::with_capacity(targets.len());
    let mut track_ids = Vec::with_capacity(targets.len());
    for &index in targets {
        let (agent, frame) = target_frame(scene, index)?;
        frames.push(frame);
        track_ids.push(agent.track_id);
    }
    let target_at: Vec<[f32; 2]> = frames.iter().map(|f| f.origin()).collect();
    let near_target = |p: [f32; 2], radius: f32| {
        target_at
            .iter()
            .any(|t| (p[0] - t[0]).powi(2) + (p[1] - t[1]).powi(2) <= radius * radius)
    };

    // Agent tokens, in scene order.
    let token_radius = config.map_radius.max(config.agent_radius);
    let steps = config.history_len();
    let row = steps * AGENT_STEP_FEATURES;
    let mut f = SceneFeatures {
        frames,
        track_ids,
        ..SceneFeatures::default()
    };
    let mut agent_token = vec![usize::MAX; scene.agents.len()];
    for (j, agent) in scene.agents.iter().enumerate() {
        if agent.history.len() != HISTORY_STEPS {
            continue;
        }
        let Some((_, last)) = agent.last_valid() else {
            continue;
        };
        let own = AgentFrame::of_state(last);
        if !near_target(own.origin(), token_radius) {
            continue;
        }
        let mut rows = vec![0.0f32; row];
        let mut valid = vec![false; steps];
        if write_agent_steps(config, agent, &own, true, &mut rows, &mut valid).is_none() {
            continue;
        }
        agent_token[j] = f.agent_indices.len();
        f.agent_indices.push(j);
        f.agents.extend_from_slice(&rows);
        f.agent_step_valid.extend_from_slice(&valid);
        f.poses.push(TokenPose {
            at: own.origin(),
            heading: own.heading(),
        });
    }

    // Map pieces near the targets, world frame, each with its distance to the nearest.
    let mut pieces: Vec<(f32, Vec<[f32; 2]>, crate::features::PolylineKind)> = Vec::new();
    let reach = config.map_radius + config.n_points as f32 * config.polyline_spacing;
    for piece in map.polylines_near_points(
        &target_at,
        config.map_radius,
        config.n_points,
        config.polyline_spacing,
    ) {
        if piece.points.len() < 2 {
            continue;
        }
        // Its points lie within its length of its middle point.
        let mid = piece.points[piece.points.len() / 2];
        let nearest = target_at
            .iter()
            .filter(|t| (mid[0] - t[0]).powi(2) + (mid[1] - t[1]).powi(2) <= reach * reach)
            .map(|t| nearest_point_distance(&piece.points, *t))
            .fold(f32::INFINITY, f32::min);
        if nearest <= config.map_radius {
            pieces.push((nearest, piece.points, piece.kind));
        }
    }
    // Nearest a target first (to the centimetre), ties broken by the first point's
    // distance from the targets' centre and its place in the first target's frame: the
    // order does not depend on the world frame.
    let centre = centre_of(&target_at);
    let first_frame = f.frames.first().copied();
    pieces.sort_by_key(|(d, p, _)| {
        let cm = |v: f32| (v * 100.0).round() as i64;
        let local = first_frame.map_or(p[0], |frame| frame.to_local(p[0]));
        (
            cm(*d),
            cm((p[0][0] - centre[0]).hypot(p[0][1] - centre[1])),
            cm(local[0]),
            cm(local[1]),
        )
    });
    pieces.truncate(config.scene_polylines);
    let map_row = config.n_points * MAP_POINT_FEATURES;
    for (_, world, kind) in &pieces {
        let n = world.len().min(config.n_points);
        let mid = n / 2;
        let (a, b) = if mid + 1 < n {
            (world[mid], world[mid + 1])
        } else {
            (world[mid - 1], world[mid])
        };
        let pose = TokenPose {
            at: world[mid],
            heading: (b[1] - a[1]).atan2(b[0] - a[0]),
        };
        let own = AgentFrame::new(pose.at[0], pose.at[1], pose.heading);
        let local: Vec<[f32; 2]> = world.iter().map(|p| own.to_local(*p)).collect();
        let mut rows = vec![0.0f32; map_row];
        let mut valid = vec![false; config.n_points];
        write_polyline_points(config, &local, *kind, &mut rows, &mut valid);
        f.map.extend_from_slice(&rows);
        f.map_point_valid.extend_from_slice(&valid);
        f.poses.push(pose);
    }

    // Each token's nearest tokens, itself first. Rows in parallel on rayon's pool (the one
    // the forward pass runs on).
    let poses = &f.poses;
    let agent_tokens = f.agent_indices.len();
    let rows: Vec<Vec<usize>> = (0..poses.len())
        .into_par_iter()
        .map(|i| {
            nearest_tokens(
                poses,
                i,
                config.scene_neighbours,
                agent_tokens,
                config.scene_agent_neighbours,
            )
        })
        .collect();
    let k = config.scene_neighbours;
    for (i, row) in rows.iter().enumerate() {
        for slot in 0..k {
            let (j, invalid) = match row.get(slot) {
                Some(&j) => (j, false),
                None => (i, true),
            };
            f.neighbours.push(j);
            f.neighbour_invalid.push(invalid);
            f.neighbour_pose
                .extend_from_slice(&relative_pose(&f.poses[i], &f.poses[j]));
        }
    }

    // Each target's context: its context agents, then its nearest map pieces; targets in
    // parallel.
    let a_tokens = f.agent_indices.len();
    let map_tokens = &f.poses[a_tokens..];
    let reach = config.map_radius + config.n_points as f32 * config.polyline_spacing;
    let contexts: Vec<(Vec<Option<usize>>, usize)> = targets
        .par_iter()
        .zip(target_at.par_iter())
        .map(|(&index, &at)| {
            let mut slots: Vec<Option<usize>> = context_agents(config, scene, index, at)
                .into_iter()
                .map(|j| agent_token.get(j).copied().filter(|&i| i != usize::MAX))
                .collect();
            slots.resize(config.n_agents_ctx, None);
            // Nearest first, to the centimetre, then in token order. A piece's points lie
            // within its length of its middle point: farther pieces are skipped unmeasured.
            let mut near: Vec<(i64, usize)> = pieces
                .iter()
                .enumerate()
                .filter(|(p, _)| {
                    let mid = map_tokens[*p].at;
                    (mid[0] - at[0]).powi(2) + (mid[1] - at[1]).powi(2) <= reach * reach
                })
                .map(|(p, (_, world, _))| (nearest_point_distance(world, at), p))
                .filter(|(d, _)| *d <= config.map_radius)
                .map(|(d, p)| ((d * 100.0).round() as i64, p))
                .collect();
            near.sort_unstable();
            near.truncate(config.n_polylines);
            let count = near.len();
            slots.extend(near.iter().map(|&(_, p)| Some(a_tokens + p)));
            slots.resize(config.n_agents_ctx + config.n_polylines, None);
            (slots, count)
        })
        .collect();
    for (t, (slots, count)) in contexts.into_iter().enumerate() {
        let own = TokenPose {
            at: target_at[t],
            heading: f.frames[t].heading(),
        };
        f.map_context.push(count);
        for slot in slots {
            match slot {
                Some(i) => {
                    f.context.push(i);
                    f.context_invalid.push(false);
                    f.context_pose
                        .extend_from_slice(&relative_pose(&own, &f.poses[i]));
                }
                None => {
                    f.context.push(0);
                    f.context_invalid.push(true);
                    f.context_pose.extend_from_slice(&[0.0; RELPOSE_FEATURES]);
                }
            }
        }
    }
    Ok(f)
}

/// The mean of `points` (the origin for none).
fn centre_of(points: &[[f32; 2]]) -> [f32; 2] {
    let n = points.len().max(1) as f32;
    [
        points.iter().map(|p| p[0]).sum::<f32>() / n,
        points.iter().map(|p| p[1]).sum::<f32>() / n,
    ]
}

/// The distance from `at` to the nearest of `points`.
fn nearest_point_distance(points: &[[f32; 2]], at: [f32; 2]) -> f32 {
    points
        .iter()
        .map(|p| (p[0] - at[0]).powi(2) + (p[1] - at[1]).powi(2))
        .fold(f32::INFINITY, f32::min)
        .sqrt()
}

/// The tokens of one or more scenes and the context of each target of a batch, as
/// tensors ([`scene_tensors`]). Token indices run over the agent tokens of every scene,
/// then the map tokens of every scene.
#[derive(Debug, Clone)]
pub struct SceneTensors {
    /// `[1, A, T, AGENT_STEP_FEATURES]`.
    pub agents: Tensor<4>,
    /// `[1, A, T]`.
    pub agent_step_valid: Tensor<3, Bool>,
    /// `[1, P, N, MAP_POINT_FEATURES]` (one empty piece when the scenes have none).
    pub map: Tensor<4>,
    /// `[1, P, N]`.
    pub map_point_valid: Tensor<3, Bool>,
    /// `[(A + P) * K]`: the tokens each token attends to.
    pub neighbours: Tensor<1, Int>,
    /// `[A + P, K, RELPOSE_FEATURES]`.
    pub neighbour_pose: Tensor<3>,
    /// `[A + P, K]`.
    pub neighbour_invalid: Tensor<2, Bool>,
    /// `[B * M]`: the context tokens of each target of the batch.
    pub context: Tensor<1, Int>,
    /// `[B, M, RELPOSE_FEATURES]`.
    pub context_pose: Tensor<3>,
    /// `[B, M]`.
    pub context_invalid: Tensor<2, Bool>,
    /// Agent tokens A.
    pub agent_tokens: usize,
    /// Map tokens P (without the empty piece).
    pub map_tokens: usize,
}

/// The `k` tokens token `i` attends to: itself first, then the others nearest first (to
/// the centimetre, then in token order, so the choice does not depend on the world
/// frame). The first `agent_tokens` of `poses` are agents, the rest map pieces. With
/// `agent_cap` above 0, at most that many of the others are agents while map pieces
/// remain to take their places; past the map pieces, the next nearest agents fill the
/// row.
fn nearest_tokens(
    poses: &[TokenPose],
    i: usize,
    k: usize,
    agent_tokens: usize,
    agent_cap: usize,
) -> Vec<usize> {
    let Some(pose) = poses.get(i) else {
        return Vec::new();
    };
    let key = |j: usize, q: &TokenPose| {
        let d = ((q.at[0] - pose.at[0]).powi(2) + (q.at[1] - pose.at[1]).powi(2)).sqrt();
        ((d * 100.0).round() as i64, j)
    };
    // The `take` nearest of `order`, nearest first.
    let nearest = |mut order: Vec<(i64, usize)>, take: usize| {
        if take < order.len() {
            order.select_nth_unstable(take);
        }
        order.truncate(take);
        order.sort_unstable();
        order
    };
    let others = k.saturating_sub(1);
    let mut row = Vec::with_capacity(k);
    if k > 0 {
        row.push(i);
    }
    if agent_cap == 0 || agent_cap >= others {
        let order = poses
            .iter()
            .enumerate()
            .filter(|&(j, _)| j != i)
            .map(|(j, q)| key(j, q))
            .collect();
        row.extend(nearest(order, others).into_iter().map(|(_, j)| j));
        return row;
    }
    let of_kind = |agents: bool| {
        let order = poses
            .iter()
            .enumerate()
            .filter(|&(j, _)| j != i && (j < agent_tokens) == agents)
            .map(|(j, q)| key(j, q))
            .collect();
        nearest(order, others)
    };
    let (agents, pieces) = (of_kind(true), of_kind(false));
    // Merged nearest first, agents up to the cap; then the agents past it, should the
    // pieces run out.
    let (mut a, mut p) = (0, 0);
    let mut chosen: Vec<(i64, usize)> = Vec::with_capacity(others);
    while chosen.len() < others {
        let take_agent = match (agents.get(a), pieces.get(p)) {
            (Some(x), Some(y)) => a < agent_cap && x <= y,
            (Some(_), None) => true,
            (None, Some(_)) => false,
            (None, None) => break,
        };
        if take_agent {
            chosen.push(agents[a]);
            a += 1;
        } else {
            chosen.push(pieces[p]);
            p += 1;
        }
    }
    chosen.sort_unstable();
    row.extend(chosen.into_iter().map(|(_, j)| j));
    row
}

/// Stacks `scenes` into tensors on `device`; `rows` gives the batch's targets in order,
/// each as (scene, target of that scene's [`SceneFeatures`]). Rows that name no target are
/// left out.
pub fn scene_tensors(
    config: &ModelConfig,
    scenes: &[&SceneFeatures],
    rows: &[(usize, usize)],
    device: &Device,
) -> SceneTensors {
    let steps = config.history_len();
    let n_points = config.n_points;
    let k = config.scene_neighbours;
    let m = config.n_agents_ctx + config.n_polylines;
    let a_total: usize = scenes.iter().map(|s| s.agent_count()).sum();
    let p_total: usize = scenes.iter().map(|s| s.map_count()).sum();
    // Global index of each scene's local token index.
    let mut agent_offset = Vec::with_capacity(scenes.len());
    let mut map_offset = Vec::with_capacity(scenes.len());
    let (mut a_at, mut p_at) = (0usize, a_total);
    for s in scenes {
        agent_offset.push(a_at);
        map_offset.push(p_at);
        a_at += s.agent_count();
        p_at += s.map_count();
    }
    let global = |scene: usize, local: usize| {
        let s = scenes[scene];
        if local < s.agent_count() {
            agent_offset[scene] + local
        } else {
            map_offset[scene] + local - s.agent_count()
        }
    };
    let mut agents = Vec::with_capacity(a_total * steps * AGENT_STEP_FEATURES);
    let mut agent_step_valid = Vec::with_capacity(a_total * steps);
    let mut map = Vec::with_capacity((p_total.max(1)) * n_points * MAP_POINT_FEATURES);
    let mut map_point_valid = Vec::with_capacity(p_total.max(1) * n_points);
    for s in scenes {
        agents.extend_from_slice(&s.agents);
        agent_step_valid.extend_from_slice(&s.agent_step_valid);
        map.extend_from_slice(&s.map);
        map_point_valid.extend_from_slice(&s.map_point_valid);
    }
    // Neighbours in token order: agents of every scene, then map pieces of every scene.
    let tokens = a_total + p_total;
    let mut neighbours = vec![0i64; tokens * k];
    let mut neighbour_pose = vec![0.0f32; tokens * k * RELPOSE_FEATURES];
    let mut neighbour_invalid = vec![true; tokens * k];
    for (si, s) in scenes.iter().enumerate() {
        for local in 0..s.poses.len() {
            let g = global(si, local);
            for slot in 0..k {
                let at = local * k + slot;
                neighbours[g * k + slot] =
                    s.neighbours.get(at).map_or(g, |&j| global(si, j)) as i64;
                neighbour_invalid[g * k + slot] =
                    s.neighbour_invalid.get(at).copied().unwrap_or(true);
                if let Some(pose) = s
                    .neighbour_pose
                    .get(at * RELPOSE_FEATURES..(at + 1) * RELPOSE_FEATURES)
                {
                    neighbour_pose[(g * k + slot) * RELPOSE_FEATURES..][..RELPOSE_FEATURES]
                        .copy_from_slice(pose);
                }
            }
        }
    }
    let mut context = Vec::with_capacity(rows.len() * m);
    let mut context_pose = Vec::with_capacity(rows.len() * m * RELPOSE_FEATURES);
    let mut context_invalid = Vec::with_capacity(rows.len() * m);
    let mut b = 0;
    for &(si, t) in rows {
        let Some(s) = scenes.get(si) else { continue };
        let (Some(ctx), Some(pose), Some(invalid)) = (
            s.context.get(t * m..(t + 1) * m),
            s.context_pose
                .get(t * m * RELPOSE_FEATURES..(t + 1) * m * RELPOSE_FEATURES),
            s.context_invalid.get(t * m..(t + 1) * m),
        ) else {
            continue;
        };
        context.extend(ctx.iter().map(|&i| global(si, i) as i64));
        context_pose.extend_from_slice(pose);
        context_invalid.extend_from_slice(invalid);
        b += 1;
    }
    // An empty piece keeps the map encoder's input non-empty; no token attends to it.
    let p_rows = if p_total == 0 {
        map.resize(n_points * MAP_POINT_FEATURES, 0.0);
        map_point_valid.resize(n_points, false);
        1
    } else {
        p_total
    };
    SceneTensors {
        agents: Tensor::from_data(
            TensorData::new(agents, [1, a_total, steps, AGENT_STEP_FEATURES]),
            device,
        ),
        agent_step_valid: Tensor::from_data(
            TensorData::new(agent_step_valid, [1, a_total, steps]),
            device,
        ),
        map: Tensor::from_data(
            TensorData::new(map, [1, p_rows, n_points, MAP_POINT_FEATURES]),
            device,
        ),
        map_point_valid: Tensor::from_data(
            TensorData::new(map_point_valid, [1, p_rows, n_points]),
            device,
        ),
        neighbours: Tensor::from_data(TensorData::new(neighbours, [tokens * k]), device),
        neighbour_pose: Tensor::from_data(
            TensorData::new(neighbour_pose, [tokens, k, RELPOSE_FEATURES]),
            device,
        ),
        neighbour_invalid: Tensor::from_data(
            TensorData::new(neighbour_invalid, [tokens, k]),
            device,
        ),
        context: Tensor::from_data(TensorData::new(context, [b * m]), device),
        context_pose: Tensor::from_data(
            TensorData::new(context_pose, [b, m, RELPOSE_FEATURES]),
            device,
        ),
        context_invalid: Tensor::from_data(TensorData::new(context_invalid, [b, m]), device),
        agent_tokens: a_total,
        map_tokens: p_total,
    }
}

/// Pre-norm layer of the scene encoder: each token attends to its nearest tokens through
/// their relative poses, then a feed-forward block.
#[derive(Module, Debug)]
pub struct SceneEncoderLayer {
    /// Norm before attention.
    pub norm_attn: LayerNorm,
    /// Attention to the neighbours.
    pub attn: Attention,
    /// The embedded relative pose of a neighbour to its key and value.
    pub pose_kv: Linear,
    /// Norm before the feed-forward block.
    pub norm_ffn: LayerNorm,
    /// Feed-forward block.
    pub ffn: Mlp,
}

impl SceneEncoderLayer {
    /// A layer of width `d_model` with relative poses embedded `pose_width` wide.
    pub fn new(
        d_model: usize,
        heads: usize,
        ffn_dim: usize,
        pose_width: usize,
        device: &Device,
    ) -> SceneEncoderLayer {
        SceneEncoderLayer {
            norm_attn: LayerNormConfig::new(d_model).init(device),
            attn: Attention::new(d_model, heads, device),
            pose_kv: LinearConfig::new(pose_width, 2 * d_model).init(device),
            norm_ffn: LayerNormConfig::new(d_model).init(device),
            ffn: Mlp::new(d_model, ffn_dim, d_model, device),
        }
    }

    /// Tokens `x [N, d]`, each attending to `neighbours [N * K]` with their embedded poses
    /// `pose [N, K, pose_width]` (`invalid [N, K]`: empty slots), to `[N, d]`; `drop`: the
    /// residual branches' [`dropout`] while training.
    pub fn forward(
        &self,
        x: Tensor<2>,
        neighbours: Tensor<1, Int>,
        pose: Tensor<3>,
        invalid: Tensor<2, Bool>,
        drop: f32,
    ) -> Tensor<2> {
        self.forward_in_parts(x, neighbours, pose, invalid, 1, drop)
    }

    /// [`SceneEncoderLayer::forward`], the tokens after the key and value projection
    /// (which every token's neighbours read) in `parts` row ranges computed side by side
    /// on rayon's pool: the same numbers, each op a fraction of the size.
    pub fn forward_in_parts(
        &self,
        x: Tensor<2>,
        neighbours: Tensor<1, Int>,
        pose: Tensor<3>,
        invalid: Tensor<2, Bool>,
        parts: usize,
        drop: f32,
    ) -> Tensor<2> {
        let [n, d] = x.dims();
        let k = invalid.dims()[1];
        let normed = self.norm_attn.forward(x.clone());
        let source_kv = self.attn.key_value.forward(normed.clone());
        let rows = |first: usize, len: usize| {
            let x = x.clone().narrow(0, first, len);
            let pose_kv = linear_rows(&self.pose_kv, pose.clone().narrow(0, first, len));
            let attended = self
                .attn
                .forward_gathered(
                    normed.clone().narrow(0, first, len).reshape([len, 1, d]),
                    source_kv.clone(),
                    neighbours.clone().narrow(0, first * k, len * k),
                    pose_kv,
                    Some(invalid.clone().narrow(0, first, len)),
                )
                .reshape([len, d]);
            let x = x + dropout(attended, drop);
            let normed = self.norm_ffn.forward(x.clone());
            x + dropout(self.ffn.forward(normed), drop)
        };
        in_parts(n, parts, rows)
    }
}

/// `f(first, len)` of `parts` row ranges of `0..n` side by side on rayon's pool, the
/// results concatenated along the first dimension (`f(0, n)` on this thread for one
/// part).
pub fn in_parts<const D: usize>(
    n: usize,
    parts: usize,
    f: impl Fn(usize, usize) -> Tensor<D> + Sync,
) -> Tensor<D> {
    let parts = parts.clamp(1, n.max(1));
    if parts == 1 {
        return f(0, n);
    }
    let per_part = n.div_ceil(parts);
    let ranges: Vec<(usize, usize)> = (0..n)
        .step_by(per_part)
        .map(|first| (first, per_part.min(n - first)))
        .collect();
    let outs: Vec<Tensor<D>> = ranges
        .into_par_iter()
        .map(|(first, len)| f(first, len))
        .collect();
    Tensor::cat(outs, 0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::PolylineMap;
    use crate::synthetic::straight_road_scene;

    fn scene_config() -> ModelConfig {
        ModelConfig {
            backbone: crate::config::Backbone::Scene,
            ..ModelConfig::lamp_s()
        }
    }

    #[test]
    fn relative_pose_is_the_other_token_in_this_ones_frame() {
        let of = TokenPose {
            at: [10.0, 5.0],
            heading: std::f32::consts::FRAC_PI_2,
        };
        // 4 m ahead along +y (the heading) and 2 m to the right (+x), facing +x.
        let other = TokenPose {
            at: [12.0, 9.0],
            heading: 0.0,
        };
        let r = relative_pose(&of, &other);
        let s = POSITION_SCALE;
        assert!(
            (r[0] - 4.0 * s).abs() < 1e-5 && (r[1] + 2.0 * s).abs() < 1e-5,
            "{r:?}"
        );
        assert!(r[2].abs() < 1e-5 && (r[3] + 1.0).abs() < 1e-5, "{r:?}");
        assert!((r[4] - 20f32.sqrt() * s).abs() < 1e-5);
    }

    #[test]
    fn a_tokens_neighbours_hold_at_most_the_capped_agents_while_pieces_remain() {
        // Tokens 0..6 are agents 1 m apart along x from token 0; 6..10 map pieces from
        // 3.5 m on, 2 m apart.
        let at = |x: f32| TokenPose {
            at: [x, 0.0],
            heading: 0.0,
        };
        let mut poses: Vec<TokenPose> = (0..6).map(|j| at(j as f32)).collect();
        poses.extend((0..4).map(|j| at(3.5 + 2.0 * j as f32)));
        // No cap: itself, then the nearest whatever they are.
        assert_eq!(nearest_tokens(&poses, 0, 6, 6, 0), vec![0, 1, 2, 3, 6, 4]);
        // A cap at or past the others is no cap.
        assert_eq!(nearest_tokens(&poses, 0, 6, 6, 5), vec![0, 1, 2, 3, 6, 4]);
        // Two agents at most: the next nearest pieces take the others' places, and the
        // row stays nearest first.
        assert_eq!(nearest_tokens(&poses, 0, 6, 6, 2), vec![0, 1, 2, 6, 7, 8]);
        // A piece's own row caps the agents too.
        assert_eq!(nearest_tokens(&poses, 6, 5, 6, 1), vec![6, 3, 7, 8, 9]);
        // Past the pieces, the agents beyond the cap fill the row (nearest first).
        assert_eq!(
            nearest_tokens(&poses, 0, 8, 6, 2),
            vec![0, 1, 2, 3, 6, 7, 8, 9]
        );
        // Fewer tokens than asked for: all of them, itself first.
        assert_eq!(nearest_tokens(&poses[..3], 2, 6, 3, 1), vec![2, 1, 0]);
        assert!(nearest_tokens(&poses, 10, 6, 6, 2).is_empty());
    }

    #[test]
    fn scene_tokens_and_contexts_do_not_depend_on_the_world_frame() {
        let config = scene_config();
        let (scene, map) = straight_road_scene(12);
        let motion = AgentFrame::new(-321.5, 987.25, 1.3);
        let mut moved = scene.clone();
        for a in &mut moved.agents {
            for st in &mut a.history {
                let p = motion.to_world([st.x, st.y]);
                let v = motion.iso.rotation * nalgebra::Vector2::new(st.vx, st.vy);
                (st.x, st.y, st.heading, st.vx, st.vy) = (p[0], p[1], st.heading + 1.3, v.x, v.y);
            }
        }
        let moved_map = PolylineMap {
            polylines: map
                .polylines
                .iter()
                .map(|(l, k)| (l.iter().map(|p| motion.to_world(*p)).collect(), *k))
                .collect(),
        };
        let targets: Vec<usize> = (0..scene.agents.len()).collect();
        let a = featurise_scene(&config, &scene, &targets, &map).unwrap();
        let b = featurise_scene(&config, &moved, &targets, &moved_map).unwrap();
        assert!(a.agent_count() == scene.agents.len() && a.map_count() > 4);
        assert_eq!(a.agent_indices, b.agent_indices);
        assert_eq!(a.map_count(), b.map_count());
        assert_eq!(a.context_invalid, b.context_invalid);
        assert_eq!(a.neighbour_invalid, b.neighbour_invalid);
        for (what, x, y) in [
            ("agents", &a.agents, &b.agents),
            ("map", &a.map, &b.map),
            ("context pose", &a.context_pose, &b.context_pose),
            ("neighbour pose", &a.neighbour_pose, &b.neighbour_pose),
        ] {
            assert_eq!(x.len(), y.len(), "{what}");
            for (i, (x, y)) in x.iter().zip(y).enumerate() {
                assert!((x - y).abs() < 2e-3, "{what} [{i}]: {x} vs {y}");
            }
        }
        // Each target's agent slots are the per-target backbone's context agents.
        let m = config.n_agents_ctx + config.n_polylines;
        for (t, &index) in targets.iter().enumerate() {
            let per_target =
                crate::features::featurise_target(&config, &scene, index, &map).unwrap();
            let slots: Vec<usize> = a.context[t * m..t * m + per_target.agent_indices.len()]
                .iter()
                .map(|&i| a.agent_indices[i])
                .collect();
            assert_eq!(slots, per_target.agent_indices);
            assert!(a.map_context[t] > 0);
        }
    }

    #[test]
    fn tensors_of_two_scenes_index_each_scenes_own_tokens() {
        let config = scene_config();
        let (scene, map) = straight_road_scene(5);
        let one = featurise_scene(&config, &scene, &[0, 2], &map).unwrap();
        let two = featurise_scene(&config, &scene, &[1], &map).unwrap();
        let device = Device::flex();
        let t = scene_tensors(&config, &[&one, &two], &[(1, 0), (0, 1), (0, 0)], &device);
        let (a1, a2) = (one.agent_count(), two.agent_count());
        assert_eq!(t.agent_tokens, a1 + a2);
        assert_eq!(t.map_tokens, one.map_count() + two.map_count());
        let m = config.n_agents_ctx + config.n_polylines;
        let ctx: Vec<i64> = t.context.into_data().iter::<i64>().collect();
        assert_eq!(ctx.len(), 3 * m);
        // Row 0 is scene two's target: its own agent token comes after scene one's.
        assert_eq!(ctx[0] as usize, a1 + two.context[0]);
        // Row 1 is scene one's second target (agent 2).
        assert_eq!(one.agent_indices[ctx[m] as usize], 2);
        // Map slots of scene two point past every agent token and scene one's pieces.
        let first_map = ctx[config.n_agents_ctx] as usize;
        assert!(first_map >= a1 + a2 + one.map_count(), "{first_map}");
    }

    fn moved(scene: &Scene, map: &PolylineMap, motion: &AgentFrame) -> (Scene, PolylineMap) {
        let angle = motion.heading();
        let mut out = scene.clone();
        for a in &mut out.agents {
            for st in &mut a.history {
                let p = motion.to_world([st.x, st.y]);
                let v = motion.iso.rotation * nalgebra::Vector2::new(st.vx, st.vy);
                (st.x, st.y, st.heading, st.vx, st.vy) = (p[0], p[1], st.heading + angle, v.x, v.y);
            }
        }
        let m = PolylineMap {
            polylines: map
                .polylines
                .iter()
                .map(|(l, k)| (l.iter().map(|p| motion.to_world(*p)).collect(), *k))
                .collect(),
        };
        (out, m)
    }

    #[test]
    fn a_scene_model_predicts_the_same_modes_in_any_world_frame() {
        use crate::predictor::{ScenePredictor, TargetOutcome};
        for config in [
            scene_config(),
            ModelConfig {
                backbone: crate::config::Backbone::Scene,
                ..ModelConfig::mtr_s()
            },
        ] {
            let predictor = ScenePredictor::fresh(&config, 11).unwrap();
            let (scene, map) = straight_road_scene(10);
            let motion = AgentFrame::new(512.0, -256.5, -2.2);
            let (other, other_map) = moved(&scene, &map, &motion);
            let a = predictor.predict_targets(&scene, &map).unwrap();
            let b = predictor.predict_targets(&other, &other_map).unwrap();
            assert_eq!(a.len(), 10);
            let mut compared = 0;
            for (x, y) in a.iter().zip(&b) {
                let (TargetOutcome::Predicted(x), TargetOutcome::Predicted(y)) = (x, y) else {
                    panic!("{}: every target is predicted: {x:?} {y:?}", config.name);
                };
                for (px, py) in x.probs.iter().zip(&y.probs) {
                    assert!((px - py).abs() < 1e-3, "{px} vs {py}");
                }
                for (mx, my) in x.modes.iter().zip(&y.modes) {
                    for (p, q) in mx.iter().zip(my) {
                        let back = motion.to_world(*p);
                        assert!(
                            (back[0] - q[0]).abs() < 0.05 && (back[1] - q[1]).abs() < 0.05,
                            "{}: {back:?} vs {q:?}",
                            config.name
                        );
                        compared += 1;
                    }
                }
            }
            assert!(compared > 0);
        }
    }

    #[test]
    fn the_scene_model_trains_its_scene_encoder() {
        use crate::loss::{TrainingTargets, stage2_loss};
        let device = Device::flex().autodiff();
        let config = scene_config();
        let model = crate::model::LampModel::new(&config, &device);
        assert!(model.encoder.is_empty());
        assert_eq!(model.scene_encoder.len(), config.encoder_layers);
        let (scene, map) = straight_road_scene(4);
        let feats: Vec<_> = (0..2)
            .map(|i| crate::features::featurise_target(&config, &scene, i, &map).unwrap())
            .collect();
        let mut batch = crate::features::batch_tensors(&config, &feats, &device);
        let part = featurise_scene(&config, &scene, &[0, 1], &map).unwrap();
        batch.scene = Some(scene_tensors(&config, &[&part], &[(0, 0), (0, 1)], &device));
        let future: Vec<f32> = (0..2)
            .flat_map(|_| (1..=60).flat_map(|t| [t as f32 * 0.8, 0.0]))
            .collect();
        let a = config.n_agents_ctx;
        let targets = TrainingTargets {
            future: Tensor::from_data(TensorData::new(future, [2, 60, 2]), &device),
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
        let grads = loss.total.backward();
        for weight in [
            model.scene_encoder[0].attn.query.weight.val(),
            model.scene_encoder[0].pose_kv.weight.val(),
            model.relpose.as_ref().unwrap().hidden.weight.val(),
            model.context_pose.as_ref().unwrap().weight.val(),
            model.map_encoder.out.weight.val(),
        ] {
            let g = weight.grad(&grads).expect("a gradient");
            assert!(g.abs().sum().into_scalar::<f32>() > 0.0);
        }
    }
}
