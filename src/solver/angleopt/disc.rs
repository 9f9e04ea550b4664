//! Per-frame AngleOPT's noise-aware fast path (`AngleOpt::disc_newton`),
//! Newton's method whose every step solves the subproblem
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
//! every linear row, costs several times more.
//!
//! The rows are linear in θ, so a step that holds the rows its trial
//! shape would break lands on them exactly. The working set is that of a
//! primal active-set method: the most broken row is added, a held row
//! whose multiplier has the wrong sign is dropped, and the step is done
//! when neither happens. It carries over from one Newton step to the next.

use nalgebra::{DMatrix, DVector, Matrix2};

use super::{
    along_link, next_step_only_confirms, AngleOpt, SqpOutcome, SqpState, ELASTIC_SETTLED_STEP,
    QUICK_FLOOR_STEP, QUICK_ITERATIONS, QUICK_SLACK, QUICK_STEP_TOLERANCE,
};
use crate::kinematics::Point;
use crate::solver::banded::{Factor, SymBanded};
use crate::solver::constraints::{FrameConstraints, Row};
use crate::solver::{axpy, dot};

/// A trial shape may break a row by this much (rad) before the row is
/// held: rounding, well inside the 1e-10 rad the answer is checked to.
const ROW_SLACK: f64 = 1e-12;

impl AngleOpt {
    /// The noise-aware setting's fast path (τ > 0): Newton's method on the
    /// quick SQP's problem, each step's subproblem
    ///
    /// ```text
    /// minimise ½ δᵀ B δ + gᵀ δ + ½ ε ‖y‖²   subject to ‖y‖ ≤ τ,  y = r − J δ,
    ///          the linear rows at θ + δ
    /// ```
    ///
    /// solved with the disc itself (where the quick SQP takes a polygon of
    /// its tangents) and the rows the step would break held as equalities
    /// (a working set, see the module's comment): one banded factorisation of
    /// `B` and a few banded solves a step, where the quick SQP's QP has the
    /// disc's 16 rows and every linear row. `B` is E's and μ's Hessian plus
    /// the tip's curvature `λ l_i (cos θ_i, sin θ_i)·r` on the diagonal,
    /// `λ = ε + ν` (the tip weight's and the disc's, so the steps are
    /// Newton's, not Gauss-Newton's for ε: on a frame inside the disc they
    /// shrink quadratically, not by a factor ~10⁻³ a step); the subproblem
    /// carries `λ JᵀJ` in its closed form, so `B` does not (counting
    /// `ν JᵀJ` in the Hessian as well, as the polygon needs, halves each
    /// step's gain: 15-20 steps where 4-6 do).
    ///
    /// Its answer is the quick SQP's: where the steps settle, the shape
    /// satisfies every row and the problem's optimality conditions, the
    /// held rows' multipliers non-negative and the others' zero. `None`
    /// (and the quick SQP runs from the same start) when a step's `B` is
    /// not positive definite, a step finds no shape on the linearised disc
    /// within the rows, or the steps do not settle within
    /// [`QUICK_ITERATIONS`](super::QUICK_ITERATIONS).
    pub(super) fn disc_newton(
        &self,
        target: Point,
        start: &[f64],
        set: &FrameConstraints,
    ) -> Option<SqpOutcome> {
        let tau = self.options.tip_tolerance_mm;
        if !self.options.fast_path || tau == 0.0 {
            return None;
        }
        let n = self.chain.links();
        let epsilon = self.options.tip_weight;
        let (mu, reference) = self.temporal_reference();
        // E's and μ's part of B, the same for every step.
        let mut base = self.smoothness.gtg_band.clone();
        if reference.is_some() {
            for i in 0..n {
                base.add(i, i, mu);
            }
        }
        let mut theta = DVector::from_column_slice(start);
        let mut jacobian = DMatrix::zeros(2, n);
        let mut delta = vec![0.0; n];
        // J's rows, and B⁻¹ g, B⁻¹ Jᵀ's columns.
        let (mut jx, mut jy) = (vec![0.0; n], vec![0.0; n]);
        let (mut grad, mut a, mut px, mut py) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        // The multiplier of the disc `½ ‖X − tip‖² ≤ ½ τ²`.
        let mut nu = 0.0;
        let mut working = WorkingSet::default();
        // B's storage, reused from step to step.
        let mut spare = None;
        let mut last_step = f64::INFINITY;
        // Whether a step has already gone for the nearest tip (at most
        // one a frame: where a second is needed, the held rows keep the
        // disc out of reach, and the quick SQP's elastic steps take over).
        let mut went_nearest = false;
        for iterations in 1..=QUICK_ITERATIONS {
            let tip = self
                .chain
                .tip_and_jacobian_into(theta.as_slice(), &mut jacobian);
            let r = target - tip;
            for i in 0..n {
                jx[i] = jacobian[(0, i)];
                jy[i] = jacobian[(1, i)];
            }
            // The gradient of E + μ: E's and μ (θ − θ_prev); ε's is in y.
            self.smoothness.gradient_into(theta.as_slice(), &mut grad);
            if let Some(p) = &reference {
                for i in 0..n {
                    grad[i] += mu * (theta[i] - p[i]);
                }
            }
            let hessian = |clip: bool, spare: Option<SymBanded>| {
                let mut b = spare.unwrap_or_else(|| base.clone());
                b.assign(&base);
                for i in 0..n {
                    let curvature = (epsilon + nu) * along_link(&jacobian, i, r);
                    b.add(i, i, if clip { curvature.max(0.0) } else { curvature });
                }
                b.into_factor()
            };
            // Where the tip's curvature makes B indefinite, its negative
            // part is clipped, as in the quick SQP.
            let factor = hessian(false, spare.take()).or_else(|| hessian(true, None))?;
            factor.solve_into(&grad, &mut a);
            factor.solve_into(&jx, &mut px);
            factor.solve_into(&jy, &mut py);
            let stepped = working.step(
                &factor,
                set,
                DiscStep {
                    theta: theta.as_slice(),
                    r,
                    jx: &jx,
                    jy: &jy,
                    a: &a,
                    px: &px,
                    py: &py,
                    tau,
                    epsilon,
                },
                &mut delta,
            )?;
            let nearest = match stepped {
                Stepped::Disc(lambda) => {
                    nu = lambda - epsilon;
                    false
                }
                Stepped::Nearest if went_nearest => return None,
                Stepped::Nearest => {
                    went_nearest = true;
                    true
                }
            };
            spare = Some(factor.into_storage());
            axpy(theta.as_mut_slice(), 1.0, &delta);
            // The quick SQP's rule: steps end at the subproblems'
            // precision, or at 1e-9 rad once they stop shrinking.
            let step = delta.iter().fold(0.0, |m: f64, d| m.max(d.abs()));
            let shrinking = step < 0.5 * last_step;
            // Or when the next step would only confirm it.
            let confirmed =
                !nearest && !working.changed && next_step_only_confirms(step, last_step);
            last_step = step;
            let tolerance = if step <= QUICK_FLOOR_STEP && !shrinking {
                QUICK_FLOOR_STEP
            } else {
                QUICK_STEP_TOLERANCE
            };
            if !step.is_finite() {
                return None;
            }
            // The quick SQP's rule for disc steps that stop shrinking at
            // this size: the multiplier's weight leaves their last digits
            // to rounding.
            let settled = step <= ELASTIC_SETTLED_STEP && !shrinking;
            if !nearest && (step <= tolerance || settled || confirmed) {
                if set.violation(theta.as_slice()) > QUICK_SLACK {
                    return None;
                }
                return Some(self.outcome(theta, target, SqpState::Converged, iterations));
            }
        }
        None
    }
}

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

/// A row a frame's disc steps hold as an equality `cᵀ θ = d`.
#[derive(Debug)]
struct Held {
    row: Row,
    /// The normal `c` and right-hand side `d` of its `cᵀ θ ≤ d`.
    normal: Vec<f64>,
    rhs: f64,
    /// `B⁻¹ c`, for this step's `B`.
    z: Vec<f64>,
}

/// What a disc step found.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Stepped {
    /// A step onto (or inside) the linearised disc, its multiplier
    /// `λ = ε + ν`.
    Disc(f64),
    /// The held rows leave the linearised disc out of reach: the step
    /// takes the tip as near the target as they allow (the limit λ → ∞),
    /// from where the next linearisation may reach it.
    Nearest,
}

/// The rows a frame's disc steps hold as equalities, carried from one
/// Newton step to the next.
#[derive(Debug, Default)]
pub(crate) struct WorkingSet {
    held: Vec<Held>,
    /// Whether the last step added or let go of a row.
    changed: bool,
    /// Scratch, kept from step to step: `w₀`, `Q`'s two columns, the
    /// trial shape.
    w0: Vec<f64>,
    qx: Vec<f64>,
    qy: Vec<f64>,
    trial: Vec<f64>,
}

impl WorkingSet {
    /// The step `δ` (into `delta`) of the subproblem above, and what it
    /// found: its multiplier `λ = ε + ν` (ν the disc's), or, where the held
    /// rows leave the linearised disc out of reach, the step to the
    /// nearest tip they allow. `None`, and the frame goes to the quick
    /// SQP, when the held rows are dependent, a held row is broken, or the
    /// working set changes more than `2 n + 2` times (a cycle).
    pub(crate) fn step(
        &mut self,
        factor: &Factor,
        set: &FrameConstraints,
        s: DiscStep,
        delta: &mut [f64],
    ) -> Option<Stepped> {
        let n = s.theta.len();
        self.changed = false;
        for h in &mut self.held {
            factor.solve_into(&h.normal, &mut h.z);
        }
        self.trial.resize(n, 0.0);
        for _ in 0..2 * n + 2 {
            let k = self.held.len();
            // K = C_W B⁻¹ C_Wᵀ.
            let held = &self.held;
            let gram = match k {
                0 => None,
                _ => Some(
                    DMatrix::from_fn(k, k, |i, j| dot(&held[i].normal, &held[j].z)).cholesky()?,
                ),
            };
            // The held rows' slack `e = d − C_W θ`.
            let e = DVector::from_fn(k, |i, _| held[i].rhs - dot(&held[i].normal, s.theta));
            // `v − Z K⁻¹ (C_W v + shift)` into `out`: what B⁻¹'s image `v`
            // becomes when the held rows must move by `−shift`.
            let project = |v: &[f64], shift: Option<&DVector<f64>>, out: &mut Vec<f64>| {
                out.clear();
                out.extend_from_slice(v);
                if let Some(g) = &gram {
                    let mut c = DVector::from_fn(k, |i, _| dot(&held[i].normal, v));
                    if let Some(shift) = shift {
                        c += shift;
                    }
                    let coefficients = g.solve(&c);
                    for (h, cj) in held.iter().zip(coefficients.iter()) {
                        axpy(out, -cj, &h.z);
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
            let inside = left(s.epsilon)? * y0;
            let (stepped, w) = if inside.norm() <= s.tau {
                (Stepped::Disc(s.epsilon), inside * s.epsilon)
            } else if let Some(lambda) = disc_multiplier(&sm, y0, s.tau, s.epsilon) {
                (Stepped::Disc(lambda), left(lambda)? * y0 * lambda)
            } else {
                // The limit λ → ∞: λ y → S⁺ y₀ (Q is zero on S's null
                // space, what λ y does there does not move δ).
                (Stepped::Nearest, pseudo_inverse_times(&sm, y0))
            };
            for i in 0..n {
                delta[i] = qx[i] * w.x + qy[i] * w.y - w0[i];
            }
            // The held rows' multipliers m = K⁻¹ (C_W u − e), u = −a + λ P y
            // (so that δ = u − Z m): a negative one's row is let go.
            // (Unbounded on a step for the nearest tip: none is let go.)
            let multipliers = match stepped {
                Stepped::Disc(_) => gram.as_ref(),
                Stepped::Nearest => None,
            };
            if let Some(g) = multipliers {
                let u: Vec<f64> = (0..n)
                    .map(|i| s.px[i] * w.x + s.py[i] * w.y - s.a[i])
                    .collect();
                let m = g.solve(&DVector::from_fn(k, |i, _| dot(&held[i].normal, &u) - e[i]));
                let (j, mj) = m.argmin();
                if mj < 0.0 {
                    self.held.remove(j);
                    self.changed = true;
                    continue;
                }
            }
            // Where λ is large (the held rows leave the tip little room),
            // its product with the projection's rounding breaks the held
            // rows by more than that rounding: one step of refinement,
            // `δ − Z K⁻¹ (C_W δ − e)`, puts them back on.
            if gram.is_some() {
                project(delta, Some(&-&e), &mut self.trial);
                delta.copy_from_slice(&self.trial);
            }
            for i in 0..n {
                self.trial[i] = s.theta[i] + delta[i];
            }
            let row = match set.worst_row(&self.trial) {
                Some((row, v)) if v > ROW_SLACK => row,
                _ => return Some(stepped),
            };
            if held.iter().any(|h| h.row == row) {
                return None;
            }
            let mut normal = vec![0.0; n];
            let rhs = set.row(row, &mut normal);
            let z = factor.solve(&normal);
            self.changed = true;
            self.held.push(Held {
                row,
                normal,
                rhs,
                z,
            });
        }
        None
    }
}

/// An eigenvalue of a disc step's `S` below this fraction of the largest
/// counts as zero: a direction the held rows leave the tip no way to move
/// in.
const NULL_EIGENVALUE: f64 = 1e-12;

/// `S⁺ y₀`, S's pseudo-inverse (eigenvalues below [`NULL_EIGENVALUE`]
/// taken as zero) applied to `y₀`.
fn pseudo_inverse_times(s: &Matrix2<f64>, y0: Point) -> Point {
    let eigen = s.symmetric_eigen();
    let largest = eigen.eigenvalues.max();
    let mut w = Point::zeros();
    for k in 0..2 {
        let sk = eigen.eigenvalues[k];
        if sk > NULL_EIGENVALUE * largest && largest > 0.0 {
            let v = eigen.eigenvectors.column(k);
            w += v * (v.dot(&y0) / sk);
        }
    }
    w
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
        .filter(|&k| eigen.eigenvalues[k] <= NULL_EIGENVALUE * largest)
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
