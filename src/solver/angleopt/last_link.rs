//! Per-frame AngleOPT's fast path for a tip that lies within the chain's
//! length but beyond every admissible shape: the chain straight along the
//! neutral axis with only its last link turned, when that shape provably
//! has the closest tip.
//!
//! Why such tips are common: a noisy tip near the neutral pose often lies
//! a few hundredths of a millimetre *below* the straight chain's tip and
//! only a little to one side. Bending one way, with a monotone deflection,
//! no shape reaches it: for a sideways offset `x` the tip drops furthest
//! when all the turn is put into the last link (to second order the drop
//! is `Σ l_i d_i² / 2` for deflections `d_i` with `Σ l_i d_i = x`, a convex
//! function whose maximum over the non-decreasing, one-signed `d` lies at
//! a vertex, and the vertex with the shortest turned tail is the last link
//! alone). So near the straight pose, where that expansion holds, a
//! target inside the circle the last link's tip sweeps about its joint is
//! out of reach, and the closest tip is on that circle; the certificate
//! below checks the shape frame by frame rather than trusting the
//! expansion.
//!
//! The quick SQP finds that shape too, but with elastic steps, a
//! Gauss-Newton iteration that sees the tip's distance only to first order
//! while the shape has to move at second order (concentrate its turn at the
//! tip): on the noisy sine-glitch example one such frame took 26 steps and
//! 3.3 M instructions (a fifth of the track's per-frame solve). Here the
//! shape is written down and then *certified* as a strict local minimiser
//! of the tip distance under the frame's constraints, by the optimality
//! conditions themselves (see [`certify`]); a shape the certificate does
//! not hold for (another constraint set, a target reachable by a shape the
//! rows allow) goes on to the quick SQP as before.

use nalgebra::DMatrix;

use super::{along_link, AngleOpt, FAST_PATH_SLACK};
use crate::kinematics::{heading_rad, Chain, Point, NEUTRAL_ANGLE};
use crate::solver::cholesky::Cholesky;
use crate::solver::constraints::FrameConstraints;
use crate::solver::REACHED_MM;

/// A row binds when its slack is below this, relative to its normal and
/// right-hand side (the candidate's rows bind exactly: its angles are the
/// neutral one, its differences zero).
const BINDING: f64 = 1e-12;
/// The certificate's relative tolerance: on rounding (the gradient's part
/// outside the binding rows' span, a dependent row) and on strictness (a
/// multiplier, the reduced curvature, that must be clearly positive).
const CERTAIN: f64 = 1e-9;

impl AngleOpt {
    /// The shape straight along the neutral axis up to the last joint, the
    /// last link turned towards `target`, when `target` lies inside the
    /// circle that link's tip sweeps (so no shape bent one way with a
    /// monotone deflection reaches it), the shape satisfies `set`, and
    /// [`certify`] holds: then it is the admissible shape whose tip is
    /// closest, the frame's answer with status `unreachable`. `None`
    /// otherwise (the quick SQP takes the frame).
    pub(super) fn last_link_turned(
        &self,
        target: Point,
        set: &FrameConstraints,
    ) -> Option<Vec<f64>> {
        let n = self.chain.links();
        let last = self.chain.lengths_mm()[n - 1];
        let axis = Point::new(NEUTRAL_ANGLE.cos(), NEUTRAL_ANGLE.sin());
        let joint = axis * (self.chain.length_mm() - last);
        let arm = target - joint;
        // Inside the circle, by more than a reached tip's distance; and not
        // at its centre, where every turn of the link ties.
        let inside = arm.norm();
        if !(inside < last - REACHED_MM && inside > 1e-9 * last) {
            return None;
        }
        let mut theta = vec![NEUTRAL_ANGLE; n];
        theta[n - 1] = heading_rad(arm);
        if set.violation(&theta) > FAST_PATH_SLACK {
            return None;
        }
        certify(&self.chain, &theta, target, set).then_some(theta)
    }
}

/// Whether `theta`, admissible under `set`, is a strict local minimiser of
/// the tip distance `f(θ) = ½ ‖tip(θ) − X‖²` subject to `C θ ≤ d`: the
/// second-order sufficient conditions with strict complementarity.
///
/// - First order: `∇f + C_Aᵀ ν = 0` with every `ν > 0` on the binding rows
///   `A` (independent), solved by a QR factorisation of `C_Aᵀ`;
/// - second order: `∇²f = JᵀJ + diag(l_i (X − tip)·(cos θ_i, sin θ_i))`
///   (the tip is a sum of links, so its second derivatives are diagonal)
///   positive definite on the binding rows' null space, which the same
///   factorisation spans (the last `n − |A|` columns of its whole
///   orthogonal factor `Q` are orthogonal to every binding normal).
///
/// With all multipliers positive, every admissible direction that leaves a
/// binding row raises `f` at first order, and along the rest `f` curves
/// up: no admissible shape near `theta` has a closer tip.
fn certify(chain: &Chain, theta: &[f64], target: Point, set: &FrameConstraints) -> bool {
    let n = theta.len();
    let mut jacobian = DMatrix::zeros(2, n);
    let tip = chain.tip_and_jacobian_into(theta, &mut jacobian);
    let gradient = jacobian.transpose() * (tip - target);
    let scale = gradient.norm();
    if scale.is_nan() || scale <= 0.0 {
        return false;
    }
    let normals = set.binding_normals(theta, BINDING);
    // With ∇f ≠ 0, a shape no row binds is not stationary.
    let q = normals.ncols();
    if q == 0 || q > n {
        return false;
    }
    let norms: Vec<f64> = normals.column_iter().map(|c| c.norm()).collect();
    let qr = normals.qr();
    let r = qr.r();
    // Independent rows: each keeps a clear part of its norm outside the
    // span of the ones before it.
    if (0..q).any(|k| r[(k, k)].abs() <= CERTAIN * norms[k]) {
        return false;
    }
    // Qᵀ ∇f (Q the whole orthogonal factor): its first q entries give ν
    // by R ν = −(Qᵀ ∇f)₁..q, the rest are ∇f's part outside the span.
    let mut projected = gradient;
    qr.q_tr_mul(&mut projected);
    if projected.rows(q, n - q).norm() > CERTAIN * scale {
        return false;
    }
    let mut multipliers = -projected.rows(0, q).into_owned();
    if !r.solve_upper_triangular_mut(&mut multipliers) {
        return false;
    }
    if multipliers
        .iter()
        .zip(&norms)
        .any(|(nu, norm)| nu.is_nan() || nu * norm <= CERTAIN * scale)
    {
        return false;
    }
    if q == n {
        return true;
    }
    // The rows of Qᵀ past the q-th span the binding rows' null space.
    let mut transposed = DMatrix::identity(n, n);
    qr.q_tr_mul(&mut transposed);
    let null = transposed.rows(q, n - q).transpose();
    let mut hessian = jacobian.transpose() * &jacobian;
    for i in 0..n {
        hessian[(i, i)] += along_link(&jacobian, i, target - tip);
    }
    let mut reduced = null.transpose() * &hessian * &null;
    let margin = CERTAIN * hessian.trace().abs();
    for i in 0..n - q {
        reduced[(i, i)] -= margin;
    }
    Cholesky::new(&reduced).is_some()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solver::angleopt::tests::max_apart;
    use crate::solver::angleopt::AngleOptOptions;
    use crate::solver::FrameStatus;

    /// Tips just below the straight chain's and a little to one side (two
    /// of them the noisy sine-glitch example's frames 125 and 62): the
    /// last link turned alone is the answer, its tip the point of the last
    /// link's circle nearest the target (in closed form), and the
    /// trust-region SQP (the general path, no fast paths) finds the same
    /// shape and comes no closer.
    #[test]
    fn a_tip_inside_the_last_links_circle_is_answered_by_turning_that_link() {
        let chain = Chain::uniform(16, 20.0).unwrap();
        let general = AngleOptOptions {
            fast_path: false,
            ..AngleOptOptions::default()
        };
        for target in [
            Point::new(0.039569, 19.955636),
            Point::new(-0.062765, 19.997374),
            Point::new(0.2, 19.9),
        ] {
            let fast = AngleOpt::new(&chain, &AngleOptOptions::default()).unwrap();
            let set = fast.constraints_for(0.0, target);
            let theta = fast
                .last_link_turned(target, &set)
                .expect("certified shape");
            let joint = Point::new(0.0, 20.0 - 1.25);
            let nearest = joint + (target - joint) * (1.25 / (target - joint).norm());
            assert!((chain.tip(&theta) - nearest).norm() < 1e-12);
            let mut slow = AngleOpt::new(&chain, &general).unwrap();
            let sol = slow.solve_frame(0.0, target);
            assert_eq!(sol.status, FrameStatus::Unreachable);
            let apart = max_apart(&sol.angles, &theta);
            // The general path weighs E against the tip by a large finite
            // factor, which leaves its shape up to 1.0e-5 rad from the
            // exact one here (at the 0.2 mm offset), and its tip no closer.
            assert!(
                apart < 1e-4,
                "{target:?}: {apart} rad from the general path"
            );
            assert!(sol.residual_mm >= (chain.tip(&theta) - target).norm() - 1e-9);
        }
    }

    /// Where the rows would let some shape reach the target (no monotone
    /// deflection, no one-way bend) the certificate does not hold, and
    /// where a bound forbids the turn the shape is not admissible: either
    /// way the frame is left to the quick SQP.
    #[test]
    fn without_the_rows_that_make_it_closest_the_shape_is_not_taken() {
        let chain = Chain::uniform(16, 20.0).unwrap();
        let target = Point::new(0.039569, 19.955636);
        let mut free = AngleOptOptions::default();
        free.constraints.monotone = false;
        free.constraints.one_direction = false;
        let solver = AngleOpt::new(&chain, &free).unwrap();
        let set = solver.constraints_for(0.0, target);
        assert!(solver.last_link_turned(target, &set).is_none());
        let mut solver = AngleOpt::new(&chain, &free).unwrap();
        assert_eq!(solver.solve_frame(0.0, target).status, FrameStatus::Ok);

        let mut bounded = AngleOptOptions::default();
        let mut lower = vec![-10.0; 16];
        lower[15] = NEUTRAL_ANGLE - 0.01;
        bounded.constraints.lower_bounds_rad = Some(lower);
        let solver = AngleOpt::new(&chain, &bounded).unwrap();
        let set = solver.constraints_for(0.0, target);
        assert!(solver.last_link_turned(target, &set).is_none());
    }
}
