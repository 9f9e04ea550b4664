//! Symmetric positive-definite banded matrices: the normal equations of
//! the whole-track fits.
//!
//! A track's unknowns couple only neighbouring frames (a smoothness prior
//! over time), so its Gauss-Newton matrix is banded. [`SymBanded`] keeps the
//! lower band, factors it as `L D Lᵀ` in `O(N w²)`, and from the factor
//! gives the solve, `log det` (for the marginal likelihood) and the band of
//! the inverse (for posterior variances and the influence matrix's trace)
//! without ever forming an `N × N` matrix. Per-frame AngleOPT's
//! noise-aware fast path factors its Hessian here too: E's `GᵀG` couples
//! each link with three neighbours only.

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

/// Runs `kernel` with `w` bound to a literal for the half-bandwidths the
/// fits use (2 for one series over time, `2 m` for `m` parameters per
/// frame; 3 for AngleOPT's smoothness over a chain's links), so that each
/// inlined copy of the kernel runs loops of known length: the bands are so
/// narrow that loop bookkeeping, not arithmetic, would otherwise dominate.
/// A macro, not a function taking a closure: the closure would be compiled
/// once, with `w` a runtime argument.
///
/// The second form also binds a constant `W ≥ w` for kernels that keep a
/// window of the band in arrays (registers, once unrolled): the same
/// literal widths exactly, any other in a 16- or [`MAX_WINDOW`]-wide
/// window, and `wide` beyond.
macro_rules! with_width {
    ($width:expr, |$w:ident| $kernel:expr) => {
        with_width!(@widths [@literals $width, $w, $kernel])
    };
    ($width:expr, |$w:ident, const $W:ident| $kernel:expr, else $wide:expr) => {
        with_width!(@widths [@windows $width, $w, $W, $kernel, $wide])
    };
    // The literal widths, listed once for both forms.
    (@widths [$($form:tt)*]) => {
        with_width!($($form)*, 2, 3, 4, 6, 8, 10)
    };
    (@literals $width:expr, $w:ident, $kernel:expr, $($literal:literal),*) => {
        match $width {
            $($literal => {
                let $w = $literal;
                $kernel
            })*
            $w => $kernel,
        }
    };
    (@windows $width:expr, $w:ident, $W:ident, $kernel:expr, $wide:expr,
        $($literal:literal),*) => {
        match $width {
            $($literal => {
                const $W: usize = $literal;
                let $w = $literal;
                $kernel
            })*
            $w if $w <= 16 => {
                const $W: usize = 16;
                $kernel
            }
            $w if $w <= MAX_WINDOW => {
                const $W: usize = MAX_WINDOW;
                $kernel
            }
            _ => $wide,
        }
    };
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

    /// Sets `self` to `other` (of the same size), in place.
    pub(crate) fn assign(&mut self, other: &SymBanded) {
        debug_assert_eq!((self.n, self.w), (other.n, other.w));
        self.band.copy_from_slice(&other.band);
    }

    /// Multiplies every entry by `factor`.
    pub(crate) fn scale(&mut self, factor: f64) {
        for a in &mut self.band {
            *a *= factor;
        }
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

    /// `m = parts.len()` matrices of the same shape interleaved, scaled:
    /// entry `(k m + c, l m + c)` is `scale · parts[c](k, l)`, half-bandwidth
    /// `m w`. A prior per component over the frames becomes one prior over
    /// the frame-major parameters, copied band to band.
    pub(crate) fn interleave(parts: &[SymBanded], scale: f64) -> SymBanded {
        let m = parts.len();
        let (n, w) = parts.first().map_or((0, 0), |p| (p.n, p.w));
        let mut out = SymBanded::zeros(n * m, w * m);
        let stride = w * m + 1;
        for (c, part) in parts.iter().enumerate() {
            debug_assert_eq!((part.n, part.w), (n, w));
            // Row k's entry d is (k, k − d); it lands d m left of the
            // diagonal in row k m + c.
            for (k, row) in part.band.chunks_exact(w + 1).enumerate() {
                for (d, v) in row.iter().enumerate() {
                    out.band[(k * m + c) * stride + d * m] = scale * v;
                }
            }
        }
        out
    }

    /// Component `c` of `m` interleaved ones, the inverse of
    /// [`Self::interleave`]: entry `(k, l)` is `self(k m + c, l m + c)`,
    /// half-bandwidth `w / m`.
    pub(crate) fn component(&self, c: usize, m: usize) -> SymBanded {
        debug_assert!(c < m && self.n % m == 0);
        let (n, w) = (self.n / m, self.w / m);
        let mut out = SymBanded::zeros(n, w);
        let stride = self.w + 1;
        for (k, row) in out.band.chunks_exact_mut(w + 1).enumerate() {
            for (d, v) in row.iter_mut().enumerate() {
                *v = self.band[(k * m + c) * stride + d * m];
            }
        }
        out
    }

    /// `tr(A B)` of `self` and `other`, both symmetric and of the same
    /// shape: `Σ_ij A_ij B_ij` over the band, read straight off the
    /// storage (the evidence's traces had been loops of [`Self::get`]s,
    /// each testing the band: 7 % of a short track's solve, in
    /// instructions). Each row's off-diagonal products are summed on their
    /// own, then added to the total: rows overlap, where one running sum
    /// over the whole band had waited for each addition in turn.
    pub(crate) fn trace_product(&self, other: &SymBanded) -> f64 {
        debug_assert_eq!((self.n, self.w), (other.n, other.w));
        let stride = self.w + 1;
        let (mut diagonal, mut off) = (0.0, 0.0);
        for (a, b) in self
            .band
            .chunks_exact(stride)
            .zip(other.band.chunks_exact(stride))
        {
            diagonal += a[0] * b[0];
            off += a[1..].iter().zip(&b[1..]).map(|(x, y)| x * y).sum::<f64>();
        }
        diagonal + 2.0 * off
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
        let mut y = Vec::new();
        self.mul_into(x, &mut y);
        y
    }

    /// [`Self::mul`] into `y`'s storage.
    pub(crate) fn mul_into(&self, x: &[f64], y: &mut Vec<f64>) {
        assert_eq!(x.len(), self.n);
        y.clear();
        y.resize(self.n, 0.0);
        with_width!(self.w, |w| mul_kernel(&self.band, x, y, w));
    }

    /// `L D Lᵀ`; `None` when a pivot is not positive (not positive
    /// definite, to working precision). Half-bandwidths up to
    /// [`MAX_WINDOW`] (the fits use at most 10); panics beyond.
    pub(crate) fn factor(&self) -> Option<Factor> {
        self.clone().into_factor()
    }

    /// [`Self::factor`], in the matrix's own storage.
    pub(crate) fn into_factor(self) -> Option<Factor> {
        let (n, w) = (self.n, self.w);
        let mut band = self.band;
        with_width!(
            w,
            |w, const W| factor_kernel::<W>(&mut band, n, w),
            else panic!("factor: half-bandwidth {w} > {MAX_WINDOW}")
        )
        .then_some(Factor { n, w, band })
    }
}

impl Factor {
    /// The factor's storage, as a matrix to overwrite: a caller that
    /// factors one matrix after another reuses it instead of allocating.
    pub(crate) fn into_storage(self) -> SymBanded {
        SymBanded {
            n: self.n,
            w: self.w,
            band: self.band,
        }
    }

    /// Solves `A x = b`.
    pub(crate) fn solve(&self, b: &[f64]) -> Vec<f64> {
        let mut x = Vec::new();
        self.solve_into(b, &mut x);
        x
    }

    /// [`Self::solve`] into `x`'s storage.
    ///
    /// Half-bandwidths up to [`MAX_WINDOW`] (the fits use at most 10);
    /// panics beyond.
    pub(crate) fn solve_into(&self, b: &[f64], x: &mut Vec<f64>) {
        assert_eq!(b.len(), self.n);
        x.clear();
        x.extend_from_slice(b);
        with_width!(
            self.w,
            |w, const W| solve_kernel::<W>(&self.band, x, w),
            else panic!("solve: half-bandwidth {} > {MAX_WINDOW}", self.w)
        );
    }

    /// `log det A = Σ log d_i` (for the Laplace evidence).
    pub(crate) fn log_det(&self) -> f64 {
        self.band.iter().step_by(self.w + 1).map(|d| d.ln()).sum()
    }

    /// The band of `A⁻¹` (same half-bandwidth), by Takahashi's recurrence
    /// `Σ_ij = δ_ij / d_i − Σ_{k>i} L_ki Σ_kj`, run from the last row up:
    /// every entry it reads lies inside the band.
    ///
    /// Half-bandwidths up to [`MAX_WINDOW`] (the fits use at most 10);
    /// panics beyond.
    pub(crate) fn inverse_band(&self) -> SymBanded {
        let mut s = SymBanded::zeros(self.n, self.w);
        let (l, n) = (&self.band, self.n);
        let out = &mut s.band;
        with_width!(
            self.w,
            |w, const W| inverse_kernel::<W>(l, out, n, w),
            else panic!("inverse_band: half-bandwidth {} > {MAX_WINDOW}", self.w)
        );
        s
    }
}

// The kernels. Row `i` of a band holds `(i, j)`, `j ∈ [i − w, i]`, at
// `i (w + 1) + (i − j)`: the diagonal first, then leftwards.

/// Runs `body` for every row `i` of an `n`-row band of half-bandwidth `w`,
/// with `up = min(w, i)` the rows it reaches above. The rows whose band
/// is whole on that side (all but the first `w`) run in a loop of their
/// own with `up = w`, so that with a literal `w` (see `with_width!`) the
/// body's inner loops there have a constant trip count and are unrolled;
/// the arithmetic, and its order, is the same in every row. A macro, not a
/// closure: a closure called from two loops is not inlined, and its loops
/// would keep their runtime bounds.
macro_rules! rows {
    ($n:expr, $w:expr, |$i:ident, $up:ident| $body:block) => {{
        let (n, w): (usize, usize) = ($n, $w);
        let head = w.min(n);
        for $i in 0..head {
            let $up = $i;
            $body
        }
        for $i in head..n {
            let $up = w;
            $body
        }
    }};
}

#[inline(always)]
fn mul_kernel(band: &[f64], x: &[f64], y: &mut [f64], w: usize) {
    let stride = w + 1;
    rows!(x.len(), w, |i, up| {
        let row = &band[i * stride..(i + 1) * stride];
        let mut yi = row[0] * x[i];
        for t in 1..=up {
            yi += row[t] * x[i - t];
            y[i - t] += row[t] * x[i];
        }
        y[i] += yi;
    });
}

/// `L D Lᵀ` in place, `w ≤ W`; `false` at a pivot that is not positive.
///
/// Right-looking: step `j` takes `d_j` and column `j` of `L` from the
/// block of rows `j ..= j + w` that the columns before it have updated,
/// then updates the rest of that block, `a_ik −= L_ij L_kj d_j`. The block
/// is kept as a window (in registers, for a literal `W`: `diagonal`, the
/// column below it, the `w × w` lower triangle beyond) and moves down a
/// row a step, taking the next row's entries from the band once; the band
/// is only written. (Left-looking, reading back the `L` entries just
/// stored, a pair loaded as one vector waited for the two stores still in
/// flight, as in [`solve_kernel`].)
#[inline(always)]
fn factor_kernel<const W: usize>(f: &mut [f64], n: usize, w: usize) -> bool {
    debug_assert!(w <= W);
    let stride = w + 1;
    let scale = (0..n)
        .map(|i| f[i * stride].abs())
        .fold(0.0_f64, f64::max)
        .max(f64::MIN_POSITIVE);
    // Entry (i, k), i ≥ k, of the band as given; zero past the last row.
    let entry = |f: &[f64], i: usize, k: usize| if i < n { f[i * stride + (i - k)] } else { 0.0 };
    // At step j: diagonal = a_jj, column[a] = a_{j+1+a, j}, and
    // block[a][b] = a_{j+1+a, j+1+b} (b ≤ a), as updated so far.
    let mut diagonal = if n > 0 { f[0] } else { 0.0 };
    let mut column = [0.0; W];
    let mut block = [[0.0; W]; W];
    for a in 0..w {
        column[a] = entry(f, 1 + a, 0);
        for b in 0..=a {
            block[a][b] = entry(f, 1 + a, 1 + b);
        }
    }
    for j in 0..n {
        let d = diagonal;
        if d.is_nan() || d <= 1e-300 * scale || !d.is_finite() {
            return false;
        }
        f[j * stride] = d;
        let mut l = [0.0; W];
        for a in 0..w {
            l[a] = column[a] / d;
        }
        for a in 0..w {
            for b in 0..=a {
                block[a][b] -= l[a] * column[b];
            }
        }
        for (a, v) in l.iter().enumerate().take(w.min(n - 1 - j)) {
            f[(j + 1 + a) * stride + 1 + a] = *v;
        }
        // Down a row: row j + 1 + w enters.
        let next = j + 1 + w;
        if w > 0 {
            diagonal = block[0][0];
            for a in 0..w - 1 {
                column[a] = block[a + 1][0];
                for b in 0..=a {
                    block[a][b] = block[a + 1][b + 1];
                }
            }
            column[w - 1] = entry(f, next, j + 1);
            for b in 0..w {
                block[w - 1][b] = entry(f, next, j + 2 + b);
            }
        } else {
            diagonal = entry(f, next, next);
        }
    }
    true
}

/// `L y = b`, then `D`, then `Lᵀ x = y`, `w ≤ W`. Each row needs the `w`
/// unknowns found just before it: they are kept in a window (in
/// registers, for a literal `W`) rather than read back from `x`, where
/// they had just been stored. (Read back, a pair of them loaded as one
/// vector could not be forwarded from the two stores still in flight,
/// and waited for them: this window made the noisy example tracks' `track`
/// solves 4-8 % faster in time, on a kernel of 8 % of their instructions,
/// and constant loops over it another 4-5 %.)
#[inline(always)]
fn solve_kernel<const W: usize>(band: &[f64], x: &mut [f64], w: usize) {
    debug_assert!(w <= W);
    let stride = w + 1;
    let n = x.len();
    // window[t − 1] = y_{i−t} (forward), x_{i+t} (backward).
    let mut window = [0.0; W];
    let shift = |window: &mut [f64; W], v: f64| {
        for t in (1..w).rev() {
            window[t] = window[t - 1];
        }
        if w > 0 {
            window[0] = v;
        }
    };
    // Every row loops over all w terms (a constant for a literal width),
    // the terms past the matrix's edge tested out: split into edge and
    // inner rows as elsewhere, the edge rows index the window by a
    // variable, which puts it in memory (where its pairs, loaded as
    // vectors, waited for their stores again). The backward pass needs no
    // fresh window: its last row reads none of it.
    for i in 0..n {
        let row = &band[i * stride..(i + 1) * stride];
        let up = w.min(i);
        let mut v = x[i];
        for t in 1..=w {
            if t <= up {
                v -= row[t] * window[t - 1];
            }
        }
        x[i] = v;
        shift(&mut window, v);
    }
    for i in (0..n).rev() {
        let down = w.min(n - 1 - i);
        let mut v = x[i] / band[i * stride];
        for t in 1..=w {
            if t <= down {
                v -= band[(i + t) * stride + t] * window[t - 1];
            }
        }
        x[i] = v;
        shift(&mut window, v);
    }
}

/// The widest band [`SymBanded::into_factor`], [`Factor::solve_into`] and
/// [`Factor::inverse_band`] take: their kernels keep a window of it on
/// the stack (`W` values for the solve, a `W × W` block for the factor and
/// the inverse: 32 KiB at this width).
pub(crate) const MAX_WINDOW: usize = 64;

/// Takahashi's recurrence from the last row up, `w ≤ W`. Row `i` needs
/// `Σ` on rows `i + 1 ..= i + w` only, all of it inside the band: that
/// block is kept as a dense window, so that row `i`'s off-diagonal entries
/// are one product of the window with `L`'s column below `d_i`,
/// `Σ_{i+a, i} = −Σ_t Σ_{i+a, i+t} L_{i+t, i}`, then its diagonal
/// `Σ_ii = 1 / d_i − Σ_t L_{i+t, i} Σ_{i+t, i}`, and the window moves up a
/// row. (Read from the band, `Σ_{i+a, i+t}` lies in row `a` or row `t`
/// depending on which is larger: that choice per term, and the index
/// arithmetic it needs, had cost 11 instructions a multiply-add.) Terms
/// past the end of the matrix are zeros in `L` and in the window, so every
/// row runs the same loops; subtracting them changes no value, and the
/// sums keep the order `t = 1, 2, ..`.
#[inline(always)]
fn inverse_kernel<const W: usize>(l: &[f64], s: &mut [f64], n: usize, w: usize) {
    debug_assert!(w <= W);
    let stride = w + 1;
    // window[a][b] = Σ_{i+1+a, i+1+b}, zero for rows past the last.
    let mut window = [[0.0; W]; W];
    for i in (0..n).rev() {
        let below = w.min(n - 1 - i);
        let mut column = [0.0; W];
        for (t, c) in column.iter_mut().enumerate().take(below) {
            *c = l[(i + 1 + t) * stride + t + 1];
        }
        let mut off = [0.0; W];
        for (o, row) in off.iter_mut().zip(&window).take(w) {
            let mut v = 0.0;
            for (x, c) in row.iter().zip(&column).take(w) {
                v -= c * x;
            }
            *o = v;
        }
        let mut diagonal = 1.0 / l[i * stride];
        for (c, o) in column.iter().zip(&off).take(w) {
            diagonal -= c * o;
        }
        s[i * stride] = diagonal;
        for (a, o) in off.iter().enumerate().take(below) {
            s[(i + 1 + a) * stride + a + 1] = *o;
        }
        // Up a row: rows i ..= i + w − 1.
        for a in (1..w).rev() {
            for b in (1..w).rev() {
                window[a][b] = window[a - 1][b - 1];
            }
        }
        for a in 1..w {
            window[a][0] = off[a - 1];
            window[0][a] = off[a - 1];
        }
        if w > 0 {
            window[0][0] = diagonal;
        }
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
        // Widths with kernels of their own (2, 3, 4, 6), others in the
        // 16-wide window (0: a diagonal, 12), bands wider than the matrix.
        for (n, w) in [
            (23, 4),
            (40, 2),
            (31, 6),
            (23, 3),
            (30, 12),
            (5, 6),
            (9, 0),
            (1, 3),
        ] {
            let (a, dense) = sample(n, w);
            let f = a.factor().expect("positive definite");
            let b: Vec<f64> = (0..n).map(|i| (i as f64).sin()).collect();
            let x = f.solve(&b);
            let y = a.mul(&x);
            let dense_y = &dense * nalgebra::DVector::from_column_slice(&x);
            for i in 0..n {
                assert!((y[i] - b[i]).abs() < 1e-12, "w = {w}: (A x)_{i}");
                assert!((y[i] - dense_y[i]).abs() < 1e-12, "w = {w}: mul at {i}");
            }
            let chol = dense.clone().cholesky().unwrap();
            let ld: f64 = chol.l().diagonal().iter().map(|d| 2.0 * d.ln()).sum();
            assert!((f.log_det() - ld).abs() < 1e-10, "w = {w}");
            let inv = dense.try_inverse().unwrap();
            let band = f.inverse_band();
            for i in 0..n {
                for j in i.saturating_sub(w)..=i {
                    let e = (band.get(i, j) - inv[(i, j)]).abs();
                    assert!(e < 1e-12, "w = {w}: ({i},{j})");
                }
            }
        }
    }

    #[test]
    fn interleave_component_and_trace_product_match_dense_algebra() {
        let m = 3;
        let parts: Vec<SymBanded> = (0..m)
            .map(|c| {
                let (mut p, _) = sample(9, 2);
                p.add(c, c.saturating_sub(1), 1.0 + c as f64);
                p
            })
            .collect();
        let all = SymBanded::interleave(&parts, 0.5);
        assert_eq!((all.dim(), all.w), (27, 6));
        for i in 0..27 {
            for j in 0..27 {
                let want = if i % m == j % m {
                    0.5 * parts[i % m].get(i / m, j / m)
                } else {
                    0.0
                };
                assert_eq!(all.get(i, j), want, "({i},{j})");
            }
        }
        for (c, part) in parts.iter().enumerate() {
            let back = all.component(c, m);
            for i in 0..9 {
                for j in 0..9 {
                    assert_eq!(back.get(i, j), 0.5 * part.get(i, j), "{c}: ({i},{j})");
                }
            }
        }
        let (a, da) = sample(17, 4);
        let (mut b, mut db) = (SymBanded::zeros(17, 4), DMatrix::zeros(17, 17));
        for i in 0..17_usize {
            for j in i.saturating_sub(4)..=i {
                let v = (i as f64 - 2.0 * j as f64).cos();
                b.add(i, j, v);
                db[(i, j)] = v;
                db[(j, i)] = v;
            }
        }
        let dense = (da * db).trace();
        assert!((a.trace_product(&b) - dense).abs() < 1e-12 * dense.abs().max(1.0));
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
