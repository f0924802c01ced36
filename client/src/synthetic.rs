//! Synthetic agents for demos, benchmarks and tests: straight and circling road users
//! with exact histories, written in place into a [`SceneWriter`]. (lamp-sim makes
//! realistic traffic on a lane graph; this needs nothing but a clock.)
//!
//! Agent `i` has track id `1000 + i`; every seventh is a pedestrian, the rest vehicles.
//! Even agents drive straight, odd ones on a circle, each from its own start point.

use lamp_shared::{AgentType, HISTORY_STEPS, STEP_SECONDS, WireState};

use crate::{PublishError, SceneWriter};

/// Track id of synthetic agent `index`.
pub fn track_id(index: usize) -> u64 {
    1000 + index as u64
}

/// Type of synthetic agent `index`.
pub fn agent_type(index: usize) -> AgentType {
    if index % 7 == 6 {
        AgentType::Pedestrian
    } else {
        AgentType::Vehicle
    }
}

/// The state of synthetic agent `index` at `time_s` seconds.
pub fn state(index: usize, time_s: f64) -> WireState {
    let i = index as f64;
    let speed = if agent_type(index) == AgentType::Pedestrian {
        1.4
    } else {
        4.0 + (index % 9) as f64 * 1.5
    };
    let (x0, y0) = ((index % 16) as f64 * 12.0, (index / 16) as f64 * 12.0);
    let heading0 = i * 0.7;
    let (x, y, heading) = if index.is_multiple_of(2) {
        let d = speed * time_s;
        (x0 + d * heading0.cos(), y0 + d * heading0.sin(), heading0)
    } else {
        let yaw_rate = 0.08 + (index % 5) as f64 * 0.04;
        let radius = speed / yaw_rate;
        let th = heading0 + yaw_rate * time_s;
        // Centre to the left of the start heading.
        let (cx, cy) = (x0 - radius * heading0.sin(), y0 + radius * heading0.cos());
        (cx + radius * th.sin(), cy - radius * th.cos(), th)
    };
    // Headings are kept in (-pi, pi].
    let h =
        (heading + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    WireState {
        x: x as f32,
        y: y as f32,
        heading: h as f32,
        vx: (speed * heading.cos()) as f32,
        vy: (speed * heading.sin()) as f32,
        valid: 1,
        reserved: [0; 3],
    }
}

/// Fills `history` for agent `index` with the capture time at `time_s` (the last step).
pub fn fill_history(index: usize, time_s: f64, history: &mut [WireState; HISTORY_STEPS]) {
    for (k, slot) in history.iter_mut().enumerate() {
        let t = time_s - (HISTORY_STEPS - 1 - k) as f64 * f64::from(STEP_SECONDS);
        *slot = state(index, t);
    }
}

/// Pushes `agents` synthetic agents at `time_s`; every `target_every`-th (from 0) is a
/// target.
pub fn push_agents(
    writer: &mut SceneWriter<'_>,
    agents: usize,
    target_every: usize,
    time_s: f64,
) -> Result<(), PublishError> {
    for i in 0..agents {
        writer.push_agent(
            track_id(i),
            agent_type(i),
            i.is_multiple_of(target_every.max(1)),
            |h| fill_history(i, time_s, h),
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histories_move_at_the_stated_speed() {
        let mut h = [WireState::default(); HISTORY_STEPS];
        for index in [0, 1, 6] {
            fill_history(index, 10.0, &mut h);
            let (a, b) = (h[48], h[49]);
            let step = ((b.x - a.x).powi(2) + (b.y - a.y).powi(2)).sqrt() / STEP_SECONDS;
            let v = (b.vx * b.vx + b.vy * b.vy).sqrt();
            assert!((step - v).abs() < 0.05 * v, "agent {index}: {step} vs {v}");
            assert!(h.iter().all(|s| s.valid == 1 && s.x.is_finite()));
        }
        assert_eq!(agent_type(6), AgentType::Pedestrian);
        assert_eq!(track_id(3), 1003);
    }
}
