//! Per-frame AngleOPT's general path, the reference the fast paths are
//! tested against: SQP with a trust region and an exact penalty on the
//! tip condition, each subproblem a conic program (a second-order cone
//! for the tip, linear rows for the rest) that Clarabel solves
//! (`solver::qp`). It takes every frame with `fast_path: false` and those
//! the quick SQP gives up on.

use nalgebra::{DMatrix, DVector};

use super::{AngleOpt, SqpOutcome, SqpState};
use crate::kinematics::{Chain, Point};
use crate::solver::constraints::FrameConstraints;
use crate::solver::qp::{self, Cone, Outcome};

/// Exact-penalty weight ρ of the tip condition (per mm). Far above any
/// multiplier the smoothness term produces (a rigidly rotated straight
/// chain, the smoothness term's worst case, stays below 1e7 per mm), so
/// reachable tips are met exactly and unreachable ones get the admissible
/// shape whose tip is closest.
const TIP_PENALTY: f64 = 1e9;
/// SQP steps (rad) below this end the iteration.
const STEP_TOLERANCE: f64 = 1e-11;

impl AngleOpt {
    /// The general path: SQP with a trust region and an exact SOC penalty.
    pub(super) fn sqp(&self, target: Point, start: Vec<f64>, set: &FrameConstraints) -> SqpOutcome {
        let n = self.chain.links();
        let (mu, reference) = self.temporal_reference();
        let mut hessian = self.smoothness.gtg.clone();
        if reference.is_some() {
            for i in 0..n {
                hessian[(i, i)] += mu;
            }
        }
        let problem = Subproblem {
            chain: &self.chain,
            target,
            tau: self.options.tip_tolerance_mm,
            tip_weight: self.options.tip_weight,
            rows: set.as_rows(),
        };
        let energy = |theta: &DVector<f64>| -> (f64, DVector<f64>) {
            let s = self.smoothness.residual(theta);
            let mut e = 0.5 * s.norm_squared();
            let mut grad = self.smoothness.g.transpose() * s;
            if let Some(r) = &reference {
                let d = theta - r;
                e += 0.5 * mu * d.norm_squared();
                grad += d * mu;
            }
            (e, grad)
        };

        let mut theta = DVector::from_vec(start);
        // The first step may move far: it projects the start onto the
        // constraints. Later steps are held to the trust region.
        let mut projected = set.violation(theta.as_slice()) <= 1e-9;
        let mut radius = if projected {
            0.5
        } else {
            2.0 * std::f64::consts::PI
        };
        let mut multipliers = Point::zeros();
        let mut iterations = 0;
        loop {
            if iterations >= self.options.max_iterations {
                return self.outcome(theta, target, SqpState::IterationLimit, iterations);
            }
            iterations += 1;
            let lin = problem.linearise(&theta);
            let (e, grad) = energy(&theta);
            let phi = problem.merit(e, lin.residual.norm());
            // Λ: the tip condition's curvature, weighted by its multipliers.
            let mut model_hessian = hessian.clone();
            for (i, (l, t)) in self.chain.lengths_mm().iter().zip(theta.iter()).enumerate() {
                let curvature = -l * (multipliers.x * t.cos() + multipliers.y * t.sin());
                model_hessian[(i, i)] += curvature.max(0.0);
            }
            let (delta, duals) = match problem.step(&lin, &theta, &model_hessian, &grad, radius) {
                Step::Solved(delta, duals) => (delta, duals),
                Step::Infeasible if !projected => {
                    return self.outcome(theta, target, SqpState::Infeasible, iterations);
                }
                Step::Infeasible | Step::Failed => {
                    radius *= 0.25;
                    if radius < 1e-12 {
                        return self.outcome(theta, target, SqpState::Converged, iterations);
                    }
                    continue;
                }
            };
            let step = delta.amax();
            let model = e
                + grad.dot(&delta)
                + 0.5 * (delta.transpose() * &model_hessian * &delta)[(0, 0)]
                + problem.penalty_of(&(lin.residual - &lin.jacobian * &delta));
            let predicted = phi - model;
            let mut trial = &theta + &delta;
            if !projected {
                // The projecting first step: take it whatever the merit says.
                theta = trial;
                projected = true;
                radius = 0.5;
                continue;
            }
            multipliers = duals;
            // Converged: nothing left to gain, or steps below the answer's
            // precision (the tip residual's floating-point floor, ~1e-15 mm,
            // times ρ can keep `predicted` from reaching zero).
            if predicted <= 1e-14 * (1.0 + phi.abs()) || step <= STEP_TOLERANCE {
                return self.outcome(theta, target, SqpState::Converged, iterations);
            }
            let merit_at = |t: &DVector<f64>| {
                let tip = self.chain.tip(t.as_slice());
                problem.merit(energy(t).0, (target - tip).norm())
            };
            let mut ratio = (phi - merit_at(&trial)) / predicted;
            if ratio < 0.1 {
                // Second-order correction: back onto the tip condition.
                if let Some(corrected) = problem.correction(&trial) {
                    let r2 = (phi - merit_at(&corrected)) / predicted;
                    if r2 > ratio {
                        ratio = r2;
                        trial = corrected;
                    }
                }
            }
            if ratio > 0.1 {
                theta = trial;
            }
            if ratio < 0.25 {
                radius = 0.25 * step;
                if radius <= STEP_TOLERANCE {
                    return self.outcome(theta, target, SqpState::Converged, iterations);
                }
            } else if ratio > 0.75 && step >= 0.99 * radius {
                radius = (radius * 2.0).min(1.0);
            }
        }
    }
}

/// The tip condition linearised at an iterate.
struct Linearised {
    residual: Point,
    jacobian: DMatrix<f64>,
}

enum Step {
    Solved(DVector<f64>, Point),
    Infeasible,
    Failed,
}

/// The conic subproblems of one frame's SQP.
struct Subproblem<'a> {
    chain: &'a Chain,
    target: Point,
    tau: f64,
    tip_weight: f64,
    rows: (Vec<Vec<f64>>, Vec<f64>),
}

impl Subproblem<'_> {
    fn linearise(&self, theta: &DVector<f64>) -> Linearised {
        let mut jacobian = DMatrix::zeros(2, self.chain.links());
        let tip = self
            .chain
            .tip_and_jacobian_into(theta.as_slice(), &mut jacobian);
        Linearised {
            residual: self.target - tip,
            jacobian,
        }
    }

    /// `ρ max(0, ‖r‖ − τ) + ½ ε ‖r‖²`.
    fn penalty_of(&self, r: &Point) -> f64 {
        let norm = r.norm();
        TIP_PENALTY * (norm - self.tau).max(0.0) + 0.5 * self.tip_weight * norm * norm
    }

    fn merit(&self, energy: f64, tip_error: f64) -> f64 {
        energy + self.penalty_of(&Point::new(tip_error, 0.0))
    }

    /// Solves `min ½ δᵀ(H + ε JᵀJ)δ + (g − ε Jᵀr)ᵀδ + ρ t` under the SOC tip
    /// row, the linear constraints at `theta + δ` and `|δ_i| ≤ radius`.
    fn step(
        &self,
        lin: &Linearised,
        theta: &DVector<f64>,
        hessian: &DMatrix<f64>,
        grad: &DVector<f64>,
        radius: f64,
    ) -> Step {
        let n = theta.len();
        let jac = &lin.jacobian;
        let r = lin.residual;
        let jtj = jac.transpose() * jac;
        let jtr = jac.transpose() * r;
        let mut p = DMatrix::zeros(n + 1, n + 1);
        for i in 0..n {
            for j in 0..n {
                p[(i, j)] = hessian[(i, j)] + self.tip_weight * jtj[(i, j)];
            }
            p[(i, i)] += 1e-9;
        }
        let mut q: Vec<f64> = (0..n).map(|i| grad[i] - self.tip_weight * jtr[i]).collect();
        q.push(TIP_PENALTY);
        let (rows, rhs, cones, soc_at) = self.constraint_rows(lin, theta, radius);
        match qp::solve(&p, &q, &rows, &rhs, &cones) {
            Outcome::Solved { x, z } => Step::Solved(
                DVector::from_column_slice(&x[..n]),
                Point::new(z[soc_at + 1], z[soc_at + 2]),
            ),
            Outcome::Infeasible => Step::Infeasible,
            Outcome::Failed => Step::Failed,
        }
    }

    /// A minimum-norm step from `trial` back onto the tip condition under
    /// the same constraints; `None` when the subproblem fails.
    fn correction(&self, trial: &DVector<f64>) -> Option<DVector<f64>> {
        let n = trial.len();
        let lin = self.linearise(trial);
        let mut p = DMatrix::identity(n + 1, n + 1);
        p[(n, n)] = 0.0;
        let mut q = vec![0.0; n];
        q.push(TIP_PENALTY);
        let (rows, rhs, cones, _) = self.constraint_rows(&lin, trial, 0.1);
        match qp::solve(&p, &q, &rows, &rhs, &cones) {
            Outcome::Solved { x, .. } => Some(trial + DVector::from_column_slice(&x[..n])),
            _ => None,
        }
    }

    /// Rows over `x = [δ, t]`: linear constraints at `theta + δ`, the trust
    /// region, `t ≥ 0`, then the SOC block `‖r − J δ‖ ≤ τ + t` (whose first
    /// row index is returned with the rows).
    fn constraint_rows(
        &self,
        lin: &Linearised,
        theta: &DVector<f64>,
        radius: f64,
    ) -> (Vec<Vec<f64>>, Vec<f64>, [Cone; 2], usize) {
        let n = theta.len();
        let (c_rows, c_rhs) = &self.rows;
        let mut rows: Vec<Vec<f64>> = Vec::with_capacity(c_rows.len() + 2 * n + 4);
        let mut rhs: Vec<f64> = Vec::with_capacity(rows.capacity());
        for (row, d) in c_rows.iter().zip(c_rhs) {
            let lhs: f64 = row.iter().zip(theta.iter()).map(|(a, b)| a * b).sum();
            let mut x = row.clone();
            x.push(0.0);
            rows.push(x);
            rhs.push(d - lhs);
        }
        for i in 0..n {
            for sign in [1.0, -1.0] {
                let mut x = vec![0.0; n + 1];
                x[i] = sign;
                rows.push(x);
                rhs.push(radius);
            }
        }
        let mut t_row = vec![0.0; n + 1];
        t_row[n] = -1.0;
        rows.push(t_row.clone());
        rhs.push(0.0);
        let soc_at = rows.len();
        rows.push(t_row);
        rhs.push(self.tau);
        for (axis, value) in [lin.residual.x, lin.residual.y].into_iter().enumerate() {
            let mut x: Vec<f64> = lin.jacobian.row(axis).iter().copied().collect();
            x.push(0.0);
            rows.push(x);
            rhs.push(value);
        }
        (
            rows,
            rhs,
            [Cone::Inequalities(soc_at), Cone::SecondOrder(3)],
            soc_at,
        )
    }
}
