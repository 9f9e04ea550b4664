//! Angular rates against the analytic derivatives of a known motion.

use std::f64::consts::FRAC_PI_2;
use std::ops::ControlFlow;

use eapshape::rates::{finite_difference_rates, jacobian_rates};
use eapshape::report::ShapeReport;
use eapshape::solver::{solve_track, Method, SolveOptions};
use eapshape::{Chain, Point, TipTrack};

/// Non-uniform sample times over 0..4 s (a jittery camera clock).
fn uneven_times() -> Vec<f64> {
    let mut t = vec![0.0];
    for k in 1..200 {
        let h = 0.02 * (1.0 + 0.5 * ((k as f64) * 1.7).sin());
        t.push(t[k - 1] + h);
    }
    t
}

/// A known motion of a constant-curvature chain: every joint angle is
/// `κ(t) m_i` with `κ(t) = −0.04 (1 − e^{−t/τ})`, so
/// `θ_i(t) = π/2 + κ(t) A_i` and `ω_i = κ'(t) A_i`, `α_i = κ''(t) A_i`.
struct Motion {
    chain: Chain,
    arms_sum: Vec<f64>,
}

const TAU: f64 = 0.8;

impl Motion {
    fn new() -> Self {
        let chain = Chain::uniform(16, 20.0).unwrap();
        let mut acc = 0.0;
        let arms_sum = chain
            .joint_arms_mm()
            .iter()
            .map(|m| {
                acc += m;
                acc
            })
            .collect();
        Self { chain, arms_sum }
    }
    fn kappa(t: f64) -> (f64, f64, f64) {
        let e = (-t / TAU).exp();
        (-0.04 * (1.0 - e), -0.04 * e / TAU, 0.04 * e / (TAU * TAU))
    }
    fn theta(&self, t: f64) -> Vec<f64> {
        self.arms_sum
            .iter()
            .map(|a| FRAC_PI_2 + Self::kappa(t).0 * a)
            .collect()
    }
    fn omega(&self, t: f64) -> Vec<f64> {
        self.arms_sum.iter().map(|a| Self::kappa(t).1 * a).collect()
    }
    fn alpha(&self, t: f64) -> Vec<f64> {
        self.arms_sum.iter().map(|a| Self::kappa(t).2 * a).collect()
    }
}

fn max_error(a: &[Vec<f64>], b: impl Fn(usize) -> Vec<f64>, frames: std::ops::Range<usize>) -> f64 {
    frames
        .flat_map(|k| {
            a[k].iter()
                .zip(b(k))
                .map(|(x, y)| (x - y).abs())
                .collect::<Vec<_>>()
        })
        .fold(0.0, f64::max)
}

#[test]
fn finite_differences_match_the_analytic_rates() {
    let m = Motion::new();
    let t = uneven_times();
    let angles: Vec<Vec<f64>> = t.iter().map(|&t| m.theta(t)).collect();
    let rates = finite_difference_rates(&t, &angles);
    // Second-order formulas on ~0.02 s steps: errors of order h² κ''' A.
    let ev = max_error(&rates.velocity, |k| m.omega(t[k]), 1..t.len() - 1);
    let ea = max_error(&rates.acceleration, |k| m.alpha(t[k]), 2..t.len() - 2);
    let peak_omega = m.omega(0.0).iter().fold(0.0, |a: f64, b| a.max(b.abs()));
    let peak_alpha = m.alpha(0.0).iter().fold(0.0, |a: f64, b| a.max(b.abs()));
    assert!(
        ev < 2e-3 * peak_omega,
        "velocity error {ev} (peak {peak_omega})"
    );
    assert!(
        ea < 2e-2 * peak_alpha,
        "acceleration error {ea} (peak {peak_alpha})"
    );
}

#[test]
fn the_jacobian_method_is_exact_where_j_is_invertible() {
    // Two links: J is square, so ω = J⁻¹ v and α = J⁻¹ (a − J̇ ω) exactly.
    let chain = Chain::uniform(2, 20.0).unwrap();
    let theta = |t: f64| {
        vec![
            FRAC_PI_2 - 0.3 * t - 0.05 * t * t,
            FRAC_PI_2 - 0.7 * t + 0.1 * t * t,
        ]
    };
    let omega = |t: f64| vec![-0.3 - 0.1 * t, -0.7 + 0.2 * t];
    let alpha = [-0.1, 0.2];
    let l = 10.0;
    let mut v = Vec::new();
    let mut a = Vec::new();
    let ts = [0.3, 0.9, 1.4];
    for &t in &ts {
        let (th, w) = (theta(t), omega(t));
        let mut vel = Point::zeros();
        let mut acc = Point::zeros();
        for i in 0..2 {
            let (s, c) = th[i].sin_cos();
            vel += l * w[i] * Point::new(-s, c);
            acc += l * alpha[i] * Point::new(-s, c) - l * w[i] * w[i] * Point::new(c, s);
        }
        v.push(vel);
        a.push(acc);
    }
    let angles: Vec<Vec<f64>> = ts.iter().map(|&t| theta(t)).collect();
    let r = jacobian_rates(&chain, &angles, &v, &a);
    for (k, &t) in ts.iter().enumerate() {
        for i in 0..2 {
            assert!((r.velocity[k][i] - omega(t)[i]).abs() < 1e-9);
            assert!((r.acceleration[k][i] - alpha[i]).abs() < 1e-9);
        }
    }
}

#[test]
fn solved_tracks_carry_the_true_rates() {
    // Through the whole pipeline: the tip track of the known motion, solved
    // by AngleOPT (its zero-cost family contains the motion), reported with
    // finite-difference and Jacobian rates.
    let m = Motion::new();
    let t = uneven_times();
    let tips: Vec<Point> = t.iter().map(|&t| m.chain.tip(&m.theta(t))).collect();
    let track = TipTrack::new(
        t.clone(),
        tips.iter().map(|p| p.x).collect(),
        tips.iter().map(|p| p.y).collect(),
    )
    .unwrap();
    let options = SolveOptions {
        method: Method::AngleOpt,
        ..SolveOptions::default()
    };
    let solution = solve_track(&m.chain, &track, &options, |_| ControlFlow::Continue(())).unwrap();
    let report = ShapeReport::build(&m.chain, &t, &tips, &solution, None);
    let fd: Vec<Vec<f64>> = report
        .frames
        .iter()
        .map(|f| f.angular_velocity.clone())
        .collect();
    let peak = m.omega(0.0).iter().fold(0.0, |a: f64, b| a.max(b.abs()));
    let ev = max_error(&fd, |k| m.omega(t[k]), 1..t.len() - 1);
    assert!(ev < 2e-3 * peak, "pipeline velocity error {ev}");
    // The Jacobian method gives the minimum-norm rates that move the tip
    // the same way: the tip velocity they imply matches.
    for (k, f) in report.frames.iter().enumerate().skip(1).take(t.len() - 2) {
        let jac = m.chain.jacobian(&f.shape.angles);
        let implied = &jac * nalgebra::DVector::from_column_slice(&f.angular_velocity_jacobian);
        let tip_v = Point::new(f.tip_velocity[0], f.tip_velocity[1]);
        assert!(
            (Point::new(implied[0], implied[1]) - tip_v).norm() < 1e-9 * (1.0 + tip_v.norm()),
            "frame {k}"
        );
    }
}
