//! Criterion benchmarks of the control path's per-tick work: one `Streamer` update (stepping
//! along a plan, re-planning every tick, following a 10 Hz waypoint schedule) and the arm's
//! kinematics (`forward`, `inverse_nearest`). Both must stay far below 100 us per tick.
#![allow(missing_docs)]

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use lifd_core::control::kinematics::{Joints, Kinematics};
use lifd_core::control::trajectory::{JointLimits, JointTarget, Schedule, Streamer};

const HOME: Joints = [0.0, -1.57, 1.57, -1.57, -1.57, 0.0];
const FAR: Joints = [1.0, -1.0, 1.0, -2.0, -1.0, 1.0];

fn streamer(c: &mut Criterion) {
    let limits = JointLimits::ur5e();
    let mut group = c.benchmark_group("streamer_tick");
    group.throughput(Throughput::Elements(1));
    for (name, dt) in [("125hz", 0.008), ("500hz", 0.002)] {
        // Steady goal: Ruckig evaluates its plan, no re-computation (the common tick).
        group.bench_function(format!("step_along_plan_{name}"), |b| {
            let mut s = Streamer::new(limits, dt, HOME, 0.0).expect("streamer");
            let mut goal = FAR;
            s.set_target(&JointTarget::position(goal)).expect("target");
            b.iter(|| {
                if s.is_settled() {
                    goal = if goal == FAR { HOME } else { FAR };
                    s.set_target(&JointTarget::position(goal)).expect("target");
                }
                black_box(s.update().expect("update"))
            });
        });
        // A new target every tick: a full 6-joint time-synchronised Ruckig calculation.
        group.bench_function(format!("replan_every_tick_{name}"), |b| {
            let mut s = Streamer::new(limits, dt, HOME, 0.0).expect("streamer");
            let mut n = 0_u32;
            b.iter(|| {
                n = n.wrapping_add(1);
                let phase = f64::from(n % 10_000) * dt;
                let mut q = HOME;
                q[0] += 0.4 * (1.3 * phase).sin();
                q[4] += 0.3 * (0.7 * phase).cos();
                let target = JointTarget::position(q).with_velocity([0.1, 0.0, 0.0, 0.0, 0.0, 0.0]);
                black_box(s.step(&target).expect("step"))
            });
        });
        // What the loop does: follow a schedule that a 10 Hz policy edits (8 waypoints a chunk).
        group.bench_function(format!("follow_10hz_schedule_{name}"), |b| {
            let mut s = Streamer::new(limits, dt, HOME, 0.0).expect("streamer");
            let mut plan = Schedule::new(HOME, 0.0, &limits).expect("schedule");
            let mut next_chunk = 0.0;
            b.iter(|| {
                let now = s.time();
                if now >= next_chunk - 1e-12 {
                    for k in 1..=8_u32 {
                        let t = now + 0.1 * f64::from(k);
                        let mut q = HOME;
                        q[0] += 0.2 * (std::f64::consts::TAU * 0.25 * t).sin();
                        q[1] += 0.2 * (1.0 - (std::f64::consts::TAU * 0.25 * t).cos());
                        plan.schedule_waypoint(&q, t, now + dt).expect("waypoint");
                    }
                    next_chunk += 0.1;
                }
                black_box(s.follow(&plan).expect("follow"))
            });
        });
    }
    group.finish();
}

fn kinematics(c: &mut Criterion) {
    let kin = Kinematics::ur5e();
    let mut group = c.benchmark_group("ur5e_kinematics");
    group.throughput(Throughput::Elements(1));
    let q = [0.4, -1.2, 1.5, -1.0, 1.1, 0.6];
    let pose = kin.forward(&q);
    let mut near = q;
    for v in &mut near {
        *v += 0.01;
    }
    group.bench_function("forward", |b| {
        b.iter(|| black_box(kin.forward(black_box(&q))));
    });
    group.bench_function("inverse_all_8", |b| {
        b.iter(|| black_box(kin.inverse(black_box(&pose), 0.0).expect("ik")));
    });
    group.bench_function("inverse_nearest", |b| {
        b.iter(|| {
            black_box(
                kin.inverse_nearest(black_box(&pose), black_box(&near))
                    .expect("ik"),
            )
        });
    });
    group.finish();
}

criterion_group!(benches, streamer, kinematics);
criterion_main!(benches);
