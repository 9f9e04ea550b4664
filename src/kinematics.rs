//! The planar hyper-redundant chain that stands in for the actuator.
//!
//! Conventions (README, "Conventions"): the base is clamped at the origin and the
//! unactuated actuator lies along +y. `theta_i` is the **absolute** angle of
//! link `i` from the +x axis, so the neutral chain has every `theta_i = π/2`.
//! Millimetres and radians throughout.
//!
//! Everything here is pure arithmetic on a [`Chain`] and a slice of angles;
//! no allocation happens in the hot functions ([`Chain::tip`],
//! [`Chain::tip_and_jacobian_into`]) so that solvers can call them millions
//! of times.

use std::f64::consts::{FRAC_PI_2, TAU};

use nalgebra::{DMatrix, Vector2};

use crate::error::InputError;

/// Smallest number of links a chain may have: fewer cannot bend and reach.
pub const MIN_LINKS: usize = 2;
/// Largest number of links: beyond this the per-frame cost stops being
/// interactive and nothing physical is gained.
pub const MAX_LINKS: usize = 256;
/// The paper's discretisation.
pub const DEFAULT_LINKS: usize = 16;
/// The paper's actuator length (20 × 3 × 0.17 mm PPy tri-layer).
pub const DEFAULT_LENGTH_MM: f64 = 20.0;

/// Shortest link, mm (1 µm): below it the geometry is a unit mistake and
/// the solvers' tolerances lose meaning.
pub const MIN_LINK_MM: f64 = 1e-3;
/// Longest chain, mm (10 m): far beyond any soft actuator, yet small enough
/// that every derived quantity stays finite.
pub const MAX_LENGTH_MM: f64 = 1e4;

/// A point or vector in the bending plane, millimetres.
pub type Point = Vector2<f64>;

/// The neutral (straight) angle of every link: along +y.
pub const NEUTRAL_ANGLE: f64 = FRAC_PI_2;

/// The absolute angle of the direction `v`, measured as θ is (from +x),
/// in `[−π/2, 3π/2)`: the neutral direction +y in the middle and the cut
/// straight down.
///
/// Why not `atan2(y, x)` alone: its cut runs along −x, half a turn from
/// neutral on one side only, so the chord or link of a shape bent
/// counter-clockwise past that line (a tip below the clamp's line on the
/// −x side) read a full turn off, sending a fit's start or a straight
/// chain to the other side, while a clockwise one never did. Cut straight
/// down, both directions read true until a chord has turned half a turn
/// (its arc's tip a whole one). Elsewhere it is `atan2` to the bit.
pub fn heading_rad(v: Point) -> f64 {
    let angle = v.y.atan2(v.x);
    if angle < -FRAC_PI_2 {
        angle + TAU
    } else {
        angle
    }
}

/// The total turn (rad, + counter-clockwise) of the circular arc from the
/// clamp whose chord points at `p`: an arc turns twice as far as its
/// chord, so twice the chord's turn from neutral. The start every fit and
/// root find takes for a tip.
pub fn arc_turn_rad(p: Point) -> f64 {
    2.0 * (heading_rad(p) - NEUTRAL_ANGLE)
}

/// The direction of each link in turn along a chain: `(sin θ, cos θ)`
/// of one angle after another.
///
/// A chain's neighbouring links differ by little, so each direction is
/// the previous one turned by the difference, with sine and cosine of that
/// small turn from their Taylor series (exact to rounding for turns up to
/// [`Heading::SMALL_TURN`]); only a larger turn calls libm's `sin_cos`.
/// The walks of the solvers' inner loops ([`Chain::tip`],
/// [`Chain::tip_and_jacobian_into`], AngleOPT's linear-curvature family,
/// the track method's family) spent
/// most of their time in `sin_cos`; this is several times cheaper and
/// agrees with it to about 1e-15 per link. Every walk along a chain uses
/// it ([`Chain::joints`] and [`Chain::backbone_at`] too), so the last
/// joint is the tip to the last bit.
#[derive(Debug, Clone, Copy)]
pub struct Heading {
    angle: f64,
    sin: f64,
    cos: f64,
}

impl Heading {
    /// Largest turn (rad) taken by the series: its first omitted terms,
    /// `x¹⁵/15!` and `x¹⁴/14!`, are below 1e-19 there.
    pub const SMALL_TURN: f64 = 0.25;

    /// The neutral direction, along +y.
    pub fn neutral() -> Self {
        Self {
            angle: NEUTRAL_ANGLE,
            sin: 1.0,
            cos: 0.0,
        }
    }

    /// Turns to `angle` and returns its `(sin, cos)`.
    #[inline]
    pub fn to(&mut self, angle: f64) -> (f64, f64) {
        let turn = angle - self.angle;
        let (s, c) = if turn.abs() <= Self::SMALL_TURN {
            let (st, ct) = small_sin_cos(turn);
            (self.sin * ct + self.cos * st, self.cos * ct - self.sin * st)
        } else {
            angle.sin_cos()
        };
        *self = Self {
            angle,
            sin: s,
            cos: c,
        };
        (s, c)
    }
}

/// `(sin x, cos x)` for `|x| ≤ Heading::SMALL_TURN` by their Taylor
/// series to `x¹³` and `x¹²`, by Horner's rule in `y = x²`:
/// `sin x = x (1 + y (−1/3! + y (1/5! − …)))`,
/// `cos x = 1 + y (−1/2! + y (1/4! − …))`.
/// One multiplication and one addition a term, the two series side by
/// side (the nested form `1 − y/(2·3) (1 − y/(4·5) (…))` took two
/// multiplications a term: in the track fit's walks this function was a
/// third of a link's instructions).
#[inline]
fn small_sin_cos(x: f64) -> (f64, f64) {
    /// `(−1)ᵏ / (2k + 1)!` and `(−1)ᵏ / (2k)!` for k = 6 down to 1.
    const TERMS: [(f64, f64); 6] = [
        (1.0 / 6_227_020_800.0, 1.0 / 479_001_600.0),
        (-1.0 / 39_916_800.0, -1.0 / 3_628_800.0),
        (1.0 / 362_880.0, 1.0 / 40_320.0),
        (-1.0 / 5_040.0, -1.0 / 720.0),
        (1.0 / 120.0, 1.0 / 24.0),
        (-1.0 / 6.0, -1.0 / 2.0),
    ];
    let y = x * x;
    let (mut s, mut c) = TERMS[0];
    for &(a, b) in &TERMS[1..] {
        s = s * y + a;
        c = c * y + b;
    }
    (x + x * (y * s), 1.0 + y * c)
}

/// A planar chain of rigid links clamped at the origin.
///
/// Link lengths are validated once at construction so every kinematic
/// function can assume a well-formed chain.
#[derive(Debug, Clone, PartialEq)]
pub struct Chain {
    lengths_mm: Vec<f64>,
    /// Arc length at the far end of each link: `s_i = l_1 + … + l_i`.
    cumulative_mm: Vec<f64>,
}

impl Chain {
    /// A chain of `links` equal links whose lengths sum to `length_mm`.
    pub fn uniform(links: usize, length_mm: f64) -> Result<Self, InputError> {
        check_link_count(links)?;
        let shortest = MIN_LINK_MM * links as f64;
        if !(length_mm.is_finite() && (shortest..=MAX_LENGTH_MM).contains(&length_mm)) {
            return Err(InputError::invalid(
                "length_mm",
                format!(
                    "must be between {shortest} and {MAX_LENGTH_MM} mm for {links} links \
                     (links of at least {MIN_LINK_MM} mm), got {length_mm}"
                ),
            ));
        }
        Self::from_lengths(vec![length_mm / links as f64; links])
    }

    /// A chain with the given link lengths (mm), base to tip.
    pub fn from_lengths(lengths_mm: Vec<f64>) -> Result<Self, InputError> {
        check_link_count(lengths_mm.len())?;
        if let Some((i, l)) = lengths_mm
            .iter()
            .enumerate()
            .find(|(_, l)| !(l.is_finite() && **l >= MIN_LINK_MM))
        {
            return Err(InputError::invalid(
                format!("link_lengths_mm[{i}]"),
                format!("must be a positive finite length of at least {MIN_LINK_MM} mm, got {l}"),
            ));
        }
        let total: f64 = lengths_mm.iter().sum();
        if total > MAX_LENGTH_MM {
            return Err(InputError::invalid(
                "link_lengths_mm",
                format!("sum to {total} mm; a chain may be at most {MAX_LENGTH_MM} mm long"),
            ));
        }
        let cumulative_mm = lengths_mm
            .iter()
            .scan(0.0, |s, l| {
                *s += l;
                Some(*s)
            })
            .collect();
        Ok(Self {
            lengths_mm,
            cumulative_mm,
        })
    }

    /// Number of links `n`.
    pub fn links(&self) -> usize {
        self.lengths_mm.len()
    }

    /// Link lengths, base to tip (mm).
    pub fn lengths_mm(&self) -> &[f64] {
        &self.lengths_mm
    }

    /// Total length `L` (mm).
    pub fn length_mm(&self) -> f64 {
        *self
            .cumulative_mm
            .last()
            .expect("a chain has at least two links")
    }

    /// Arc length at the far end of each link (mm); the last entry is `L`.
    pub fn cumulative_mm(&self) -> &[f64] {
        &self.cumulative_mm
    }

    /// Arc length of joint `i` (0-based; joint 0 is the clamp at s = 0).
    pub fn joint_arc_mm(&self, joint: usize) -> f64 {
        if joint == 0 {
            0.0
        } else {
            self.cumulative_mm[joint - 1]
        }
    }

    /// The neutral, straight chain.
    pub fn neutral(&self) -> Vec<f64> {
        vec![NEUTRAL_ANGLE; self.links()]
    }

    /// The tip of the chain for absolute angles `theta`.
    pub fn tip(&self, theta: &[f64]) -> Point {
        debug_assert_eq!(theta.len(), self.links());
        let (mut x, mut y) = (0.0, 0.0);
        let mut heading = Heading::neutral();
        for (l, t) in self.lengths_mm.iter().zip(theta) {
            let (s, c) = heading.to(*t);
            x += l * c;
            y += l * s;
        }
        Point::new(x, y)
    }

    /// All `n + 1` joint points, from the clamp (origin) to the tip.
    pub fn joints(&self, theta: &[f64]) -> Vec<Point> {
        let mut points = Vec::with_capacity(self.links() + 1);
        let mut p = Point::zeros();
        points.push(p);
        let mut heading = Heading::neutral();
        for (l, t) in self.lengths_mm.iter().zip(theta) {
            let (s, c) = heading.to(*t);
            p += *l * Point::new(c, s);
            points.push(p);
        }
        points
    }

    /// The tip and its Jacobian `∂tip/∂theta` (2 × n) written into
    /// `jac`, which the caller owns so that no allocation happens per call.
    ///
    /// Column `i` is `l_i (−sin θ_i, cos θ_i)`: the derivative of the tip
    /// `Σ l_i (cos θ_i, sin θ_i)` by `θ_i`.
    pub fn tip_and_jacobian_into(&self, theta: &[f64], jac: &mut DMatrix<f64>) -> Point {
        debug_assert_eq!(jac.shape(), (2, self.links()));
        let (mut x, mut y) = (0.0, 0.0);
        let mut heading = Heading::neutral();
        for (i, (l, t)) in self.lengths_mm.iter().zip(theta).enumerate() {
            let (s, c) = heading.to(*t);
            x += l * c;
            y += l * s;
            jac[(0, i)] = -l * s;
            jac[(1, i)] = l * c;
        }
        Point::new(x, y)
    }

    /// The tip Jacobian (2 × n).
    pub fn jacobian(&self, theta: &[f64]) -> DMatrix<f64> {
        let mut jac = DMatrix::zeros(2, self.links());
        self.tip_and_jacobian_into(theta, &mut jac);
        jac
    }

    /// The point of the backbone at arc length `s_mm` (clamped to `[0, L]`),
    /// interpolating linearly along the link that contains it.
    pub fn backbone_at(&self, theta: &[f64], s_mm: f64) -> Point {
        let s = s_mm.clamp(0.0, self.length_mm());
        let mut p = Point::zeros();
        let mut start = 0.0;
        let mut heading = Heading::neutral();
        for (l, t) in self.lengths_mm.iter().zip(theta) {
            let along = (s - start).min(*l);
            let (sin, cos) = heading.to(*t);
            p += along * Point::new(cos, sin);
            if s <= start + l {
                break;
            }
            start += l;
        }
        p
    }

    /// The backbone sampled at each arc length of `s_mm`.
    pub fn backbone(&self, theta: &[f64], s_mm: &[f64]) -> Vec<Point> {
        s_mm.iter().map(|s| self.backbone_at(theta, *s)).collect()
    }

    /// The Frenet frame of each link: unit tangent `(cos θ, sin θ)` and unit
    /// normal, the tangent turned +90° (towards the centre of a
    /// counter-clockwise bend). In the plane the binormal is ±z and the
    /// torsion is zero (paper eqs. 5-10).
    pub fn frenet_frames(&self, theta: &[f64]) -> Vec<FrenetFrame> {
        theta
            .iter()
            .map(|t| {
                let tangent = Point::new(t.cos(), t.sin());
                FrenetFrame {
                    tangent,
                    normal: Point::new(-tangent.y, tangent.x),
                }
            })
            .collect()
    }

    /// Deflection of each link from neutral: `d_i = θ_i − π/2` (rad).
    pub fn deflections(&self, theta: &[f64]) -> Vec<f64> {
        theta.iter().map(|t| t - NEUTRAL_ANGLE).collect()
    }

    /// Relative joint angles: `q_1 = θ_1 − π/2` at the clamp and
    /// `q_i = θ_i − θ_{i−1}` (rad).
    pub fn joint_angles(&self, theta: &[f64]) -> Vec<f64> {
        joint_angles(theta)
    }

    /// Discrete curvature at each inner joint `i = 2..n` (1/mm):
    /// `q_i` divided by the mean of the two adjacent link lengths.
    /// Positive is counter-clockwise (bending towards −x from neutral).
    pub fn curvature(&self, theta: &[f64]) -> Vec<f64> {
        (1..self.links())
            .map(|i| {
                let mean = 0.5 * (self.lengths_mm[i - 1] + self.lengths_mm[i]);
                (theta[i] - theta[i - 1]) / mean
            })
            .collect()
    }

    /// The "joint arm" `m_i` of each joint: the stretch of backbone a joint's
    /// rotation stands for. Half the first link at the clamp, the mean of
    /// the two adjacent links at inner joints. `q_i = κ_i m_i`.
    pub fn joint_arms_mm(&self) -> Vec<f64> {
        (0..self.links())
            .map(|i| {
                if i == 0 {
                    0.5 * self.lengths_mm[0]
                } else {
                    0.5 * (self.lengths_mm[i - 1] + self.lengths_mm[i])
                }
            })
            .collect()
    }
}

/// Relative joint angles of absolute angles `theta` (see [`Chain::joint_angles`]).
pub fn joint_angles(theta: &[f64]) -> Vec<f64> {
    let mut prev = NEUTRAL_ANGLE;
    theta
        .iter()
        .map(|t| {
            let q = t - prev;
            prev = *t;
            q
        })
        .collect()
}

/// Unit tangent and normal of one link.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrenetFrame {
    /// Along the link, from its base joint to its far joint.
    pub tangent: Point,
    /// The tangent turned +90°.
    pub normal: Point,
}

fn check_link_count(links: usize) -> Result<(), InputError> {
    if (MIN_LINKS..=MAX_LINKS).contains(&links) {
        Ok(())
    } else {
        Err(InputError::invalid(
            "links",
            format!("must be between {MIN_LINKS} and {MAX_LINKS}, got {links}"),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_heading_turned_link_by_link_agrees_with_libm() {
        // 256 links turning by small, exactly threshold-sized, large and
        // wrapping steps, both ways: the rotations' rounding stays tiny.
        let turns = [
            0.0,
            1e-9,
            -0.01,
            0.2,
            Heading::SMALL_TURN,
            -0.25,
            0.2500001,
            3.0,
            -7.0,
        ];
        let mut heading = Heading::neutral();
        let mut angle = NEUTRAL_ANGLE;
        let mut worst: f64 = 0.0;
        for k in 0..256 {
            angle += turns[k % turns.len()] * if k % 3 == 0 { -1.0 } else { 1.0 };
            let (s, c) = heading.to(angle);
            let (ls, lc) = angle.sin_cos();
            worst = worst.max((s - ls).abs()).max((c - lc).abs());
        }
        assert!(worst < 1e-13, "worst {worst:e}");
        // The tip by headings matches the tip summed with libm.
        let chain = Chain::uniform(16, 20.0).unwrap();
        let theta: Vec<f64> = (0..16).map(|i| NEUTRAL_ANGLE - 0.1 * i as f64).collect();
        let by_libm: Point = chain
            .lengths_mm()
            .iter()
            .zip(&theta)
            .map(|(l, t)| *l * Point::new(t.cos(), t.sin()))
            .sum();
        assert!((chain.tip(&theta) - by_libm).norm() < 1e-12);
        // Every walk turns the same way: the last joint is the tip exactly.
        assert_eq!(*chain.joints(&theta).last().unwrap(), chain.tip(&theta));
    }

    /// Headings either side of neutral mirror each other, through ±x (a
    /// quarter turn) and on to just short of straight down (half a turn),
    /// on both sides.
    #[test]
    fn headings_mirror_each_other_either_side_of_neutral() {
        use std::f64::consts::PI;
        for k in 0..=40 {
            let turn = k as f64 * 0.0249 * PI;
            let cw = Point::new(turn.sin(), turn.cos());
            let ccw = Point::new(-cw.x, cw.y);
            assert!(
                (heading_rad(cw) - (NEUTRAL_ANGLE - turn)).abs() < 1e-12,
                "{turn}"
            );
            assert!(
                (heading_rad(ccw) - (NEUTRAL_ANGLE + turn)).abs() < 1e-12,
                "{turn}"
            );
        }
        // Where atan2 reads true, it is atan2.
        let v = Point::new(-0.3, 0.7);
        assert_eq!(heading_rad(v), v.y.atan2(v.x));
    }

    #[test]
    fn neutral_chain_points_up() {
        let chain = Chain::uniform(16, 20.0).unwrap();
        let tip = chain.tip(&chain.neutral());
        assert!((tip - Point::new(0.0, 20.0)).norm() < 1e-12);
    }

    #[test]
    fn quarter_turn_arc_closes_on_known_point() {
        // Links turning by a constant angle lie on a circle: a 2-link chain
        // at 0 and −π/2 reaches (l, −l)... check a simple L shape instead.
        let chain = Chain::from_lengths(vec![3.0, 4.0]).unwrap();
        let tip = chain.tip(&[NEUTRAL_ANGLE, 0.0]);
        assert!((tip - Point::new(4.0, 3.0)).norm() < 1e-12);
        let joints = chain.joints(&[NEUTRAL_ANGLE, 0.0]);
        assert_eq!(joints.len(), 3);
        assert!((joints[1] - Point::new(0.0, 3.0)).norm() < 1e-12);
    }

    #[test]
    fn backbone_interpolates_along_links() {
        let chain = Chain::from_lengths(vec![3.0, 4.0]).unwrap();
        let theta = [NEUTRAL_ANGLE, 0.0];
        assert!((chain.backbone_at(&theta, 0.0)).norm() < 1e-12);
        assert!((chain.backbone_at(&theta, 1.5) - Point::new(0.0, 1.5)).norm() < 1e-12);
        assert!((chain.backbone_at(&theta, 5.0) - Point::new(2.0, 3.0)).norm() < 1e-12);
        assert!((chain.backbone_at(&theta, 99.0) - Point::new(4.0, 3.0)).norm() < 1e-12);
    }

    #[test]
    fn derived_angles_follow_the_conventions() {
        let chain = Chain::uniform(3, 3.0).unwrap();
        let theta = [1.5, 1.2, 0.7];
        let q = chain.joint_angles(&theta);
        assert!((q[0] - (1.5 - NEUTRAL_ANGLE)).abs() < 1e-15);
        assert!((q[1] + 0.3).abs() < 1e-15);
        assert!((q[2] + 0.5).abs() < 1e-15);
        let kappa = chain.curvature(&theta);
        assert_eq!(kappa.len(), 2);
        assert!((kappa[1] + 0.5).abs() < 1e-15);
        let frames = chain.frenet_frames(&theta);
        assert!((frames[0].tangent.dot(&frames[0].normal)).abs() < 1e-15);
        assert!((frames[2].normal.perp(&frames[2].tangent) + 1.0).abs() < 1e-15);
    }

    #[test]
    fn bad_geometry_is_refused_with_the_field_named() {
        let e = Chain::uniform(1, 20.0).unwrap_err();
        assert!(e.to_string().contains("links"), "{e}");
        let e = Chain::uniform(300, 20.0).unwrap_err();
        assert!(e.to_string().contains("links"), "{e}");
        let e = Chain::uniform(16, 0.0).unwrap_err();
        assert!(e.to_string().contains("length_mm"), "{e}");
        let e = Chain::uniform(16, f64::NAN).unwrap_err();
        assert!(e.to_string().contains("length_mm"), "{e}");
        let e = Chain::from_lengths(vec![1.0, -2.0]).unwrap_err();
        assert!(e.to_string().contains("link_lengths_mm[1]"), "{e}");
    }
}
