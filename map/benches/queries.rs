//! Query speed on the largest real map of `../shared/data/av2/` (by lane count):
//! load, nearest lane, point in drivable area, reachable set of 100 m, trajectory
//! lane matching and map polylines. Skips (prints why) when the data is missing.
//!
//! `cargo bench -p lamp-map --bench queries`

use criterion::{Criterion, criterion_group, criterion_main};
use lamp_map::{Isometry2, LaneGraph, Point2, Vector2};
use std::hint::black_box;
use std::path::PathBuf;

fn largest_map() -> Option<(PathBuf, String)> {
    let dir = match std::env::var_os("LAMP_AV2_DIR") {
        Some(d) => PathBuf::from(d),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/av2"),
    };
    let mut best: Option<(usize, PathBuf, String)> = None;
    for sub in ["maps", "forecasting"] {
        for e in std::fs::read_dir(dir.join(sub)).ok()?.flatten() {
            let p = e.path();
            if p.extension().is_none_or(|x| x != "json") {
                continue;
            }
            let text = std::fs::read_to_string(&p).ok()?;
            let lanes = LaneGraph::from_av2_json_str(&text).ok()?.lanes().len();
            if best.as_ref().is_none_or(|b| lanes > b.0) {
                best = Some((lanes, p, text));
            }
        }
    }
    best.map(|(_, p, t)| (p, t))
}

fn queries(c: &mut Criterion) {
    let Some((path, text)) = largest_map() else {
        eprintln!("SKIPPED: Argoverse 2 sample maps not found (set LAMP_AV2_DIR)");
        return;
    };
    let graph = LaneGraph::from_av2_json_str(&text).unwrap();
    println!(
        "map {}: {} lanes, {} drivable areas",
        path.display(),
        graph.lanes().len(),
        graph.drivable_areas().len()
    );
    // Query points: lane midpoints with their headings, shifted sideways by a metre.
    let poses: Vec<Isometry2<f64>> = graph
        .lanes()
        .iter()
        .map(|l| {
            let s = 0.5 * l.length();
            let p = l.point_at(s);
            Isometry2::new(Vector2::new(p.x + 0.7, p.y - 0.7), l.heading_at(s))
        })
        .collect();
    let points: Vec<Point2<f64>> = poses
        .iter()
        .map(|p| Point2::from(p.translation.vector))
        .collect();

    c.bench_function("load_av2 (largest city map, from memory)", |b| {
        b.iter(|| LaneGraph::from_av2_json_str(black_box(&text)).unwrap())
    });
    c.bench_function("load_av2 (largest city map, from file)", |b| {
        b.iter(|| LaneGraph::load_av2(black_box(&path)).unwrap())
    });
    let mut i = 0;
    c.bench_function("nearest_lanes k=1", |b| {
        b.iter(|| {
            i = (i + 1) % poses.len();
            graph.nearest_lanes(black_box(&poses[i]), 1, 10.0)
        })
    });
    c.bench_function("nearest_lanes k=4", |b| {
        b.iter(|| {
            i = (i + 1) % poses.len();
            graph.nearest_lanes(black_box(&poses[i]), 4, 10.0)
        })
    });
    c.bench_function("in_drivable_area", |b| {
        b.iter(|| {
            i = (i + 1) % points.len();
            graph.in_drivable_area(black_box(&points[i]))
        })
    });
    c.bench_function("reachable_lanes 100 m", |b| {
        b.iter(|| {
            i = (i + 1) % poses.len();
            graph.reachable_lanes(black_box(&poses[i]), 100.0).len()
        })
    });
    let sets: Vec<_> = poses
        .iter()
        .map(|p| graph.reachable_lanes(p, 100.0))
        .collect();
    c.bench_function("ReachableSet::distance_to", |b| {
        b.iter(|| {
            i = (i + 1) % points.len();
            sets[i].distance_to(black_box(&points[(i * 7) % points.len()]))
        })
    });
    // A 60-step trajectory along each pose's heading at 10 m/s.
    let trajectories: Vec<Vec<Point2<f64>>> = poses
        .iter()
        .map(|p| {
            let h = p.rotation.angle();
            let o = Point2::from(p.translation.vector);
            (1..=60)
                .map(|t| o + Vector2::new(h.cos(), h.sin()) * (t as f64))
                .collect()
        })
        .collect();
    c.bench_function("match_trajectory 60 steps", |b| {
        b.iter(|| {
            i = (i + 1) % poses.len();
            graph
                .match_trajectory(black_box(&poses[i]), &trajectories[i])
                .steps
                .len()
        })
    });
    c.bench_function("polylines_near r=50 m, 64 x 20 pts @ 1 m", |b| {
        b.iter(|| {
            i = (i + 1) % poses.len();
            graph
                .polylines_near(black_box(&poses[i]), 50.0, 64, 20, 1.0)
                .len()
        })
    });
}

criterion_group!(benches, queries);
criterion_main!(benches);
