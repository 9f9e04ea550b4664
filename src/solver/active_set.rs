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
//! when one is dropped — instead of Goldfarb and Idnani's updates of a QR
//! factorisation by rotations: slower by a constant, but short and easy to
//! check, and the sizes keep it cheap. A warm start (the rows that bound
//! in the SQP's previous, similar subproblem) starts active; those whose
//! multipliers come out negative are dropped before the method goes on.
//!
//! Reference: D. Goldfarb and A. Idnani, "A numerically stable dual method
//! for solving strictly convex quadratic programs", Math. Programming 27
//! (1983), 1-33.

use nalgebra::{DMatrix, DVector};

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
/// Cholesky factor `R` of `M = Nᵀ W` (row-major, grown by one row per
/// added constraint, refactorised when one is dropped), with one
/// multiplier per entry.
struct Active {
    rows: Vec<Row>,
    normals: Vec<DVector<f64>>,
    /// GI's right-hand sides `b` (`nᵀx ≥ b`).
    rhs: Vec<f64>,
    projected: Vec<DVector<f64>>,
    multipliers: Vec<f64>,
    factor: Vec<Vec<f64>>,
}

impl Active {
    fn new() -> Self {
        Self {
            rows: Vec::new(),
            normals: Vec::new(),
            rhs: Vec::new(),
            projected: Vec::new(),
            multipliers: Vec::new(),
            factor: Vec::new(),
        }
    }

    /// Adds a row with `w = G⁻¹ n`; `false` when it is dependent on the
    /// active ones (its pivot vanishes), and then nothing changes.
    fn push(
        &mut self,
        row: Row,
        (normal, b): (DVector<f64>, f64),
        w: DVector<f64>,
        multiplier: f64,
    ) -> bool {
        let Some(factor_row) = self.factor_row(&normal, &w) else {
            return false;
        };
        self.factor.push(factor_row);
        self.rows.push(row);
        self.normals.push(normal);
        self.rhs.push(b);
        self.projected.push(w);
        self.multipliers.push(multiplier);
        true
    }

    /// The new row of `R` for a normal: `R l = Nᵀ w` forward, then the
    /// pivot `√(nᵀw − lᵀl)`.
    fn factor_row(&self, normal: &DVector<f64>, w: &DVector<f64>) -> Option<Vec<f64>> {
        let q = self.factor.len();
        let mut l = Vec::with_capacity(q + 1);
        for i in 0..q {
            let mut v = self.normals[i].dot(w);
            for (k, lk) in l.iter().enumerate() {
                v -= self.factor[i][k] * lk;
            }
            l.push(v / self.factor[i][i]);
        }
        let pivot = normal.dot(w) - l.iter().map(|v| v * v).sum::<f64>();
        // Also refuses a NaN pivot.
        if pivot.is_nan() || pivot <= DEPENDENT * normal.dot(w) {
            return None;
        }
        l.push(pivot.sqrt());
        Some(l)
    }

    /// Drops entry `i` and refactorises what is left.
    fn remove(&mut self, i: usize) -> bool {
        self.rows.remove(i);
        self.rhs.remove(i);
        let normals = std::mem::take(&mut self.normals);
        let projected = std::mem::take(&mut self.projected);
        self.multipliers.remove(i);
        self.factor.clear();
        for (j, (normal, w)) in normals.into_iter().zip(projected).enumerate() {
            if j == i {
                continue;
            }
            let Some(row) = self.factor_row(&normal, &w) else {
                return false;
            };
            self.factor.push(row);
            self.normals.push(normal);
            self.projected.push(w);
        }
        true
    }

    /// Solves `M v = v₀` in place with the factor: forward, then backward.
    fn solve_gram(&self, v: &mut [f64]) {
        let q = self.factor.len();
        for i in 0..q {
            for k in 0..i {
                v[i] -= self.factor[i][k] * v[k];
            }
            v[i] /= self.factor[i][i];
        }
        for i in (0..q).rev() {
            for k in i + 1..q {
                v[i] -= self.factor[k][i] * v[k];
            }
            v[i] /= self.factor[i][i];
        }
    }

    /// For a new normal `n` with `w = G⁻¹ n`: the primal direction
    /// `z = w − W r` (which keeps every active row where it is) and the dual
    /// direction `r = M⁻¹ Nᵀ w`.
    fn directions(&self, w: &DVector<f64>) -> (DVector<f64>, Vec<f64>) {
        let mut r: Vec<f64> = self.normals.iter().map(|n| n.dot(w)).collect();
        self.solve_gram(&mut r);
        let mut z = w.clone();
        for (wi, ri) in self.projected.iter().zip(&r) {
            z.axpy(-ri, wi, 1.0);
        }
        (z, r)
    }

    /// The minimiser over the active rows held as equalities, from the
    /// unconstrained minimum `x₀`: multipliers `u = M⁻¹ (b − Nᵀ x₀)`, point
    /// `x₀ + W u`.
    fn minimise_from(&mut self, x0: &DVector<f64>) -> DVector<f64> {
        let mut u: Vec<f64> = self
            .normals
            .iter()
            .zip(&self.rhs)
            .map(|(n, b)| b - n.dot(x0))
            .collect();
        self.solve_gram(&mut u);
        let mut x = x0.clone();
        for (wi, ui) in self.projected.iter().zip(&u) {
            x.axpy(*ui, wi, 1.0);
        }
        self.multipliers = u;
        x
    }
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
    let Some(chol) = g.clone().cholesky() else {
        return Dense::Failed;
    };
    let mut x = -chol.solve(a);
    let mut active = Active::new();

    // The equalities first, each by a full step (nothing can block it yet).
    for k in 0..eq_rows.nrows() {
        let row: DVector<f64> = eq_rows.row(k).transpose();
        let sign = if row.dot(&x) - eq_rhs[k] > 0.0 {
            -1.0
        } else {
            1.0
        };
        let normal = row * sign;
        let b = eq_rhs[k] * sign;
        let w = chol.solve(&normal);
        let (z, r) = active.directions(&w);
        let zn = z.dot(&normal);
        if zn <= DEPENDENT * w.dot(&normal) {
            return Dense::Failed;
        }
        let t = (b - normal.dot(&x)) / zn;
        x.axpy(t, &z, 1.0);
        for (u, ri) in active.multipliers.iter_mut().zip(&r) {
            *u -= t * ri;
        }
        if !active.push(Row::Equality { k, sign }, (normal, b), w, t) {
            return Dense::Failed;
        }
    }

    let norms: Vec<f64> = (0..rows.nrows()).map(|j| rows.row(j).norm()).collect();
    let limit = 4 * (rows.nrows() + eq_rows.nrows()) + 20;
    let mut changes = 0;
    let mut is_active = vec![false; rows.nrows()];
    if !warm.is_empty() {
        let x0 = -chol.solve(a);
        for &j in warm {
            if j >= rows.nrows() || is_active[j] || norms[j] == 0.0 {
                continue;
            }
            let normal: DVector<f64> = -rows.row(j).transpose();
            let w = chol.solve(&normal);
            if active.push(Row::Inequality(j), (normal, -rhs[j]), w, 0.0) {
                is_active[j] = true;
            }
        }
        loop {
            x = active.minimise_from(&x0);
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
    loop {
        // The most violated row not yet active, relative to its norm.
        let mut worst: Option<(usize, f64)> = None;
        let lhs = rows * &x;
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
            return solved(x, &active, eq_rows.nrows(), rows.nrows());
        };
        let normal: DVector<f64> = -rows.row(p).transpose();
        let b = -rhs[p];
        let w = chol.solve(&normal);
        let mut added = 0.0;
        loop {
            changes += 1;
            if changes > limit {
                return Dense::Failed;
            }
            let (z, r) = active.directions(&w);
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
            let zn = z.dot(&normal);
            let full = if zn > DEPENDENT * w.dot(&normal) {
                (b - normal.dot(&x)) / zn
            } else {
                f64::INFINITY
            };
            let t = partial.0.min(full);
            if t == f64::INFINITY {
                return Dense::Infeasible;
            }
            if full.is_finite() {
                x.axpy(t, &z, 1.0);
            }
            for (u, ri) in active.multipliers.iter_mut().zip(&r) {
                *u -= t * ri;
            }
            added += t;
            if full <= partial.0 {
                if !active.push(Row::Inequality(p), (normal, b), w, added) {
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
