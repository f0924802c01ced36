//! The glue to lamp-map: the lane graph as a [`MapContext`], the lane-prior distances from
//! its reachable-lane sets, and [`LampPredictor`], the model behind lampd's
//! [`lamp_predict::Predictor`] trait.

use std::borrow::Cow;
use std::sync::Arc;

use lamp_map::{Isometry2, LaneGraph, Point2, Vector2};
use lamp_predict::lane_following::{RouteLine, route_lines};
use lamp_predict::{PredictError, Predictor};
use lamp_shared::{Agent, AgentPrediction, AgentStatus, AgentType, Scene};

use burn::prelude::*;
use lamp_shared::limits::FUTURE_STEPS;

use crate::features::{
    BatchTensors, FeatureError, MapContext, MapPolyline, PolylineKind, REFERENCE_POINTS,
    REFERENCE_SPACING_M, SharedIntentions, TargetIntentions, batch_tensors, featurise_target,
};
use crate::frame::AgentFrame;
use crate::loss::{
    LanePoints, TrainingTargets, endpoint_distances, intention_path_points, intention_prior_points,
};
use crate::model::LampModel;
use crate::predictor::{ScenePredictor, TargetOutcome};
use crate::train::{lane_point_budget, min_travel};

/// Largest lane-prior distance, metres: endpoints farther (or an empty reachable set)
/// count as this far, which keeps P_lane finite.
pub const MAX_LANE_DISTANCE_M: f32 = 100.0;

/// Most reachable-lane points of one target for the lane-adherence loss
/// ([`reachable_lane_points`]).
pub const MAX_LANE_POINTS: usize = 256;

/// Spacing of the reachable-lane points along the centerlines, metres.
pub const LANE_POINT_SPACING_M: f64 = 2.0;

/// Points along the centerlines of the lanes reachable from the frame's pose within
/// `budget_m` metres along the lanes, every [`LANE_POINT_SPACING_M`], in the agent frame
/// (metres), each with its radius: half the lane's width there plus half the spacing, so
/// that a point on a reachable lane lies within the radius of one of them. At most
/// [`MAX_LANE_POINTS`] (thinned to every n-th point, the radii widened to cover the
/// gaps); empty when the pose matches no lane.
pub fn reachable_lane_points(
    graph: &LaneGraph,
    frame: &AgentFrame,
    budget_m: f64,
) -> Vec<[f32; 3]> {
    let reachable = graph.reachable_lanes(&frame_pose(frame), budget_m);
    let mut out = Vec::new();
    for r in reachable.lanes() {
        let Some(lane) = graph.lane(r.lane_id) else {
            continue;
        };
        let mut s = r.from_station;
        loop {
            let at = s.min(r.to_station);
            let p = lane.point_at(at);
            let local = frame.to_local([p.x as f32, p.y as f32]);
            let radius = 0.5 * lane.width_at(at) + 0.5 * LANE_POINT_SPACING_M;
            out.push([local[0], local[1], radius as f32]);
            if s >= r.to_station {
                break;
            }
            s += LANE_POINT_SPACING_M;
        }
    }
    if out.len() > MAX_LANE_POINTS {
        // Every `stride`-th point, each covering the gap to the next kept one.
        let stride = out.len().div_ceil(MAX_LANE_POINTS);
        let widen = (stride - 1) as f32 * 0.5 * LANE_POINT_SPACING_M as f32;
        out = out
            .iter()
            .step_by(stride)
            .map(|&[x, y, r]| [x, y, r + widen])
            .collect();
    }
    out
}

/// The world pose of an agent frame in lamp-map's f64 types.
pub fn frame_pose(frame: &AgentFrame) -> Isometry2<f64> {
    let o = frame.origin();
    Isometry2::new(
        Vector2::new(o[0] as f64, o[1] as f64),
        frame.heading() as f64,
    )
}

/// Base tolerance of intention alignment, metres: an intention takes the reachable route
/// that fits it best where their mean distance (at 1 to 6 s) is at most this plus a tenth
/// of the intention's length.
pub const ALIGN_TOLERANCE_M: f64 = 2.0;

/// Future steps at which an intention's path is compared with a route (1, 2, ... 6 s).
const ALIGN_STEPS: [usize; 6] = [9, 19, 29, 39, 49, 59];

/// Intentions shorter than this (metres) keep their path: a standing agent has no route
/// to follow.
const ALIGN_MIN_TRAVEL_M: f64 = 1.0;

/// The model's intentions `shared` for an agent of type `agent_type` at the frame's
/// pose, aligned to the lanes it can reach:
/// each path that travels at least a metre follows the route of
/// [`lamp_predict::lane_following::route_lines`] that fits it best (mean distance at 1 to
/// 6 s), driven with the path's own travel along it and the agent's offset from the route
/// decaying, where that fit is within [`ALIGN_TOLERANCE_M`] plus a tenth of the path's
/// length. Paths that fit no route (or every path, for agents that do not drive on lanes
/// or match none) stay as they are.
pub fn lane_aligned_intentions(
    graph: &LaneGraph,
    frame: &AgentFrame,
    agent_type: AgentType,
    shared: &SharedIntentions,
) -> TargetIntentions {
    aligned_intentions(graph, frame, agent_type, shared, None)
}

/// [`lane_aligned_intentions`] of the intentions `which` only (indices into `shared`, in
/// that order), each aligned as there: the routes still reach as far as the longest of
/// all the intentions.
pub fn lane_aligned_selection(
    graph: &LaneGraph,
    frame: &AgentFrame,
    agent_type: AgentType,
    shared: &SharedIntentions,
    which: &[usize],
) -> TargetIntentions {
    aligned_intentions(graph, frame, agent_type, shared, Some(which))
}

/// The intentions `which` (all where `None`) of `shared`, aligned.
fn aligned_intentions(
    graph: &LaneGraph,
    frame: &AgentFrame,
    agent_type: AgentType,
    shared: &SharedIntentions,
    which: Option<&[usize]>,
) -> TargetIntentions {
    let unaligned = || match which {
        Some(which) => shared.unaligned_subset(which),
        None => shared.unaligned(),
    };
    let lane_driver = agent_type.is_vehicle_like() || agent_type == AgentType::Cyclist;
    if !lane_driver {
        return unaligned();
    }
    let paths = &shared.paths;
    let travels = shared.travels();
    let longest = travels
        .iter()
        .map(|t| t[FUTURE_STEPS - 1] as f64)
        .fold(0.0, f64::max);
    // Each route once, as the reference line its intentions will carry.
    let routes: Vec<RouteReference> =
        route_lines(graph, agent_type, &frame_pose(frame), longest + 5.0)
            .iter()
            .map(|r| RouteReference::new(r, frame))
            .collect();
    if routes.is_empty() {
        return unaligned();
    }
    let mut out = TargetIntentions::default();
    let all: Vec<usize>;
    let which = match which {
        Some(which) => which,
        None => {
            all = (0..travels.len()).collect();
            &all
        }
    };
    for &k in which {
        let steps = k * FUTURE_STEPS..(k + 1) * FUTURE_STEPS;
        let (Some(path), Some(travel)) = (paths.get(steps), travels.get(k)) else {
            continue;
        };
        let length = travel[FUTURE_STEPS - 1] as f64;
        let fit = |r: &RouteReference| {
            ALIGN_STEPS
                .iter()
                .map(|&t| {
                    let q = r.point(travel[t], t);
                    let (dx, dy) = (q[0] - path[t][0], q[1] - path[t][1]);
                    // Agent-frame metres (a map is within 1e7 m): no overflow, so
                    // no need for libm's slower `hypot`.
                    (dx * dx + dy * dy).sqrt() as f64
                })
                .sum::<f64>()
                / ALIGN_STEPS.len() as f64
        };
        let best = routes
            .iter()
            .map(|r| (fit(r), r))
            .filter(|(d, _)| d.is_finite())
            .min_by(|a, b| a.0.total_cmp(&b.0));
        match best {
            Some((d, r))
                if length >= ALIGN_MIN_TRAVEL_M && d <= ALIGN_TOLERANCE_M + 0.1 * length =>
            {
                let mut on_route = [[0.0f32; 2]; FUTURE_STEPS];
                for (t, p) in on_route.iter_mut().enumerate() {
                    *p = r.point(travel[t], t);
                }
                out.push_along(&r.points, &on_route, travel, &r.lateral);
            }
            _ => {
                let before = out.len();
                shared.push_unaligned(&mut out, k);
                // One that barely moves keeps to its lane without a route to follow.
                if length < ALIGN_MIN_TRAVEL_M
                    && out.len() > before
                    && let Some(on_route) = out.on_route.last_mut()
                {
                    *on_route = true;
                }
            }
        }
    }
    out
}

/// A route as the reference line of the intentions aligned to it: its centerline every
/// [`REFERENCE_SPACING_M`] (agent frame, metres), and the agent's offset from it at each
/// future step.
struct RouteReference {
    points: Vec<[f32; 2]>,
    /// Per segment of `points`: its step to the next point and its unit left normal.
    segments: Vec<[f32; 4]>,
    lateral: [f32; FUTURE_STEPS],
}

impl RouteReference {
    fn new(route: &RouteLine, frame: &AgentFrame) -> RouteReference {
        let points: Vec<[f32; 2]> = route
            .centerline_points(
                (0..REFERENCE_POINTS).map(|j| (j as f32 * REFERENCE_SPACING_M) as f64),
            )
            .into_iter()
            .map(|p| frame.to_local([p.x as f32, p.y as f32]))
            .collect();
        let segments = points
            .windows(2)
            .map(|w| {
                let (dx, dy) = (w[1][0] - w[0][0], w[1][1] - w[0][1]);
                let norm = (dx * dx + dy * dy).sqrt().max(1e-6);
                [dx, dy, -dy / norm, dx / norm]
            })
            .collect();
        let lateral = route.offsets().map(|d| d as f32);
        RouteReference {
            points,
            segments,
            lateral,
        }
    }

    /// The point `travel` metres along the line at future step `t`, moved by the offset
    /// there along the left normal: linear between the reference points, straight on past
    /// the last (as [`crate::basis::frenet_points`] reads a reference line).
    fn point(&self, travel: f32, t: usize) -> [f32; 2] {
        let last = self.points.len().saturating_sub(2);
        let at = travel.max(0.0) / REFERENCE_SPACING_M;
        let i = (at.floor() as usize).min(last);
        let f = at - i as f32;
        let (Some(a), Some(&[dx, dy, nx, ny])) = (self.points.get(i), self.segments.get(i)) else {
            return self.points.first().copied().unwrap_or([0.0, 0.0]);
        };
        let d = self.lateral[t];
        [a[0] + dx * f + nx * d, a[1] + dy * f + ny * d]
    }
}

/// A lane centerline piece of lamp-map as the model's polyline (f32, same frame).
fn centerline_piece(points: &[Point2<f64>]) -> MapPolyline {
    MapPolyline {
        points: points.iter().map(|q| [q.x as f32, q.y as f32]).collect(),
        kind: PolylineKind::LaneCenterline,
    }
}

impl MapContext for LaneGraph {
    fn lane_following(&self, agent: &Agent) -> Option<AgentPrediction> {
        lamp_predict::lane_following::predict_agent(self, agent)
    }

    fn polylines_near(
        &self,
        frame: &AgentFrame,
        radius: f32,
        max_polylines: usize,
        points_per_polyline: usize,
        spacing: f32,
    ) -> Vec<MapPolyline> {
        LaneGraph::polylines_near(
            self,
            &frame_pose(frame),
            radius as f64,
            max_polylines,
            points_per_polyline,
            spacing as f64,
        )
        .iter()
        .map(|p| centerline_piece(&p.points))
        .collect()
    }

    fn polylines_near_points(
        &self,
        at: &[[f32; 2]],
        radius: f32,
        points_per_polyline: usize,
        spacing: f32,
    ) -> Vec<MapPolyline> {
        let at: Vec<Point2<f64>> = at
            .iter()
            .map(|p| Point2::new(p[0] as f64, p[1] as f64))
            .collect();
        LaneGraph::pieces_near(
            self,
            &at,
            radius as f64,
            points_per_polyline,
            spacing as f64,
        )
        .iter()
        .map(|p| centerline_piece(&p.points))
        .collect()
    }

    fn lane_aligned_intentions(
        &self,
        frame: &AgentFrame,
        agent_type: AgentType,
        shared: &SharedIntentions,
    ) -> Option<TargetIntentions> {
        Some(lane_aligned_intentions(self, frame, agent_type, shared))
    }

    fn lane_aligned_selection(
        &self,
        frame: &AgentFrame,
        agent_type: AgentType,
        shared: &SharedIntentions,
        which: &[usize],
    ) -> Option<TargetIntentions> {
        Some(lane_aligned_selection(
            self, frame, agent_type, shared, which,
        ))
    }
}

/// The lane-prior distances d_k (metres, at most [`MAX_LANE_DISTANCE_M`]) of each
/// intention to the lanes reachable from the frame's pose within `budget_m` metres along
/// the lanes: the largest distance of its `per_intention` points (agent frame, metres,
/// intention by intention; see [`crate::loss::intention_prior_points`]), counting only
/// the stretches at least `min_travel_m` along the lanes.
pub fn reachable_lane_distances(
    graph: &LaneGraph,
    frame: &AgentFrame,
    points: &[[f32; 2]],
    per_intention: usize,
    budget_m: f64,
    min_travel_m: f64,
) -> Vec<f32> {
    let reachable = graph.reachable_lanes(&frame_pose(frame), budget_m);
    let d = endpoint_distances(frame, points, |p| {
        let p = Point2::new(p[0] as f64, p[1] as f64);
        let d = reachable.distance_to_beyond(&p, min_travel_m) as f32;
        if d.is_finite() {
            d.min(MAX_LANE_DISTANCE_M)
        } else {
            MAX_LANE_DISTANCE_M
        }
    });
    d.chunks(per_intention.max(1))
        .map(|c| c.iter().copied().fold(0.0, f32::max))
        .collect()
}

/// The observed future of one agent of a scene (ground truth), world frame.
#[derive(Debug, Clone, PartialEq)]
pub struct AgentFuture {
    /// Track id of the agent.
    pub track_id: u64,
    /// `FUTURE_STEPS` points, world frame, metres; the first 0.1 s after "now".
    pub points: [[f32; 2]; FUTURE_STEPS],
    /// Which points are observed.
    pub valid: [bool; FUTURE_STEPS],
}

/// A stage-2 training batch of the targets `targets` (scene indices) of `scene`: the
/// features (the same code as serving), each target's ground-truth future in its frame,
/// the lane-prior distances of the model's intentions (their prior points) to its
/// reachable lanes (within `budget_m`, beyond the config's braking bound), the
/// reachable-lane points of the lane-adherence loss when the config weights it (as
/// `collate` builds them), and every context agent's future for the dense loss. Agents
/// without an entry in `futures` count as unobserved.
pub fn training_batch(
    model: &LampModel,
    graph: &LaneGraph,
    scene: &Scene,
    futures: &[AgentFuture],
    targets: &[usize],
    budget_m: f64,
    device: &Device,
) -> Result<(BatchTensors, TrainingTargets), FeatureError> {
    let config = &model.config;
    let prior_points = intention_prior_points(model);
    let per_intention = config.prior_points.max(1);
    let a = config.n_agents_ctx;
    let future_of = |index: usize| {
        let id = scene.agents[index].track_id;
        futures.iter().find(|f| f.track_id == id)
    };
    let local =
        |frame: &AgentFrame, fut: Option<&AgentFuture>, xy: &mut Vec<f32>, valid: &mut Vec<f32>| {
            for t in 0..FUTURE_STEPS {
                match fut {
                    Some(f) if f.valid[t] => {
                        let p = frame.to_local(f.points[t]);
                        xy.extend_from_slice(&p);
                        valid.push(1.0);
                    }
                    _ => {
                        xy.extend_from_slice(&[0.0, 0.0]);
                        valid.push(0.0);
                    }
                }
            }
        };
    let mut features = Vec::with_capacity(targets.len());
    let (mut future, mut future_valid) = (Vec::new(), Vec::new());
    let (mut agent_future, mut agent_valid) = (Vec::new(), Vec::new());
    let mut distances = Vec::new();
    let mut lane_points = Vec::new();
    let shared = config
        .own_intentions()
        .then(|| SharedIntentions::for_config(intention_path_points(model), config.match_speed));
    for &index in targets {
        let mut f = featurise_target(config, scene, index, graph)?;
        let speed = scene.agents[index].speed() as f64;
        if let Some(shared) = &shared {
            let own = shared.for_speed(speed as f32);
            f.intentions = Some(if config.align_intentions {
                lane_aligned_intentions(graph, &f.frame, scene.agents[index].agent_type, &own)
            } else {
                own.unaligned()
            });
        }
        local(&f.frame, future_of(index), &mut future, &mut future_valid);
        for slot in 0..a {
            let fut = f.agent_indices.get(slot).and_then(|&j| future_of(j));
            local(&f.frame, fut, &mut agent_future, &mut agent_valid);
        }
        let own_prior = match &shared {
            Some(shared) => {
                shared.prior_points_for_speed(&prior_points, per_intention, speed as f32)
            }
            None => Cow::Borrowed(prior_points.as_slice()),
        };
        distances.extend(reachable_lane_distances(
            graph,
            &f.frame,
            &own_prior,
            per_intention,
            budget_m,
            min_travel(speed, config.reach_brake as f64),
        ));
        if config.lambda_lane > 0.0 {
            lane_points.push(reachable_lane_points(
                graph,
                &f.frame,
                lane_point_budget(speed, config.reach_margin as f64),
            ));
        }
        features.push(f);
    }
    let b = features.len();
    let k = prior_points.len() / per_intention;
    let batch = batch_tensors(config, &features, device);
    let targets = TrainingTargets {
        future: Tensor::from_data(TensorData::new(future, [b, FUTURE_STEPS, 2]), device),
        future_valid: Tensor::from_data(TensorData::new(future_valid, [b, FUTURE_STEPS]), device),
        lane_distances: (k == config.k)
            .then(|| Tensor::from_data(TensorData::new(distances, [b, k]), device)),
        lane_points: (config.lambda_lane > 0.0).then(|| LanePoints::new(&lane_points, device)),
        agent_futures: Tensor::from_data(
            TensorData::new(agent_future, [b, a, FUTURE_STEPS, 2]),
            device,
        ),
        agent_futures_valid: Tensor::from_data(
            TensorData::new(agent_valid, [b, a, FUTURE_STEPS]),
            device,
        ),
    };
    Ok((batch, targets))
}

/// The learned model as a lampd predictor, on one lane graph. Targets it cannot
/// featurise get the lane-following prediction ([`AgentStatus::FallbackLane`]) where a
/// lane matches their pose, else the kinematic one ([`AgentStatus::FallbackKinematic`]).
pub struct LampPredictor {
    inner: ScenePredictor,
    map: Arc<LaneGraph>,
}

impl std::fmt::Debug for LampPredictor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LampPredictor")
            .field("model_id", &self.inner.model_id())
            .field("map", &self.map.stats())
            .finish()
    }
}

impl LampPredictor {
    /// The predictor of a loaded model on `map`; a scene-backbone model's map is cut into
    /// its pieces here ([`LaneGraph::prepare_pieces`]), so that the first scene does not
    /// pay for it.
    pub fn new(inner: ScenePredictor, map: Arc<LaneGraph>) -> LampPredictor {
        let config = inner.config();
        if config.backbone == crate::config::Backbone::Scene {
            map.prepare_pieces(config.n_points, config.polyline_spacing as f64);
        }
        LampPredictor { inner, map }
    }

    /// The model it serves.
    pub fn scene_predictor(&self) -> &ScenePredictor {
        &self.inner
    }

    /// The prediction of an agent the model could not featurise: lane following where a
    /// lane matches its pose, else kinematic.
    fn fallback(&self, scene: &Scene, index: usize) -> AgentPrediction {
        let agent = &scene.agents[index];
        if let Some(mut p) = lamp_predict::lane_following::predict_agent(&self.map, agent) {
            p.status = AgentStatus::FallbackLane;
            return p;
        }
        match lamp_predict::kinematic::predict_agent(agent) {
            Some(mut p) => {
                p.status = AgentStatus::FallbackKinematic;
                p
            }
            None => AgentPrediction::empty(agent.track_id, AgentStatus::NoValidHistory),
        }
    }
}

impl Predictor for LampPredictor {
    fn model_id(&self) -> &str {
        self.inner.model_id()
    }

    fn predict(
        &mut self,
        scene: &Scene,
        out: &mut Vec<AgentPrediction>,
    ) -> Result<(), PredictError> {
        let outcomes = self
            .inner
            .predict_targets(scene, self.map.as_ref())
            .map_err(|e| PredictError::Model {
                predictor: self.inner.model_id().to_string(),
                reason: e.to_string(),
            })?;
        for outcome in outcomes {
            match outcome {
                TargetOutcome::Predicted(p) => out.push(*p),
                TargetOutcome::NotFeaturised { index, .. } => out.push(self.fallback(scene, index)),
                // The model's output for this target alone was not finite: it fails
                // alone, the other targets keep their predictions.
                TargetOutcome::Failed { index, .. } => out.push(AgentPrediction::empty(
                    scene.agents[index].track_id,
                    AgentStatus::PredictorError,
                )),
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checkpoint;
    use crate::config::{ModelConfig, PathForm};
    use crate::features::{POSITION_SCALE, featurise_target};
    use crate::model::LampModel;
    use burn::prelude::Device;
    use lamp_shared::limits::HISTORY_STEPS;
    use lamp_shared::limits::STEP_SECONDS;
    use lamp_shared::{Agent, AgentState, AgentType};

    /// The lane graph seen only through `polylines_near`, so that the trait's default
    /// `polylines_near_points` answers.
    struct ThroughPolylinesNear<'a>(&'a LaneGraph);

    impl MapContext for ThroughPolylinesNear<'_> {
        fn polylines_near(
            &self,
            frame: &AgentFrame,
            radius: f32,
            max_polylines: usize,
            points_per_polyline: usize,
            spacing: f32,
        ) -> Vec<MapPolyline> {
            <LaneGraph as MapContext>::polylines_near(
                self.0,
                frame,
                radius,
                max_polylines,
                points_per_polyline,
                spacing,
            )
        }
    }

    #[test]
    fn the_lane_graphs_cut_pieces_are_the_ones_polylines_near_cuts() {
        let graph = LaneGraph::default_map();
        let lanes = graph.lanes();
        // Groups of points: one on a lane, several lanes apart, and one far off the map.
        let groups: Vec<Vec<[f32; 2]>> = (0..lanes.len())
            .step_by(11)
            .map(|i| {
                let p = lanes[i].point_at(lanes[i].length() / 2.0);
                let q = lanes[(i * 7 + 3) % lanes.len()].centerline[0];
                vec![
                    [p.x as f32, p.y as f32],
                    [q.x as f32 + 0.5, q.y as f32 - 1.5],
                ]
            })
            .chain([vec![[5.0e4, 5.0e4]]])
            .collect();
        let mut compared = 0;
        for at in &groups {
            let cut = graph.polylines_near_points(at, 60.0, 10, 2.0);
            let mut expected =
                ThroughPolylinesNear(&graph).polylines_near_points(at, 60.0, 10, 2.0);
            assert_eq!(cut.len(), expected.len(), "around {at:?}");
            // The same pieces, to float rounding of the world frame, in any order.
            for piece in &cut {
                let same =
                    |other: &MapPolyline| {
                        other.kind == piece.kind
                            && other.points.len() == piece.points.len()
                            && other.points.iter().zip(&piece.points).all(|(a, b)| {
                                (a[0] - b[0]).abs() < 1e-3 && (a[1] - b[1]).abs() < 1e-3
                            })
                    };
                let found = expected.iter().position(same);
                assert!(
                    found.is_some(),
                    "around {at:?}: a piece polylines_near does not cut"
                );
                expected.swap_remove(found.unwrap());
                compared += 1;
            }
        }
        assert!(compared > 100, "{compared}");
    }

    fn agent_on_lane(graph: &LaneGraph, lane: usize, track_id: u64) -> Agent {
        let l = &graph.lanes()[lane];
        let history = (0..HISTORY_STEPS)
            .map(|t| {
                let s = 1.0 + t as f64 * 0.2;
                let p = l.point_at(s.min(l.length()));
                let h = l.heading_at(s.min(l.length())) as f32;
                AgentState {
                    x: p.x as f32,
                    y: p.y as f32,
                    heading: h,
                    vx: 2.0 * h.cos(),
                    vy: 2.0 * h.sin(),
                    valid: true,
                }
            })
            .collect();
        Agent {
            track_id,
            agent_type: AgentType::Vehicle,
            predict: true,
            history,
        }
    }

    #[test]
    fn lane_graph_polylines_feed_the_features() {
        let graph = LaneGraph::default_map();
        let config = ModelConfig::lamp_s();
        let scene = Scene {
            agents: vec![agent_on_lane(&graph, 0, 1), agent_on_lane(&graph, 3, 2)],
            ..Scene::default()
        };
        let f = featurise_target(&config, &scene, 0, &graph).unwrap();
        let polylines = f.map_valid.iter().filter(|v| **v).count();
        assert!(polylines > 0);
        // The target drives along its lane: a polyline point lies near the origin.
        let near_origin = f
            .map
            .chunks(crate::config::MAP_POINT_FEATURES)
            .zip(&f.map_point_valid)
            .filter(|(_, v)| **v)
            .any(|(p, _)| p[0].abs() < 0.2 && p[1].abs() < 0.2);
        assert!(near_origin);
    }

    #[test]
    fn lane_distances_are_small_on_the_lane_and_large_off_it() {
        let graph = LaneGraph::default_map();
        let agent = agent_on_lane(&graph, 0, 1);
        let (_, last) = agent.last_valid().unwrap();
        let frame = AgentFrame::of_state(last);
        let d =
            reachable_lane_distances(&graph, &frame, &[[0.0, 0.0], [0.0, 500.0]], 1, 100.0, 0.0);
        assert!(d[0] < 0.5, "{d:?}");
        assert!(d[1] > 10.0 && d[1] <= MAX_LANE_DISTANCE_M, "{d:?}");
        // Judged by two points, an intention is as far as its farther point.
        let both =
            reachable_lane_distances(&graph, &frame, &[[0.0, 500.0], [0.0, 0.0]], 2, 100.0, 0.0);
        assert_eq!(both, vec![d[1]]);
        assert!(d[0] < 0.5, "{d:?}");
        assert!(d[1] > 10.0 && d[1] <= MAX_LANE_DISTANCE_M, "{d:?}");
    }

    #[test]
    fn reachable_lane_points_start_at_the_agent_and_stay_within_the_budget() {
        let graph = LaneGraph::default_map();
        let agent = agent_on_lane(&graph, 0, 1);
        let (_, last) = agent.last_valid().unwrap();
        let frame = AgentFrame::of_state(last);
        let points = reachable_lane_points(&graph, &frame, 40.0);
        assert!(
            points.len() > 10 && points.len() <= MAX_LANE_POINTS,
            "{}",
            points.len()
        );
        // A point of the agent's own lane lies at the agent, and none lies farther than
        // the budget along the lanes (straight-line distance is never longer).
        assert!(points.iter().any(|p| p[0].hypot(p[1]) < 1.5), "{points:?}");
        for p in &points {
            assert!(
                p[0].hypot(p[1]) <= 40.0 + LANE_POINT_SPACING_M as f32,
                "{p:?}"
            );
            assert!(p[2] > 1.0 && p[2] < 5.0, "radius {p:?}");
        }
        // Off the map: no reachable lane, no point.
        let far = AgentFrame::new(50_000.0, 0.0, 0.0);
        assert!(reachable_lane_points(&graph, &far, 40.0).is_empty());
    }

    /// A path of 60 points from the origin along the agent frame's x axis at `speed`
    /// m/s, curving with `curvature` (1/m).
    fn arc(speed: f32, curvature: f32) -> Vec<[f32; 2]> {
        let (mut x, mut y, mut h) = (0.0f32, 0.0f32, 0.0f32);
        (0..FUTURE_STEPS)
            .map(|_| {
                let step = speed * STEP_SECONDS;
                x += step * h.cos();
                y += step * h.sin();
                h += step * curvature;
                [x, y]
            })
            .collect()
    }

    fn unscaled(flat: &[f32]) -> Vec<[f32; 2]> {
        flat.chunks(2)
            .map(|p| [p[0] / POSITION_SCALE, p[1] / POSITION_SCALE])
            .collect()
    }

    #[test]
    fn aligned_intentions_follow_reachable_lanes_at_their_own_speed() {
        let graph = LaneGraph::default_map();
        let agent = agent_on_lane(&graph, 0, 1);
        let (_, last) = agent.last_valid().unwrap();
        let frame = AgentFrame::of_state(last);
        let reachable = graph.reachable_lanes(&frame_pose(&frame), 200.0);
        // A slightly bending path at 5 m/s, one turning back on itself, one standing.
        let bending = arc(5.0, 0.004);
        let u_turn = arc(5.0, 0.2);
        let standing = vec![[0.02f32, 0.01]; FUTURE_STEPS];
        let paths =
            SharedIntentions::new([bending.clone(), u_turn.clone(), standing.clone()].concat());
        let intentions = lane_aligned_intentions(&graph, &frame, AgentType::Vehicle, &paths);
        let aligned = intentions.paths.clone();
        assert_eq!(aligned.len(), 3 * FUTURE_STEPS * 2);
        let aligned = unscaled(&aligned);
        let (bent, turned, stood) = (
            &aligned[..FUTURE_STEPS],
            &aligned[FUTURE_STEPS..2 * FUTURE_STEPS],
            &aligned[2 * FUTURE_STEPS..],
        );
        // The bending path now lies on the lanes, and travels as far as it did.
        let worst_before = bending
            .iter()
            .map(|p| reachable.distance_to(&to_point(frame.to_world(*p))))
            .fold(0.0, f64::max);
        let worst_after = bent
            .iter()
            .map(|p| reachable.distance_to(&to_point(frame.to_world(*p))))
            .fold(0.0, f64::max);
        assert!(worst_after < 0.5, "{worst_after} (before {worst_before})");
        assert!(
            (crate::features::travelled(bent)[FUTURE_STEPS - 1]
                - crate::features::travelled(&bending)[FUTURE_STEPS - 1])
                .abs()
                < 1.0
        );
        // The U-turn fits no route, and the standing path needs none: both unchanged.
        for (kept, original) in [(turned, &u_turn), (stood, &standing)] {
            for (a, b) in kept.iter().zip(original) {
                assert!((a[0] - b[0]).abs() < 1e-3 && (a[1] - b[1]).abs() < 1e-3);
            }
        }
        // Only the U-turn is off the routes: the standing path keeps to its lane.
        assert_eq!(intentions.on_route, [true, false, true]);
        // A pedestrian does not drive on lanes: every path stays, none on a route.
        let walking = lane_aligned_intentions(&graph, &frame, AgentType::Pedestrian, &paths);
        let walker = unscaled(&walking.paths);
        assert!((walker[FUTURE_STEPS - 1][1] - bending[FUTURE_STEPS - 1][1]).abs() < 1e-3);
        assert_eq!(walking.on_route, [false; 3]);
        // Off the map: no lane, every path stays, none on a route.
        let far = AgentFrame::new(50_000.0, 0.0, 0.0);
        let off_map = lane_aligned_intentions(&graph, &far, AgentType::Vehicle, &paths);
        let off = unscaled(&off_map.paths);
        assert!((off[FUTURE_STEPS - 1][1] - bending[FUTURE_STEPS - 1][1]).abs() < 1e-3);
        assert_eq!(off_map.on_route, [false; 3]);
        // A selection carries its intentions' flags, in its order.
        let picked = lane_aligned_selection(&graph, &frame, AgentType::Vehicle, &paths, &[1, 0]);
        assert_eq!(picked.on_route, [false, true]);
        assert_eq!(intentions.subset(&[2, 1]).on_route, [true, false]);
    }

    #[test]
    fn a_selection_is_aligned_exactly_as_those_intentions_among_all_of_them() {
        let graph = LaneGraph::default_map();
        let agent = agent_on_lane(&graph, 0, 1);
        let (_, last) = agent.last_valid().unwrap();
        let frame = AgentFrame::of_state(last);
        // Short and long paths, straight and bending: the routes reach as far as the
        // longest of them whichever are selected.
        let mut paths = Vec::new();
        for speed in [1.5f32, 4.0, 9.0, 16.0, 30.0] {
            for curvature in [0.0f32, 0.01, -0.02] {
                paths.extend(arc(speed, curvature));
            }
        }
        let shared = SharedIntentions::new(paths);
        let all = lane_aligned_intentions(&graph, &frame, AgentType::Vehicle, &shared);
        for which in [vec![0usize, 1, 2], vec![4, 0], vec![14, 3], vec![2]] {
            let selected =
                lane_aligned_selection(&graph, &frame, AgentType::Vehicle, &shared, &which);
            assert!(selected == all.subset(&which), "{which:?}");
        }
    }

    fn to_point(p: [f32; 2]) -> Point2<f64> {
        Point2::new(p[0] as f64, p[1] as f64)
    }

    #[test]
    fn a_model_with_aligned_intentions_decodes_each_target_from_its_own_paths() {
        for form in [PathForm::KinematicResidual, PathForm::Frenet] {
            decodes_each_target_from_its_own_paths(form);
        }
    }

    fn decodes_each_target_from_its_own_paths(form: PathForm) {
        let graph = Arc::new(LaneGraph::default_map());
        let device = Device::flex();
        let mut config = ModelConfig::lamp_s();
        config.align_intentions = true;
        config.path_form = form;
        config.validate().unwrap();
        let model = LampModel::new(&config, &device);
        let scene = Scene {
            agents: vec![agent_on_lane(&graph, 0, 1), agent_on_lane(&graph, 3, 2)],
            ..Scene::default()
        };
        let paths = SharedIntentions::new(intention_path_points(&model));
        let mut features = Vec::new();
        for index in 0..2 {
            let mut f = featurise_target(&config, &scene, index, graph.as_ref()).unwrap();
            f.intentions = Some(lane_aligned_intentions(
                &graph,
                &f.frame,
                AgentType::Vehicle,
                &paths,
            ));
            features.push(f);
        }
        let batch = batch_tensors(&config, &features, &device);
        let own = batch
            .intentions
            .as_ref()
            .expect("aligned intentions in the batch")
            .paths
            .clone();
        assert_eq!(own.dims(), [2, config.k, FUTURE_STEPS, 2]);
        let out = model.forward(&batch);
        // The decoder starts from the target's own path of each selected intention.
        let selected = out.selected.into_data().iter::<i64>().collect::<Vec<i64>>();
        let starts = out.intention_paths.into_data().try_to_vec::<f32>().unwrap();
        let own = own.into_data().try_to_vec::<f32>().unwrap();
        let l = config.l;
        for b in 0..2 {
            for j in 0..l {
                let k = selected[b * l + j] as usize;
                let at = |t: usize| ((b * l + j) * FUTURE_STEPS + t) * 2;
                let own_at = |t: usize| ((b * config.k + k) * FUTURE_STEPS + t) * 2;
                for t in [0, FUTURE_STEPS - 1] {
                    assert_eq!(starts[at(t)], own[own_at(t)]);
                    assert_eq!(starts[at(t) + 1], own[own_at(t) + 1]);
                }
            }
        }
        // Served, the same config predicts through the lane graph.
        let bytes = checkpoint::to_bytes(model).unwrap();
        let inner = ScenePredictor::from_checkpoint_bytes(&config, &bytes, device).unwrap();
        let mut predictor = LampPredictor::new(inner, graph);
        let mut predicted = Vec::new();
        predictor.predict(&scene, &mut predicted).unwrap();
        assert_eq!(predicted.len(), 2);
        assert!(predicted.iter().all(|p| p.status == AgentStatus::Ok));
        assert!(
            predicted
                .iter()
                .flat_map(|p| p.modes.iter().flatten())
                .all(|q| q[0].is_finite() && q[1].is_finite())
        );
    }

    #[test]
    fn off_map_agents_get_the_kinematic_fallback_and_on_map_ones_the_model() {
        let graph = Arc::new(LaneGraph::default_map());
        let device = Device::flex();
        let config = ModelConfig::lamp_s();
        let bytes = checkpoint::to_bytes(LampModel::new(&config, &device)).unwrap();
        let inner = ScenePredictor::from_checkpoint_bytes(&config, &bytes, device).unwrap();
        let mut predictor = LampPredictor::new(inner, graph.clone());
        let mut far = agent_on_lane(&graph, 0, 9);
        for s in &mut far.history {
            s.x += 50_000.0;
        }
        let mut ignored = agent_on_lane(&graph, 2, 5);
        ignored.predict = false;
        let scene = Scene {
            agents: vec![agent_on_lane(&graph, 0, 1), far, ignored],
            ..Scene::default()
        };
        let mut out = Vec::new();
        predictor.predict(&scene, &mut out).unwrap();
        assert_eq!(out.len(), 2);
        assert_eq!((out[0].track_id, out[0].status), (1, AgentStatus::Ok));
        assert_eq!(
            (out[1].track_id, out[1].status),
            (9, AgentStatus::FallbackKinematic)
        );
        for p in &out {
            assert!((p.probs.iter().sum::<f32>() - 1.0).abs() < 1e-4);
        }
        assert_eq!(predictor.model_id(), checkpoint::model_id(&config, &bytes));
    }

    #[test]
    fn the_default_checkpoint_predicts_the_same_twice_and_after_a_fresh_load() {
        let graph = Arc::new(LaneGraph::default_map());
        let scene = Scene {
            agents: (0..6)
                .map(|i| agent_on_lane(&graph, i * 3, i as u64))
                .collect(),
            ..Scene::default()
        };
        let mut served = LampPredictor::new(ScenePredictor::default_flex().unwrap(), graph.clone());
        let (mut first, mut second, mut reloaded) = (Vec::new(), Vec::new(), Vec::new());
        served.predict(&scene, &mut first).unwrap();
        served.predict(&scene, &mut second).unwrap();
        let bytes = checkpoint::default_checkpoint_bytes().to_vec();
        let fresh =
            ScenePredictor::from_checkpoint_bytes(&ModelConfig::lamp_s(), &bytes, Device::flex());
        let mut fresh = LampPredictor::new(fresh.unwrap(), graph);
        fresh.predict(&scene, &mut reloaded).unwrap();
        assert_eq!(first.len(), 6);
        assert!(first.iter().all(|p| p.status == AgentStatus::Ok));
        assert_eq!(first, second);
        assert_eq!(first, reloaded);
        assert_eq!(served.model_id(), fresh.model_id());
        assert!(served.model_id().starts_with("lamp-s@"));
        // Passes of at most 4 targets (6 here: 4 + 2) give the same predictions.
        let chunked = ScenePredictor::default_flex().unwrap().with_max_batch(4);
        let mut chunked = LampPredictor::new(chunked, Arc::new(LaneGraph::default_map()));
        let mut in_passes = Vec::new();
        chunked.predict(&scene, &mut in_passes).unwrap();
        assert_eq!(in_passes.len(), first.len());
        for (a, b) in first.iter().zip(&in_passes) {
            assert_eq!((a.track_id, a.status), (b.track_id, b.status));
            for (pa, pb) in a.probs.iter().zip(&b.probs) {
                assert!((pa - pb).abs() < 1e-4, "{pa} vs {pb}");
            }
            for (ma, mb) in a.modes.iter().zip(&b.modes) {
                for (qa, qb) in ma.iter().zip(mb) {
                    assert!((qa[0] - qb[0]).abs() < 1e-3 && (qa[1] - qb[1]).abs() < 1e-3);
                }
            }
        }
    }

    #[test]
    fn a_training_batch_from_the_lane_graph_trains_one_step() {
        let graph = LaneGraph::default_map();
        let device = Device::flex().autodiff();
        let config = ModelConfig::lamp_s();
        let model = LampModel::new(&config, &device);
        let agents: Vec<Agent> = (0..3)
            .map(|i| agent_on_lane(&graph, i * 2, i as u64))
            .collect();
        // Ground truth: each agent continues 2 m/s along its heading.
        let futures: Vec<AgentFuture> = agents
            .iter()
            .map(|a| {
                let (_, s) = a.last_valid().unwrap();
                let mut points = [[0.0; 2]; FUTURE_STEPS];
                for (t, p) in points.iter_mut().enumerate() {
                    let d = 0.2 * (t + 1) as f32;
                    *p = [s.x + d * s.heading.cos(), s.y + d * s.heading.sin()];
                }
                AgentFuture {
                    track_id: a.track_id,
                    points,
                    valid: [true; FUTURE_STEPS],
                }
            })
            .collect();
        let scene = Scene {
            agents,
            ..Scene::default()
        };
        let (batch, targets) =
            training_batch(&model, &graph, &scene, &futures, &[0, 2], 80.0, &device).unwrap();
        assert_eq!(targets.future.dims(), [2, FUTURE_STEPS, 2]);
        assert_eq!(
            targets.lane_distances.as_ref().map(|d| d.dims()),
            Some([2, config.k])
        );
        assert_eq!(
            targets.agent_futures.dims(),
            [2, config.n_agents_ctx, FUTURE_STEPS, 2]
        );
        // The target's own future in its frame runs along +x.
        let gt = targets
            .future
            .clone()
            .into_data()
            .iter::<f32>()
            .collect::<Vec<f32>>();
        assert!(
            (gt[2 * 59] - 12.0).abs() < 1e-2 && gt[2 * 59 + 1].abs() < 1e-2,
            "{}",
            gt[118]
        );
        let loss = crate::loss::stage2_loss(&model, &batch, &targets);
        assert!(loss.total.clone().into_scalar::<f32>().is_finite());
        let grads = loss.total.backward();
        assert!(model.query_proj.weight.val().grad(&grads).is_some());
    }
}
