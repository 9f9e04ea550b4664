//! The dense Cholesky factor `G = L Lᵀ` of the quick SQP's small
//! symmetric positive definite matrices (16 × 16 for 16 links), applied as
//! `G⁻¹ v`. Dense because their Hessian carries the tip's Gauss-Newton
//! term `JᵀJ`; the noise-aware fast path, whose matrix leaves that to its
//! closed form and so stays banded, factors with `solver::banded`.
//!
//! Why not nalgebra's `Cholesky`: these matrices are factored once per SQP
//! step and the factor applied to a vector dozens of times (the
//! unconstrained minimum, every constraint normal the dual active-set
//! method adds). nalgebra's
//! generic solves cost about four times the instructions of plain loops
//! (they had been 17 % of a noisy AngleOPT frame), and its factorisation
//! with the copies around it was a quarter of a noise-aware frame once
//! most of that frame's QPs had gone. Here the factor is computed in place
//! in one flat copy, column by column: a fifth fewer instructions than
//! nalgebra's (a row-by-row variant, all short dot products, was slower
//! than nalgebra's: dot products in order do not vectorise, column updates
//! do).

use nalgebra::DMatrix;

use super::{axpy, dot};

/// `G = L Lᵀ`, `L` column-major in one flat buffer (its strict upper part
/// left as it was). Both triangular passes run down columns: the forward
/// one as column updates (axpy), the backward one as dot products with a
/// column's tail, so both read contiguous memory. Most constraint normals
/// (bounds, monotone rows) begin with zeros, which the forward pass skips.
#[derive(Debug, Clone)]
pub(crate) struct Cholesky {
    n: usize,
    columns: Vec<f64>,
}

impl Cholesky {
    /// The factor of the symmetric `g` (its lower triangle is read); `None`
    /// unless `g` is positive definite (a pivot ≤ 0 or NaN).
    ///
    /// Right-looking: each column, once scaled by its pivot, updates the
    /// columns after it, every update an axpy on a contiguous tail.
    pub(crate) fn new(g: &DMatrix<f64>) -> Option<Self> {
        let n = g.nrows();
        debug_assert_eq!(g.ncols(), n);
        let mut a = g.as_slice().to_vec();
        for j in 0..n {
            let (done, rest) = a.split_at_mut((j + 1) * n);
            let column = &mut done[j * n..];
            let pivot = column[j];
            // Also refuses a NaN pivot.
            if pivot.is_nan() || pivot <= 0.0 {
                return None;
            }
            let ljj = pivot.sqrt();
            column[j] = ljj;
            for v in &mut column[j + 1..] {
                *v /= ljj;
            }
            for (k, later) in rest.chunks_exact_mut(n).enumerate() {
                let k = j + 1 + k;
                axpy(&mut later[k..], -column[k], &column[k..]);
            }
        }
        Some(Self { n, columns: a })
    }

    /// `w = G⁻¹ v`.
    pub(crate) fn solve(&self, v: &[f64], w: &mut [f64]) {
        let n = self.n;
        w.copy_from_slice(&v[..n]);
        let first = v.iter().position(|x| *x != 0.0).unwrap_or(n);
        for j in first..n {
            let column = &self.columns[j * n..(j + 1) * n];
            let wj = w[j] / column[j];
            w[j] = wj;
            axpy(&mut w[j + 1..], -wj, &column[j + 1..]);
        }
        for i in (0..n).rev() {
            let column = &self.columns[i * n..(i + 1) * n];
            let s = dot(&column[i + 1..], &w[i + 1..]);
            w[i] = (w[i] - s) / column[i];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn solves_match_dense_algebra_and_an_indefinite_matrix_has_no_factor() {
        let n = 7;
        let b = DMatrix::from_fn(n, n, |i, j| ((3 * i + 5 * j) % 11) as f64 / 7.0 - 0.6);
        let g = &b * b.transpose() + DMatrix::identity(n, n) * 0.05;
        let factor = Cholesky::new(&g).expect("positive definite");
        for first in [0, 3] {
            let v: Vec<f64> = (0..n)
                .map(|i| if i < first { 0.0 } else { (i as f64).sin() })
                .collect();
            let mut w = vec![0.0; n];
            factor.solve(&v, &mut w);
            let back = &g * nalgebra::DVector::from_column_slice(&w);
            for i in 0..n {
                assert!(
                    (back[i] - v[i]).abs() < 1e-10,
                    "row {i}: {}",
                    back[i] - v[i]
                );
            }
        }
        let mut indefinite = g.clone();
        indefinite[(4, 4)] = -1.0;
        assert!(Cholesky::new(&indefinite).is_none());
        assert!(Cholesky::new(&DMatrix::from_element(2, 2, f64::NAN)).is_none());
    }
}
