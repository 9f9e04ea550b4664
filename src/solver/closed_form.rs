//! Closed-form and one-parameter baselines: the analytic two-link solution
//! and the constant-curvature arc.

use std::f64::consts::{FRAC_PI_2, PI};

use nalgebra::Vector2;

use super::family::CurvatureFamily;
use super::{FrameSolution, FrameStatus, REACHED_MM};
use crate::kinematics::{Chain, Point};

/// The closed-form two-link solution (paper eqs. 13-15):
///
/// ```text
/// cos q_2 = (X² + Y² − l_1² − l_2²) / (2 l_1 l_2)
/// θ_1 = atan2(Y, X) − atan2(l_2 sin q_2, l_1 + l_2 cos q_2)
/// θ_2 = θ_1 + q_2
/// ```
///
/// The elbow branch is the one that bends the way the tip went: `q_2 ≤ 0`
/// for a tip on the +x side (clockwise), `q_2 ≥ 0` on the −x side, so the
/// deflection grows from base to tip. A target out of reach gets the
/// closest pose (stretched towards it, or folded) and `unreachable`.
///
/// The caller guarantees `chain.links() == 2` ([`super::SolveOptions::validate`]).
pub fn analytic2(chain: &Chain, target: Point) -> FrameSolution {
    let (l1, l2) = (chain.lengths_mm()[0], chain.lengths_mm()[1]);
    let c2 = (target.norm_squared() - l1 * l1 - l2 * l2) / (2.0 * l1 * l2);
    let reachable = (-1.0..=1.0).contains(&c2);
    let elbow = if target.x < 0.0 { 1.0 } else { -1.0 };
    let q2 = elbow * c2.clamp(-1.0, 1.0).acos();
    let raw = target.y.atan2(target.x) - (l2 * q2.sin()).atan2(l1 + l2 * q2.cos());
    // Keep θ_1 within π of neutral so angles stay continuous over a track.
    let theta1 = FRAC_PI_2 + wrap(raw - FRAC_PI_2);
    let status = if reachable {
        FrameStatus::Ok
    } else {
        FrameStatus::Unreachable
    };
    let mut solution = FrameSolution::new(chain, vec![theta1, theta1 + q2], target, 1, status);
    if solution.residual_mm > REACHED_MM {
        solution.status = FrameStatus::Unreachable;
    }
    solution
}

fn wrap(angle: f64) -> f64 {
    let a = (angle + PI).rem_euclid(2.0 * PI) - PI;
    if a <= -PI {
        a + 2.0 * PI
    } else {
        a
    }
}

/// The constant-curvature arc of length L whose tip is nearest the target,
/// sampled onto the chain (every relative joint angle proportional to its
/// joint's stretch of backbone; on a uniform chain the joints lie exactly on
/// a circle). One parameter cannot meet two tip coordinates in general: a
/// frame is `ok` only when the arc family passes within 1e-6 mm.
#[derive(Debug, Clone)]
pub struct ConstantCurvature {
    chain: Chain,
    family: CurvatureFamily,
    max_iterations: u32,
    previous: Option<f64>,
}

impl ConstantCurvature {
    /// Prepares the arc family of `chain`.
    pub fn new(chain: &Chain, max_iterations: u32) -> Self {
        Self {
            chain: chain.clone(),
            family: CurvatureFamily::new(chain),
            max_iterations,
            previous: None,
        }
    }

    /// The arc curvature (1/mm) whose tip is nearest `target`, by
    /// safeguarded Gauss-Newton from the arc whose chord points at it.
    pub fn curvature_for(&self, target: Point) -> (f64, u32) {
        let start = CurvatureFamily::arc_start(&self.chain, target).x;
        let mut a = self.previous.unwrap_or(start);
        let cost = |a: f64| {
            let (tip, _) = self
                .family
                .tip_and_jacobian(&self.chain, Vector2::new(a, 0.0));
            (target - tip).norm_squared()
        };
        if cost(start) < cost(a) {
            a = start;
        }
        let mut iterations = 0;
        while iterations < self.max_iterations {
            iterations += 1;
            let (tip, m) = self
                .family
                .tip_and_jacobian(&self.chain, Vector2::new(a, 0.0));
            let r = target - tip;
            let col = m.column(0);
            let denom = col.norm_squared();
            if denom == 0.0 {
                break;
            }
            let step = col.dot(&r) / denom;
            let before = r.norm_squared();
            let mut scale = 1.0;
            while cost(a + scale * step) > before && scale > 1e-9 {
                scale *= 0.5;
            }
            let next = a + scale * step;
            let moved = (next - a).abs() * self.chain.length_mm();
            a = next;
            if moved < 1e-14 {
                break;
            }
        }
        (a, iterations)
    }

    /// Solves one frame.
    pub fn solve_frame(&mut self, target: Point) -> FrameSolution {
        let (a, iterations) = self.curvature_for(target);
        self.previous = Some(a);
        let mut theta = vec![0.0; self.chain.links()];
        self.family.angles_into(Vector2::new(a, 0.0), &mut theta);
        let mut solution =
            FrameSolution::new(&self.chain, theta, target, iterations, FrameStatus::Ok);
        if solution.residual_mm > REACHED_MM {
            solution.status = FrameStatus::Unreachable;
        }
        solution
    }
}
