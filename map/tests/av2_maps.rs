//! The loader and the queries on every real Argoverse 2 map of `../shared/data/av2/`.
//!
//! The data lives beside the checkout (`shared/data/av2`); when it is missing every test
//! here prints why and passes without checking anything. `LAMP_AV2_DIR` overrides it.

use lamp_map::{Isometry2, LaneGraph, Point2, Vector2};
use std::path::PathBuf;

fn data_dir() -> Option<PathBuf> {
    let dir = match std::env::var_os("LAMP_AV2_DIR") {
        Some(d) => PathBuf::from(d),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/av2"),
    };
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!(
            "SKIPPED: Argoverse 2 sample data not found at {} (set LAMP_AV2_DIR)",
            dir.display()
        );
        None
    }
}

/// Every real map file, with its path.
fn real_maps() -> Vec<PathBuf> {
    let Some(dir) = data_dir() else {
        return Vec::new();
    };
    let mut out = Vec::new();
    for sub in ["forecasting", "maps"] {
        if let Ok(rd) = std::fs::read_dir(dir.join(sub)) {
            for e in rd.flatten() {
                let p = e.path();
                if p.extension().is_some_and(|x| x == "json") {
                    out.push(p);
                }
            }
        }
    }
    out.sort();
    assert!(out.len() >= 6, "expected six real maps, found {out:?}");
    out
}

/// Lane count and map-edge references counted straight from the JSON.
fn raw_counts(path: &PathBuf) -> (usize, usize, usize, bool) {
    let text = std::fs::read_to_string(path).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let lanes = v["lane_segments"].as_object().unwrap();
    let mut refs = 0;
    let mut exits = 0;
    let mut has_centerline = true;
    for l in lanes.values() {
        for key in ["successors", "predecessors"] {
            for id in l[key].as_array().unwrap() {
                refs += 1;
                if !lanes.contains_key(&id.as_u64().unwrap().to_string()) {
                    exits += 1;
                }
            }
        }
        has_centerline &= l.get("centerline").is_some();
    }
    (lanes.len(), refs, exits, has_centerline)
}

fn load_all() -> Vec<(PathBuf, LaneGraph)> {
    real_maps()
        .into_iter()
        .map(|p| {
            let g = LaneGraph::load_av2(&p).unwrap_or_else(|e| panic!("{e}"));
            (p, g)
        })
        .collect()
}

#[test]
fn lane_counts_and_map_edge_exits_match_the_files() {
    for (path, g) in load_all() {
        let (lanes, refs, exits, has_centerline) = raw_counts(&path);
        let s = g.stats();
        println!("{}: {s:?}", path.display());
        assert_eq!(s.lanes, lanes);
        assert_eq!(g.lanes().len(), lanes);
        assert_eq!(s.connection_refs, refs);
        assert_eq!(s.connection_exits, exits);
        assert_eq!(
            s.derived_centerlines,
            if has_centerline { 0 } else { lanes }
        );
        assert!(!g.drivable_areas().is_empty());
        for l in g.lanes() {
            assert!(l.centerline.len() >= 2);
            assert!(l.length() > 0.0, "lane {} has zero length", l.id);
            assert!(
                (0.8..12.0).contains(&l.width),
                "lane {} width {}",
                l.id,
                l.width
            );
        }
    }
}

#[test]
fn links_are_symmetric_and_successors_continue_where_lanes_end() {
    for (path, g) in load_all() {
        let mut gaps = Vec::new();
        let (mut links, mut mirrored) = (0, 0);
        for l in g.lanes() {
            for s in g.successors_in_graph(l.id) {
                let next = g.lane(s).unwrap();
                links += 1;
                if next.predecessors.contains(&l.id) || !l.successors.contains(&s) {
                    mirrored += 1;
                }
                let gap = (l.centerline.last().unwrap() - next.centerline[0]).norm();
                gaps.push(gap);
                assert!(
                    gap < 2.0,
                    "{}: {} -> {} gap {gap:.2} m",
                    path.display(),
                    l.id,
                    s
                );
            }
        }
        assert!(!gaps.is_empty());
        let mean = gaps.iter().sum::<f64>() / gaps.len() as f64;
        println!(
            "{}: mean successor gap {mean:.3} m, {mirrored} of {links} successor links mirrored",
            path.display()
        );
        // The graph's own links are symmetric whatever the file says.
        for l in g.lanes() {
            for s in g.successors_in_graph(l.id) {
                assert!(g.predecessors_in_graph(s).contains(&l.id));
            }
            for p in g.predecessors_in_graph(l.id) {
                assert!(g.successors_in_graph(p).contains(&l.id));
            }
        }
        assert!(mean < 0.5);
    }
}

#[test]
fn every_lane_is_linked_and_components_are_few() {
    for (path, g) in load_all() {
        let isolated = g.isolated_lanes();
        let components = g.connected_components();
        println!(
            "{}: {} components, isolated {:?}",
            path.display(),
            components,
            isolated
        );
        assert!(
            isolated.len() <= 1,
            "{}: isolated {isolated:?}",
            path.display()
        );
        assert!(components >= 1);
        assert!(
            components * 10 <= g.lanes().len().max(10),
            "{}: {components} components for {} lanes",
            path.display(),
            g.lanes().len()
        );
    }
}

#[test]
fn centerlines_lie_in_the_drivable_area() {
    for (path, g) in load_all() {
        let share = g.centerline_share_in_drivable_area();
        println!(
            "{}: {:.4} of centerline points in drivable area",
            path.display(),
            share
        );
        assert!(share > 0.97, "{}: only {share}", path.display());
    }
}

#[test]
fn derived_centerlines_agree_with_the_files_centerlines() {
    let Some(dir) = data_dir() else { return };
    let path = dir.join("forecasting/log_map_archive_0a1e6f0a-1817-4a98-b02e-db8c9327d151.json");
    let g = LaneGraph::load_av2(&path).unwrap();
    let mut worst: f64 = 0.0;
    let mut sum = 0.0;
    let mut n = 0;
    for l in g.lanes() {
        let ours = {
            // Derive from the boundaries as the loader does for city maps.
            let spec = lamp_map::LaneSegmentSpec {
                id: l.id,
                left_boundary: l.left_boundary.clone(),
                right_boundary: l.right_boundary.clone(),
                ..Default::default()
            };
            let one = LaneGraph::from_parts("test", vec![spec], vec![], vec![]).unwrap();
            one.lanes()[0].centerline.clone()
        };
        for p in &ours {
            let d = lamp_map::geometry::project_on_polyline(&l.centerline, &l.stations, p).distance;
            worst = worst.max(d);
            sum += d;
            n += 1;
        }
    }
    let mean = sum / n as f64;
    println!("derived vs file centerline: mean {mean:.3} m, worst {worst:.3} m");
    assert!(mean < 0.3 && worst < 1.5);
}

#[test]
fn reachable_sets_from_every_lane_follow_the_graph() {
    for (path, g) in load_all() {
        let mut nonempty = 0;
        for l in g.lanes().iter().filter(|l| l.length() > 4.0) {
            let p = l.point_at(2.0);
            let pose = Isometry2::new(Vector2::new(p.x, p.y), l.heading_at(2.0));
            let r = g.reachable_lanes(&pose, 100.0);
            assert!(
                r.contains(l.id),
                "{}: lane {} not reachable from itself",
                path.display(),
                l.id
            );
            assert!(
                r.distance_to(&p) < 1e-6,
                "{}: lane {} distance {} set {:?} starts {:?}",
                path.display(),
                l.id,
                r.distance_to(&p),
                r.get(l.id),
                r.start_lanes()
            );
            nonempty += 1;
            for rl in r.lanes() {
                assert!(rl.cost_to_start < 100.0);
                assert!(rl.from_station <= rl.to_station);
                if let Some(from) = rl.reached_from {
                    assert!(r.contains(from));
                    let succ = g.successors_in_graph(from);
                    let (left, right) = g.lane_change_neighbors(from);
                    assert!(
                        succ.contains(&rl.lane_id)
                            || left == Some(rl.lane_id)
                            || right == Some(rl.lane_id)
                    );
                }
            }
            // Every in-graph successor is reachable when the lane ends within budget.
            if l.length() - 2.0 < 100.0 {
                for s in g.successors_in_graph(l.id) {
                    assert!(r.contains(s));
                }
            }
        }
        assert!(nonempty > 0);
        // A point far from the map reaches nothing.
        let far = g.reachable_lanes(&Isometry2::new(Vector2::new(1e6, 1e6), 0.0), 100.0);
        assert!(far.is_empty());
        assert!(far.distance_to(&Point2::new(0.0, 0.0)).is_infinite());
    }
}

#[test]
fn nearest_lane_and_drivable_area_agree_on_lane_points() {
    for (path, g) in load_all() {
        for l in g.lanes() {
            let s = 0.5 * l.length();
            let p = l.point_at(s);
            let pose = Isometry2::new(Vector2::new(p.x, p.y), l.heading_at(s));
            let m = g.nearest_lanes(&pose, 8, 1.0);
            assert!(
                m.iter().any(|m| m.lane_id == l.id && m.distance < 1e-6),
                "{}: lane {} not found at its own midpoint",
                path.display(),
                l.id
            );
            let within = g.lanes_within(&p, 0.5);
            assert!(within.iter().any(|w| w.lane_id == l.id));
        }
        let (lo, _) = g.bounds().unwrap();
        assert!(!g.in_drivable_area(&Point2::new(lo.x - 10.0, lo.y - 10.0)));
    }
}

#[test]
fn writer_round_trips_real_maps() {
    for (path, g) in load_all() {
        let back = LaneGraph::from_av2_json_str(&g.to_av2_json()).unwrap();
        assert_eq!(back.stats().lanes, g.stats().lanes, "{}", path.display());
        assert_eq!(back.stats().connection_exits, g.stats().connection_exits);
        for (a, b) in g.lanes().iter().zip(back.lanes()) {
            assert_eq!(a.id, b.id);
            assert_eq!(a.successors, b.successors);
            assert_eq!(a.left_neighbor, b.left_neighbor);
            assert_eq!(a.lane_type, b.lane_type);
            assert_eq!(a.centerline.len(), b.centerline.len());
            assert!((a.length() - b.length()).abs() < 1e-6);
        }
    }
}

/// A pose on the lane nearest the middle of the forecasting map reaches further lanes.
#[test]
fn a_pose_near_the_map_centre_reaches_further_lanes() {
    let Some(dir) = data_dir() else { return };
    let g = LaneGraph::load_av2(
        dir.join("forecasting/log_map_archive_0a1e6f0a-1817-4a98-b02e-db8c9327d151.json"),
    )
    .unwrap();
    let (lo, hi) = g.bounds().unwrap();
    let centre = Point2::new(0.5 * (lo.x + hi.x), 0.5 * (lo.y + hi.y));
    let near = g.nearest_lane(&centre, 500.0).unwrap();
    let pose = Isometry2::new(Vector2::new(near.point.x, near.point.y), near.lane_heading);
    let r = g.reachable_lanes(&pose, 100.0);
    assert!(r.contains(near.lane_id));
    assert!(r.len() >= 2);
}

/// Headings (degrees, relative to the pose) at the far end of every reachable stretch.
fn end_turns(g: &LaneGraph, r: &lamp_map::ReachableSet<'_>, heading: f64) -> Vec<f64> {
    r.lanes()
        .iter()
        .map(|rl| {
            let l = g.lane(rl.lane_id).unwrap();
            lamp_map::geometry::wrap_angle(l.heading_at(rl.to_station) - heading).to_degrees()
        })
        .collect()
}

/// The two poses whose reachable sets were checked by eye on `lampd plot map` output
/// (see the lane-graph note): approaching an intersection, the set holds the current
/// lane, then left turn, straight on and right turn (at PIT the right turn onto a
/// multi-lane road fans out by lane changes), and nothing behind the pose.
#[test]
fn reachable_sets_checked_on_the_plots() {
    let Some(dir) = data_dir() else { return };
    let cases = [
        (
            "maps/PIT_city_71109.json",
            5176.365,
            2461.585,
            -2.1928,
            60.0,
            56234586u64,
        ),
        (
            "maps/MIA_city_47894.json",
            710.64,
            2251.32,
            0.0583,
            100.0,
            37987410u64,
        ),
    ];
    for (file, x, y, h, budget, start) in cases {
        let g = LaneGraph::load_av2(dir.join(file)).unwrap();
        let pose = Isometry2::new(Vector2::new(x, y), h);
        let r = g.reachable_lanes(&pose, budget);
        assert_eq!(r.start_lanes()[0].lane_id, start, "{file}");
        let turns = end_turns(&g, &r, h);
        println!("{file}: {} lanes, end headings {turns:.0?}", r.len());
        assert!(
            turns.iter().any(|t| (50.0..130.0).contains(t)),
            "{file}: no left turn"
        );
        assert!(
            turns.iter().any(|t| t.abs() < 20.0),
            "{file}: no straight on"
        );
        assert!(
            turns.iter().any(|t| (-130.0..-50.0).contains(t)),
            "{file}: no right turn"
        );
        assert!(
            turns.iter().all(|t| t.abs() < 150.0),
            "{file}: a lane runs back"
        );
        // Nothing starts behind the pose on the current lane.
        let cur = r.get(start).unwrap();
        assert!((cur.from_station - r.start_lanes()[0].station).abs() < 1e-9);
    }
}
