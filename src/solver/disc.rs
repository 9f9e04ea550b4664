//! One step of per-frame AngleOPT's noise-aware fast path
//! (`AngleOpt::disc_newton`): the subproblem
//!
//! ```text
//! minimise ½ δᵀ B δ + gᵀ δ + ½ ε ‖y‖²   subject to ‖y‖ ≤ τ,  y = r − J δ,
//!          c_iᵀ (θ + δ) = d_i  for the rows i held (the working set)
//! ```
//!
//! solved in closed form up to the disc's one multiplier. Why a closed
//! form and not a QP: `B` (E's and μ's Hessian with the tip's curvature on
//! its diagonal) is banded, so `B⁻¹` applied to the gradient, the tip
//! Jacobian's two rows and each held row costs one banded solve; the
//! held rows are a projection (a `k × k` system for `k` rows, mostly
//! none); and the disc with its multiplier λ = ε + ν is a 2-D secular
//! equation. The quick SQP's QP, with the disc's 16 polygon rows and
//! every linear row, costs tens of times more.
//!
//! The rows are linear in θ, so a step that holds the rows its trial
//! shape would break lands on them exactly. The working set is that of a
//! primal active-set method: the most broken row is added, a held row
//! whose multiplier has the wrong sign is dropped, and the step is done
//! when neither happens. It carries over from one Newton step to the next.

use nalgebra::{DMatrix, DVector, Matrix2};

use super::banded::Factor;
use super::constraints::{FrameConstraints, Row};
use super::{axpy, dot};
use crate::kinematics::Point;

/// A row broken by at most this much (rad) counts as held: the quick SQP's
/// steps leave as much.
const ROW_SLACK: f64 = 1e-12;

/// What a disc step needs of its Newton step's linearisation: the shape,
/// the tip residual `r = X − tip(θ)`, the tip Jacobian's rows `jx`, `jy`,
/// and, through `B`'s factor, `a = B⁻¹ g` and `P = B⁻¹ Jᵀ` (`px`, `py`).
pub(crate) struct DiscStep<'a> {
    pub(crate) theta: &'a [f64],
    pub(crate) r: Point,
    pub(crate) jx: &'a [f64],
    pub(crate) jy: &'a [f64],
    pub(crate) a: &'a [f64],
    pub(crate) px: &'a [f64],
    pub(crate) py: &'a [f64],
    /// The tip tolerance (mm).
    pub(crate) tau: f64,
    /// The tip weight ε.
    pub(crate) epsilon: f64,
}

/// The rows a frame's disc steps hold as equalities, each with its normal
/// `c` and right-hand side `d` (`cᵀ θ ≤ d`).
#[derive(Debug, Default)]
pub(crate) struct WorkingSet {
    rows: Vec<Row>,
    normals: Vec<Vec<f64>>,
    rhs: Vec<f64>,
    /// Scratch, kept from step to step: `B⁻¹ c` per held row, `w₀`, `Q`'s
    /// two columns, the trial shape.
    z: Vec<Vec<f64>>,
    w0: Vec<f64>,
    qx: Vec<f64>,
    qy: Vec<f64>,
    trial: Vec<f64>,
}

impl WorkingSet {
    /// The step `δ` (into `delta`) of the subproblem above, and its
    /// multiplier `λ = ε + ν` (ν the disc's). `None`, and the frame goes
    /// to the quick SQP, when no step reaches the linearised disc within
    /// the held rows, the held rows are dependent, or the working set
    /// changes more than `2 n + 2` times (a cycle).
    pub(crate) fn step(
        &mut self,
        factor: &Factor,
        set: &FrameConstraints,
        s: DiscStep,
        delta: &mut [f64],
    ) -> Option<f64> {
        let n = s.theta.len();
        // Z = B⁻¹ C_Wᵀ, column by column.
        self.z.clear();
        for c in &self.normals {
            self.z.push(factor.solve(c));
        }
        self.trial.resize(n, 0.0);
        for _ in 0..2 * n + 2 {
            let k = self.rows.len();
            // K = C_W B⁻¹ C_Wᵀ.
            let gram = match k {
                0 => None,
                _ => Some(
                    DMatrix::from_fn(k, k, |i, j| dot(&self.normals[i], &self.z[j])).cholesky()?,
                ),
            };
            // The held rows' slack `e = d − C_W θ`.
            let e = DVector::from_fn(k, |i, _| self.rhs[i] - dot(&self.normals[i], s.theta));
            // `v − Z K⁻¹ (C_W v + shift)` into `out`: what B⁻¹'s image `v`
            // becomes when the held rows must move by `−shift`.
            let (normals, z) = (&self.normals, &self.z);
            let project = |v: &[f64], shift: Option<&DVector<f64>>, out: &mut Vec<f64>| {
                out.clear();
                out.extend_from_slice(v);
                if let Some(g) = &gram {
                    let mut c = DVector::from_fn(k, |i, _| dot(&normals[i], v));
                    if let Some(shift) = shift {
                        c += shift;
                    }
                    let coefficients = g.solve(&c);
                    for (zj, cj) in z.iter().zip(coefficients.iter()) {
                        axpy(out, -cj, zj);
                    }
                }
            };
            // δ = −w₀ + λ Q y with Q = (I − Z K⁻¹ C_W) P, y = (I + λ S)⁻¹ y₀,
            // S = J Q, y₀ = r + J w₀.
            project(s.a, Some(&e), &mut self.w0);
            project(s.px, None, &mut self.qx);
            project(s.py, None, &mut self.qy);
            let (w0, qx, qy) = (&self.w0, &self.qx, &self.qy);
            let cross = 0.5 * (dot(s.jx, qy) + dot(s.jy, qx));
            let sm = Matrix2::new(dot(s.jx, qx), cross, cross, dot(s.jy, qy));
            let y0 = s.r + Point::new(dot(s.jx, w0), dot(s.jy, w0));
            let left = |lambda: f64| (Matrix2::identity() + sm * lambda).try_inverse();
            let mut lambda = s.epsilon;
            let mut y = left(lambda)? * y0;
            if y.norm() > s.tau {
                lambda = disc_multiplier(&sm, y0, s.tau, s.epsilon)?;
                y = left(lambda)? * y0;
            }
            let w = y * lambda;
            for i in 0..n {
                delta[i] = qx[i] * w.x + qy[i] * w.y - w0[i];
            }
            // The held rows' multipliers m = K⁻¹ (C_W u − e), u = −a + λ P y
            // (so that δ = u − Z m): a negative one's row is let go.
            if let Some(g) = &gram {
                let u: Vec<f64> = (0..n)
                    .map(|i| s.px[i] * w.x + s.py[i] * w.y - s.a[i])
                    .collect();
                let m = g.solve(&DVector::from_fn(k, |i, _| {
                    dot(&self.normals[i], &u) - e[i]
                }));
                let (j, mj) = m.argmin();
                if mj < 0.0 {
                    self.rows.remove(j);
                    self.normals.remove(j);
                    self.rhs.remove(j);
                    self.z.remove(j);
                    continue;
                }
            }
            for i in 0..n {
                self.trial[i] = s.theta[i] + delta[i];
            }
            match set.worst_row(&self.trial) {
                Some((row, v)) if v > ROW_SLACK => {
                    if self.rows.contains(&row) {
                        return None;
                    }
                    let mut normal = vec![0.0; n];
                    self.rhs.push(set.row(row, &mut normal));
                    self.z.push(factor.solve(&normal));
                    self.rows.push(row);
                    self.normals.push(normal);
                }
                _ => return Some(lambda),
            }
        }
        None
    }
}

/// The multiplier λ ≥ `from` of the linearised disc `½ ‖y‖² ≤ ½ τ²` in
/// a disc step: the root of `‖(I + λ S)⁻¹ y₀‖ = τ`
/// (`S` the 2 × 2 positive semi-definite `J B⁻¹ Jᵀ`, the residual at
/// `from` outside the disc). In S's eigenbasis the residual is
/// `c_k / (1 + λ s_k)`, the trust-region method's secular equation in
/// disguise, so `1/‖y(λ)‖ − 1/τ` is concave and increasing and Newton's
/// method from below the root climbs to it without overshooting. `None`
/// when no λ reaches the disc (the part of `y₀` that `S` cannot move, as
/// at the straight chain, lies outside it).
fn disc_multiplier(s: &Matrix2<f64>, y0: Point, tau: f64, from: f64) -> Option<f64> {
    let eigen = s.symmetric_eigen();
    let c = eigen.eigenvectors.transpose() * y0;
    let largest = eigen.eigenvalues.max();
    let stuck: f64 = (0..2)
        .filter(|&k| eigen.eigenvalues[k] <= 1e-12 * largest)
        .map(|k| c[k] * c[k])
        .sum();
    if largest.is_nan() || largest <= 0.0 || stuck >= tau * tau {
        return None;
    }
    let mut lambda = from;
    for _ in 0..100 {
        let (mut y2, mut slope) = (0.0, 0.0);
        for k in 0..2 {
            let (sk, ck) = (eigen.eigenvalues[k].max(0.0), c[k]);
            let d = 1.0 + lambda * sk;
            y2 += ck * ck / (d * d);
            slope += ck * ck * sk / (d * d * d);
        }
        let norm = y2.sqrt();
        // ψ = 1/‖y‖ − 1/τ and ψ' = Σ c² s / (1 + λ s)³ / ‖y‖³.
        let next = lambda - (1.0 / norm - 1.0 / tau) * y2 * norm / slope;
        if !next.is_finite() {
            return None;
        }
        if next <= lambda || next - lambda <= 1e-15 * next {
            return Some(lambda.max(next));
        }
        lambda = next;
    }
    None
}
