//! Small synthetic scenes for tests, examples and the inference benchmark: a straight
//! four-lane road as plain polylines, and agents driving the lanes of a lane graph.

use lamp_shared::limits::HISTORY_STEPS;
use lamp_shared::{Agent, AgentState, AgentType, Scene};

use lamp_map::LaneGraph;

use crate::features::{PolylineKind, PolylineMap};

/// A scene of `n` target agents (at most 128) on four parallel lanes, and its map: every
/// agent is a target; some histories start late; every fifth agent is a cyclist.
pub fn straight_road_scene(n: usize) -> (Scene, PolylineMap) {
    let mut agents = Vec::new();
    for i in 0..n {
        let lane_y = (i % 4) as f32 * 3.5;
        let speed = 5.0 + i as f32 * 0.7;
        let x0 = (i / 4) as f32 * 12.0;
        let history = (0..HISTORY_STEPS)
            .map(|t| {
                let time = (t as f32 - 49.0) * 0.1;
                AgentState {
                    x: x0 + speed * time,
                    y: lane_y + 0.1 * (i as f32 * 0.3 + time).sin(),
                    heading: 0.003 * i as f32,
                    vx: speed,
                    vy: 0.0,
                    valid: t >= i % 7,
                }
            })
            .collect();
        agents.push(numbered_agent(i, history));
    }
    let mut map = PolylineMap::default();
    for lane in 0..4 {
        let y = lane as f32 * 3.5;
        map.polylines
            .push((vec![[-200.0, y], [600.0, y]], PolylineKind::LaneCenterline));
    }
    map.polylines.push((
        vec![[-200.0, -1.75], [600.0, -1.75]],
        PolylineKind::LaneBoundary,
    ));
    map.polylines
        .push((vec![[30.0, -10.0], [30.0, 20.0]], PolylineKind::Crosswalk));
    (
        Scene {
            sequence: 1,
            capture_time_ns: 0,
            map_id: 0,
            agents,
        },
        map,
    )
}

/// A scene of `n` target agents (at most 128) driving along the lanes of `graph` (agent i
/// on lane 5 i modulo the lane count, at 5 to 14 m/s, its history ending at most 60 % of
/// the way along the lane; steps before the lane's start are unobserved): what
/// `lampd bench infer` serves, so that it pays for the lane graph as the daemon does.
/// Every fifth agent is a cyclist. No agents when the graph has no lanes.
pub fn lane_graph_scene(graph: &LaneGraph, n: usize) -> Scene {
    let lanes = graph.lanes();
    let mut agents = Vec::new();
    for i in 0..n {
        let Some(lane) = lanes.get((i * 5) % lanes.len().max(1)) else {
            break;
        };
        let speed = 5.0 + (i % 10) as f64;
        let end = (0.6 * lane.length()).min(speed * 4.9 + 5.0);
        let history = (0..HISTORY_STEPS)
            .map(|t| {
                let s = end - speed * (HISTORY_STEPS - 1 - t) as f64 * 0.1;
                let at = s.max(0.0);
                let p = lane.point_at(at);
                let h = lane.heading_at(at);
                AgentState {
                    x: p.x as f32,
                    y: p.y as f32,
                    heading: h as f32,
                    vx: (speed * h.cos()) as f32,
                    vy: (speed * h.sin()) as f32,
                    valid: s >= 0.0,
                }
            })
            .collect();
        agents.push(numbered_agent(i, history));
    }
    Scene {
        sequence: 1,
        capture_time_ns: 0,
        map_id: 0,
        agents,
    }
}

/// Target agent `i` of a synthetic scene: track id 100 + i, every fifth a cyclist.
fn numbered_agent(i: usize, history: Vec<AgentState>) -> Agent {
    Agent {
        track_id: 100 + i as u64,
        agent_type: if i % 5 == 4 {
            AgentType::Cyclist
        } else {
            AgentType::Vehicle
        },
        predict: true,
        history,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lane_graph_scene_agents_drive_on_lanes() {
        let graph = LaneGraph::default_map();
        let scene = lane_graph_scene(&graph, 32);
        assert_eq!(scene.agents.len(), 32);
        for agent in &scene.agents {
            let (_, last) = agent.last_valid().expect("a valid state");
            let pose = lamp_map::Isometry2::new(
                lamp_map::Vector2::new(last.x as f64, last.y as f64),
                last.heading as f64,
            );
            assert!(!graph.reachable_lanes(&pose, 10.0).is_empty());
        }
    }
}
