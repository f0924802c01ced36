//! Spatial queries on the R*-trees: nearest lanes, lanes within a radius, point in
//! drivable area, and map polylines near a pose for the model.

use crate::geometry::{
    heading_difference, point_in_polygon, project_on_polyline_segment, resample_spacing,
    segment_heading,
};
use crate::graph::{LaneGraph, LaneId, LaneType, ResampledCenterlines};
use std::borrow::Cow;

use nalgebra::{Isometry2, Point2, Vector2};
use rstar::{AABB, PointDistance, RTree, RTreeObject};

/// Where a point lies relative to one lane segment's centerline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LaneProjection {
    /// The lane segment.
    pub lane_id: LaneId,
    /// Distance from the point to the centerline, metres.
    pub distance: f64,
    /// Arc length along the centerline of the nearest centerline point, metres.
    pub station: f64,
    /// Signed lateral offset from the centerline: positive on the left.
    pub offset: f64,
    /// Heading of the lane at the nearest point, radians.
    pub lane_heading: f64,
    /// The nearest centerline point.
    pub point: Point2<f64>,
}

/// A lane matched to a pose: where the pose lies on it and how well its heading agrees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LaneMatch {
    /// The lane segment.
    pub lane_id: LaneId,
    /// Distance from the pose's position to the centerline, metres.
    pub distance: f64,
    /// Absolute difference between the pose's heading and the lane's, in `[0, pi]`.
    pub heading_difference: f64,
    /// Arc length along the centerline of the nearest centerline point, metres.
    pub station: f64,
    /// Signed lateral offset from the centerline: positive on the left.
    pub offset: f64,
    /// Heading of the lane at the nearest point, radians.
    pub lane_heading: f64,
    /// The nearest centerline point.
    pub point: Point2<f64>,
}

impl LaneMatch {
    /// The match of a projection for a pose of heading `heading`.
    pub fn from_projection(p: &LaneProjection, heading: f64) -> LaneMatch {
        LaneMatch {
            lane_id: p.lane_id,
            distance: p.distance,
            heading_difference: heading_difference(heading, p.lane_heading),
            station: p.station,
            offset: p.offset,
            lane_heading: p.lane_heading,
            point: p.point,
        }
    }
}

/// A piece of lane centerline near a pose, resampled at fixed spacing, in the frame
/// asked for. What the model turns into a map-polyline token.
#[derive(Debug, Clone, PartialEq)]
pub struct MapPolyline {
    /// The lane segment the piece comes from.
    pub lane_id: LaneId,
    /// Its lane type.
    pub lane_type: LaneType,
    /// Whether the lane lies in an intersection.
    pub is_intersection: bool,
    /// Index of the piece along its lane (0 is the lane's start).
    pub piece: usize,
    /// Points, in the requested frame, `spacing` apart (the last gap of a lane may be
    /// shorter); between 2 and `points_per_polyline` points.
    pub points: Vec<Point2<f64>>,
    /// Unit driving direction at each point, in the requested frame.
    pub directions: Vec<Vector2<f64>>,
    /// Distance from the frame's origin to the nearest point of the piece, metres.
    pub distance: f64,
}

impl LaneGraph {
    /// Projects a point onto lane `lane` (an index) at centerline segment `segment`.
    pub(crate) fn project_on_lane_segment(
        &self,
        lane: u32,
        segment: u32,
        p: &Point2<f64>,
    ) -> LaneProjection {
        let l = &self.lanes[lane as usize];
        let pr = project_on_polyline_segment(&l.centerline, &l.stations, segment as usize, p);
        LaneProjection {
            lane_id: l.id,
            distance: pr.distance,
            station: pr.station,
            offset: pr.offset,
            lane_heading: segment_heading(&l.centerline, segment as usize),
            point: pr.point,
        }
    }

    /// Nearest lane projections of a point, at most `max_lanes`, none farther than
    /// `max_distance`, nearest first; with lane indices.
    pub(crate) fn nearest_projections(
        &self,
        p: &Point2<f64>,
        max_lanes: usize,
        max_distance: f64,
    ) -> Vec<(u32, LaneProjection)> {
        if max_lanes == 0 || max_distance.is_nan() || max_distance < 0.0 {
            return Vec::new();
        }
        // Every segment within reach, each lane's nearest kept: the same lanes and
        // projections as walking the segments nearest first, without the walk's heap.
        let mut nearest: Vec<(f64, u32, u32)> = Vec::new(); // squared distance, lane, segment
        for seg in self
            .segment_tree
            .locate_within_distance([p.x, p.y], max_distance * max_distance)
        {
            let d2 = seg.distance_2(&[p.x, p.y]);
            match nearest.iter_mut().find(|(_, l, _)| *l == seg.lane) {
                Some(best) => {
                    if (d2, seg.segment) < (best.0, best.2) {
                        *best = (d2, seg.lane, seg.segment);
                    }
                }
                None => nearest.push((d2, seg.lane, seg.segment)),
            }
        }
        // Nearest first; equal distances (lanes that meet at a fork) in lane order.
        nearest.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        nearest.truncate(max_lanes);
        nearest
            .into_iter()
            .map(|(_, lane, segment)| (lane, self.project_on_lane_segment(lane, segment, p)))
            .collect()
    }

    /// The lanes nearest to a pose (position and heading), at most `max_lanes`, none
    /// farther than `max_distance` metres, nearest first. Each carries the distance,
    /// the heading difference and the station along the lane.
    pub fn nearest_lanes(
        &self,
        pose: &Isometry2<f64>,
        max_lanes: usize,
        max_distance: f64,
    ) -> Vec<LaneMatch> {
        let p = Point2::from(pose.translation.vector);
        let heading = pose.rotation.angle();
        self.nearest_projections(&p, max_lanes, max_distance)
            .iter()
            .map(|(_, pr)| LaneMatch::from_projection(pr, heading))
            .collect()
    }

    /// The nearest lane to a point, if one is within `max_distance` metres.
    pub fn nearest_lane(&self, p: &Point2<f64>, max_distance: f64) -> Option<LaneProjection> {
        self.nearest_projections(p, 1, max_distance)
            .first()
            .map(|(_, pr)| *pr)
    }

    /// Every lane whose centerline passes within `radius` metres of a point, nearest
    /// first, with where the point projects onto it.
    pub fn lanes_within(&self, p: &Point2<f64>, radius: f64) -> Vec<LaneProjection> {
        self.projections_within(p, radius)
            .into_iter()
            .map(|(_, pr)| pr)
            .collect()
    }

    /// [`LaneGraph::lanes_within`] with lane indices.
    pub(crate) fn projections_within(
        &self,
        p: &Point2<f64>,
        radius: f64,
    ) -> Vec<(u32, LaneProjection)> {
        let mut out: Vec<(u32, LaneProjection)> = Vec::new();
        for seg in self
            .segment_tree
            .locate_within_distance([p.x, p.y], radius * radius)
        {
            let pr = self.project_on_lane_segment(seg.lane, seg.segment, p);
            match out.iter_mut().find(|(l, _)| *l == seg.lane) {
                Some((_, best)) => {
                    if pr.distance < best.distance {
                        *best = pr;
                    }
                }
                None => out.push((seg.lane, pr)),
            }
        }
        out.sort_by(|a, b| a.1.distance.total_cmp(&b.1.distance));
        out
    }

    /// Whether a point lies in a drivable-area polygon.
    pub fn in_drivable_area(&self, p: &Point2<f64>) -> bool {
        let q = AABB::from_point([p.x, p.y]);
        self.area_tree
            .locate_in_envelope_intersecting(q)
            .any(|b| point_in_polygon(&self.drivable_areas[b.area as usize].boundary, p))
    }

    /// Lane centerline pieces near a frame (for instance an agent's pose), in that
    /// frame: every lane within `radius` metres of the frame's origin is resampled
    /// every `spacing` metres, cut into pieces of `points_per_polyline` points
    /// (consecutive pieces share their end point), and the pieces whose nearest point is
    /// within `radius` are kept, nearest first, at most `max_polylines`.
    pub fn polylines_near(
        &self,
        frame: &Isometry2<f64>,
        radius: f64,
        max_polylines: usize,
        points_per_polyline: usize,
        spacing: f64,
    ) -> Vec<MapPolyline> {
        let mut out = Vec::new();
        if max_polylines == 0 || points_per_polyline < 2 || spacing <= 0.0 || !spacing.is_finite() {
            return out;
        }
        let origin = Point2::from(frame.translation.vector);
        for (index, _) in self.projections_within(&origin, radius) {
            let lane = &self.lanes[index as usize];
            let pts = self.resampled_lane(index as usize, spacing);
            if pts.len() < 2 {
                continue;
            }
            let local: Vec<Point2<f64>> = pts
                .iter()
                .map(|p| frame.inverse_transform_point(p))
                .collect();
            let dirs: Vec<Vector2<f64>> = (0..local.len())
                .map(|i| {
                    let (a, b) = if i + 1 < local.len() {
                        (local[i], local[i + 1])
                    } else {
                        (local[i - 1], local[i])
                    };
                    crate::geometry::direction(&a, &b, Vector2::x())
                })
                .collect();
            for (piece, (start, end)) in piece_ranges(local.len(), points_per_polyline).enumerate()
            {
                let points = local[start..=end].to_vec();
                let distance = points
                    .iter()
                    .map(|p| p.coords.norm())
                    .fold(f64::INFINITY, f64::min);
                if distance <= radius {
                    out.push(MapPolyline {
                        lane_id: lane.id,
                        lane_type: lane.lane_type,
                        is_intersection: lane.is_intersection,
                        piece,
                        points,
                        directions: dirs[start..=end].to_vec(),
                        distance,
                    });
                }
            }
        }
        out.sort_by(|a, b| {
            a.distance
                .total_cmp(&b.distance)
                .then(a.lane_id.cmp(&b.lane_id))
                .then(a.piece.cmp(&b.piece))
        });
        out.truncate(max_polylines);
        out
    }

    /// Every lane's centerline resampled at `spacing`, built at the first call; `None`
    /// where an earlier call fixed another spacing (the model asks for one every time).
    fn resampled_at(&self, spacing: f64) -> Option<&ResampledCenterlines> {
        let cache = self.resampled.get_or_init(|| ResampledCenterlines {
            spacing,
            lanes: self
                .lanes
                .iter()
                .map(|l| resample_spacing(&l.centerline, spacing))
                .collect(),
        });
        (cache.spacing == spacing).then_some(cache)
    }

    /// Lane `index`'s centerline resampled at `spacing`: the kept copy when it is at that
    /// spacing ([`LaneGraph::resampled_at`]), else resampled now.
    fn resampled_lane(&self, index: usize, spacing: f64) -> Cow<'_, [Point2<f64>]> {
        match self.resampled_at(spacing) {
            Some(cache) => Cow::Borrowed(&cache.lanes[index]),
            None => Cow::Owned(resample_spacing(&self.lanes[index].centerline, spacing)),
        }
    }

    /// Every lane centerline piece, cut as [`LaneGraph::polylines_near`] cuts them, that
    /// has a point within `radius` metres of one of the points `at`: world frame, in lane
    /// order (by id) and then piece order.
    ///
    /// This is what the scene backbone reads of the map, and it depends on the map
    /// alone: the first call cuts every lane of the map into pieces once and indexes them
    /// in an R*-tree, and later calls with the same cut (the model asks for one) only look
    /// them up, so a daemon serving scene after scene on one map never cuts it again.
    /// Another cut is computed afresh each time.
    pub fn pieces_near(
        &self,
        at: &[Point2<f64>],
        radius: f64,
        points_per_polyline: usize,
        spacing: f64,
    ) -> Vec<LanePiece> {
        if at.is_empty() || radius.is_nan() || radius < 0.0 {
            return Vec::new();
        }
        // `None` for a cut of fewer than two points or a spacing that is no length.
        let Some(cut) = self.prepare_pieces(points_per_polyline, spacing) else {
            return Vec::new();
        };
        let fresh;
        let cut = if cut.points_per_polyline == points_per_polyline && cut.spacing == spacing {
            cut
        } else {
            fresh = self.cut_pieces(points_per_polyline, spacing);
            &fresh
        };
        let r2 = radius * radius;
        let mut taken = vec![false; cut.pieces.len()];
        for p in at {
            let square =
                AABB::from_corners([p.x - radius, p.y - radius], [p.x + radius, p.y + radius]);
            for b in cut.tree.locate_in_envelope_intersecting(square) {
                let i = b.piece as usize;
                if !taken[i]
                    && cut.pieces[i]
                        .points
                        .iter()
                        .any(|q| (q - p).norm_squared() <= r2)
                {
                    taken[i] = true;
                }
            }
        }
        cut.pieces
            .iter()
            .zip(taken)
            .filter(|(_, t)| *t)
            .map(|(piece, _)| piece.clone())
            .collect()
    }

    /// Cuts every lane into the pieces of [`LaneGraph::pieces_near`] now (and resamples
    /// the centerlines [`LaneGraph::polylines_near`] reads), unless an earlier call or
    /// query already did: what a server calls once at start, so that its first scene
    /// does not pay for the cut. The cut kept is the first one asked for; `None` (and no
    /// cut) for pieces of fewer than two points or a spacing that is not a positive
    /// number of metres.
    pub fn prepare_pieces(&self, points_per_polyline: usize, spacing: f64) -> Option<&LanePieces> {
        if points_per_polyline < 2 || spacing <= 0.0 || !spacing.is_finite() {
            return None;
        }
        Some(
            self.pieces
                .get_or_init(|| self.cut_pieces(points_per_polyline, spacing)),
        )
    }

    /// Every lane's pieces of `points_per_polyline` points at `spacing`, in lane order (by
    /// id) and then piece order, with their bounding boxes in an R*-tree.
    fn cut_pieces(&self, points_per_polyline: usize, spacing: f64) -> LanePieces {
        let mut order: Vec<usize> = (0..self.lanes.len()).collect();
        order.sort_by_key(|&i| self.lanes[i].id);
        let mut pieces = Vec::new();
        for i in order {
            let lane = &self.lanes[i];
            let pts = self.resampled_lane(i, spacing);
            for (piece, (start, end)) in piece_ranges(pts.len(), points_per_polyline).enumerate() {
                pieces.push(LanePiece {
                    lane_id: lane.id,
                    piece,
                    points: pts[start..=end].to_vec(),
                });
            }
        }
        let boxes = pieces
            .iter()
            .enumerate()
            .map(|(i, piece)| {
                let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
                for q in &piece.points {
                    lo = [lo[0].min(q.x), lo[1].min(q.y)];
                    hi = [hi[0].max(q.x), hi[1].max(q.y)];
                }
                PieceBox {
                    piece: i as u32,
                    lo,
                    hi,
                }
            })
            .collect();
        LanePieces {
            points_per_polyline,
            spacing,
            pieces,
            tree: RTree::bulk_load(boxes),
        }
    }
}

/// The index ranges (first and last point, inclusive) of the pieces of `points_per_polyline`
/// points that a line of `len` points is cut into: consecutive pieces share their end
/// point, and the last may be shorter.
fn piece_ranges(len: usize, points_per_polyline: usize) -> impl Iterator<Item = (usize, usize)> {
    let step = points_per_polyline.saturating_sub(1).max(1);
    let mut start = 0;
    std::iter::from_fn(move || {
        if start + 1 >= len {
            return None;
        }
        let end = (start + step).min(len - 1);
        let range = (start, end);
        start = end;
        Some(range)
    })
}

/// A piece of one lane's centerline in the world frame ([`LaneGraph::pieces_near`]).
#[derive(Debug, Clone, PartialEq)]
pub struct LanePiece {
    /// The lane segment the piece comes from.
    pub lane_id: LaneId,
    /// Index of the piece along its lane (0 is the lane's start).
    pub piece: usize,
    /// Points, world frame, `spacing` apart (the last gap of a lane may be shorter);
    /// between 2 and `points_per_polyline` points.
    pub points: Vec<Point2<f64>>,
}

/// Every lane of a map cut into pieces once, with the pieces' bounding boxes indexed
/// ([`LaneGraph::prepare_pieces`]).
#[derive(Debug, Clone)]
pub struct LanePieces {
    points_per_polyline: usize,
    spacing: f64,
    pieces: Vec<LanePiece>,
    tree: RTree<PieceBox>,
}

impl LanePieces {
    /// How many pieces the map was cut into.
    pub fn len(&self) -> usize {
        self.pieces.len()
    }

    /// Whether the map has no piece (no lane of two points or more).
    pub fn is_empty(&self) -> bool {
        self.pieces.is_empty()
    }

    /// The cut: points per piece and their spacing, metres.
    pub fn cut(&self) -> (usize, f64) {
        (self.points_per_polyline, self.spacing)
    }
}

/// The bounding box of one piece of [`LanePieces`] in its R*-tree.
#[derive(Debug, Clone)]
struct PieceBox {
    piece: u32,
    lo: [f64; 2],
    hi: [f64; 2],
}

impl RTreeObject for PieceBox {
    type Envelope = AABB<[f64; 2]>;
    fn envelope(&self) -> Self::Envelope {
        AABB::from_corners(self.lo, self.hi)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polylines_near_gives_the_same_pieces_cached_or_not() {
        let map = LaneGraph::default_map();
        let lane = &map.lanes[map.lanes.len() / 2];
        let p = lane.centerline[0];
        let frame = Isometry2::new(p.coords, 0.3);
        let first = map.clone();
        let at_1 = first.polylines_near(&frame, 60.0, 24, 10, 1.0); // builds the cache at 1 m
        let at_2_uncached = first.polylines_near(&frame, 60.0, 24, 10, 2.0);
        let second = map.clone();
        let at_2 = second.polylines_near(&frame, 60.0, 24, 10, 2.0); // builds it at 2 m
        let at_1_uncached = second.polylines_near(&frame, 60.0, 24, 10, 1.0);
        assert!(!at_1.is_empty() && !at_2.is_empty());
        assert_eq!(at_2, at_2_uncached);
        assert_eq!(at_1, at_1_uncached);
        for piece in &at_2 {
            assert!(piece.points.len() >= 2 && piece.points.len() <= 10);
            for w in piece
                .points
                .windows(2)
                .take(piece.points.len().saturating_sub(2))
            {
                assert!(((w[1] - w[0]).norm() - 2.0).abs() < 0.2, "spacing");
            }
            let nearest = piece
                .points
                .iter()
                .map(|q| q.coords.norm())
                .fold(f64::MAX, f64::min);
            assert!((nearest - piece.distance).abs() < 1e-9 && piece.distance <= 60.0);
        }
        assert!(at_2.windows(2).all(|w| w[0].distance <= w[1].distance));
    }

    /// Points spread over the default map: lane starts, middles and ends, a lane's point
    /// moved off it, and a point far from every lane.
    fn probe_points(map: &LaneGraph) -> Vec<Point2<f64>> {
        let mut out = Vec::new();
        for lane in map.lanes.iter().step_by(7) {
            let c = &lane.centerline;
            out.push(c[0]);
            out.push(c[c.len() / 2]);
            out.push(c[c.len() - 1]);
            out.push(c[c.len() / 2] + Vector2::new(1.3, -0.7));
        }
        out.push(Point2::new(1.0e5, -1.0e5));
        out
    }

    /// A piece's lane, its index along the lane and its points to the micrometre.
    type PieceKey = (LaneId, usize, Vec<(i64, i64)>);

    #[test]
    fn pieces_near_are_polylines_nears_pieces_in_the_world_frame() {
        let map = LaneGraph::default_map();
        let probes = probe_points(&map);
        let radius = 40.0;
        let key = |points: &[Point2<f64>]| -> Vec<(i64, i64)> {
            points
                .iter()
                .map(|q| ((q.x * 1e6).round() as i64, (q.y * 1e6).round() as i64))
                .collect()
        };
        for group in probes.chunks(3) {
            // Every piece within the radius of one of the group's points, as
            // polylines_near cuts them around each point, in the world frame.
            let mut expected: Vec<PieceKey> = Vec::new();
            for p in group {
                let frame = Isometry2::new(p.coords, 0.0);
                for piece in map.polylines_near(&frame, radius, usize::MAX, 10, 2.0) {
                    let world: Vec<Point2<f64>> = piece
                        .points
                        .iter()
                        .map(|q| frame.transform_point(q))
                        .collect();
                    let entry = (piece.lane_id, piece.piece, key(&world));
                    if !expected.iter().any(|e| e.0 == entry.0 && e.1 == entry.1) {
                        expected.push(entry);
                    }
                }
            }
            expected.sort();
            let got: Vec<PieceKey> = map
                .pieces_near(group, radius, 10, 2.0)
                .into_iter()
                .map(|piece| (piece.lane_id, piece.piece, key(&piece.points)))
                .collect();
            // In lane order, then piece order.
            assert!(got.windows(2).all(|w| (w[0].0, w[0].1) < (w[1].0, w[1].1)));
            assert_eq!(got, expected, "around {group:?}");
        }
        // Far from every lane: nothing; another cut than the cached one: computed afresh.
        assert!(
            map.pieces_near(&[Point2::new(1.0e5, 1.0e5)], radius, 10, 2.0)
                .is_empty()
        );
        let p = probes[1];
        let other = map.pieces_near(&[p], radius, 5, 1.0);
        assert!(!other.is_empty());
        assert!(
            other
                .iter()
                .all(|piece| piece.points.len() >= 2 && piece.points.len() <= 5)
        );
        let fresh = LaneGraph::default_map().pieces_near(&[p], radius, 5, 1.0);
        assert_eq!(other, fresh);
        // Cut ahead: the same pieces; the first cut asked for is the one kept.
        let prepared = LaneGraph::default_map();
        let cut = prepared.prepare_pieces(10, 2.0).unwrap();
        assert_eq!(cut.cut(), (10, 2.0));
        assert!(!cut.is_empty() && cut.len() > prepared.lanes.len());
        assert_eq!(prepared.prepare_pieces(5, 1.0).unwrap().cut(), (10, 2.0));
        assert_eq!(
            prepared.pieces_near(&[p], radius, 10, 2.0),
            map.pieces_near(&[p], radius, 10, 2.0)
        );
        assert!(prepared.prepare_pieces(1, 2.0).is_none());
        assert!(prepared.prepare_pieces(10, f64::INFINITY).is_none());
        // Bad input: no pieces, no panic.
        assert!(map.pieces_near(&[], radius, 10, 2.0).is_empty());
        assert!(map.pieces_near(&[p], f64::NAN, 10, 2.0).is_empty());
        assert!(map.pieces_near(&[p], radius, 1, 2.0).is_empty());
        assert!(map.pieces_near(&[p], radius, 10, 0.0).is_empty());
    }

    #[test]
    fn nearest_lanes_are_each_lanes_nearest_projection_nearest_first() {
        let map = LaneGraph::default_map();
        for p in probe_points(&map) {
            for (max_lanes, max_distance) in [(1, 5.0), (3, 8.0), (50, 30.0)] {
                // Brute force: every lane's nearest point, those within reach.
                let mut expected: Vec<(f64, LaneId)> = (0..map.lanes.len() as u32)
                    .map(|lane| {
                        let segments = map.lanes[lane as usize].centerline.len() - 1;
                        let best = (0..segments as u32)
                            .map(|s| map.project_on_lane_segment(lane, s, &p))
                            .min_by(|a, b| a.distance.total_cmp(&b.distance))
                            .unwrap();
                        (best.distance, best.lane_id)
                    })
                    .filter(|(d, _)| *d <= max_distance)
                    .collect();
                expected.sort_by(|a, b| a.0.total_cmp(&b.0));
                let got = map.nearest_projections(&p, max_lanes, max_distance);
                assert_eq!(got.len(), expected.len().min(max_lanes), "at {p:?}");
                for ((_, g), (d, _)) in got.iter().zip(&expected) {
                    assert!(
                        (g.distance - d).abs() < 1e-9,
                        "at {p:?}: {} against {d}",
                        g.distance
                    );
                }
                assert!(got.windows(2).all(|w| w[0].1.distance <= w[1].1.distance));
                let lanes: std::collections::HashSet<u32> = got.iter().map(|(l, _)| *l).collect();
                assert_eq!(lanes.len(), got.len(), "each lane once");
            }
        }
        assert!(
            map.nearest_projections(&Point2::new(0.0, 0.0), 0, 10.0)
                .is_empty()
        );
        assert!(
            map.nearest_projections(&Point2::new(0.0, 0.0), 3, f64::NAN)
                .is_empty()
        );
    }
}
