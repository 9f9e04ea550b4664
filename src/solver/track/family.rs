//! The shape family of the `track` method: each frame's curvature is its
//! amplitude times a profile along the actuator, `κ(s) = (α / L)(1 + Σ_j
//! b_j P_j(2s/L − 1))` with Legendre terms `P_j`, and link `i`'s angle the
//! integral of that curvature from the clamp to the link's midpoint. The
//! walk along the links gives each frame's tip and its Jacobian in the
//! parameters, and maps their covariance to the joints'.

use crate::kinematics::{Chain, Heading, Point, NEUTRAL_ANGLE};

use super::MAX_PROFILE_TERMS;

/// The shape family: link `i`'s angle is `π/2 + α (U_i + Σ_j b_j Φ_ij)`.
#[derive(Debug, Clone)]
pub struct ProfileFamily {
    lengths: Vec<f64>,
    /// Per link, `parameters()` values: `[U_i, Φ_i1, .., Φ_ip]`, the
    /// integrals of the basis from the clamp to the link's midpoint.
    integrals: Vec<f64>,
    terms: usize,
}

impl ProfileFamily {
    /// The family of `terms` profile coefficients on `chain`.
    pub fn new(chain: &Chain, terms: usize) -> Self {
        let length = chain.length_mm();
        let integrals = chain
            .lengths_mm()
            .iter()
            .zip(chain.cumulative_mm())
            .flat_map(|(l, s)| {
                let u = (s - 0.5 * l) / length;
                (0..=terms).map(move |j| legendre_integral(j, u))
            })
            .collect();
        Self {
            lengths: chain.lengths_mm().to_vec(),
            integrals,
            terms,
        }
    }

    /// The chain's length, mm.
    pub(super) fn length_mm(&self) -> f64 {
        self.lengths.iter().sum()
    }

    /// Parameters per frame: `1 + terms`.
    pub fn parameters(&self) -> usize {
        self.terms + 1
    }

    /// Link angles of parameters `q = [α, b_1, .., b_p]`.
    pub fn angles(&self, q: &[f64]) -> Vec<f64> {
        self.integrals
            .chunks_exact(self.parameters())
            .map(|g| NEUTRAL_ANGLE + q[0] * self.shape_factor(g, q))
            .collect()
    }

    /// `U_i + Σ_j b_j Φ_ij` of link `i`'s integrals `g` (`q[0]` is the
    /// amplitude, so its term is `g[0]` alone).
    #[inline]
    fn shape_factor(&self, g: &[f64], q: &[f64]) -> f64 {
        g[1..]
            .iter()
            .zip(&q[1..])
            .fold(g[0], |f, (gj, bj)| f + bj * gj)
    }

    /// The tip of parameters `q`.
    pub fn tip(&self, q: &[f64]) -> Point {
        let mut p = Point::zeros();
        let mut heading = Heading::neutral();
        let m = self.parameters();
        for (l, g) in self.lengths.iter().zip(self.integrals.chunks_exact(m)) {
            let (s, c) = heading.to(NEUTRAL_ANGLE + q[0] * self.shape_factor(g, q));
            p += *l * Point::new(c, s);
        }
        p
    }

    /// The tip and `∂tip/∂q` (2 rows, `parameters()` columns, row-major
    /// into `jac`).
    pub fn tip_and_jacobian(&self, q: &[f64], jac: &mut [f64]) -> Point {
        let m = self.parameters();
        let tip = match m {
            2 => self.walk_with::<2>(q, jac, |_, _, _| {}),
            3 => self.walk_with::<3>(q, jac, |_, _, _| {}),
            4 => self.walk_with::<4>(q, jac, |_, _, _| {}),
            5 => self.walk_with::<5>(q, jac, |_, _, _| {}),
            m => unreachable!("{m} parameters: at most {MAX_PROFILE_TERMS} profile terms"),
        };
        let (jx, jy) = jac[..2 * m].split_at_mut(m);
        for v in jx[1..].iter_mut().chain(&mut jy[1..]) {
            *v *= q[0];
        }
        tip
    }

    /// The Gauss-Newton step of the amplitude alone (the profile held) that
    /// takes the tip towards `target` (`jac`: scratch of `2 m`); `None`
    /// where the tip does not move with the amplitude.
    pub(super) fn amplitude_step(&self, q: &[f64], target: Point, jac: &mut [f64]) -> Option<f64> {
        let m = self.parameters();
        let r = target - self.tip_and_jacobian(q, jac);
        let (gx, gy) = (jac[0], jac[m]);
        let norm = gx * gx + gy * gy;
        (norm > 1e-300).then(|| (gx * r.x + gy * r.y) / norm)
    }

    /// The standard deviation of each joint's x and y (n + 1 joints) when
    /// `q` has covariance `cov` (m × m, row-major), to first order.
    pub(super) fn joint_sds(&self, q: &[f64], cov: &[f64]) -> Vec<Point> {
        match self.parameters() {
            2 => self.joint_sds_with::<2>(q, cov),
            3 => self.joint_sds_with::<3>(q, cov),
            4 => self.joint_sds_with::<4>(q, cov),
            5 => self.joint_sds_with::<5>(q, cov),
            m => unreachable!("{m} parameters: at most {MAX_PROFILE_TERMS} profile terms"),
        }
    }

    /// [`Self::joint_sds`] for `M` parameters known to the compiler (as
    /// [`Self::walk_with`]).
    fn joint_sds_with<const M: usize>(&self, q: &[f64], cov: &[f64]) -> Vec<Point> {
        // The walk leaves the profile columns of `J` without their factor
        // α: put it into the covariance instead, `c = S Σ S` with
        // `S = diag(1, α, .., α)`, once per frame, and keep its lower
        // triangle with the off-diagonal doubled, so that each joint's
        // `J c Jᵀ` is `Σ_a J_a (c_aa J_a + Σ_{b<a} 2 c_ab J_b)`.
        let scale = |a: usize| if a == 0 { 1.0 } else { q[0] };
        let mut c = [[0.0; M]; M];
        for (a, row) in c.iter_mut().enumerate() {
            for (b, v) in row.iter_mut().enumerate().take(a + 1) {
                let twice = if b < a { 2.0 } else { 1.0 };
                *v = twice * scale(a) * scale(b) * cov[a * M + b];
            }
        }
        let mut jac = [0.0; 2 * (MAX_PROFILE_TERMS + 1)];
        let mut out = Vec::with_capacity(self.lengths.len() + 1);
        out.push(Point::zeros());
        let variance = |row: &[f64]| {
            let mut v = 0.0;
            for a in 0..M {
                let mut inner = c[a][a] * row[a];
                for b in 0..a {
                    inner += c[a][b] * row[b];
                }
                v += row[a] * inner;
            }
            v.max(0.0).sqrt()
        };
        self.walk_with::<M>(q, &mut jac, |_, jx, jy| {
            out.push(Point::new(variance(jx), variance(jy)));
        });
        out
    }

    /// Walks the chain from the clamp, calling `each(joint, Jx, Jy)` after
    /// every link (`J` the joint's Jacobian, x and y rows); returns the tip,
    /// whose `J` is left in `jac` (row-major). `J` is `∂joint/∂q` with the
    /// profile columns' common factor α left out
    /// (`∂joint/∂b_j = α Σ_i l_i (−sin θ_i, cos θ_i) Φ_ij`), so that the
    /// tip's Jacobian, which most walks are for, pays for it once.
    ///
    /// The number of parameters `M` is known to the compiler (callers
    /// match `parameters()` to a literal): the loops over the parameters
    /// are unrolled and the Jacobian kept in registers, which halves the
    /// instructions of a walk (most of the fit's time is walks). The sums
    /// are taken in the same order as [`Self::shape_factor`]'s.
    #[inline(always)]
    fn walk_with<const M: usize>(
        &self,
        q: &[f64],
        jac: &mut [f64],
        mut each: impl FnMut(Point, &[f64], &[f64]),
    ) -> Point {
        let q: &[f64; M] = q[..M].try_into().expect("M parameters");
        let (mut jx, mut jy) = ([0.0; M], [0.0; M]);
        let mut p = Point::zeros();
        let mut heading = Heading::neutral();
        for (l, g) in self.lengths.iter().zip(self.integrals.chunks_exact(M)) {
            let g: &[f64; M] = g.try_into().expect("M integrals per link");
            let f = (1..M).fold(g[0], |f, j| f + q[j] * g[j]);
            let (s, c) = heading.to(NEUTRAL_ANGLE + q[0] * f);
            p += *l * Point::new(c, s);
            let (dx, dy) = (-l * s, l * c);
            jx[0] += dx * f;
            jy[0] += dy * f;
            for j in 1..M {
                jx[j] += dx * g[j];
                jy[j] += dy * g[j];
            }
            each(p, &jx, &jy);
        }
        jac[..M].copy_from_slice(&jx);
        jac[M..2 * M].copy_from_slice(&jy);
        p
    }
}

/// `∫₀^u P_j(2v − 1) dv` (shifted Legendre polynomials; `j = 0` gives `u`).
fn legendre_integral(j: usize, u: f64) -> f64 {
    match j {
        0 => u,
        1 => u * u - u,
        2 => 2.0 * u.powi(3) - 3.0 * u * u + u,
        3 => 5.0 * u.powi(4) - 10.0 * u.powi(3) + 6.0 * u * u - u,
        4 => 14.0 * u.powi(5) - 35.0 * u.powi(4) + 30.0 * u.powi(3) - 10.0 * u * u + u,
        _ => unreachable!("at most {MAX_PROFILE_TERMS} profile terms"),
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::DMatrix;

    use super::*;

    #[test]
    fn joint_sds_are_the_square_roots_of_the_propagated_covariance() {
        // First-order propagation J Σ Jᵀ with J by central differences of
        // the joints (`Chain::joints` of the family's angles), on an uneven
        // chain, for every number of profile terms, against the walk's.
        let chain = Chain::from_lengths(vec![1.0, 2.5, 0.75, 3.0, 1.5, 2.0, 1.25, 4.0]).unwrap();
        for terms in 1..=MAX_PROFILE_TERMS {
            let family = ProfileFamily::new(&chain, terms);
            let m = family.parameters();
            let q: Vec<f64> = (0..m).map(|a| [0.9, -0.4, 0.3, -0.2, 0.1][a]).collect();
            // Σ = A Aᵀ with a fixed, full A: correlated, positive definite.
            let a = DMatrix::from_fn(m, m, |i, j| 0.01 * (1.0 + i as f64 + 0.5 * (i * j) as f64));
            let cov = &a * a.transpose();
            let joints = |q: &[f64]| chain.joints(&family.angles(q));
            let h = 1e-6;
            let mut jac = DMatrix::zeros(2 * (chain.links() + 1), m);
            for c in 0..m {
                let (mut up, mut down) = (q.clone(), q.clone());
                up[c] += h;
                down[c] -= h;
                for (k, (p, n)) in joints(&up).iter().zip(joints(&down)).enumerate() {
                    jac[(2 * k, c)] = (p.x - n.x) / (2.0 * h);
                    jac[(2 * k + 1, c)] = (p.y - n.y) / (2.0 * h);
                }
            }
            let propagated = &jac * &cov * jac.transpose();
            let cov_rows: Vec<f64> = cov.transpose().iter().copied().collect();
            let sds = family.joint_sds(&q, &cov_rows);
            assert_eq!(sds.len(), chain.links() + 1);
            for (k, sd) in sds.iter().enumerate() {
                for (axis, got) in [sd.x, sd.y].into_iter().enumerate() {
                    let want = propagated[(2 * k + axis, 2 * k + axis)].max(0.0).sqrt();
                    assert!(
                        (got - want).abs() <= 1e-7 * (1.0 + want),
                        "{terms} terms, joint {k}, axis {axis}: {got} vs {want}"
                    );
                }
            }
        }
    }
}
