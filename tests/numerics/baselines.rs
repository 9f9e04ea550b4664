//! The paper's baselines: the analytic two-link solution against the law
//! of cosines, and the open-loop Jacobian's drift on a long track.

use crate::common;

use std::ops::ControlFlow;

use common::{Arc, Backbone, Noise};
use eapshape::solver::{solve_track, Method, SolveOptions, TrackSolver};
use eapshape::{Chain, FrameStatus, Point, TipTrack};

fn options(method: Method) -> SolveOptions {
    SolveOptions {
        method,
        ..SolveOptions::default()
    }
}

#[test]
fn analytic2_matches_the_closed_form() {
    let mut rng = Noise::new(3);
    for _ in 0..500 {
        let (l1, l2) = (2.0 + 10.0 * rng.uniform(), 2.0 + 10.0 * rng.uniform());
        let chain = Chain::from_lengths(vec![l1, l2]).unwrap();
        // A reachable target: a random distance within the annulus.
        let lo = (l1 - l2).abs() + 1e-3;
        let r = lo + (l1 + l2 - 2e-3 - lo) * rng.uniform();
        let phi = 0.2 + 2.7 * rng.uniform();
        let target = Point::new(r * phi.cos(), r * phi.sin());
        let mut solver = TrackSolver::new(&chain, &options(Method::Analytic2)).unwrap();
        let sol = solver.solve_frame(0.0, target);
        assert_eq!(sol.status, FrameStatus::Ok);
        assert!(sol.residual_mm < 1e-9, "{}", sol.residual_mm);
        // Law of cosines for the elbow, elbow branch following the bend.
        let q2 = sol.angles[1] - sol.angles[0];
        let c2 = (r * r - l1 * l1 - l2 * l2) / (2.0 * l1 * l2);
        assert!((q2.cos() - c2).abs() < 1e-9);
        assert!(
            q2 * target.x <= 1e-12,
            "elbow bends against the tip: q2 {q2}, x {}",
            target.x
        );
    }
}

#[test]
fn analytic2_reports_out_of_reach_and_refuses_other_chains() {
    let chain = Chain::uniform(2, 20.0).unwrap();
    let mut solver = TrackSolver::new(&chain, &options(Method::Analytic2)).unwrap();
    let sol = solver.solve_frame(0.0, Point::new(3.0, 24.0));
    assert_eq!(sol.status, FrameStatus::Unreachable);
    // Stretched straight towards the target: the closest pose.
    assert!((sol.residual_mm - (Point::new(3.0, 24.0).norm() - 20.0)).abs() < 1e-9);
    let e = TrackSolver::new(
        &Chain::uniform(16, 20.0).unwrap(),
        &options(Method::Analytic2),
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("needs links = 2, got 16"), "{e}");
}

#[test]
fn angleopt_on_two_links_agrees_with_the_closed_form() {
    let chain = Chain::uniform(2, 20.0).unwrap();
    for kappa in [-0.01, -0.03, -0.05, 0.02] {
        let target = Arc { kappa }.at(20.0);
        let a = TrackSolver::new(&chain, &options(Method::Analytic2))
            .unwrap()
            .solve_frame(0.0, target);
        let b = TrackSolver::new(&chain, &options(Method::AngleOpt))
            .unwrap()
            .solve_frame(0.0, target);
        for i in 0..2 {
            assert!(
                (a.angles[i] - b.angles[i]).abs() < 1e-9,
                "κ {kappa}: {:?} vs {:?}",
                a.angles,
                b.angles
            );
        }
    }
}

/// A long track (30 fps, 60 s) of a bend that rises, holds and relaxes.
fn long_track() -> TipTrack {
    let times: Vec<f64> = (0..1800).map(|k| k as f64 / 30.0).collect();
    let (mut x, mut y) = (Vec::new(), Vec::new());
    for t in &times {
        let kappa = -0.045 * (1.0 - (-t / 4.0).exp()) * (0.6 + 0.4 * (t / 9.0).cos());
        let p = Arc { kappa }.at(20.0);
        x.push(p.x);
        y.push(p.y);
    }
    TipTrack::new(times, x, y).unwrap()
}

#[test]
fn the_open_loop_jacobian_drifts_where_closed_loop_methods_do_not() {
    let track = long_track();
    let chain = Chain::uniform(16, 20.0).unwrap();
    let run = |m| {
        solve_track(&chain, &track, &options(m), |_| ControlFlow::Continue(()))
            .unwrap()
            .frames
    };
    let open = run(Method::Jacobian);
    let dls = run(Method::JacobianDls);
    let opt = run(Method::AngleOpt);
    let worst = |f: &[eapshape::FrameSolution], from: usize, to: usize| {
        f[from..to]
            .iter()
            .map(|s| s.residual_mm)
            .fold(0.0, f64::max)
    };
    let early = worst(&open, 0, 60);
    let late = worst(&open, 1200, 1800);
    eprintln!("open-loop jacobian: worst residual first 2 s {early:.4} mm, last 20 s {late:.4} mm");
    eprintln!(
        "jacobian-dls worst {:.2e} mm (last 20 s {:.2e}); angleopt worst {:.2e} mm",
        worst(&dls, 0, 1800),
        worst(&dls, 1200, 1800),
        worst(&opt, 0, 1800)
    );
    // The open loop accumulates error over the track (the paper's Table 2)...
    assert!(late > 0.2, "no drift: {late}");
    assert!(
        late > 5.0 * early,
        "error did not accumulate: {early} -> {late}"
    );
    // ...the closed-loop methods stay on the tip. DLS converges slowly
    // near the singular straight chain (the first frames), but its error
    // does not grow.
    assert!(worst(&dls, 0, 1800) < 1e-3);
    assert!(worst(&dls, 1200, 1800) < 1e-6);
    assert!(worst(&opt, 0, 1800) < 1e-6);
    assert!(opt.iter().all(|s| s.status == FrameStatus::Ok));
}

#[test]
fn constant_curvature_reproduces_arcs_and_flags_other_shapes() {
    let chain = Chain::uniform(16, 20.0).unwrap();
    let mut solver = TrackSolver::new(&chain, &options(Method::ConstantCurvature)).unwrap();
    // A tip the arc family passes through: that of the chain's own arc.
    let mut theta = vec![0.0; 16];
    let q = -0.05;
    let mut acc = std::f64::consts::FRAC_PI_2 + q / 2.0;
    for t in theta.iter_mut() {
        *t = acc;
        acc += q;
    }
    let target = chain.tip(&theta);
    let sol = solver.solve_frame(0.0, target);
    assert_eq!(sol.status, FrameStatus::Ok, "{sol:?}");
    for i in 0..16 {
        assert!((sol.angles[i] - theta[i]).abs() < 1e-9);
    }
    // A tip off the family (pulled in along the chord) is not reachable by
    // one curvature; the residual is the distance to the nearest arc tip.
    let off = target * 0.97;
    let sol = solver.solve_frame(1.0, off);
    assert_eq!(sol.status, FrameStatus::Unreachable);
    assert!(sol.residual_mm > 0.05);
}
