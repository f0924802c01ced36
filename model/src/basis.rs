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

use crate::fast_math::{exp_fast, ln_1p_fast, ln_fast};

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

/// Lateral offset (scaled units) that an offset output of 1 stands for in
/// [`frenet_refine`]: 1 m.
pub const LATERAL_UNIT: f32 = crate::features::POSITION_SCALE;

/// Refines the travel along a reference line `travel [rows, 60]` and the offset from it
/// `lateral [rows, 60]` (scaled; an intention's, or the previous decoder layer's) with the
/// coefficients of [`kinematic_paths`]: step s travels softplus(logit_s + softplus⁻¹(base
/// step_s)) [`SPEED_UNIT`]s (never backwards), and the offset moves by the second profile
/// in [`LATERAL_UNIT`]s (0 at "now"). All coefficients zero give the base back.
pub fn frenet_refine(
    coefficients: Tensor<2>,
    degree: usize,
    travel: Tensor<2>,
    lateral: Tensor<2>,
) -> (Tensor<2>, Tensor<2>) {
    let [rows, width] = coefficients.dims();
    debug_assert_eq!(width, kinematic_coefficients(degree));
    let device = coefficients.device();
    let travel = travel.detach();
    let previous = Tensor::cat(
        vec![
            Tensor::<2>::zeros([rows, 1], &device),
            travel.clone().narrow(1, 0, FUTURE_STEPS - 1),
        ],
        1,
    );
    let base_logit = (travel - previous)
        .clamp_min(0.0)
        .div_scalar(SPEED_UNIT)
        .clamp_min(1e-3)
        .exp()
        .sub_scalar(1.0)
        .log();
    let (speed_logit, offset) = speed_and_heading_profiles(coefficients, degree);
    let step =
        burn::tensor::activation::softplus(speed_logit + base_logit, 1.0).mul_scalar(SPEED_UNIT);
    (
        step.cumsum(1),
        lateral.detach() + offset.mul_scalar(LATERAL_UNIT),
    )
}

/// The points `[rows, 60, 2]` `travel [rows, 60]` along reference lines `reference [rows,
/// M, 2]` (a point every `spacing`, all scaled; linear between them, straight on along
/// the last segment past the end), moved `lateral [rows, 60]` along the line's left
/// normal.
pub fn frenet_points(
    reference: Tensor<3>,
    spacing: f32,
    travel: Tensor<2>,
    lateral: Tensor<2>,
) -> Tensor<3> {
    let [rows, m, _] = reference.dims();
    let at = travel.div_scalar(spacing);
    let index = at.clone().detach().floor().clamp(0.0, (m - 2) as f32).int();
    let fraction = (at - index.clone().float()).reshape([rows, FUTURE_STEPS, 1]);
    // Point i of row r is row r * M + i of the flattened lines: a select over whole
    // rows, far cheaper than an element-wise gather.
    let device = reference.device();
    let offsets = Tensor::<1, Int>::arange(0..rows as i64, &device)
        .mul_scalar(m as i64)
        .reshape([rows, 1]);
    let flat = (index + offsets).reshape([rows * FUTURE_STEPS]);
    let points = reference.reshape([rows * m, 2]);
    let start = points
        .clone()
        .select(0, flat.clone())
        .reshape([rows, FUTURE_STEPS, 2]);
    let segment = points
        .select(0, flat.add_scalar(1))
        .reshape([rows, FUTURE_STEPS, 2])
        - start.clone();
    let sx = segment.clone().narrow(2, 0, 1);
    let sy = segment.clone().narrow(2, 1, 1);
    let length = (sx.clone().powi_scalar(2) + sy.clone().powi_scalar(2))
        .sqrt()
        .clamp_min(1e-6);
    let normal = Tensor::cat(vec![sy.neg(), sx], 2) / length;
    start + segment * fraction + normal * lateral.reshape([rows, FUTURE_STEPS, 1])
}

/// The Frenet state of every mode of a forward pass, on the CPU: what serving refines
/// layer by layer ([`FrenetRows::refine`]) instead of [`frenet_refine`] and
/// [`frenet_points`], whose thirty-odd small tensor ops per layer cost far more than the
/// arithmetic. The same formulas, row by row; the values agree to float rounding (tested).
#[derive(Debug, Clone)]
pub struct FrenetRows {
    /// `[rows, M, 2]`: each row's reference line (scaled).
    pub reference: Vec<f32>,
    /// Points per reference line M.
    pub points: usize,
    /// Spacing of the points along the line (scaled).
    pub spacing: f32,
    /// `[rows, 60]`: travel along the line (scaled).
    pub travel: Vec<f32>,
    /// `[rows, 60]`: offset from the line (scaled).
    pub lateral: Vec<f32>,
}

impl FrenetRows {
    /// The state of `reference [rows, M, 2]`, `travel` and `lateral` `[rows, 60]`, read
    /// back; `None` where a tensor does not read back as f32.
    pub fn read(
        reference: Tensor<3>,
        spacing: f32,
        travel: Tensor<2>,
        lateral: Tensor<2>,
    ) -> Option<FrenetRows> {
        let points = reference.dims()[1];
        Some(FrenetRows {
            reference: reference.into_data().try_into_vec::<f32>().ok()?,
            points,
            spacing,
            travel: travel.into_data().try_into_vec::<f32>().ok()?,
            lateral: lateral.into_data().try_into_vec::<f32>().ok()?,
        })
    }

    /// Refines every row with the kinematic coefficients `coefficients [rows, 2 * degree
    /// + 1]` as [`frenet_refine`] does, and returns the points `[rows, 60, 2]` as
    /// [`frenet_points`] places them; `None` where the profiles do not read back.
    pub fn refine(&mut self, coefficients: Tensor<2>, degree: usize) -> Option<Tensor<3>> {
        use rayon::prelude::*;
        let device = coefficients.device();
        let rows = coefficients.dims()[0];
        let (speed_logit, offset) = speed_and_heading_profiles(coefficients, degree);
        let speed_logit = speed_logit.into_data().try_into_vec::<f32>().ok()?;
        let offset = offset.into_data().try_into_vec::<f32>().ok()?;
        let (m, spacing) = (self.points, self.spacing);
        let mut mu = vec![0.0f32; rows * FUTURE_STEPS * 2];
        mu.par_chunks_mut(FUTURE_STEPS * 2)
            .zip(self.travel.par_chunks_mut(FUTURE_STEPS))
            .zip(self.lateral.par_chunks_mut(FUTURE_STEPS))
            .zip(speed_logit.par_chunks(FUTURE_STEPS))
            .zip(offset.par_chunks(FUTURE_STEPS))
            .zip(self.reference.par_chunks(m * 2))
            .with_min_len(32)
            .for_each(|(((((mu, travel), lateral), logit), offset), line)| {
                // In passes over the 60 steps, so that only the running sum is a chain
                // from one step to the next (one loop doing all of it was bound by the
                // latency of its divisions and libm calls).
                let mut step = [0.0f32; FUTURE_STEPS];
                let mut previous = 0.0f32;
                for (b, &t) in step.iter_mut().zip(travel.iter()) {
                    // The base step b, kept off 0.
                    *b = ((t - previous).max(0.0) * INV_SPEED_UNIT).max(1e-3);
                    previous = t;
                }
                // The two exponentials of every step in one vectorised pass.
                let mut grow = [0.0f32; FUTURE_STEPS];
                for ((g, b), &logit) in grow.iter_mut().zip(step.iter_mut()).zip(logit.iter()) {
                    *b = exp_fast(*b);
                    *g = exp_fast(logit);
                }
                for ((b, &logit), &grow) in step.iter_mut().zip(logit.iter()).zip(grow.iter()) {
                    // softplus(logit + softplus⁻¹(b)) = ln(1 + e^logit (e^b - 1)): three
                    // transcendentals, not four; past burn's softplus threshold the
                    // argument itself. `b` holds e^b here, `grow` e^logit.
                    // Both computed and one kept (a select, not a branch: the loop
                    // vectorises).
                    let base_minus_one = *b - 1.0;
                    let product = grow * base_minus_one;
                    let linear = logit + ln_fast(base_minus_one);
                    let soft = ln_1p_fast(product);
                    *b = if product > SOFTPLUS_LINEAR_ABOVE {
                        linear
                    } else {
                        soft
                    };
                }
                let mut travelled = 0.0f32;
                for (t, b) in travel.iter_mut().zip(step.iter()) {
                    travelled += b * SPEED_UNIT;
                    *t = travelled;
                }
                for (d, o) in lateral.iter_mut().zip(offset.iter()) {
                    *d += o * LATERAL_UNIT;
                }
                // The reference segment of each step gathered first, so that the
                // arithmetic on them (a square root and a division a step) vectorises.
                let inv_spacing = 1.0 / spacing;
                let mut fraction = [0.0f32; FUTURE_STEPS];
                let (mut ax, mut ay) = ([0.0f32; FUTURE_STEPS], [0.0f32; FUTURE_STEPS]);
                let (mut sx, mut sy) = ([0.0f32; FUTURE_STEPS], [0.0f32; FUTURE_STEPS]);
                for s in 0..FUTURE_STEPS {
                    // Travel never falls below 0, so truncation is the floor.
                    let at = travel[s] * inv_spacing;
                    let i = (at as usize).min(m - 2);
                    fraction[s] = at - i as f32;
                    (ax[s], ay[s]) = (line[2 * i], line[2 * i + 1]);
                    (sx[s], sy[s]) = (line[2 * i + 2] - ax[s], line[2 * i + 3] - ay[s]);
                }
                let mut across = [0.0f32; FUTURE_STEPS];
                for s in 0..FUTURE_STEPS {
                    across[s] = lateral[s] / (sx[s] * sx[s] + sy[s] * sy[s]).sqrt().max(1e-6);
                }
                for (s, point) in mu.chunks_exact_mut(2).enumerate() {
                    point[0] = ax[s] + sx[s] * fraction[s] - sy[s] * across[s];
                    point[1] = ay[s] + sy[s] * fraction[s] + sx[s] * across[s];
                }
            });
        Some(Tensor::from_data(
            TensorData::new(mu, [rows, FUTURE_STEPS, 2]),
            &device,
        ))
    }
}

/// 1 / [`SPEED_UNIT`].
const INV_SPEED_UNIT: f32 = 1.0 / SPEED_UNIT;

/// e^20: past it softplus(x) is x (burn's threshold of 20 on x).
const SOFTPLUS_LINEAR_ABOVE: f32 = 4.851_652e8;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frenet_rows_refine_as_the_tensor_ops_do() {
        use burn::tensor::Distribution;
        let device = Device::flex();
        let (rows, m, degree) = (37, 128, 10);
        let spacing = 2.0 * crate::features::POSITION_SCALE;
        // Curving reference lines, travel that stands, crawls and speeds, offsets.
        let mut reference = Vec::with_capacity(rows * m * 2);
        for r in 0..rows {
            let bend = (r as f32 - 18.0) * 0.004;
            let (mut x, mut y, mut h) = (0.0f32, 0.0f32, 0.0f32);
            for _ in 0..m {
                reference.extend_from_slice(&[x, y]);
                x += spacing * h.cos();
                y += spacing * h.sin();
                h += bend;
            }
        }
        let travel: Vec<f32> = (0..rows * FUTURE_STEPS)
            .map(|i| {
                let (r, s) = (i / FUTURE_STEPS, i % FUTURE_STEPS + 1);
                (r % 5) as f32 * 0.02 * s as f32
            })
            .collect();
        let lateral: Vec<f32> = (0..rows * FUTURE_STEPS)
            .map(|i| ((i % 7) as f32 - 3.0) * 0.01)
            .collect();
        let reference = Tensor::<3>::from_data(TensorData::new(reference, [rows, m, 2]), &device);
        let travel = Tensor::<2>::from_data(TensorData::new(travel, [rows, FUTURE_STEPS]), &device);
        let lateral =
            Tensor::<2>::from_data(TensorData::new(lateral, [rows, FUTURE_STEPS]), &device);
        let coefficients = Tensor::<2>::random(
            [rows, kinematic_coefficients(degree)],
            Distribution::Normal(0.0, 2.0),
            &device,
        );
        let (t, d) = frenet_refine(
            coefficients.clone(),
            degree,
            travel.clone(),
            lateral.clone(),
        );
        let expected = frenet_points(reference.clone(), spacing, t.clone(), d.clone());
        let mut state = FrenetRows::read(reference, spacing, travel, lateral).unwrap();
        let got = state.refine(coefficients, degree).unwrap();
        let worst = |a: Tensor<3>, b: Tensor<3>| (a - b).abs().max().into_scalar::<f32>();
        assert!(worst(got, expected) < 1e-5);
        let travel_now = Tensor::<2>::from_data(
            TensorData::new(state.travel.clone(), [rows, FUTURE_STEPS]),
            &device,
        );
        assert!((travel_now - t).abs().max().into_scalar::<f32>() < 1e-5);
    }

    /// `cargo test -p lamp-model --release --lib frenet_refine_cost -- --ignored
    /// --nocapture`: the CPU refinement of a 128-target scene's modes (14 of each).
    #[test]
    #[ignore = "a measurement, not a check"]
    fn frenet_refine_cost() {
        use burn::tensor::Distribution;
        let device = Device::flex();
        let (rows, m, degree) = (128 * 14, crate::features::REFERENCE_POINTS, 10);
        let spacing = 2.0 * crate::features::POSITION_SCALE;
        let reference: Vec<f32> = (0..rows * m)
            .flat_map(|i| [(i % m) as f32 * spacing, 0.0])
            .collect();
        let travel: Vec<f32> = (0..rows * FUTURE_STEPS)
            .map(|i| (i % FUTURE_STEPS + 1) as f32 * 0.05)
            .collect();
        let lateral = vec![0.01f32; rows * FUTURE_STEPS];
        let coefficients = Tensor::<2>::random(
            [rows, kinematic_coefficients(degree)],
            Distribution::Normal(0.0, 1.0),
            &device,
        );
        let runs = 50;
        let mut state = FrenetRows {
            reference,
            points: m,
            spacing,
            travel,
            lateral,
        };
        let t = std::time::Instant::now();
        for _ in 0..runs {
            let _ = speed_and_heading_profiles(coefficients.clone(), degree);
        }
        let profiles = t.elapsed().as_secs_f64() * 1e3 / runs as f64;
        let t = std::time::Instant::now();
        for _ in 0..runs {
            let out = state.refine(coefficients.clone(), degree).unwrap();
            let _ = out.into_data();
        }
        let all = t.elapsed().as_secs_f64() * 1e3 / runs as f64;
        println!("refine of {rows} rows: {all:.3} ms, of which the profiles {profiles:.3} ms");
    }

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
    fn frenet_modes_turn_where_the_reference_turns_at_any_speed() {
        let device = Device::flex();
        let degree = 4;
        let spacing = 2.0 * crate::features::POSITION_SCALE;
        // An L-shaped reference line: 20 m along x, then along y (scaled).
        let m = 64;
        let mut line = Vec::new();
        for j in 0..m {
            let s = j as f32 * spacing;
            let corner = 10.0 * spacing;
            if s <= corner {
                line.extend_from_slice(&[s, 0.0]);
            } else {
                line.extend_from_slice(&[corner, s - corner]);
            }
        }
        let reference = Tensor::<3>::from_data(TensorData::new(line.clone(), [1, m, 2]), &device);
        // Base: 0.5 m per step (5 m/s), offset 0.
        let base: Vec<f32> = (1..=FUTURE_STEPS)
            .map(|t| t as f32 * 0.5 * crate::features::POSITION_SCALE)
            .collect();
        let travel =
            Tensor::<2>::from_data(TensorData::new(base.clone(), [1, FUTURE_STEPS]), &device);
        let lateral = Tensor::<2>::zeros([1, FUTURE_STEPS], &device);
        // Zero coefficients give the base back.
        let zero = Tensor::<2>::zeros([1, kinematic_coefficients(degree)], &device);
        let (t0, d0) = frenet_refine(zero, degree, travel.clone(), lateral.clone());
        let t0 = t0.into_data().try_to_vec::<f32>().unwrap();
        for (a, b) in t0.iter().zip(&base) {
            assert!(
                (a - b).abs() < 1e-3 * crate::features::POSITION_SCALE + 1e-4,
                "{a} {b}"
            );
        }
        assert!(
            d0.into_data()
                .try_to_vec::<f32>()
                .unwrap()
                .iter()
                .all(|d| d.abs() < 1e-6)
        );
        // Twice the speed (a speed logit far up): every point still lies on the L.
        let mut fast = vec![0.0f32; kinematic_coefficients(degree)];
        fast[..=degree].fill(1.5);
        let fast = Tensor::<2>::from_data(
            TensorData::new(fast, [1, kinematic_coefficients(degree)]),
            &device,
        );
        let (t1, d1) = frenet_refine(fast, degree, travel, lateral);
        let points = frenet_points(reference, spacing, t1.clone(), d1)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let t1 = t1.into_data().try_to_vec::<f32>().unwrap();
        assert!(t1[FUTURE_STEPS - 1] > 1.5 * base[FUTURE_STEPS - 1]);
        let corner = 10.0 * spacing;
        for p in points.chunks(2) {
            let on_first = p[1].abs() < 1e-4 && p[0] <= corner + 1e-4;
            let on_second = (p[0] - corner).abs() < 1e-4 && p[1] >= -1e-4;
            assert!(on_first || on_second, "{p:?} off the reference line");
        }
        // A lateral offset moves the points along the left normal.
        let reference = Tensor::<3>::from_data(TensorData::new(line, [1, m, 2]), &device);
        let s = Tensor::<2>::from_data(
            TensorData::new(vec![spacing * 2.5; FUTURE_STEPS], [1, FUTURE_STEPS]),
            &device,
        );
        let d = Tensor::<2>::from_data(
            TensorData::new(vec![0.1f32; FUTURE_STEPS], [1, FUTURE_STEPS]),
            &device,
        );
        let shifted = frenet_points(reference, spacing, s, d)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert!((shifted[0] - spacing * 2.5).abs() < 1e-5 && (shifted[1] - 0.1).abs() < 1e-5);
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
