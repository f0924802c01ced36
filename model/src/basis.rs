//! Smooth trajectory bases: a path of 60 future points as a weighted sum of a few
//! Bernstein polynomials, so that every decoded path (a motion primitive, a mode's
//! residual) is smooth by construction.
//!
//! Regressing the 60 points independently lets each step wobble on its own; at a small
//! training budget that gives paths whose step directions reverse tens of times, which
//! a lane matcher reads as driving against the lane. A basis of degree n has n
//! coefficients per coordinate (the constant term is dropped, so every path starts at
//! the agent's position "now" and moves away smoothly).
//!
//! [`kinematic_paths`] goes one step further for the decoder's modes: a speed profile
//! (never negative) and a heading profile (starting along the agent's heading, which is
//! the agent frame's x axis), both Bernstein polynomials, integrated step by step. A path
//! built that way cannot jump sideways or reverse: what a lane matcher reads as driving
//! against the lane can only come from a real turn of the heading.

use burn::prelude::*;

use lamp_shared::limits::FUTURE_STEPS;

/// Speed (scaled units per step) that a speed output of softplus value 1 stands for:
/// 1 m per 0.1 s step, 10 m/s.
pub const SPEED_UNIT: f32 = crate::features::POSITION_SCALE;

/// The values `B_{j,n}(t_s)` for j = 1..=n at the future steps t_s = s / 60, s = 1..=60:
/// `[n, 60]` row-major. Each row is one basis function over the future.
pub fn bernstein_values(degree: usize) -> Vec<f32> {
    bernstein_rows(degree, 1)
}

/// Rows j = `first..=degree` of the Bernstein basis of `degree` at the future steps.
fn bernstein_rows(degree: usize, first: usize) -> Vec<f32> {
    let n = degree as i32;
    let mut out = Vec::with_capacity((degree + 1 - first.min(degree + 1)) * FUTURE_STEPS);
    for j in first as i32..=degree as i32 {
        let binom = binomial(n, j);
        for s in 1..=FUTURE_STEPS {
            let t = s as f64 / FUTURE_STEPS as f64;
            out.push((binom * t.powi(j) * (1.0 - t).powi(n - j)) as f32);
        }
    }
    out
}

fn binomial(n: i32, k: i32) -> f64 {
    (1..=k).fold(1.0, |acc, i| acc * (n - k + i) as f64 / i as f64)
}

/// Paths `[rows, 60, 2]` from coefficients `[rows, 2 * degree]` laid out as the `degree`
/// x coefficients, then the `degree` y coefficients.
pub fn paths_from_coefficients(coefficients: Tensor<2>, degree: usize) -> Tensor<3> {
    let [rows, width] = coefficients.dims();
    debug_assert_eq!(width, 2 * degree);
    let device = coefficients.device();
    let basis = Tensor::<2>::from_data(
        TensorData::new(bernstein_values(degree), [degree, FUTURE_STEPS]),
        &device,
    );
    coefficients
        .reshape([rows * 2, degree])
        .matmul(basis)
        .reshape([rows, 2, FUTURE_STEPS])
        .swap_dims(1, 2)
}

/// Coefficients per mode of [`kinematic_paths`]: `degree + 1` for the speed (the
/// constant term included: the speed "now" is not zero), `degree` for the heading.
pub fn kinematic_coefficients(degree: usize) -> usize {
    2 * degree + 1
}

/// Paths `[rows, 60, 2]` (scaled agent frame) from kinematic coefficients
/// `[rows, 2 * degree + 1]`: the first `degree + 1` weight the full Bernstein basis into a
/// speed logit per step, speed = softplus(logit) x [`SPEED_UNIT`]; the other `degree`
/// weight B_1..B_n into the heading (radians from the agent's heading, 0 at "now"). Step
/// s moves by speed_s (cos heading_s, sin heading_s); the path is the running sum.
pub fn kinematic_paths(coefficients: Tensor<2>, degree: usize) -> Tensor<3> {
    let [rows, width] = coefficients.dims();
    debug_assert_eq!(width, kinematic_coefficients(degree));
    let (speed_logit, heading) = speed_and_heading_profiles(coefficients, degree);
    let speed = burn::tensor::activation::softplus(speed_logit, 1.0).mul_scalar(SPEED_UNIT);
    let dx = speed.clone() * heading.clone().cos();
    let dy = speed * heading.sin();
    integrate_steps(dx, dy, rows)
}

/// The speed-logit and heading profiles `[rows, 60]` that kinematic coefficients
/// `[rows, 2 * degree + 1]` weight: the full Bernstein basis for the speed, B_1..B_n
/// (0 at "now") for the heading.
fn speed_and_heading_profiles(coefficients: Tensor<2>, degree: usize) -> (Tensor<2>, Tensor<2>) {
    let device = coefficients.device();
    let full = Tensor::<2>::from_data(
        TensorData::new(bernstein_rows(degree, 0), [degree + 1, FUTURE_STEPS]),
        &device,
    );
    let tail = Tensor::<2>::from_data(
        TensorData::new(bernstein_rows(degree, 1), [degree, FUTURE_STEPS]),
        &device,
    );
    let speed_logit = coefficients.clone().narrow(1, 0, degree + 1).matmul(full);
    let heading = coefficients.narrow(1, degree + 1, degree).matmul(tail);
    (speed_logit, heading)
}

/// The path `[rows, 60, 2]` of per-step moves `dx`, `dy` `[rows, 60]`: their running sum.
fn integrate_steps(dx: Tensor<2>, dy: Tensor<2>, rows: usize) -> Tensor<3> {
    Tensor::stack::<3>(vec![dx.cumsum(1), dy.cumsum(1)], 2).reshape([rows, FUTURE_STEPS, 2])
}

/// Speed (scaled units per step, 0.05 m per step) added along the agent's heading to a
/// slow base path's step before taking its direction in [`kinematic_residual_paths`]:
/// where the base barely moves, its direction is the agent's heading, not noise. The
/// bias fades as exp(-(speed / bias)²), so a moving base keeps its own direction.
const BASE_DIRECTION_BIAS: f32 = 0.05 * SPEED_UNIT;

/// Paths `[rows, 60, 2]` (scaled agent frame) that refine the base paths `base [rows, 60,
/// 2]` (an intention's path, or the previous decoder layer's) in speed and heading, with
/// the coefficients of [`kinematic_paths`]: step s moves at speed softplus(logit_s +
/// softplus⁻¹(base speed_s)) along the base's step direction turned by heading_s. All
/// coefficients zero give the base path back (where it moves at least a few cm per
/// step); whatever the coefficients, the path never jumps sideways and only reverses
/// where the heading turns by more than a right angle.
pub fn kinematic_residual_paths(
    coefficients: Tensor<2>,
    degree: usize,
    base: Tensor<3>,
) -> Tensor<3> {
    let [rows, width] = coefficients.dims();
    debug_assert_eq!(width, kinematic_coefficients(degree));
    let device = coefficients.device();
    let base = base.detach();
    let origin = Tensor::<3>::zeros([rows, 1, 2], &device);
    let previous = Tensor::cat(vec![origin, base.clone().narrow(1, 0, FUTURE_STEPS - 1)], 1);
    let step = base - previous;
    let sx = step.clone().narrow(2, 0, 1).reshape([rows, FUTURE_STEPS]);
    let sy = step.narrow(2, 1, 1).reshape([rows, FUTURE_STEPS]);
    let base_speed = (sx.clone().powi_scalar(2) + sy.clone().powi_scalar(2)).sqrt();
    let fade = base_speed
        .clone()
        .div_scalar(BASE_DIRECTION_BIAS)
        .powi_scalar(2)
        .neg()
        .exp();
    let bx = sx + fade.mul_scalar(BASE_DIRECTION_BIAS);
    let norm = (bx.clone().powi_scalar(2) + sy.clone().powi_scalar(2))
        .add_scalar(1e-12)
        .sqrt();
    let (ux, uy) = (bx / norm.clone(), sy / norm);
    // softplus⁻¹(y) = ln(e^y - 1), with y kept off 0.
    let base_logit = base_speed
        .div_scalar(SPEED_UNIT)
        .clamp_min(1e-3)
        .exp()
        .sub_scalar(1.0)
        .log();
    let (speed_logit, turn) = speed_and_heading_profiles(coefficients, degree);
    let speed =
        burn::tensor::activation::softplus(speed_logit + base_logit, 1.0).mul_scalar(SPEED_UNIT);
    let (cos, sin) = (turn.clone().cos(), turn.sin());
    let dx = speed.clone() * (ux.clone() * cos.clone() - uy.clone() * sin.clone());
    let dy = speed * (ux * sin + uy * cos);
    integrate_steps(dx, dy, rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bernstein_rows_with_the_constant_term_sum_to_one() {
        // The dropped B_0 = (1 - t)^n completes the partition of unity.
        let degree = 8;
        let v = bernstein_values(degree);
        for s in 0..FUTURE_STEPS {
            let t = (s + 1) as f64 / FUTURE_STEPS as f64;
            let sum: f64 = (0..degree).map(|j| v[j * FUTURE_STEPS + s] as f64).sum();
            assert!((sum + (1.0 - t).powi(degree as i32) - 1.0).abs() < 1e-5);
        }
    }

    #[test]
    fn kinematic_paths_integrate_speed_along_heading_and_never_reverse() {
        let degree = 5;
        let device = Device::flex();
        // Speed logits all ln(e - 1): softplus 1, one SPEED_UNIT per step. Heading: all
        // control points at pi/2, so the heading turns from 0 to pi/2.
        let mut c = vec![(std::f32::consts::E - 1.0).ln(); degree + 1];
        c.extend(vec![std::f32::consts::FRAC_PI_2; degree]);
        // A second row with strongly negative speed logits: standing still.
        let mut still = vec![-30.0f32; degree + 1];
        still.extend(vec![3.0f32; degree]);
        c.extend(still);
        let c = Tensor::<2>::from_data(
            TensorData::new(c, [2, kinematic_coefficients(degree)]),
            &device,
        );
        let p = kinematic_paths(c, degree)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let (mut prev, mut length) = ([0.0f32; 2], 0.0f32);
        for s in 0..FUTURE_STEPS {
            let q = [p[2 * s], p[2 * s + 1]];
            let step = [q[0] - prev[0], q[1] - prev[1]];
            length += step[0].hypot(step[1]);
            // Never backwards along x, never down in y: the heading stays in [0, pi/2].
            assert!(step[0] >= -1e-6 && step[1] >= -1e-6, "step {s}: {step:?}");
            prev = q;
        }
        assert!(
            (length - SPEED_UNIT * FUTURE_STEPS as f32).abs() < 1e-3,
            "{length}"
        );
        // First step along the agent's heading, last one nearly perpendicular to it.
        assert!(p[1].abs() < 0.15 * p[0]);
        let last = [p[118] - p[116], p[119] - p[117]];
        assert!(last[0].abs() < 0.05 * last[1]);
        let still = &p[120..];
        assert!(still.iter().all(|v| v.abs() < 1e-6), "standing still");
    }

    #[test]
    fn equal_coefficients_trace_the_straight_line_the_control_points_give() {
        // All control points at (10, -4) except the dropped first (the origin):
        // the path is (10, -4) * (1 - (1 - t)^n), monotone from the origin.
        let degree = 6;
        let device = Device::flex();
        let mut c = vec![10.0f32; degree];
        c.extend(vec![-4.0f32; degree]);
        let c = Tensor::<2>::from_data(TensorData::new(c, [1, 2 * degree]), &device);
        let path = paths_from_coefficients(c, degree)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let mut previous = 0.0f32;
        for s in 0..FUTURE_STEPS {
            let t = (s + 1) as f32 / FUTURE_STEPS as f32;
            let f = 1.0 - (1.0 - t).powi(degree as i32);
            assert!((path[2 * s] - 10.0 * f).abs() < 1e-4);
            assert!((path[2 * s + 1] + 4.0 * f).abs() < 1e-4);
            assert!(path[2 * s] >= previous);
            previous = path[2 * s];
        }
    }

    #[test]
    fn zero_kinematic_residuals_give_the_base_path_back() {
        let degree = 4;
        let device = Device::flex();
        // A base that curves left at 0.8 m per step, and one that stands still.
        let mut base = Vec::new();
        let (mut x, mut y, mut heading) = (0.0f32, 0.0f32, 0.0f32);
        for _ in 0..FUTURE_STEPS {
            heading += 0.02;
            x += 0.8 * SPEED_UNIT * heading.cos();
            y += 0.8 * SPEED_UNIT * heading.sin();
            base.extend([x, y]);
        }
        base.extend(vec![0.0f32; 2 * FUTURE_STEPS]);
        let base =
            Tensor::<3>::from_data(TensorData::new(base.clone(), [2, FUTURE_STEPS, 2]), &device);
        let zeros = Tensor::<2>::zeros([2, kinematic_coefficients(degree)], &device);
        let p = kinematic_residual_paths(zeros, degree, base.clone())
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let b = base.into_data().try_to_vec::<f32>().unwrap();
        for i in 0..2 * FUTURE_STEPS {
            assert!(
                (p[i] - b[i]).abs() < 1e-2 * SPEED_UNIT,
                "{i}: {} {}",
                p[i],
                b[i]
            );
        }
        // Standing still stays (almost) still and never moves backwards.
        let still = &p[2 * FUTURE_STEPS..];
        assert!(
            still.iter().all(|v| v.abs() < 0.1 * SPEED_UNIT),
            "{still:?}"
        );
        assert!(still.chunks(2).all(|q| q[0] >= 0.0));
        // A turn of the heading turns the path: all heading coefficients at pi/4.
        let mut c = vec![0.0f32; degree + 1];
        c.extend(vec![std::f32::consts::FRAC_PI_4; degree]);
        let c = Tensor::<2>::from_data(
            TensorData::new(c, [1, kinematic_coefficients(degree)]),
            &device,
        );
        let straight = Tensor::<3>::from_data(
            TensorData::new(
                (1..=FUTURE_STEPS)
                    .flat_map(|s| [s as f32 * SPEED_UNIT, 0.0])
                    .collect::<Vec<f32>>(),
                [1, FUTURE_STEPS, 2],
            ),
            &device,
        );
        let turned = kinematic_residual_paths(c, degree, straight)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let end = [turned[2 * FUTURE_STEPS - 2], turned[2 * FUTURE_STEPS - 1]];
        assert!(end[1] > 0.3 * end[0] && end[0] > 0.0, "{end:?}");
    }
}
