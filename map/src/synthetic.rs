//! Procedural synthetic maps: a jittered grid of intersections joined by multi-lane,
//! possibly curved roads; some grid roads are left out so that T intersections appear;
//! border intersections get stub roads that end at the map edge.
//!
//! Every intersection gets left, straight and right turn lanes between every pair of
//! its roads (no U-turns). Roads are cut into lane segments of about
//! `segment_length` metres with left/right neighbours; the innermost lane's left
//! neighbour is the opposite lane, as in Argoverse 2 maps.

use crate::MapError;
use crate::geometry::{convex_hull, cumulative_lengths, point_at_station, wrap_angle};
use crate::graph::{
    DrivableArea, LaneGraph, LaneId, LaneSegmentSpec, LaneType, PedestrianCrossing,
};
use nalgebra::{Point2, Vector2};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// The seed of [`LaneGraph::default_map`].
pub const DEFAULT_MAP_SEED: u64 = 20_240_601;

/// Why a synthetic map could not be made.
#[derive(Debug, thiserror::Error)]
pub enum SyntheticMapError {
    /// A config value is out of its range.
    #[error("synthetic map config: `{field}` {problem}")]
    BadConfig {
        /// The field.
        field: &'static str,
        /// What is wrong with it.
        problem: String,
    },
    /// The TOML text could not be parsed.
    #[error("synthetic map config: {0}")]
    Toml(#[from] toml::de::Error),
    /// The generated parts did not make a graph (a bug; says what failed).
    #[error("synthetic map (seed {seed}) is invalid: {source}")]
    Graph {
        /// The seed.
        seed: u64,
        /// What the graph builder said.
        source: MapError,
    },
    /// The generated graph failed a validity check (a bug; says which).
    #[error("synthetic map (seed {seed}) is invalid: {reason}")]
    Invalid {
        /// The seed.
        seed: u64,
        /// Which check failed.
        reason: String,
    },
}

/// Settings of the synthetic map generator (TOML; every field has a default).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SyntheticMapConfig {
    /// Intersection grid rows (at least 1).
    pub rows: usize,
    /// Intersection grid columns (at least 1; rows * cols at least 2).
    pub cols: usize,
    /// Distance between neighbouring grid intersections, metres (at least 50).
    pub block_length: f64,
    /// Largest random shift of an intersection from its grid point, metres.
    pub position_jitter: f64,
    /// Fewest lanes per direction of a road (at least 1).
    pub min_lanes: usize,
    /// Most lanes per direction of a road (at most 4).
    pub max_lanes: usize,
    /// Lane width, metres (2.5 to 5).
    pub lane_width: f64,
    /// Chance that a road is curved.
    pub curve_probability: f64,
    /// Largest sideways bulge of a curved road, as a share of its length (at most 0.2).
    pub max_curve_bulge: f64,
    /// Chance that a grid road is left out (kept where it would disconnect the map),
    /// which makes T intersections.
    pub drop_road_probability: f64,
    /// Whether border intersections get stub roads that end at the map edge.
    pub edge_stubs: bool,
    /// Target length of a lane segment along a road, metres (at least 5).
    pub segment_length: f64,
    /// Whether pedestrian crossings are drawn at intersections.
    pub pedestrian_crossings: bool,
}

impl Default for SyntheticMapConfig {
    fn default() -> Self {
        SyntheticMapConfig {
            rows: 2,
            cols: 3,
            block_length: 90.0,
            position_jitter: 6.0,
            min_lanes: 1,
            max_lanes: 2,
            lane_width: 3.5,
            curve_probability: 0.35,
            max_curve_bulge: 0.12,
            drop_road_probability: 0.3,
            edge_stubs: true,
            segment_length: 30.0,
            pedestrian_crossings: true,
        }
    }
}

/// One directed lane of a road, before cutting into segments.
struct RoadLane {
    /// Lane segment ids, in driving order.
    segments: Vec<LaneId>,
    /// Index of this lane in its spec list per segment.
    spec_index: Vec<usize>,
}

/// One road between two nodes with its lanes.
struct Road {
    a: usize,
    b: usize,
    /// Lanes a->b, inner (0) to outer.
    forward: Vec<RoadLane>,
    /// Lanes b->a, inner (0) to outer.
    backward: Vec<RoadLane>,
}

fn offset_polyline(points: &[Point2<f64>], offset: f64) -> Vec<Point2<f64>> {
    let n = points.len();
    (0..n)
        .map(|i| {
            let a = points[i.saturating_sub(1)];
            let b = points[(i + 1).min(n - 1)];
            let d = b - a;
            let len = d.norm();
            let normal = if len > 0.0 {
                Vector2::new(-d.y, d.x) / len
            } else {
                Vector2::zeros()
            };
            points[i] + normal * offset
        })
        .collect()
}

fn bezier(
    p0: Point2<f64>,
    p1: Point2<f64>,
    p2: Point2<f64>,
    p3: Point2<f64>,
    n: usize,
) -> Vec<Point2<f64>> {
    (0..n)
        .map(|i| {
            let t = i as f64 / (n - 1) as f64;
            let u = 1.0 - t;
            Point2::from(
                p0.coords * (u * u * u)
                    + p1.coords * (3.0 * u * u * t)
                    + p2.coords * (3.0 * u * t * t)
                    + p3.coords * (t * t * t),
            )
        })
        .collect()
}

fn end_heading(points: &[Point2<f64>], at_end: bool) -> Vector2<f64> {
    let n = points.len();
    let d = if at_end {
        points[n - 1] - points[n - 2]
    } else {
        points[1] - points[0]
    };
    d / d.norm().max(1e-12)
}

impl SyntheticMapConfig {
    /// Reads a config from TOML text; missing fields take their defaults.
    pub fn from_toml_str(text: &str) -> Result<SyntheticMapConfig, SyntheticMapError> {
        let c: SyntheticMapConfig = toml::from_str(text)?;
        c.check()?;
        Ok(c)
    }

    /// Checks every field's range.
    pub fn check(&self) -> Result<(), SyntheticMapError> {
        let bad = |field: &'static str, problem: &str| {
            Err(SyntheticMapError::BadConfig {
                field,
                problem: problem.to_string(),
            })
        };
        let unit = |v: f64| (0.0..=1.0).contains(&v);
        if self.rows == 0
            || self.cols == 0
            || self.rows * self.cols < 2
            || self.rows * self.cols > 400
        {
            return bad("rows", "and `cols` must give 2 to 400 intersections");
        }
        if !(50.0..=1000.0).contains(&self.block_length) {
            return bad("block_length", "must be 50 to 1000 m");
        }
        if !(0.0..=0.15 * self.block_length).contains(&self.position_jitter) {
            return bad("position_jitter", "must be 0 to 0.15 block_length");
        }
        if self.min_lanes == 0 || self.max_lanes > 4 || self.min_lanes > self.max_lanes {
            return bad(
                "min_lanes",
                "and `max_lanes` must satisfy 1 <= min <= max <= 4",
            );
        }
        if !(2.5..=5.0).contains(&self.lane_width) {
            return bad("lane_width", "must be 2.5 to 5 m");
        }
        if !unit(self.curve_probability) {
            return bad("curve_probability", "must be 0 to 1");
        }
        if !(0.0..=0.2).contains(&self.max_curve_bulge) {
            return bad("max_curve_bulge", "must be 0 to 0.2");
        }
        if !unit(self.drop_road_probability) {
            return bad("drop_road_probability", "must be 0 to 1");
        }
        if !(5.0..=500.0).contains(&self.segment_length) {
            return bad("segment_length", "must be 5 to 500 m");
        }
        Ok(())
    }

    /// Generates the map for a seed: the same config and seed give the same map.
    /// The result is checked: one connected component, every lane with a successor
    /// or predecessor, every centerline point inside the drivable area.
    // Road and lane indices are the keys of the connector plan, hence index loops.
    #[allow(clippy::needless_range_loop)]
    pub fn generate(&self, seed: u64) -> Result<LaneGraph, SyntheticMapError> {
        self.check()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let w = self.lane_width;
        // Nodes.
        let mut nodes: Vec<Point2<f64>> = Vec::new();
        for r in 0..self.rows {
            for c in 0..self.cols {
                let j = self.position_jitter;
                let jx = if j > 0.0 {
                    rng.random_range(-j..=j)
                } else {
                    0.0
                };
                let jy = if j > 0.0 {
                    rng.random_range(-j..=j)
                } else {
                    0.0
                };
                nodes.push(Point2::new(
                    c as f64 * self.block_length + jx,
                    r as f64 * self.block_length + jy,
                ));
            }
        }
        let grid_nodes = nodes.len();
        let id_of = |r: usize, c: usize| r * self.cols + c;
        let mut edges: Vec<(usize, usize)> = Vec::new();
        for r in 0..self.rows {
            for c in 0..self.cols {
                if c + 1 < self.cols {
                    edges.push((id_of(r, c), id_of(r, c + 1)));
                }
                if r + 1 < self.rows {
                    edges.push((id_of(r, c), id_of(r + 1, c)));
                }
            }
        }
        // Drop some roads where the grid stays connected.
        let mut k = 0;
        while k < edges.len() {
            if rng.random_bool(self.drop_road_probability) {
                let removed = edges.remove(k);
                if !connected(grid_nodes, &edges) {
                    edges.insert(k, removed);
                    k += 1;
                }
            } else {
                k += 1;
            }
        }
        // Stubs at the border.
        if self.edge_stubs {
            let stub = 0.5 * self.block_length;
            for r in 0..self.rows {
                for c in 0..self.cols {
                    let n = id_of(r, c);
                    let mut dirs = Vec::new();
                    if c == 0 {
                        dirs.push(Vector2::new(-1.0, 0.0));
                    }
                    if c + 1 == self.cols {
                        dirs.push(Vector2::new(1.0, 0.0));
                    }
                    if r == 0 {
                        dirs.push(Vector2::new(0.0, -1.0));
                    }
                    if r + 1 == self.rows {
                        dirs.push(Vector2::new(0.0, 1.0));
                    }
                    for d in dirs {
                        nodes.push(nodes[n] + d * stub);
                        edges.push((n, nodes.len() - 1));
                    }
                }
            }
        }
        let degree = |n: usize, edges: &[(usize, usize)]| {
            edges.iter().filter(|(a, b)| *a == n || *b == n).count()
        };
        // Lane counts per road, then the node radius (how far roads are cut back).
        let lanes: Vec<usize> = edges
            .iter()
            .map(|_| rng.random_range(self.min_lanes..=self.max_lanes))
            .collect();
        let mut radius = vec![0.0f64; nodes.len()];
        for (e, (a, b)) in edges.iter().enumerate() {
            for n in [*a, *b] {
                if degree(n, &edges) >= 2 {
                    radius[n] = radius[n].max(lanes[e] as f64 * w + 4.0);
                }
            }
        }

        let mut specs: Vec<LaneSegmentSpec> = Vec::new();
        let mut next_id: LaneId = 1000;
        let mut roads: Vec<Road> = Vec::new();
        let mut areas: Vec<DrivableArea> = Vec::new();
        let mut crossings: Vec<PedestrianCrossing> = Vec::new();
        let mut area_id = 1u64;
        // Reference lines of the roads.
        for (e, &(a, b)) in edges.iter().enumerate() {
            let pa = nodes[a];
            let pb = nodes[b];
            let ab = pb - pa;
            let len = ab.norm();
            let normal = Vector2::new(-ab.y, ab.x) / len;
            let bulge = if rng.random_bool(self.curve_probability) {
                rng.random_range(-self.max_curve_bulge..=self.max_curve_bulge) * len
            } else {
                0.0
            };
            // Quadratic Bezier through the bulge, sampled finely, then trimmed.
            let ctrl = pa + ab * 0.5 + normal * (2.0 * bulge);
            let fine: Vec<Point2<f64>> = (0..=200)
                .map(|i| {
                    let t = i as f64 / 200.0;
                    let u = 1.0 - t;
                    Point2::from(
                        pa.coords * (u * u) + ctrl.coords * (2.0 * u * t) + pb.coords * (t * t),
                    )
                })
                .collect();
            let st = cumulative_lengths(&fine);
            let total = st[st.len() - 1];
            let (s0, s1) = (radius[a], total - radius[b]);
            let pieces = (((s1 - s0) / self.segment_length).round() as usize).max(1);
            let samples_per_piece = (((s1 - s0) / pieces as f64 / 2.0).ceil() as usize).max(2);
            let count = pieces * samples_per_piece + 1;
            let reference: Vec<Point2<f64>> = (0..count)
                .map(|i| {
                    point_at_station(&fine, &st, s0 + (s1 - s0) * i as f64 / (count - 1) as f64).0
                })
                .collect();
            let reversed: Vec<Point2<f64>> = reference.iter().rev().copied().collect();
            let n = lanes[e];
            let mut make_dir =
                |line: &[Point2<f64>], specs: &mut Vec<LaneSegmentSpec>| -> Vec<RoadLane> {
                    (0..n)
                        .map(|k| {
                            let left = offset_polyline(line, -(k as f64) * w);
                            let right = offset_polyline(line, -((k + 1) as f64) * w);
                            let center = offset_polyline(line, -(k as f64 + 0.5) * w);
                            let mut segs = Vec::new();
                            let mut idx = Vec::new();
                            for p in 0..pieces {
                                let r0 = p * samples_per_piece;
                                let r1 = r0 + samples_per_piece;
                                let id = next_id;
                                next_id += 1;
                                segs.push(id);
                                idx.push(specs.len());
                                specs.push(LaneSegmentSpec {
                                    id,
                                    lane_type: LaneType::Vehicle,
                                    is_intersection: false,
                                    left_boundary: left[r0..=r1].to_vec(),
                                    right_boundary: right[r0..=r1].to_vec(),
                                    left_mark_type: if k == 0 {
                                        "DOUBLE_SOLID_YELLOW".into()
                                    } else {
                                        "DASHED_WHITE".into()
                                    },
                                    right_mark_type: if k + 1 == n {
                                        "SOLID_WHITE".into()
                                    } else {
                                        "DASHED_WHITE".into()
                                    },
                                    centerline: Some(center[r0..=r1].to_vec()),
                                    ..LaneSegmentSpec::default()
                                });
                            }
                            RoadLane {
                                segments: segs,
                                spec_index: idx,
                            }
                        })
                        .collect()
                };
            let forward = make_dir(&reference, &mut specs);
            let backward = make_dir(&reversed, &mut specs);
            // Links inside the road: successors along a lane, neighbours across.
            for (dir, other) in [(&forward, &backward), (&backward, &forward)] {
                for (k, lane) in dir.iter().enumerate() {
                    for p in 0..pieces {
                        let i = lane.spec_index[p];
                        if p + 1 < pieces {
                            specs[i].successors.push(lane.segments[p + 1]);
                        }
                        if p > 0 {
                            specs[i].predecessors.push(lane.segments[p - 1]);
                        }
                        specs[i].left_neighbor = if k == 0 {
                            Some(other[0].segments[pieces - 1 - p])
                        } else {
                            Some(dir[k - 1].segments[p])
                        };
                        specs[i].right_neighbor = dir.get(k + 1).map(|l| l.segments[p]);
                    }
                }
            }
            // Drivable area of the road: a band a little wider than its lanes.
            // Reach half a metre past both ends so that the seams with the
            // intersection areas (and the map edge) hold no boundary points.
            let half = n as f64 * w + 0.3;
            let mut extended = reference.clone();
            let t0 = end_heading(&reference, false);
            let t1 = end_heading(&reference, true);
            extended.insert(0, reference[0] - t0 * 0.5);
            extended.push(reference[reference.len() - 1] + t1 * 0.5);
            let mut band = offset_polyline(&extended, -half);
            band.extend(offset_polyline(&extended, half).into_iter().rev());
            areas.push(DrivableArea {
                id: area_id,
                boundary: band,
            });
            area_id += 1;
            // Pedestrian crossings near intersection ends.
            if self.pedestrian_crossings {
                let rst = cumulative_lengths(&reference);
                let rlen = rst[rst.len() - 1];
                for (node, s_a, s_b) in [(a, 1.0, 4.0), (b, rlen - 1.0, rlen - 4.0)] {
                    if degree(node, &edges) < 3 || rlen < 12.0 {
                        continue;
                    }
                    let edge_at = |s: f64| {
                        let (p, seg) = point_at_station(&reference, &rst, s);
                        let d = reference[seg + 1] - reference[seg];
                        let nrm = Vector2::new(-d.y, d.x) / d.norm().max(1e-12);
                        vec![p + nrm * (half - 0.3), p - nrm * (half - 0.3)]
                    };
                    crossings.push(PedestrianCrossing {
                        id: area_id,
                        edge1: edge_at(s_a),
                        edge2: edge_at(s_b),
                    });
                    area_id += 1;
                }
            }
            roads.push(Road {
                a,
                b,
                forward,
                backward,
            });
        }

        // Intersections.
        for node in 0..nodes.len() {
            if degree(node, &edges) < 2 {
                continue;
            }
            // (road, lanes ending here) and (road, lanes starting here).
            let mut incoming: Vec<(usize, &Vec<RoadLane>)> = Vec::new();
            let mut outgoing: Vec<(usize, &Vec<RoadLane>)> = Vec::new();
            for (r, road) in roads.iter().enumerate() {
                if road.b == node {
                    incoming.push((r, &road.forward));
                    outgoing.push((r, &road.backward));
                }
                if road.a == node {
                    incoming.push((r, &road.backward));
                    outgoing.push((r, &road.forward));
                }
            }
            let mut hull_points: Vec<Point2<f64>> = Vec::new();
            let mut new_specs: Vec<LaneSegmentSpec> = Vec::new();
            let mut links: Vec<(LaneId, LaneId, LaneId)> = Vec::new();
            let last_in = |i: usize, k: usize| {
                let lanes: &Vec<RoadLane> = incoming[i].1;
                &specs[*lanes[k].spec_index.last().unwrap_or(&0)]
            };
            let first_out = |o: usize, k: usize| {
                let lanes: &Vec<RoadLane> = outgoing[o].1;
                &specs[lanes[k].spec_index[0]]
            };
            // Turn angle (degrees) from incoming road i to outgoing road o.
            let turn_deg = |i: usize, o: usize| {
                let cin = last_in(i, 0).centerline.clone().unwrap_or_default();
                let cout = first_out(o, 0).centerline.clone().unwrap_or_default();
                let hin = end_heading(&cin, true);
                let hout = end_heading(&cout, false);
                wrap_angle(hout.y.atan2(hout.x) - hin.y.atan2(hin.x)).to_degrees()
            };
            // (incoming road, lane, outgoing road, lane).
            let mut plan: Vec<(usize, usize, usize, usize)> = Vec::new();
            for i in 0..incoming.len() {
                for o in 0..outgoing.len() {
                    if incoming[i].0 == outgoing[o].0 {
                        continue;
                    }
                    let (n_in, n_out) = (incoming[i].1.len(), outgoing[o].1.len());
                    let deg = turn_deg(i, o);
                    if deg.abs() > 150.0 {
                        continue;
                    } else if deg.abs() <= 35.0 {
                        for k in 0..n_in.max(n_out) {
                            plan.push((i, k.min(n_in - 1), o, k.min(n_out - 1)));
                        }
                    } else if deg > 0.0 {
                        plan.push((i, 0, o, 0));
                    } else {
                        plan.push((i, n_in - 1, o, n_out - 1));
                    }
                }
            }
            // Every lane into the node continues and every lane out of it is fed: a lane
            // left out above takes the straightest way.
            for i in 0..incoming.len() {
                for k in 0..incoming[i].1.len() {
                    if plan.iter().any(|p| p.0 == i && p.1 == k) {
                        continue;
                    }
                    let best = (0..outgoing.len())
                        .filter(|&o| outgoing[o].0 != incoming[i].0)
                        .min_by(|&a, &b| turn_deg(i, a).abs().total_cmp(&turn_deg(i, b).abs()));
                    if let Some(o) = best {
                        plan.push((i, k, o, k.min(outgoing[o].1.len() - 1)));
                    }
                }
            }
            for o in 0..outgoing.len() {
                for k in 0..outgoing[o].1.len() {
                    if plan.iter().any(|p| p.2 == o && p.3 == k) {
                        continue;
                    }
                    let best = (0..incoming.len())
                        .filter(|&i| incoming[i].0 != outgoing[o].0)
                        .min_by(|&a, &b| turn_deg(a, o).abs().total_cmp(&turn_deg(b, o).abs()));
                    if let Some(i) = best {
                        plan.push((i, k.min(incoming[i].1.len() - 1), o, k));
                    }
                }
            }
            plan.sort_unstable();
            plan.dedup();
            for (i, ki, o, ko) in plan {
                let from = last_in(i, ki);
                let to = first_out(o, ko);
                let c0 = from.centerline.clone().unwrap_or_default();
                let c1 = to.centerline.clone().unwrap_or_default();
                let p0 = c0[c0.len() - 1];
                let p3 = c1[0];
                let d = (p3 - p0).norm();
                let t0 = end_heading(&c0, true);
                let t3 = end_heading(&c1, false);
                let center = bezier(p0, p0 + t0 * (0.4 * d), p3 - t3 * (0.4 * d), p3, 16);
                let left = offset_polyline(&center, 0.5 * w);
                let right = offset_polyline(&center, -0.5 * w);
                hull_points.extend(left.iter().chain(right.iter()).copied());
                let id = next_id;
                next_id += 1;
                links.push((from.id, id, to.id));
                new_specs.push(LaneSegmentSpec {
                    id,
                    lane_type: LaneType::Vehicle,
                    is_intersection: true,
                    left_boundary: left,
                    right_boundary: right,
                    left_mark_type: "NONE".into(),
                    right_mark_type: "NONE".into(),
                    centerline: Some(center),
                    successors: vec![to.id],
                    predecessors: vec![from.id],
                    ..LaneSegmentSpec::default()
                });
            }
            // Road ends at this node belong to the intersection area too.
            for (_, inl) in &incoming {
                for l in inl.iter() {
                    let s = &specs[*l.spec_index.last().unwrap_or(&0)];
                    hull_points.extend(s.left_boundary.last().copied());
                    hull_points.extend(s.right_boundary.last().copied());
                }
            }
            for (_, outl) in &outgoing {
                for l in outl.iter() {
                    let s = &specs[l.spec_index[0]];
                    hull_points.extend(s.left_boundary.first().copied());
                    hull_points.extend(s.right_boundary.first().copied());
                }
            }
            let hull = convex_hull(&hull_points);
            if hull.len() >= 3 {
                areas.push(DrivableArea {
                    id: area_id,
                    boundary: hull,
                });
                area_id += 1;
            }
            let by_id =
                |specs: &[LaneSegmentSpec], id: LaneId| specs.iter().position(|s| s.id == id);
            for (from, mid, to) in links {
                if let Some(i) = by_id(&specs, from) {
                    specs[i].successors.push(mid);
                }
                if let Some(i) = by_id(&specs, to) {
                    specs[i].predecessors.push(mid);
                }
            }
            specs.extend(new_specs);
        }

        let graph = LaneGraph::from_parts("<synthetic>", specs, areas, crossings)
            .map_err(|source| SyntheticMapError::Graph { seed, source })?;
        let components = graph.connected_components();
        if components != 1 {
            return Err(SyntheticMapError::Invalid {
                seed,
                reason: format!("{components} connected components"),
            });
        }
        if let Some(l) = graph
            .lanes()
            .iter()
            .find(|l| l.successors.is_empty() && l.predecessors.is_empty())
        {
            return Err(SyntheticMapError::Invalid {
                seed,
                reason: format!("lane {} has no successor and no predecessor", l.id),
            });
        }
        for l in graph.lanes() {
            if let Some(p) = l.centerline.iter().find(|p| !graph.in_drivable_area(p)) {
                return Err(SyntheticMapError::Invalid {
                    seed,
                    reason: format!(
                        "lane {}: centerline point ({:.2}, {:.2}) outside the drivable area",
                        l.id, p.x, p.y
                    ),
                });
            }
        }
        Ok(graph)
    }
}

/// Whether an undirected graph of `n` nodes is connected.
fn connected(n: usize, edges: &[(usize, usize)]) -> bool {
    if n == 0 {
        return true;
    }
    let mut seen = vec![false; n];
    let mut stack = vec![0];
    seen[0] = true;
    while let Some(x) = stack.pop() {
        for &(a, b) in edges {
            let y = if a == x {
                b
            } else if b == x {
                a
            } else {
                continue;
            };
            if y < n && !seen[y] {
                seen[y] = true;
                stack.push(y);
            }
        }
    }
    seen.into_iter().all(|s| s)
}

impl LaneGraph {
    /// The embedded default map of the daemon: [`SyntheticMapConfig::default`] with
    /// [`DEFAULT_MAP_SEED`] (a 2 x 3 grid of 4-way and T intersections).
    pub fn default_map() -> LaneGraph {
        match SyntheticMapConfig::default().generate(DEFAULT_MAP_SEED) {
            Ok(g) => g,
            // The default config and seed are fixed and tested; this cannot happen,
            // but an empty graph is a safe answer all the same.
            Err(_) => LaneGraph::empty(),
        }
    }

    /// A graph with no lanes and no areas.
    pub fn empty() -> LaneGraph {
        match LaneGraph::from_parts("<empty>", Vec::new(), Vec::new(), Vec::new()) {
            Ok(g) => g,
            Err(_) => unreachable!("an empty graph has nothing to check"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Isometry2;

    #[test]
    fn many_seeds_and_configs_give_valid_maps() {
        let configs = [
            SyntheticMapConfig::default(),
            SyntheticMapConfig {
                rows: 3,
                cols: 3,
                min_lanes: 2,
                max_lanes: 3,
                curve_probability: 1.0,
                max_curve_bulge: 0.2,
                ..SyntheticMapConfig::default()
            },
            SyntheticMapConfig {
                rows: 1,
                cols: 2,
                edge_stubs: false,
                drop_road_probability: 0.0,
                ..SyntheticMapConfig::default()
            },
        ];
        for c in &configs {
            for seed in 0..8 {
                let g = c.generate(seed).unwrap_or_else(|e| panic!("{e}"));
                assert_eq!(g.connected_components(), 1);
                assert!(g.centerline_share_in_drivable_area() == 1.0);
                assert!(g.lanes().iter().any(|l| l.is_intersection) || c.rows * c.cols == 2);
            }
        }
    }

    #[test]
    fn same_seed_same_map_other_seed_other_map() {
        let c = SyntheticMapConfig::default();
        let a = c.generate(3).unwrap().to_av2_json();
        assert_eq!(a, c.generate(3).unwrap().to_av2_json());
        assert_ne!(a, c.generate(4).unwrap().to_av2_json());
    }

    #[test]
    fn intersections_have_left_straight_and_right_turns() {
        let g = LaneGraph::default_map();
        let (mut left, mut right, mut straight) = (0, 0, 0);
        for l in g.lanes().iter().filter(|l| l.is_intersection) {
            let turn = wrap_angle(l.heading_at(l.length()) - l.heading_at(0.0)).to_degrees();
            if turn > 35.0 {
                left += 1;
            } else if turn < -35.0 {
                right += 1;
            } else {
                straight += 1;
            }
        }
        assert!(
            left > 0 && right > 0 && straight > 0,
            "{left} {right} {straight}"
        );
        // Some intersection has 3 roads (T) and some 4.
        let mut degrees: Vec<usize> = Vec::new();
        for l in g.lanes().iter().filter(|l| l.is_intersection) {
            let pred = l.predecessors[0];
            let n = g
                .successors_in_graph(pred)
                .iter()
                .filter(|s| g.lane(**s).is_some_and(|x| x.is_intersection))
                .count();
            degrees.push(n);
        }
        assert!(degrees.iter().any(|&d| d >= 3));
        // Multi-lane roads have same-direction neighbours.
        let multi = SyntheticMapConfig {
            min_lanes: 2,
            ..SyntheticMapConfig::default()
        }
        .generate(1)
        .unwrap();
        assert!(multi.lanes().iter().any(|l| {
            let (a, b) = multi.lane_change_neighbors(l.id);
            a.is_some() || b.is_some()
        }));
    }

    #[test]
    fn toml_round_trip_and_range_checks() {
        let c =
            SyntheticMapConfig::from_toml_str("rows = 3\ncols = 4\nlane_width = 3.2\n").unwrap();
        assert_eq!((c.rows, c.cols), (3, 4));
        assert_eq!(c.block_length, SyntheticMapConfig::default().block_length);
        let text = toml::to_string(&c).unwrap();
        assert_eq!(SyntheticMapConfig::from_toml_str(&text).unwrap(), c);
        assert!(SyntheticMapConfig::from_toml_str("lane_width = 9.0").is_err());
        assert!(SyntheticMapConfig::from_toml_str("rows = 1\ncols = 1").is_err());
        assert!(SyntheticMapConfig::from_toml_str("colour = 1").is_err());
    }

    #[test]
    fn writer_output_loads_back_the_same_graph() {
        let g = LaneGraph::default_map();
        let back = LaneGraph::from_av2_json_str(&g.to_av2_json()).unwrap();
        assert_eq!(back.lanes().len(), g.lanes().len());
        assert_eq!(back.drivable_areas().len(), g.drivable_areas().len());
        assert_eq!(
            back.pedestrian_crossings().len(),
            g.pedestrian_crossings().len()
        );
        for (a, b) in g.lanes().iter().zip(back.lanes()) {
            assert_eq!(a.id, b.id);
            assert_eq!(a.successors, b.successors);
            assert_eq!(a.predecessors, b.predecessors);
            assert_eq!(a.right_neighbor, b.right_neighbor);
            assert!((a.length() - b.length()).abs() < 1e-9);
        }
        let l = &g.lanes()[0];
        let p = l.point_at(1.0);
        let pose = Isometry2::new(nalgebra::Vector2::new(p.x, p.y), l.heading_at(1.0));
        assert_eq!(
            back.reachable_lanes(&pose, 80.0).len(),
            g.reachable_lanes(&pose, 80.0).len()
        );
    }
}
