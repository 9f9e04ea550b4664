//! Quintic polynomials in time and their least-squares fit.
//!
//! The paper's step response (eqs. 22-23) is `X(t) = A_0 + A_1 t + … + A_5 t^5`.
//! Fitting it on raw powers of t over a 40 s window is badly conditioned
//! (t^5 reaches 1e8 while t^0 is 1: on the paper's 81 samples the
//! Vandermonde matrix's condition number is 1.9e8, so noise and rounding in
//! the data are amplified that much). We fit on the scaled variable
//! `u = (2t − t_0 − t_1)/(t_1 − t_0) ∈ [−1, 1]`, whose monomial basis has
//! condition number 42 there, solve by SVD, and only then expand back to the
//! raw-t coefficients users and the paper work with. Evaluation multiplies
//! terms of the same sizes as the scaled form's, so it loses nothing.

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

/// Number of coefficients of a quintic.
pub const TERMS: usize = 6;

/// `c_0 + c_1 t + … + c_5 t^5`, t in seconds, coefficients in mm/s^k.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Quintic(pub [f64; TERMS]);

impl Quintic {
    /// The constant polynomial.
    pub fn constant(value: f64) -> Self {
        let mut c = [0.0; TERMS];
        c[0] = value;
        Self(c)
    }

    /// The value at `t` (Horner).
    pub fn value(&self, t: f64) -> f64 {
        self.0.iter().rev().fold(0.0, |acc, c| acc * t + c)
    }

    /// The first derivative at `t`.
    pub fn derivative(&self, t: f64) -> f64 {
        (1..TERMS)
            .rev()
            .fold(0.0, |acc, k| acc * t + k as f64 * self.0[k])
    }

    /// The second derivative at `t`.
    pub fn second_derivative(&self, t: f64) -> f64 {
        (2..TERMS)
            .rev()
            .fold(0.0, |acc, k| acc * t + (k * (k - 1)) as f64 * self.0[k])
    }

    /// `(1 − w) self + w other`, coefficient by coefficient; since the
    /// polynomial is linear in its coefficients this blends the two
    /// responses themselves.
    pub fn blend(&self, other: &Quintic, w: f64) -> Quintic {
        let mut c = [0.0; TERMS];
        for k in 0..TERMS {
            c[k] = (1.0 - w) * self.0[k] + w * other.0[k];
        }
        Quintic(c)
    }
}

/// Least-squares quintic through `(t_k, v_k)` over the window of `t`.
///
/// With `fixed_at_zero = Some(v0)` the value at t = 0 is pinned to `v0`
/// (the fit starts at the neutral tip) and only the other five
/// coefficients are fitted. The caller guarantees at least 6 samples and
/// strictly increasing times.
pub fn fit(t: &[f64], v: &[f64], fixed_at_zero: Option<f64>) -> Quintic {
    let (t0, t1) = (t[0], t[t.len() - 1]);
    let half = 0.5 * (t1 - t0);
    let mid = 0.5 * (t1 + t0);
    let scaled = |x: f64| (x - mid) / half;
    // Pinning p(0) = v0 in the scaled basis: p(u) = v0 + Σ_{k≥1} c_k (u^k − u_0^k)
    // with u_0 the scaled image of t = 0.
    let u0 = scaled(0.0);
    let first = usize::from(fixed_at_zero.is_some());
    let columns = TERMS - first;
    let basis = DMatrix::from_fn(t.len(), columns, |r, c| {
        let k = (c + first) as i32;
        let u = scaled(t[r]);
        if fixed_at_zero.is_some() {
            u.powi(k) - u0.powi(k)
        } else {
            u.powi(k)
        }
    });
    let rhs = DVector::from_iterator(v.len(), v.iter().map(|x| x - fixed_at_zero.unwrap_or(0.0)));
    let svd = basis.svd(true, true);
    let solved = svd
        .solve(&rhs, 1e-13)
        .expect("SVD with both factors computed always solves");
    let mut in_u = [0.0; TERMS];
    if let Some(v0) = fixed_at_zero {
        in_u[0] = v0
            - (1..TERMS)
                .map(|k| solved[k - 1] * u0.powi(k as i32))
                .sum::<f64>();
        for k in 1..TERMS {
            in_u[k] = solved[k - 1];
        }
    } else {
        for k in 0..TERMS {
            in_u[k] = solved[k];
        }
    }
    expand(&in_u, mid, half)
}

/// Rewrites `Σ c_k u^k` with `u = (t − mid)/half` as `Σ A_j t^j`.
fn expand(c: &[f64; TERMS], mid: f64, half: f64) -> Quintic {
    let mut raw = [0.0; TERMS];
    for (k, ck) in c.iter().enumerate() {
        // ((t − mid)/half)^k = Σ_j C(k, j) t^j (−mid)^{k−j} / half^k
        for j in 0..=k {
            raw[j] += ck * binomial(k, j) * (-mid).powi((k - j) as i32) / half.powi(k as i32);
        }
    }
    Quintic(raw)
}

fn binomial(n: usize, k: usize) -> f64 {
    (0..k).fold(1.0, |acc, i| acc * (n - i) as f64 / (i + 1) as f64)
}

/// The 2-norm condition number of the fitting basis on these times, scaled
/// (`scaled = true`, what [`fit`] uses) or on raw powers of t.
pub fn basis_condition(t: &[f64], scaled: bool) -> f64 {
    let (t0, t1) = (t[0], t[t.len() - 1]);
    let (mid, half) = (0.5 * (t1 + t0), 0.5 * (t1 - t0));
    let basis = DMatrix::from_fn(t.len(), TERMS, |r, k| {
        let x = if scaled { (t[r] - mid) / half } else { t[r] };
        x.powi(k as i32)
    });
    let s = basis.singular_values();
    s.max() / s.min()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn derivatives_are_analytic() {
        let p = Quintic([1.0, -2.0, 0.5, 0.25, -0.125, 0.01]);
        let t = 1.7;
        let h = 1e-5;
        let fd1 = (p.value(t + h) - p.value(t - h)) / (2.0 * h);
        let fd2 = (p.value(t + h) - 2.0 * p.value(t) + p.value(t - h)) / (h * h);
        assert!((p.derivative(t) - fd1).abs() < 1e-8);
        assert!((p.second_derivative(t) - fd2).abs() < 1e-4);
    }

    #[test]
    fn an_exact_quintic_is_recovered_over_a_long_window() {
        let truth = Quintic([0.1, 0.8, -0.05, 1.2e-3, -1.4e-5, 6.0e-8]);
        let t: Vec<f64> = (0..81).map(|k| k as f64 * 0.5).collect();
        let v: Vec<f64> = t.iter().map(|x| truth.value(*x)).collect();
        for fixed in [None, Some(0.1)] {
            let p = fit(&t, &v, fixed);
            for k in 0..TERMS {
                let rel = (p.0[k] - truth.0[k]).abs() / truth.0[k].abs();
                assert!(
                    rel < 1e-7,
                    "A_{k}: {} vs {} ({fixed:?})",
                    p.0[k],
                    truth.0[k]
                );
            }
        }
        assert!(basis_condition(&t, true) < 1e2);
        assert!(basis_condition(&t, false) > 1e8);
    }
}
