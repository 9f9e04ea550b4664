//! The constraint set of AngleOPT, frame by frame.
//!
//! All constraints are linear in the absolute angles θ, which is what lets
//! the general path hand them to a QP solver unchanged:
//!
//! - **one bending direction**: every deflection `d_i = θ_i − π/2` has the
//!   sign `σ` of the bend (`σ d_i ≥ 0`);
//! - **monotone deflection** (Appendix A): `|d_{i−1}| ≤ |d_i|`, which with one
//!   direction is `σ q_i ≥ 0` for every relative joint angle `q_i`;
//! - **maximum tip deflection**: `σ d_n ≤ d_max`;
//! - **bounds** `lb ≤ θ ≤ ub` given by the user;
//! - **adaptive bounds** (Appendix A, "adaptive constraint speciation"):
//!   `|θ_i^k − θ_i^{k−1}| ≤ Δ_i^k` with
//!
//!   ```text
//!   Δ_i^k = q0 · (1 + β · s_i / L) · (t_k − t_{k−1})
//!   ```
//!
//!   where `s_i` is the arc length at the far end of link `i`. `q0` (rad/s)
//!   is the largest angular speed allowed at the clamp and `β` how much
//!   faster the free end may turn: links nearer the free end move more, as
//!   the paper asks. The first frame of a track has no previous frame and so
//!   no adaptive bounds; nor has a frame where they leave no shape bent the
//!   frame's way (a bend that changed sides faster than they let a link
//!   turn): no answer could hold them, and one that broke the physical
//!   constraints instead would be no actuator's shape;
//! - **user rows** `A θ ≤ b`.
//!
//! The bend sign `σ` is fixed by [`BendDirection`]: `auto` takes, frame by
//! frame, the side of the y axis the target tip lies on.

use std::f64::consts::PI;

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::active_set::{self, Dense};
use crate::error::InputError;
use crate::kinematics::{Chain, NEUTRAL_ANGLE};

/// Which way the actuator bends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum BendDirection {
    /// Per frame, towards the side of the y axis the target lies on.
    #[default]
    Auto,
    /// Clockwise from neutral: the tip moves towards +x (θ decreases).
    Clockwise,
    /// Counter-clockwise from neutral: the tip moves towards −x.
    CounterClockwise,
}

impl std::str::FromStr for BendDirection {
    type Err = InputError;
    fn from_str(s: &str) -> Result<Self, InputError> {
        match s {
            "auto" => Ok(Self::Auto),
            "clockwise" | "cw" | "+x" => Ok(Self::Clockwise),
            "counter_clockwise" | "counter-clockwise" | "ccw" | "-x" => Ok(Self::CounterClockwise),
            other => Err(InputError::invalid(
                "bend",
                format!(
                    "unknown bend direction \"{other}\"; use auto, clockwise or counter_clockwise"
                ),
            )),
        }
    }
}

/// Parameters of the adaptive bounds (see the module docs for the formula).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct AdaptiveBounds {
    /// Largest angular speed of the link at the clamp, rad/s.
    #[schema(exclusive_minimum = 0)]
    pub q0_rad_per_s: f64,
    /// Growth of the allowed speed towards the free end (dimensionless):
    /// the tip link may turn `1 + β` times faster than `q0`.
    #[schema(minimum = 0)]
    pub beta: f64,
}

impl Default for AdaptiveBounds {
    /// Generous defaults: 1 rad/s at the clamp, 3 rad/s at the tip. Fast
    /// enough for the paper's 0.25-1 V steps (their tip turns well under
    /// 0.5 rad/s), tight enough to stop a tracking glitch from flipping
    /// the shape between two video frames.
    fn default() -> Self {
        Self {
            q0_rad_per_s: 1.0,
            beta: 2.0,
        }
    }
}

/// Most user rows `A θ ≤ b`: every row costs every frame's QP, and the
/// options are stored and listed with an actuator.
pub const MAX_LINEAR_ROWS: usize = 256;

/// User-given linear constraints `A θ ≤ b` on the absolute angles.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct LinearConstraints {
    /// Rows of `A`, each with one coefficient per link.
    #[schema(max_items = 256)]
    pub a: Vec<Vec<f64>>,
    /// Right-hand sides, one per row.
    #[schema(max_items = 256)]
    pub b: Vec<f64>,
}

/// Everything that constrains the shape, as the user configured it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ConstraintOptions {
    /// Which way the actuator bends.
    pub bend: BendDirection,
    /// All deflections share the bend's sign.
    pub one_direction: bool,
    /// Deflection grows (weakly) from base to tip; implies `one_direction`.
    pub monotone: bool,
    /// Largest tip deflection `|d_n|`, rad.
    #[schema(minimum = 0)]
    pub max_tip_deflection_rad: f64,
    /// Per-link lower bounds on θ (rad); `null` for none.
    pub lower_bounds_rad: Option<Vec<f64>>,
    /// Per-link upper bounds on θ (rad); `null` for none.
    pub upper_bounds_rad: Option<Vec<f64>>,
    /// Adaptive per-frame bounds; `null` to switch them off.
    #[serde(deserialize_with = "crate::json::optional_object")]
    pub adaptive: Option<AdaptiveBounds>,
    /// Extra linear constraints `A θ ≤ b`.
    #[serde(deserialize_with = "crate::json::optional_object")]
    pub linear: Option<LinearConstraints>,
}

impl Default for ConstraintOptions {
    fn default() -> Self {
        Self {
            bend: BendDirection::Auto,
            one_direction: true,
            monotone: true,
            max_tip_deflection_rad: PI,
            lower_bounds_rad: None,
            upper_bounds_rad: None,
            adaptive: Some(AdaptiveBounds::default()),
            linear: None,
        }
    }
}

impl ConstraintOptions {
    /// Checks shapes and values against the chain, so that every later use
    /// can index freely.
    pub fn validate(&self, links: usize) -> Result<(), InputError> {
        if !(self.max_tip_deflection_rad.is_finite() && self.max_tip_deflection_rad >= 0.0) {
            return Err(InputError::invalid(
                "max_tip_deflection_rad",
                format!(
                    "must be a finite angle ≥ 0, got {}",
                    self.max_tip_deflection_rad
                ),
            ));
        }
        for (name, bounds) in [
            ("lower_bounds_rad", &self.lower_bounds_rad),
            ("upper_bounds_rad", &self.upper_bounds_rad),
        ] {
            if let Some(v) = bounds {
                if v.len() != links {
                    return Err(InputError::invalid(
                        name,
                        format!("needs one value per link ({links}), got {}", v.len()),
                    ));
                }
                if let Some(i) = v.iter().position(|x| x.is_nan()) {
                    return Err(InputError::invalid(
                        format!("{name}[{i}]"),
                        "must not be NaN",
                    ));
                }
            }
        }
        if let (Some(lo), Some(hi)) = (&self.lower_bounds_rad, &self.upper_bounds_rad) {
            if let Some(i) = (0..links).find(|&i| lo[i] > hi[i]) {
                return Err(InputError::invalid(
                    format!("lower_bounds_rad[{i}]"),
                    format!("lower bound {} exceeds upper bound {}", lo[i], hi[i]),
                ));
            }
        }
        if let Some(a) = &self.adaptive {
            if !(a.q0_rad_per_s.is_finite() && a.q0_rad_per_s > 0.0) {
                return Err(InputError::invalid(
                    "adaptive.q0_rad_per_s",
                    format!("must be a positive finite speed, got {}", a.q0_rad_per_s),
                ));
            }
            if !(a.beta.is_finite() && a.beta >= 0.0) {
                return Err(InputError::invalid(
                    "adaptive.beta",
                    format!("must be finite and ≥ 0, got {}", a.beta),
                ));
            }
        }
        if let Some(lin) = &self.linear {
            if lin.a.len() > MAX_LINEAR_ROWS {
                return Err(InputError::invalid(
                    "linear.a",
                    format!(
                        "has {} rows; at most {MAX_LINEAR_ROWS} are taken",
                        lin.a.len()
                    ),
                ));
            }
            if lin.a.len() != lin.b.len() {
                return Err(InputError::invalid(
                    "linear.b",
                    format!(
                        "has {} values but linear.a has {} rows",
                        lin.b.len(),
                        lin.a.len()
                    ),
                ));
            }
            for (r, row) in lin.a.iter().enumerate() {
                if row.len() != links {
                    return Err(InputError::invalid(
                        format!("linear.a[{r}]"),
                        format!(
                            "needs one coefficient per link ({links}), got {}",
                            row.len()
                        ),
                    ));
                }
                if let Some(c) = row.iter().position(|x| !x.is_finite()) {
                    return Err(InputError::invalid(
                        format!("linear.a[{r}][{c}]"),
                        "must be finite",
                    ));
                }
            }
            if let Some(r) = lin.b.iter().position(|x| !x.is_finite()) {
                return Err(InputError::invalid(
                    format!("linear.b[{r}]"),
                    "must be finite",
                ));
            }
        }
        Ok(())
    }

    /// True when nothing beyond the built-in constraints is asked for, so
    /// the fast path can check a candidate cheaply.
    pub fn has_linear_rows(&self) -> bool {
        self.linear.as_ref().is_some_and(|l| !l.a.is_empty())
    }

    /// Whether shape `theta` bends its tip as far as the bound lets it,
    /// `|d_n| ≥ d_max` to [`AT_BOUND_RAD`]: then the bound, not the tip
    /// alone, chose the shape, and an actuator that curls further was met
    /// by a shape that does not (status `at_max_deflection`).
    pub fn at_max_deflection(&self, theta: &[f64]) -> bool {
        theta.last().is_some_and(|&t| {
            (t - NEUTRAL_ANGLE).abs() >= self.max_tip_deflection_rad - AT_BOUND_RAD
        })
    }
}

/// How close (rad) a shape's tip deflection comes to its bound to count as
/// held there: the solvers satisfy the bound to 1e-10 rad, and a shape
/// held on it sits on it to rounding, where one the tip alone shaped lies
/// off it by the frame's own bend, far more than this.
pub const AT_BOUND_RAD: f64 = 1e-8;

/// One row `cᵀ θ ≤ d` of a [`FrameConstraints`], named by what it bounds
/// (link `i`'s angle, the deflection at joint `i`, the user's row `r`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Row {
    Upper(usize),
    Lower(usize),
    Monotone(usize),
    User(usize),
}

/// The constraint set of one frame: boxes on θ plus rows `C θ ≤ d`.
#[derive(Debug, Clone)]
pub struct FrameConstraints {
    /// Lower bound on each θ_i (may be −∞).
    pub lower: Vec<f64>,
    /// Upper bound on each θ_i (may be +∞).
    pub upper: Vec<f64>,
    /// Bend sign σ used for this frame (+1 counter-clockwise, −1 clockwise).
    pub sign: f64,
    /// Whether the monotone rows `−σ q_i ≤ 0` apply.
    pub monotone: bool,
    /// User rows, `C θ ≤ d`.
    pub rows: Option<(DMatrix<f64>, Vec<f64>)>,
}

impl FrameConstraints {
    /// Assembles the set for one frame.
    ///
    /// `previous` is the solution of the previous frame and `dt_s` the time
    /// since it; both `None` on the first frame.
    pub fn for_frame(
        chain: &Chain,
        options: &ConstraintOptions,
        sign: f64,
        previous: Option<(&[f64], f64)>,
        user_rows: Option<&(DMatrix<f64>, Vec<f64>)>,
    ) -> Self {
        let n = chain.links();
        let mut lower = options
            .lower_bounds_rad
            .clone()
            .unwrap_or_else(|| vec![f64::NEG_INFINITY; n]);
        let mut upper = options
            .upper_bounds_rad
            .clone()
            .unwrap_or_else(|| vec![f64::INFINITY; n]);
        let dmax = options.max_tip_deflection_rad;
        let monotone = options.monotone;
        if options.one_direction || monotone {
            // σ d_i ≥ 0 and σ d_i ≤ d_max on every link: with monotone
            // deflection the tip's bound implies the others, and stating
            // them all makes the box alone bound the problem.
            let (lo, hi) = if sign > 0.0 {
                (NEUTRAL_ANGLE, NEUTRAL_ANGLE + dmax)
            } else {
                (NEUTRAL_ANGLE - dmax, NEUTRAL_ANGLE)
            };
            for i in 0..n {
                lower[i] = lower[i].max(lo);
                upper[i] = upper[i].min(hi);
            }
        } else {
            let i = n - 1;
            lower[i] = lower[i].max(NEUTRAL_ANGLE - dmax);
            upper[i] = upper[i].min(NEUTRAL_ANGLE + dmax);
        }
        if let (Some(adaptive), Some((prev, dt))) = (options.adaptive, previous) {
            let reach = Self::adaptive_reach(chain, &adaptive, dt);
            for i in 0..n {
                lower[i] = lower[i].max(prev[i] - reach[i]);
                upper[i] = upper[i].min(prev[i] + reach[i]);
            }
            // Where they leave no bend the frame's way, they give way (see
            // the module's comment); user rows aside, which the static set
            // was checked against once.
            if !admits_a_bend(&lower, &upper, sign, monotone) {
                return Self::for_frame(chain, options, sign, None, user_rows);
            }
        }
        Self {
            lower,
            upper,
            sign,
            monotone,
            rows: user_rows.cloned(),
        }
    }

    /// The adaptive half-widths `Δ_i` for a time step, exposed so tests and
    /// users can see exactly what was enforced.
    pub fn adaptive_reach(chain: &Chain, adaptive: &AdaptiveBounds, dt_s: f64) -> Vec<f64> {
        let length = chain.length_mm();
        chain
            .cumulative_mm()
            .iter()
            .map(|s| adaptive.q0_rad_per_s * (1.0 + adaptive.beta * s / length) * dt_s)
            .collect()
    }

    /// The largest violation of any constraint by `theta` (0 when feasible),
    /// the bounds the monotone rows imply included (a breach of one of
    /// those is shared among several rows of `as_matrix`; this is
    /// the stricter measure, for admissibility).
    pub fn violation(&self, theta: &[f64]) -> f64 {
        self.worst(theta, Implied::Read).map_or(0.0, |(_, v)| v)
    }

    /// The row of [`Self::as_matrix`] that `theta` breaks most, and by how
    /// much; `None` when it breaks none. The noise-aware fast path adds it
    /// to its working set, which so never holds a row the others imply.
    pub(crate) fn worst_row(&self, theta: &[f64]) -> Option<(Row, f64)> {
        self.worst(theta, Implied::Skipped)
    }

    /// The row `theta` breaks most, and by how much, of every row or of
    /// [`Self::as_matrix`]'s (`implied`).
    fn worst(&self, theta: &[f64], implied: Implied) -> Option<(Row, f64)> {
        let mut worst: Option<(Row, f64)> = None;
        let mut consider = |row: Row, v: f64| {
            if v > worst.map_or(0.0, |(_, w)| w) {
                worst = Some((row, v));
            }
        };
        let mut neutral_side = NeutralSide::new(self);
        for (i, t) in theta.iter().enumerate() {
            let skipped = match implied {
                Implied::Read => None,
                Implied::Skipped => neutral_side.implied(i),
            };
            if skipped != Some(Row::Lower(i)) {
                consider(Row::Lower(i), self.lower[i] - t);
            }
            if skipped != Some(Row::Upper(i)) {
                consider(Row::Upper(i), t - self.upper[i]);
            }
        }
        if self.monotone {
            let mut prev = NEUTRAL_ANGLE;
            for (i, t) in theta.iter().enumerate() {
                consider(Row::Monotone(i), -self.sign * (t - prev));
                prev = *t;
            }
        }
        if let Some((c, d)) = &self.rows {
            for r in 0..c.nrows() {
                let lhs: f64 = (0..c.ncols()).map(|j| c[(r, j)] * theta[j]).sum();
                consider(Row::User(r), lhs - d[r]);
            }
        }
        worst
    }

    /// Row `row` as `cᵀ θ ≤ d`: writes `c` into `normal` (of length n) and
    /// returns `d`.
    pub(crate) fn row(&self, row: Row, normal: &mut [f64]) -> f64 {
        normal.fill(0.0);
        match row {
            Row::Upper(i) => {
                normal[i] = 1.0;
                self.upper[i]
            }
            Row::Lower(i) => {
                normal[i] = -1.0;
                -self.lower[i]
            }
            // −σ (θ_i − θ_{i−1}) ≤ 0, with θ_0 = π/2 fixed.
            Row::Monotone(0) => {
                normal[0] = -self.sign;
                -self.sign * NEUTRAL_ANGLE
            }
            Row::Monotone(i) => {
                normal[i] = -self.sign;
                normal[i - 1] = self.sign;
                0.0
            }
            Row::User(r) => {
                let (c, d) = self
                    .rows
                    .as_ref()
                    .expect("a user row of a set with user rows");
                for (n, v) in normal.iter_mut().zip(c.row(r).iter()) {
                    *n = *v;
                }
                d[r]
            }
        }
    }

    /// Whether any shape satisfies the set. Boxes with the monotone rows
    /// are decided exactly by a greedy pass (each angle as close to its
    /// predecessor as its box allows); user rows need a feasibility LP.
    pub fn is_feasible(&self) -> bool {
        if self.rows.is_some() {
            if (0..self.lower.len()).any(|i| self.lower[i] > self.upper[i]) {
                return false;
            }
            let (rows, rhs) = self.as_rows();
            return super::qp::feasible(self.lower.len(), &rows, &rhs);
        }
        admits_a_bend(&self.lower, &self.upper, self.sign, self.monotone)
    }

    /// Every constraint as dense rows `C θ ≤ d` (boxes included, infinite
    /// bounds dropped), the form the QP solver takes: the rows of
    /// `as_matrix`.
    pub fn as_rows(&self) -> (Vec<Vec<f64>>, Vec<f64>) {
        let (c, d) = self.as_matrix();
        (
            c.row_iter().map(|r| r.iter().copied().collect()).collect(),
            d,
        )
    }
}

impl FrameConstraints {
    /// Every constraint as one matrix `C` and its right-hand sides `d`
    /// (`C θ ≤ d`; boxes included, infinite bounds dropped), the form the
    /// dual active-set QPs take: upper and lower bounds link by link, the
    /// monotone rows, the user's rows, each written by [`Self::row`], so
    /// that the QPs and the noise-aware fast path read the same rows.
    pub(crate) fn as_matrix(&self) -> (DMatrix<f64>, Vec<f64>) {
        let n = self.lower.len();
        let rows: Vec<Row> = self.rows().collect();
        let mut c = DMatrix::zeros(rows.len(), n);
        let mut rhs = Vec::with_capacity(rows.len());
        let mut normal = vec![0.0; n];
        for (k, row) in rows.into_iter().enumerate() {
            rhs.push(self.row(row, &mut normal));
            c.row_mut(k).copy_from_slice(&normal);
        }
        (c, rhs)
    }

    /// The normals of the rows of [`Self::as_matrix`] that `theta` holds
    /// with equality (slack at most `tolerance` times the row's normal
    /// plus its right-hand side), as the columns of an `n × q` matrix: the
    /// binding part of `C`, transposed.
    pub(crate) fn binding_normals(&self, theta: &[f64], tolerance: f64) -> DMatrix<f64> {
        let n = self.lower.len();
        let mut normal = vec![0.0; n];
        let mut columns = Vec::new();
        for row in self.rows() {
            let d = self.row(row, &mut normal);
            let norm = super::dot(&normal, &normal).sqrt();
            let slack = d - super::dot(&normal, theta);
            if norm > 0.0 && slack <= tolerance * (norm + d.abs()) {
                columns.extend_from_slice(&normal);
            }
        }
        DMatrix::from_vec(n, columns.len() / n, columns)
    }

    /// Every row of the set, in [`Self::as_matrix`]'s order: upper and
    /// lower bounds link by link (infinite ones left out, and those the
    /// monotone rows imply: [`NeutralSide`]), the monotone rows, the
    /// user's rows.
    fn rows(&self) -> impl Iterator<Item = Row> + '_ {
        let n = self.lower.len();
        let mut neutral_side = NeutralSide::new(self);
        let bounds = (0..n).flat_map(move |i| {
            let implied = neutral_side.implied(i);
            let kept =
                |row: Row, bound: f64| (bound.is_finite() && implied != Some(row)).then_some(row);
            let upper = kept(Row::Upper(i), self.upper[i]);
            upper.into_iter().chain(kept(Row::Lower(i), self.lower[i]))
        });
        let monotone = (0..if self.monotone { n } else { 0 }).map(Row::Monotone);
        let user = (0..self.rows.as_ref().map_or(0, |(c, _)| c.nrows())).map(Row::User);
        bounds.chain(monotone).chain(user)
    }

    /// The admissible shape nearest `theta` (least squares in θ): one
    /// convex, well-conditioned QP. `None` if it fails.
    pub(crate) fn nearest(&self, theta: &[f64]) -> Option<DVector<f64>> {
        let n = theta.len();
        let (c, d) = self.as_matrix();
        let q = -DVector::from_column_slice(theta);
        let none = DMatrix::zeros(0, n);
        match active_set::solve(&DMatrix::identity(n, n), &q, (&none, &[]), (&c, &d), &[]) {
            Dense::Solved { x, .. } => Some(x),
            _ => None,
        }
    }
}

/// Which bounds on the neutral side (the upper ones bending clockwise, the
/// lower ones counter-clockwise) the monotone rows make redundant, link by
/// link from the clamp. Bending clockwise (σ = −1) they chain every angle to
/// those before it, `θ_i ≤ θ_{i−1} ≤ … ≤ θ_0 = π/2`, so `θ_i ≤ u_i` is
/// implied wherever `u_i` is no tighter than `π/2` and every earlier
/// link's bound (counter-clockwise the same for the lower bounds). The
/// one-direction box puts such a bound at `π/2` on every link: where a
/// stretch of the chain lies at neutral, each `Upper(i)` was then the
/// sum of `Monotone(i)` and `Upper(i − 1)`, every QP's active set held
/// dependent rows, and the dual active-set method spent its adds and
/// drops on them (a noisy taper frame's quick SQP, 2.8 M instructions
/// for ten QPs). Leaving the implied rows out keeps the admissible set
/// exactly as it is.
struct NeutralSide<'a> {
    set: &'a FrameConstraints,
    /// The tightest bound on the neutral side of the links so far, π/2
    /// (the clamp's direction) included.
    tightest: f64,
}

impl<'a> NeutralSide<'a> {
    fn new(set: &'a FrameConstraints) -> Self {
        Self {
            set,
            tightest: NEUTRAL_ANGLE,
        }
    }

    /// Link `i`'s bound on the neutral side, when the monotone rows imply
    /// it; call it for each link in turn.
    fn implied(&mut self, i: usize) -> Option<Row> {
        let set = self.set;
        if !set.monotone {
            return None;
        }
        if set.sign < 0.0 {
            let implied = set.upper[i] >= self.tightest;
            self.tightest = self.tightest.min(set.upper[i]);
            implied.then_some(Row::Upper(i))
        } else {
            let implied = set.lower[i] <= self.tightest;
            self.tightest = self.tightest.max(set.lower[i]);
            implied.then_some(Row::Lower(i))
        }
    }
}

/// Whether [`FrameConstraints::worst`] reads the bounds the monotone rows
/// imply ([`NeutralSide`]) or skips them, as [`FrameConstraints::as_matrix`]
/// does.
#[derive(Clone, Copy)]
enum Implied {
    Read,
    Skipped,
}

/// The user's rows as a matrix, built once per track.
pub fn user_rows(options: &ConstraintOptions) -> Option<(DMatrix<f64>, Vec<f64>)> {
    let lin = options.linear.as_ref().filter(|l| !l.a.is_empty())?;
    let n = lin.a[0].len();
    let c = DMatrix::from_fn(lin.a.len(), n, |r, j| lin.a[r][j]);
    Some((c, lin.b.clone()))
}

/// Whether some shape satisfies the boxes `lower ≤ θ ≤ upper` with the
/// monotone rows for bend sign `sign` (when `monotone`): exactly, by a
/// greedy pass that keeps each angle as close to its predecessor as its
/// box allows.
fn admits_a_bend(lower: &[f64], upper: &[f64], sign: f64, monotone: bool) -> bool {
    let mut bounds = lower.iter().zip(upper);
    if !monotone {
        return bounds.all(|(l, u)| l <= u);
    }
    // σ (θ_i − θ_{i−1}) ≥ 0: move as little as possible from θ_{i−1}
    // (which also finds an empty box).
    let mut theta = NEUTRAL_ANGLE;
    if sign > 0.0 {
        bounds.all(|(&l, &u)| {
            theta = theta.max(l);
            theta <= u
        })
    } else {
        bounds.all(|(&l, &u)| {
            theta = theta.min(u);
            theta >= l
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set(lower: f64, upper: f64, sign: f64) -> FrameConstraints {
        let chain = Chain::uniform(4, 20.0).unwrap();
        let options = ConstraintOptions {
            lower_bounds_rad: Some(vec![lower; 4]),
            upper_bounds_rad: Some(vec![upper; 4]),
            ..ConstraintOptions::default()
        };
        FrameConstraints::for_frame(&chain, &options, sign, None, None)
    }

    #[test]
    fn feasibility_of_boxes_with_monotone_rows_is_exact() {
        // Angles above neutral exclude a clockwise bend, not a
        // counter-clockwise one.
        assert!(!set(1.7, 2.0, -1.0).is_feasible());
        assert!(set(1.7, 2.0, 1.0).is_feasible());
        // A box around neutral admits the straight chain either way.
        assert!(set(1.0, 2.0, -1.0).is_feasible());
        assert!(set(1.0, 2.0, 1.0).is_feasible());
        // An empty box is infeasible whatever the rows.
        assert!(!set(2.0, 1.0, 1.0).is_feasible());
    }

    #[test]
    fn adaptive_bounds_give_way_only_where_they_leave_no_bend() {
        let chain = Chain::uniform(4, 20.0).unwrap();
        let options = ConstraintOptions::default();
        let fixed = FrameConstraints::for_frame(&chain, &options, -1.0, None, None);
        // Bent clockwise 0.1 rad a link: a clockwise frame 0.5 s later is
        // bounded about it.
        let bent = [1.47, 1.37, 1.27, 1.17];
        let near = FrameConstraints::for_frame(&chain, &options, -1.0, Some((&bent, 0.5)), None);
        assert!(near.is_feasible());
        assert!(near.lower[0] > fixed.lower[0] && near.lower[3] > fixed.lower[3]);
        // Bent counter-clockwise 0.7 rad a link, the second link further
        // past neutral than it may turn in 0.5 s (1 rad; 0.75-1.5 rad from
        // clamp to tip): no clockwise shape is within reach, so the frame
        // has the fixed constraints alone.
        let other_side = [2.27, 2.97, 3.67, 4.37];
        let far =
            FrameConstraints::for_frame(&chain, &options, -1.0, Some((&other_side, 0.5)), None);
        assert_eq!(
            (far.lower, far.upper),
            (fixed.lower.clone(), fixed.upper.clone())
        );
        // Bent counter-clockwise just within reach: the bounds hold.
        let within = [1.9, 2.1, 2.3, 2.5];
        let held = FrameConstraints::for_frame(&chain, &options, -1.0, Some((&within, 0.5)), None);
        assert!(held.is_feasible() && held.lower[3] > fixed.lower[3]);
    }

    #[test]
    fn only_a_tip_link_on_its_bound_is_at_max_deflection() {
        let options = ConstraintOptions {
            max_tip_deflection_rad: 1.0,
            ..ConstraintOptions::default()
        };
        let bent = |d: f64| {
            [
                NEUTRAL_ANGLE,
                NEUTRAL_ANGLE,
                NEUTRAL_ANGLE + d / 2.0,
                NEUTRAL_ANGLE + d,
            ]
        };
        // Either way, on the bound to rounding; not short of it by a
        // frame's own bend, nor where only an inner link is bent that far.
        for sign in [1.0, -1.0] {
            assert!(options.at_max_deflection(&bent(sign * 1.0)));
            assert!(options.at_max_deflection(&bent(sign * (1.0 - 1e-12))));
            assert!(!options.at_max_deflection(&bent(sign * 0.999)));
        }
        assert!(!options.at_max_deflection(&[NEUTRAL_ANGLE + 1.0, NEUTRAL_ANGLE + 0.5]));
        assert!(!options.at_max_deflection(&[]));
    }

    #[test]
    fn violation_measures_each_kind_of_constraint() {
        let s = set(0.0, 3.0, -1.0);
        // Clockwise box: π/2 − π ≤ θ ≤ π/2, and θ non-increasing.
        assert_eq!(s.violation(&[1.5, 1.4, 1.3, 1.2]), 0.0);
        assert!((s.violation(&[1.5, 1.6, 1.3, 1.2]) - 0.1).abs() < 1e-12);
        assert!((s.violation(&[1.7, 1.6, 1.5, 1.4]) - (1.7 - NEUTRAL_ANGLE)).abs() < 1e-12);
    }

    #[test]
    fn the_matrix_form_breaks_a_row_exactly_where_worst_row_says() {
        let chain = Chain::uniform(4, 20.0).unwrap();
        let user = (
            DMatrix::from_row_slice(2, 4, &[1.0, 0.0, 0.0, -1.0, 0.0, 2.0, 3.0, 0.0]),
            vec![0.25, 4.0],
        );
        // Rows, bending clockwise: 4 lower bounds (the default
        // one-direction bound makes every one finite), no upper ones (the
        // box's π/2 on each link is implied by the monotone rows), 4
        // monotone rows, 2 of the user's; with an upper bound below π/2 on
        // the second link, that bound and the third's, tighter still, are
        // rows; then without the physical constraints: no monotone rows,
        // every upper bound a row, and the first link's lower bound
        // infinite, so dropped.
        let mut seed = 0x2545_f491_4f6c_dd1d_u64;
        let mut uniform = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let cases = [
            (true, vec![2.0; 4], 10),
            (true, vec![2.0, 1.2, 1.1, 1.15], 12),
            (false, vec![2.0; 4], 9),
        ];
        for (monotone, upper, count) in cases {
            let options = ConstraintOptions {
                lower_bounds_rad: Some(vec![f64::NEG_INFINITY, 0.5, 0.5, 0.5]),
                upper_bounds_rad: Some(upper),
                monotone,
                one_direction: monotone,
                ..ConstraintOptions::default()
            };
            let set = FrameConstraints::for_frame(&chain, &options, -1.0, None, Some(&user));
            let (c, d) = set.as_matrix();
            assert_eq!((c.nrows(), c.ncols(), d.len()), (count, 4, count));
            for _ in 0..400 {
                let theta: Vec<f64> = (0..4).map(|_| 0.3 + 2.0 * uniform()).collect();
                let breach = (&c * DVector::from_column_slice(&theta))
                    .iter()
                    .zip(&d)
                    .fold(0.0_f64, |w, (l, r)| w.max(l - r));
                // `violation` reads every row, the implied bounds too: it
                // is zero exactly where `C θ ≤ d` holds, and never below
                // the matrix's breach (an implied bound's breach is the
                // sum of at most n of the matrix's).
                let violation = set.violation(&theta);
                assert_eq!(violation == 0.0, breach == 0.0, "{theta:?}");
                assert!(violation >= breach - 1e-12, "{theta:?}");
                assert!(violation <= 4.0 * breach + 1e-12, "{theta:?}");
                // `worst_row` names a row of `C θ ≤ d` that `row` writes
                // out, broken by exactly the matrix's breach.
                if let Some((row, v)) = set.worst_row(&theta) {
                    assert!(
                        (v - breach).abs() < 1e-12,
                        "{theta:?}: {v} against {breach}"
                    );
                    let mut normal = vec![0.0; 4];
                    let rhs = set.row(row, &mut normal);
                    let lhs: f64 = normal.iter().zip(&theta).map(|(a, b)| a * b).sum();
                    assert!((lhs - rhs - v).abs() < 1e-12, "{row:?}");
                    assert!((0..c.nrows()).any(|r| {
                        d[r] == rhs && c.row(r).iter().zip(&normal).all(|(a, b)| a == b)
                    }));
                } else {
                    assert_eq!(breach, 0.0);
                }
            }
            let (rows, rhs) = set.as_rows();
            assert_eq!((rows.len(), rhs), (count, d));
        }
    }
}
