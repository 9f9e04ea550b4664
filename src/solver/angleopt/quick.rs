//! Per-frame AngleOPT's quick SQP: Newton's method on the optimality
//! conditions with full steps, each subproblem a small QP for the dual
//! active-set method (`solver::active_set`). It takes the frames the two
//! fast paths hand over: a candidate that breaks a row with an exact tip,
//! a noise-aware frame whose Newton steps do not settle, and the elastic
//! steps of a tip that no admissible shape reaches.

use nalgebra::{DMatrix, DVector};

use super::{
    along_link, next_step_only_confirms, AngleOpt, Finish, SqpOutcome, SqpState,
    ELASTIC_SETTLED_STEP, QUICK_FLOOR_STEP, QUICK_ITERATIONS, QUICK_SLACK, QUICK_STEP_TOLERANCE,
};
use crate::kinematics::Point;
use crate::solver::active_set::{self, Dense};
use crate::solver::constraints::FrameConstraints;
use crate::solver::REACHED_MM;

/// Sides of the polygon that stands for the tip's disc of radius τ in the
/// quick SQP's subproblems (at most 2 % wider than the disc).
const BALL_SIDES: usize = 16;
/// The elastic step's weight on the tip distance, relative to E's scale:
/// the tip condition dominates by this factor, so the tip comes closest
/// first and E only chooses among shapes that tie.
const ELASTIC_WEIGHT: f64 = 1e4;

impl AngleOpt {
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
    /// on an admissible shape within [`QUICK_ITERATIONS`](super::QUICK_ITERATIONS), or an elastic
    /// answer breaks a row by more than a projection should mend.
    pub(super) fn quick_sqp(
        &self,
        target: Point,
        start: &[f64],
        set: &FrameConstraints,
        finish: Finish,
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
        let mut stall_retried = false;
        // Whether θ satisfies the linear constraints (to QUICK_SLACK).
        let mut admissible = set.violation(start) <= QUICK_SLACK;
        for iterations in 1..=QUICK_ITERATIONS {
            let binding_before = sorted(&binding);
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
            if finish == Finish::FirstAdmissible && admissible && !elastic {
                return Some(self.outcome(theta, target, SqpState::Converged, iterations));
            }
            // Steps end at the subproblems' precision; where the tip's
            // weight dwarfs E (elastic steps, a large multiplier of the
            // disc) their last digits are noise, and they end once they
            // stop shrinking below 1e-9 rad.
            let step = delta.amax();
            let shrinking = step < 0.5 * last_step;
            let floor = step <= QUICK_FLOOR_STEP && !shrinking;
            // Or when the next step would only confirm it.
            let confirmed = !elastic
                && binding_before == sorted(&binding)
                && next_step_only_confirms(step, last_step);
            last_step = step;
            let tolerance = if elastic || floor {
                QUICK_FLOOR_STEP
            } else {
                QUICK_STEP_TOLERANCE
            };
            if (step <= tolerance || confirmed) && admissible {
                return Some(self.outcome(theta, target, SqpState::Converged, iterations));
            }
            // Elastic steps against an unreachable tip settle at the
            // closest tip long before their last digits do (E, weighted
            // 1e-4 against the tip, only chooses among near-ties): once the
            // tip distance stops changing, the shape is polished onto the
            // rows by a well-conditioned projection, which moves it by
            // the breach (≤ 1e-7 rad) and is the answer. So are elastic
            // and disc steps that stop shrinking at that size: the tip's
            // weight dwarfing E (elastic steps; a disc multiplier where the
            // constraints barely let the tip onto the rim) leaves their
            // last digits, and the tip's last nanometres, to rounding. (An
            // elastic step that leaves a row broken by ~1e-9 rad moves the
            // tip distance at first order, so such steps need not keep it
            // steady: on a noisy 30 fps track near neutral, frames held off
            // their tips by the adaptive bounds had settled in 5 steps and
            // then jittered at 1e-9 to 1e-8 rad to the 30-step limit.)
            let miss = r.norm();
            let small = step <= ELASTIC_SETTLED_STEP;
            let steady = (miss - last_miss).abs() <= 1e-12 * self.chain.length_mm();
            let settled = small && ((elastic && steady) || ((elastic || tau > 0.0) && !shrinking));
            // An admissible elastic iterate whose miss stopped halving (or
            // grew, as where the first elastic step leaves a candidate that
            // met the tip to mend its rows) may be crawling: the tip
            // weighted 10⁴ above E, Gauss-Newton without the tip's own
            // curvature leaves and regains the tip's level set every step
            // while E falls slowly along it. Try the equalities once from
            // there; where they are infeasible the step is elastic anyway.
            // (On the noisy taper example's third frame, after two beyond
            // reach, the crawl had been 22 elastic steps at a miss of
            // 1e-4 mm before the equalities held again, and the frame half
            // of the track's instructions; from the first admissible iterate
            // they hold at once, and it takes 9 steps. On the noisy 9,000
            // frames, 104 frames the crawl had left 1e-5 to 1.3e-4 mm short,
            // `unreachable`, now meet their tips.)
            let stalled = elastic && tau == 0.0 && admissible && miss > 0.5 * last_miss;
            last_miss = miss;
            if stalled && !stall_retried && !settled {
                elastic = false;
                stall_retried = true;
                continue;
            }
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
        // Out of steps while elastic, at steps of the answer's last digits:
        // against an unreachable tip an ill-conditioned subproblem (its tip
        // weight W dwarfs E) leaves the tip distance jittering by ~1e-9 mm
        // from step to step, never steady by the test above, and a row
        // broken by 1e-10 to 4e-9 rad. The shape is settled all the same:
        // polish it as a settled one rather than hand it to the
        // trust-region SQP (on a noisy 9,000-frame track, 70-90 frames and
        // half of the solve's instructions).
        if elastic && last_step <= ELASTIC_SETTLED_STEP {
            let polished = project(theta.as_slice(), set)?;
            return Some(self.outcome(polished, target, SqpState::Converged, QUICK_ITERATIONS));
        }
        None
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

/// `rows` in increasing order: a QP's binding rows as a set.
fn sorted(rows: &[usize]) -> Vec<usize> {
    let mut rows = rows.to_vec();
    rows.sort_unstable();
    rows
}
