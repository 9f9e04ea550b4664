//! Symmetric positive-definite banded matrices: the normal equations of
//! the whole-track fits.
//!
//! A track's unknowns couple only neighbouring frames (a smoothness prior
//! over time), so its Gauss-Newton matrix is banded. [`SymBanded`] keeps the
//! lower band, factors it as `L D Lᵀ` in `O(N w²)`, and from the factor
//! gives the solve, `log det` (for the marginal likelihood) and the band of
//! the inverse (for posterior variances and the influence matrix's trace)
//! without ever forming an `N × N` matrix.

/// A symmetric `N × N` matrix with half-bandwidth `w`: entries with
/// `|i − j| > w` are zero. Only the lower band is stored.
#[derive(Debug, Clone)]
pub(crate) struct SymBanded {
    n: usize,
    w: usize,
    /// Row `i`, column `j ∈ [i − w, i]` at `i (w + 1) + (i − j)`.
    band: Vec<f64>,
}

/// The factor `L D Lᵀ` of a [`SymBanded`] (unit lower `L`, same band).
#[derive(Debug, Clone)]
pub(crate) struct Factor {
    n: usize,
    w: usize,
    /// `L` below the diagonal, `D` on it, in the same layout.
    band: Vec<f64>,
}

impl SymBanded {
    /// The zero matrix.
    pub(crate) fn zeros(n: usize, w: usize) -> Self {
        Self {
            n,
            w,
            band: vec![0.0; n * (w + 1)],
        }
    }

    /// Dimension `N`.
    pub(crate) fn dim(&self) -> usize {
        self.n
    }

    #[inline]
    fn at(&self, i: usize, j: usize) -> usize {
        debug_assert!(j <= i && i - j <= self.w);
        i * (self.w + 1) + (i - j)
    }

    /// Adds `v` to entry `(i, j)` (and so to `(j, i)`).
    #[inline]
    pub(crate) fn add(&mut self, i: usize, j: usize, v: f64) {
        let (i, j) = if i >= j { (i, j) } else { (j, i) };
        let k = self.at(i, j);
        self.band[k] += v;
    }

    /// Entry `(i, j)`; zero outside the band.
    pub(crate) fn get(&self, i: usize, j: usize) -> f64 {
        let (i, j) = if i >= j { (i, j) } else { (j, i) };
        if i - j > self.w {
            0.0
        } else {
            self.band[self.at(i, j)]
        }
    }

    /// `self += scale · other` (same shape).
    pub(crate) fn add_scaled(&mut self, other: &SymBanded, scale: f64) {
        debug_assert_eq!((self.n, self.w), (other.n, other.w));
        for (a, b) in self.band.iter_mut().zip(&other.band) {
            *a += scale * b;
        }
    }

    /// `y = A x`.
    pub(crate) fn mul(&self, x: &[f64]) -> Vec<f64> {
        let mut y = vec![0.0; self.n];
        for i in 0..self.n {
            let lo = i.saturating_sub(self.w);
            for j in lo..=i {
                let a = self.band[self.at(i, j)];
                y[i] += a * x[j];
                if j != i {
                    y[j] += a * x[i];
                }
            }
        }
        y
    }

    /// `L D Lᵀ`; `None` when a pivot is not positive (not positive
    /// definite, to working precision).
    pub(crate) fn factor(&self) -> Option<Factor> {
        self.clone().into_factor()
    }

    /// [`Self::factor`], in the matrix's own storage.
    pub(crate) fn into_factor(self) -> Option<Factor> {
        let (n, w) = (self.n, self.w);
        let mut f = self.band;
        let at = |i: usize, j: usize| i * (w + 1) + (i - j);
        let scale = (0..n)
            .map(|i| f[at(i, i)].abs())
            .fold(0.0_f64, f64::max)
            .max(f64::MIN_POSITIVE);
        for j in 0..n {
            // d_j = a_jj − Σ_k L_jk² d_k
            let lo = j.saturating_sub(w);
            let mut d = f[at(j, j)];
            for k in lo..j {
                let l = f[at(j, k)];
                d -= l * l * f[at(k, k)];
            }
            if d.is_nan() || d <= 1e-300 * scale || !d.is_finite() {
                return None;
            }
            f[at(j, j)] = d;
            // L_ij = (a_ij − Σ_k L_ik L_jk d_k) / d_j for i in (j, j + w]
            for i in j + 1..(j + w + 1).min(n) {
                let lo = i.saturating_sub(w);
                let mut s = f[at(i, j)];
                for k in lo..j {
                    s -= f[at(i, k)] * f[at(j, k)] * f[at(k, k)];
                }
                f[at(i, j)] = s / d;
            }
        }
        Some(Factor { n, w, band: f })
    }
}

impl Factor {
    #[inline]
    fn at(&self, i: usize, j: usize) -> usize {
        i * (self.w + 1) + (i - j)
    }

    /// Solves `A x = b`.
    pub(crate) fn solve(&self, b: &[f64]) -> Vec<f64> {
        let (n, w) = (self.n, self.w);
        let mut x = b.to_vec();
        for i in 0..n {
            let lo = i.saturating_sub(w);
            for k in lo..i {
                x[i] -= self.band[self.at(i, k)] * x[k];
            }
        }
        for i in 0..n {
            x[i] /= self.band[self.at(i, i)];
        }
        for i in (0..n).rev() {
            for k in i + 1..(i + w + 1).min(n) {
                x[i] -= self.band[self.at(k, i)] * x[k];
            }
        }
        x
    }

    /// `log det A = Σ log d_i` (for the Laplace evidence the tests check
    /// the fits against).
    #[cfg(test)]
    pub(crate) fn log_det(&self) -> f64 {
        (0..self.n).map(|i| self.band[self.at(i, i)].ln()).sum()
    }

    /// The band of `A⁻¹` (same half-bandwidth), by Takahashi's recurrence
    /// `Σ_ij = δ_ij / d_i − Σ_{k>i} L_ki Σ_kj`, run from the last row up:
    /// every entry it reads lies inside the band.
    pub(crate) fn inverse_band(&self) -> SymBanded {
        let (n, w) = (self.n, self.w);
        let mut s = SymBanded::zeros(n, w);
        for i in (0..n).rev() {
            let hi = (i + w).min(n - 1);
            // Off-diagonal entries (j > i) first, then the diagonal.
            for j in (i..=hi).rev() {
                let mut v = if i == j {
                    1.0 / self.band[self.at(i, i)]
                } else {
                    0.0
                };
                for k in i + 1..=hi {
                    v -= self.band[self.at(k, i)] * s.get(k, j);
                }
                let idx = s.at(j, i);
                s.band[idx] = v;
            }
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::DMatrix;

    fn sample(n: usize, w: usize) -> (SymBanded, DMatrix<f64>) {
        let mut a = SymBanded::zeros(n, w);
        let mut dense = DMatrix::zeros(n, n);
        for i in 0..n {
            for j in i.saturating_sub(w)..=i {
                let v = if i == j {
                    4.0 + i as f64 * 0.1
                } else {
                    ((i * 7 + j * 3) % 5) as f64 * 0.2 - 0.4
                };
                a.add(i, j, v);
                dense[(i, j)] = v;
                dense[(j, i)] = v;
            }
        }
        (a, dense)
    }

    #[test]
    fn factor_solve_log_det_and_inverse_band_match_dense_algebra() {
        let (a, dense) = sample(23, 4);
        let f = a.factor().expect("positive definite");
        let b: Vec<f64> = (0..23).map(|i| (i as f64).sin()).collect();
        let x = f.solve(&b);
        let y = a.mul(&x);
        for i in 0..23 {
            assert!((y[i] - b[i]).abs() < 1e-12);
        }
        let chol = dense.clone().cholesky().unwrap();
        let ld: f64 = chol.l().diagonal().iter().map(|d| 2.0 * d.ln()).sum();
        assert!((f.log_det() - ld).abs() < 1e-10);
        let inv = dense.try_inverse().unwrap();
        let band = f.inverse_band();
        for i in 0..23_usize {
            for j in i.saturating_sub(4)..=i {
                assert!((band.get(i, j) - inv[(i, j)]).abs() < 1e-12, "({i},{j})");
            }
        }
    }

    #[test]
    fn an_indefinite_matrix_has_no_factor() {
        let mut a = SymBanded::zeros(2, 1);
        a.add(0, 0, 1.0);
        a.add(1, 1, 1.0);
        a.add(1, 0, 2.0);
        assert!(a.factor().is_none());
    }
}
