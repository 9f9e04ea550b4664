//! Forward kinematics and the tip Jacobian against finite differences and
//! geometry, over random chains (proptest).

use eapshape::kinematics::NEUTRAL_ANGLE;
use eapshape::{Chain, Point};
use proptest::prelude::*;

fn chain_and_angles() -> impl Strategy<Value = (Chain, Vec<f64>)> {
    (2usize..40).prop_flat_map(|n| {
        (
            prop::collection::vec(0.05f64..3.0, n),
            prop::collection::vec(-3.0f64..3.0, n),
        )
            .prop_map(|(lengths, theta)| (Chain::from_lengths(lengths).unwrap(), theta))
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn jacobian_matches_central_differences((chain, theta) in chain_and_angles()) {
        let jac = chain.jacobian(&theta);
        let h = 1e-6;
        for i in 0..chain.links() {
            let mut plus = theta.clone();
            let mut minus = theta.clone();
            plus[i] += h;
            minus[i] -= h;
            let fd = (chain.tip(&plus) - chain.tip(&minus)) / (2.0 * h);
            prop_assert!((fd.x - jac[(0, i)]).abs() < 1e-7, "x col {i}: {} vs {}", fd.x, jac[(0, i)]);
            prop_assert!((fd.y - jac[(1, i)]).abs() < 1e-7, "y col {i}: {} vs {}", fd.y, jac[(1, i)]);
        }
    }

    #[test]
    fn joints_backbone_and_tip_agree((chain, theta) in chain_and_angles()) {
        let joints = chain.joints(&theta);
        prop_assert_eq!(joints.len(), chain.links() + 1);
        prop_assert!(joints[0].norm() == 0.0);
        prop_assert!((joints[chain.links()] - chain.tip(&theta)).norm() < 1e-12);
        for (i, l) in chain.lengths_mm().iter().enumerate() {
            // Each link is rigid and points along its angle.
            let d = joints[i + 1] - joints[i];
            prop_assert!((d.norm() - l).abs() < 1e-12);
            prop_assert!((d - *l * Point::new(theta[i].cos(), theta[i].sin())).norm() < 1e-12);
            // The backbone passes through every joint at its arc length.
            let s = chain.cumulative_mm()[i];
            prop_assert!((chain.backbone_at(&theta, s) - joints[i + 1]).norm() < 1e-9);
        }
    }

    #[test]
    fn derived_angles_rebuild_the_shape((chain, theta) in chain_and_angles()) {
        // Summing the relative joint angles gives back the absolute ones.
        let q = chain.joint_angles(&theta);
        let mut acc = NEUTRAL_ANGLE;
        for (i, qi) in q.iter().enumerate() {
            acc += qi;
            prop_assert!((acc - theta[i]).abs() < 1e-9);
        }
        let d = chain.deflections(&theta);
        prop_assert!((d[0] - q[0]).abs() < 1e-12);
        // Curvature times the joint arm is the joint angle at inner joints.
        let arms = chain.joint_arms_mm();
        for (j, k) in chain.curvature(&theta).iter().enumerate() {
            prop_assert!((k * arms[j + 1] - q[j + 1]).abs() < 1e-9);
        }
        // Frenet frames are orthonormal and right-handed.
        for f in chain.frenet_frames(&theta) {
            prop_assert!((f.tangent.norm() - 1.0).abs() < 1e-12);
            prop_assert!(f.tangent.dot(&f.normal).abs() < 1e-12);
            prop_assert!((f.tangent.perp(&f.normal) - 1.0).abs() < 1e-12);
        }
    }
}

#[test]
fn a_uniformly_turning_chain_lies_on_a_circle() {
    // Joints of a chain with equal links and equal joint angles lie on a
    // circle of radius l / (2 sin(q/2)): an independent geometric check.
    let chain = Chain::uniform(16, 20.0).unwrap();
    let q = -0.07;
    let mut theta = vec![0.0; 16];
    let mut acc = NEUTRAL_ANGLE + q / 2.0;
    for t in theta.iter_mut() {
        *t = acc;
        acc += q;
    }
    let l = 20.0 / 16.0;
    let radius = l / (2.0 * (q.abs() / 2.0).sin());
    // Clockwise bend: the centre lies on +x at the radius of the circle
    // through the clamp whose tangent there is the first half-joint's.
    let joints = chain.joints(&theta);
    let centre = {
        let (a, b, c) = (joints[0], joints[8], joints[16]);
        let d = 2.0 * (a.x * (b.y - c.y) + b.x * (c.y - a.y) + c.x * (a.y - b.y));
        let ux = (a.norm_squared() * (b.y - c.y)
            + b.norm_squared() * (c.y - a.y)
            + c.norm_squared() * (a.y - b.y))
            / d;
        let uy = (a.norm_squared() * (c.x - b.x)
            + b.norm_squared() * (a.x - c.x)
            + c.norm_squared() * (b.x - a.x))
            / d;
        Point::new(ux, uy)
    };
    for p in joints {
        assert!(((p - centre).norm() - radius).abs() < 1e-9);
    }
}
