//! The kinematic multimodal baseline: six physically plausible motion hypotheses per
//! agent, from its last observed state and its recent heading and speed history.
//!
//! Modes, in output order, with their prior probabilities:
//! 0. constant turn rate and velocity (CTRV), turn rate from the heading history (0.30);
//! 1. constant velocity, straight on (0.20);
//! 2. constant turn rate and acceleration (CTRA), acceleration from the speed history (0.15);
//! 3. braking at [`BRAKE_MPS2`] to a stop, turn rate kept (0.15);
//! 4. and 5. a turn to the left and to the right: the estimated turn rate plus or minus
//!    the rate that gives [`SWERVE_LATERAL_MPS2`] of lateral acceleration (0.10 each).
//!
//! A stationary agent (speed under [`STATIONARY_MPS`]) stays where it is in every mode.
//! Points are in the world frame, [`FUTURE_STEPS`] of them at [`STEP_SECONDS`], the first
//! one step after the last observed state (whatever step of the history that was, the
//! horizon is counted from the capture time: missing recent steps are extrapolated over).

use lamp_shared::{
    Agent, AgentPrediction, AgentState, AgentStatus, FUTURE_STEPS, MODES, STEP_SECONDS, Scene,
};

use crate::{PredictError, Predictor};

/// Prior probability of each mode (sums to 1).
pub const MODE_PRIORS: [f32; MODES] = [0.30, 0.20, 0.15, 0.15, 0.10, 0.10];
/// Deceleration of the braking mode, m/s².
pub const BRAKE_MPS2: f32 = 3.0;
/// Lateral acceleration of the left and right turn modes, m/s².
pub const SWERVE_LATERAL_MPS2: f32 = 2.0;
/// Below this speed an agent is taken as standing still, m/s.
pub const STATIONARY_MPS: f32 = 0.3;
/// Largest turn rate used, rad/s.
pub const MAX_YAW_RATE: f32 = 1.0;
/// Largest |acceleration| used, m/s².
pub const MAX_ACCEL_MPS2: f32 = 4.0;
/// Fastest speed any mode reaches, m/s.
pub const MAX_SPEED_MPS: f32 = 45.0;
/// How far back (in steps) the turn rate and acceleration are estimated over.
pub const ESTIMATE_WINDOW_STEPS: usize = 10;

/// The motion state extrapolation starts from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionEstimate {
    /// Position x, world frame, m.
    pub x: f32,
    /// Position y, world frame, m.
    pub y: f32,
    /// Direction of travel, rad.
    pub heading: f32,
    /// Speed, m/s.
    pub speed: f32,
    /// Turn rate, rad/s (clamped to [`MAX_YAW_RATE`]).
    pub yaw_rate: f32,
    /// Longitudinal acceleration, m/s² (clamped to [`MAX_ACCEL_MPS2`]).
    pub accel: f32,
    /// Steps between the last observed state and the capture time (0 when the last
    /// history step is observed).
    pub steps_since_observed: usize,
}

/// Wraps an angle to (-pi, pi].
fn wrap_angle(a: f32) -> f32 {
    let two_pi = std::f32::consts::TAU;
    let mut a = a % two_pi;
    if a > std::f32::consts::PI {
        a -= two_pi;
    } else if a <= -std::f32::consts::PI {
        a += two_pi;
    }
    a
}

/// Speed and direction of travel of a state: its velocity, or its heading when the
/// velocity is too small to give a direction.
fn speed_and_direction(s: &AgentState) -> (f32, f32) {
    let speed = (s.vx * s.vx + s.vy * s.vy).sqrt();
    let dir = if speed >= STATIONARY_MPS {
        s.vy.atan2(s.vx)
    } else {
        s.heading
    };
    (speed, dir)
}

/// Estimates the motion state of an agent, or `None` when it has no observed state.
pub fn estimate_motion(agent: &Agent) -> Option<MotionEstimate> {
    let (last_i, last) = agent.last_valid()?;
    let (speed, heading) = speed_and_direction(last);
    let steps_since_observed = agent.history.len() - 1 - last_i;
    // The oldest observed state within the window before `last`.
    let earlier = agent.history[..last_i]
        .iter()
        .enumerate()
        .rev()
        .take_while(|(i, _)| last_i - i <= ESTIMATE_WINDOW_STEPS)
        .filter(|(_, s)| s.valid)
        .last();
    let (yaw_rate, accel) = match earlier {
        Some((i, prev)) if speed >= STATIONARY_MPS => {
            let dt = (last_i - i) as f32 * STEP_SECONDS;
            let (prev_speed, prev_dir) = speed_and_direction(prev);
            let yaw = if prev_speed >= STATIONARY_MPS {
                wrap_angle(heading - prev_dir) / dt
            } else {
                wrap_angle(last.heading - prev.heading) / dt
            };
            let acc = (speed - prev_speed) / dt;
            (
                yaw.clamp(-MAX_YAW_RATE, MAX_YAW_RATE),
                acc.clamp(-MAX_ACCEL_MPS2, MAX_ACCEL_MPS2),
            )
        }
        _ => (0.0, 0.0),
    };
    Some(MotionEstimate {
        x: last.x,
        y: last.y,
        heading,
        speed,
        yaw_rate,
        accel,
        steps_since_observed,
    })
}

/// Rolls a constant turn rate and acceleration model forward and writes
/// [`FUTURE_STEPS`] points, after skipping `skip` steps (the unobserved recent ones).
fn roll_out(
    m: &MotionEstimate,
    yaw_rate: f32,
    accel: f32,
    min_speed: f32,
    out: &mut [[f32; 2]; FUTURE_STEPS],
) {
    const SUBSTEPS: usize = 2;
    let dt = STEP_SECONDS / SUBSTEPS as f32;
    // The heading is carried as a unit vector and turned by fixed rotations: no
    // trigonometry inside the loop.
    let (half_s, half_c) = (0.5 * yaw_rate * dt).sin_cos();
    let (full_s, full_c) = (yaw_rate * dt).sin_cos();
    let (mut hs, mut hc) = m.heading.sin_cos();
    let (mut x, mut y, mut v) = (m.x, m.y, m.speed);
    let total = m.steps_since_observed + FUTURE_STEPS;
    for step in 0..total {
        for _ in 0..SUBSTEPS {
            let v_next = (v + accel * dt).clamp(min_speed, MAX_SPEED_MPS);
            let v_mid = 0.5 * (v + v_next);
            // Direction at mid-substep.
            let (mc, ms) = (hc * half_c - hs * half_s, hs * half_c + hc * half_s);
            x += v_mid * mc * dt;
            y += v_mid * ms * dt;
            let (nc, ns) = (hc * full_c - hs * full_s, hs * full_c + hc * full_s);
            // Renormalise against drift.
            let norm = (nc * nc + ns * ns).sqrt();
            hc = nc / norm;
            hs = ns / norm;
            v = v_next;
        }
        if let Some(k) = step.checked_sub(m.steps_since_observed) {
            out[k] = [x, y];
        }
    }
}

/// The six kinematic modes of one agent, or `None` when it has no observed state.
pub fn predict_agent(agent: &Agent) -> Option<AgentPrediction> {
    let m = estimate_motion(agent)?;
    let mut p = AgentPrediction::empty(agent.track_id, AgentStatus::Ok);
    p.probs = MODE_PRIORS;
    if m.speed < STATIONARY_MPS {
        for mode in p.modes.iter_mut() {
            mode.fill([m.x, m.y]);
        }
        return Some(p);
    }
    let swerve = SWERVE_LATERAL_MPS2 / m.speed.max(3.0);
    let turn = |w: f32| w.clamp(-MAX_YAW_RATE, MAX_YAW_RATE);
    // Modes that keep speed stay at it (min_speed = 0 lets braking reach a stop).
    roll_out(&m, m.yaw_rate, 0.0, 0.0, &mut p.modes[0]);
    roll_out(&m, 0.0, 0.0, 0.0, &mut p.modes[1]);
    roll_out(&m, m.yaw_rate, m.accel, 0.0, &mut p.modes[2]);
    roll_out(&m, m.yaw_rate, -BRAKE_MPS2, 0.0, &mut p.modes[3]);
    roll_out(&m, turn(m.yaw_rate + swerve), 0.0, 0.0, &mut p.modes[4]);
    roll_out(&m, turn(m.yaw_rate - swerve), 0.0, 0.0, &mut p.modes[5]);
    Some(p)
}

/// The kinematic baseline behind the [`Predictor`] trait (model id `kinematic-v1`).
#[derive(Debug, Clone, Default)]
pub struct KinematicPredictor;

impl KinematicPredictor {
    /// The model id it reports.
    pub const MODEL_ID: &'static str = "kinematic-v1";

    /// A new kinematic predictor (it has no state).
    pub fn new() -> KinematicPredictor {
        KinematicPredictor
    }
}

impl Predictor for KinematicPredictor {
    fn model_id(&self) -> &str {
        Self::MODEL_ID
    }

    fn predict(
        &mut self,
        scene: &Scene,
        out: &mut Vec<AgentPrediction>,
    ) -> Result<(), PredictError> {
        for agent in scene.agents.iter().filter(|a| a.predict) {
            out.push(predict_agent(agent).unwrap_or_else(|| {
                AgentPrediction::empty(agent.track_id, AgentStatus::NoValidHistory)
            }));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lamp_shared::{AgentType, HISTORY_STEPS};

    /// An agent observed over the whole history moving at `speed` along a circle of
    /// turn rate `yaw_rate` (straight when 0), ending at the origin heading +x.
    fn agent(speed: f32, yaw_rate: f32, accel: f32) -> Agent {
        let n = HISTORY_STEPS;
        let mut history = vec![AgentState::default(); n];
        // Integrate backwards from the final state.
        let (mut x, mut y, mut th, mut v) = (0.0f32, 0.0f32, 0.0f32, speed);
        for i in (0..n).rev() {
            history[i] = AgentState {
                x,
                y,
                heading: th,
                vx: v * th.cos(),
                vy: v * th.sin(),
                valid: true,
            };
            x -= v * th.cos() * STEP_SECONDS;
            y -= v * th.sin() * STEP_SECONDS;
            th -= yaw_rate * STEP_SECONDS;
            v = (v - accel * STEP_SECONDS).max(0.0);
        }
        Agent {
            track_id: 9,
            agent_type: AgentType::Vehicle,
            predict: true,
            history,
        }
    }

    #[test]
    fn probabilities_sum_to_one() {
        let s: f32 = MODE_PRIORS.iter().sum();
        assert!((s - 1.0).abs() < 1e-6);
        let p = predict_agent(&agent(10.0, 0.0, 0.0)).unwrap();
        assert!((p.probs.iter().sum::<f32>() - 1.0).abs() < 1e-6);
    }

    #[test]
    fn straight_driving_goes_straight_at_speed() {
        let p = predict_agent(&agent(10.0, 0.0, 0.0)).unwrap();
        let end = p.modes[1][FUTURE_STEPS - 1];
        assert!((end[0] - 60.0).abs() < 0.5, "{end:?}");
        assert!(end[1].abs() < 0.1);
        let first = p.modes[1][0];
        assert!((first[0] - 1.0).abs() < 0.05, "{first:?}");
        // The CTRV mode agrees when there is no turn.
        let ctrv_end = p.modes[0][FUTURE_STEPS - 1];
        assert!((ctrv_end[0] - end[0]).abs() < 0.5);
    }

    #[test]
    fn the_turn_rate_is_recovered_from_history() {
        let a = agent(8.0, 0.2, 0.0);
        let m = estimate_motion(&a).unwrap();
        assert!((m.yaw_rate - 0.2).abs() < 0.02, "{m:?}");
        let p = predict_agent(&a).unwrap();
        // Turning left: the CTRV endpoint is to the left (+y) of the straight one.
        assert!(p.modes[0][FUTURE_STEPS - 1][1] > p.modes[1][FUTURE_STEPS - 1][1] + 5.0);
        // The right-turn variant turns less to the left than the left one.
        assert!(p.modes[5][FUTURE_STEPS - 1][1] < p.modes[4][FUTURE_STEPS - 1][1]);
    }

    #[test]
    fn acceleration_and_braking_differ_as_they_should() {
        let a = agent(10.0, 0.0, 2.0);
        let m = estimate_motion(&a).unwrap();
        assert!((m.accel - 2.0).abs() < 0.2, "{m:?}");
        let p = predict_agent(&a).unwrap();
        let cv = p.modes[1][FUTURE_STEPS - 1][0];
        let ctra = p.modes[2][FUTURE_STEPS - 1][0];
        let brake = p.modes[3][FUTURE_STEPS - 1][0];
        assert!(ctra > cv + 10.0);
        // Braking from 10 m/s at 3 m/s² stops after 10^2 / (2*3) = 16.7 m.
        assert!(
            (brake - 10.0 * 10.0 / (2.0 * BRAKE_MPS2)).abs() < 0.5,
            "{brake}"
        );
    }

    #[test]
    fn a_standing_agent_stays() {
        let p = predict_agent(&agent(0.0, 0.0, 0.0)).unwrap();
        for mode in &p.modes {
            assert!(
                mode.iter()
                    .all(|pt| pt[0].abs() < 1e-4 && pt[1].abs() < 1e-4)
            );
        }
    }

    #[test]
    fn no_observed_state_gives_none() {
        let mut a = agent(5.0, 0.0, 0.0);
        for s in a.history.iter_mut() {
            s.valid = false;
        }
        assert!(predict_agent(&a).is_none());
    }

    #[test]
    fn missing_recent_steps_are_extrapolated_over() {
        let mut a = agent(10.0, 0.0, 0.0);
        for s in a.history[45..].iter_mut() {
            s.valid = false;
        }
        let m = estimate_motion(&a).unwrap();
        assert_eq!(m.steps_since_observed, 5);
        let p = predict_agent(&a).unwrap();
        // Last observed at x = -5 m; the first predicted point is 0.1 s after the capture
        // time (x = 0), so 1 m ahead of the origin.
        assert!((p.modes[1][0][0] - 1.0).abs() < 0.05, "{:?}", p.modes[1][0]);
    }

    #[test]
    fn the_predictor_answers_targets_only_in_scene_order() {
        let mut a = agent(5.0, 0.0, 0.0);
        let mut b = agent(5.0, 0.0, 0.0);
        let mut c = agent(5.0, 0.0, 0.0);
        a.track_id = 1;
        b.track_id = 2;
        b.predict = false;
        c.track_id = 3;
        let scene = Scene {
            sequence: 1,
            capture_time_ns: 1,
            map_id: 0,
            agents: vec![a, b, c],
        };
        let mut out = Vec::new();
        KinematicPredictor::new().predict(&scene, &mut out).unwrap();
        let ids: Vec<u64> = out.iter().map(|p| p.track_id).collect();
        assert_eq!(ids, vec![1, 3]);
        assert!(out.iter().all(|p| p.status == AgentStatus::Ok));
    }
}
