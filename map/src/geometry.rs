//! Small planar geometry on polylines and polygons (f64, world metres).
//!
//! Everything the lane graph needs and nothing more: arc length, resampling,
//! projection of a point onto a polyline, point-in-polygon and angle wrapping.

use nalgebra::{Point2, Vector2};
use std::f64::consts::PI;

/// Wraps an angle into `(-pi, pi]`.
pub fn wrap_angle(angle: f64) -> f64 {
    // `%` (fmod) is exact and returns its argument unchanged when it is smaller than the
    // divisor: skipping the call there gives the very same bits, much faster.
    let mut a = if angle.abs() < 2.0 * PI {
        angle
    } else {
        angle % (2.0 * PI)
    };
    if a <= -PI {
        a += 2.0 * PI;
    } else if a > PI {
        a -= 2.0 * PI;
    }
    a
}

/// Absolute difference of two headings, in `[0, pi]`.
pub fn heading_difference(a: f64, b: f64) -> f64 {
    wrap_angle(a - b).abs()
}

/// Cumulative arc length at each vertex of a polyline (first is 0).
pub fn cumulative_lengths(points: &[Point2<f64>]) -> Vec<f64> {
    let mut out = Vec::with_capacity(points.len());
    let mut s = 0.0;
    for (i, p) in points.iter().enumerate() {
        if i > 0 {
            s += (p - points[i - 1]).norm();
        }
        out.push(s);
    }
    out
}

/// Total arc length of a polyline.
pub fn polyline_length(points: &[Point2<f64>]) -> f64 {
    points.windows(2).map(|w| (w[1] - w[0]).norm()).sum()
}

/// The point at arc length `station` along a polyline with cumulative lengths
/// `stations`, clamped to its ends, and the index of the segment it lies on.
pub fn point_at_station(
    points: &[Point2<f64>],
    stations: &[f64],
    station: f64,
) -> (Point2<f64>, usize) {
    let n = points.len();
    if n == 0 {
        return (Point2::origin(), 0);
    }
    if n == 1 || station <= 0.0 {
        return (points[0], 0);
    }
    let total = stations[n - 1];
    if station >= total {
        return (points[n - 1], n - 2);
    }
    // First vertex with a station greater than `station`.
    let i = stations.partition_point(|&s| s <= station).clamp(1, n - 1);
    let (s0, s1) = (stations[i - 1], stations[i]);
    let t = if s1 > s0 {
        (station - s0) / (s1 - s0)
    } else {
        0.0
    };
    (points[i - 1] + (points[i] - points[i - 1]) * t, i - 1)
}

/// Heading (radians) of segment `segment` of a polyline; 0 for a degenerate one.
pub fn segment_heading(points: &[Point2<f64>], segment: usize) -> f64 {
    if segment + 1 >= points.len() {
        return 0.0;
    }
    let d = points[segment + 1] - points[segment];
    d.y.atan2(d.x)
}

/// Resamples a polyline to `count` points evenly spaced by arc length (count >= 2).
pub fn resample_count(points: &[Point2<f64>], count: usize) -> Vec<Point2<f64>> {
    let stations = cumulative_lengths(points);
    let total = stations.last().copied().unwrap_or(0.0);
    let count = count.max(2);
    (0..count)
        .map(|i| point_at_station(points, &stations, total * i as f64 / (count - 1) as f64).0)
        .collect()
}

/// Resamples a polyline at a fixed `spacing` from its start; the last point is the
/// polyline's end (so the last gap may be shorter). `spacing` must be positive.
///
/// Bounded whatever the input: at most [`crate::bounds::MAX_RESAMPLED_POINTS`] points
/// (a spacing finer than that allows is widened to the length over that many gaps), and
/// a non-finite length or spacing gives the polyline's two ends.
pub fn resample_spacing(points: &[Point2<f64>], spacing: f64) -> Vec<Point2<f64>> {
    let stations = cumulative_lengths(points);
    let total = stations.last().copied().unwrap_or(0.0);
    let most = crate::bounds::MAX_RESAMPLED_POINTS;
    let mut out = Vec::new();
    if total.is_finite() && spacing.is_finite() && spacing > 0.0 {
        let max_gaps = (most - 1) as f64;
        let spacing = if total / spacing > max_gaps {
            total / max_gaps
        } else {
            spacing
        };
        out.reserve((total / spacing) as usize + 2);
        let mut s = 0.0;
        // The count bound also ends the loop where `s + spacing` no longer grows.
        while s < total - 1e-9 && out.len() < most - 1 {
            out.push(point_at_station(points, &stations, s).0);
            s += spacing;
        }
    } else if let Some(first) = points.first() {
        out.push(*first);
    }
    if let Some(last) = points.last() {
        out.push(*last);
    }
    out
}

/// Projection of a point onto a segment `a`-`b`: (parameter t in `[0, 1]`, squared distance).
pub fn project_on_segment(p: &Point2<f64>, a: &Point2<f64>, b: &Point2<f64>) -> (f64, f64) {
    let ab = b - a;
    let len2 = ab.norm_squared();
    let t = if len2 > 0.0 {
        ((p - a).dot(&ab) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let q = a + ab * t;
    (t, (p - q).norm_squared())
}

/// Where a point projects onto a polyline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolylineProjection {
    /// Distance from the point to the polyline.
    pub distance: f64,
    /// Arc length of the projected point from the polyline's start.
    pub station: f64,
    /// Signed lateral offset: positive when the point is left of the polyline.
    pub offset: f64,
    /// Index of the segment the projection lies on.
    pub segment: usize,
    /// The projected point.
    pub point: Point2<f64>,
}

/// Projects `p` onto segment `segment` of a polyline with cumulative lengths `stations`.
pub fn project_on_polyline_segment(
    points: &[Point2<f64>],
    stations: &[f64],
    segment: usize,
    p: &Point2<f64>,
) -> PolylineProjection {
    let a = points[segment];
    let b = points[segment + 1];
    let (t, d2) = project_on_segment(p, &a, &b);
    let ab = b - a;
    let q = a + ab * t;
    let cross = ab.x * (p.y - a.y) - ab.y * (p.x - a.x);
    let distance = d2.sqrt();
    PolylineProjection {
        distance,
        station: stations[segment] + t * (stations[segment + 1] - stations[segment]),
        offset: if cross >= 0.0 { distance } else { -distance },
        segment,
        point: q,
    }
}

/// Projects `p` onto a whole polyline (at least two points): the nearest point.
pub fn project_on_polyline(
    points: &[Point2<f64>],
    stations: &[f64],
    p: &Point2<f64>,
) -> PolylineProjection {
    let mut best: Option<PolylineProjection> = None;
    for i in 0..points.len().saturating_sub(1) {
        let pr = project_on_polyline_segment(points, stations, i, p);
        if best.is_none_or(|b| pr.distance < b.distance) {
            best = Some(pr);
        }
    }
    best.unwrap_or(PolylineProjection {
        distance: points.first().map_or(f64::INFINITY, |q| (p - q).norm()),
        station: 0.0,
        offset: 0.0,
        segment: 0,
        point: points.first().copied().unwrap_or(*p),
    })
}

/// Distance from `p` to the part of a polyline between stations `from` and `to`.
pub fn distance_to_polyline_part(
    points: &[Point2<f64>],
    stations: &[f64],
    from: f64,
    to: f64,
    p: &Point2<f64>,
) -> f64 {
    let mut best2 = f64::INFINITY;
    for i in 0..points.len().saturating_sub(1) {
        let (s0, s1) = (stations[i], stations[i + 1]);
        if s1 < from || s0 > to {
            continue;
        }
        let len = s1 - s0;
        let (mut a, mut b) = (points[i], points[i + 1]);
        if len > 0.0 {
            let d = points[i + 1] - points[i];
            if from > s0 {
                a = points[i] + d * ((from - s0) / len);
            }
            if to < s1 {
                b = points[i] + d * ((to - s0) / len);
            }
        }
        let (_, d2) = project_on_segment(p, &a, &b);
        best2 = best2.min(d2);
    }
    best2.sqrt()
}

/// Whether `p` lies inside a simple polygon (even-odd rule; closing edge implied).
pub fn point_in_polygon(polygon: &[Point2<f64>], p: &Point2<f64>) -> bool {
    let n = polygon.len();
    if n < 3 {
        return false;
    }
    let mut inside = false;
    let mut j = n - 1;
    for i in 0..n {
        let (pi, pj) = (polygon[i], polygon[j]);
        if (pi.y > p.y) != (pj.y > p.y) {
            let x = pj.x + (p.y - pj.y) / (pi.y - pj.y) * (pi.x - pj.x);
            if p.x < x {
                inside = !inside;
            }
        }
        j = i;
    }
    inside
}

/// Unit direction from `a` to `b`, or `fallback` when they coincide.
pub fn direction(a: &Point2<f64>, b: &Point2<f64>, fallback: Vector2<f64>) -> Vector2<f64> {
    let d = b - a;
    let n = d.norm();
    if n > 1e-12 { d / n } else { fallback }
}

/// Axis-aligned bounding box of points: (min, max); `None` when empty.
pub fn bounding_box(points: &[Point2<f64>]) -> Option<([f64; 2], [f64; 2])> {
    let first = points.first()?;
    let mut lo = [first.x, first.y];
    let mut hi = lo;
    for p in points {
        lo[0] = lo[0].min(p.x);
        lo[1] = lo[1].min(p.y);
        hi[0] = hi[0].max(p.x);
        hi[1] = hi[1].max(p.y);
    }
    Some((lo, hi))
}

/// Convex hull of points (Andrew's monotone chain), counter-clockwise.
pub fn convex_hull(points: &[Point2<f64>]) -> Vec<Point2<f64>> {
    let mut pts: Vec<Point2<f64>> = points.to_vec();
    pts.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    pts.dedup_by(|a, b| (a.x - b.x).abs() < 1e-12 && (a.y - b.y).abs() < 1e-12);
    if pts.len() < 3 {
        return pts;
    }
    let cross = |o: &Point2<f64>, a: &Point2<f64>, b: &Point2<f64>| {
        (a.x - o.x) * (b.y - o.y) - (a.y - o.y) * (b.x - o.x)
    };
    let mut hull: Vec<Point2<f64>> = Vec::with_capacity(pts.len() * 2);
    for p in pts.iter() {
        while hull.len() >= 2 && cross(&hull[hull.len() - 2], &hull[hull.len() - 1], p) <= 0.0 {
            hull.pop();
        }
        hull.push(*p);
    }
    let lower = hull.len() + 1;
    for p in pts.iter().rev().skip(1) {
        while hull.len() >= lower && cross(&hull[hull.len() - 2], &hull[hull.len() - 1], p) <= 0.0 {
            hull.pop();
        }
        hull.push(*p);
    }
    hull.pop();
    hull
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(x: f64, y: f64) -> Point2<f64> {
        Point2::new(x, y)
    }

    #[test]
    fn wrap_angle_is_bit_identical_to_the_fmod_form() {
        let reference = |angle: f64| {
            let mut a = angle % (2.0 * PI);
            if a <= -PI {
                a += 2.0 * PI;
            } else if a > PI {
                a -= 2.0 * PI;
            }
            a
        };
        let mut values = vec![
            0.0,
            -0.0,
            PI,
            -PI,
            2.0 * PI,
            -2.0 * PI,
            f64::NAN,
            f64::INFINITY,
        ];
        values.extend((-2000..=2000).map(|k| k as f64 * 0.00731 * PI));
        values.extend([2.0 * PI - 1e-15, -(2.0 * PI - 1e-15), 1e300, -1e-300]);
        for v in values {
            assert_eq!(wrap_angle(v).to_bits(), reference(v).to_bits(), "angle {v}");
        }
    }

    #[test]
    fn wrap_and_difference() {
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(-3.0 * PI / 2.0) - PI / 2.0).abs() < 1e-12);
        assert!((heading_difference(0.1, -0.1) - 0.2).abs() < 1e-12);
        assert!((heading_difference(PI - 0.1, -PI + 0.1) - 0.2).abs() < 1e-12);
    }

    #[test]
    fn resampling_keeps_ends_and_spacing() {
        let line = [p(0.0, 0.0), p(10.0, 0.0), p(10.0, 5.0)];
        let r = resample_spacing(&line, 2.0);
        assert_eq!(r.len(), 9);
        assert_eq!(r[0], p(0.0, 0.0));
        assert_eq!(*r.last().unwrap(), p(10.0, 5.0));
        assert!((r[6] - p(10.0, 2.0)).norm() < 1e-9);
        let c = resample_count(&line, 4);
        assert_eq!(c.len(), 4);
        assert!((c[1] - p(5.0, 0.0)).norm() < 1e-9);
    }

    #[test]
    fn projection_sign_and_station() {
        let line = [p(0.0, 0.0), p(10.0, 0.0)];
        let st = cumulative_lengths(&line);
        let left = project_on_polyline(&line, &st, &p(3.0, 2.0));
        assert!((left.distance - 2.0).abs() < 1e-12 && left.offset > 0.0);
        assert!((left.station - 3.0).abs() < 1e-12);
        let right = project_on_polyline(&line, &st, &p(4.0, -1.0));
        assert!(right.offset < 0.0);
        let d = distance_to_polyline_part(&line, &st, 5.0, 10.0, &p(3.0, 0.0));
        assert!((d - 2.0).abs() < 1e-12);
    }

    #[test]
    fn polygon_and_hull() {
        let sq = [p(0.0, 0.0), p(4.0, 0.0), p(4.0, 4.0), p(0.0, 4.0)];
        assert!(point_in_polygon(&sq, &p(2.0, 2.0)));
        assert!(!point_in_polygon(&sq, &p(5.0, 2.0)));
        let mut pts = sq.to_vec();
        pts.push(p(2.0, 2.0));
        pts.push(p(1.0, 3.0));
        assert_eq!(convex_hull(&pts).len(), 4);
    }
}
