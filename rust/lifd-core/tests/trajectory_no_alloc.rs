//! The real-time path allocates nothing in steady state: a counting global allocator around
//! 10 000 control ticks of [`Streamer::follow`] at 125 Hz and 500 Hz, with the [`Schedule`]
//! edited by a 10 Hz policy (chunks of 8 waypoints from inverse kinematics of Cartesian poses)
//! and an IK call every tick.
//!
//! This file holds a single test so that no other test thread allocates while it counts; the
//! counter is per thread anyway.
use lifd_core::control::kinematics::{Joints, Kinematics};
use lifd_core::control::trajectory::{JointLimits, Schedule, Streamer};

mod support;
use support::{allocations, Counting};

#[global_allocator]
static GLOBAL: Counting = Counting;

const HOME: Joints = [0.0, -1.57, 1.57, -1.57, -1.57, 0.0];

/// Runs `ticks` control periods: every 0.1 s a chunk of 8 waypoints 0.1 s apart along a small
/// circle of the flange (poses through IK, nearest the commanded joints); every tick an IK call
/// and one `follow`.
fn run(streamer: &mut Streamer, schedule: &mut Schedule, kin: &Kinematics, ticks: usize) {
    let dt = streamer.dt();
    let centre = kin.forward(&HOME);
    let mut next_chunk = streamer.time();
    for _ in 0..ticks {
        let now = streamer.time();
        if now >= next_chunk - 1e-12 {
            let mut q_near = streamer.state().q;
            for k in 1..=8_u32 {
                let t = now + 0.1 * f64::from(k);
                let phase = std::f64::consts::TAU * 0.25 * t;
                let mut pose = centre;
                pose.translation.vector.x += 0.05 * phase.cos();
                pose.translation.vector.y += 0.05 * phase.sin();
                q_near = kin.inverse_nearest(&pose, &q_near).expect("reachable");
                schedule
                    .schedule_waypoint(&q_near, t, now + dt)
                    .expect("valid waypoint");
            }
            next_chunk += 0.1;
        }
        // The loop also converts the newest Cartesian command each tick.
        let _ = kin
            .inverse_nearest(&centre, &streamer.state().q)
            .expect("reachable");
        let state = streamer.follow(schedule).expect("follow");
        assert!(state.q.iter().all(|v| v.is_finite()));
    }
}

#[test]
fn control_trajectory_steady_state_does_not_allocate() {
    // The counter sees allocations at all.
    let before = allocations();
    std::hint::black_box(vec![0_u8; 16]);
    assert!(allocations() > before);

    let limits = JointLimits::ur5e();
    let kin = Kinematics::ur5e();
    for dt in [0.008, 0.002] {
        let mut streamer = Streamer::new(limits, dt, HOME, 0.0).expect("streamer");
        let mut schedule = Schedule::new(HOME, 0.0, &limits).expect("schedule");
        // Warm-up: the first plans and schedule edits.
        run(&mut streamer, &mut schedule, &kin, 200);
        let before = allocations();
        run(&mut streamer, &mut schedule, &kin, 10_000);
        let allocated = allocations() - before;
        assert_eq!(
            allocated, 0,
            "{allocated} allocations in 10 000 ticks at dt = {dt}"
        );
        // About one plan per waypoint: the stream re-planned, so the counted path is the real one.
        assert!(
            streamer.plan_count() > 150,
            "the stream re-planned {}",
            streamer.plan_count()
        );
    }
}
