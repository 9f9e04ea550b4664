//! The linear-curvature family of shapes, `κ(s) = a + b·s/L`.
//!
//! It is the zero set of AngleOPT's smoothness term and contains the
//! constant-curvature arc (`b = 0`), so both AngleOPT's fast path and the
//! constant-curvature baseline are root finds in its two parameters.

use nalgebra::{Matrix2, Vector2};

use crate::kinematics::{arc_turn_rad, Chain, Heading, Point, NEUTRAL_ANGLE};
use crate::solver::halved_until_closer;

/// The linear-curvature family `κ(s) = a + b s / L`, written as
/// `θ_i = π/2 + a·A_i + b·B_i`.
#[derive(Debug, Clone)]
pub(crate) struct CurvatureFamily {
    along_a: Vec<f64>,
    along_b: Vec<f64>,
}

impl CurvatureFamily {
    pub(crate) fn new(chain: &Chain) -> Self {
        let arms = chain.joint_arms_mm();
        let length = chain.length_mm();
        let (mut sa, mut sb) = (0.0, 0.0);
        let mut along_a = Vec::with_capacity(arms.len());
        let mut along_b = Vec::with_capacity(arms.len());
        for (j, m) in arms.iter().enumerate() {
            sa += m;
            sb += m * chain.joint_arc_mm(j) / length;
            along_a.push(sa);
            along_b.push(sb);
        }
        Self { along_a, along_b }
    }

    pub(crate) fn angles_into(&self, p: Vector2<f64>, theta: &mut [f64]) {
        for (i, t) in theta.iter_mut().enumerate() {
            *t = NEUTRAL_ANGLE + p.x * self.along_a[i] + p.y * self.along_b[i];
        }
    }

    /// Tip and `∂tip/∂(a, b)`.
    pub(crate) fn tip_and_jacobian(&self, chain: &Chain, p: Vector2<f64>) -> (Point, Matrix2<f64>) {
        let (mut x, mut y) = (0.0, 0.0);
        let mut m = Matrix2::zeros();
        let mut heading = Heading::neutral();
        for (i, l) in chain.lengths_mm().iter().enumerate() {
            let t = NEUTRAL_ANGLE + p.x * self.along_a[i] + p.y * self.along_b[i];
            let (s, c) = heading.to(t);
            x += l * c;
            y += l * s;
            let (ja, jb) = (self.along_a[i], self.along_b[i]);
            m[(0, 0)] -= l * s * ja;
            m[(0, 1)] -= l * s * jb;
            m[(1, 0)] += l * c * ja;
            m[(1, 1)] += l * c * jb;
        }
        (Point::new(x, y), m)
    }

    /// The family member whose tip is `target`, by damped Newton from
    /// `start`; `None` when it does not get there.
    pub(crate) fn reach(
        &self,
        chain: &Chain,
        target: Point,
        start: Vector2<f64>,
        max_iterations: u32,
    ) -> Option<(Vector2<f64>, u32)> {
        let tol = 1e-12 * chain.length_mm();
        let mut p = start;
        let (tip, mut m) = self.tip_and_jacobian(chain, p);
        let mut r = target - tip;
        for it in 0..max_iterations {
            if r.norm() <= tol {
                return Some((p, it));
            }
            // Levenberg-Marquardt with a vanishing damping: Newton where M
            // is well conditioned, a gradient step near the singular
            // straight chain.
            let mtm = m.transpose() * m;
            let damping = 1e-12 * mtm.trace().max(1e-300);
            let step = (mtm + Matrix2::identity() * damping)
                .lu()
                .solve(&(m.transpose() * r))?;
            ((p, m), r) = halved_until_closer(r.norm(), 1e-6, |scale| {
                let trial = p + step * scale;
                let (tip, jacobian) = self.tip_and_jacobian(chain, trial);
                ((trial, jacobian), target - tip)
            })?;
        }
        (r.norm() <= tol).then_some((p, max_iterations))
    }

    /// The constant-curvature member whose chord points at the target: a
    /// good, non-singular start.
    pub(crate) fn arc_start(chain: &Chain, target: Point) -> Vector2<f64> {
        Vector2::new(arc_turn_rad(target) / chain.length_mm(), 0.0)
    }
}
