//! Features: what the model sees of one target agent, built from a checked
//! [`lamp_shared::Scene`] and a map, in the target's [`AgentFrame`]; the same code path for
//! training, evaluation and serving.
//!
//! Per target, slot 0 of the agents is the target itself, then up to `n_agents_ctx - 1`
//! neighbours by distance (within `agent_radius`), each with its 50 history steps:
//! x, y, cos h, sin h, vx, vy (agent frame, positions and velocities scaled by
//! [`POSITION_SCALE`]), valid, time, is-target, and the agent type one-hot (16 values).
//! Up to `n_polylines` map polylines of `n_points` points come from a [`MapContext`], each
//! point: x, y (scaled), unit direction, and the polyline kind one-hot (8 values).
//! Validity masks say which steps, points, agents and polylines are real.

use std::borrow::Cow;

use burn::prelude::*;
use lamp_shared::limits::{FUTURE_STEPS, HISTORY_STEPS, STEP_SECONDS};
use lamp_shared::{Agent, AgentType, Scene};

use crate::config::{AGENT_STEP_FEATURES, MAP_POINT_FEATURES, ModelConfig};
use crate::frame::AgentFrame;

/// Scale applied to positions and velocities (metres, m/s) before they enter the model.
pub const POSITION_SCALE: f32 = 0.05;

/// What a map polyline traces.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PolylineKind {
    /// A lane centerline, in driving direction.
    LaneCenterline = 0,
    /// A lane boundary (painted line or road edge).
    LaneBoundary = 1,
    /// A pedestrian crossing.
    Crosswalk = 2,
    /// Anything else drawn on the map.
    Other = 3,
}

/// Number of [`PolylineKind`]s (the width of its one-hot).
pub const POLYLINE_KINDS: usize = 4;

/// One resampled piece of a map polyline, in the frame it was asked for.
#[derive(Debug, Clone, PartialEq)]
pub struct MapPolyline {
    /// Points, at most `points_per_polyline`, at the asked spacing (metres).
    pub points: Vec<[f32; 2]>,
    /// What the polyline traces.
    pub kind: PolylineKind,
}

/// A map that can give the polylines near a pose (lamp-map's lane graph, or a plain
/// polyline set).
pub trait MapContext {
    /// Up to `max_polylines` pieces of `points_per_polyline` points at `spacing` metres,
    /// within `radius` metres of the frame's origin, nearest first, in the frame `frame`.
    fn polylines_near(
        &self,
        frame: &AgentFrame,
        radius: f32,
        max_polylines: usize,
        points_per_polyline: usize,
        spacing: f32,
    ) -> Vec<MapPolyline>;

    /// Every piece of `points_per_polyline` points at `spacing` metres that has a point
    /// within `radius` metres of one of the points `at`, in the world frame: what the
    /// scene backbone reads of the map ([`crate::scene::featurise_scene`]).
    ///
    /// The default asks [`MapContext::polylines_near`] once, around the points' centre and
    /// wide enough to reach them all, and keeps the pieces near one of them. lamp-map's
    /// lane graph cuts its lanes into pieces once and looks them up in a spatial index
    /// ([`lamp_map::LaneGraph::pieces_near`]), so the map's share of a scene's features is
    /// not cut again scene after scene.
    fn polylines_near_points(
        &self,
        at: &[[f32; 2]],
        radius: f32,
        points_per_polyline: usize,
        spacing: f32,
    ) -> Vec<MapPolyline> {
        if at.is_empty() {
            return Vec::new();
        }
        let n = at.len() as f32;
        let centre = [
            at.iter().map(|p| p[0]).sum::<f32>() / n,
            at.iter().map(|p| p[1]).sum::<f32>() / n,
        ];
        let spread = at
            .iter()
            .map(|p| (p[0] - centre[0]).hypot(p[1] - centre[1]))
            .fold(0.0f32, f32::max);
        let frame = AgentFrame::new(centre[0], centre[1], 0.0);
        // A piece's points lie within its length of its middle point: pieces whose middle
        // is farther than that from every point are skipped unmeasured.
        let reach = radius + points_per_polyline as f32 * spacing;
        let mut out = Vec::new();
        for piece in self.polylines_near(
            &frame,
            spread + radius,
            usize::MAX,
            points_per_polyline,
            spacing,
        ) {
            if piece.points.is_empty() {
                continue;
            }
            let points: Vec<[f32; 2]> = piece.points.iter().map(|p| frame.to_world(*p)).collect();
            let mid = points[points.len() / 2];
            let near = at.iter().any(|t| {
                (mid[0] - t[0]).powi(2) + (mid[1] - t[1]).powi(2) <= reach * reach
                    && points
                        .iter()
                        .any(|q| (q[0] - t[0]).powi(2) + (q[1] - t[1]).powi(2) <= radius * radius)
            });
            if near {
                out.push(MapPolyline {
                    points,
                    kind: piece.kind,
                });
            }
        }
        out
    }

    /// The model's intentions `shared` aligned to the lanes an agent of type `agent_type`
    /// at the frame's pose can reach, where the map has lanes; `None` (the default): it
    /// has none, and the intentions keep their paths ([`SharedIntentions::unaligned`]).
    fn lane_aligned_intentions(
        &self,
        frame: &AgentFrame,
        agent_type: AgentType,
        shared: &SharedIntentions,
    ) -> Option<TargetIntentions> {
        let _ = (frame, agent_type, shared);
        None
    }

    /// The intentions `which` (indices into `shared`, in that order) of
    /// [`MapContext::lane_aligned_intentions`], each aligned exactly as there: what the
    /// decoder reads of a target whose selector kept them. The default aligns them all
    /// and keeps those; maps that align each intention on its own align only those.
    fn lane_aligned_selection(
        &self,
        frame: &AgentFrame,
        agent_type: AgentType,
        shared: &SharedIntentions,
        which: &[usize],
    ) -> Option<TargetIntentions> {
        self.lane_aligned_intentions(frame, agent_type, shared)
            .map(|all| all.subset(which))
    }

    /// The lane-following prediction of `agent` (world frame), where the map has lanes
    /// and one matches its pose: what a model config's `lane_following_weight` mixes into
    /// the model's modes. `None` (the default): the map has no lanes.
    fn lane_following(&self, agent: &Agent) -> Option<lamp_shared::AgentPrediction> {
        let _ = agent;
        None
    }
}

/// Points of each intention's reference line ([`TargetIntentions::reference`]).
pub const REFERENCE_POINTS: usize = 128;

/// Spacing of the points of a reference line along it, metres (128 points: 254 m, more
/// than 6 s at 40 m/s).
pub const REFERENCE_SPACING_M: f32 = 2.0;

/// One target's own intentions where the config aligns them to lanes: for each of the K
/// intentions, its path and the same path as a reference line, a travel along it and a
/// lateral offset from it (the Frenet form that [`crate::config::PathForm::Frenet`] modes
/// refine). All scaled (metres times [`POSITION_SCALE`]), agent frame.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TargetIntentions {
    /// `[K, 60, 2]`: the path the decoder starts from.
    pub paths: Vec<f32>,
    /// `[K, REFERENCE_POINTS, 2]`: the line the path follows (a route's centerline, or
    /// the intention's own path), a point every [`REFERENCE_SPACING_M`] from its start,
    /// straight on past its end.
    pub reference: Vec<f32>,
    /// `[K, 60]`: the distance travelled along the reference line at each step.
    pub travel: Vec<f32>,
    /// `[K, 60]`: the offset from the reference line at each step (left positive).
    pub lateral: Vec<f32>,
    /// `[K]`: whether the intention keeps to the lanes the target can reach: it was
    /// aligned to a reachable route, or it barely moves (under a metre, for a target
    /// with routes). False for one that keeps a path of its own that fits no route.
    pub on_route: Vec<bool>,
}

impl TargetIntentions {
    /// The intentions of `paths` (K paths of 60 points, agent frame, metres) as they are:
    /// each its own reference line, no lateral offset.
    pub fn unaligned(paths: &[[f32; 2]]) -> TargetIntentions {
        let mut out = TargetIntentions::default();
        for path in paths.chunks_exact(FUTURE_STEPS) {
            if let Ok(path) = path.try_into() {
                out.push_unaligned(path);
            }
        }
        out
    }

    /// Adds an intention that keeps its path `path` (60 points, agent frame, metres).
    pub fn push_unaligned(&mut self, path: &[[f32; 2]; FUTURE_STEPS]) {
        let travel = travelled(path);
        // The path resampled along its length, straight on past its end (along the
        // agent's heading where it barely moves).
        let mut direction = [1.0f32, 0.0];
        let mut previous = [0.0f32; 2];
        for p in path {
            let (dx, dy) = (p[0] - previous[0], p[1] - previous[1]);
            let d = crate::fast_math::length(dx, dy);
            if d > 1e-3 {
                direction = [dx / d, dy / d];
            }
            previous = *p;
        }
        let end = path[FUTURE_STEPS - 1];
        let length = travel[FUTURE_STEPS - 1];
        let mut segment = 0;
        let mut reference = Vec::with_capacity(REFERENCE_POINTS);
        for j in 0..REFERENCE_POINTS {
            let s = j as f32 * REFERENCE_SPACING_M;
            reference.push(if s >= length {
                let beyond = s - length;
                [
                    end[0] + direction[0] * beyond,
                    end[1] + direction[1] * beyond,
                ]
            } else {
                while segment + 1 < FUTURE_STEPS && travel[segment] < s {
                    segment += 1;
                }
                let (a, sa) = if segment == 0 {
                    ([0.0, 0.0], 0.0)
                } else {
                    (path[segment - 1], travel[segment - 1])
                };
                let b = path[segment];
                let span = travel[segment] - sa;
                let f = if span > 1e-6 { (s - sa) / span } else { 0.0 };
                [a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f]
            });
        }
        self.push_line(&reference, path, &travel, &[0.0; FUTURE_STEPS]);
        self.on_route.push(false);
    }

    /// Adds an intention that follows a line: `reference` its points every
    /// [`REFERENCE_SPACING_M`] from its start (agent frame, metres; the first
    /// [`REFERENCE_POINTS`] are kept, the last repeated if it has fewer), `path` the
    /// intention's path on it (60 points, metres), driven `travel` metres along it with
    /// offsets `lateral` (metres). The line is a reachable route's: the intention is
    /// on a route.
    pub fn push_along(
        &mut self,
        reference: &[[f32; 2]],
        path: &[[f32; 2]; FUTURE_STEPS],
        travel: &[f32; FUTURE_STEPS],
        lateral: &[f32; FUTURE_STEPS],
    ) {
        self.push_line(reference, path, travel, lateral);
        self.on_route.push(true);
    }

    /// [`TargetIntentions::push_along`] without its `on_route` flag.
    fn push_line(
        &mut self,
        reference: &[[f32; 2]],
        path: &[[f32; 2]; FUTURE_STEPS],
        travel: &[f32; FUTURE_STEPS],
        lateral: &[f32; FUTURE_STEPS],
    ) {
        let last = reference.last().copied().unwrap_or([0.0, 0.0]);
        let kept = reference.len().min(REFERENCE_POINTS);
        self.reference.reserve(REFERENCE_POINTS * 2);
        self.reference.extend(
            reference[..kept]
                .iter()
                .chain(std::iter::repeat_n(&last, REFERENCE_POINTS - kept))
                .flat_map(|q| [q[0] * POSITION_SCALE, q[1] * POSITION_SCALE]),
        );
        self.paths.extend(
            path.iter()
                .flat_map(|p| [p[0] * POSITION_SCALE, p[1] * POSITION_SCALE]),
        );
        self.travel
            .extend(travel.iter().map(|s| s * POSITION_SCALE));
        self.lateral
            .extend(lateral.iter().map(|d| d * POSITION_SCALE));
    }

    /// Adds a copy of intention `k` of `from` (nothing when it has no such intention).
    pub fn push_copy(&mut self, from: &TargetIntentions, k: usize) {
        let steps = k * FUTURE_STEPS..(k + 1) * FUTURE_STEPS;
        let reference = k * REFERENCE_POINTS * 2..(k + 1) * REFERENCE_POINTS * 2;
        let points = steps.start * 2..steps.end * 2;
        if let (Some(p), Some(r), Some(t), Some(d), Some(&o)) = (
            from.paths.get(points),
            from.reference.get(reference),
            from.travel.get(steps.clone()),
            from.lateral.get(steps),
            from.on_route.get(k),
        ) {
            self.paths.extend_from_slice(p);
            self.reference.extend_from_slice(r);
            self.travel.extend_from_slice(t);
            self.lateral.extend_from_slice(d);
            self.on_route.push(o);
        }
    }

    /// Copies of the intentions `which`, in that order (indices it does not hold are
    /// left out).
    pub fn subset(&self, which: &[usize]) -> TargetIntentions {
        let mut out = TargetIntentions {
            paths: Vec::with_capacity(which.len() * FUTURE_STEPS * 2),
            reference: Vec::with_capacity(which.len() * REFERENCE_POINTS * 2),
            travel: Vec::with_capacity(which.len() * FUTURE_STEPS),
            lateral: Vec::with_capacity(which.len() * FUTURE_STEPS),
            on_route: Vec::with_capacity(which.len()),
        };
        for &k in which {
            out.push_copy(self, k);
        }
        out
    }

    /// How many intentions it holds.
    pub fn len(&self) -> usize {
        self.travel.len() / FUTURE_STEPS
    }

    /// Whether it holds none.
    pub fn is_empty(&self) -> bool {
        self.travel.is_empty()
    }
}

/// The model's K intention paths, the same for every target before alignment: built once
/// per model (serving) or per training stage, not per target. Where the config matches
/// them to each target's speed ([`crate::config::ModelConfig::match_speed`]),
/// [`SharedIntentions::for_speed`] gives a target its own scaled copy.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SharedIntentions {
    /// K paths of 60 points, agent frame, metres, path by path.
    pub paths: Vec<[f32; 2]>,
    /// The same paths as intentions that keep them ([`TargetIntentions::unaligned`]),
    /// built once for the shared paths; `None` for a target's own scaled copy
    /// ([`SharedIntentions::for_speed`]), which builds only those it is asked for.
    unaligned: Option<TargetIntentions>,
    /// The distance travelled along each path at each of its points ([`travelled`]),
    /// metres: what lane alignment reads of every path, kept so that it is not computed
    /// again for every target (a scaled copy scales it with its path).
    travels: Vec<[f32; FUTURE_STEPS]>,
    /// Each path's own speed over its first second (m/s), where the paths are matched to
    /// each target's speed; `None`: every target gets the paths as they are.
    start_speeds: Option<Vec<f32>>,
}

/// Speed (m/s) added to both speeds of [`speed_match_factor`]'s ratio, so that a path or
/// an agent that barely moves does not make the factor explode or vanish.
pub const SPEED_MATCH_SOFTENING_MPS: f32 = 1.0;

/// Largest factor (and the inverse of the smallest) by which [`speed_match_factor`]
/// scales a path.
pub const SPEED_MATCH_MAX_FACTOR: f32 = 4.0;

/// The factor by which an intention path whose own speed over its first second is
/// `path_speed` (m/s) is scaled for an agent moving at `agent_speed` (m/s):
/// `(agent + c) / (path + c)` with c = [`SPEED_MATCH_SOFTENING_MPS`], within
/// [1 / [`SPEED_MATCH_MAX_FACTOR`], [`SPEED_MATCH_MAX_FACTOR`]]. A path that starts at
/// the agent's speed keeps its shape; a standing one stays standing; one that keeps a
/// constant speed, scaled, keeps the agent's. Non-finite speeds give 1.
pub fn speed_match_factor(agent_speed: f32, path_speed: f32) -> f32 {
    if !(agent_speed.is_finite() && path_speed.is_finite()) {
        return 1.0;
    }
    let c = SPEED_MATCH_SOFTENING_MPS;
    let f = (agent_speed.max(0.0) + c) / (path_speed.max(0.0) + c);
    if f.is_finite() {
        f.clamp(1.0 / SPEED_MATCH_MAX_FACTOR, SPEED_MATCH_MAX_FACTOR)
    } else {
        1.0
    }
}

/// Future step at the end of a path's first second (the speed [`speed_match_factor`]
/// reads off it).
const FIRST_SECOND_STEP: usize = 9;

impl SharedIntentions {
    /// The intentions of `paths` (K paths of 60 points, agent frame, metres).
    pub fn new(paths: Vec<[f32; 2]>) -> SharedIntentions {
        let unaligned = Some(TargetIntentions::unaligned(&paths));
        let travels = paths.chunks_exact(FUTURE_STEPS).map(travelled).collect();
        SharedIntentions {
            paths,
            unaligned,
            travels,
            start_speeds: None,
        }
    }

    /// The distance travelled along each path at each of its 60 points, metres.
    pub fn travels(&self) -> &[[f32; FUTURE_STEPS]] {
        &self.travels
    }

    /// Every path as an intention that keeps it ([`TargetIntentions::unaligned`]).
    pub fn unaligned(&self) -> TargetIntentions {
        match &self.unaligned {
            Some(all) => all.clone(),
            None => TargetIntentions::unaligned(&self.paths),
        }
    }

    /// The paths `which` (indices, in that order) as intentions that keep them.
    pub fn unaligned_subset(&self, which: &[usize]) -> TargetIntentions {
        let mut out = TargetIntentions::default();
        for &k in which {
            self.push_unaligned(&mut out, k);
        }
        out
    }

    /// Adds path `k` to `out` as an intention that keeps it (nothing where there is no
    /// path `k`).
    pub fn push_unaligned(&self, out: &mut TargetIntentions, k: usize) {
        match &self.unaligned {
            Some(all) => out.push_copy(all, k),
            None => {
                let steps = k * FUTURE_STEPS..(k + 1) * FUTURE_STEPS;
                if let Some(Ok(path)) = self
                    .paths
                    .get(steps)
                    .map(<&[[f32; 2]; FUTURE_STEPS]>::try_from)
                {
                    out.push_unaligned(path);
                }
            }
        }
    }

    /// The intentions of `paths`, matched to each target's speed by
    /// [`SharedIntentions::for_speed`] where `match_speed` (the config's
    /// [`crate::config::ModelConfig::match_speed`]).
    pub fn for_config(paths: Vec<[f32; 2]>, match_speed: bool) -> SharedIntentions {
        let mut shared = SharedIntentions::new(paths);
        if match_speed {
            let first = (FIRST_SECOND_STEP + 1) as f32 * STEP_SECONDS;
            shared.start_speeds = Some(
                shared
                    .travels
                    .iter()
                    .map(|t| t[FIRST_SECOND_STEP] / first)
                    .collect(),
            );
        }
        shared
    }

    /// Each intention's scale factor for an agent moving at `speed` (m/s), where the
    /// intentions are matched to the target's speed ([`speed_match_factor`]); `None`
    /// where they are not.
    pub fn speed_factors(&self, speed: f32) -> Option<Vec<f32>> {
        self.start_speeds.as_ref().map(|starts| {
            starts
                .iter()
                .map(|&u| speed_match_factor(speed, u))
                .collect()
        })
    }

    /// The intentions a target moving at `speed` (m/s) starts from: these, or where they
    /// are matched to the target's speed, each path scaled by its
    /// [`SharedIntentions::speed_factors`] (about the agent, its origin).
    pub fn for_speed(&self, speed: f32) -> Cow<'_, SharedIntentions> {
        let Some(factors) = self.speed_factors(speed) else {
            return Cow::Borrowed(self);
        };
        // Scaled about the agent, a path travels its factor times as far.
        let travels = self
            .travels
            .iter()
            .zip(factors.iter().chain(std::iter::repeat(&1.0)))
            .map(|(t, &f)| t.map(|s| s * f))
            .collect();
        Cow::Owned(SharedIntentions {
            paths: scaled(&self.paths, FUTURE_STEPS, &factors),
            unaligned: None,
            travels,
            start_speeds: None,
        })
    }

    /// `prior_points` (`per_intention` points of each intention, as
    /// [`crate::loss::intention_prior_points`] gives them) for a target moving at `speed`:
    /// scaled as [`SharedIntentions::for_speed`] scales the paths they lie on.
    pub fn prior_points_for_speed<'a>(
        &self,
        prior_points: &'a [[f32; 2]],
        per_intention: usize,
        speed: f32,
    ) -> Cow<'a, [[f32; 2]]> {
        let Some(factors) = self.speed_factors(speed) else {
            return Cow::Borrowed(prior_points);
        };
        Cow::Owned(scaled(prior_points, per_intention, &factors))
    }
}

/// `points`, `per_intention` of each intention, each intention's scaled about the origin
/// by its factor in `factors` (1 past their end).
fn scaled(points: &[[f32; 2]], per_intention: usize, factors: &[f32]) -> Vec<[f32; 2]> {
    // One allocation of the final size (a collected `flat_map` grows by doubling).
    let mut out = Vec::with_capacity(points.len());
    for (points, &f) in points
        .chunks(per_intention.max(1))
        .zip(factors.iter().chain(std::iter::repeat(&1.0)))
    {
        out.extend(points.iter().map(|p| [p[0] * f, p[1] * f]));
    }
    out
}

/// The distance travelled along `path` (from the origin) at each of its points.
pub fn travelled(path: &[[f32; 2]]) -> [f32; FUTURE_STEPS] {
    let mut out = [0.0; FUTURE_STEPS];
    let mut s = 0.0;
    let mut previous = [0.0f32; 2];
    for (o, p) in out.iter_mut().zip(path) {
        let (dx, dy) = (p[0] - previous[0], p[1] - previous[1]);
        s += crate::fast_math::length(dx, dy);
        *o = s;
        previous = *p;
    }
    out
}

/// Each target's own intentions of a batch (see [`TargetIntentions`]), scaled.
#[derive(Debug, Clone)]
pub struct IntentionTensors {
    /// `[B, K, 60, 2]`.
    pub paths: Tensor<4>,
    /// `[B, K, REFERENCE_POINTS, 2]`.
    pub reference: Tensor<4>,
    /// `[B, K, 60]`.
    pub travel: Tensor<3>,
    /// `[B, K, 60]`.
    pub lateral: Tensor<3>,
    /// Serving ([`stack_served_intentions`]): the reference lines, travel and offsets as
    /// rows on the CPU, which the decoder's Frenet refinement reads and refines in place;
    /// `reference`, `travel` and `lateral` are then broadcast zeros of their shapes.
    /// `None` in training.
    pub rows: Option<crate::basis::FrenetRows>,
}

/// A map given as plain world-frame polylines (for data without a lane graph); pieces are
/// cut and resampled along each polyline.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PolylineMap {
    /// World-frame polylines and their kinds.
    pub polylines: Vec<(Vec<[f32; 2]>, PolylineKind)>,
}

impl MapContext for PolylineMap {
    fn polylines_near(
        &self,
        frame: &AgentFrame,
        radius: f32,
        max_polylines: usize,
        points_per_polyline: usize,
        spacing: f32,
    ) -> Vec<MapPolyline> {
        let mut pieces: Vec<(f32, MapPolyline)> = Vec::new();
        for (line, kind) in &self.polylines {
            let local: Vec<[f32; 2]> = line.iter().map(|p| frame.to_local(*p)).collect();
            let resampled = resample(&local, spacing);
            for chunk in resampled.chunks(points_per_polyline.max(1)) {
                let nearest = chunk
                    .iter()
                    .map(|p| (p[0] * p[0] + p[1] * p[1]).sqrt())
                    .fold(f32::INFINITY, f32::min);
                if nearest <= radius && chunk.len() >= 2 {
                    pieces.push((
                        nearest,
                        MapPolyline {
                            points: chunk.to_vec(),
                            kind: *kind,
                        },
                    ));
                }
            }
        }
        // Nearest first; ties (to the centimetre) broken by the piece's first point in the
        // asked frame, so that the order does not depend on the world frame.
        let key = |(d, p): &(f32, MapPolyline)| {
            let cm = |v: f32| (v * 100.0).round() as i64;
            (cm(*d), cm(p.points[0][0]), cm(p.points[0][1]))
        };
        pieces.sort_by_key(key);
        pieces.truncate(max_polylines);
        pieces.into_iter().map(|(_, p)| p).collect()
    }
}

/// Points along `line` every `spacing` metres, the first point included.
pub fn resample(line: &[[f32; 2]], spacing: f32) -> Vec<[f32; 2]> {
    let Some(first) = line.first() else {
        return Vec::new();
    };
    let mut out = vec![*first];
    let mut carried = 0.0f32;
    for w in line.windows(2) {
        let (a, b) = (w[0], w[1]);
        let seg = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
        if seg <= 0.0 {
            continue;
        }
        let mut s = spacing - carried;
        // A millimetre of slack so that a point at the very end survives rounding.
        while s <= seg + 1e-3 {
            let t = s / seg;
            out.push([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]);
            s += spacing;
        }
        carried = seg - (s - spacing);
    }
    out
}

/// Why a target agent could not be featurised.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FeatureError {
    /// The index is not an agent of the scene.
    #[error("agent index {index} is out of the scene's {count} agents")]
    NoSuchAgent {
        /// The index asked for.
        index: usize,
        /// Agents in the scene.
        count: usize,
    },
    /// The target has no valid history step.
    #[error("agent {track_id} has no valid history step")]
    NoValidHistory {
        /// The agent's track id.
        track_id: u64,
    },
    /// The target's history does not hold `HISTORY_STEPS` states.
    #[error("agent {track_id} has {steps} history steps, not {HISTORY_STEPS}")]
    HistoryLength {
        /// The agent's track id.
        track_id: u64,
        /// Steps it has.
        steps: usize,
    },
    /// No map polyline lies within the map radius (off the map).
    #[error("agent {track_id} has no map polyline within {radius} m")]
    OffMap {
        /// The agent's track id.
        track_id: u64,
        /// The radius searched, metres.
        radius: f32,
    },
}

/// The features of one target agent (flat row-major buffers; shapes in the field docs).
#[derive(Debug, Clone, PartialEq)]
pub struct TargetFeatures {
    /// Track id of the target.
    pub track_id: u64,
    /// The target's frame at its last observed step.
    pub frame: AgentFrame,
    /// `[A, T, AGENT_STEP_FEATURES]`, A = `n_agents_ctx`, T = `config.history_len()`.
    pub agents: Vec<f32>,
    /// `[A, T]`: which steps are observed.
    pub agent_step_valid: Vec<bool>,
    /// `[A]`: which agent slots hold an agent.
    pub agent_valid: Vec<bool>,
    /// `[A, 2]`: each agent's last observed position (scaled, agent frame).
    pub agent_pos: Vec<f32>,
    /// Scene index of the agent in each filled slot (slot 0 is the target).
    pub agent_indices: Vec<usize>,
    /// `[P, N, MAP_POINT_FEATURES]`, P = `n_polylines`, N = `n_points`.
    pub map: Vec<f32>,
    /// `[P, N]`: which points are real.
    pub map_point_valid: Vec<bool>,
    /// `[P]`: which polyline slots hold a polyline.
    pub map_valid: Vec<bool>,
    /// `[P, 2]`: each polyline's middle point (scaled, agent frame).
    pub map_pos: Vec<f32>,
    /// The target's own intentions where the config aligns them to lanes
    /// ([`crate::lane_graph::lane_aligned_intentions`]); `None` otherwise.
    pub intentions: Option<TargetIntentions>,
}

/// Agent `index` of `scene` as a target, with its frame (its last observed pose): an error
/// where it is no agent of the scene, or its history is not `HISTORY_STEPS` long or has
/// no observed step. Both backbones refuse a target for these reasons alone (and the
/// per-target one for being off the map).
pub fn target_frame(scene: &Scene, index: usize) -> Result<(&Agent, AgentFrame), FeatureError> {
    let target = scene.agents.get(index).ok_or(FeatureError::NoSuchAgent {
        index,
        count: scene.agents.len(),
    })?;
    if target.history.len() != HISTORY_STEPS {
        return Err(FeatureError::HistoryLength {
            track_id: target.track_id,
            steps: target.history.len(),
        });
    }
    let (_, last) = target.last_valid().ok_or(FeatureError::NoValidHistory {
        track_id: target.track_id,
    })?;
    Ok((target, AgentFrame::of_state(last)))
}

/// Builds the features of agent `index` of `scene` with polylines from `map`.
pub fn featurise_target(
    config: &ModelConfig,
    scene: &Scene,
    index: usize,
    map: &dyn MapContext,
) -> Result<TargetFeatures, FeatureError> {
    let (target, frame) = target_frame(scene, index)?;
    let polylines = map.polylines_near(
        &frame,
        config.map_radius,
        config.n_polylines,
        config.n_points,
        config.polyline_spacing,
    );
    if polylines.iter().all(|p| p.points.len() < 2) {
        return Err(FeatureError::OffMap {
            track_id: target.track_id,
            radius: config.map_radius,
        });
    }

    let neighbours = context_agents(config, scene, index, frame.origin());

    let a_slots = config.n_agents_ctx;
    let steps = config.history_len();
    let mut f = TargetFeatures {
        track_id: target.track_id,
        frame,
        agents: vec![0.0; a_slots * steps * AGENT_STEP_FEATURES],
        agent_step_valid: vec![false; a_slots * steps],
        agent_valid: vec![false; a_slots],
        agent_pos: vec![0.0; a_slots * 2],
        agent_indices: Vec::with_capacity(a_slots),
        map: vec![0.0; config.n_polylines * config.n_points * MAP_POINT_FEATURES],
        map_point_valid: vec![false; config.n_polylines * config.n_points],
        map_valid: vec![false; config.n_polylines],
        map_pos: vec![0.0; config.n_polylines * 2],
        intentions: None,
    };
    let row = steps * AGENT_STEP_FEATURES;
    for (slot, &j) in neighbours.iter().enumerate() {
        f.agent_indices.push(j);
        let observed = write_agent_steps(
            config,
            &scene.agents[j],
            &frame,
            slot == 0,
            &mut f.agents[slot * row..(slot + 1) * row],
            &mut f.agent_step_valid[slot * steps..(slot + 1) * steps],
        );
        if let Some(p) = observed {
            f.agent_pos[slot * 2] = p[0];
            f.agent_pos[slot * 2 + 1] = p[1];
            f.agent_valid[slot] = true;
        }
    }

    let row = config.n_points * MAP_POINT_FEATURES;
    for (slot, line) in polylines.iter().take(config.n_polylines).enumerate() {
        let written = write_polyline_points(
            config,
            &line.points,
            line.kind,
            &mut f.map[slot * row..(slot + 1) * row],
            &mut f.map_point_valid[slot * config.n_points..(slot + 1) * config.n_points],
        );
        if let Some(mid) = written {
            f.map_pos[slot * 2] = mid[0] * POSITION_SCALE;
            f.map_pos[slot * 2 + 1] = mid[1] * POSITION_SCALE;
            f.map_valid[slot] = true;
        }
    }
    Ok(f)
}

/// The agents of target `index`'s context (scene indices): the target itself, then up to
/// `n_agents_ctx - 1` others with a full history whose last observed position lies within
/// `agent_radius` of the target's (`at`), nearest first (to the centimetre), then in
/// scene order, so the order does not depend on the world frame. The one rule of both
/// backbones: the dense future's slots are these agents.
pub fn context_agents(
    config: &ModelConfig,
    scene: &Scene,
    index: usize,
    at: [f32; 2],
) -> Vec<usize> {
    let mut neighbours: Vec<(i64, usize)> = scene
        .agents
        .iter()
        .enumerate()
        .filter(|(j, a)| *j != index && a.history.len() == HISTORY_STEPS)
        .filter_map(|(j, a)| {
            let (_, s) = a.last_valid()?;
            let d = ((s.x - at[0]).powi(2) + (s.y - at[1]).powi(2)).sqrt();
            (d <= config.agent_radius).then_some(((d * 100.0).round() as i64, j))
        })
        .collect();
    neighbours.sort_unstable();
    neighbours.truncate(config.n_agents_ctx.saturating_sub(1));
    std::iter::once(index)
        .chain(neighbours.into_iter().map(|(_, j)| j))
        .collect()
}

/// Writes the history steps the model sees of `agent` in `frame` into `rows`
/// (`[config.history_len(), AGENT_STEP_FEATURES]`) and `valid` (`[history_len]`), with the
/// is-target flag `is_target`; returns the position (scaled, in `frame`) of its last
/// observed step the model sees, `None` when it sees none.
pub fn write_agent_steps(
    config: &ModelConfig,
    agent: &Agent,
    frame: &AgentFrame,
    is_target: bool,
    rows: &mut [f32],
    valid: &mut [bool],
) -> Option<[f32; 2]> {
    let steps = config.history_len();
    let stride = config.history_stride.max(1);
    let type_code = agent.agent_type.code() as usize;
    let mut last = None;
    for j in 0..steps {
        // Step j of the model is history step t; the last model step is "now".
        let Some(t) = (HISTORY_STEPS - 1).checked_sub((steps - 1 - j) * stride) else {
            continue;
        };
        let Some(s) = agent.history.get(t) else {
            continue;
        };
        if !s.valid {
            continue;
        }
        let Some(row) = rows.get_mut(j * AGENT_STEP_FEATURES..(j + 1) * AGENT_STEP_FEATURES) else {
            continue;
        };
        let p = frame.to_local([s.x, s.y]);
        let v = frame.vector_to_local([s.vx, s.vy]);
        let h = frame.heading_to_local(s.heading);
        row[0] = p[0] * POSITION_SCALE;
        row[1] = p[1] * POSITION_SCALE;
        row[2] = h.cos();
        row[3] = h.sin();
        row[4] = v[0] * POSITION_SCALE;
        row[5] = v[1] * POSITION_SCALE;
        row[6] = 1.0;
        row[7] = (t as f32 + 1.0 - HISTORY_STEPS as f32) / HISTORY_STEPS as f32;
        row[8] = if is_target { 1.0 } else { 0.0 };
        row[9 + type_code.min(AgentType::ALL.len() - 1)] = 1.0;
        if let Some(v) = valid.get_mut(j) {
            *v = true;
        }
        last = Some([row[0], row[1]]);
    }
    last
}

/// Writes the first `n_points` of a polyline's `points` (metres, in the frame the model
/// sees them in) of kind `kind` into `rows` (`[n_points, MAP_POINT_FEATURES]`) and `valid`
/// (`[n_points]`); returns its middle point (metres), `None` (nothing written) for a
/// polyline of fewer than 2 points.
pub fn write_polyline_points(
    config: &ModelConfig,
    points: &[[f32; 2]],
    kind: PolylineKind,
    rows: &mut [f32],
    valid: &mut [bool],
) -> Option<[f32; 2]> {
    let n = points.len().min(config.n_points);
    if n < 2 {
        return None;
    }
    for i in 0..n {
        let p = points[i];
        let (a, b) = if i + 1 < n {
            (p, points[i + 1])
        } else {
            (points[i - 1], p)
        };
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let norm = (dx * dx + dy * dy).sqrt().max(1e-6);
        let Some(row) = rows.get_mut(i * MAP_POINT_FEATURES..(i + 1) * MAP_POINT_FEATURES) else {
            break;
        };
        row[0] = p[0] * POSITION_SCALE;
        row[1] = p[1] * POSITION_SCALE;
        row[2] = dx / norm;
        row[3] = dy / norm;
        row[4 + kind as usize] = 1.0;
        if let Some(v) = valid.get_mut(i) {
            *v = true;
        }
    }
    Some(points[n / 2])
}

/// The features of several targets as tensors, targets along the batch dimension B.
#[derive(Debug, Clone)]
pub struct BatchTensors {
    /// `[B, A, T, AGENT_STEP_FEATURES]`.
    pub agents: Tensor<4>,
    /// `[B, A, T]`, true where the step is observed.
    pub agent_step_valid: Tensor<3, Bool>,
    /// `[B, A]`, true where the slot holds an agent.
    pub agent_valid: Tensor<2, Bool>,
    /// `[B, A, 2]`.
    pub agent_pos: Tensor<3>,
    /// `[B, P, N, MAP_POINT_FEATURES]`.
    pub map: Tensor<4>,
    /// `[B, P, N]`.
    pub map_point_valid: Tensor<3, Bool>,
    /// `[B, P]`.
    pub map_valid: Tensor<2, Bool>,
    /// `[B, P, 2]`.
    pub map_pos: Tensor<3>,
    /// Each target's own intentions, where every target of the batch has them (as many
    /// of them); `None`: every target starts from the model's shared paths.
    pub intentions: Option<IntentionTensors>,
    /// The scenes of the targets, for the scene backbone ([`crate::scene`]); `None` for
    /// the per-target backbone, which reads the fields above.
    pub scene: Option<crate::scene::SceneTensors>,
}

/// Stacks the features of `targets` (at least one) into tensors on `device`.
pub fn batch_tensors(
    config: &ModelConfig,
    targets: &[TargetFeatures],
    device: &Device,
) -> BatchTensors {
    let b = targets.len();
    let (a, t, p, n) = (
        config.n_agents_ctx,
        config.history_len(),
        config.n_polylines,
        config.n_points,
    );
    // Whole slices appended (a copy per target), not element by element.
    fn stacked<T: Copy>(targets: &[TargetFeatures], get: fn(&TargetFeatures) -> &Vec<T>) -> Vec<T> {
        let mut out = Vec::with_capacity(targets.iter().map(|f| get(f).len()).sum());
        for f in targets {
            out.extend_from_slice(get(f));
        }
        out
    }
    let floats = |get: fn(&TargetFeatures) -> &Vec<f32>| stacked(targets, get);
    let bools = |get: fn(&TargetFeatures) -> &Vec<bool>| stacked(targets, get);
    BatchTensors {
        agents: Tensor::from_data(
            TensorData::new(floats(|f| &f.agents), [b, a, t, AGENT_STEP_FEATURES]),
            device,
        ),
        agent_step_valid: Tensor::from_data(
            TensorData::new(bools(|f| &f.agent_step_valid), [b, a, t]),
            device,
        ),
        agent_valid: Tensor::from_data(TensorData::new(bools(|f| &f.agent_valid), [b, a]), device),
        agent_pos: Tensor::from_data(TensorData::new(floats(|f| &f.agent_pos), [b, a, 2]), device),
        map: Tensor::from_data(
            TensorData::new(floats(|f| &f.map), [b, p, n, MAP_POINT_FEATURES]),
            device,
        ),
        map_point_valid: Tensor::from_data(
            TensorData::new(bools(|f| &f.map_point_valid), [b, p, n]),
            device,
        ),
        map_valid: Tensor::from_data(TensorData::new(bools(|f| &f.map_valid), [b, p]), device),
        map_pos: Tensor::from_data(TensorData::new(floats(|f| &f.map_pos), [b, p, 2]), device),
        intentions: own_intentions(targets, device),
        scene: None,
    }
}

/// The intentions of every target stacked, where every target has as many (at least one).
fn own_intentions(targets: &[TargetFeatures], device: &Device) -> Option<IntentionTensors> {
    let all: Option<Vec<&TargetIntentions>> =
        targets.iter().map(|f| f.intentions.as_ref()).collect();
    stack_intentions(&all?, device)
}

/// `intentions` (one per target, each as many, at least one) as tensors `[B, K, ..]`;
/// `None` where they differ in count or hold none.
pub fn stack_intentions(
    intentions: &[&TargetIntentions],
    device: &Device,
) -> Option<IntentionTensors> {
    let (b, k) = intention_counts(intentions)?;
    Some(IntentionTensors {
        paths: stacked_paths(intentions, b, k, device),
        reference: Tensor::from_data(
            TensorData::new(
                concatenated(intentions, |i| &i.reference),
                [b, k, REFERENCE_POINTS, 2],
            ),
            device,
        ),
        travel: Tensor::from_data(
            TensorData::new(
                concatenated(intentions, |i| &i.travel),
                [b, k, FUTURE_STEPS],
            ),
            device,
        ),
        lateral: Tensor::from_data(
            TensorData::new(
                concatenated(intentions, |i| &i.lateral),
                [b, k, FUTURE_STEPS],
            ),
            device,
        ),
        rows: None,
    })
}

/// [`stack_intentions`] for serving: the paths as a tensor, the reference lines, travel
/// and offsets as [`crate::basis::FrenetRows`] on the CPU, where the served decoder reads
/// them (never as tensors, which would be written and read back).
pub fn stack_served_intentions(
    intentions: &[&TargetIntentions],
    device: &Device,
) -> Option<IntentionTensors> {
    let (b, k) = intention_counts(intentions)?;
    let zeros = |dims: [usize; 3]| Tensor::<3>::zeros([1, 1, 1], device).expand(dims);
    Some(IntentionTensors {
        paths: stacked_paths(intentions, b, k, device),
        reference: Tensor::<4>::zeros([1, 1, 1, 1], device).expand([b, k, REFERENCE_POINTS, 2]),
        travel: zeros([b, k, FUTURE_STEPS]),
        lateral: zeros([b, k, FUTURE_STEPS]),
        rows: Some(crate::basis::FrenetRows {
            reference: concatenated(intentions, |i| &i.reference),
            points: REFERENCE_POINTS,
            spacing: REFERENCE_SPACING_M * POSITION_SCALE,
            travel: concatenated(intentions, |i| &i.travel),
            lateral: concatenated(intentions, |i| &i.lateral),
        }),
    })
}

/// Targets and intentions per target of `intentions`, where every target has as many (at
/// least one).
fn intention_counts(intentions: &[&TargetIntentions]) -> Option<(usize, usize)> {
    let k = intentions.first()?.len();
    if k == 0 || intentions.iter().any(|i| i.len() != k) {
        return None;
    }
    Some((intentions.len(), k))
}

/// One field of every target's intentions, end to end.
fn concatenated(
    intentions: &[&TargetIntentions],
    get: fn(&TargetIntentions) -> &Vec<f32>,
) -> Vec<f32> {
    let mut out = Vec::with_capacity(intentions.iter().map(|i| get(i).len()).sum());
    for i in intentions {
        out.extend_from_slice(get(i));
    }
    out
}

/// The intentions' paths `[B, K, 60, 2]`.
fn stacked_paths(
    intentions: &[&TargetIntentions],
    b: usize,
    k: usize,
    device: &Device,
) -> Tensor<4> {
    Tensor::from_data(
        TensorData::new(
            concatenated(intentions, |i| &i.paths),
            [b, k, FUTURE_STEPS, 2],
        ),
        device,
    )
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use lamp_shared::AgentState;

    pub(crate) use crate::synthetic::straight_road_scene;

    fn moved_scene(
        scene: &Scene,
        map: &PolylineMap,
        shift: [f32; 2],
        angle: f32,
    ) -> (Scene, PolylineMap) {
        let motion = AgentFrame::new(shift[0], shift[1], angle);
        let mut s = scene.clone();
        for a in &mut s.agents {
            for st in &mut a.history {
                let p = motion.to_world([st.x, st.y]);
                let v = motion.iso.rotation * nalgebra::Vector2::new(st.vx, st.vy);
                *st = AgentState {
                    x: p[0],
                    y: p[1],
                    heading: st.heading + angle,
                    vx: v.x,
                    vy: v.y,
                    valid: st.valid,
                };
            }
        }
        let m = PolylineMap {
            polylines: map
                .polylines
                .iter()
                .map(|(l, k)| (l.iter().map(|p| motion.to_world(*p)).collect(), *k))
                .collect(),
        };
        (s, m)
    }

    #[test]
    fn features_of_a_rotated_and_shifted_scene_are_unchanged() {
        let config = ModelConfig::lamp_s();
        let (scene, map) = straight_road_scene(20);
        let (moved, moved_map) = moved_scene(&scene, &map, [1234.5, -678.25], 2.1);
        let mut compared = 0;
        for i in 0..scene.agents.len() {
            let a = featurise_target(&config, &scene, i, &map).unwrap();
            let b = featurise_target(&config, &moved, i, &moved_map).unwrap();
            assert_eq!(a.agent_valid, b.agent_valid);
            assert_eq!(a.agent_step_valid, b.agent_step_valid);
            assert_eq!(a.map_valid, b.map_valid);
            assert_eq!(a.map_point_valid, b.map_point_valid);
            for (x, y) in a
                .agents
                .iter()
                .zip(&b.agents)
                .chain(a.map.iter().zip(&b.map))
            {
                assert!((x - y).abs() < 2e-3, "agent {i}: {x} vs {y}");
                compared += 1;
            }
            // The frames differ by exactly the motion.
            let o = b.frame.origin();
            let expected = AgentFrame::new(1234.5, -678.25, 2.1).to_world(a.frame.origin());
            assert!((o[0] - expected[0]).abs() < 1e-2 && (o[1] - expected[1]).abs() < 1e-2);
        }
        assert!(compared > 0);
        // The features are not trivially zero: the target's own last step is at the origin
        // with valid flag 1 and neighbours are present.
        let f = featurise_target(&config, &scene, 0, &map).unwrap();
        assert!(f.agent_valid.iter().filter(|v| **v).count() > 1);
        assert!(f.map_valid.iter().filter(|v| **v).count() > 1);
    }

    #[test]
    fn off_map_target_is_refused() {
        let config = ModelConfig::lamp_s();
        let (scene, _) = straight_road_scene(3);
        let far = PolylineMap {
            polylines: vec![(
                vec![[5000.0, 0.0], [5100.0, 0.0]],
                PolylineKind::LaneCenterline,
            )],
        };
        assert!(matches!(
            featurise_target(&config, &scene, 0, &far),
            Err(FeatureError::OffMap { track_id: 100, .. })
        ));
        assert!(matches!(
            featurise_target(&config, &scene, 9, &far),
            Err(FeatureError::NoSuchAgent { index: 9, count: 3 })
        ));
    }

    #[test]
    fn resample_keeps_spacing() {
        let pts = resample(&[[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]], 1.0);
        assert_eq!(pts.len(), 8);
        for w in pts.windows(2) {
            let d = ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt();
            assert!((d - 1.0).abs() < 1e-4, "{d}");
        }
    }

    /// A straight path along x at `speed` m/s.
    fn straight(speed: f32) -> Vec<[f32; 2]> {
        (1..=FUTURE_STEPS)
            .map(|t| [speed * t as f32 * STEP_SECONDS, 0.0])
            .collect()
    }

    #[test]
    fn speed_match_factor_keeps_equal_speeds_and_stays_bounded() {
        assert!((speed_match_factor(7.0, 7.0) - 1.0).abs() < 1e-6);
        assert!((speed_match_factor(15.0, 5.0) - 16.0 / 6.0).abs() < 1e-5);
        assert_eq!(speed_match_factor(40.0, 0.0), SPEED_MATCH_MAX_FACTOR);
        assert_eq!(speed_match_factor(0.0, 40.0), 1.0 / SPEED_MATCH_MAX_FACTOR);
        assert_eq!(speed_match_factor(f32::NAN, 3.0), 1.0);
        assert_eq!(speed_match_factor(f32::INFINITY, 3.0), 1.0);
        // Negative speeds count as standing.
        assert_eq!(speed_match_factor(-5.0, 0.0), 1.0);
    }

    #[test]
    fn served_intentions_hold_the_tensors_values_as_rows() {
        let device = Device::flex();
        let shared = SharedIntentions::for_config(
            [straight(5.0), straight(0.0), straight(15.0)].concat(),
            true,
        );
        let (a, b) = (shared.for_speed(3.0), shared.for_speed(12.0));
        let (a, b) = (a.unaligned_subset(&[2, 0]), b.unaligned_subset(&[1, 2]));
        let tensors = stack_intentions(&[&a, &b], &device).unwrap();
        let served = stack_served_intentions(&[&a, &b], &device).unwrap();
        let values = |t: Tensor<3>| t.into_data().try_to_vec::<f32>().unwrap();
        let rows = served.rows.as_ref().unwrap();
        assert!(tensors.rows.is_none());
        assert_eq!(
            (rows.points, rows.spacing),
            (REFERENCE_POINTS, REFERENCE_SPACING_M * POSITION_SCALE)
        );
        assert_eq!(
            rows.reference,
            values(tensors.reference.clone().reshape([4, REFERENCE_POINTS, 2]))
        );
        assert_eq!(rows.travel, values(tensors.travel.clone()));
        assert_eq!(rows.lateral, values(tensors.lateral.clone()));
        let paths = |t: &IntentionTensors| values(t.paths.clone().reshape([4, FUTURE_STEPS, 2]));
        assert_eq!(paths(&served), paths(&tensors));
        // The tensors it stands in for keep their shapes.
        assert_eq!(served.reference.dims(), tensors.reference.dims());
        assert_eq!(served.travel.dims(), tensors.travel.dims());
        // Intentions of different counts stack neither way.
        assert!(stack_served_intentions(&[&a, &shared.unaligned()], &device).is_none());
    }

    #[test]
    fn speed_matched_intentions_scale_each_path_to_the_targets_speed() {
        let paths = [straight(5.0), straight(0.0), straight(15.0)].concat();
        // Not matched: every speed gets the same paths.
        let plain = SharedIntentions::for_config(paths.clone(), false);
        assert!(plain.speed_factors(20.0).is_none());
        assert!(matches!(plain.for_speed(20.0), Cow::Borrowed(_)));
        let matched = SharedIntentions::for_config(paths.clone(), true);
        // A target at 15 m/s: the 5 m/s path is scaled by 16/6, the standing one stays
        // standing, the 15 m/s one is kept.
        let own = matched.for_speed(15.0);
        let end = |k: usize| own.paths[(k + 1) * FUTURE_STEPS - 1];
        assert!((end(0)[0] - 30.0 * 16.0 / 6.0).abs() < 1e-3, "{:?}", end(0));
        assert_eq!(end(1), [0.0, 0.0]);
        assert!((end(2)[0] - 90.0).abs() < 1e-3, "{:?}", end(2));
        // The unaligned intentions are the scaled paths' own, all or some.
        assert_eq!(own.unaligned(), TargetIntentions::unaligned(&own.paths));
        assert_eq!(own.unaligned().len(), 3);
        assert_eq!(
            own.unaligned_subset(&[2, 0]),
            own.unaligned().subset(&[2, 0])
        );
        assert_eq!(plain.unaligned_subset(&[1]), plain.unaligned().subset(&[1]));
        assert!(own.unaligned_subset(&[7]).is_empty());
        // The prior points lie on the scaled paths.
        let prior = [
            [5.0, 0.0],
            [30.0, 0.0],
            [0.0, 0.0],
            [0.0, 0.0],
            [15.0, 0.0],
            [90.0, 0.0],
        ];
        let scaled = matched.prior_points_for_speed(&prior, 2, 15.0);
        assert!((scaled[1][0] - end(0)[0]).abs() < 1e-3);
        assert_eq!(scaled[3], [0.0, 0.0]);
        assert!((scaled[5][0] - 90.0).abs() < 1e-3);
        assert!(matches!(
            plain.prior_points_for_speed(&prior, 2, 15.0),
            Cow::Borrowed(_)
        ));
    }
}
