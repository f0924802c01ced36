//! The ground-truth futures of lamp-sim's traffic, observed with tracker noise, are
//! feasible by FR's own rules: a metric that failed the truth would judge jitter, not
//! driving.

use std::sync::Arc;

use lamp_map::LaneGraph;
use lamp_metrics::{Modes, feasibility, pose_of};
use lamp_shared::{AgentType, HISTORY_STEPS};
use lamp_sim::{
    LogInfo, NOW_STEP, ObservationConfig, ScenarioGenerator, TrafficConfig, TrafficMap,
};

#[test]
fn ground_truth_futures_of_simulated_vehicles_are_feasible() {
    let graph = Arc::new(LaneGraph::default_map());
    let map = Arc::new(TrafficMap::new(graph.clone(), &TrafficConfig::default(), 1));
    let mut generator = ScenarioGenerator::new(
        map,
        TrafficConfig::default(),
        ObservationConfig::default(),
        11,
        LogInfo {
            log_id: "log".into(),
            city: "synthetic".into(),
            map_id: Some(1),
            start_timestamp: 1_704_067_200_000_000_000,
        },
    )
    .unwrap();
    let (mut judged, mut feasible, mut standing) = (0usize, 0usize, 0usize);
    // Calibrated traffic is sparse: about one scored vehicle a window.
    for _ in 0..48 {
        let scenario = generator.next_scenario();
        let scene = scenario.to_scene(NOW_STEP, 1).unwrap();
        for future in scenario.ground_truth(NOW_STEP) {
            if future.agent_type != AgentType::Vehicle || !future.valid.iter().all(|&v| v) {
                continue;
            }
            let current = scene
                .agents
                .iter()
                .find(|a| a.track_id == future.track_id)
                .map(|a| a.history[HISTORY_STEPS - 1])
                .unwrap();
            let start = [current.x, current.y];
            let end = future.points[future.points.len() - 1];
            if (end[0] - start[0]).hypot(end[1] - start[1]) < 1.0 {
                standing += 1;
            }
            let modes: Modes = [future.points; 6];
            let f = feasibility(&graph, &pose_of(&current), &modes);
            judged += 1;
            feasible += usize::from(f.feasible[0]);
        }
    }
    assert!(judged >= 20, "only {judged} scored vehicles");
    assert!(standing > 0, "no standing vehicle among {judged}");
    assert!(
        feasible as f64 >= 0.95 * judged as f64,
        "{feasible} of {judged} true futures are FR-feasible ({standing} standing)"
    );
}
