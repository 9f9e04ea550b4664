//! Goldfarb and Idnani's dual active-set method for the small, strictly
//! convex QPs of AngleOPT's SQP.
//!
//! ```text
//! minimise   ½ xᵀ G x + aᵀ x
//! subject to E x = e,   C x ≤ d            (G positive definite)
//! ```
//!
//! Why a second QP solver beside Clarabel: an SQP subproblem of one
//! 16-link frame has 16 unknowns, two equalities and a few dozen rows, of
//! which a handful bind. An interior-point method pays for every row at
//! every one of its ~15 iterations and for its sparse set-up (about 100 µs
//! a subproblem here); the dual active-set method starts from the
//! unconstrained minimum and adds only the rows that bind, one at a time,
//! so a subproblem costs a few microseconds. It needs no feasible start,
//! which the SQP's first step (from a candidate that breaks a constraint)
//! could not give, and it detects an inconsistent set exactly.
//!
//! The projected directions come from a Cholesky factor of `G` and one of
//! the active rows' Gram matrix `M = Nᵀ G⁻¹ N` (at most 16 × 16 here),
//! which grows by a row when a constraint is added and is refactorised
//! from the dropped row on when one is dropped — instead of Goldfarb and
//! Idnani's updates of a QR factorisation by rotations: slower by a
//! constant, but short and easy to check, and the sizes keep it cheap. A warm start (the rows that bound
//! in the SQP's previous, similar subproblem) starts active; those whose
//! multipliers come out negative are dropped before the method goes on.
//!
//! Reference: D. Goldfarb and A. Idnani, "A numerically stable dual method
//! for solving strictly convex quadratic programs", Math. Programming 27
//! (1983), 1-33.

use nalgebra::{DMatrix, DVector};

use super::cholesky::Cholesky;
use super::{axpy, dot};

/// A constraint's normal counts as dependent on the active ones when its
/// G⁻¹-projection keeps less than this fraction of its G⁻¹-norm.
const DEPENDENT: f64 = 1e-12;
/// Rows violated by less than this (relative to the row's norm and the
/// size of its right-hand side) count as satisfied.
const FEASIBLE: f64 = 1e-12;

/// What came of a QP.
#[derive(Debug)]
pub(crate) enum Dense {
    /// The minimiser and the multipliers of `½ xᵀGx + aᵀx + λᵀ(Ex − e) +
    /// νᵀ(Cx − d)`, `ν ≥ 0`, zero on the rows that do not bind.
    Solved {
        x: DVector<f64>,
        equality_multipliers: Vec<f64>,
        row_multipliers: Vec<f64>,
        /// The rows that bind, a warm start for the next, similar QP.
        binding: Vec<usize>,
    },
    /// No point satisfies the constraints.
    Infeasible,
    /// `G` is not positive definite, the equalities are dependent, or the
    /// iteration limit was hit: the caller should use a more general solver.
    Failed,
}

/// Which constraint an active entry is.
#[derive(Debug, Clone, Copy)]
enum Row {
    /// Equality `k`, written with the sign that made it violated when it was
    /// added (GI's form `nᵀx ≥ b` with `n = sign · E_k`).
    Equality { k: usize, sign: f64 },
    /// Inequality row `j` of `C x ≤ d`, in GI's form `−C_j x ≥ −d_j`.
    Inequality(usize),
}

/// The active set: normals `N` (GI's form), `W = G⁻¹ N`, and the lower
/// Cholesky factor `R` of `M = Nᵀ W`, with one multiplier per entry, in
/// flat buffers allocated once per QP (a heap vector per row had put a
/// sixth of a noisy AngleOPT frame's instructions in the allocator). `R`
/// is packed row by row, row `i` at `i (i + 1) / 2`, and grows by a row
/// per added constraint; a row of `R` depends only on the entries before
/// it, so dropping entry `i` refactors rows `i..` alone.
struct Active {
    n: usize,
    rows: Vec<Row>,
    /// `q × n`, row-major.
    normals: Vec<f64>,
    /// GI's right-hand sides `b` (`nᵀx ≥ b`).
    rhs: Vec<f64>,
    /// `q × n`, row-major: each normal's `G⁻¹ n`.
    projected: Vec<f64>,
    multipliers: Vec<f64>,
    factor: Vec<f64>,
}

impl Active {
    fn new(n: usize) -> Self {
        // Independent active rows are at most n.
        let cap = n + 1;
        Self {
            n,
            rows: Vec::with_capacity(cap),
            normals: Vec::with_capacity(cap * n),
            rhs: Vec::with_capacity(cap),
            projected: Vec::with_capacity(cap * n),
            multipliers: Vec::with_capacity(cap),
            factor: Vec::with_capacity(cap * (cap + 1) / 2),
        }
    }

    fn len(&self) -> usize {
        self.rows.len()
    }

    /// Adds a row with `w = G⁻¹ n`; `false` when it is dependent on the
    /// active ones (its pivot vanishes), and then nothing changes.
    fn push(&mut self, row: Row, (normal, b): (&[f64], f64), w: &[f64], multiplier: f64) -> bool {
        if !extend_factor(&self.normals, self.n, &mut self.factor, normal, w) {
            return false;
        }
        self.rows.push(row);
        self.normals.extend_from_slice(normal);
        self.rhs.push(b);
        self.projected.extend_from_slice(w);
        self.multipliers.push(multiplier);
        true
    }

    /// Drops entry `i` and refactors the rows of `R` from `i` on.
    fn remove(&mut self, i: usize) -> bool {
        let n = self.n;
        self.rows.remove(i);
        self.rhs.remove(i);
        self.multipliers.remove(i);
        self.normals.drain(i * n..(i + 1) * n);
        self.projected.drain(i * n..(i + 1) * n);
        self.factor.truncate(i * (i + 1) / 2);
        for j in i..self.len() {
            let (before, rest) = self.normals.split_at(j * n);
            let w = &self.projected[j * n..(j + 1) * n];
            if !extend_factor(before, n, &mut self.factor, &rest[..n], w) {
                return false;
            }
        }
        true
    }

    /// Solves `M v = v₀` in place with the factor: forward, then backward.
    fn solve_gram(&self, v: &mut [f64]) {
        let q = self.len();
        let at = |i: usize| i * (i + 1) / 2;
        for i in 0..q {
            let row = &self.factor[at(i)..at(i) + i + 1];
            let s = dot(&row[..i], &v[..i]);
            v[i] = (v[i] - s) / row[i];
        }
        for i in (0..q).rev() {
            let mut vi = v[i];
            for k in i + 1..q {
                vi -= self.factor[at(k) + i] * v[k];
            }
            v[i] = vi / self.factor[at(i) + i];
        }
    }

    /// For a new normal `n` with `w = G⁻¹ n`: the primal direction
    /// `z = w − W r` (which keeps every active row where it is) and the dual
    /// direction `r = M⁻¹ Nᵀ w`, into `z` and `r`.
    fn directions(&self, w: &[f64], z: &mut [f64], r: &mut Vec<f64>) {
        let n = self.n;
        r.clear();
        r.extend(self.normals.chunks_exact(n).map(|nk| dot(nk, w)));
        self.solve_gram(r);
        z.copy_from_slice(w);
        for (wk, rk) in self.projected.chunks_exact(n).zip(r.iter()) {
            for (zj, wj) in z.iter_mut().zip(wk) {
                *zj -= rk * wj;
            }
        }
    }

    /// The minimiser over the active rows held as equalities, from the
    /// unconstrained minimum `x₀`: multipliers `u = M⁻¹ (b − Nᵀ x₀)`, point
    /// `x₀ + W u`, into `x`.
    fn minimise_from(&mut self, x0: &[f64], x: &mut [f64]) {
        let n = self.n;
        let mut u: Vec<f64> = self
            .normals
            .chunks_exact(n)
            .zip(&self.rhs)
            .map(|(nk, b)| b - dot(nk, x0))
            .collect();
        self.solve_gram(&mut u);
        x.copy_from_slice(x0);
        for (wk, uk) in self.projected.chunks_exact(n).zip(&u) {
            for (xj, wj) in x.iter_mut().zip(wk) {
                *xj += uk * wj;
            }
        }
        self.multipliers = u;
    }
}

/// Appends the next row of the packed factor `R` of the active set whose
/// normals are `normals` (row-major, `n` each) for a new normal with
/// `w = G⁻¹ normal`: `R l = Nᵀ w` forward, then the pivot `√(nᵀw − lᵀl)`.
/// `false`, and `R` as it was, when the pivot vanishes (the normal depends
/// on the active ones).
fn extend_factor(
    normals: &[f64],
    n: usize,
    factor: &mut Vec<f64>,
    normal: &[f64],
    w: &[f64],
) -> bool {
    let start = factor.len();
    for (i, ni) in normals.chunks_exact(n).enumerate() {
        let row = i * (i + 1) / 2;
        let (done, l) = factor.split_at(start);
        let s = dot(&done[row..row + i], l);
        let v = (dot(ni, w) - s) / done[row + i];
        factor.push(v);
    }
    let nw = dot(normal, w);
    let pivot = nw - factor[start..].iter().map(|v| v * v).sum::<f64>();
    // Also refuses a NaN pivot.
    if pivot.is_nan() || pivot <= DEPENDENT * nw {
        factor.truncate(start);
        return false;
    }
    factor.push(pivot.sqrt());
    true
}

/// Solves the QP of the module docs (see [`Dense`] for what comes back).
///
/// `warm` names rows expected to bind (say, the previous SQP step's): they
/// start active, those whose multipliers come out negative are dropped
/// again, and the method goes on from there — a valid dual start, so the
/// answer is the same, with fewer changes of the active set when the guess
/// is good.
pub(crate) fn solve(
    g: &DMatrix<f64>,
    a: &DVector<f64>,
    (eq_rows, eq_rhs): (&DMatrix<f64>, &[f64]),
    (rows, rhs): (&DMatrix<f64>, &[f64]),
    warm: &[usize],
) -> Dense {
    let n = g.nrows();
    let Some(inverse) = Cholesky::new(g) else {
        return Dense::Failed;
    };
    // The unconstrained minimum x₀ = −G⁻¹ a.
    let mut x0 = vec![0.0; n];
    inverse.solve(a.as_slice(), &mut x0);
    for v in &mut x0 {
        *v = -*v;
    }
    let mut x = x0.clone();
    let mut active = Active::new(n);
    let (mut normal, mut w, mut z, mut r) = (vec![0.0; n], vec![0.0; n], vec![0.0; n], Vec::new());
    // Row j of a column-major matrix, into `out`.
    let row_of = |m: &DMatrix<f64>, j: usize, sign: f64, out: &mut [f64]| {
        for (k, o) in out.iter_mut().enumerate() {
            *o = sign * m[(j, k)];
        }
    };

    // The equalities first, each by a full step (nothing can block it yet).
    for k in 0..eq_rows.nrows() {
        row_of(eq_rows, k, 1.0, &mut normal);
        let sign = if dot(&normal, &x) - eq_rhs[k] > 0.0 {
            -1.0
        } else {
            1.0
        };
        for v in &mut normal {
            *v *= sign;
        }
        let b = eq_rhs[k] * sign;
        inverse.solve(&normal, &mut w);
        active.directions(&w, &mut z, &mut r);
        let zn = dot(&z, &normal);
        if zn <= DEPENDENT * dot(&w, &normal) {
            return Dense::Failed;
        }
        let t = (b - dot(&normal, &x)) / zn;
        axpy(&mut x, t, &z);
        for (u, ri) in active.multipliers.iter_mut().zip(&r) {
            *u -= t * ri;
        }
        if !active.push(Row::Equality { k, sign }, (&normal, b), &w, t) {
            return Dense::Failed;
        }
    }

    // Each row's norm, summed column by column (the matrix is
    // column-major: a row is strided, a column contiguous).
    let mut norms = vec![0.0; rows.nrows()];
    for column in rows.as_slice().chunks_exact(rows.nrows().max(1)) {
        for (s, c) in norms.iter_mut().zip(column) {
            *s += c * c;
        }
    }
    for s in &mut norms {
        *s = s.sqrt();
    }
    let limit = 4 * (rows.nrows() + eq_rows.nrows()) + 20;
    let mut changes = 0;
    let mut is_active = vec![false; rows.nrows()];
    if !warm.is_empty() {
        for &j in warm {
            if j >= rows.nrows() || is_active[j] || norms[j] == 0.0 {
                continue;
            }
            row_of(rows, j, -1.0, &mut normal);
            inverse.solve(&normal, &mut w);
            if active.push(Row::Inequality(j), (&normal, -rhs[j]), &w, 0.0) {
                is_active[j] = true;
            }
        }
        loop {
            active.minimise_from(&x0, &mut x);
            let negative = active
                .rows
                .iter()
                .zip(&active.multipliers)
                .enumerate()
                .filter(|(_, (row, u))| matches!(row, Row::Inequality(_)) && **u < 0.0)
                .min_by(|(_, (_, u)), (_, (_, v))| u.total_cmp(v))
                .map(|(i, _)| i);
            let Some(i) = negative else { break };
            if let Row::Inequality(j) = active.rows[i] {
                is_active[j] = false;
            }
            if !active.remove(i) {
                return Dense::Failed;
            }
        }
    }
    let mut lhs = vec![0.0; rows.nrows()];
    loop {
        // The most violated row not yet active, relative to its norm.
        let mut worst: Option<(usize, f64)> = None;
        lhs.fill(0.0);
        for (column, xk) in rows.as_slice().chunks_exact(rows.nrows().max(1)).zip(&x) {
            axpy(&mut lhs, *xk, column);
        }
        for j in 0..rows.nrows() {
            if norms[j] == 0.0 || is_active[j] {
                continue;
            }
            let slack = (rhs[j] - lhs[j]) / norms[j];
            if slack < -FEASIBLE * (1.0 + rhs[j].abs() / norms[j])
                && worst.is_none_or(|(_, s)| slack < s)
            {
                worst = Some((j, slack));
            }
        }
        let Some((p, _)) = worst else {
            return solved(DVector::from_vec(x), &active, eq_rows.nrows(), rows.nrows());
        };
        row_of(rows, p, -1.0, &mut normal);
        let b = -rhs[p];
        inverse.solve(&normal, &mut w);
        let mut added = 0.0;
        loop {
            changes += 1;
            if changes > limit {
                return Dense::Failed;
            }
            active.directions(&w, &mut z, &mut r);
            // Partial step: the first active inequality whose multiplier
            // would reach zero.
            let mut partial = (f64::INFINITY, usize::MAX);
            for (i, row) in active.rows.iter().enumerate() {
                if matches!(row, Row::Inequality(_)) && r[i] > 0.0 {
                    let t = active.multipliers[i] / r[i];
                    if t < partial.0 {
                        partial = (t, i);
                    }
                }
            }
            // Full step: row p becomes satisfied with equality.
            let zn = dot(&z, &normal);
            let full = if zn > DEPENDENT * dot(&w, &normal) {
                (b - dot(&normal, &x)) / zn
            } else {
                f64::INFINITY
            };
            let t = partial.0.min(full);
            if t == f64::INFINITY {
                return Dense::Infeasible;
            }
            if full.is_finite() {
                axpy(&mut x, t, &z);
            }
            for (u, ri) in active.multipliers.iter_mut().zip(&r) {
                *u -= t * ri;
            }
            added += t;
            if full <= partial.0 {
                if !active.push(Row::Inequality(p), (&normal, b), &w, added) {
                    return Dense::Failed;
                }
                is_active[p] = true;
                break;
            }
            if let Row::Inequality(j) = active.rows[partial.1] {
                is_active[j] = false;
            }
            if !active.remove(partial.1) {
                return Dense::Failed;
            }
        }
    }
}

fn solved(x: DVector<f64>, active: &Active, equalities: usize, rows: usize) -> Dense {
    let mut equality_multipliers = vec![0.0; equalities];
    let mut row_multipliers = vec![0.0; rows];
    let mut binding = Vec::new();
    for (row, u) in active.rows.iter().zip(&active.multipliers) {
        match *row {
            // G x + a = Σ u n: an equality's λ is −u times its sign, an
            // inequality's ν is u (its GI normal is −C_j).
            Row::Equality { k, sign } => equality_multipliers[k] = -u * sign,
            Row::Inequality(j) => {
                row_multipliers[j] = u.max(0.0);
                binding.push(j);
            }
        }
    }
    Dense::Solved {
        x,
        equality_multipliers,
        row_multipliers,
        binding,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small deterministic generator, so the tests need no dependency.
    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (self.0 >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        }
    }

    /// The KKT conditions, checked directly: stationarity, feasibility,
    /// dual feasibility and complementarity.
    fn assert_kkt(
        g: &DMatrix<f64>,
        a: &DVector<f64>,
        (e_rows, e): (&DMatrix<f64>, &[f64]),
        (c_rows, d): (&DMatrix<f64>, &[f64]),
        out: &Dense,
    ) -> usize {
        let Dense::Solved {
            x,
            equality_multipliers: lambda,
            row_multipliers: nu,
            ..
        } = out
        else {
            panic!("not solved: {out:?}");
        };
        let grad = g * x
            + a
            + e_rows.transpose() * DVector::from_column_slice(lambda)
            + c_rows.transpose() * DVector::from_column_slice(nu);
        assert!(grad.amax() < 1e-8, "stationarity {}", grad.amax());
        for k in 0..e.len() {
            assert!((e_rows.row(k).dot(&x.transpose()) - e[k]).abs() < 1e-9);
        }
        for j in 0..d.len() {
            let slack = d[j] - c_rows.row(j).dot(&x.transpose());
            assert!(slack > -1e-9, "row {j} violated by {slack}");
            assert!(nu[j] >= 0.0);
            assert!(nu[j] * slack.abs() < 1e-8, "complementarity at {j}");
        }
        nu.iter().filter(|&&v| v > 0.0).count()
    }

    #[test]
    fn random_qps_meet_their_kkt_conditions() {
        let mut rng = Lcg(7);
        let mut binding = 0;
        for case in 0..200 {
            let n = 2 + case % 15;
            let b = DMatrix::from_fn(n, n, |_, _| rng.next());
            let g = &b * b.transpose() + DMatrix::identity(n, n) * 0.1;
            let a = DVector::from_fn(n, |_, _| rng.next() * 5.0);
            let me = case % 3;
            let e_rows = DMatrix::from_fn(me, n, |_, _| rng.next());
            // Rows with a margin around the origin, and equalities through a
            // point near it: a feasible set with rows that bind.
            let m = 3 * n;
            let c_rows = DMatrix::from_fn(m, n, |_, _| rng.next());
            let d: Vec<f64> = (0..m).map(|_| 0.5 + rng.next().abs()).collect();
            let point = DVector::from_fn(n, |_, _| rng.next() * 0.05);
            let e: Vec<f64> = (0..me)
                .map(|k| e_rows.row(k).dot(&point.transpose()))
                .collect();
            let out = solve(&g, &a, (&e_rows, &e), (&c_rows, &d), &[]);
            binding += assert_kkt(&g, &a, (&e_rows, &e), (&c_rows, &d), &out);
            // Warm starts, right and wrong, reach the same answer.
            let Dense::Solved {
                x: cold,
                binding: rows_that_bind,
                ..
            } = &out
            else {
                unreachable!()
            };
            let guess: Vec<usize> = (0..m).filter(|_| rng.next() > 0.3).collect();
            for warm in [rows_that_bind.clone(), guess] {
                let out = solve(&g, &a, (&e_rows, &e), (&c_rows, &d), &warm);
                assert_kkt(&g, &a, (&e_rows, &e), (&c_rows, &d), &out);
                let Dense::Solved { x, .. } = &out else {
                    unreachable!()
                };
                assert!((x - cold).amax() < 1e-8, "warm start moved the answer");
            }
        }
        // The cases exercise the active set, not only the unconstrained
        // minimum.
        assert!(binding > 200, "only {binding} rows bound over the cases");
    }

    #[test]
    fn an_inconsistent_set_is_infeasible() {
        // x ≤ −1 and −x ≤ −1 (x ≥ 1).
        let g = DMatrix::identity(1, 1);
        let a = DVector::zeros(1);
        let rows = DMatrix::from_row_slice(2, 1, &[1.0, -1.0]);
        let none = DMatrix::zeros(0, 1);
        let out = solve(&g, &a, (&none, &[]), (&rows, &[-1.0, -1.0]), &[]);
        assert!(matches!(out, Dense::Infeasible), "{out:?}");
    }

    #[test]
    fn an_indefinite_hessian_is_refused() {
        let g = DMatrix::from_row_slice(2, 2, &[1.0, 0.0, 0.0, -1.0]);
        let none = DMatrix::zeros(0, 2);
        let out = solve(&g, &DVector::zeros(2), (&none, &[]), (&none, &[]), &[]);
        assert!(matches!(out, Dense::Failed));
    }
}
