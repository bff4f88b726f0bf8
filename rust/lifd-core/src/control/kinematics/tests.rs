//! Tests of the UR5e kinematics: hand-checked forward kinematics, IK round trips on seeded
//! random configurations, the nearest-solution choice, singular and unreachable poses, and
//! the rotation-vector conversions.

use super::*;

/// `SplitMix64`: a seeded generator, so the random sweeps are reproducible without a
/// dependency.
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * ((self.next_u64() >> 11) as f64 / (1u64 << 53) as f64)
    }

    fn joints(&mut self, limit: f64) -> Joints {
        std::array::from_fn(|_| self.uniform(-limit, limit))
    }
}

fn pose_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    let dp = (a.translation.vector - b.translation.vector).norm();
    let dr = a.rotation.angle_to(&b.rotation);
    (dp, dr)
}

fn max_wrapped_diff(a: &Joints, b: &Joints) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| wrap_angle(x - y).abs())
        .fold(0.0, f64::max)
}

#[test]
fn zero_pose_matches_the_dh_table_by_hand() {
    // All q = 0. Frame 1 sits at (0, 0, d1) turned by Rx(pi/2): x1 = x0, y1 = z0, z1 = -y0.
    // Links 2 and 3 move along x1 by a2 + a3 = -0.8172 -> (-0.8172, 0, 0.1625). Link 4
    // moves d4 along z3 = z1 = -y0 -> y = -0.1333 and turns by another Rx(pi/2), so
    // z4 = -z0; link 5 moves d5 along it -> z = 0.1625 - 0.0997 = 0.0628 and turns by
    // Rx(-pi/2), so z5 = -y0; link 6 moves d6 along it -> y = -0.1333 - 0.0996 = -0.2329.
    // Flange orientation: Rx(pi/2) Rx(pi/2) Rx(-pi/2) = Rx(pi/2), rotvec (pi/2, 0, 0).
    let pose = forward(&[0.0; 6]);
    let p = pose.translation.vector;
    assert!(
        (p - Vector3::new(-0.8172, -0.2329, 0.0628)).norm() < 1e-12,
        "{p}"
    );
    let rv = quaternion_to_rotvec(&pose.rotation);
    assert!(
        (rv - Vector3::new(FRAC_PI_2, 0.0, 0.0)).norm() < 1e-12,
        "{rv}"
    );
}

#[test]
fn upright_pose_by_hand() {
    // q2 = -pi/2 points the upper arm up (x2 = -z0, a2 < 0), q3 = 0 keeps the forearm in
    // line, q4 = -pi/2 turns z4 to +z0: height d1 + |a2| + |a3| + d5 = 1.0794, lateral
    // offset -(d4 + d6) = -0.2329 along y.
    let q = [0.0, -FRAC_PI_2, 0.0, -FRAC_PI_2, 0.0, 0.0];
    let p = forward(&q).translation.vector;
    assert!(
        (p - Vector3::new(0.0, -0.2329, 1.0794)).norm() < 1e-12,
        "{p}"
    );
}

#[test]
fn base_rotation_turns_the_flange_about_z() {
    let q0 = [0.0, -1.0, 1.2, -0.4, 0.7, 0.3];
    let mut q1 = q0;
    q1[0] = 0.9;
    let (a, b) = (forward(&q0), forward(&q1));
    let turned = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.9) * a.translation.vector;
    assert!((turned - b.translation.vector).norm() < 1e-12);
}

#[test]
fn joint_frames_end_at_the_flange() {
    let kin = Kinematics::ur5e();
    let q = [0.3, -1.1, 1.4, -0.2, 0.9, -2.0];
    let frames = kin.joint_frames(&q);
    let (dp, dr) = pose_error(&frames[5], &kin.forward(&q));
    assert!(dp < 1e-14 && dr < 1e-12);
    // Frame 1 is the shoulder: on the base axis at height d1.
    assert!((frames[0].translation.vector - Vector3::new(0.0, 0.0, 0.1625)).norm() < 1e-15);
}

#[test]
fn ik_round_trips_on_random_configurations() {
    let kin = Kinematics::ur5e();
    let mut rng = Rng(0x5EED_0001);
    let (mut worst_pose, mut worst_rot, mut worst_q) = (0.0_f64, 0.0_f64, 0.0_f64);
    for _ in 0..5000 {
        let q = rng.joints(PI);
        let pose = kin.forward(&q);
        let solutions = kin.inverse(&pose, q[5]).unwrap();
        assert!(!solutions.is_empty() && solutions.len() <= 8);
        for s in &solutions {
            let (dp, dr) = pose_error(&kin.forward(s), &pose);
            worst_pose = worst_pose.max(dp);
            worst_rot = worst_rot.max(dr);
        }
        let nearest = solutions
            .iter()
            .map(|s| max_wrapped_diff(s, &q))
            .fold(f64::INFINITY, f64::min);
        worst_q = worst_q.max(nearest);
    }
    assert!(worst_pose < 1e-9, "position error {worst_pose}");
    assert!(worst_rot < 1e-9, "rotation error {worst_rot}");
    assert!(worst_q < 1e-9, "joint error {worst_q}");
}

#[test]
fn generic_poses_have_eight_solutions() {
    let kin = Kinematics::ur5e();
    let q = [0.4, -1.2, 1.5, -1.0, 1.1, 0.6];
    let solutions = kin.inverse(&kin.forward(&q), 0.0).unwrap();
    assert_eq!(solutions.len(), 8);
}

#[test]
fn inverse_nearest_returns_the_current_branch_and_unwraps() {
    let kin = Kinematics::ur5e();
    let mut rng = Rng(0x5EED_0002);
    for _ in 0..2000 {
        // Joints anywhere in +-2 pi: the answer must come back in the same turn.
        let q = rng.joints(TAU - 0.01);
        let pose = kin.forward(&q);
        let got = kin.inverse_nearest(&pose, &q).unwrap();
        let err = got
            .iter()
            .zip(&q)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(err < 1e-9, "q {q:?} got {got:?}");
        // From a nearby start the answer is at least as close as q itself (near a
        // singularity another branch can be closer still) and reaches the pose.
        let mut q_near = q;
        for v in &mut q_near {
            *v += 0.01;
        }
        let got = kin.inverse_nearest(&pose, &q_near).unwrap();
        let dist = |a: &Joints| -> f64 {
            a.iter()
                .zip(&q_near)
                .map(|(x, y)| (x - y) * (x - y))
                .sum::<f64>()
                .sqrt()
        };
        assert!(
            dist(&got) <= dist(&q) + 1e-12,
            "from a nearby start: q {q:?} got {got:?}"
        );
        let (dp, dr) = pose_error(&kin.forward(&got), &pose);
        assert!(dp < 1e-9 && dr < 1e-9);
    }
}

#[test]
fn inverse_nearest_picks_another_branch_when_it_is_closer() {
    let kin = Kinematics::ur5e();
    let q = [0.4, -1.2, 1.5, -1.0, 1.1, 0.6];
    let pose = kin.forward(&q);
    for s in &kin.inverse(&pose, q[5]).unwrap() {
        let got = kin.inverse_nearest(&pose, s).unwrap();
        assert!(max_wrapped_diff(&got, s) < 1e-9);
    }
}

#[test]
fn joint_limits_exclude_solutions() {
    let q = [0.4, -1.2, 1.5, -1.0, 1.1, 0.6];
    let pose = forward(&q);
    // Only the branch with q3 > 0 is allowed.
    let kin = Kinematics::ur5e()
        .with_joint_limits([-TAU, -TAU, 0.1, -TAU, -TAU, -TAU], [TAU; 6])
        .unwrap();
    let got = kin
        .inverse_nearest(&pose, &[0.0, -1.0, -1.5, 0.0, 0.0, 0.0])
        .unwrap();
    assert!(got[2] > 0.1);
    let (dp, dr) = pose_error(&kin.forward(&got), &pose);
    assert!(dp < 1e-9 && dr < 1e-9);
    // No solution has q1 in [2.5, 2.6] (mod 2 pi): a clear error, no panic.
    let kin = Kinematics::ur5e()
        .with_joint_limits(
            [2.5, -TAU, -TAU, -TAU, -TAU, -TAU],
            [2.6, TAU, TAU, TAU, TAU, TAU],
        )
        .unwrap();
    assert!(matches!(
        kin.inverse_nearest(&pose, &q),
        Err(Error::Input(InputError::InvalidArgument(_)))
    ));
    assert!(Kinematics::ur5e()
        .with_joint_limits([1.0; 6], [0.0; 6])
        .is_err());
}

#[test]
fn wrist_singularity_keeps_the_current_q6() {
    let kin = Kinematics::ur5e();
    for q5 in [0.0, PI, -PI, 1e-13] {
        let q = [0.3, -1.0, 1.2, -0.5, q5, 0.8];
        let pose = kin.forward(&q);
        let solutions = kin.inverse(&pose, 0.8).unwrap();
        // On this shoulder branch the two wrist branches are the same joint values (q5 = 0
        // and q5 = pi are their own sign flips); the other shoulder branch is regular:
        // 2 + 4 solutions instead of 8.
        assert_eq!(solutions.len(), 6, "q5 = {q5}");
        let singular: Vec<_> = solutions
            .iter()
            .filter(|s| s[4].sin().abs() < 1e-9)
            .collect();
        assert_eq!(singular.len(), 2);
        for s in &solutions {
            let (dp, dr) = pose_error(&kin.forward(s), &pose);
            assert!(dp < 1e-9 && dr < 1e-9, "q5 = {q5}: {dp} {dr}");
        }
        assert!(singular.iter().all(|s| (s[5] - 0.8).abs() < 1e-15));
        // Whatever q6 the caller holds, the answer keeps it and still reaches the pose.
        let current = [0.3, -1.0, 1.2, -0.5, q5, -2.0];
        let got = kin.inverse_nearest(&pose, &current).unwrap();
        assert!((got[5] - -2.0).abs() < 1e-15, "{got:?}");
        let (dp, dr) = pose_error(&kin.forward(&got), &pose);
        assert!(dp < 1e-9 && dr < 1e-9);
        assert_eq!(got, kin.inverse_nearest(&pose, &current).unwrap());
    }
}

#[test]
fn shoulder_singularity_is_deterministic() {
    // q2 = -pi/2, q3 = 0, q4 = pi/2 put the wrist centre exactly d4 from the base axis.
    let kin = Kinematics::ur5e();
    let q = [0.3, -FRAC_PI_2, 0.0, FRAC_PI_2, 1.0, 0.5];
    let pose = kin.forward(&q);
    let solutions = kin.inverse(&pose, q[5]).unwrap();
    // Both shoulder branches coincide: at most 4 distinct solutions.
    assert!(solutions.len() <= 4, "{}", solutions.len());
    for s in &solutions {
        let (dp, dr) = pose_error(&kin.forward(s), &pose);
        assert!(dp < 1e-9 && dr < 1e-9, "{dp} {dr}");
    }
    let got = kin.inverse_nearest(&pose, &q).unwrap();
    assert!(max_wrapped_diff(&got, &q) < 1e-5, "{got:?}");
    assert_eq!(got, kin.inverse_nearest(&pose, &q).unwrap());
}

#[test]
fn elbow_singularity_stretched_arm() {
    let kin = Kinematics::ur5e();
    let q = [0.2, -0.7, 0.0, -1.3, 0.9, 0.1];
    let pose = kin.forward(&q);
    let solutions = kin.inverse(&pose, q[5]).unwrap();
    assert!(solutions.len() <= 4);
    let got = kin.inverse_nearest(&pose, &q).unwrap();
    let (dp, dr) = pose_error(&kin.forward(&got), &pose);
    assert!(dp < 1e-9 && dr < 1e-9);
    assert!(max_wrapped_diff(&got, &q) < 1e-5);
}

#[test]
fn unreachable_and_non_finite_poses_are_errors() {
    let kin = Kinematics::ur5e();
    let far = Isometry3::translation(2.0, 0.0, 0.3);
    assert!(matches!(
        kin.inverse(&far, 0.0),
        Err(Error::Input(InputError::InvalidArgument(_)))
    ));
    // Wrist centre on the base axis (flange pointing down at x = y = 0).
    let on_axis = Isometry3::from_parts(
        Translation3::new(0.0, 0.0, 0.4),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI),
    );
    assert!(matches!(
        kin.inverse(&on_axis, 0.0),
        Err(Error::Input(InputError::InvalidArgument(_)))
    ));
    let nan = Isometry3::translation(f64::NAN, 0.0, 0.3);
    assert!(matches!(
        kin.inverse(&nan, 0.0),
        Err(Error::Input(InputError::NonFinite { .. }))
    ));
    let ok = kin.forward(&[0.1, -1.0, 1.0, -1.0, 1.0, 0.0]);
    assert!(matches!(
        kin.inverse(&ok, f64::INFINITY),
        Err(Error::Input(InputError::NonFinite { .. }))
    ));
    let bad_q = [0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0];
    assert!(matches!(
        kin.inverse_nearest(&ok, &bad_q),
        Err(Error::Input(InputError::NonFinite { .. }))
    ));
    let pose = Pose::new([0.3, f64::INFINITY, 0.2], [0.0, 0.0, 0.0]);
    assert!(matches!(
        pose.to_isometry(),
        Err(Error::Input(InputError::NonFinite { .. }))
    ));
}

#[test]
fn tcp_offset_round_trips() {
    let tcp = Isometry3::from_parts(
        Translation3::new(0.0, 0.01, 0.15),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.3),
    );
    let kin = Kinematics::ur5e().with_tcp(tcp).unwrap();
    let q = [0.5, -1.3, 1.1, -0.9, -1.2, 2.0];
    let pose = kin.forward(&q);
    let flange = kin.forward_flange(&q);
    let (dp, dr) = pose_error(&(flange * tcp), &pose);
    assert!(dp < 1e-15 && dr < 1e-12);
    let got = kin.inverse_nearest(&pose, &q).unwrap();
    assert!(max_wrapped_diff(&got, &q) < 1e-9);
}

#[test]
fn rotvec_round_trips() {
    let mut rng = Rng(0x5EED_0003);
    for _ in 0..5000 {
        let axis = Vector3::new(
            rng.uniform(-1.0, 1.0),
            rng.uniform(-1.0, 1.0),
            rng.uniform(-1.0, 1.0),
        );
        if axis.norm() < 1e-3 {
            continue;
        }
        let angle = rng.uniform(0.0, PI - 1e-6);
        let rv = axis.normalize() * angle;
        let back = quaternion_to_rotvec(&rotvec_to_quaternion(&rv));
        assert!((back - rv).norm() < 1e-12, "{rv} -> {back}");
    }
    // Tiny angles keep their relative precision.
    let tiny = Vector3::new(1e-12, -2e-12, 3e-13);
    let back = quaternion_to_rotvec(&rotvec_to_quaternion(&tiny));
    assert!((back - tiny).norm() < 1e-24);
    assert_eq!(
        quaternion_to_rotvec(&UnitQuaternion::identity()),
        Vector3::zeros()
    );
    // Angles beyond pi come back as the equivalent rotation with angle <= pi.
    let big = Vector3::new(0.0, 0.0, 1.5 * PI);
    let back = quaternion_to_rotvec(&rotvec_to_quaternion(&big));
    assert!((back - Vector3::new(0.0, 0.0, -0.5 * PI)).norm() < 1e-12);
}

#[test]
fn pose_conversions_round_trip() {
    let kin = Kinematics::ur5e();
    let q = [0.5, -1.3, 1.1, -0.9, -1.2, 2.0];
    let iso = kin.forward(&q);
    let pose = Pose::from_isometry(&iso);
    let again = Pose::from_array(&pose.to_array()).to_isometry().unwrap();
    let (dp, dr) = pose_error(&iso, &again);
    assert!(dp < 1e-15 && dr < 1e-12);
    let got = kin.inverse_nearest(&again, &q).unwrap();
    assert!(max_wrapped_diff(&got, &q) < 1e-9);
}

#[test]
fn wrap_angle_range() {
    for a in [-10.0, -PI, -3.0, 0.0, 3.0, PI, 7.0, 1e6] {
        let w = wrap_angle(a);
        assert!(w > -PI && w <= PI, "{a} -> {w}");
        assert!(((a - w) / TAU - ((a - w) / TAU).round()).abs() < 1e-9);
    }
}
