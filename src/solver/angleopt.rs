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
//!
//! *Noise-aware fast path* (τ > 0): Newton's method on the quick SQP's
//! problem below with the tip's disc kept exactly (not as a polygon) and
//! the linear rows a step would break held as equalities (a working set),
//! each step's subproblem solved in closed form up to the disc's one
//! multiplier (a two-dimensional secular equation) with banded solves
//! (`solver::disc`). Where its steps settle, the answer is the whole
//! problem's; a frame where they do not goes on to the quick SQP.
//!
//! *Quick SQP* (when the candidate violates a constraint — a noisy tip's
//! family member often bends against the monotone or adaptive constraints
//! — and for the frames with a tip tolerance that the fast path above
//! leaves to it): Newton's method on the optimality conditions, each step
//! a QP solved by the dual active-set method of [`super::active_set`] in a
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
//! *General path* (the fast path off, or when the quick SQP gives up): SQP
//! with a trust region. Each step solves, with Clarabel,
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

use nalgebra::{DMatrix, DVector, Vector2};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::active_set::{self, Dense};
use super::banded::SymBanded;
use super::constraints::{self, BendDirection, ConstraintOptions, FrameConstraints};
use super::disc::{DiscStep, WorkingSet};
use super::family::CurvatureFamily;
use super::qp::{self, Cone, Outcome};
use super::{axpy, FrameSolution, FrameStatus, REACHED_MM};
use crate::error::InputError;
use crate::kinematics::{Chain, Point, NEUTRAL_ANGLE};

/// Exact-penalty weight ρ of the tip condition (per mm). Far above any
/// multiplier the smoothness term produces (a rigidly rotated straight
/// chain, the smoothness term's worst case, stays below 1e7 per mm), so
/// reachable tips are met exactly and unreachable ones get the admissible
/// shape whose tip is closest.
const TIP_PENALTY: f64 = 1e9;
/// SQP steps (rad) below this end the iteration.
const STEP_TOLERANCE: f64 = 1e-11;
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
/// Sides of the polygon that stands for the tip's disc of radius τ in the
/// quick SQP's subproblems (at most 2 % wider than the disc).
const BALL_SIDES: usize = 16;
/// Elastic steps, and steps that stop shrinking, end below this (rad): a
/// tip 2e-8 mm from where exact arithmetic would put it, far inside what a
/// frame reports.
const QUICK_FLOOR_STEP: f64 = 1e-9;
/// The elastic step's weight on the tip distance, relative to E's scale:
/// the tip condition dominates by this factor, so the tip comes closest
/// first and E only chooses among shapes that tie.
const ELASTIC_WEIGHT: f64 = 1e4;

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
            let start = self
                .previous
                .as_ref()
                .map(|p| p.theta.clone())
                .unwrap_or_else(|| {
                    let mut t = vec![0.0; self.chain.links()];
                    self.family.angles_into(arc, &mut t);
                    t
                });
            theta = start;
        }

        let outcome = self
            .disc_newton(target, &theta, &set)
            .or_else(|| self.quick_sqp(target, &theta, &set))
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

    /// The straight chain pointing at a target beyond its length, if it
    /// satisfies `set`: `unreachable` (or `ok` on the circle of reach
    /// itself). A target within the tip tolerance τ of that circle is left
    /// to the general path: inside the tolerance, bent shapes compete.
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
        let theta = vec![target.y.atan2(target.x); self.chain.links()];
        if set.violation(&theta) > FAST_PATH_SLACK {
            return None;
        }
        let status = if gap <= REACHED_MM {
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
        FrameSolution::new(&self.chain, theta, target, iterations, status)
    }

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
    /// (a working set, see `solver::disc`): one banded factorisation of
    /// `B` and a few banded solves a step, where the quick SQP's QP has the
    /// disc's 16 rows and every linear row. `B` is E's and μ's Hessian plus
    /// the tip's curvature `ν l_i (cos θ_i, sin θ_i)·r` on the diagonal; the
    /// disc in the subproblem carries its own `ν JᵀJ` and ε's Gauss-Newton
    /// term `ε JᵀJ`, so `B` holds neither (counting `ν JᵀJ` in the Hessian
    /// as well, as the polygon needs, halves each step's gain: 15-20 steps
    /// where 4-6 do).
    ///
    /// Its answer is the quick SQP's: where the steps settle, the shape
    /// satisfies every row and the problem's optimality conditions, the
    /// held rows' multipliers non-negative and the others' zero. `None`
    /// (and the quick SQP runs from the same start) when a step's `B` is
    /// not positive definite, a step finds no shape on the linearised disc
    /// within the rows, or the steps do not settle within
    /// [`QUICK_ITERATIONS`].
    fn disc_newton(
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
                    let curvature = nu * along_link(&jacobian, i, r);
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
            let lambda = working.step(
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
            nu = lambda - epsilon;
            spare = Some(factor.into_storage());
            axpy(theta.as_mut_slice(), 1.0, &delta);
            // The quick SQP's rule: steps end at the subproblems'
            // precision, or at 1e-9 rad once they stop shrinking.
            let step = delta.iter().fold(0.0, |m: f64, d| m.max(d.abs()));
            let shrinking = step < 0.5 * last_step;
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
            if step <= tolerance || settled {
                if set.violation(theta.as_slice()) > QUICK_SLACK {
                    return None;
                }
                return Some(self.outcome(theta, target, SqpState::Converged, iterations));
            }
        }
        None
    }

    /// The general path's quick form: Newton's method on the optimality
    /// conditions (SQP with full steps), each subproblem solved by the dual
    /// active-set method. With an exact tip (τ = 0) the tip condition is
    /// linearised as two equalities; with a tolerance it is the ball
    /// `½ (‖X − tip‖² − τ²) ≤ 0`, linearised as one more row, and the tip
    /// weight ε enters the objective as in the trust-region SQP. From the
    /// candidate (or the previous shape) it settles in a few steps of a few
    /// microseconds each.
    ///
    /// `None`, and the caller runs the trust-region SQP, when the fast path
    /// is off, a subproblem is not strictly convex, the steps do not settle
    /// on an admissible shape within [`QUICK_ITERATIONS`], or an elastic
    /// answer breaks a row by more than a projection should mend.
    fn quick_sqp(
        &self,
        target: Point,
        start: &[f64],
        set: &FrameConstraints,
    ) -> Option<SqpOutcome> {
        if !self.options.fast_path {
            return None;
        }
        let n = self.chain.links();
        let tau = self.options.tip_tolerance_mm;
        let epsilon = self.options.tip_weight;
        let (mu, reference) = self.temporal_reference();
        let (c, rhs) = set.as_matrix();
        let m = c.nrows();
        // With a tolerance, the tip's disc is rows m.. of a second matrix
        // (see below).
        let mut with_disc = (tau > 0.0).then(|| c.clone().resize_vertically(m + BALL_SIDES, 0.0));
        let mut theta = DVector::from_column_slice(start);
        // The tip condition's multipliers: λ of the equalities (τ = 0), or
        // ν of `‖X − tip‖ ≤ τ` (τ > 0, in `ball`, along `towards`).
        let mut multipliers = Point::zeros();
        let mut ball = 0.0;
        let mut towards = Point::new(1.0, 0.0);
        let mut jacobian = DMatrix::zeros(2, n);
        let mut elastic = false;
        // The rows that bound at the last step: the next QP's warm start.
        let mut binding = Vec::new();
        let mut last_step = f64::INFINITY;
        let mut last_miss = f64::INFINITY;
        let mut retried = false;
        // Whether θ satisfies the linear constraints (to QUICK_SLACK).
        let mut admissible = set.violation(start) <= QUICK_SLACK;
        for iterations in 1..=QUICK_ITERATIONS {
            let tip = self
                .chain
                .tip_and_jacobian_into(theta.as_slice(), &mut jacobian);
            let r = target - tip;
            if r.norm() > 1e-9 * self.chain.length_mm() {
                towards = r / r.norm();
            }
            let jtj = jacobian.transpose() * &jacobian;
            let jtr = jacobian.transpose() * r;
            // The Lagrangian's Hessian: E's, plus the tip condition's
            // curvature weighted by its multipliers (its diagonal part
            // clipped to ≥ 0, as in the trust-region SQP, so that the
            // subproblem stays convex).
            let mut hessian = self.smoothness.gtg.clone();
            let mut grad = self.smoothness.gradient(&theta);
            if let Some(p) = &reference {
                grad += (&theta - p) * mu;
                for i in 0..n {
                    hessian[(i, i)] += mu;
                }
            }
            // E's alone: the elastic steps are Gauss-Newton steps.
            let base = hessian.clone();
            for i in 0..n {
                let curvature = if tau > 0.0 {
                    ball * along_link(&jacobian, i, towards)
                } else {
                    -along_link(&jacobian, i, multipliers)
                };
                hessian[(i, i)] += curvature.max(0.0);
            }
            let lhs = &c * &theta;
            let mut slack: Vec<f64> = (0..m).map(|i| rhs[i] - lhs[i]).collect();
            // E's Hessian is singular along the linear-curvature family. With
            // equalities, adding w ‖J δ − r‖² (zero wherever they hold) makes
            // the subproblem strictly convex without changing its answer;
            // with the ball, the tip weight ε and the ball's JᵀJ term do.
            let w = hessian.trace() / jtj.trace();
            // Once elastic, equalities are not tried again while the tip
            // is off the target (they would pull it back and forth); the
            // disc always is: an elastic step aims at the disc's centre,
            // and from just outside the rim (where linearisation leaves
            // the tip) only the disc's own step lands on the rim.
            let exact = if elastic && tau == 0.0 && r.norm() > REACHED_MM {
                Dense::Infeasible
            } else if let Some(with_disc) = with_disc.as_mut() {
                // The linearised tip's disc ‖r − J δ‖ ≤ τ, as the polygon of
                // BALL_SIDES tangents uᵀ(r − J δ) ≤ τ turned so that one
                // touches it where the tip now lies: exact there, so at the
                // solution, and no more than 2 % wider anywhere.
                for k in 0..BALL_SIDES {
                    let turn = std::f64::consts::TAU * k as f64 / BALL_SIDES as f64;
                    let (sin, cos) = turn.sin_cos();
                    let u = Point::new(
                        towards.x * cos - towards.y * sin,
                        towards.x * sin + towards.y * cos,
                    );
                    for j in 0..n {
                        with_disc[(m + k, j)] = -(u.x * jacobian[(0, j)] + u.y * jacobian[(1, j)]);
                    }
                    slack.push(tau - u.dot(&r));
                }
                // The disc's curvature: ν (Jᵀ J − Jᵀ u uᵀ J) / ‖r‖.
                let mut disc = jtj.clone();
                if ball > 0.0 && r.norm() > 1e-9 * self.chain.length_mm() {
                    let ju = jacobian.transpose() * towards;
                    disc -= &ju * ju.transpose();
                    disc *= ball / r.norm();
                } else {
                    disc.fill(0.0);
                }
                active_set::solve(
                    &(&hessian + &jtj * epsilon + disc),
                    &(&grad - &jtr * epsilon),
                    (&DMatrix::zeros(0, n), &[]),
                    (&*with_disc, &slack),
                    &binding,
                )
            } else {
                active_set::solve(
                    &(&hessian + &jtj * w),
                    &(&grad - &jtr * w),
                    (&jacobian, r.as_slice()),
                    (&c, &slack),
                    &binding,
                )
            };
            let delta = match exact {
                Dense::Solved {
                    x,
                    equality_multipliers,
                    row_multipliers,
                    binding: b,
                } => {
                    binding = b;
                    if tau > 0.0 {
                        ball = row_multipliers[m..].iter().sum();
                    } else {
                        multipliers = Point::new(equality_multipliers[0], equality_multipliers[1]);
                    }
                    x
                }
                // The linearised tip condition misses every admissible
                // shape: an unreachable target, or a start where the tip's
                // curvature matters. The elastic step weights the tip
                // condition instead of imposing it — Gauss-Newton on the
                // tip distance, with E only breaking ties — which leads to
                // the admissible shape whose tip is closest, or to where
                // the tip condition becomes consistent again.
                Dense::Infeasible => {
                    elastic = true;
                    let weight = w * ELASTIC_WEIGHT;
                    slack.truncate(m);
                    binding.retain(|&j| j < m);
                    // The weighted distance's Hessian: W (JᵀJ + diag(l_i rᵀ
                    // (cos θ_i, sin θ_i))), its second part (large where the
                    // tip stays away from the target) clipped to ≥ 0.
                    let mut model = &base + &jtj * weight;
                    for i in 0..n {
                        model[(i, i)] += (weight * along_link(&jacobian, i, r)).max(0.0);
                    }
                    let step = match active_set::solve(
                        &model,
                        &(&grad - &jtr * weight),
                        (&DMatrix::zeros(0, n), &[]),
                        (&c, &slack),
                        &binding,
                    ) {
                        Dense::Solved { x, binding: b, .. } => {
                            binding = b;
                            x
                        }
                        _ => return None,
                    };
                    // Gauss-Newton can cycle where the tip's path curves:
                    // halve the step until the weighted distance plus E
                    // falls (any fraction keeps the linear constraints).
                    let elastic_objective = |theta: &DVector<f64>| {
                        let mut e = 0.5 * self.smoothness.residual(theta).norm_squared();
                        if let Some(p) = &reference {
                            e += 0.5 * mu * (theta - p).norm_squared();
                        }
                        let miss = (target - self.chain.tip(theta.as_slice())).norm();
                        e + 0.5 * weight * miss * miss
                    };
                    // From a start that breaks them, the full step is the
                    // one that restores them, whatever the objective says.
                    let mut fraction = 1.0;
                    if admissible {
                        let now = elastic_objective(&theta);
                        while fraction > 1e-3
                            && elastic_objective(&(&theta + &step * fraction)) > now
                        {
                            fraction *= 0.5;
                        }
                    }
                    step * fraction
                }
                Dense::Failed => return None,
            };
            theta += &delta;
            // The subproblems keep every row to ~1e-12, but where the tip's
            // weight makes one ill-conditioned a row can be left broken by
            // more; the next step (whose rows start from the breach)
            // repairs it, and only an admissible iterate is an answer.
            admissible = set.violation(theta.as_slice()) <= QUICK_SLACK;
            // Steps end at the subproblems' precision; where the tip's
            // weight dwarfs E (elastic steps, a large multiplier of the
            // disc) their last digits are noise, and they end once they
            // stop shrinking below 1e-9 rad.
            let step = delta.amax();
            let shrinking = step < 0.5 * last_step;
            let floor = step <= QUICK_FLOOR_STEP && !shrinking;
            last_step = step;
            let tolerance = if elastic || floor {
                QUICK_FLOOR_STEP
            } else {
                QUICK_STEP_TOLERANCE
            };
            if step <= tolerance && admissible {
                return Some(self.outcome(theta, target, SqpState::Converged, iterations));
            }
            // Elastic steps against an unreachable tip settle at the
            // closest tip long before their last digits do (E, weighted
            // 1e-4 against the tip, only chooses among near-ties): once the
            // tip distance stops changing, the shape is polished onto the
            // rows by a well-conditioned projection, which moves it by
            // the breach (≤ 1e-7 rad) and is the answer. So are disc steps
            // that stop shrinking at that size: a multiplier that dwarfs E
            // (a tip the constraints barely let onto the rim) leaves their
            // last digits, and the tip's last nanometres, to rounding.
            let miss = r.norm();
            let small = step <= ELASTIC_SETTLED_STEP;
            let steady = (miss - last_miss).abs() <= 1e-12 * self.chain.length_mm();
            let settled = small && ((elastic && steady) || (tau > 0.0 && !shrinking));
            last_miss = miss;
            if settled && !retried && tau == 0.0 {
                // The elastic weight leaves the tip ~λ/W short of a target
                // just in reach: try the equalities once more from here
                // (the disc is tried at every step anyway).
                elastic = false;
                retried = true;
                continue;
            }
            if settled {
                let polished = project(theta.as_slice(), set)?;
                return Some(self.outcome(polished, target, SqpState::Converged, iterations));
            }
        }
        None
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

    /// The general path: SQP with a trust region and an exact SOC penalty.
    fn sqp(&self, target: Point, start: Vec<f64>, set: &FrameConstraints) -> SqpOutcome {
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

/// The admissible shape nearest `theta` (least squares in θ, one
/// well-conditioned QP), when it breaks a row by at most 1e-7 rad; `None`
/// otherwise.
fn project(theta: &[f64], set: &FrameConstraints) -> Option<DVector<f64>> {
    let breach = set.violation(theta);
    if breach <= QUICK_SLACK {
        return Some(DVector::from_column_slice(theta));
    }
    if breach > ELASTIC_SETTLED_STEP {
        return None;
    }
    set.nearest(theta)
        .filter(|x| set.violation(x.as_slice()) <= QUICK_SLACK)
}

/// `l_i (cos θ_i, sin θ_i) · v`, link `i`'s length times its direction
/// against `v`: the tip condition's curvature along `θ_i`. Read off the
/// tip Jacobian's column `l_i (−sin θ_i, cos θ_i)`, which the quick SQP
/// has already computed at the same shape.
fn along_link(jacobian: &DMatrix<f64>, i: usize, v: Point) -> f64 {
    v.x * jacobian[(1, i)] - v.y * jacobian[(0, i)]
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
                        match solver.quick_sqp(target, &start, &set) {
                            Some(quick) => {
                                let apart = fast
                                    .theta
                                    .iter()
                                    .zip(&quick.theta)
                                    .fold(0.0, |m: f64, (a, b)| m.max((a - b).abs()));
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
}
