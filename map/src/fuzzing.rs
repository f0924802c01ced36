//! The check behind the `cargo fuzz` target `map_json` of `fuzz/` (libFuzzer, nightly),
//! kept here so that an ordinary `cargo test` on stable replays the committed corpus
//! and every crash found (`map/tests/fuzz_corpus.rs`).

use crate::bounds;
use crate::{Isometry2, LaneGraph, Vector2};

/// Loads `data` as an Argoverse 2 map file: it must give a graph or an error, never a
/// panic; a graph must hold the loader's bounds, and the queries the model and the
/// metrics run on it (nearest lanes, drivable area, map polylines and pieces, reachable
/// lanes and routes) must answer, within bounded work.
pub fn check_map_json(data: &[u8]) {
    let Ok(graph) = LaneGraph::from_av2_json_bytes("<fuzz>", data) else {
        return;
    };
    let within = |p: &crate::Point2<f64>| {
        p.x.abs() <= bounds::MAX_COORDINATE_M && p.y.abs() <= bounds::MAX_COORDINATE_M
    };
    for lane in graph.lanes() {
        for line in [&lane.left_boundary, &lane.right_boundary, &lane.centerline] {
            assert!(line.len() >= 2 && line.len() <= bounds::MAX_POLYLINE_POINTS);
            assert!(line.iter().all(within), "lane {} out of bounds", lane.id);
        }
        assert!(
            lane.length() <= bounds::MAX_LANE_LENGTH_M,
            "lane {}",
            lane.id
        );
        assert!(
            lane.width.is_finite(),
            "lane {} width {}",
            lane.id,
            lane.width
        );
    }
    // Queries from the first lane's start and a point beside it.
    let Some(lane) = graph.lanes().first() else {
        return;
    };
    let start = lane.centerline[0];
    let pose = Isometry2::new(Vector2::new(start.x, start.y), lane.heading_at(0.0));
    let _ = graph.nearest_lanes(&pose, 4, 10.0);
    let _ = graph.in_drivable_area(&start);
    let polylines = graph.polylines_near(&pose, 50.0, 32, 20, 2.0);
    assert!(polylines.len() <= 32);
    let beside = crate::Point2::new(start.x + 3.0, start.y - 4.0);
    let pieces = graph.pieces_near(&[start, beside], 50.0, 20, 2.0);
    assert!(
        pieces
            .iter()
            .all(|p| p.points.len() >= 2 && p.points.len() <= 20)
    );
    let reach = graph.reachable_lanes(&pose, 100.0);
    let _ = reach.distance_to(&start);
    let routes = graph.lane_routes(lane.id, 0.0, 200.0, 8);
    assert!(routes.len() <= 8);
}
