//! The Jacobian baselines.
//!
//! - [`OpenLoop`] is the paper's method (eqs. 19-21), reproduced faithfully:
//!   `θ_k = θ_{k−1} + J⁺(θ_{k−1}) (X_k − X_{k−1})` with
//!   `J⁺ = Jᵀ (J Jᵀ)⁻¹`. It integrates measured tip *increments*, never looks
//!   at where the tip actually is, and so drifts — the paper's Table 2.
//!   It starts from the neutral chain with `X_{−1}` the neutral tip `(0, L)`.
//!   At a singular configuration (the straight chain, where every column of
//!   J is parallel) `J Jᵀ` has no inverse; there we use the Moore-Penrose
//!   pseudo-inverse, which equals `Jᵀ (J Jᵀ)⁻¹` wherever the latter exists
//!   and drops the unreachable direction where it does not.
//! - [`DampedLeastSquares`] is the fair modern baseline: closed loop,
//!   `θ ← θ + Jᵀ (J Jᵀ + λ² I)⁻¹ (X_k − tip(θ))`, iterated per frame until
//!   the tip is reached or the iteration limit. A straight chain is
//!   singular (every column of J parallel: any step only rotates it
//!   rigidly), so whenever the previous shape is straight the frame starts
//!   from the constant-curvature arc whose chord points at the target.

use nalgebra::{DMatrix, Matrix2, SymmetricEigen};

use super::family::CurvatureFamily;
use super::{FrameSolution, FrameStatus, REACHED_MM};
use crate::kinematics::{Chain, Point};

/// `Jᵀ (J Jᵀ + damping² I)⁺ · v`: the minimum-norm joint motion for a tip
/// motion `v`; `damping = 0` gives the Moore-Penrose pseudo-inverse.
pub fn pseudo_inverse_apply(jac: &DMatrix<f64>, v: Point, damping_mm: f64) -> Vec<f64> {
    let jjt: Matrix2<f64> = {
        let m = jac * jac.transpose();
        Matrix2::new(m[(0, 0)], m[(0, 1)], m[(1, 0)], m[(1, 1)])
    } + Matrix2::identity() * (damping_mm * damping_mm);
    let eig = SymmetricEigen::new(jjt);
    let largest = eig.eigenvalues.amax();
    let cutoff = largest * 1e-12;
    let mut w = Point::zeros();
    for k in 0..2 {
        let lambda = eig.eigenvalues[k];
        if lambda > cutoff && lambda > 0.0 {
            let u = eig.eigenvectors.column(k);
            w += u * (u.dot(&v) / lambda);
        }
    }
    (0..jac.ncols())
        .map(|i| jac[(0, i)] * w.x + jac[(1, i)] * w.y)
        .collect()
}

/// The paper's open-loop Jacobian method.
#[derive(Debug, Clone)]
pub struct OpenLoop {
    chain: Chain,
    theta: Vec<f64>,
    last_target: Point,
    jac: DMatrix<f64>,
}

impl OpenLoop {
    /// Starts from the neutral chain.
    pub fn new(chain: &Chain) -> Self {
        Self {
            chain: chain.clone(),
            theta: chain.neutral(),
            last_target: Point::new(0.0, chain.length_mm()),
            jac: DMatrix::zeros(2, chain.links()),
        }
    }

    /// One open-loop step towards `target`.
    pub fn solve_frame(&mut self, target: Point) -> FrameSolution {
        self.chain.tip_and_jacobian_into(&self.theta, &mut self.jac);
        let step = pseudo_inverse_apply(&self.jac, target - self.last_target, 0.0);
        for (t, d) in self.theta.iter_mut().zip(step) {
            *t += d;
        }
        self.last_target = target;
        let mut solution =
            FrameSolution::new(&self.chain, self.theta.clone(), target, 1, FrameStatus::Ok);
        // One step is the whole method; it "converges" by construction, but
        // a drifted tip is not a reached tip.
        if solution.residual_mm > REACHED_MM {
            solution.status = FrameStatus::NotConverged;
        }
        solution
    }
}

/// Closed-loop damped least squares.
#[derive(Debug, Clone)]
pub struct DampedLeastSquares {
    chain: Chain,
    theta: Vec<f64>,
    damping_mm: f64,
    max_iterations: u32,
    jac: DMatrix<f64>,
    family: CurvatureFamily,
}

impl DampedLeastSquares {
    /// Starts from the neutral chain.
    pub fn new(chain: &Chain, damping_mm: f64, max_iterations: u32) -> Self {
        Self {
            chain: chain.clone(),
            theta: chain.neutral(),
            damping_mm,
            max_iterations,
            jac: DMatrix::zeros(2, chain.links()),
            family: CurvatureFamily::new(chain),
        }
    }

    /// Iterates from the previous frame's shape towards `target`.
    pub fn solve_frame(&mut self, target: Point) -> FrameSolution {
        let (lo, hi) = self
            .theta
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), t| {
                (lo.min(*t), hi.max(*t))
            });
        if hi - lo < 1e-9 {
            let arc = CurvatureFamily::arc_start(&self.chain, target);
            self.family.angles_into(arc, &mut self.theta);
        }
        let mut iterations = 0;
        let mut status = FrameStatus::NotConverged;
        while iterations < self.max_iterations {
            let tip = self.chain.tip_and_jacobian_into(&self.theta, &mut self.jac);
            let r = target - tip;
            if r.norm() <= 0.1 * REACHED_MM {
                status = FrameStatus::Ok;
                break;
            }
            iterations += 1;
            let step = pseudo_inverse_apply(&self.jac, r, self.damping_mm);
            for (t, d) in self.theta.iter_mut().zip(step) {
                *t += d;
            }
        }
        let mut solution =
            FrameSolution::new(&self.chain, self.theta.clone(), target, iterations, status);
        if solution.residual_mm <= REACHED_MM {
            solution.status = FrameStatus::Ok;
        }
        solution
    }
}
