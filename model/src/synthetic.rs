//! A small synthetic scene on a straight four-lane road, for tests, examples and the
//! inference benchmark.

use lamp_shared::limits::HISTORY_STEPS;
use lamp_shared::{Agent, AgentState, AgentType, Scene};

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
        agents.push(Agent {
            track_id: 100 + i as u64,
            agent_type: if i % 5 == 4 {
                AgentType::Cyclist
            } else {
                AgentType::Vehicle
            },
            predict: true,
            history,
        });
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
