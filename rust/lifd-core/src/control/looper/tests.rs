//! The loop's logic on a simulated clock: a fake controller that echoes and follows the
//! commands, checked for limits, watchdog, silence hold and fault, faults and re-arm.

use super::core::{Command, Core, CoreConfig, Fault, LoopMode, Observation, Registers};
use super::targets::Workspace;
use crate::control::kinematics::{Joints, Kinematics};
use crate::control::script::{MODE_HOLD, MODE_SERVOJ, MODE_STOP};
use crate::control::trajectory::JointLimits;

const DT: f64 = 0.008;
const HOME: Joints = [0.0, -1.5, 1.5, -1.5, -1.5, 0.0];
/// Host clock minus controller clock of the fake.
const OFFSET: f64 = 5000.0;

fn config() -> CoreConfig {
    CoreConfig {
        dt: DT,
        limits: JointLimits::ur5e(),
        workspace: Workspace::DEFAULT,
        kinematics: Kinematics::ur5e(),
        command_timeout: 0.5,
        lookahead: 0.1,
        gain: 300.0,
        stop_deceleration: 4.0,
        silence_hold: 1.5,
        silence_fault: 3.0,
    }
}

/// A controller that follows the servoj targets exactly and echoes every sequence number.
struct Fake {
    obs: Observation,
    ticks: u64,
}

impl Fake {
    fn new() -> Self {
        Self {
            obs: Observation {
                controller_time: 100.0,
                host_time: 100.0 + OFFSET,
                q: HOME,
                target_q: HOME,
                runtime_state: 2,
                safety_bits: 1,
                script_state: 1,
                echo_seq: 7,
                ..Observation::default()
            },
            ticks: 0,
        }
    }

    fn advance(&mut self) -> Observation {
        self.ticks += 1;
        self.obs.controller_time = 100.0 + self.ticks as f64 * DT;
        // a little host-side latency jitter, never below the true offset
        self.obs.host_time = self.obs.controller_time + OFFSET + 1e-4 * (self.ticks % 3) as f64;
        self.obs
    }

    fn apply(&mut self, r: &Registers) {
        self.obs.echo_seq = r.seq;
        if r.mode == MODE_SERVOJ {
            self.obs.q = r.q;
        }
    }
}

fn tick(core: &mut Core, fake: &mut Fake, commands: &mut Vec<Command>) -> Registers {
    let obs = fake.advance();
    let r = core.on_package(&obs, 0, commands, obs.host_time);
    fake.apply(&r);
    r
}

#[test]
fn stream_respects_limits_and_waypoints_arrive_on_time() {
    let mut fake = Fake::new();
    // The waypoint is further ahead than the default watchdog allows.
    let cfg = CoreConfig {
        command_timeout: 5.0,
        ..config()
    };
    let mut core = Core::new(cfg, &fake.obs, 7).expect("core");
    let lim = JointLimits::ur5e();
    let mut target = HOME;
    target[0] += 0.4;
    target[2] -= 0.3;
    let t_w = fake.obs.host_time + 1.0;
    let mut cmds = vec![Command::Waypoint { q: target, t: t_w }];
    let mut states = Vec::new();
    let mut arrival = None;
    for _ in 0..200 {
        let r = tick(&mut core, &mut fake, &mut cmds);
        assert_eq!(r.mode, MODE_SERVOJ);
        states.push(*core.command());
        if arrival.is_none() && r.q.iter().zip(&target).all(|(a, b)| (a - b).abs() < 1e-6) {
            // the command is the target for one period after this package
            arrival = Some(fake.obs.controller_time + DT);
        }
    }
    let arrival = arrival.expect("the waypoint was reached");
    let t_w_controller = t_w - OFFSET;
    assert!(
        arrival >= t_w_controller - 1e-9 && arrival < t_w_controller + DT + 1e-9,
        "arrived at {arrival}, due {t_w_controller}"
    );
    for w in states.windows(2) {
        for j in 0..6 {
            assert!(w[1].qd[j].abs() <= lim.velocity[j] + 1e-9);
            assert!(w[1].qdd[j].abs() <= lim.acceleration[j] + 1e-9);
            let jerk = (w[1].qdd[j] - w[0].qdd[j]) / DT;
            assert!(jerk.abs() <= lim.jerk[j] * (1.0 + 1e-6), "jerk {jerk}");
        }
    }
    let stats = core.counters.summary();
    assert_eq!(stats.ticks, 200);
    assert_eq!(stats.deadline_misses, 0);
    assert_eq!(stats.lost_echoes, 0);
    assert!(stats.command_latency_p50 > 0.0 && stats.command_latency_p50 < 2.0 * DT);
}

#[test]
fn skipped_packages_do_not_make_waypoints_late() {
    // A loaded host misses packages (the newest one wins): the command must stay on the
    // controller's clock, not fall one period behind per missed package.
    let mut fake = Fake::new();
    let cfg = CoreConfig {
        command_timeout: 5.0,
        ..config()
    };
    let mut core = Core::new(cfg, &fake.obs, 7).expect("core");
    let mut target = HOME;
    target[0] += 0.4;
    let t_w = fake.obs.host_time + 1.0;
    let mut cmds = vec![Command::Waypoint { q: target, t: t_w }];
    let mut arrival = None;
    let mut skipped_total = 0;
    for k in 0..200 {
        let skipped = usize::from(k % 7 == 3);
        for _ in 0..skipped {
            fake.advance();
        }
        skipped_total += skipped;
        let obs = fake.advance();
        let r = core.on_package(&obs, skipped, &mut cmds, obs.host_time);
        fake.apply(&r);
        if arrival.is_none() && r.q.iter().zip(&target).all(|(a, b)| (a - b).abs() < 1e-6) {
            arrival = Some(fake.obs.controller_time + DT);
        }
    }
    assert!(skipped_total > 20);
    let arrival = arrival.expect("the waypoint was reached");
    let due = t_w - OFFSET;
    // one period of slack on top: a skipped package can hide the exact arrival tick
    assert!(
        arrival >= due - 1e-9 && arrival < due + 2.0 * DT + 1e-9,
        "arrived at {arrival}, due {due}"
    );
}

#[test]
fn past_waypoints_are_ignored() {
    let mut fake = Fake::new();
    let mut core = Core::new(config(), &fake.obs, 7).expect("core");
    let mut q = HOME;
    q[0] += 0.1;
    let mut cmds = vec![Command::Waypoint {
        q,
        t: fake.obs.host_time - 0.1,
    }];
    for _ in 0..20 {
        tick(&mut core, &mut fake, &mut cmds);
    }
    assert_eq!(core.counters.ignored_waypoints, 1);
    assert!((core.command().q[0] - HOME[0]).abs() < 1e-12);
}

#[test]
fn command_watchdog_brakes_and_a_new_command_resumes() {
    let mut fake = Fake::new();
    let mut core = Core::new(config(), &fake.obs, 7).expect("core");
    let mut q = HOME;
    q[0] += 3.0;
    // A long, slow servo segment: still moving when the 0.5 s watchdog expires.
    let mut cmds = vec![Command::Servo { q, duration: 4.0 }];
    let mut braked_at = None;
    for k in 0..150 {
        tick(&mut core, &mut fake, &mut cmds);
        if braked_at.is_none() && core.mode() == LoopMode::Braking {
            braked_at = Some(k);
        }
    }
    let k = braked_at.expect("the watchdog fired");
    assert!((62..=64).contains(&k), "watchdog after {k} ticks");
    assert_eq!(core.counters.watchdog_stops, 1);
    assert!(core.command().qd.iter().all(|v| v.abs() < 1e-9), "at rest");
    assert!(
        core.command().q[0] < HOME[0] + 3.0 - 0.5,
        "stopped short of the target"
    );
    cmds.push(Command::Servo { q, duration: 1.0 });
    tick(&mut core, &mut fake, &mut cmds);
    assert_eq!(core.mode(), LoopMode::Running);
}

#[test]
fn a_stream_hold_during_a_stop_does_not_resume_the_plan() {
    let mut fake = Fake::new();
    let mut core = Core::new(config(), &fake.obs, 7).expect("core");
    let mut q = HOME;
    q[0] += 3.0;
    let mut cmds = vec![Command::Servo { q, duration: 4.0 }];
    for _ in 0..20 {
        tick(&mut core, &mut fake, &mut cmds);
    }
    cmds.push(Command::Stop);
    tick(&mut core, &mut fake, &mut cmds);
    assert_eq!(core.mode(), LoopMode::Braking);
    // One late package while braking: a stream hold.
    let last = fake.obs.host_time;
    core.on_silence(last + 1.5 * DT + 1e-9).expect("hold");
    assert_eq!(core.mode(), LoopMode::Hold);
    for _ in 0..150 {
        tick(&mut core, &mut fake, &mut cmds);
        assert_ne!(core.mode(), LoopMode::Running, "the stop was undone");
    }
    assert_eq!(core.mode(), LoopMode::Braking);
    assert!(core.command().qd.iter().all(|v| v.abs() < 1e-9), "at rest");
    assert!(
        core.command().q[0] < HOME[0] + 1.0,
        "the abandoned plan went on"
    );
    assert_eq!(core.counters.watchdog_stops, 0);
}

#[test]
fn silence_holds_at_one_and_a_half_periods_and_faults_at_three() {
    let mut fake = Fake::new();
    let mut core = Core::new(config(), &fake.obs, 7).expect("core");
    let mut cmds = Vec::new();
    tick(&mut core, &mut fake, &mut cmds);
    let last = fake.obs.host_time;
    assert!((core.deadline() - (last + 1.5 * DT)).abs() < 1e-12);
    assert!(core.on_silence(last + 1.4 * DT).is_none());
    let r = core.on_silence(last + 1.5 * DT + 1e-9).expect("hold");
    assert_eq!(r.mode, MODE_HOLD);
    assert_eq!(core.mode(), LoopMode::Hold);
    assert!((core.deadline() - (last + 3.0 * DT)).abs() < 1e-12);
    let r = core.on_silence(last + 3.0 * DT + 1e-9).expect("fault");
    assert_eq!(r.mode, MODE_STOP);
    assert!(matches!(core.fault(), Some(Fault::StreamSilent { .. })));
    // Packages come back: still faulted until re-armed.
    let r = tick(&mut core, &mut fake, &mut cmds);
    assert_eq!(r.mode, MODE_STOP);
    let obs = fake.advance();
    core.rearm(&obs).expect("rearm");
    let r = tick(&mut core, &mut fake, &mut cmds);
    assert_eq!(r.mode, MODE_SERVOJ);
}

#[test]
fn protective_stop_holds_until_cleared_and_rearmed() {
    let mut fake = Fake::new();
    let mut core = Core::new(config(), &fake.obs, 7).expect("core");
    let mut cmds = Vec::new();
    tick(&mut core, &mut fake, &mut cmds);
    fake.obs.safety_bits = (1 << 2) | (1 << 10);
    fake.obs.runtime_state = 4;
    let r = tick(&mut core, &mut fake, &mut cmds);
    assert_eq!(r.mode, MODE_STOP);
    assert!(matches!(core.fault(), Some(Fault::ProtectiveStop { .. })));
    let mut q = HOME;
    q[1] += 0.2;
    cmds.push(Command::Servo { q, duration: 0.5 });
    tick(&mut core, &mut fake, &mut cmds);
    assert!(
        cmds.is_empty(),
        "commands are drained and dropped while faulted"
    );
    let obs = fake.advance();
    assert!(core.rearm(&obs).unwrap_err().contains("protective stop"));
    fake.obs.safety_bits = 1;
    let obs = fake.advance();
    assert!(core.rearm(&obs).unwrap_err().contains("runtime_state 4"));
    fake.obs.runtime_state = 2;
    let obs = fake.advance();
    core.rearm(&obs).expect("rearm");
    assert_eq!(core.fault(), None);
}

#[test]
fn script_error_and_stop_are_faults() {
    let mut fake = Fake::new();
    let mut core = Core::new(config(), &fake.obs, 7).expect("core");
    let mut cmds = Vec::new();
    fake.obs.script_state = -1;
    tick(&mut core, &mut fake, &mut cmds);
    assert_eq!(core.fault(), Some(Fault::ScriptError { code: -1 }));
    let mut fake = Fake::new();
    let mut core = Core::new(config(), &fake.obs, 7).expect("core");
    fake.obs.runtime_state = 1;
    tick(&mut core, &mut fake, &mut cmds);
    assert_eq!(
        core.fault(),
        Some(Fault::ScriptStopped { runtime_state: 1 })
    );
}

#[test]
fn commanded_tcp_leaving_the_box_faults() {
    let mut fake = Fake::new();
    let mut cfg = config();
    let p = super::targets::tcp_position(&cfg.kinematics, &HOME);
    cfg.workspace = Workspace {
        min: [p[0] - 0.05, p[1] - 0.05, p[2] - 0.05],
        max: [p[0] + 0.05, p[1] + 0.05, p[2] + 0.05],
    };
    let mut core = Core::new(cfg, &fake.obs, 7).expect("core");
    let mut q = HOME;
    q[0] += 1.0;
    let mut cmds = vec![Command::Servo { q, duration: 1.0 }];
    for _ in 0..200 {
        tick(&mut core, &mut fake, &mut cmds);
    }
    assert!(matches!(core.fault(), Some(Fault::Workspace { .. })));
}

#[test]
fn shutdown_brakes_to_rest() {
    let mut fake = Fake::new();
    let mut core = Core::new(config(), &fake.obs, 7).expect("core");
    let mut q = HOME;
    q[0] += 1.0;
    let mut cmds = vec![Command::Servo { q, duration: 1.0 }];
    for _ in 0..40 {
        tick(&mut core, &mut fake, &mut cmds);
    }
    assert!(core.command().qd[0] > 0.1);
    core.begin_shutdown();
    let mut n = 0;
    while !core.shutdown_done() {
        tick(&mut core, &mut fake, &mut cmds);
        n += 1;
        assert!(n < 500, "never came to rest");
    }
    assert!(core.command().qd.iter().all(|v| v.abs() < 1e-9));
    assert_eq!(core.stop_registers(0.0).mode, MODE_STOP);
}

#[test]
fn the_gripper_register_must_be_a_free_output_double() {
    use super::LoopConfig;

    let mut cfg = LoopConfig::new("127.0.0.1");
    assert!(cfg.validate().is_ok());
    for ok in [0, 40, 47] {
        cfg.gripper_register = Some(ok);
        assert!(cfg.validate().is_ok(), "register {ok}");
    }
    // 24 is the servo program's echo-time output (register base 24); 48 does not exist.
    for bad in [24, 48] {
        cfg.gripper_register = Some(bad);
        let msg = cfg.validate().unwrap_err().to_string();
        assert!(
            msg.contains("gripper_register") && msg.contains(&bad.to_string()),
            "{msg}"
        );
    }
}
