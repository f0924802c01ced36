//! Speed of the metrics alone on the real Argoverse 2 map (an `#[ignore]` test that
//! prints; run with `cargo test -p lamp-metrics --test speed -- --ignored --nocapture`).
//!
//! Forecasts are made along the map's lanes: an agent at the start of each lane, six
//! modes along its centerline at 0 to 15 m/s, the ground truth at 9 m/s.

use std::path::PathBuf;
use std::time::Instant;

use lamp_map::{Isometry2, LaneGraph, Vector2};
use lamp_metrics::{Aggregator, GroundTruth, Modes, agent_metrics, feasibility};
use lamp_shared::{AgentType, FUTURE_STEPS, MODES, STEP_SECONDS};

fn av2_map() -> Option<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/av2/forecasting");
    let found = std::fs::read_dir(&dir).ok().and_then(|rd| {
        rd.flatten()
            .map(|e| e.path())
            .find(|p| p.extension().is_some_and(|e| e == "json"))
    });
    if found.is_none() {
        eprintln!("skipping: no Argoverse 2 map JSON in {}", dir.display());
    }
    found
}

/// Points along a lane's centerline from station 0 at `speed` m/s.
fn along(graph: &LaneGraph, lane: usize, speed: f32) -> lamp_metrics::Trajectory {
    let lane = &graph.lanes()[lane];
    std::array::from_fn(|t| {
        let s = f64::from(speed * STEP_SECONDS * (t as f32 + 1.0));
        let p = lane.point_at(s.min(lane.length()));
        [p.x as f32, p.y as f32]
    })
}

#[test]
#[ignore = "prints the speed of the metrics; run on demand"]
fn metrics_speed_on_the_real_map() {
    let Some(path) = av2_map() else { return };
    let graph = LaneGraph::load_av2(&path).unwrap();
    let rounds = 40;
    let mut agg = Aggregator::new();
    let mut agents = 0u64;
    let mut accuracy_only = 0.0f64;
    let start = Instant::now();
    for _ in 0..rounds {
        for lane in 0..graph.lanes().len() {
            let modes: Modes = std::array::from_fn(|k| along(&graph, lane, 3.0 * k as f32));
            let gt = GroundTruth::full(along(&graph, lane, 9.0));
            let l = &graph.lanes()[lane];
            let p0 = l.point_at(0.0);
            let pose = Isometry2::new(Vector2::new(p0.x, p0.y), l.heading_at(0.0));
            let f = feasibility(&graph, &pose, &modes);
            let t = Instant::now();
            let m = agent_metrics(&modes, &[1.0 / MODES as f32; MODES], &gt, Some(f)).unwrap();
            accuracy_only += t.elapsed().as_secs_f64();
            agg.add(AgentType::Vehicle, Some(9.0), &m);
            agents += 1;
        }
    }
    let total = start.elapsed().as_secs_f64();
    let row = agg.row("along lanes", lamp_metrics::Subset::All);
    println!(
        "{agents} agents on {} lanes: all metrics {:.0} agents/s ({:.1} us per agent); accuracy and diversity alone {:.0} agents/s",
        graph.lanes().len(),
        agents as f64 / total,
        1e6 * total / agents as f64,
        agents as f64 / accuracy_only
    );
    println!(
        "(sanity: DAC {:.3}, FR {:.3}, minFDE6 {:.3} m, {} steps)",
        row.dac.unwrap_or(f64::NAN),
        row.fr.unwrap_or(f64::NAN),
        row.min_fde.unwrap_or(f64::NAN),
        FUTURE_STEPS
    );
    assert_eq!(agg.count(lamp_metrics::Subset::All), agents);
}
