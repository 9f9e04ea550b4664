//! AngleOPT: the paper's constrained inverse kinematics (eqs. 12 and 18),
//! made unique and reproducible.
//!
//! # The problem solved per frame
//!
//! ```text
//! minimise   E(θ) = ½ ‖G θ − h‖² + ½ μ ‖θ − θ_prev‖²
//! subject to ‖tip(θ) − X_k‖ ≤ τ            (τ = 0: the tip exactly)
//!            the constraints of `constraints` (bounds, one direction,
//!            monotone deflection, adaptive bounds, user rows A θ ≤ b)
//! ```
//!
//! The paper minimises only the tip error, which leaves n − 2 directions of
//! the shape to the solver's path. We add the documented smoothness `E`:
//!
//! - **smoothness** `½ ‖G θ − h‖²` is the discrete bending-energy-like
//!   integral `½ L⁵ ∫ (d²κ/ds²)² ds`: `G θ − h` holds the second divided
//!   differences of the joint curvatures `κ_i = q_i / m_i` over the joints'
//!   arc positions, each row weighted by the square root of the stretch of
//!   backbone it stands for (relative to L) and scaled by `L³` to be
//!   dimensionless. Its zero
//!   set is every shape whose curvature varies *linearly* along the length:
//!   the constant-curvature arc, the small-deflection tip-loaded
//!   cantilever, and a linearly tapered actuation all cost nothing. With the
//!   tip fixed (2 equations) this 2-parameter family pins the shape, so the
//!   solution is unique for every target it reaches;
//! - **temporal** `½ μ ‖θ − θ_prev‖²` prefers the shape closest to the
//!   previous frame. It matters only where the tip is not matched exactly
//!   or the constraints bind; by default μ = 0, or 1 with a tip tolerance.
//!
//! # The noise-aware setting
//!
//! A tracked tip carries noise (about 0.05 mm from video). Near the neutral
//! pose the tip's y moves only to second order with the bend, so the
//! curvature *gradient* is poorly determined by the tip: matched exactly,
//! the noise becomes a hooked or flattened tip. With a tip tolerance τ the
//! tip may sit anywhere within τ of the measurement, and the temporal term
//! (μ = 1 unless set) keeps the poorly determined part of the shape where
//! the previous frames put it, while a small tip weight ε still pulls the
//! tip towards the measurement inside the tolerance. Measured on the test
//! suite's noisy tracks (σ = 0.05 mm, τ = 0.05 mm) this cuts the backbone
//! error by 20-55 % on arcs, a tip-loaded elastica and the shipped
//! simulation; on a fast-moving, non-linearly curved elastica it costs 4 %
//! (the temporal prior lags).
//!
//! # Two paths, one answer
//!
//! *Fast path* (τ = 0, μ = 0): the minimiser of `E` is
//! the member of the linear-curvature family that reaches the tip, found by
//! a 2 × 2 Newton iteration warm-started from the previous frame (or, from
//! a straight previous frame, from the constant-curvature arc through the
//! target: the straight chain is singular). If that shape satisfies every
//! constraint it *is* the solution (E = 0 is the global minimum).
//!
//! *Beyond reach* (a target farther than L from the clamp, beyond the tip
//! tolerance): the closest tip any shape has is the straight chain's,
//! pointing at the target (residual `|X_k| − L`, in closed form). If that
//! chain is admissible it is the answer, and the frame is `unreachable`
//! without an SQP; noisy tips near the straight pose land there often.
//! Where the bounds forbid that chain (the adaptive bounds on a 30 fps
//! track, which let a link turn little since the frame before), the
//! closest shape under the bounds is written down instead and taken where
//! the rows allow it (`beyond.rs`); so is a tip within the chain's length
//! that the bounds keep every shape short of (τ = 0, μ = 0).
//!
//! *Just inside reach* (τ = 0, μ = 0; a target within L of the clamp but
//! inside the circle the last link's tip sweeps about its joint when the
//! rest of the chain is straight): no shape bent one way with a monotone
//! deflection reaches it, and the closest tip is that link's, turned
//! towards the target. Where the optimality conditions certify that shape
//! under the frame's rows (`last_link.rs`), it is the answer, `unreachable`,
//! without an SQP.
//!
//! *Noise-aware fast path* (τ > 0): Newton's method on the quick SQP's
//! problem below with the tip's disc kept exactly (not as a polygon) and
//! the linear rows a step would break held as equalities (a working set),
//! each step's subproblem solved in closed form up to the disc's one
//! multiplier (a two-dimensional secular equation) with banded solves
//! (`disc.rs`). Where its steps settle, the answer is the whole
//! problem's; a frame where they do not goes on to the quick SQP.
//!
//! *Quick SQP* (`quick.rs`; when the candidate violates a constraint — a
//! noisy tip's family member often bends against the monotone or adaptive
//! constraints — and for the frames with a tip tolerance that the fast
//! path above leaves to it): Newton's method on the optimality conditions, each step
//! a QP solved by the dual active-set method of `solver::active_set` in a
//! few microseconds. The tip condition
//! is linearised as two equalities (τ = 0) or as a polygon of 16 tangents
//! to the tip's disc turned to touch it where the tip lies (τ > 0); every
//! linear constraint is a row. Where the linearised tip misses every
//! admissible shape (an unreachable tip, or a start where the tip's
//! curvature matters) it takes elastic steps, Gauss-Newton on the tip
//! distance with E breaking ties, which lead to the closest admissible
//! tip; with a tolerance the disc is still tried at every step, since an
//! elastic step aims at its centre and only the disc's own step lands a
//! tip on the rim. Steps that stall at rounding level (elastic ones, or
//! disc steps under a multiplier that dwarfs E) are polished onto the
//! constraints by a projection. If the steps do not settle, the frame goes
//! to the general path.
//! With τ = 0 both paths give the same shapes (to 1e-11 rad on noisy
//! tracks); with τ > 0 the problem is not convex and they may settle in
//! different admissible minima, the quick SQP's as accurate or better
//! against independent truth.
//!
//! *General path* (`general.rs`; the fast path off, or when the quick SQP
//! gives up): SQP with a trust region. Each step solves, with Clarabel,
//!
//! ```text
//! minimise  ∇Eᵀδ + ½ δᵀ (∇²E + Λ) δ + ρ t + ½ ε ‖r − J δ‖²
//! subject to ‖r − J δ‖ ≤ τ + t,  t ≥ 0,  C (θ + δ) ≤ d,  |δ_i| ≤ Δ
//! ```
//!
//! with `r` the tip error, `J` the tip Jacobian and `Λ` the (diagonal,
//! clipped to ≥ 0) curvature of the tip condition weighted by the previous
//! subproblem's multipliers. Steps are accepted on the exact-penalty merit
//! `E + ρ max(0, ‖r‖ − τ) + ½ ε ‖r‖²` by the usual trust-region ratio test,
//! with a second-order correction (a minimum-norm step back onto the tip
//! condition, under the same constraints) against the Maratos effect. The
//! second-order-cone
//! row is an exact penalty on the tip condition: for reachable targets the
//! step reaches the tip, and for unreachable ones the iteration settles on
//! the feasible shape whose tip is closest (up to the tiny weight of `E`
//! against `ρ`), which is what the frame reports, with status
//! `unreachable`. The linear constraints are kept at every iterate, so the
//! answer satisfies them to the QP tolerance (about 1e-11 rad).

mod beyond;
mod disc;
mod general;
mod last_link;
mod quick;

use nalgebra::{DMatrix, DVector, Vector2};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::banded::SymBanded;
use super::constraints::{self, BendDirection, ConstraintOptions, FrameConstraints};
use super::family::CurvatureFamily;
use super::{axpy, FrameSolution, FrameStatus, REACHED_MM};
use crate::error::InputError;
use crate::kinematics::{heading_rad, Chain, Point, NEUTRAL_ANGLE};

/// Largest violation the fast path accepts before handing over (rad).
const FAST_PATH_SLACK: f64 = 1e-12;

/// Steps the quick exact-tip SQP may take before it hands the frame to the
/// trust-region SQP: Newton's method from a nearby start needs a handful.
const QUICK_ITERATIONS: u32 = 30;
/// Its steps (rad) below this end the iteration: the subproblems' own
/// precision, well inside the trust-region SQP's agreement tests.
const QUICK_STEP_TOLERANCE: f64 = 1e-11;
/// Elastic steps this small (rad) with the tip distance no longer changing
/// have found the closest tip, and disc steps this small that no longer
/// shrink have found the rim (see [`AngleOpt::quick_sqp`]).
const ELASTIC_SETTLED_STEP: f64 = 1e-7;
/// Largest constraint violation (rad) a quick SQP step may leave.
const QUICK_SLACK: f64 = 1e-10;
/// Elastic steps, and steps that stop shrinking, end below this (rad): a
/// tip 2e-8 mm from where exact arithmetic would put it, far inside what a
/// frame reports.
const QUICK_FLOOR_STEP: f64 = 1e-9;

/// Whether a Newton step of `step` (rad, max-norm) after one of
/// `last_step` leaves less than [`QUICK_STEP_TOLERANCE`] to go, so that the
/// next step would only confirm it: with the contraction
/// `Θ = ‖δ_k‖ / ‖δ_{k−1}‖`, what is left of the error is about
/// `Θ / (1 − Θ) ‖δ_k‖` (Deuflhard's estimate, exact for steps that shrink
/// linearly and generous for Newton's, which shrink quadratically). Only
/// for a step that kept the rows it holds: a change of rows says nothing
/// of the contraction.
fn next_step_only_confirms(step: f64, last_step: f64) -> bool {
    let contraction = step / last_step;
    last_step.is_finite()
        && contraction <= 0.5
        && contraction / (1.0 - contraction) * step <= QUICK_STEP_TOLERANCE
}

/// Largest iteration limit a request may set (per frame): enough for any
/// frame that converges at all, and it bounds what one frame can cost.
pub const MAX_ITERATIONS: u32 = 10_000;

/// AngleOPT's options.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct AngleOptOptions {
    /// The constraint set (physical, bounds, adaptive, user rows).
    #[serde(flatten)]
    pub constraints: ConstraintOptions,
    /// Tip tolerance τ (mm): the noise-aware setting. 0 (default) matches
    /// the tip exactly; a value near the tracking noise (e.g. 0.05 mm)
    /// lets the shape stay smooth and admissible where an exact match
    /// would have to bend the noise into it.
    #[schema(minimum = 0)]
    pub tip_tolerance_mm: f64,
    /// Temporal weight μ (1/rad², relative to the dimensionless
    /// smoothness): pulls each frame towards the previous shape. `null`
    /// (default) means 1 with a tip tolerance, else 0.
    #[schema(minimum = 0)]
    pub temporal_weight: Option<f64>,
    /// Tip weight ε (1/mm²): inside the tip tolerance, how strongly the
    /// tip is still pulled towards the measurement.
    #[schema(minimum = 0)]
    pub tip_weight: f64,
    /// SQP iteration limit per frame.
    #[schema(minimum = 1, maximum = 10000)]
    pub max_iterations: u32,
    /// Use the fast paths when they apply (the linear-curvature candidate,
    /// the straight chain beyond reach, the quick SQP). Off forces the
    /// general trust-region SQP for every frame (slower; the answers
    /// agree, which the tests check).
    pub fast_path: bool,
}

impl Default for AngleOptOptions {
    fn default() -> Self {
        Self {
            constraints: ConstraintOptions::default(),
            tip_tolerance_mm: 0.0,
            temporal_weight: None,
            tip_weight: 1e-2,
            max_iterations: 100,
            fast_path: true,
        }
    }
}

impl AngleOptOptions {
    /// Checks the options against a chain.
    pub fn validate(&self, chain: &Chain) -> Result<(), InputError> {
        if !(self.tip_tolerance_mm.is_finite() && self.tip_tolerance_mm >= 0.0) {
            return Err(InputError::invalid(
                "tip_tolerance_mm",
                format!("must be finite and ≥ 0, got {}", self.tip_tolerance_mm),
            ));
        }
        if let Some(mu) = self.temporal_weight {
            if !(mu.is_finite() && mu >= 0.0) {
                return Err(InputError::invalid(
                    "temporal_weight",
                    format!("must be finite and ≥ 0, got {mu}"),
                ));
            }
        }
        if !(self.tip_weight.is_finite() && self.tip_weight >= 0.0) {
            return Err(InputError::invalid(
                "tip_weight",
                format!("must be finite and ≥ 0, got {}", self.tip_weight),
            ));
        }
        if !(1..=MAX_ITERATIONS).contains(&self.max_iterations) {
            return Err(InputError::invalid(
                "max_iterations",
                format!("must be 1 to {MAX_ITERATIONS}, got {}", self.max_iterations),
            ));
        }
        self.constraints.validate(chain.links())
    }

    /// The temporal weight in force (see [`Self::temporal_weight`]).
    pub fn effective_temporal_weight(&self) -> f64 {
        self.temporal_weight
            .unwrap_or(if self.tip_tolerance_mm > 0.0 {
                1.0
            } else {
                0.0
            })
    }
}

/// The smoothness term `½ ‖G θ − h‖²` of the module docs.
#[derive(Debug, Clone)]
struct Smoothness {
    g: DMatrix<f64>,
    h: DVector<f64>,
    gtg: DMatrix<f64>,
    /// `GᵀG` as a band: `G`'s rows span four neighbouring links (a second
    /// difference of curvatures, each a difference of angles), so `GᵀG`
    /// couples each link with three neighbours either side.
    gtg_band: SymBanded,
    /// `Gᵀ h`.
    gth: Vec<f64>,
}

impl Smoothness {
    fn new(chain: &Chain) -> Self {
        let n = chain.links();
        let length = chain.length_mm();
        let arms = chain.joint_arms_mm();
        // κ = K θ − k0 with K bidiagonal: κ_i = (θ_i − θ_{i−1}) / m_i, θ_0 = π/2.
        let mut k = DMatrix::zeros(n, n);
        let mut k0 = DVector::zeros(n);
        for i in 0..n {
            k[(i, i)] = 1.0 / arms[i];
            if i == 0 {
                k0[0] = NEUTRAL_ANGLE / arms[0];
            } else {
                k[(i, i - 1)] = -1.0 / arms[i];
            }
        }
        let sigma = |j: usize| chain.joint_arc_mm(j);
        let rows = n.saturating_sub(2);
        let mut d = DMatrix::zeros(rows, n);
        // Second divided differences over the joint positions σ_j.
        for r in 0..rows {
            let j = r + 1;
            let (h1, h2) = (sigma(j) - sigma(j - 1), sigma(j + 1) - sigma(j));
            let weight = length.powi(3) * ((h1 + h2) / (2.0 * length)).sqrt();
            d[(r, j - 1)] = weight * 2.0 / (h1 * (h1 + h2));
            d[(r, j)] = -weight * 2.0 / (h1 * h2);
            d[(r, j + 1)] = weight * 2.0 / (h2 * (h1 + h2));
        }
        let g = &d * &k;
        let h = &d * &k0;
        let gtg = g.transpose() * &g;
        let width = (0..n)
            .flat_map(|j| (j..n).map(move |i| (i, j)))
            .filter(|&(i, j)| gtg[(i, j)] != 0.0)
            .map(|(i, j)| i - j)
            .max()
            .unwrap_or(0);
        let mut gtg_band = SymBanded::zeros(n, width);
        for j in 0..n {
            for i in j..n.min(j + width + 1) {
                gtg_band.add(i, j, gtg[(i, j)]);
            }
        }
        let gth = (g.transpose() * &h).as_slice().to_vec();
        Self {
            g,
            h,
            gtg,
            gtg_band,
            gth,
        }
    }

    fn residual(&self, theta: &DVector<f64>) -> DVector<f64> {
        &self.g * theta - &self.h
    }

    /// E's gradient, `GᵀG θ − Gᵀh`, read off the band of `GᵀG`.
    fn gradient(&self, theta: &DVector<f64>) -> DVector<f64> {
        let mut out = Vec::new();
        self.gradient_into(theta.as_slice(), &mut out);
        DVector::from_vec(out)
    }

    /// [`Self::gradient`] into `out`'s storage.
    fn gradient_into(&self, theta: &[f64], out: &mut Vec<f64>) {
        self.gtg_band.mul_into(theta, out);
        axpy(out, -1.0, &self.gth);
    }
}

/// What AngleOPT remembers from the previous frame.
#[derive(Debug, Clone)]
struct Previous {
    t_s: f64,
    theta: Vec<f64>,
    /// The frame's linear-curvature parameters, when it was on the family.
    family: Option<Vector2<f64>>,
    /// Their rate of change over the last step (per s), to extrapolate the
    /// next frame's start.
    family_rate: Option<Vector2<f64>>,
}

/// AngleOPT over one track; create with [`AngleOpt::new`], then call
/// [`AngleOpt::solve_frame`] frame by frame in time order.
#[derive(Debug, Clone)]
pub struct AngleOpt {
    chain: Chain,
    options: AngleOptOptions,
    family: CurvatureFamily,
    smoothness: Smoothness,
    user_rows: Option<(DMatrix<f64>, Vec<f64>)>,
    previous: Option<Previous>,
    last_sign: f64,
}

impl AngleOpt {
    /// Validates the options, checks that some shape satisfies the static
    /// constraints, and prepares the per-chain operators.
    pub fn new(chain: &Chain, options: &AngleOptOptions) -> Result<Self, InputError> {
        options.validate(chain)?;
        let user_rows = constraints::user_rows(&options.constraints);
        let signs: &[f64] = match options.constraints.bend {
            BendDirection::Auto => &[-1.0, 1.0],
            BendDirection::Clockwise => &[-1.0],
            BendDirection::CounterClockwise => &[1.0],
        };
        let feasible = signs.iter().any(|&sign| {
            FrameConstraints::for_frame(chain, &options.constraints, sign, None, user_rows.as_ref())
                .is_feasible()
        });
        if !feasible {
            return Err(InputError::invalid(
                "constraints",
                "the constraint set is infeasible: no shape satisfies the bounds, the physical \
                 constraints and the linear rows together",
            ));
        }
        Ok(Self {
            chain: chain.clone(),
            options: options.clone(),
            family: CurvatureFamily::new(chain),
            smoothness: Smoothness::new(chain),
            user_rows,
            previous: None,
            last_sign: -1.0,
        })
    }

    /// The constraint set frame `t_s` was (or would be) solved under, for a
    /// given target; lets callers and tests check what was enforced.
    pub fn constraints_for(&self, t_s: f64, target: Point) -> FrameConstraints {
        let sign = self.sign_for(target);
        let previous = self
            .previous
            .as_ref()
            .map(|p| (p.theta.as_slice(), t_s - p.t_s));
        FrameConstraints::for_frame(
            &self.chain,
            &self.options.constraints,
            sign,
            previous,
            self.user_rows.as_ref(),
        )
    }

    fn sign_for(&self, target: Point) -> f64 {
        match self.options.constraints.bend {
            BendDirection::Clockwise => -1.0,
            BendDirection::CounterClockwise => 1.0,
            BendDirection::Auto if target.x > 0.0 => -1.0,
            BendDirection::Auto if target.x < 0.0 => 1.0,
            BendDirection::Auto => self.last_sign,
        }
    }

    /// Solves one frame.
    pub fn solve_frame(&mut self, t_s: f64, target: Point) -> FrameSolution {
        let set = self.constraints_for(t_s, target);
        self.last_sign = set.sign;
        let fast_applies = self.options.fast_path
            && self.options.tip_tolerance_mm == 0.0
            && self.options.effective_temporal_weight() == 0.0;

        // Beyond the chain's length, the only shape whose tip comes closest
        // is the straight chain pointing at the target (every tip lies within
        // L of the clamp, and only the straight chain reaches L). The
        // general path's exact penalty on the tip makes that its answer too,
        // for any tolerance τ the target is beyond and any weight of E; so
        // where that chain is admissible, it is the answer, without the SQP.
        // Where the bounds forbid it, the closest shape under them is
        // written down the same way (`beyond.rs`).
        if self.options.fast_path {
            if let Some(solution) = self.beyond_reach(t_s, target, &set) {
                return solution;
            }
        }

        // The linear-curvature candidate: the answer itself when it is
        // admissible, else the general path's start.
        // Warm start: the previous frame's parameters, moved on along their
        // last rate of change.
        let warm = self.previous.as_ref().and_then(|prev| {
            let p = prev.family?;
            let ahead = prev
                .family_rate
                .map_or(p, |rate| p + rate * (t_s - prev.t_s));
            (p.norm() * self.chain.length_mm() > 1e-9).then_some(ahead)
        });
        let arc = CurvatureFamily::arc_start(&self.chain, target);
        let budget = 50;
        let candidate = warm
            .and_then(|w| self.family.reach(&self.chain, target, w, budget))
            .or_else(|| self.family.reach(&self.chain, target, arc, budget));

        let mut theta = vec![0.0; self.chain.links()];
        if let Some((p, iterations)) = candidate {
            self.family.angles_into(p, &mut theta);
            if fast_applies && set.violation(&theta) <= FAST_PATH_SLACK {
                return self.finish(t_s, theta, Some(p), target, iterations, FrameStatus::Ok);
            }
        } else {
            // The previous shape, unless it is the straight chain (a frame
            // beyond reach): its tip Jacobian has rank one, so the quick
            // SQP's linearised tip equalities are dependent there and its
            // first QP fails, which had handed such frames to the
            // trust-region SQP. The arc through the target, as for a
            // first frame, is a regular start.
            let start = self
                .previous
                .as_ref()
                .map(|p| p.theta.clone())
                .filter(|theta| !is_straight(theta))
                .unwrap_or_else(|| {
                    let mut t = vec![0.0; self.chain.links()];
                    self.family.angles_into(arc, &mut t);
                    t
                });
            theta = start;
        }

        // Within reach of the chain, beyond the admissible shapes: a tip
        // just below the straight chain's, where only the last link turned
        // comes closest (`last_link.rs`); a tip the bounds keep every shape
        // short of, where the closest shape under them is written down and
        // taken if the rows allow it (`beyond.rs`).
        if fast_applies {
            if let Some(theta) = self.last_link_turned(target, &set) {
                return self.finish(t_s, theta, None, target, 0, FrameStatus::Unreachable);
            }
            if let Some(theta) = self
                .closest_under_bounds(target, &set)
                .filter(|theta| (self.chain.tip(theta) - target).norm() > REACHED_MM)
            {
                return self.finish(t_s, theta, None, target, 0, FrameStatus::Unreachable);
            }
        }

        let outcome = self
            .disc_newton(target, &theta, &set)
            .or_else(|| {
                #[cfg(test)]
                if self.options.fast_path && self.options.tip_tolerance_mm > 0.0 {
                    tests::HANDED_OVER.with(|n| n.set(n.get() + 1));
                }
                self.quick_sqp(target, &theta, &set, Finish::Settled)
            })
            .unwrap_or_else(|| {
                #[cfg(test)]
                tests::FALLBACKS.with(|n| n.set(n.get() + 1));
                self.sqp(target, theta, &set)
            });
        let status = match outcome.state {
            SqpState::Converged
                if outcome.residual <= self.options.tip_tolerance_mm + REACHED_MM =>
            {
                FrameStatus::Ok
            }
            SqpState::Converged | SqpState::Infeasible => FrameStatus::Unreachable,
            SqpState::IterationLimit => FrameStatus::NotConverged,
        };
        self.finish(t_s, outcome.theta, None, target, outcome.iterations, status)
    }

    /// The smoothest shape under `set` whose tip is as close to `target`
    /// as the set allows (AngleOPT's exact problem, from `start`), or
    /// `None` when neither SQP settles. The `track` method's frames take it
    /// where their fitted shape breaks a constraint: among the admissible
    /// shapes that meet a tip, the smoothest is the one AngleOPT itself
    /// gives, which the admissible shape nearest the fitted angles is not
    /// (tip-loaded elastica, whose fitted profile turns its curvature
    /// round near the tip: 16-link shapes 0.022 mm RMS from the truth
    /// projected that way on the clean track, 0.012 mm this way; noisy,
    /// 0.030 and 0.026 mm). `finish` says how exactly the tip is to be met:
    /// to rounding (a noise-free track's measured tip), or to first order
    /// (a noisy frame's fitted tip, itself an estimate: the first
    /// admissible step from the fitted shape misses it by the order of the
    /// step's square; the noisy tip-load track's whole solve took 10.4 M
    /// instructions stopping there, 16.6 M settling every frame). Needs an
    /// exact tip and no temporal term (`τ = 0`, `μ = 0`), and reads no
    /// previous frame: `set` carries what the frames before imply.
    pub(crate) fn smoothest_through(
        &self,
        target: Point,
        start: &[f64],
        set: &FrameConstraints,
        finish: Finish,
    ) -> Option<Vec<f64>> {
        debug_assert!(
            self.options.tip_tolerance_mm == 0.0 && self.options.effective_temporal_weight() == 0.0
        );
        let outcome = self
            .quick_sqp(target, start, set, finish)
            .unwrap_or_else(|| self.sqp(target, start.to_vec(), set));
        (outcome.state != SqpState::IterationLimit).then_some(outcome.theta)
    }

    /// The straight chain pointing at a target beyond its length, if it
    /// satisfies `set`: `unreachable` (or `ok` on the circle of reach
    /// itself); where the bounds forbid it, the closest shape under them,
    /// if it satisfies the rows. A target within the tip tolerance τ of
    /// that circle is left to the general path: inside the tolerance, bent
    /// shapes compete.
    fn beyond_reach(
        &mut self,
        t_s: f64,
        target: Point,
        set: &FrameConstraints,
    ) -> Option<FrameSolution> {
        let gap = target.norm() - self.chain.length_mm();
        let tolerance = self.options.tip_tolerance_mm;
        if gap < 0.0 || (tolerance > 0.0 && gap <= tolerance + REACHED_MM) {
            return None;
        }
        let theta = vec![heading_rad(target); self.chain.links()];
        if set.violation(&theta) <= FAST_PATH_SLACK {
            let status = if gap <= REACHED_MM {
                FrameStatus::Ok
            } else {
                FrameStatus::Unreachable
            };
            return Some(self.finish(t_s, theta, None, target, 0, status));
        }
        // The bounds forbid it: the closest shape under the bounds, if the
        // rows allow it too (`beyond.rs`).
        let theta = self.closest_under_bounds(target, set)?;
        let status = if (self.chain.tip(&theta) - target).norm() <= REACHED_MM {
            FrameStatus::Ok
        } else {
            FrameStatus::Unreachable
        };
        Some(self.finish(t_s, theta, None, target, 0, status))
    }

    fn finish(
        &mut self,
        t_s: f64,
        theta: Vec<f64>,
        family: Option<Vector2<f64>>,
        target: Point,
        iterations: u32,
        status: FrameStatus,
    ) -> FrameSolution {
        let family_rate = match (&self.previous, family) {
            (Some(prev), Some(p)) => prev.family.map(|q| (p - q) / (t_s - prev.t_s)),
            _ => None,
        };
        self.previous = Some(Previous {
            t_s,
            theta: theta.clone(),
            family,
            family_rate,
        });
        let status = match status {
            FrameStatus::Ok if self.options.constraints.at_max_deflection(&theta) => {
                FrameStatus::AtMaxDeflection
            }
            s => s,
        };
        FrameSolution::new(&self.chain, theta, target, iterations, status)
    }

    /// The temporal weight μ in force and the shape it pulls towards (the
    /// previous frame's), when it pulls at all.
    fn temporal_reference(&self) -> (f64, Option<DVector<f64>>) {
        let mu = self.options.effective_temporal_weight();
        let reference = self
            .previous
            .as_ref()
            .filter(|_| mu > 0.0)
            .map(|p| DVector::from_column_slice(&p.theta));
        (mu, reference)
    }

    fn outcome(
        &self,
        theta: DVector<f64>,
        target: Point,
        state: SqpState,
        iterations: u32,
    ) -> SqpOutcome {
        let residual = (self.chain.tip(theta.as_slice()) - target).norm();
        SqpOutcome {
            theta: theta.as_slice().to_vec(),
            residual,
            state,
            iterations,
        }
    }
}

/// Whether every link of `theta` points the same way (to 1e-12 rad): the
/// straight chain, where the tip Jacobian's columns are all parallel.
fn is_straight(theta: &[f64]) -> bool {
    let (low, high) = theta
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &t| {
            (l.min(t), h.max(t))
        });
    high - low <= 1e-12
}

/// `l_i (cos θ_i, sin θ_i) · v`, link `i`'s length times its direction
/// against `v`: the tip condition's curvature along `θ_i`. Read off the
/// tip Jacobian's column `l_i (−sin θ_i, cos θ_i)`, which the quick SQP
/// has already computed at the same shape.
fn along_link(jacobian: &DMatrix<f64>, i: usize, v: Point) -> f64 {
    v.x * jacobian[(1, i)] - v.y * jacobian[(0, i)]
}

/// How far the quick SQP goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Finish {
    /// Until its steps settle: the tip met to rounding, the optimality
    /// conditions to the steps' tolerance.
    Settled,
    /// At the first admissible iterate that held the tip's linearised
    /// equalities: the tip met to first order in the step.
    FirstAdmissible,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum SqpState {
    Converged,
    Infeasible,
    IterationLimit,
}

struct SqpOutcome {
    theta: Vec<f64>,
    residual: f64,
    state: SqpState,
    iterations: u32,
}

#[cfg(test)]
mod tests {
    use std::cell::Cell;

    use super::*;
    use crate::solver::constraints::LinearConstraints;
    use crate::solver::smoothing::tests::noise;

    thread_local! {
        /// Frames this thread's solvers left to the trust-region SQP.
        pub(super) static FALLBACKS: Cell<usize> = const { Cell::new(0) };
        /// Noise-aware frames this thread's solvers' fast path handed to
        /// the quick SQP.
        pub(super) static HANDED_OVER: Cell<usize> = const { Cell::new(0) };
    }

    /// The largest difference between two shapes' angles, rad.
    pub(super) fn max_apart(a: &[f64], b: &[f64]) -> f64 {
        a.iter().zip(b).fold(0.0, |m, (x, y)| m.max((x - y).abs()))
    }

    /// Arcs bending both ways through neutral at 4 Hz with 0.05 mm tip
    /// noise and a 2.2 mm glitch every 40 frames, on a 16-link, 20 mm
    /// chain: `(t, target)`.
    fn noisy_arcs(amplitude: f64, seed: &mut u64) -> Vec<(f64, Point)> {
        (0..160)
            .map(|k| {
                let t = k as f64 / 4.0;
                let kappa = amplitude * (std::f64::consts::TAU * t / 16.0).sin();
                let arc = if kappa.abs() < 1e-12 {
                    Point::new(0.0, 20.0)
                } else {
                    Point::new((kappa * 20.0).cos() - 1.0, (kappa * 20.0).sin()) / kappa
                };
                let glitch = if k % 40 == 17 {
                    Point::new(2.0, -1.0)
                } else {
                    Point::zeros()
                };
                (
                    t,
                    arc + glitch + Point::new(0.05 * noise(seed), 0.05 * noise(seed)),
                )
            })
            .collect()
    }

    /// With a tip tolerance every noisy frame is an SQP, and the quick SQP
    /// answers each itself: the trust-region SQP is for the frames it
    /// cannot settle, and costs a hundred times more. Frames whose tip
    /// an elastic step leaves just outside the disc's rim used to cycle
    /// between elastic and disc steps until the iterations ran out.
    #[test]
    fn with_a_tip_tolerance_the_quick_sqp_settles_every_noisy_frame() {
        let chain = Chain::uniform(16, 20.0).unwrap();
        let options = AngleOptOptions {
            tip_tolerance_mm: 0.05,
            ..AngleOptOptions::default()
        };
        let mut seed = 1u64;
        let mut frames = 0;
        FALLBACKS.with(|n| n.set(0));
        for amplitude in [0.04, 0.06] {
            let mut solver = AngleOpt::new(&chain, &options).unwrap();
            for (k, (t, target)) in noisy_arcs(amplitude, &mut seed).into_iter().enumerate() {
                let set = solver.constraints_for(t, target);
                let sol = solver.solve_frame(t, target);
                assert!(set.violation(&sol.angles) <= 1e-9, "frame {k}");
                frames += 1;
            }
        }
        let fallbacks = FALLBACKS.with(Cell::get);
        assert_eq!(fallbacks, 0, "{fallbacks} of {frames} frames fell back");
    }

    /// The noise-aware fast path leaves the linear rows out, so where it
    /// answers, its answer must be the one the quick SQP finds with every
    /// row in its QPs (from the same start, the previous frame's shape):
    /// the same shape, the tip in its disc, every row kept. And it must
    /// answer most noisy frames, or it is only a detour.
    #[test]
    fn the_disc_newton_path_finds_the_quick_sqps_answer() {
        let chain = Chain::uniform(16, 20.0).unwrap();
        // The physical constraints and the adaptive bounds alone, then
        // with a user row that binds at the peaks: the outer half may bend
        // 0.4 rad at most (`θ_16 − θ_8 ≤ 0.4`, the peaks bend it 0.45).
        let mut outer_half = vec![0.0; 16];
        (outer_half[7], outer_half[15]) = (-1.0, 1.0);
        let user = LinearConstraints {
            a: vec![outer_half],
            b: vec![0.4],
        };
        for linear in [None, Some(user)] {
            let options = AngleOptOptions {
                tip_tolerance_mm: 0.05,
                constraints: ConstraintOptions {
                    linear: linear.clone(),
                    ..ConstraintOptions::default()
                },
                ..AngleOptOptions::default()
            };
            let mut seed = 7u64;
            let (mut frames, mut answered, mut binding) = (0, 0, 0);
            for amplitude in [0.04, 0.06] {
                let mut solver = AngleOpt::new(&chain, &options).unwrap();
                let smoothness = Smoothness::new(&chain);
                let objective = |theta: &[f64], residual: f64| {
                    let e = smoothness.residual(&DVector::from_column_slice(theta));
                    0.5 * e.norm_squared() + 0.5 * options.tip_weight * residual * residual
                };
                let mut start = vec![NEUTRAL_ANGLE; 16];
                for (k, (t, target)) in noisy_arcs(amplitude, &mut seed).into_iter().enumerate() {
                    let set = solver.constraints_for(t, target);
                    frames += 1;
                    if let Some(fast) = solver.disc_newton(target, &start, &set) {
                        answered += 1;
                        assert!(fast.residual <= 0.05 + 1e-9, "frame {k}: {}", fast.residual);
                        assert!(set.violation(&fast.theta) <= QUICK_SLACK, "frame {k}");
                        // Whether a row holds it (slack under 1e-9 rad).
                        let (c, d) = set.as_matrix();
                        let lhs = &c * DVector::from_column_slice(&fast.theta);
                        binding += usize::from(lhs.iter().zip(&d).any(|(l, r)| r - l < 1e-9));
                        match solver.quick_sqp(target, &start, &set, Finish::Settled) {
                            Some(quick) => {
                                let apart = max_apart(&fast.theta, &quick.theta);
                                assert!(apart <= 1e-6, "frame {k}: {apart} rad apart");
                            }
                            // Where the quick SQP gives up (the first
                            // frame, from the straight chain), the
                            // trust-region SQP may stop elsewhere within its
                            // tolerance: the fast path's shape is no worse.
                            None => {
                                let general = solver.sqp(target, start.clone(), &set);
                                let (f, g) = (
                                    objective(&fast.theta, fast.residual),
                                    objective(&general.theta, general.residual),
                                );
                                assert!(f <= g * (1.0 + 1e-9), "frame {k}: {f} against {g}");
                            }
                        }
                    }
                    start = solver.solve_frame(t, target).angles;
                }
            }
            eprintln!("disc_newton answered {answered} of {frames} frames ({binding} on a row)");
            assert!(
                5 * answered > 4 * frames,
                "{answered} of {frames} frames answered"
            );
        }
    }

    /// Deuflhard's end rule: a step ends the iteration only when the error
    /// it leaves, `Θ/(1 − Θ) ‖δ_k‖`, is below the step tolerance, never on
    /// the first step (no contraction yet) nor when the steps stop
    /// shrinking.
    #[test]
    fn a_step_ends_newtons_iteration_when_what_it_leaves_is_below_tolerance() {
        // Θ = 1e-5: about 1e-14 rad left.
        assert!(next_step_only_confirms(1e-9, 1e-4));
        // Θ = 1e-3: about 1e-9 rad left, one more step is needed.
        assert!(!next_step_only_confirms(1e-6, 1e-3));
        // Tiny steps that no longer shrink (rounding) say nothing.
        assert!(!next_step_only_confirms(1e-13, 1.5e-13));
        assert!(!next_step_only_confirms(1e-3, f64::INFINITY));
    }

    /// The public example's noisy track (a taper, σ = 0.05 mm) at the
    /// tolerance its noise asks for: the noise-aware fast path answers
    /// every frame itself (two tips beyond reach never get to it). Its
    /// third frame holds 12 rows with a disc multiplier near 4·10⁶; that
    /// multiplier times the projection's rounding used to leave a held row
    /// 1.3e-10 rad broken, and the frame went to the quick SQP (a fifth of
    /// the track's cost).
    #[test]
    fn the_disc_newton_path_answers_every_frame_of_the_noisy_example() {
        let text = include_str!("../../../tests/data/example_taper040/track_noisy.csv");
        let track = crate::track::TipTrack::parse_csv(text).unwrap();
        let chain = Chain::uniform(16, 20.0).unwrap();
        let options = AngleOptOptions {
            tip_tolerance_mm: 0.05,
            ..AngleOptOptions::default()
        };
        let mut solver = AngleOpt::new(&chain, &options).unwrap();
        HANDED_OVER.with(|n| n.set(0));
        for (k, &t) in track.times().iter().enumerate() {
            let set = solver.constraints_for(t, track.point(k));
            let sol = solver.solve_frame(t, track.point(k));
            assert!(set.violation(&sol.angles) <= 1e-9, "frame {k}");
        }
        let handed = HANDED_OVER.with(Cell::get);
        assert_eq!(handed, 0, "{handed} of {} frames handed over", track.len());
    }

    /// A shape whose curvature turns round just before the tip (as a
    /// tip-loaded actuator's fitted profile does) breaks the monotone
    /// deflection; the smoothest admissible shape through its tip is
    /// found settled to rounding, or after the first admissible step with
    /// the tip met to first order: nearly the same shape, sooner.
    #[test]
    fn the_first_admissible_step_is_nearly_the_settled_answer() {
        let chain = Chain::uniform(16, 20.0).unwrap();
        let options = AngleOptOptions {
            temporal_weight: Some(0.0),
            ..AngleOptOptions::default()
        };
        let solver = AngleOpt::new(&chain, &options).unwrap();
        let mut start = vec![0.0; 16];
        // κ(s) = −0.05 + 0.055 s / L rad/mm: +0.005 at the tip.
        solver
            .family
            .angles_into(Vector2::new(-0.05, 0.055), &mut start);
        let target = chain.tip(&start);
        let set = solver.constraints_for(0.0, target);
        assert!(set.violation(&start) > 1e-6, "the start breaks a row");
        let run = |finish| solver.quick_sqp(target, &start, &set, finish).unwrap();
        let (settled, first) = (run(Finish::Settled), run(Finish::FirstAdmissible));
        for outcome in [&settled, &first] {
            assert_eq!(outcome.state, SqpState::Converged);
            assert!(set.violation(&outcome.theta) <= QUICK_SLACK);
        }
        assert!(settled.residual <= 1e-9, "{}", settled.residual);
        assert!(first.residual <= 1e-4, "{}", first.residual);
        let apart = max_apart(&settled.theta, &first.theta);
        assert!(apart <= 1e-4, "{apart} rad apart");
        assert!(
            first.iterations < settled.iterations,
            "{} steps against {}",
            first.iterations,
            settled.iterations
        );
        let exact = solver.smoothest_through(target, &start, &set, Finish::Settled);
        assert_eq!(exact.as_deref(), Some(settled.theta.as_slice()));
    }

    /// The noisy taper example's first three tips: two beyond reach
    /// (straight chains), then one within reach whose linear-curvature
    /// candidate breaks the monotone rows, and from which the first
    /// linearised tip equalities admit no step: elastic steps mend the
    /// rows, and from there the equalities hold. Elastic steps alone had
    /// crawled along the tip's level set for 22 steps at a miss of 1e-4
    /// mm (26 in all); on frames a little harder they had settled short
    /// of the tip and called it unreachable.
    #[test]
    fn a_tip_in_reach_after_straight_frames_is_met_once_the_rows_hold() {
        let chain = Chain::uniform(16, 20.0).unwrap();
        let mut solver = AngleOpt::new(&chain, &AngleOptOptions::default()).unwrap();
        let frames = [
            (0.0, Point::new(-0.046066, 20.111729)),
            (0.5, Point::new(0.485435, 20.020317)),
            (1.0, Point::new(0.850700, 19.857646)),
        ];
        let mut last = None;
        for (t, target) in frames {
            let set = solver.constraints_for(t, target);
            let sol = solver.solve_frame(t, target);
            assert!(set.violation(&sol.angles) <= 1e-9, "t = {t}");
            last = Some(sol);
        }
        let sol = last.unwrap();
        assert_eq!(sol.status, FrameStatus::Ok);
        assert!(sol.residual_mm <= 1e-9, "{}", sol.residual_mm);
        assert!(sol.iterations <= 12, "{} quick-SQP steps", sol.iterations);
    }

    /// Two frames of a noisy 30 fps track near neutral: the first beyond
    /// reach (the straight chain), the second within it, where the
    /// linear-curvature family finds no member. From the straight chain
    /// the quick SQP's tip equalities had been dependent (a tip Jacobian of
    /// rank one), its first QP failed and the frame went to the
    /// trust-region SQP (this frame 24 M instructions, and with one more
    /// such frame 19 % of its 900-frame track's solve); from the arc
    /// through the target the quick SQP meets the tip.
    #[test]
    fn a_frame_after_a_straight_one_is_not_left_to_the_trust_region_sqp() {
        let chain = Chain::uniform(16, 20.0).unwrap();
        let mut solver = AngleOpt::new(&chain, &AngleOptOptions::default()).unwrap();
        FALLBACKS.with(|n| n.set(0));
        let first = solver.solve_frame(3.3, Point::new(2.203912, 19.915904));
        assert_eq!(first.status, FrameStatus::Unreachable);
        assert!(is_straight(&first.angles));
        let (t, target) = (3.333333, Point::new(2.192374, 19.879172));
        let set = solver.constraints_for(t, target);
        let sol = solver.solve_frame(t, target);
        assert_eq!(FALLBACKS.with(Cell::get), 0, "left to the trust-region SQP");
        assert_eq!(sol.status, FrameStatus::Ok);
        assert!(sol.residual_mm <= 1e-9, "{}", sol.residual_mm);
        assert!(set.violation(&sol.angles) <= 1e-9);
    }

    #[test]
    fn elastic_steps_settled_at_rounding_keep_unreachable_frames_off_the_trust_region_sqp() {
        // 30 s at 30 fps with 0.05 mm noise of an actuator that is nearly
        // straight at the start and end of each 20 s period (a fine
        // 256-link chain's tips, as the bench's periodic track): many tips
        // fall just out of the admissible shapes' reach, where the elastic
        // steps end with the tip distance jittering at rounding level.
        // The quick SQP answers them, on admissible shapes.
        let fine = Chain::uniform(256, 20.0).unwrap();
        let arms = fine.joint_arms_mm();
        let chain = Chain::uniform(16, 20.0).unwrap();
        let mut solver = AngleOpt::new(&chain, &AngleOptOptions::default()).unwrap();
        let mut seed = 11u64;
        FALLBACKS.with(|n| n.set(0));
        let (mut unreachable, mut at_limit, frames) = (0, 0, 900);
        for k in 0..frames {
            let t = k as f64 / 30.0;
            let level = 0.55 - 0.45 * (2.0 * std::f64::consts::PI * t / 20.0).cos();
            let mut acc = NEUTRAL_ANGLE;
            let theta: Vec<f64> = arms
                .iter()
                .enumerate()
                .map(|(j, m)| {
                    acc -= 0.04 * level * (1.0 - 0.4 * fine.joint_arc_mm(j) / 20.0) * m;
                    acc
                })
                .collect();
            let target =
                fine.tip(&theta) + Point::new(0.05 * noise(&mut seed), 0.05 * noise(&mut seed));
            let set = solver.constraints_for(t, target);
            let sol = solver.solve_frame(t, target);
            assert!(set.violation(&sol.angles) <= 1e-9, "frame {k}");
            unreachable += usize::from(sol.status == FrameStatus::Unreachable);
            at_limit += usize::from(sol.iterations >= QUICK_ITERATIONS);
        }
        // 205 of the 900 are unreachable (215 before stalled elastic
        // steps tried the equalities again: 10 of them meet their tips);
        // 9 went to the trust-region SQP before elastic steps at rounding
        // level counted as settled, then 3 (a subproblem the dual
        // active-set method fails on), none since the stalled steps' retry.
        // Elastic steps that stop shrinking at rounding level count as
        // settled: before, 6 of these frames jittered at 1e-9 to 1e-8 rad up
        // to the step limit, none since.
        let fallbacks = FALLBACKS.with(Cell::get);
        assert!(unreachable >= 100, "only {unreachable} unreachable frames");
        assert!(fallbacks <= 3, "{fallbacks} of {frames} frames fell back");
        assert_eq!(
            at_limit, 0,
            "{at_limit} frames took the quick SQP's step limit"
        );
    }
}
