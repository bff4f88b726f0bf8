//! The loop's tick allocates nothing in steady state: a counting global allocator around
//! 10 000 packages of [`Core::on_package`] at 125 Hz and 500 Hz against a fake controller that
//! follows the commands, with a 10 Hz policy sending chunks of 8 joint waypoints, a missed
//! package every 7th tick (the catch-up along the trajectory) and a stream hold every 50th
//! (`on_silence` and the resume after it).
//!
//! This file holds a single test so that no other test thread allocates while it counts; the
//! counter is per thread anyway.
use lifd_core::control::kinematics::{Joints, Kinematics};
use lifd_core::control::looper::core::{Command, Core, CoreConfig, LoopMode, Observation};
use lifd_core::control::looper::targets::Workspace;
use lifd_core::control::trajectory::JointLimits;

mod support;
use support::{allocations, Counting};

#[global_allocator]
static GLOBAL: Counting = Counting;

const HOME: Joints = [0.0, -1.5, 1.5, -1.5, -1.5, 0.0];
const OFFSET: f64 = 1000.0;

/// A controller that follows the servoj targets exactly and echoes every sequence number.
struct Fake {
    obs: Observation,
    dt: f64,
    ticks: u64,
}

impl Fake {
    fn advance(&mut self) -> Observation {
        self.ticks += 1;
        self.obs.controller_time = 10.0 + self.ticks as f64 * self.dt;
        self.obs.host_time = self.obs.controller_time + OFFSET;
        self.obs
    }
}

/// `packages` packages; returns how many ticks ended in `Running`.
fn run(core: &mut Core, fake: &mut Fake, commands: &mut Vec<Command>, packages: u64) -> u64 {
    let dt = fake.dt;
    let mut running = 0;
    for _ in 0..packages {
        let k = fake.ticks;
        if k % 7 == 3 {
            fake.advance(); // a package the host never read
        }
        if k % 50 == 17 {
            // A late package: the loop holds, then resumes when it arrives.
            let _ = core.on_silence(fake.obs.host_time + 1.6 * dt);
        }
        let obs = fake.advance();
        if (obs.controller_time / 0.1).fract() < dt / 0.1 {
            // A 10 Hz policy step: 8 waypoints 0.1 s apart along a slow wave.
            for i in 1..=8_u32 {
                let t = obs.controller_time + 0.1 * f64::from(i);
                let mut q = HOME;
                q[0] += 0.2 * (0.5 * t).sin();
                q[2] += 0.1 * (0.3 * t).cos();
                commands.push(Command::Waypoint { q, t: t + OFFSET });
            }
        }
        let r = core.on_package(&obs, usize::from(k % 7 == 3), commands, obs.host_time);
        fake.obs.echo_seq = r.seq;
        fake.obs.q = r.q;
        running += u64::from(core.mode() == LoopMode::Running);
    }
    running
}

#[test]
fn loop_tick_steady_state_does_not_allocate() {
    // The counter sees allocations at all.
    let before = allocations();
    std::hint::black_box(vec![0_u8; 16]);
    assert!(allocations() > before);

    for dt in [0.008, 0.002] {
        let cfg = CoreConfig {
            dt,
            limits: JointLimits::ur5e(),
            workspace: Workspace::DEFAULT,
            kinematics: Kinematics::ur5e(),
            command_timeout: 1.0,
            lookahead: 0.1,
            gain: 300.0,
            stop_deceleration: 4.0,
            silence_hold: 1.5,
            silence_fault: 3.0,
        };
        let mut fake = Fake {
            obs: Observation {
                controller_time: 10.0,
                host_time: 10.0 + OFFSET,
                q: HOME,
                target_q: HOME,
                runtime_state: 2,
                safety_bits: 1,
                script_state: 2,
                echo_seq: 7,
                ..Observation::default()
            },
            dt,
            ticks: 0,
        };
        let mut core = Core::new(cfg, &fake.obs, 7).expect("core");
        let mut commands = Vec::with_capacity(64);
        // Warm-up: the first plans, rings filling.
        run(&mut core, &mut fake, &mut commands, 300);
        let before = allocations();
        let running = run(&mut core, &mut fake, &mut commands, 10_000);
        let allocated = allocations() - before;
        assert_eq!(
            allocated, 0,
            "{allocated} allocations in 10 000 packages at dt = {dt}"
        );
        // The counted path is the real one: following the plan, not faulted or braking.
        assert!(core.fault().is_none(), "{:?}", core.fault());
        assert!(running > 9_000, "running in only {running} of 10 000 ticks");
        assert!(core.counters.stream_holds > 100);
        assert!(core.counters.skipped_packages > 1_000);
        assert_eq!(core.counters.ignored_waypoints, 0);
        // The arm moved along the wave (the plan was followed, not held at home).
        assert!((core.command().q[0] - HOME[0]).abs() > 1e-3 || core.command().qd[0].abs() > 1e-3);
    }
}
