//! The closest shape to a tip the frame's bounds keep out of reach: beyond
//! the chain's length with the straight chain pointing at it forbidden, or
//! within it but farther than the bounds let the chain bend or straighten.
//!
//! Why such frames are common: on a noisy track filmed at 30 fps a tip near
//! the straight pose is often a few hundredths of a millimetre beyond reach,
//! and the adaptive bounds let a link turn only `Δ_i = q0 (1 + β s_i/L) dt`
//! since the frame before (0.033 rad at the clamp): the straight chain
//! pointing at the tip needs the clamp's link to swing by about half the
//! bend's tip deflection, more than that; and a noisy tip that jumps along
//! the chord asks the shape to straighten or curl faster than the bounds
//! let it. The quick SQP found the closest admissible shape with elastic
//! steps, a hundred microseconds and more a frame.
//!
//! The shape can be written down instead. Take a direction `φ` and let
//! every link turn as far towards it as its bounds `lo_i ≤ θ_i ≤ hi_i`
//! let it: the links whose bounds contain `φ` (the free ones) lie along
//! it, the others (held) on the bound nearest it, their summed vectors
//! `A`. Choose `φ` as the direction of `p − A` (iterate `φ ← heading(p −
//! A(φ))` until the held set repeats, a few passes of `n` sines and
//! cosines), and suppose the free links, `ℓ` long in all, fall short:
//! `|p − A| > ℓ`. Then the tip `X* = A + ℓ e(φ)` lies on the segment from
//! `A` to `p`, and for any shape `θ` within the bounds, whose tip's reach
//! along `e(φ)` is at most `X*`'s (each link's `cos(θ_i − φ)` is at most
//! its best within its bounds),
//!
//! ```text
//! |p − X(θ)| ≥ (p − X(θ))·e(φ) ≥ (p − X*)·e(φ) = |p − X*|:
//! ```
//!
//! `X*` is the closest tip under the bounds, globally. The frame's rows
//! (monotone deflection, the user's) only take shapes away, so where the
//! shape satisfies them it is the frame's answer; otherwise the frame
//! goes on to the SQP as before.

use std::f64::consts::TAU;

use super::{AngleOpt, FAST_PATH_SLACK};
use crate::kinematics::{heading_rad, Chain, Point};
use crate::solver::constraints::FrameConstraints;

/// Passes of the held set's iteration before it is given up (to the SQP):
/// each pass that changes the set moves a link between held and free.
const MAX_PASSES: usize = 40;

/// The angle within `[lo, hi]` whose direction is nearest `phi` (the
/// largest `cos(θ − φ)`), and whether a bound holds it there: `phi`
/// itself, on the turn nearest the interval, where the interval holds it
/// (free), else the nearer end (held).
fn nearest_within(phi: f64, lo: f64, hi: f64) -> (f64, bool) {
    let centre = match (lo.is_finite(), hi.is_finite()) {
        (true, true) => 0.5 * (lo + hi),
        (true, false) => lo,
        (false, true) => hi,
        (false, false) => return (phi, false),
    };
    let on_turn = phi + TAU * ((centre - phi) / TAU).round();
    if (lo..=hi).contains(&on_turn) {
        (on_turn, false)
    } else if (lo - phi).cos() >= (hi - phi).cos() {
        (lo, true)
    } else {
        (hi, true)
    }
}

impl AngleOpt {
    /// The closest shape to `target` under `set`'s bounds, where the bounds
    /// keep every tip short of it and the shape satisfies `set`'s rows: then
    /// the closest under the whole set (see the module's comment).
    pub(super) fn closest_under_bounds(
        &self,
        target: Point,
        set: &FrameConstraints,
    ) -> Option<Vec<f64>> {
        closest_within_bounds(&self.chain, target, &set.lower, &set.upper)
            .filter(|theta| set.violation(theta) <= FAST_PATH_SLACK)
    }
}

/// The shape whose tip comes closest to `target` under the bounds `lower ≤
/// θ ≤ upper` alone, when the bounds keep every tip short of it (see the
/// module's comment); `None` if the bounds let the free links reach it
/// (for a target beyond the chain's length they never do) or the held set
/// does not settle.
pub(super) fn closest_within_bounds(
    chain: &Chain,
    target: Point,
    lower: &[f64],
    upper: &[f64],
) -> Option<Vec<f64>> {
    let mut phi = heading_rad(target);
    let mut theta = vec![0.0; chain.links()];
    for _ in 0..MAX_PASSES {
        let (mut held, mut free_mm) = (Point::zeros(), 0.0);
        for (i, l) in chain.lengths_mm().iter().enumerate() {
            let (angle, at_bound) = nearest_within(phi, lower[i], upper[i]);
            theta[i] = angle;
            if at_bound {
                held += *l * Point::new(angle.cos(), angle.sin());
            } else {
                free_mm += l;
            }
        }
        let next = heading_rad(target - held);
        if next == phi {
            // The free links, in line, fall short of the target.
            return ((target - held).norm() > free_mm).then_some(theta);
        }
        phi = next;
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::NEUTRAL_ANGLE;

    /// Brute force over both links' angles: the closest tip a two-link
    /// chain with its first link's angle boxed can reach.
    #[test]
    fn the_bounded_closest_shape_is_the_brute_forces() {
        let chain = Chain::uniform(2, 20.0).unwrap();
        let target = Point::new(6.0, 19.5);
        assert!(target.norm() > chain.length_mm());
        let (lo, hi) = (NEUTRAL_ANGLE - 0.05, NEUTRAL_ANGLE);
        let theta = closest_within_bounds(
            &chain,
            target,
            &[lo, f64::NEG_INFINITY],
            &[hi, f64::INFINITY],
        )
        .unwrap();
        let distance = |t: &[f64]| (chain.tip(t) - target).norm();
        let best = (0..=200)
            .flat_map(|a| {
                let first = lo + (hi - lo) * a as f64 / 200.0;
                (0..=2_000).map(move |b| [first, 0.9 + 0.4 * b as f64 / 2_000.0])
            })
            .map(|t| distance(&t))
            .fold(f64::INFINITY, f64::min);
        assert_eq!(theta[0], lo, "the first link held at its bound");
        let gap = distance(&theta);
        assert!(gap <= best + 1e-9, "{gap} against the brute force's {best}");
        // The free link points from the held one's end at the target.
        let joint = chain.joints(&theta)[1];
        assert!((theta[1] - heading_rad(target - joint)).abs() < 1e-12);
    }

    /// Within the chain's length, with both links boxed so that no shape
    /// reaches the target: the brute force again.
    #[test]
    fn within_reach_but_beyond_the_bounds_it_is_the_brute_forces() {
        let chain = Chain::uniform(2, 20.0).unwrap();
        let target = Point::new(2.0, 19.0);
        let (lower, upper) = ([1.0, 0.9], [1.2, 1.1]);
        let theta = closest_within_bounds(&chain, target, &lower, &upper).unwrap();
        let distance = |t: &[f64]| (chain.tip(t) - target).norm();
        let best = (0..=1_000)
            .flat_map(|a| {
                (0..=1_000).map(move |b| {
                    [
                        lower[0] + 0.2 * a as f64 / 1_000.0,
                        lower[1] + 0.2 * b as f64 / 1_000.0,
                    ]
                })
            })
            .map(|t| distance(&t))
            .fold(f64::INFINITY, f64::min);
        let gap = distance(&theta);
        assert!(gap > 1.0, "{gap}: the bounds keep the tip away");
        assert!(
            gap <= best + 1e-12,
            "{gap} against the brute force's {best}"
        );
        // Reachable within the bounds: no such shape.
        let near = chain.tip(&[1.1, 1.0]);
        assert!(closest_within_bounds(&chain, near, &lower, &upper).is_none());
    }

    #[test]
    fn unbounded_it_is_the_straight_chain() {
        let chain = Chain::uniform(4, 20.0).unwrap();
        let target = Point::new(-3.0, 20.5);
        let open = [f64::NEG_INFINITY; 4];
        let theta = closest_within_bounds(&chain, target, &open, &[f64::INFINITY; 4]).unwrap();
        assert_eq!(theta, vec![heading_rad(target); 4]);
    }

    #[test]
    fn an_angle_is_taken_on_the_turn_its_bounds_lie_on() {
        let phi = -1.0;
        assert_eq!(
            nearest_within(phi, TAU - 1.5, TAU - 0.5),
            (TAU - 1.0, false)
        );
        assert_eq!(nearest_within(phi, 0.0, 1.0), (0.0, true));
        assert_eq!(nearest_within(phi, 1.0, 2.0), (1.0, true));
        assert_eq!(nearest_within(phi, f64::NEG_INFINITY, -2.0), (-2.0, true));
        assert_eq!(
            nearest_within(phi, f64::NEG_INFINITY, f64::INFINITY),
            (phi, false)
        );
    }
}
