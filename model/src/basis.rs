//! Smooth trajectory bases: a path of 60 future points as a weighted sum of a few
//! Bernstein polynomials, so that every decoded path (a motion primitive, a mode's
//! residual) is smooth by construction.
//!
//! Regressing the 60 points independently lets each step wobble on its own; at a small
//! training budget that gives paths whose step directions reverse tens of times, which
//! a lane matcher reads as driving against the lane. A basis of degree n has n
//! coefficients per coordinate (the constant term is dropped, so every path starts at
//! the agent's position "now" and moves away smoothly).

use burn::prelude::*;

use lamp_shared::limits::FUTURE_STEPS;

/// The values `B_{j,n}(t_s)` for j = 1..=n at the future steps t_s = s / 60, s = 1..=60:
/// `[n, 60]` row-major. Each row is one basis function over the future.
pub fn bernstein_values(degree: usize) -> Vec<f32> {
    let n = degree as i32;
    let mut out = Vec::with_capacity(degree * FUTURE_STEPS);
    for j in 1..=degree as i32 {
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
}
