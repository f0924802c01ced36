//! The lane graph: lane segments, drivable areas, pedestrian crossings, and the
//! indices built over them once at load.

use crate::MapError;
use crate::bounds;
use crate::geometry::{
    bounding_box, cumulative_lengths, heading_difference, point_at_station, project_on_polyline,
    resample_count, segment_heading,
};
use nalgebra::Point2;
use rstar::{AABB, PointDistance, RTree, RTreeObject};
use std::collections::HashMap;

/// Id of a lane segment, as in the Argoverse 2 map files.
pub type LaneId = u64;

/// What uses a lane (the Argoverse 2 lane types).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum LaneType {
    /// Cars, trucks, motorcycles.
    #[default]
    Vehicle,
    /// Bicycles.
    Bike,
    /// Buses.
    Bus,
}

impl LaneType {
    /// All lane types, in the order of [`LaneType::code`].
    pub const ALL: [LaneType; 3] = [LaneType::Vehicle, LaneType::Bike, LaneType::Bus];

    /// The Argoverse 2 name: `VEHICLE`, `BIKE`, `BUS`.
    pub fn av2_name(self) -> &'static str {
        match self {
            LaneType::Vehicle => "VEHICLE",
            LaneType::Bike => "BIKE",
            LaneType::Bus => "BUS",
        }
    }

    /// The lane type of an Argoverse 2 name, `None` when unknown.
    pub fn from_av2_name(name: &str) -> Option<LaneType> {
        match name {
            "VEHICLE" => Some(LaneType::Vehicle),
            "BIKE" => Some(LaneType::Bike),
            "BUS" => Some(LaneType::Bus),
            _ => None,
        }
    }

    /// A small integer code (0 vehicle, 1 bike, 2 bus), e.g. for a model feature.
    pub fn code(self) -> u8 {
        self as u8
    }
}

/// One lane segment: a directed stretch of lane with its boundaries and centerline.
///
/// Successor, predecessor and neighbour ids are kept as the file gives them; ids that
/// name no lane of this graph are map-edge exits (see [`MapStats`]).
#[derive(Debug, Clone, PartialEq)]
pub struct LaneSegment {
    /// Lane segment id.
    pub id: LaneId,
    /// Who uses the lane.
    pub lane_type: LaneType,
    /// Whether the segment lies inside an intersection.
    pub is_intersection: bool,
    /// Left boundary, in the driving direction, at least two points.
    pub left_boundary: Vec<Point2<f64>>,
    /// Right boundary, in the driving direction, at least two points.
    pub right_boundary: Vec<Point2<f64>>,
    /// AV2 mark type of the left boundary (`SOLID_WHITE`, `DASHED_YELLOW`, `NONE`, ...).
    pub left_mark_type: String,
    /// AV2 mark type of the right boundary.
    pub right_mark_type: String,
    /// Centerline in the driving direction (from the file, or derived from the
    /// boundaries), at least two points.
    pub centerline: Vec<Point2<f64>>,
    /// Arc length of each centerline vertex from the start (first 0, last the length).
    pub stations: Vec<f64>,
    /// Lane width at each centerline vertex, metres.
    pub widths: Vec<f64>,
    /// Mean lane width, metres.
    pub width: f64,
    /// Ids of the lane segments that follow this one.
    pub successors: Vec<LaneId>,
    /// Ids of the lane segments that lead into this one.
    pub predecessors: Vec<LaneId>,
    /// Id of the lane segment to the left, if any (it may run the other way).
    pub left_neighbor: Option<LaneId>,
    /// Id of the lane segment to the right, if any (it may run the other way).
    pub right_neighbor: Option<LaneId>,
}

impl LaneSegment {
    /// Length of the centerline, metres.
    pub fn length(&self) -> f64 {
        self.stations.last().copied().unwrap_or(0.0)
    }

    /// The centerline point at arc length `station` (clamped to the lane).
    pub fn point_at(&self, station: f64) -> Point2<f64> {
        point_at_station(&self.centerline, &self.stations, station).0
    }

    /// The lane heading (radians) at arc length `station`.
    pub fn heading_at(&self, station: f64) -> f64 {
        let (_, seg) = point_at_station(&self.centerline, &self.stations, station);
        segment_heading(&self.centerline, seg)
    }

    /// The lane width at arc length `station` (linear between vertices).
    pub fn width_at(&self, station: f64) -> f64 {
        let n = self.stations.len();
        if n < 2 {
            return self.width;
        }
        let i = self
            .stations
            .partition_point(|&s| s <= station)
            .clamp(1, n - 1);
        let (s0, s1) = (self.stations[i - 1], self.stations[i]);
        let t = if s1 > s0 {
            ((station - s0) / (s1 - s0)).clamp(0.0, 1.0)
        } else {
            0.0
        };
        self.widths[i - 1] * (1.0 - t) + self.widths[i] * t
    }
}

/// A drivable-area polygon.
#[derive(Debug, Clone, PartialEq)]
pub struct DrivableArea {
    /// Area id.
    pub id: u64,
    /// Boundary polygon (closing edge implied), at least three points.
    pub boundary: Vec<Point2<f64>>,
}

/// A pedestrian crossing, given by its two long edges.
#[derive(Debug, Clone, PartialEq)]
pub struct PedestrianCrossing {
    /// Crossing id.
    pub id: u64,
    /// First edge, at least two points.
    pub edge1: Vec<Point2<f64>>,
    /// Second edge, at least two points.
    pub edge2: Vec<Point2<f64>>,
}

impl PedestrianCrossing {
    /// The crossing as a closed polygon: edge1 then edge2 reversed.
    pub fn polygon(&self) -> Vec<Point2<f64>> {
        let mut p = self.edge1.clone();
        p.extend(self.edge2.iter().rev());
        p
    }
}

/// Counts that describe a loaded graph, map-edge exits included.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct MapStats {
    /// Lane segments.
    pub lanes: usize,
    /// Drivable-area polygons.
    pub drivable_areas: usize,
    /// Pedestrian crossings.
    pub pedestrian_crossings: usize,
    /// Successor and predecessor references, all.
    pub connection_refs: usize,
    /// Successor and predecessor references to lanes outside the file (map-edge exits).
    pub connection_exits: usize,
    /// Left/right neighbour references, all.
    pub neighbor_refs: usize,
    /// Neighbour references to lanes outside the file.
    pub neighbor_exits: usize,
    /// Lanes whose centerline was derived from the boundaries.
    pub derived_centerlines: usize,
}

/// A lane segment as given to [`LaneGraph::from_parts`]: everything but the derived data.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LaneSegmentSpec {
    /// Lane segment id.
    pub id: LaneId,
    /// Who uses the lane.
    pub lane_type: LaneType,
    /// Whether the segment lies inside an intersection.
    pub is_intersection: bool,
    /// Left boundary in the driving direction.
    pub left_boundary: Vec<Point2<f64>>,
    /// Right boundary in the driving direction.
    pub right_boundary: Vec<Point2<f64>>,
    /// Left mark type (AV2 name); empty means `NONE`.
    pub left_mark_type: String,
    /// Right mark type (AV2 name); empty means `NONE`.
    pub right_mark_type: String,
    /// Centerline; `None` derives it from the boundaries.
    pub centerline: Option<Vec<Point2<f64>>>,
    /// Successor ids.
    pub successors: Vec<LaneId>,
    /// Predecessor ids.
    pub predecessors: Vec<LaneId>,
    /// Left neighbour id.
    pub left_neighbor: Option<LaneId>,
    /// Right neighbour id.
    pub right_neighbor: Option<LaneId>,
}

/// One centerline segment in the R*-tree.
#[derive(Debug, Clone, Copy)]
pub(crate) struct CenterlineSegment {
    pub(crate) lane: u32,
    pub(crate) segment: u32,
    a: [f64; 2],
    b: [f64; 2],
}

impl RTreeObject for CenterlineSegment {
    type Envelope = AABB<[f64; 2]>;
    fn envelope(&self) -> Self::Envelope {
        AABB::from_corners(self.a, self.b)
    }
}

impl PointDistance for CenterlineSegment {
    fn distance_2(&self, p: &[f64; 2]) -> f64 {
        let (_, d2) = crate::geometry::project_on_segment(
            &Point2::new(p[0], p[1]),
            &Point2::new(self.a[0], self.a[1]),
            &Point2::new(self.b[0], self.b[1]),
        );
        d2
    }
}

/// The bounding box of one drivable-area polygon in the R*-tree.
#[derive(Debug, Clone, Copy)]
pub(crate) struct AreaBox {
    pub(crate) area: u32,
    lo: [f64; 2],
    hi: [f64; 2],
}

impl RTreeObject for AreaBox {
    type Envelope = AABB<[f64; 2]>;
    fn envelope(&self) -> Self::Envelope {
        AABB::from_corners(self.lo, self.hi)
    }
}

/// Same-direction test of a neighbour: heading difference at mid-lane under 90 degrees.
fn same_direction(a: &LaneSegment, b: &LaneSegment) -> bool {
    let sa = a.length() / 2.0;
    let pa = a.point_at(sa);
    let pb = project_on_polyline(&b.centerline, &b.stations, &pa);
    heading_difference(a.heading_at(sa), b.heading_at(pb.station)) < std::f64::consts::FRAC_PI_2
}

/// The HD-map lane graph with its spatial indices. Immutable once built; share it
/// between threads with an `Arc`.
#[derive(Debug, Clone)]
pub struct LaneGraph {
    pub(crate) lanes: Vec<LaneSegment>,
    pub(crate) index: HashMap<LaneId, u32>,
    /// Per lane: indices of successors inside the graph.
    pub(crate) successors: Vec<Vec<u32>>,
    /// Per lane: indices of predecessors inside the graph.
    pub(crate) predecessors: Vec<Vec<u32>>,
    /// Per lane: left neighbour inside the graph that runs the same way.
    pub(crate) left_same: Vec<Option<u32>>,
    /// Per lane: right neighbour inside the graph that runs the same way.
    pub(crate) right_same: Vec<Option<u32>>,
    /// Per lane: centerline bounding box.
    pub(crate) lane_boxes: Vec<([f64; 2], [f64; 2])>,
    pub(crate) drivable_areas: Vec<DrivableArea>,
    pub(crate) pedestrian_crossings: Vec<PedestrianCrossing>,
    pub(crate) segment_tree: RTree<CenterlineSegment>,
    pub(crate) area_tree: RTree<AreaBox>,
    pub(crate) stats: MapStats,
    /// Widest mean lane width, metres.
    pub(crate) max_width: f64,
    /// Every lane's centerline resampled at one spacing, built by the first
    /// [`LaneGraph::polylines_near`] (the model asks for the same spacing every time).
    pub(crate) resampled: std::sync::OnceLock<ResampledCenterlines>,
    /// Every lane cut into pieces at one cut, indexed, built by the first
    /// [`LaneGraph::pieces_near`] or [`LaneGraph::prepare_pieces`].
    pub(crate) pieces: std::sync::OnceLock<crate::query::LanePieces>,
}

/// Every lane's centerline resampled at `spacing` metres, lane by lane index.
#[derive(Debug, Clone)]
pub(crate) struct ResampledCenterlines {
    pub(crate) spacing: f64,
    pub(crate) lanes: Vec<Vec<Point2<f64>>>,
}

/// Points per metre of a derived centerline (one every `DERIVED_SPACING` metres).
const DERIVED_SPACING: f64 = 1.0;
/// Most points of a derived centerline.
const DERIVED_MAX_POINTS: usize = 400;

fn check_points(
    file: &str,
    element: &'static str,
    id: u64,
    field: &'static str,
    points: &[Point2<f64>],
    needed: usize,
) -> Result<(), MapError> {
    if points.len() < needed {
        return Err(MapError::TooFewPoints {
            file: file.to_string(),
            element,
            id,
            field,
            points: points.len(),
            needed,
        });
    }
    if points.len() > bounds::MAX_POLYLINE_POINTS {
        return Err(MapError::TooManyPoints {
            file: file.to_string(),
            element,
            id,
            field,
            points: points.len(),
            max: bounds::MAX_POLYLINE_POINTS,
        });
    }
    if points.iter().any(|p| !p.x.is_finite() || !p.y.is_finite()) {
        return Err(MapError::NonFinite {
            file: file.to_string(),
            element,
            id,
            field,
        });
    }
    if let Some(value) = points
        .iter()
        .flat_map(|p| [p.x, p.y])
        .find(|v| v.abs() > bounds::MAX_COORDINATE_M)
    {
        return Err(MapError::CoordinateOutOfRange {
            file: file.to_string(),
            element,
            id,
            field,
            value,
            max: bounds::MAX_COORDINATE_M,
        });
    }
    Ok(())
}

/// Checks a checked lane polyline's length against [`bounds::MAX_LANE_LENGTH_M`].
fn check_lane_length(
    file: &str,
    id: u64,
    field: &'static str,
    points: &[Point2<f64>],
) -> Result<(), MapError> {
    let length = crate::geometry::polyline_length(points);
    if length > bounds::MAX_LANE_LENGTH_M {
        return Err(MapError::LaneTooLong {
            file: file.to_string(),
            id,
            field,
            length,
            max: bounds::MAX_LANE_LENGTH_M,
        });
    }
    Ok(())
}

/// Checks a lane's link list against [`bounds::MAX_LINKS_PER_LANE`].
fn check_links(file: &str, id: u64, field: &'static str, ids: &[LaneId]) -> Result<(), MapError> {
    if ids.len() > bounds::MAX_LINKS_PER_LANE {
        return Err(MapError::TooManyLinks {
            file: file.to_string(),
            id,
            field,
            count: ids.len(),
            max: bounds::MAX_LINKS_PER_LANE,
        });
    }
    Ok(())
}

/// Derives a centerline from two boundaries: both resampled to the same number of
/// points by arc length, then averaged (as the Argoverse 2 API does).
pub(crate) fn derive_centerline(left: &[Point2<f64>], right: &[Point2<f64>]) -> Vec<Point2<f64>> {
    let len =
        0.5 * (crate::geometry::polyline_length(left) + crate::geometry::polyline_length(right));
    // `len` is bounded for a checked lane; the `min` keeps the cast exact for any input.
    let n = ((len / DERIVED_SPACING)
        .ceil()
        .min(DERIVED_MAX_POINTS as f64) as usize
        + 1)
    .max(left.len())
    .max(right.len())
    .clamp(2, DERIVED_MAX_POINTS);
    let l = resample_count(left, n);
    let r = resample_count(right, n);
    l.iter()
        .zip(r.iter())
        .map(|(a, b)| Point2::new(0.5 * (a.x + b.x), 0.5 * (a.y + b.y)))
        .collect()
}

impl LaneGraph {
    /// Builds a graph from its parts: checks every polyline, derives missing
    /// centerlines, widths and stations, resolves ids and builds the R*-trees.
    /// `file` names the source in errors. Linear in the size of the map apart from
    /// the R*-tree bulk loads (n log n).
    pub fn from_parts(
        file: &str,
        specs: Vec<LaneSegmentSpec>,
        drivable_areas: Vec<DrivableArea>,
        pedestrian_crossings: Vec<PedestrianCrossing>,
    ) -> Result<LaneGraph, MapError> {
        let mut stats = MapStats {
            lanes: specs.len(),
            drivable_areas: drivable_areas.len(),
            pedestrian_crossings: pedestrian_crossings.len(),
            ..MapStats::default()
        };
        let mut lanes = Vec::with_capacity(specs.len());
        for spec in specs {
            const E: &str = "lane segment";
            check_points(
                file,
                E,
                spec.id,
                "left_lane_boundary",
                &spec.left_boundary,
                2,
            )?;
            check_points(
                file,
                E,
                spec.id,
                "right_lane_boundary",
                &spec.right_boundary,
                2,
            )?;
            check_lane_length(file, spec.id, "left_lane_boundary", &spec.left_boundary)?;
            check_lane_length(file, spec.id, "right_lane_boundary", &spec.right_boundary)?;
            check_links(file, spec.id, "successors", &spec.successors)?;
            check_links(file, spec.id, "predecessors", &spec.predecessors)?;
            let centerline = match spec.centerline {
                Some(c) => {
                    check_points(file, E, spec.id, "centerline", &c, 2)?;
                    check_lane_length(file, spec.id, "centerline", &c)?;
                    c
                }
                None => {
                    stats.derived_centerlines += 1;
                    derive_centerline(&spec.left_boundary, &spec.right_boundary)
                }
            };
            let stations = cumulative_lengths(&centerline);
            let lst = cumulative_lengths(&spec.left_boundary);
            let rst = cumulative_lengths(&spec.right_boundary);
            let widths: Vec<f64> = centerline
                .iter()
                .map(|p| {
                    project_on_polyline(&spec.left_boundary, &lst, p).distance
                        + project_on_polyline(&spec.right_boundary, &rst, p).distance
                })
                .collect();
            let width = widths.iter().sum::<f64>() / widths.len() as f64;
            let mark = |m: String| if m.is_empty() { "NONE".to_string() } else { m };
            lanes.push(LaneSegment {
                id: spec.id,
                lane_type: spec.lane_type,
                is_intersection: spec.is_intersection,
                left_boundary: spec.left_boundary,
                right_boundary: spec.right_boundary,
                left_mark_type: mark(spec.left_mark_type),
                right_mark_type: mark(spec.right_mark_type),
                centerline,
                stations,
                widths,
                width,
                successors: spec.successors,
                predecessors: spec.predecessors,
                left_neighbor: spec.left_neighbor,
                right_neighbor: spec.right_neighbor,
            });
        }
        lanes.sort_by_key(|l| l.id);
        let mut index = HashMap::with_capacity(lanes.len());
        for (i, l) in lanes.iter().enumerate() {
            if index.insert(l.id, i as u32).is_some() {
                return Err(MapError::DuplicateLane {
                    file: file.to_string(),
                    lane_id: l.id,
                });
            }
        }
        for a in &drivable_areas {
            check_points(file, "drivable area", a.id, "area_boundary", &a.boundary, 3)?;
        }
        for c in &pedestrian_crossings {
            check_points(file, "pedestrian crossing", c.id, "edge1", &c.edge1, 2)?;
            check_points(file, "pedestrian crossing", c.id, "edge2", &c.edge2, 2)?;
        }

        let resolve = |ids: &[LaneId], refs: &mut usize, exits: &mut usize| -> Vec<u32> {
            let mut out = Vec::with_capacity(ids.len());
            for id in ids {
                *refs += 1;
                match index.get(id) {
                    Some(&i) => out.push(i),
                    None => *exits += 1,
                }
            }
            out
        };
        let mut successors = Vec::with_capacity(lanes.len());
        let mut predecessors = Vec::with_capacity(lanes.len());
        let mut left_same = Vec::with_capacity(lanes.len());
        let mut right_same = Vec::with_capacity(lanes.len());
        let mut lane_boxes = Vec::with_capacity(lanes.len());
        let mut segments = Vec::new();
        for (i, l) in lanes.iter().enumerate() {
            successors.push(resolve(
                &l.successors,
                &mut stats.connection_refs,
                &mut stats.connection_exits,
            ));
            predecessors.push(resolve(
                &l.predecessors,
                &mut stats.connection_refs,
                &mut stats.connection_exits,
            ));
            let mut neighbor = |id: Option<LaneId>| -> Option<u32> {
                let id = id?;
                stats.neighbor_refs += 1;
                match index.get(&id) {
                    Some(&j) if same_direction(l, &lanes[j as usize]) => Some(j),
                    Some(_) => None,
                    None => {
                        stats.neighbor_exits += 1;
                        None
                    }
                }
            };
            left_same.push(neighbor(l.left_neighbor));
            right_same.push(neighbor(l.right_neighbor));
            lane_boxes.push(bounding_box(&l.centerline).unwrap_or(([0.0; 2], [0.0; 2])));
            for s in 0..l.centerline.len() - 1 {
                let (a, b) = (l.centerline[s], l.centerline[s + 1]);
                segments.push(CenterlineSegment {
                    lane: i as u32,
                    segment: s as u32,
                    a: [a.x, a.y],
                    b: [b.x, b.y],
                });
            }
        }
        // Sensor-log maps often leave `predecessors` empty: links known from either end
        // count for both, so the walk and the lane matching see every link.
        for i in 0..lanes.len() {
            let succ_i: Vec<u32> = successors[i].clone();
            for j in succ_i {
                let j = j as usize;
                if !predecessors[j].contains(&(i as u32)) {
                    predecessors[j].push(i as u32);
                }
            }
            let pred_i: Vec<u32> = predecessors[i].clone();
            for j in pred_i {
                let j = j as usize;
                if !successors[j].contains(&(i as u32)) {
                    successors[j].push(i as u32);
                }
            }
        }
        let boxes: Vec<AreaBox> = drivable_areas
            .iter()
            .enumerate()
            .filter_map(|(i, a)| {
                let (lo, hi) = bounding_box(&a.boundary)?;
                Some(AreaBox {
                    area: i as u32,
                    lo,
                    hi,
                })
            })
            .collect();
        let max_width = lanes.iter().map(|l| l.width).fold(0.0, f64::max);
        Ok(LaneGraph {
            lanes,
            index,
            successors,
            predecessors,
            left_same,
            right_same,
            lane_boxes,
            drivable_areas,
            pedestrian_crossings,
            segment_tree: RTree::bulk_load(segments),
            area_tree: RTree::bulk_load(boxes),
            stats,
            max_width,
            resampled: std::sync::OnceLock::new(),
            pieces: std::sync::OnceLock::new(),
        })
    }

    /// All lane segments, sorted by id.
    pub fn lanes(&self) -> &[LaneSegment] {
        &self.lanes
    }

    /// The lane segment with this id, if it is in the graph.
    pub fn lane(&self, id: LaneId) -> Option<&LaneSegment> {
        self.index.get(&id).map(|&i| &self.lanes[i as usize])
    }

    /// Whether a lane with this id is in the graph.
    pub fn contains_lane(&self, id: LaneId) -> bool {
        self.index.contains_key(&id)
    }

    /// Drivable-area polygons.
    pub fn drivable_areas(&self) -> &[DrivableArea] {
        &self.drivable_areas
    }

    /// Pedestrian crossings.
    pub fn pedestrian_crossings(&self) -> &[PedestrianCrossing] {
        &self.pedestrian_crossings
    }

    /// Counts, map-edge exits included.
    pub fn stats(&self) -> MapStats {
        self.stats
    }

    /// Successors of a lane that are in the graph (map-edge exits left out), including
    /// lanes that name this one as their predecessor.
    pub fn successors_in_graph(&self, id: LaneId) -> Vec<LaneId> {
        self.lane_ids(
            self.index
                .get(&id)
                .map(|&i| &self.successors[i as usize][..]),
        )
    }

    /// Predecessors of a lane that are in the graph, including lanes that name this one
    /// as their successor.
    pub fn predecessors_in_graph(&self, id: LaneId) -> Vec<LaneId> {
        self.lane_ids(
            self.index
                .get(&id)
                .map(|&i| &self.predecessors[i as usize][..]),
        )
    }

    /// The left and right neighbours of a lane that are in the graph and run the same
    /// way (the lanes a vehicle may change to): `(left, right)`.
    pub fn lane_change_neighbors(&self, id: LaneId) -> (Option<LaneId>, Option<LaneId>) {
        match self.index.get(&id) {
            Some(&i) => (
                self.left_same[i as usize].map(|j| self.lanes[j as usize].id),
                self.right_same[i as usize].map(|j| self.lanes[j as usize].id),
            ),
            None => (None, None),
        }
    }

    fn lane_ids(&self, idx: Option<&[u32]>) -> Vec<LaneId> {
        idx.unwrap_or(&[])
            .iter()
            .map(|&j| self.lanes[j as usize].id)
            .collect()
    }

    /// Bounding box of every centerline and drivable area: `(min, max)` corners.
    pub fn bounds(&self) -> Option<(Point2<f64>, Point2<f64>)> {
        let mut pts: Vec<Point2<f64>> = Vec::new();
        for (lo, hi) in &self.lane_boxes {
            pts.push(Point2::new(lo[0], lo[1]));
            pts.push(Point2::new(hi[0], hi[1]));
        }
        for a in &self.drivable_areas {
            pts.extend(a.boundary.iter().copied());
        }
        let (lo, hi) = bounding_box(&pts)?;
        Some((Point2::new(lo[0], lo[1]), Point2::new(hi[0], hi[1])))
    }

    /// Number of weakly connected components of the lane graph (successor,
    /// predecessor and neighbour links inside the graph). 0 for an empty graph.
    pub fn connected_components(&self) -> usize {
        let n = self.lanes.len();
        let mut parent: Vec<usize> = (0..n).collect();
        fn find(p: &mut [usize], mut x: usize) -> usize {
            while p[x] != x {
                p[x] = p[p[x]];
                x = p[x];
            }
            x
        }
        let mut union = |a: usize, b: usize| {
            let (ra, rb) = (find(&mut parent, a), find(&mut parent, b));
            if ra != rb {
                parent[ra] = rb;
            }
        };
        for i in 0..n {
            for &j in self.successors[i].iter().chain(&self.predecessors[i]) {
                union(i, j as usize);
            }
            for j in [self.left_same[i], self.right_same[i]]
                .into_iter()
                .flatten()
            {
                union(i, j as usize);
            }
            for id in [self.lanes[i].left_neighbor, self.lanes[i].right_neighbor]
                .into_iter()
                .flatten()
            {
                if let Some(&j) = self.index.get(&id) {
                    union(i, j as usize);
                }
            }
        }
        (0..n).filter(|&i| find(&mut parent, i) == i).count()
    }

    /// Lanes with no successor, predecessor or neighbour at all (not even one outside
    /// the file): isolated lane segments.
    pub fn isolated_lanes(&self) -> Vec<LaneId> {
        self.lanes
            .iter()
            .filter(|l| {
                l.successors.is_empty()
                    && l.predecessors.is_empty()
                    && l.left_neighbor.is_none()
                    && l.right_neighbor.is_none()
            })
            .map(|l| l.id)
            .collect()
    }

    /// Share of centerline vertices (over all lanes) that lie in the drivable area.
    pub fn centerline_share_in_drivable_area(&self) -> f64 {
        let mut total = 0usize;
        let mut inside = 0usize;
        for l in &self.lanes {
            for p in &l.centerline {
                total += 1;
                if self.in_drivable_area(p) {
                    inside += 1;
                }
            }
        }
        if total == 0 {
            1.0
        } else {
            inside as f64 / total as f64
        }
    }
}
