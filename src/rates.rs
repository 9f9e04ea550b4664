//! Angular and tip rates over a track (paper §4.3), two ways:
//!
//! - **finite differences** of the solved angles over time: `ω = dθ/dt`,
//!   then `α = dω/dt`, with the second-order three-point formula for
//!   non-uniform steps (one-sided at the ends, two-point for a two-frame
//!   track, zero for a single frame);
//! - **the Jacobian method**: `ω = J⁺ v_tip` and
//!   `α = J⁺ (a_tip − J̇ ω)`, the minimum-norm joint rates that produce the
//!   tip's velocity and acceleration (J⁺ the Moore-Penrose pseudo-inverse).

use crate::kinematics::{Chain, Point};
use crate::solver::jacobian::pseudo_inverse_apply;

/// Tip velocity and acceleration at each frame, when known better than by
/// finite differences (the parametric model's analytic derivatives).
#[derive(Debug, Clone, PartialEq)]
pub struct TipRates {
    /// mm/s per frame.
    pub velocity: Vec<Point>,
    /// mm/s² per frame.
    pub acceleration: Vec<Point>,
}

/// How many frames either side a frame's rates reach: velocity is a
/// three-point derivative and acceleration a three-point derivative of
/// velocity, so frames `a..b` of a window that holds `a - 2 .. b + 2` (or
/// the track's own ends) get exactly the rates the whole track gives them.
/// What lets a long result be read and reported one range at a time.
pub const REACH_FRAMES: usize = 2;

/// `d f / d t` at every sample of a non-uniform grid.
///
/// Interior points use the three-point formula exact for quadratics:
/// `f'_k ≈ −h₂/(h₁(h₁+h₂)) f_{k−1} + (h₂−h₁)/(h₁h₂) f_k + h₁/(h₂(h₁+h₂)) f_{k+1}`.
pub fn derivative(t: &[f64], f: &[f64]) -> Vec<f64> {
    debug_assert_eq!(t.len(), f.len());
    let n = t.len();
    match n {
        0 => Vec::new(),
        1 => vec![0.0],
        2 => {
            let d = (f[1] - f[0]) / (t[1] - t[0]);
            vec![d, d]
        }
        _ => (0..n)
            .map(|k| {
                // The stencil: centred inside, shifted inwards at the ends.
                let c = k.clamp(1, n - 2);
                let (t0, t1, t2) = (t[c - 1], t[c], t[c + 1]);
                let (f0, f1, f2) = (f[c - 1], f[c], f[c + 1]);
                let x = t[k];
                // Derivative of the Lagrange quadratic through the stencil.
                f0 * (2.0 * x - t1 - t2) / ((t0 - t1) * (t0 - t2))
                    + f1 * (2.0 * x - t0 - t2) / ((t1 - t0) * (t1 - t2))
                    + f2 * (2.0 * x - t0 - t1) / ((t2 - t0) * (t2 - t1))
            })
            .collect(),
    }
}

/// Applies [`derivative`] to each column of a frames × links table.
pub fn derivative_columns(t: &[f64], rows: &[Vec<f64>]) -> Vec<Vec<f64>> {
    let frames = rows.len();
    let width = rows.first().map_or(0, Vec::len);
    let mut out = vec![vec![0.0; width]; frames];
    let mut column = vec![0.0; frames];
    for j in 0..width {
        for k in 0..frames {
            column[k] = rows[k][j];
        }
        for (k, d) in derivative(t, &column).into_iter().enumerate() {
            out[k][j] = d;
        }
    }
    out
}

/// Derivative of a track of points.
pub fn derivative_points(t: &[f64], points: &[Point]) -> Vec<Point> {
    let xs: Vec<f64> = points.iter().map(|p| p.x).collect();
    let ys: Vec<f64> = points.iter().map(|p| p.y).collect();
    derivative(t, &xs)
        .into_iter()
        .zip(derivative(t, &ys))
        .map(|(x, y)| Point::new(x, y))
        .collect()
}

/// Angular velocity and acceleration of every link at every frame.
#[derive(Debug, Clone, PartialEq)]
pub struct AngularRates {
    /// ω, rad/s, frames × links.
    pub velocity: Vec<Vec<f64>>,
    /// α, rad/s², frames × links.
    pub acceleration: Vec<Vec<f64>>,
}

/// Rates by finite differences of the solved angles.
pub fn finite_difference_rates(t: &[f64], angles: &[Vec<f64>]) -> AngularRates {
    let velocity = derivative_columns(t, angles);
    let acceleration = derivative_columns(t, &velocity);
    AngularRates {
        velocity,
        acceleration,
    }
}

/// Rates by the Jacobian method, from the tip's velocity and acceleration
/// (mm/s, mm/s²) at each frame's solved shape.
pub fn jacobian_rates(
    chain: &Chain,
    angles: &[Vec<f64>],
    tip_velocity: &[Point],
    tip_acceleration: &[Point],
) -> AngularRates {
    let mut velocity = Vec::with_capacity(angles.len());
    let mut acceleration = Vec::with_capacity(angles.len());
    for ((theta, v), a) in angles.iter().zip(tip_velocity).zip(tip_acceleration) {
        let jac = chain.jacobian(theta);
        let omega = pseudo_inverse_apply(&jac, *v, 0.0);
        // J̇ ω = −Σ l_i (cos θ_i, sin θ_i) ω_i².
        let mut jdot_omega = Point::zeros();
        for ((l, t), w) in chain.lengths_mm().iter().zip(theta).zip(&omega) {
            jdot_omega -= *l * w * w * Point::new(t.cos(), t.sin());
        }
        acceleration.push(pseudo_inverse_apply(&jac, *a - jdot_omega, 0.0));
        velocity.push(omega);
    }
    AngularRates {
        velocity,
        acceleration,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn derivative_is_exact_for_quadratics_on_uneven_steps() {
        let t = [0.0, 0.3, 1.0, 1.1, 2.5];
        let f: Vec<f64> = t.iter().map(|x| 3.0 * x * x - 2.0 * x + 1.0).collect();
        for (x, d) in t.iter().zip(derivative(&t, &f)) {
            assert!((d - (6.0 * x - 2.0)).abs() < 1e-12, "at {x}: {d}");
        }
    }

    #[test]
    fn short_tracks_have_defined_rates() {
        assert_eq!(derivative(&[1.0], &[5.0]), vec![0.0]);
        assert_eq!(derivative(&[0.0, 2.0], &[1.0, 5.0]), vec![2.0, 2.0]);
    }
}
