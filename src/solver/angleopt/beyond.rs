//! The closest shape to a tip beyond the chain's length when the frame's
//! bounds forbid the straight chain pointing at it.
//!
//! Why such frames are common: on a noisy track filmed at 30 fps a tip near
//! the straight pose is often a few hundredths of a millimetre beyond reach,
//! and the adaptive bounds let a link turn only `Δ_i = q0 (1 + β s_i/L) dt`
//! since the frame before (0.033 rad at the clamp): the straight chain
//! pointing at the tip needs the clamp's link to swing by about half the
//! bend's tip deflection, more than that. The quick SQP found the closest
//! admissible shape with elastic steps, milliseconds a frame.
//!
//! The shape can be written down instead. For a target `p` beyond reach,
//! the squared tip distance `‖p − X(θ)‖²` has, in link `i`, the derivative
//! `−2 l_i (−sin θ_i, cos θ_i)·(p − X)`: at a minimiser under bounds
//! `lo_i ≤ θ_i ≤ hi_i` alone, each link turns as far towards the direction
//! `φ` of `p − X` as its bounds let it. So the links whose bounds contain
//! `φ` (the free ones) lie along `φ`, the others on the bound nearest it,
//! and `φ` is the direction of `p − A`, `A` the held links' summed vectors
//! (the free ones, in line, only lengthen `X − A` along `p − A`). The held
//! set is found by iterating `φ ← heading(p − A(φ))` until it repeats, a
//! few passes of `n` sines and cosines. The shape then satisfies the
//! optimality conditions under the bounds (each held link's multiplier is
//! positive: it would turn on towards `φ`), so where it also satisfies the
//! frame's rows (monotone deflection, the user's), which it leaves
//! inactive, it is the frame's answer; otherwise the frame goes on to the
//! SQP as before.

use std::f64::consts::TAU;

use crate::kinematics::{heading_rad, Chain, Point};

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

/// The shape whose tip comes closest to `target`, a tip beyond the chain's
/// length, under the bounds `lower ≤ θ ≤ upper` alone (see the module's
/// comment); `None` if the held set does not settle.
pub(super) fn closest_within_bounds(
    chain: &Chain,
    target: Point,
    lower: &[f64],
    upper: &[f64],
) -> Option<Vec<f64>> {
    let mut phi = heading_rad(target);
    let mut theta = vec![0.0; chain.links()];
    for _ in 0..MAX_PASSES {
        let mut held = Point::zeros();
        for (i, l) in chain.lengths_mm().iter().enumerate() {
            let (angle, at_bound) = nearest_within(phi, lower[i], upper[i]);
            theta[i] = angle;
            if at_bound {
                held += *l * Point::new(angle.cos(), angle.sin());
            }
        }
        let next = heading_rad(target - held);
        if next == phi {
            return Some(theta);
        }
        phi = next;
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::NEUTRAL_ANGLE;

    /// Brute force over one link's angle: the closest tip a two-link chain
    /// with its first link's angle boxed can reach.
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
