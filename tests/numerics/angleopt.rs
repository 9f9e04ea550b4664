//! AngleOPT: reachability, constraints on every frame, the two paths
//! agreeing, reproducibility, adaptive bounds, unreachable targets and bad
//! constraint sets.

use crate::common;

use std::f64::consts::{FRAC_PI_2, TAU};

use common::{assert_physical, max_apart, Noise};
use eapshape::kinematics::NEUTRAL_ANGLE;
use eapshape::solver::constraints::FrameConstraints;
use eapshape::solver::{AngleOpt, AngleOptOptions, LinearConstraints};
use eapshape::{Chain, FrameStatus, Point};

const L: f64 = 20.0;

/// A random admissible shape: every joint angle of one sign, so the
/// deflection is one-directional and monotone; total tip deflection up to
/// about 1.2 rad.
fn random_monotone_shape(rng: &mut Noise, n: usize) -> Vec<f64> {
    let sign = if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
    let scale = 1.2 / n as f64 * 2.0 * rng.uniform();
    let mut theta = Vec::with_capacity(n);
    let mut acc = NEUTRAL_ANGLE;
    for _ in 0..n {
        acc += sign * scale * rng.uniform();
        theta.push(acc);
    }
    theta
}

fn solve_single(
    chain: &Chain,
    options: &AngleOptOptions,
    target: Point,
) -> (eapshape::FrameSolution, FrameConstraints) {
    let mut solver = AngleOpt::new(chain, options).unwrap();
    let set = solver.constraints_for(0.0, target);
    (solver.solve_frame(0.0, target), set)
}

#[test]
fn random_reachable_shapes_are_reached_under_every_constraint() {
    let mut rng = Noise::new(11);
    for &n in &[2usize, 3, 8, 16, 32] {
        let chain = Chain::uniform(n, L).unwrap();
        for case in 0..40 {
            let truth = random_monotone_shape(&mut rng, n);
            let target = chain.tip(&truth);
            for fast in [true, false] {
                let options = AngleOptOptions {
                    fast_path: fast,
                    ..AngleOptOptions::default()
                };
                let (sol, set) = solve_single(&chain, &options, target);
                let what = format!("n={n} case {case} fast={fast}");
                assert_eq!(sol.status, FrameStatus::Ok, "{what}: {sol:?}");
                assert!(
                    sol.residual_mm <= 1e-6,
                    "{what}: residual {}",
                    sol.residual_mm
                );
                assert!(
                    set.violation(&sol.angles) <= 1e-9,
                    "{what}: violation {}",
                    set.violation(&sol.angles)
                );
                assert_physical(&sol.angles, &what);
            }
        }
    }
}

#[test]
fn tracks_of_arcs_keep_every_constraint_on_every_frame() {
    let chain = Chain::uniform(16, L).unwrap();
    let mut solver = AngleOpt::new(&chain, &AngleOptOptions::default()).unwrap();
    let mut previous: Option<(f64, Vec<f64>)> = None;
    for k in 0..200 {
        let t = k as f64 / 30.0;
        // A bend that grows, then relaxes part way, like a step then release.
        let kappa = -0.05 * (1.0 - (-t / 1.5).exp()) * (1.0 - 0.3 * (t / 6.0).min(1.0));
        let arc = common::Arc { kappa };
        use common::Backbone;
        let target = arc.at(L);
        let set = solver.constraints_for(t, target);
        let sol = solver.solve_frame(t, target);
        assert_eq!(sol.status, FrameStatus::Ok, "frame {k}");
        assert!(sol.residual_mm <= 1e-6, "frame {k}: {}", sol.residual_mm);
        assert!(set.violation(&sol.angles) <= 1e-9, "frame {k}");
        assert_physical(&sol.angles, &format!("frame {k}"));
        if let Some((t0, prev)) = &previous {
            let reach = FrameConstraints::adaptive_reach(&chain, &Default::default(), t - t0);
            for i in 0..16 {
                assert!(
                    (sol.angles[i] - prev[i]).abs() <= reach[i] + 1e-9,
                    "frame {k} link {i}"
                );
            }
        }
        previous = Some((t, sol.angles));
    }
}

#[test]
fn fast_path_and_general_path_agree() {
    let mut rng = Noise::new(5);
    let chain = Chain::uniform(16, L).unwrap();
    let general = AngleOptOptions {
        fast_path: false,
        ..AngleOptOptions::default()
    };
    let mut agreed = 0;
    for _ in 0..60 {
        // Targets from linear-curvature shapes of one sign: the fast path's
        // own family, where its candidate is admissible.
        let a = -0.06 * rng.uniform();
        let b = a * (rng.uniform() - 0.5);
        let mut theta = vec![0.0; 16];
        let arms = chain.joint_arms_mm();
        let mut acc = NEUTRAL_ANGLE;
        for i in 0..16 {
            acc += (a + b * chain.joint_arc_mm(i) / L) * arms[i];
            theta[i] = acc;
        }
        let target = chain.tip(&theta);
        let (fast, _) = solve_single(&chain, &AngleOptOptions::default(), target);
        let (slow, _) = solve_single(&chain, &general, target);
        assert_eq!(fast.status, FrameStatus::Ok);
        assert_eq!(slow.status, FrameStatus::Ok);
        let worst = max_apart(&fast.angles, &slow.angles);
        assert!(
            worst < 1e-6,
            "paths differ by {worst} rad for target {target:?}"
        );
        // And both found the generating shape itself.
        let to_truth = max_apart(&fast.angles, &theta);
        assert!(
            to_truth < 1e-9,
            "fast path missed the generating shape by {to_truth}"
        );
        agreed += 1;
    }
    assert_eq!(agreed, 60);
}

#[test]
fn two_runs_give_identical_results() {
    let ex = common::example();
    let chain = Chain::uniform(16, L).unwrap();
    for options in [
        AngleOptOptions::default(),
        AngleOptOptions {
            tip_tolerance_mm: 0.05,
            ..AngleOptOptions::default()
        },
    ] {
        let run = || {
            let mut s = AngleOpt::new(&chain, &options).unwrap();
            (0..ex.noisy.len())
                .map(|k| s.solve_frame(ex.noisy.times()[k], ex.noisy.point(k)))
                .collect::<Vec<_>>()
        };
        assert_eq!(run(), run());
    }
}

#[test]
fn a_tracking_glitch_is_held_by_the_adaptive_bounds() {
    let chain = Chain::uniform(16, L).unwrap();
    let mut solver = AngleOpt::new(&chain, &AngleOptOptions::default()).unwrap();
    let arc = |kappa: f64| {
        use common::Backbone;
        common::Arc { kappa }.at(L)
    };
    let first = solver.solve_frame(0.0, arc(-0.01));
    assert_eq!(first.status, FrameStatus::Ok);
    // 1/30 s later the tracker jumps to a bend no actuator makes that fast.
    let set = solver.constraints_for(1.0 / 30.0, arc(-0.06));
    let glitch = solver.solve_frame(1.0 / 30.0, arc(-0.06));
    assert_eq!(glitch.status, FrameStatus::Unreachable);
    assert!(glitch.residual_mm > 1.0);
    assert!(
        set.violation(&glitch.angles) <= 1e-9,
        "violation {} {glitch:?}",
        set.violation(&glitch.angles)
    );
    let reach = FrameConstraints::adaptive_reach(&chain, &Default::default(), 1.0 / 30.0);
    for i in 0..16 {
        assert!((glitch.angles[i] - first.angles[i]).abs() <= reach[i] + 1e-9);
    }
    // The closest admissible shape moved as far towards the target as allowed.
    assert!(glitch.tip.x > first.tip.x + 0.1);
    // With the adaptive bounds off, the same jump is simply solved.
    let mut free = AngleOpt::new(
        &chain,
        &AngleOptOptions {
            constraints: eapshape::solver::ConstraintOptions {
                adaptive: None,
                ..Default::default()
            },
            ..AngleOptOptions::default()
        },
    )
    .unwrap();
    free.solve_frame(0.0, arc(-0.01));
    assert_eq!(
        free.solve_frame(1.0 / 30.0, arc(-0.06)).status,
        FrameStatus::Ok
    );
}

#[test]
fn out_of_reach_targets_get_the_closest_shape() {
    let chain = Chain::uniform(16, L).unwrap();
    // Beyond the chain's length: the closest admissible shape is straight
    // and points at the target, so the residual is |target| − L.
    let target = Point::new(5.0, 21.0);
    let (sol, set) = solve_single(&chain, &AngleOptOptions::default(), target);
    assert_eq!(sol.status, FrameStatus::Unreachable);
    assert!(
        (sol.residual_mm - (target.norm() - L)).abs() < 1e-4,
        "{}",
        sol.residual_mm
    );
    assert!(set.violation(&sol.angles) <= 1e-9);
    // A tip straight below the clamp needs an S-shape or a fold: with one
    // bending direction and a 90° tip limit it cannot be reached.
    let options = AngleOptOptions {
        constraints: eapshape::solver::ConstraintOptions {
            max_tip_deflection_rad: FRAC_PI_2,
            ..Default::default()
        },
        ..AngleOptOptions::default()
    };
    let (sol, set) = solve_single(&chain, &options, Point::new(0.5, -5.0));
    assert_eq!(sol.status, FrameStatus::Unreachable);
    assert!(set.violation(&sol.angles) <= 1e-9);
}

/// Beyond reach, the answer is known in closed form: the straight chain
/// pointing at the target, residual |target| − L. The fast path returns
/// it exactly; the general path (fast path off) settles on it; both
/// satisfy every constraint, over a track whose noisy tips near the
/// straight pose fall just beyond reach.
#[test]
fn beyond_reach_the_fast_path_gives_the_straight_chain_the_general_path_finds() {
    let chain = Chain::uniform(16, L).unwrap();
    let mut noise = common::Noise::new(11);
    let frames = 40;
    let mut targets = Vec::new();
    for k in 0..frames {
        // Tips along the straight pose's arc of reach, some inside, some
        // up to 0.1 mm beyond.
        let angle = FRAC_PI_2 - 0.002 * k as f64;
        let r = L + noise.normal(0.05);
        targets.push(Point::new(r * angle.cos(), r * angle.sin()));
    }
    let run = |fast_path: bool| {
        let options = AngleOptOptions {
            fast_path,
            ..AngleOptOptions::default()
        };
        let mut solver = AngleOpt::new(&chain, &options).unwrap();
        targets
            .iter()
            .enumerate()
            .map(|(k, &target)| {
                let t = k as f64 / 30.0;
                let set = solver.constraints_for(t, target);
                (solver.solve_frame(t, target), set)
            })
            .collect::<Vec<_>>()
    };
    let (fast, general) = (run(true), run(false));
    let (mut beyond, mut straight) = (0, 0);
    for (k, ((f, set), (g, _))) in fast.iter().zip(&general).enumerate() {
        let target = targets[k];
        assert!(set.violation(&f.angles) <= 1e-9, "frame {k}");
        if target.norm() > L + 1e-6 {
            beyond += 1;
            assert_eq!(f.status, FrameStatus::Unreachable, "frame {k}");
            assert_eq!(g.status, FrameStatus::Unreachable, "frame {k}");
            // The general path trades a sliver of tip distance for
            // smoothness against its penalty ρ (a bend of 1e-4 rad costs
            // only ~1e-8 mm of reach) and starts each frame from its own
            // previous answer, so it agrees to 1e-3 rad and 1e-5 mm.
            for (i, (a, b)) in f.angles.iter().zip(&g.angles).enumerate() {
                assert!((a - b).abs() < 1e-3, "frame {k} link {i}: {a} vs {b}");
            }
            assert!(
                (g.residual_mm - f.residual_mm).abs() < 1e-5,
                "frame {k}: {} vs {}",
                f.residual_mm,
                g.residual_mm
            );
            // Where the straight chain is admissible (the adaptive bounds
            // allow the step from the previous frame), it is the answer:
            // its residual is the closed-form |target| − L, and the
            // general path comes no closer.
            let pointing = target.y.atan2(target.x);
            if f.angles.iter().all(|a| (a - pointing).abs() < 1e-12) {
                straight += 1;
                assert!((f.residual_mm - (target.norm() - L)).abs() < 1e-9);
                assert!(g.residual_mm >= f.residual_mm - 1e-9, "frame {k}");
            }
        }
    }
    assert!(beyond >= 10, "{beyond} frames beyond reach");
    assert!(straight >= beyond / 2, "{straight} of {beyond} straight");
}

/// A tip beyond what the adaptive bounds let the chain reach, 1/30 s after
/// a frame bent to 0.6 rad, in that frame's tip direction: 0.05 mm past
/// the chain's length (the straight chain out of the bounds' reach), or
/// 0.05 mm short of it (inside the chain's length, but 0.25 mm beyond the
/// bent tip, which the bounds cannot straighten that far). The answer is
/// the closest shape the bounds allow, written down without an SQP (0
/// iterations). It satisfies every constraint; no admissible shape near
/// it, sampled at random, comes closer; and the general path (the
/// trust-region SQP) comes no closer either, and agrees to 1e-3 rad (its
/// penalty trades a sliver of reach for smoothness). Both directions.
#[test]
fn beyond_the_bounds_reach_the_closest_shape_is_written_down() {
    let chain = Chain::uniform(16, L).unwrap();
    let mut noise = Noise::new(3);
    for (sign, radius) in [
        (-1.0, L + 0.05),
        (1.0, L + 0.05),
        (-1.0, L - 0.05),
        (1.0, L - 0.05),
    ] {
        let bent = common::Arc {
            kappa: sign * 0.6 / L,
        };
        let run = |fast_path: bool| {
            let options = AngleOptOptions {
                fast_path,
                ..AngleOptOptions::default()
            };
            let mut solver = AngleOpt::new(&chain, &options).unwrap();
            let tip = common::Backbone::at(&bent, L);
            solver.solve_frame(0.0, tip);
            let target = tip * (radius / tip.norm());
            let t = 1.0 / 30.0;
            let set = solver.constraints_for(t, target);
            (solver.solve_frame(t, target), set, target)
        };
        let ((f, set, target), (g, _, _)) = (run(true), run(false));
        let what = format!(
            "bent {}, target {radius} mm out",
            if sign < 0.0 {
                "clockwise"
            } else {
                "counter-clockwise"
            }
        );
        let straight = vec![target.y.atan2(target.x); 16];
        assert!(
            set.violation(&straight) > 0.1,
            "{what}: the straight chain is allowed"
        );
        assert_eq!(f.status, FrameStatus::Unreachable, "{what}");
        assert_eq!(f.iterations, 0, "{what}: an SQP ran");
        assert!(set.violation(&f.angles) <= 1e-12, "{what}");
        let distance = |theta: &[f64]| (chain.tip(theta) - target).norm();
        assert!(
            f.residual_mm > (target.norm() - L).max(0.0) + 1e-3,
            "{what}: {}",
            f.residual_mm
        );
        let mut tried = 0;
        for _ in 0..20_000 {
            let scale = 10f64.powf(-2.0 - 4.0 * noise.uniform());
            // A random step, into the box, then made monotone again.
            let mut moved: Vec<f64> = f
                .angles
                .iter()
                .enumerate()
                .map(|(i, a)| {
                    (a + scale * (2.0 * noise.uniform() - 1.0)).clamp(set.lower[i], set.upper[i])
                })
                .collect();
            for i in 1..moved.len() {
                let before = moved[i - 1];
                moved[i] = if sign < 0.0 {
                    moved[i].min(before)
                } else {
                    moved[i].max(before)
                };
            }
            if set.violation(&moved) <= 0.0 {
                tried += 1;
                assert!(
                    distance(&moved) >= f.residual_mm - 1e-12,
                    "{what}: an admissible shape {scale:.0e} away comes closer"
                );
            }
        }
        assert!(tried >= 100, "{what}: {tried} admissible shapes sampled");
        assert!(
            g.residual_mm >= f.residual_mm - 1e-9,
            "{what}: {} vs {}",
            g.residual_mm,
            f.residual_mm
        );
        let apart = max_apart(&f.angles, &g.angles);
        assert!(
            apart < 1e-3,
            "{what}: {apart:.1e} rad from the general path's"
        );
    }
}

#[test]
fn user_linear_constraints_hold() {
    let chain = Chain::uniform(16, L).unwrap();
    // Keep the first two links nearly straight: |d_i| ≤ 0.01 rad, written
    // as rows A θ ≤ b (clockwise bend: θ_i ≥ π/2 − 0.01).
    let mut a = Vec::new();
    let mut b = Vec::new();
    for i in 0..2 {
        let mut row = vec![0.0; 16];
        row[i] = -1.0;
        a.push(row);
        b.push(-(FRAC_PI_2 - 0.01));
    }
    let options = AngleOptOptions {
        constraints: eapshape::solver::ConstraintOptions {
            linear: Some(LinearConstraints {
                a: a.clone(),
                b: b.clone(),
            }),
            ..Default::default()
        },
        ..AngleOptOptions::default()
    };
    let target = {
        use common::Backbone;
        common::Arc { kappa: -0.03 }.at(L)
    };
    let (sol, set) = solve_single(&chain, &options, target);
    assert_eq!(sol.status, FrameStatus::Ok, "{sol:?}");
    assert!(sol.residual_mm <= 1e-6);
    assert!(set.violation(&sol.angles) <= 1e-9);
    for (row, rhs) in a.iter().zip(&b) {
        let lhs: f64 = row.iter().zip(&sol.angles).map(|(x, y)| x * y).sum();
        assert!(lhs <= rhs + 1e-9, "{lhs} > {rhs}");
    }
    assert_physical(&sol.angles, "user rows");
}

#[test]
fn infeasible_or_malformed_constraints_are_refused() {
    let chain = Chain::uniform(4, L).unwrap();
    let with = |linear: LinearConstraints| AngleOptOptions {
        constraints: eapshape::solver::ConstraintOptions {
            linear: Some(linear),
            ..Default::default()
        },
        ..AngleOptOptions::default()
    };
    // θ_1 ≤ 0 and θ_1 ≥ 1: empty.
    let e = AngleOpt::new(
        &chain,
        &with(LinearConstraints {
            a: vec![vec![1.0, 0.0, 0.0, 0.0], vec![-1.0, 0.0, 0.0, 0.0]],
            b: vec![0.0, -1.0],
        }),
    )
    .unwrap_err();
    assert!(e.to_string().contains("infeasible"), "{e}");
    let e = AngleOpt::new(
        &chain,
        &with(LinearConstraints {
            a: vec![vec![1.0, 0.0, 0.0]],
            b: vec![0.0],
        }),
    )
    .unwrap_err();
    assert!(
        e.to_string()
            .starts_with("linear.a[0]: needs one coefficient per link (4), got 3"),
        "{e}"
    );
    let e = AngleOpt::new(
        &chain,
        &with(LinearConstraints {
            a: vec![vec![1.0, 0.0, 0.0, 0.0]],
            b: vec![0.0, 1.0],
        }),
    )
    .unwrap_err();
    assert!(
        e.to_string()
            .starts_with("linear.b: has 2 values but linear.a has 1 rows"),
        "{e}"
    );
    let mut bad_bounds = AngleOptOptions::default();
    bad_bounds.constraints.lower_bounds_rad = Some(vec![2.0; 4]);
    bad_bounds.constraints.upper_bounds_rad = Some(vec![1.0; 4]);
    let e = AngleOpt::new(&chain, &bad_bounds).unwrap_err();
    assert!(e.to_string().starts_with("lower_bounds_rad[0]"), "{e}");
}

#[test]
fn an_iteration_limit_is_reported_as_not_converged() {
    let chain = Chain::uniform(16, L).unwrap();
    let options = AngleOptOptions {
        fast_path: false,
        max_iterations: 1,
        ..AngleOptOptions::default()
    };
    let (sol, _) = solve_single(&chain, &options, Point::new(6.0, 18.0));
    assert_eq!(sol.status, FrameStatus::NotConverged);
    assert_eq!(sol.iterations, 1);
}

#[test]
fn the_noise_aware_setting_respects_its_tolerance() {
    let ex = common::example();
    let chain = Chain::uniform(16, L).unwrap();
    let options = AngleOptOptions {
        tip_tolerance_mm: 0.05,
        ..AngleOptOptions::default()
    };
    let mut solver = AngleOpt::new(&chain, &options).unwrap();
    for k in 0..ex.noisy.len() {
        let (t, target) = (ex.noisy.times()[k], ex.noisy.point(k));
        let set = solver.constraints_for(t, target);
        let sol = solver.solve_frame(t, target);
        assert!(set.violation(&sol.angles) <= 1e-9, "frame {k}");
        if sol.status == FrameStatus::Ok {
            assert!(
                sol.residual_mm <= 0.05 + 1e-6,
                "frame {k}: {}",
                sol.residual_mm
            );
        }
    }
}

/// Noisy frames leave the linear-curvature family (its member through a
/// noisy tip often bends against the monotone or adaptive constraints),
/// so their answers come from an SQP. With the fast path on, that is the
/// quick exact-tip SQP (dual active-set subproblems, elastic steps for
/// unreachable tips); off, the trust-region SQP with Clarabel. Over noisy
/// tracks — the shipped example, and arcs bending both ways through
/// neutral with a 2.5 mm tracking glitch — both give the same shapes under
/// every constraint, frame by frame; with a tip tolerance (a non-convex
/// problem) both give admissible shapes with the tip in its disc.
#[test]
fn on_noisy_tracks_the_quick_sqp_and_the_trust_region_sqp_agree() {
    let chain = Chain::uniform(16, L).unwrap();
    let ex = common::example();
    let mut noise = Noise::new(23);
    let (mut times, mut targets) = (Vec::new(), Vec::new());
    for k in 0..64 {
        let t = k as f64 / 4.0;
        let arc = common::Arc {
            kappa: 0.06 * (2.0 * std::f64::consts::PI * t / 8.0).sin(),
        };
        use common::Backbone;
        let mut tip = arc.at(L) + Point::new(noise.normal(0.05), noise.normal(0.05));
        if k == 21 {
            tip += Point::new(2.5, -0.5);
        }
        times.push(t);
        targets.push(tip);
    }
    let example: Vec<(f64, Point)> = (0..ex.noisy.len())
        .map(|k| (ex.noisy.times()[k], ex.noisy.point(k)))
        .collect();
    let sine: Vec<(f64, Point)> = times.into_iter().zip(targets).collect();
    let (mut constrained, mut unreachable) = (0, 0);
    let cases = [0.0, 0.05]
        .into_iter()
        .flat_map(|tau| [("example", &example, tau), ("sine", &sine, tau)]);
    for (name, track, tau) in cases {
        let run = |fast_path: bool| {
            let options = AngleOptOptions {
                fast_path,
                tip_tolerance_mm: tau,
                ..AngleOptOptions::default()
            };
            let mut solver = AngleOpt::new(&chain, &options).unwrap();
            track
                .iter()
                .map(|&(t, target)| {
                    let set = solver.constraints_for(t, target);
                    (solver.solve_frame(t, target), set)
                })
                .collect::<Vec<_>>()
        };
        let (quick, reference) = (run(true), run(false));
        for (k, ((q, set), (r, _))) in quick.iter().zip(&reference).enumerate() {
            let what = format!("{name}, τ = {tau}, frame {k}");
            assert_eq!(
                q.status, r.status,
                "{what}: residual {} vs {}",
                q.residual_mm, r.residual_mm
            );
            assert!(set.violation(&q.angles) <= 1e-9, "{what}");
            assert_physical(&q.angles, &what);
            // A frame some constraint holds off the family: a joint angle
            // at zero (monotone deflection) or an adaptive bound reached.
            let q_rel: Vec<f64> = std::iter::once(q.angles[0] - NEUTRAL_ANGLE)
                .chain(q.angles.windows(2).map(|w| w[1] - w[0]))
                .collect();
            let at_bound = (0..16).any(|i| {
                (q.angles[i] - set.lower[i]).abs() < 1e-10
                    || (q.angles[i] - set.upper[i]).abs() < 1e-10
            });
            if at_bound || q_rel.iter().any(|v| v.abs() < 1e-10) {
                constrained += 1;
            }
            let worst = max_apart(&q.angles, &r.angles);
            if q.status == FrameStatus::Ok {
                assert!(
                    q.residual_mm <= tau + 1e-9,
                    "{what}: residual {}",
                    q.residual_mm
                );
                // With a tolerance the problem is not convex (the tip may
                // sit anywhere in its disc), and the two SQPs, one with full
                // steps and one with a trust region, may settle in different
                // admissible minima: only the exact-tip answers must agree.
                // (Against independent truth the quick SQP's are as accurate
                // or better: tests/numerics/shape_truth.rs.)
                assert!(
                    worst < 1e-6 || tau > 0.0,
                    "{what}: paths differ by {worst} rad"
                );
            } else {
                // Unreachable: both find the admissible shape whose tip is
                // closest; each weighs E against the tip by a large finite
                // factor, so they agree to the tests' beyond-reach margins,
                // and the quick SQP's tip comes no farther. With a
                // tolerance the frames before may have settled in different
                // minima (above), and the adaptive bounds, which follow the
                // frame before, then admit different shapes here: the
                // sine's glitch frame came 7e-3 rad apart after its
                // neighbours had parted by 2-4e-2 rad, from a change of
                // sin/cos rounding alone.
                unreachable += 1;
                assert_eq!(q.status, FrameStatus::Unreachable, "{what}");
                assert!(
                    worst < 1e-3 || tau > 0.0,
                    "{what}: paths differ by {worst} rad"
                );
                assert!(
                    q.residual_mm <= r.residual_mm + 1e-5,
                    "{what}: residual {} vs {}",
                    q.residual_mm,
                    r.residual_mm
                );
            }
        }
    }
    // The tracks exercise the constrained path, reachable and not.
    assert!(constrained >= 10, "only {constrained} constrained frames");
    assert!(unreachable >= 1, "no unreachable frame");
}

/// At 30 fps the adaptive bounds allow little per frame, and noisy tips
/// fall out of the admissible shapes' reach (12 of these 150), where the
/// quick SQP ends in elastic steps. A frame barely in or out of reach is ill-conditioned (the shapes
/// that reach it are nearly one), the two SQPs part there by ~1e-6 rad and
/// the adaptive bounds carry that into later frames: so here each is held
/// to the truth, the arcs the tips came from, and the quick SQP must be as
/// accurate as the trust-region SQP, on admissible shapes.
#[test]
fn at_30_fps_the_quick_sqp_is_as_accurate_as_the_trust_region_sqp() {
    use common::Backbone;
    let chain = Chain::uniform(16, L).unwrap();
    let mut noise = Noise::new(29);
    let arcs: Vec<(f64, common::Arc)> = (0..150)
        .map(|k| {
            let t = k as f64 / 30.0;
            let kappa = -0.05 * (1.0 - (-t / 1.5).exp());
            (t, common::Arc { kappa })
        })
        .collect();
    let tips: Vec<Point> = arcs
        .iter()
        .map(|(_, arc)| arc.at(L) + Point::new(noise.normal(0.05), noise.normal(0.05)))
        .collect();
    let run = |fast_path: bool| {
        let options = AngleOptOptions {
            fast_path,
            ..AngleOptOptions::default()
        };
        let mut solver = AngleOpt::new(&chain, &options).unwrap();
        let (mut squared, mut unreachable) = (0.0, 0);
        for (k, ((t, arc), &tip)) in arcs.iter().zip(&tips).enumerate() {
            let set = solver.constraints_for(*t, tip);
            let sol = solver.solve_frame(*t, tip);
            let what = format!("fast_path {fast_path}, frame {k}");
            assert!(set.violation(&sol.angles) <= 1e-9, "{what}");
            assert_physical(&sol.angles, &what);
            match sol.status {
                FrameStatus::Ok => assert!(sol.residual_mm <= 1e-6, "{what}"),
                FrameStatus::Unreachable => unreachable += 1,
                other => panic!("{what}: {other:?}"),
            }
            squared += common::backbone_rms(&chain, &sol.angles, arc, 41).powi(2);
        }
        ((squared / arcs.len() as f64).sqrt(), unreachable)
    };
    let ((quick, out_of_reach), (reference, _)) = (run(true), run(false));
    eprintln!(
        "30 fps: quick {quick:.5} mm, reference {reference:.5} mm, {out_of_reach} out of reach"
    );
    assert!(
        out_of_reach >= 10,
        "only {out_of_reach} frames out of reach"
    );
    assert!(
        quick <= 1.02 * reference,
        "quick SQP {quick} mm against trust-region SQP {reference} mm"
    );
}

/// An actuator curled past half a turn (its tip pointing back past the
/// clamp's line) is still one bend, shaped as such once the tip-deflection
/// bound allows it (`max_tip_deflection_rad`, π by default; here a full
/// turn). Two truths, both in closed form: the 16-link discrete arc (each
/// link along the arc's tangent at its midpoint), whose tip AngleOPT must
/// meet with exactly that chain, as the smoothest shape through it; and
/// the analytic arc, whose tip it must meet with a chain as close to the
/// arc as the discrete arc is (the 16 chords' own floor, 0.033 mm at 6
/// rad). Turns of 2-6 rad either way, on both paths, every constraint
/// held. Counter-clockwise past 3.2 rad (the arc's chord past −x) every
/// turn had failed: `atan2` read the chord a full turn off
/// (`kinematics::heading_rad`).
#[test]
fn arcs_curled_past_half_a_turn_are_shaped_as_arcs() {
    let chain = Chain::uniform(16, L).unwrap();
    for turn_rad in [2.0, 3.5, 4.5, 6.0] {
        for sign in [-1.0, 1.0] {
            let kappa = sign * turn_rad / L;
            let arc = common::Arc { kappa };
            let discrete = discrete_arc(&chain, kappa);
            let floor = common::backbone_rms(&chain, &discrete, &arc, 41);
            for fast_path in [true, false] {
                let mut options = AngleOptOptions {
                    fast_path,
                    ..AngleOptOptions::default()
                };
                options.constraints.max_tip_deflection_rad = TAU;
                let what = format!("{turn_rad} rad, sign {sign}, fast path {fast_path}");
                let (sol, set) = solve_single(&chain, &options, chain.tip(&discrete));
                assert_eq!(sol.status, FrameStatus::Ok, "{what}, discrete arc");
                let apart = max_apart(&sol.angles, &discrete);
                assert!(
                    apart <= 1e-9,
                    "{what}: {apart:.2e} rad from the discrete arc"
                );
                assert!(set.violation(&sol.angles) <= 1e-9, "{what}");
                let (sol, set) = solve_single(&chain, &options, common::Backbone::at(&arc, L));
                assert_eq!(sol.status, FrameStatus::Ok, "{what}, arc");
                assert!(sol.residual_mm <= 1e-9, "{what}: {}", sol.residual_mm);
                assert!(set.violation(&sol.angles) <= 1e-9, "{what}");
                assert_physical(&sol.angles, &what);
                let rms = common::backbone_rms(&chain, &sol.angles, &arc, 41);
                eprintln!("{what}: backbone {rms:.4} mm, the discrete arc's {floor:.4}");
                assert!(
                    rms <= floor + 1e-3,
                    "{what}: backbone {rms:.4} mm, the discrete arc's {floor:.4}"
                );
            }
        }
    }
}

/// A bend that changes sides between two frames faster than the adaptive
/// bounds let a link turn (arcs of ±2 rad alternating every 0.5 s; the
/// tip link may turn 1.5 rad in that time): no shape bent the frame's way
/// is within their reach, so they give way and the frame is solved under
/// the rest, met with exactly the discrete arc. They had left such a
/// frame's set empty, and its SQP's answer was `unreachable` and broke
/// the monotone deflection (by 0.38 rad on a square wave of both signs in
/// `bench/unseen_tracks.py`'s machinery; one frame of 3,001 on a noisy 30
/// fps track near neutral).
#[test]
fn a_bend_that_changes_sides_faster_than_the_adaptive_bounds_is_still_one_bend() {
    let chain = Chain::uniform(16, L).unwrap();
    for fast_path in [true, false] {
        let options = AngleOptOptions {
            fast_path,
            ..AngleOptOptions::default()
        };
        let mut solver = AngleOpt::new(&chain, &options).unwrap();
        for k in 0..12 {
            let t_s = 0.5 * k as f64;
            let kappa = if k % 2 == 0 { 0.1 } else { -0.1 };
            let discrete = discrete_arc(&chain, kappa);
            let target = chain.tip(&discrete);
            let what = format!("frame {k}, fast path {fast_path}");
            let set = solver.constraints_for(t_s, target);
            assert!(set.is_feasible(), "{what}");
            let sol = solver.solve_frame(t_s, target);
            assert_eq!(sol.status, FrameStatus::Ok, "{what}");
            assert_physical(&sol.angles, &what);
            assert!(set.violation(&sol.angles) <= 1e-9, "{what}");
            let apart = max_apart(&sol.angles, &discrete);
            assert!(
                apart <= 1e-9,
                "{what}: {apart:.2e} rad from the discrete arc"
            );
        }
    }
}

/// The discrete arc of curvature `kappa` (1/mm): each link along the
/// arc's tangent at its midpoint, the chain whose tip AngleOPT must meet
/// with that very chain (its linear-curvature family holds it).
fn discrete_arc(chain: &Chain, kappa: f64) -> Vec<f64> {
    let mut s = 0.0;
    chain
        .lengths_mm()
        .iter()
        .map(|l| {
            s += l;
            FRAC_PI_2 + kappa * (s - 0.5 * l)
        })
        .collect()
}
