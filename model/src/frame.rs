//! The agent-centric frame: the one transform between the world frame and a target's frame,
//! used by the features, the back-transform of predictions, and the tests.

use nalgebra::{Isometry2, Point2, Vector2};

use lamp_shared::AgentState;

/// The frame of a target agent at its last observed step: origin at its position, x axis
/// along its heading. World to agent is `iso.inverse()`, agent to world is `iso`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AgentFrame {
    /// Agent-to-world isometry.
    pub iso: Isometry2<f32>,
}

impl AgentFrame {
    /// The frame with origin `(x, y)` and x axis at `heading` (radians, world frame).
    pub fn new(x: f32, y: f32, heading: f32) -> AgentFrame {
        AgentFrame {
            iso: Isometry2::new(Vector2::new(x, y), heading),
        }
    }

    /// The frame of an agent state (its position and heading).
    pub fn of_state(state: &AgentState) -> AgentFrame {
        AgentFrame::new(state.x, state.y, state.heading)
    }

    /// A world-frame point in this frame.
    pub fn to_local(&self, p: [f32; 2]) -> [f32; 2] {
        let q = self.iso.inverse_transform_point(&Point2::new(p[0], p[1]));
        [q.x, q.y]
    }

    /// A point of this frame in the world frame.
    pub fn to_world(&self, p: [f32; 2]) -> [f32; 2] {
        let q = self.iso.transform_point(&Point2::new(p[0], p[1]));
        [q.x, q.y]
    }

    /// A world-frame vector (velocity, direction) in this frame: rotated, not shifted.
    pub fn vector_to_local(&self, v: [f32; 2]) -> [f32; 2] {
        let q = self.iso.inverse_transform_vector(&Vector2::new(v[0], v[1]));
        [q.x, q.y]
    }

    /// A world-frame heading in this frame, radians.
    pub fn heading_to_local(&self, heading: f32) -> f32 {
        heading - self.iso.rotation.angle()
    }

    /// Position of the frame's origin in the world.
    pub fn origin(&self) -> [f32; 2] {
        [self.iso.translation.x, self.iso.translation.y]
    }

    /// Heading of the frame's x axis in the world, radians.
    pub fn heading(&self) -> f32 {
        self.iso.rotation.angle()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_origin() {
        let f = AgentFrame::new(10.0, -3.0, 0.7);
        let p = [4.5, 8.25];
        let back = f.to_world(f.to_local(p));
        assert!((back[0] - p[0]).abs() < 1e-4 && (back[1] - p[1]).abs() < 1e-4);
        let o = f.to_local([10.0, -3.0]);
        assert!(o[0].abs() < 1e-5 && o[1].abs() < 1e-5);
    }

    #[test]
    fn heading_direction_becomes_x_axis() {
        let f = AgentFrame::new(1.0, 2.0, std::f32::consts::FRAC_PI_2);
        // One metre along the heading (world +y) is local +x.
        let q = f.to_local([1.0, 3.0]);
        assert!((q[0] - 1.0).abs() < 1e-5 && q[1].abs() < 1e-5, "{q:?}");
        let v = f.vector_to_local([0.0, 2.0]);
        assert!((v[0] - 2.0).abs() < 1e-5 && v[1].abs() < 1e-5, "{v:?}");
        assert!(f.heading_to_local(std::f32::consts::FRAC_PI_2).abs() < 1e-6);
    }
}
