#![allow(
    clippy::float_cmp,
    reason = "exact equality is the point: plans unchanged, times bitwise equal"
)]

use nalgebra::Vector3;

use super::*;
use lifd_core::control::trajectory::{JointLimits, JointState, DOF};
use lifd_core::Error;

/// Checks a sampled stream against the limits, from the reported states and from finite
/// differences of the positions alone (the core's trajectory tests check their streams the same
/// way).
fn assert_within_limits(samples: &[JointState], dt: f64, limits: &JointLimits) {
    let rel = 1.0 + 1e-6;
    for (n, s) in samples.iter().enumerate() {
        for j in 0..DOF {
            assert!(s.q[j].is_finite() && s.qd[j].is_finite() && s.qdd[j].is_finite());
            assert!(
                s.q[j] >= limits.position_min[j] - 1e-9,
                "tick {n} joint {j} q"
            );
            assert!(
                s.q[j] <= limits.position_max[j] + 1e-9,
                "tick {n} joint {j} q"
            );
            assert!(
                s.qd[j].abs() <= limits.velocity[j] * rel,
                "tick {n} joint {j} qd"
            );
            assert!(
                s.qdd[j].abs() <= limits.acceleration[j] * rel,
                "tick {n} joint {j} qdd"
            );
        }
    }
    for w in samples.windows(2) {
        for j in 0..DOF {
            let v = (w[1].q[j] - w[0].q[j]) / dt;
            assert!(
                v.abs() <= limits.velocity[j] * rel + 1e-9,
                "fd velocity {v}"
            );
            let jerk = (w[1].qdd[j] - w[0].qdd[j]) / dt;
            assert!(
                jerk.abs() <= limits.jerk[j] * rel + 1e-6,
                "reported jerk {jerk}"
            );
        }
    }
    for w in samples.windows(3) {
        for j in 0..DOF {
            let a = (w[2].q[j] - 2.0 * w[1].q[j] + w[0].q[j]) / (dt * dt);
            assert!(
                a.abs() <= limits.acceleration[j] * rel + 1e-6,
                "fd acceleration {a}"
            );
        }
    }
    for w in samples.windows(4) {
        for j in 0..DOF {
            let d3 = w[3].q[j] - 3.0 * w[2].q[j] + 3.0 * w[1].q[j] - w[0].q[j];
            let jerk = d3 / (dt * dt * dt);
            // Rounding of q (~1e-16) divided by dt^3 allows ~1e-6 rad/s^3 at 500 Hz.
            assert!(
                jerk.abs() <= limits.jerk[j] * rel + 1e-5,
                "fd jerk {jerk} joint {j}"
            );
        }
    }
}

fn at(x: f64) -> Pose {
    Pose::new([x, 0.2, 0.3], [std::f64::consts::PI, 0.0, 0.0])
}

fn plan() -> PoseInterpolator {
    PoseInterpolator::new(0.0, &at(0.0), SpeedLimits::real_env()).unwrap()
}

fn times(p: &PoseInterpolator) -> Vec<f64> {
    p.knots().iter().map(|k| k.t).collect()
}

#[test]
fn later_waypoints_append_earlier_ones_replace_the_future_past_ones_are_ignored() {
    let mut p = plan();
    assert_eq!(
        p.schedule_waypoint(&at(0.1), 1.0, 0.0, Some(0.0)).unwrap(),
        Some(1.0)
    );
    assert_eq!(
        p.schedule_waypoint(&at(0.2), 2.0, 0.5, Some(1.0)).unwrap(),
        Some(2.0)
    );
    // Kept from now (0.5) up to the previous waypoint's time, then the new one.
    assert_eq!(times(&p), vec![0.5, 1.0, 2.0]);
    assert!((p.knots()[0].position.x - 0.05).abs() < 1e-12);
    // Not later than the last requested time: the future after now is replaced.
    assert_eq!(
        p.schedule_waypoint(&at(0.0), 1.5, 0.6, Some(2.0)).unwrap(),
        Some(1.5)
    );
    assert_eq!(times(&p), vec![0.6, 1.5]);
    assert!((p.knots()[0].position.x - 0.06).abs() < 1e-12);
    // A waypoint not after now changes nothing.
    let before = p.knots().to_vec();
    assert_eq!(
        p.schedule_waypoint(&at(0.3), 0.6, 0.6, Some(1.5)).unwrap(),
        None
    );
    assert_eq!(p.knots(), &before[..]);
}

#[test]
fn segments_are_stretched_to_the_speed_caps() {
    let speeds = SpeedLimits::real_env();
    let mut p = plan();
    // 0.5 m in 0.1 s is too fast for 0.433 m/s.
    let arrival = p.schedule_waypoint(&at(0.5), 0.1, 0.0, Some(0.0)).unwrap();
    assert!((arrival.unwrap() - 0.5 / speeds.position).abs() < 1e-12);
    // A half turn about z in 0.1 s is too fast for 1.04 rad/s.
    let mut p = plan();
    let turned = Pose::new([0.0, 0.2, 0.3], [0.0, 0.0, std::f64::consts::PI]);
    let arrival = p.schedule_waypoint(&turned, 0.1, 0.0, None).unwrap();
    assert!((arrival.unwrap() - std::f64::consts::PI / speeds.rotation).abs() < 1e-9);
    // The servo command stretches the same way and cuts the plan at now.
    let mut p = plan();
    p.schedule_waypoint(&at(0.1), 1.0, 0.0, Some(0.0)).unwrap();
    let arrival = p.drive_to_waypoint(&at(0.5), 0.6, 0.5).unwrap();
    assert!((arrival - (0.5 + 0.45 / speeds.position)).abs() < 1e-12);
    assert_eq!(p.knots().len(), 2);
    assert!((p.knots()[0].position.x - 0.05).abs() < 1e-12);
}

#[test]
fn sampling_is_linear_and_spherical_and_holds_the_ends() {
    let mut p = plan();
    let turned = Pose::new([0.2, 0.2, 0.3], [0.0, 0.0, 1.0]);
    p.schedule_waypoint(&turned, 4.0, 0.0, None).unwrap();
    let (position, rotation) = p.sample(1.0);
    assert!((position.x - 0.05).abs() < 1e-12);
    let a = p.knots()[0].rotation;
    let b = p.knots()[1].rotation;
    assert!((a.angle_to(&rotation) - 0.25 * a.angle_to(&b)).abs() < 1e-9);
    assert!((rotation.angle_to(&b) - 0.75 * a.angle_to(&b)).abs() < 1e-9);
    assert_eq!(p.sample(-1.0).0, Vector3::new(0.0, 0.2, 0.3));
    assert!((p.sample_pose(9.0).position - turned.position).norm() < 1e-15);
}

#[test]
fn bad_input_is_rejected_and_keeps_the_plan() {
    let mut p = plan();
    p.schedule_waypoint(&at(0.1), 1.0, 0.0, None).unwrap();
    let before = p.knots().to_vec();
    let nan = Pose::new([f64::NAN, 0.0, 0.0], [0.0; 3]);
    assert!(matches!(
        p.schedule_waypoint(&nan, 2.0, 0.1, None),
        Err(Error::Input(InputError::NonFinite { .. }))
    ));
    assert!(p
        .schedule_waypoint(&at(0.2), f64::INFINITY, 0.1, None)
        .is_err());
    assert!(p.drive_to_waypoint(&at(0.2), 1.0, f64::NAN).is_err());
    assert_eq!(p.knots(), &before[..]);
    let slow = SpeedLimits {
        position: 0.0,
        rotation: 1.0,
    };
    assert!(PoseInterpolator::new(0.0, &at(0.0), slow).is_err());
}

#[test]
fn the_stream_schedules_chunks_as_eval_real_robot_does() {
    let bench = MotionBench::default();
    let stream = bench.make_stream().unwrap();
    let c = stream.config();
    let chunks = stream.chunks();
    let period = c.steps_per_inference as f64 * c.policy_dt;
    assert_eq!(chunks.len(), (c.duration / period).floor() as usize + 1);
    for (i, chunk) in chunks.iter().enumerate() {
        assert!((chunk.issued_at - (i as f64 * period + c.inference_latency)).abs() < 1e-12);
        // Only actions later than receipt + exec latency survive, in time order.
        assert!(chunk
            .waypoints
            .iter()
            .all(|(t, _)| *t > chunk.issued_at + c.exec_latency));
        assert!(chunk.waypoints.windows(2).all(|w| w[0].0 < w[1].0));
        // Each chunk is off the circle by one constant offset of at most the disagreement.
        let offsets: Vec<_> = chunk
            .waypoints
            .iter()
            .map(|(t, p)| p.position - stream.reference_position(*t))
            .collect();
        assert!(offsets.iter().all(|o| (o - offsets[0]).norm() < 1e-12));
        assert!(offsets[0].amax() <= c.disagreement);
    }
    // The overlap of successive chunks falls on bitwise-equal times.
    assert_eq!(
        chunks[1].waypoints[0].0,
        chunks[0].waypoints.last().unwrap().0
    );
    // Same seed, same stream; another seed, other offsets.
    let again = bench.make_stream().unwrap();
    assert_eq!(again.chunks(), chunks);
    let mut other = bench;
    other.stream.seed += 1;
    assert_ne!(other.make_stream().unwrap().chunks(), chunks);
}

#[test]
fn an_over_budget_chunk_keeps_its_last_action_at_the_next_step() {
    let mut bench = MotionBench::default();
    bench.stream.inference_latency = 0.95; // later than every action of the chunk
    let stream = bench.make_stream().unwrap();
    let chunk = &stream.chunks()[0];
    assert_eq!(chunk.waypoints.len(), 1);
    assert!((chunk.waypoints[0].0 - 1.0).abs() < 1e-12);
    bench.stream.horizon = 3;
    assert!(bench.make_stream().is_err());
}

#[test]
fn our_stream_respects_the_joint_limits_on_the_chunked_stream() {
    let bench = MotionBench::default();
    let stream = bench.make_stream().unwrap();
    let trace = run_streamer(&stream, &bench).unwrap();
    assert_eq!(trace.commanded.len(), trace.times.len());
    assert_within_limits(&trace.commanded, bench.dt, &bench.limits);
}

#[test]
fn smoothness_and_deviation_targets_hold_on_the_fixed_stream() {
    let c = compare(&MotionBench::default()).unwrap();
    // The baseline really is only C0 on this stream (velocity steps at chunk switches) ...
    assert!(c.dp_tcp.jerk_p99 > 100.0, "{:?}", c.dp_tcp);
    // ... and both follow the circle to within a few millimetres.
    assert!(c.dp_tcp.mean_deviation < 0.01, "{:?}", c.dp_tcp);
    assert!(
        c.jerk_ratio() >= MotionComparison::SMOOTHNESS_FACTOR,
        "jerk p99 ratio {}: {:?} vs {:?}",
        c.jerk_ratio(),
        c.dp_tcp,
        c.ours_tcp
    );
    assert!(
        c.acceleration_ratio() >= MotionComparison::SMOOTHNESS_FACTOR,
        "peak acceleration ratio {}: {:?} vs {:?}",
        c.acceleration_ratio(),
        c.dp_tcp,
        c.ours_tcp
    );
    assert!(
        c.deviation_ratio() <= MotionComparison::DEVIATION_FACTOR,
        "mean deviation ratio {}: {:?} vs {:?}",
        c.deviation_ratio(),
        c.dp_tcp,
        c.ours_tcp
    );
    assert!(c.meets_targets());
}
