//! Spatial queries on the R*-trees: nearest lanes, lanes within a radius, point in
//! drivable area, and map polylines near a pose for the model.

use crate::geometry::{
    heading_difference, point_in_polygon, project_on_polyline_segment, resample_spacing,
    segment_heading,
};
use crate::graph::{LaneGraph, LaneId, LaneType, ResampledCenterlines};
use nalgebra::{Isometry2, Point2, Vector2};
use rstar::AABB;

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
        let mut out: Vec<(u32, LaneProjection)> = Vec::with_capacity(max_lanes.min(16));
        if max_lanes == 0 {
            return out;
        }
        let max2 = max_distance * max_distance;
        for (seg, d2) in self
            .segment_tree
            .nearest_neighbor_iter_with_distance_2([p.x, p.y])
        {
            if d2 > max2 {
                break;
            }
            if out.iter().any(|(l, _)| *l == seg.lane) {
                continue;
            }
            out.push((
                seg.lane,
                self.project_on_lane_segment(seg.lane, seg.segment, p),
            ));
            if out.len() >= max_lanes {
                break;
            }
        }
        out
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
        let step = points_per_polyline - 1;
        let cache = self.resampled.get_or_init(|| ResampledCenterlines {
            spacing,
            lanes: self
                .lanes
                .iter()
                .map(|l| resample_spacing(&l.centerline, spacing))
                .collect(),
        });
        for (index, _) in self.projections_within(&origin, radius) {
            let lane = &self.lanes[index as usize];
            let fresh;
            let pts: &[Point2<f64>] = if cache.spacing == spacing {
                &cache.lanes[index as usize]
            } else {
                fresh = resample_spacing(&lane.centerline, spacing);
                &fresh
            };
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
            let mut start = 0;
            let mut piece = 0;
            while start + 1 < local.len() {
                let end = (start + step).min(local.len() - 1);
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
                start = end;
                piece += 1;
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
}
