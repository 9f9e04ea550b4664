//! A thin, dense front to Clarabel for the small conic subproblems of the
//! general AngleOPT path.
//!
//! The subproblems have at most a few hundred variables, so the code builds
//! them densely (readable, like the math) and converts to Clarabel's CSC
//! form in one place.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};
use nalgebra::DMatrix;

/// A cone block of the constraint rows, in row order.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Cone {
    /// `rows · x ≤ rhs` for this many rows.
    Inequalities(usize),
    /// `‖(s_1..s_{k-1})‖ ≤ s_0` with `s = rhs − rows · x`, over `k` rows.
    SecondOrder(usize),
}

/// What came of a subproblem.
#[derive(Debug)]
pub(crate) enum Outcome {
    /// Solved (possibly to reduced accuracy): the primal solution `x` and
    /// the dual `z`, one multiplier per row.
    Solved {
        /// Primal solution.
        x: Vec<f64>,
        /// Dual solution, in row order.
        z: Vec<f64>,
    },
    /// The constraints admit no point.
    Infeasible,
    /// The solver gave up (numerical trouble or its iteration limit).
    Failed,
}

/// Minimises `½ xᵀ P x + qᵀ x` subject to the cone blocks over
/// `rows · x + s = rhs`. Only the upper triangle of `p` is read.
pub(crate) fn solve(
    p: &DMatrix<f64>,
    q: &[f64],
    rows: &[Vec<f64>],
    rhs: &[f64],
    cones: &[Cone],
) -> Outcome {
    let n = q.len();
    let upper: Vec<Vec<f64>> = (0..n)
        .map(|i| {
            (0..n)
                .map(|j| if j >= i { p[(i, j)] } else { 0.0 })
                .collect()
        })
        .collect();
    let p_csc = CscMatrix::from(upper.iter());
    let a_csc = if rows.is_empty() {
        CscMatrix::zeros((0, n))
    } else {
        CscMatrix::from(rows.iter())
    };
    let cones: Vec<SupportedConeT<f64>> = cones
        .iter()
        .filter_map(|c| match *c {
            Cone::Inequalities(0) => None,
            Cone::Inequalities(m) => Some(SupportedConeT::NonnegativeConeT(m)),
            Cone::SecondOrder(k) => Some(SupportedConeT::SecondOrderConeT(k)),
        })
        .collect();
    let settings = DefaultSettings {
        verbose: false,
        max_iter: 100,
        tol_gap_abs: 1e-11,
        tol_gap_rel: 1e-11,
        tol_feas: 1e-11,
        tol_ktratio: 1e-9,
        ..DefaultSettings::default()
    };
    let Ok(mut solver) = DefaultSolver::new(&p_csc, q, &a_csc, rhs, &cones, settings) else {
        return Outcome::Failed;
    };
    solver.solve();
    match solver.solution.status {
        SolverStatus::Solved | SolverStatus::AlmostSolved => Outcome::Solved {
            x: solver.solution.x,
            z: solver.solution.z,
        },
        SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
            Outcome::Infeasible
        }
        _ => Outcome::Failed,
    }
}

/// Whether `rows · x ≤ rhs` has any solution (a feasibility LP).
pub(crate) fn feasible(n: usize, rows: &[Vec<f64>], rhs: &[f64]) -> bool {
    if rows.is_empty() {
        return true;
    }
    // Minimise a tiny ‖x‖² so the problem is bounded whatever the rows.
    let p = DMatrix::identity(n, n) * 1e-6;
    matches!(
        solve(
            &p,
            &vec![0.0; n],
            rows,
            rhs,
            &[Cone::Inequalities(rows.len())]
        ),
        Outcome::Solved { .. }
    )
}
