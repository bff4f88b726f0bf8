//! The real-time control loop: a thread clocked by the controller's RTDE output packages that
//! streams jerk-limited joint targets to our `lifd_servo` program ([`super::script`]).
//!
//! [`RobotLoop::connect`] opens the RTDE session (output recipe at the configured rate, the
//! servo program's input recipe), uploads the program, waits until it runs, and starts the
//! thread. Each tick the thread (no Python, no allocation in steady state) reads the newest
//! package, checks runtime state, safety bits, script state and the sequence echo, takes the
//! new commands, advances the Ruckig stream (fed with its own previous output), writes the
//! registers and publishes state and timing ([`core::Core`] holds that logic, free of sockets).
//!
//! Commands come from other threads through [`RobotLoop::servo`] /
//! [`RobotLoop::schedule_waypoint`]: targets are checked and converted to joints there (so a
//! bad target is an error for the caller and never reaches the arm), then pushed into a short
//! mutex-guarded queue of fixed capacity that the loop swaps out once per tick.
//!
//! Closing (or dropping) the handle brakes within the limits, stops the program (`stopj`, then
//! a program that replaces it), pauses the stream and disconnects.

pub mod core;
pub mod priority;
pub mod stats;
pub mod targets;
#[cfg(test)]
mod tests;
mod thread;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use self::core::{Command, Core, CoreConfig, Fault, LoopMode, Observation};
use self::stats::StatsSummary;
use self::targets::{resolve, TargetFrame, Workspace};
use super::kinematics::{Joints, Kinematics, Pose};
use super::script::{self, ScriptConfig};
use super::session::{self, Session};
use super::trajectory::{JointLimits, JointState};
use crate::{InputError, Result, RobotError};

/// Commands the queue holds between two ticks.
pub const COMMAND_CAPACITY: usize = 1024;
/// Ticks of state history kept for [`RobotLoop::history`].
pub const HISTORY_CAPACITY: usize = 16384;
/// How long [`RobotLoop::connect`] waits for the servo program to report ready.
const SCRIPT_START_TIMEOUT: Duration = Duration::from_secs(5);

/// Everything [`RobotLoop::connect`] needs.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopConfig {
    /// Controller address.
    pub host: String,
    /// RTDE port (30004).
    pub rtde_port: u16,
    /// Script port (30003).
    pub script_port: u16,
    /// Dashboard port (29999), used by re-arm to resume a paused program.
    pub dashboard_port: u16,
    /// Output rate = control rate [Hz]: 125 (CB3 and default) or up to 500 on e-Series.
    pub frequency: f64,
    /// Joint limits of the commanded stream.
    pub limits: JointLimits,
    /// TCP workspace box.
    pub workspace: Workspace,
    /// No new command for this long [s]: decelerate and hold (infinite: never).
    pub command_timeout: f64,
    /// servoj lookahead [s], in [0.03, 0.2].
    pub lookahead: f64,
    /// servoj gain, in [100, 2000].
    pub gain: f64,
    /// Deceleration of controller-side stops [rad/s²].
    pub stop_deceleration: f64,
    /// The servo program's parameters.
    pub script: ScriptConfig,
    /// Bound on connecting and on every handshake reply [s].
    pub connect_timeout: f64,
    /// Stream gap that makes the loop hold, in periods (1.5).
    pub silence_hold: f64,
    /// Stream gap that faults the loop, in periods (3; raise it only for a simulator on an
    /// overloaded machine).
    pub silence_fault: f64,
    /// `SCHED_FIFO` priority (1..=99) of the loop thread, or `None` for normal scheduling
    /// ([`priority`]). A refused priority makes [`RobotLoop::connect`] fail.
    pub rt_priority: Option<i32>,
    /// Output double register (0..=47) to read the gripper opening from each tick, published
    /// as [`TickRecord::gripper`]; `None` reads none. The simulated `UR5e`'s task scene reports
    /// the opening in [0, 1] on register 40; a real arm needs its gripper forwarded there.
    pub gripper_register: Option<u8>,
}

impl LoopConfig {
    /// Defaults for a `UR5e` at `host` on the standard ports: 125 Hz, `UR5e` limits, the default
    /// workspace box, 1 s command watchdog, lookahead 0.1 s and gain 300 (Diffusion Policy's).
    #[must_use]
    pub fn new(host: &str) -> Self {
        Self {
            host: host.to_owned(),
            rtde_port: super::protocol::DEFAULT_PORT,
            script_port: session::SCRIPT_PORT,
            dashboard_port: session::DASHBOARD_PORT,
            frequency: 125.0,
            limits: JointLimits::ur5e(),
            workspace: Workspace::DEFAULT,
            command_timeout: 1.0,
            lookahead: 0.1,
            gain: 300.0,
            stop_deceleration: 4.0,
            script: ScriptConfig::default(),
            connect_timeout: 3.0,
            silence_hold: 1.5,
            silence_fault: 3.0,
            rt_priority: None,
            gripper_register: None,
        }
    }

    /// Checks every parameter.
    ///
    /// # Errors
    /// [`InputError::InvalidArgument`] / [`InputError::NonFinite`] naming the parameter.
    pub fn validate(&self) -> Result<()> {
        self.limits.validate()?;
        self.workspace.validate()?;
        self.script.validate()?;
        priority::validate(self.rt_priority)?;
        if let Some(r) = self.gripper_register {
            let name = gripper_field(r);
            if r > 47 || self.script.output_names().contains(&name) {
                return Err(InputError::InvalidArgument(format!(
                    "gripper_register must be an output double register in 0..=47 that the \
                     servo program does not write ({}), got {r}",
                    self.script.output_names()[2]
                ))
                .into());
            }
        }
        let ranges: [(&str, f64, f64, f64); 5] = [
            ("frequency", self.frequency, 1.0, 500.0),
            ("lookahead", self.lookahead, 0.03, 0.2),
            ("gain", self.gain, 100.0, 2000.0),
            ("stop_deceleration", self.stop_deceleration, 0.1, 40.0),
            ("connect_timeout", self.connect_timeout, 0.01, 600.0),
        ];
        for (name, v, lo, hi) in ranges {
            if !(v.is_finite() && (lo..=hi).contains(&v)) {
                return Err(InputError::InvalidArgument(format!(
                    "{name} must be in [{lo}, {hi}], got {v}"
                ))
                .into());
            }
        }
        let (hold, fault) = (self.silence_hold, self.silence_fault);
        if !(hold.is_finite()
            && fault.is_finite()
            && 1.0 <= hold
            && hold < fault
            && fault <= 1000.0)
        {
            return Err(InputError::InvalidArgument(format!(
                "silence thresholds need 1 <= silence_hold < silence_fault <= 1000 periods, got \
                 {hold} and {fault}"
            ))
            .into());
        }
        if self.command_timeout.is_nan() || self.command_timeout <= 0.0 {
            return Err(InputError::InvalidArgument(format!(
                "command_timeout must be positive (inf disables it), got {}",
                self.command_timeout
            ))
            .into());
        }
        Ok(())
    }
}

/// The RTDE output field the gripper opening is read from.
fn gripper_field(register: u8) -> String {
    format!("output_double_register_{register}")
}

/// What one tick published.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickRecord {
    /// Controller `timestamp` [s].
    pub controller_time: f64,
    /// Host monotonic time the package was read [s] (Python's `time.monotonic()` clock).
    pub host_time: f64,
    /// Estimated host minus controller time [s].
    pub clock_offset: f64,
    /// Measured joints [rad].
    pub q: Joints,
    /// Measured joint velocities [rad/s].
    pub qd: Joints,
    /// The controller's own target joints [rad].
    pub target_q: Joints,
    /// Measured TCP pose (x, y, z [m], rotation vector [rad]).
    pub tcp_pose: [f64; 6],
    /// The command computed this tick (the servoj target for one period later).
    pub command: JointState,
    /// Sequence number it was sent with.
    pub seq: i32,
    /// The loop's mode after the tick.
    pub mode: LoopMode,
    /// Gripper opening read from [`LoopConfig::gripper_register`] (NaN without one).
    pub gripper: f64,
}

/// Host monotonic seconds on the same clock as Python's `time.monotonic()`, anchored once.
#[derive(Debug, Clone, Copy)]
pub struct HostClock {
    base: Instant,
    base_secs: f64,
}

impl HostClock {
    /// A clock on which `Instant::now()` reads `monotonic_now` seconds.
    #[must_use]
    pub fn anchored(monotonic_now: f64) -> Self {
        Self {
            base: Instant::now(),
            base_secs: monotonic_now,
        }
    }

    /// Seconds now.
    #[must_use]
    pub fn now(&self) -> f64 {
        self.base_secs + self.base.elapsed().as_secs_f64()
    }

    /// The instant of `t` seconds (never before the anchor).
    #[must_use]
    pub fn instant(&self, t: f64) -> Instant {
        let d = (t - self.base_secs).clamp(0.0, 1e9);
        self.base + Duration::from_secs_f64(d)
    }
}

/// What the loop thread and the handle share.
#[derive(Debug)]
struct Shared {
    commands: Mutex<Vec<Command>>,
    state: Mutex<LoopState>,
    stop: AtomicBool,
}

#[derive(Debug)]
struct LoopState {
    core: Core,
    latest: TickRecord,
    history: Vec<TickRecord>,
    next: usize,
    full: bool,
    error: Option<String>,
    alive: bool,
    rearm_requested: bool,
    rearm_result: Option<std::result::Result<(), String>>,
    last_obs: Observation,
}

impl LoopState {
    fn publish(&mut self, record: &TickRecord) {
        self.latest = *record;
        if let Some(slot) = self.history.get_mut(self.next) {
            *slot = *record;
        }
        self.next += 1;
        if self.next == self.history.len() {
            self.next = 0;
            self.full = true;
        }
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic while holding the lock leaves plain data behind; keep using it.
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// The handle of a running loop. Dropping it closes the loop (see [`RobotLoop::close`]).
#[derive(Debug)]
pub struct RobotLoop {
    cfg: LoopConfig,
    kinematics: Kinematics,
    clock: HostClock,
    shared: Arc<Shared>,
    thread: Mutex<Option<JoinHandle<Option<Session>>>>,
    ik_seed: Mutex<Joints>,
    closed: AtomicBool,
}

impl RobotLoop {
    /// Connects, uploads the servo program, waits until it runs and starts the loop thread.
    /// `monotonic_now` is the caller's monotonic clock now (Python's `time.monotonic()`), the
    /// time base of [`RobotLoop::schedule_waypoint`] and of the published host times.
    ///
    /// # Errors
    /// [`InputError::InvalidArgument`] for a bad configuration or an arm outside the limits;
    /// [`RobotError::NotFound`] / [`RobotError::InUse`] for refused recipe fields;
    /// [`RobotError::Connection`] when the controller cannot be reached;
    /// [`RobotError::Priority`] when the real-time priority is refused (the message names the
    /// missing `CAP_SYS_NICE` / rtprio limit); [`RobotError::Fault`] when the program does not
    /// start.
    pub fn connect(cfg: LoopConfig, monotonic_now: f64) -> Result<Self> {
        cfg.validate()?;
        if let Some(p) = cfg.rt_priority {
            // Refused before anything reaches the controller.
            priority::probe(p)?;
        }
        let clock = HostClock::anchored(monotonic_now);
        let (session, io, first, kinematics, seq) = thread::start_session(&cfg, &clock)?;
        let core_cfg = CoreConfig {
            dt: 1.0 / cfg.frequency,
            limits: cfg.limits,
            workspace: cfg.workspace,
            kinematics,
            command_timeout: cfg.command_timeout,
            lookahead: cfg.lookahead,
            gain: cfg.gain,
            stop_deceleration: cfg.stop_deceleration,
            silence_hold: cfg.silence_hold,
            silence_fault: cfg.silence_fault,
        };
        let core = Core::new(core_cfg, &first, seq)?;
        let record = thread::record(&first, &core, seq, io.gripper());
        let shared = Arc::new(Shared {
            commands: Mutex::new(Vec::with_capacity(COMMAND_CAPACITY)),
            state: Mutex::new(LoopState {
                core,
                latest: record,
                history: vec![record; HISTORY_CAPACITY],
                next: 0,
                full: false,
                error: None,
                alive: true,
                rearm_requested: false,
                rearm_result: None,
                last_obs: first,
            }),
            stop: AtomicBool::new(false),
        });
        let worker = Arc::clone(&shared);
        let rt_priority = cfg.rt_priority;
        let (started_tx, started_rx) = std::sync::mpsc::channel::<Result<()>>();
        let handle = std::thread::Builder::new()
            .name("lifd-rtde-loop".into())
            .spawn(move || {
                let started = rt_priority.map_or(Ok(()), priority::apply_to_current_thread);
                let ok = started.is_ok();
                let _ = started_tx.send(started);
                if ok {
                    thread::run(session, io, &worker, clock)
                } else {
                    Some(session)
                }
            })
            .map_err(|e| RobotError::State(format!("cannot start the control thread: {e}")))?;
        let this = Self {
            cfg,
            kinematics,
            clock,
            shared,
            thread: Mutex::new(Some(handle)),
            ik_seed: Mutex::new(first.q),
            closed: AtomicBool::new(false),
        };
        let started = started_rx.recv().unwrap_or_else(|_| {
            Err(RobotError::State("the control thread ended before it started".into()).into())
        });
        match started {
            Ok(()) => Ok(this),
            Err(e) => {
                // The thread sent nothing: stop the program and disconnect.
                let _ = this.close();
                Err(e)
            }
        }
    }

    /// The configuration it runs with.
    #[must_use]
    pub fn config(&self) -> &LoopConfig {
        &self.cfg
    }

    /// The kinematics (with the controller's TCP offset) targets are converted with.
    #[must_use]
    pub fn kinematics(&self) -> &Kinematics {
        &self.kinematics
    }

    /// Host monotonic seconds now, on the loop's clock.
    #[must_use]
    pub fn now(&self) -> f64 {
        self.clock.now()
    }

    /// Checks a target and converts it to joints (IK nearest the previous target, or the
    /// joints at start), without queueing it.
    ///
    /// # Errors
    /// As [`targets::resolve`].
    pub fn resolve(&self, target: &[f64; 6], frame: TargetFrame) -> Result<Joints> {
        let seed = *lock(&self.ik_seed);
        resolve(
            target,
            frame,
            &seed,
            &self.kinematics,
            &self.cfg.limits,
            &self.cfg.workspace,
        )
    }

    /// Diffusion Policy's `servoL`: from now, one segment to `target` lasting `duration`
    /// seconds (longer when the speed limits need it).
    ///
    /// # Errors
    /// A bad target (see [`targets::resolve`]) or duration; as [`RobotLoop::check_running`]
    /// when the loop is faulted or stopped; [`RobotError::State`] when its queue is full.
    /// Nothing moves then.
    pub fn servo(&self, target: &[f64; 6], frame: TargetFrame, duration: f64) -> Result<()> {
        if !(duration.is_finite() && duration >= 0.0) {
            return Err(InputError::InvalidArgument(format!(
                "duration must be finite and >= 0 s, got {duration}"
            ))
            .into());
        }
        let q = self.resolve(target, frame)?;
        self.push(Command::Servo { q, duration })?;
        *lock(&self.ik_seed) = q;
        Ok(())
    }

    /// Diffusion Policy's `schedule_waypoint`: reach `target` at host monotonic time `t`
    /// (seconds); a time not in the future is ignored (counted in the stats).
    ///
    /// # Errors
    /// As [`RobotLoop::servo`], and a non-finite `t`.
    pub fn schedule_waypoint(&self, target: &[f64; 6], frame: TargetFrame, t: f64) -> Result<()> {
        if !t.is_finite() {
            return Err(InputError::NonFinite {
                name: "t".into(),
                location: format!("value {t}"),
            }
            .into());
        }
        let q = self.resolve(target, frame)?;
        self.push(Command::Waypoint { q, t })?;
        *lock(&self.ik_seed) = q;
        Ok(())
    }

    /// Decelerate within the limits and hold (the plan is dropped).
    ///
    /// # Errors
    /// As [`RobotLoop::servo`] for the loop's state.
    pub fn stop_motion(&self) -> Result<()> {
        self.push(Command::Stop)
    }

    fn push(&self, command: Command) -> Result<()> {
        self.check_running()?;
        let mut queue = lock(&self.shared.commands);
        if queue.len() >= COMMAND_CAPACITY {
            return Err(RobotError::State(format!(
                "the command queue is full ({COMMAND_CAPACITY} commands since the last tick): \
                 the control loop is not keeping up"
            ))
            .into());
        }
        queue.push(command);
        Ok(())
    }

    /// Whether the loop takes commands.
    ///
    /// # Errors
    /// [`RobotError::State`] when the loop is closed, [`RobotError::Connection`] when it died
    /// (the connection broke or went silent), [`RobotError::Fault`] when the robot is faulted;
    /// each with the reason.
    pub fn check_running(&self) -> Result<()> {
        if self.closed.load(Ordering::Acquire) {
            return Err(RobotError::State("the robot connection is closed".into()).into());
        }
        let st = lock(&self.shared.state);
        if let Some(e) = &st.error {
            return Err(RobotError::Connection {
                addr: format!("{}:{}", self.cfg.host, self.cfg.rtde_port),
                message: format!("the control loop stopped: {e}"),
            }
            .into());
        }
        if let Some(f) = st.core.fault() {
            return Err(RobotError::Fault(format!("robot fault: {f}")).into());
        }
        Ok(())
    }

    /// Whether [`RobotLoop::close`] ran.
    #[must_use]
    pub fn is_closed(&self) -> bool {
        self.closed.load(Ordering::Acquire)
    }

    /// The newest published tick.
    #[must_use]
    pub fn state(&self) -> TickRecord {
        lock(&self.shared.state).latest
    }

    /// The fault in force, if any, and the connection error, if the loop died.
    #[must_use]
    pub fn fault(&self) -> (Option<Fault>, Option<String>) {
        let st = lock(&self.shared.state);
        (st.core.fault(), st.error.clone())
    }

    /// Up to the last `n` ticks, oldest first.
    #[must_use]
    pub fn history(&self, n: usize) -> Vec<TickRecord> {
        let st = lock(&self.shared.state);
        let held = if st.full { st.history.len() } else { st.next };
        let n = n.min(held);
        let cap = st.history.len();
        (0..n)
            .filter_map(|k| st.history.get((st.next + cap - n + k) % cap).copied())
            .collect()
    }

    /// Timing statistics so far.
    #[must_use]
    pub fn stats(&self) -> StatsSummary {
        let counters = lock(&self.shared.state).core.counters.clone();
        counters.summary()
    }

    /// Clears a fault once the robot is ready again: a paused program is resumed (dashboard
    /// `play`), a stopped one uploaded again; then the loop restarts at rest at the measured
    /// joints with an empty plan. A protective or emergency stop must be cleared on the
    /// controller first (pendant or dashboard `unlock protective stop`).
    ///
    /// # Errors
    /// [`RobotError::Fault`] naming what still blocks motion; [`RobotError::State`] when the
    /// loop is closed or dead.
    #[allow(
        clippy::disallowed_methods,
        reason = "the caller's thread polls for the loop's answer; the loop itself never sleeps"
    )]
    pub fn rearm(&self, timeout: f64) -> Result<()> {
        if self.closed.load(Ordering::Acquire) {
            return Err(RobotError::State("the robot connection is closed".into()).into());
        }
        let deadline = Instant::now() + Duration::from_secs_f64(timeout.clamp(0.1, 60.0));
        // Judge by packages that left the controller after this call (a stop cleared a moment
        // ago shows in the next ones).
        let ticks = lock(&self.shared.state).core.counters.ticks;
        let fresh = Instant::now() + Duration::from_millis(500);
        while lock(&self.shared.state).core.counters.ticks < ticks + 2 && Instant::now() < fresh {
            std::thread::sleep(Duration::from_millis(1));
        }
        let (fault, obs, error) = {
            let st = lock(&self.shared.state);
            (st.core.fault(), st.last_obs, st.error.clone())
        };
        if let Some(e) = error {
            return Err(RobotError::State(format!(
                "the control loop stopped ({e}); connect again"
            ))
            .into());
        }
        if fault.is_none() {
            return Ok(());
        }
        if let Some(f @ (Fault::ProtectiveStop { .. } | Fault::SafetyStop { .. })) =
            self::core::check(&obs)
        {
            return Err(RobotError::Fault(format!("cannot rearm: {f}")).into());
        }
        let timeout = Duration::from_secs_f64(self.cfg.connect_timeout);
        if obs.runtime_state == 4 || obs.runtime_state == 3 {
            let reply = session::dashboard_command(
                &self.cfg.host,
                self.cfg.dashboard_port,
                "play",
                timeout,
            )?;
            if reply.to_lowercase().contains("failed") {
                return Err(RobotError::Fault(format!(
                    "cannot rearm: the dashboard refused to resume the program ({reply})"
                ))
                .into());
            }
        } else if obs.runtime_state != 2 || obs.script_state <= 0 {
            let text = script::servo_program(&self.cfg.script)?;
            session::upload_script(&self.cfg.host, self.cfg.script_port, &text, timeout)?;
        }
        {
            let mut st = lock(&self.shared.state);
            st.rearm_requested = true;
            st.rearm_result = None;
        }
        loop {
            std::thread::sleep(Duration::from_millis(2));
            let mut st = lock(&self.shared.state);
            if let Some(e) = &st.error {
                return Err(RobotError::State(format!("the control loop stopped ({e})")).into());
            }
            match st.rearm_result.take() {
                Some(Ok(())) => {
                    let q = st.last_obs.q;
                    drop(st);
                    *lock(&self.ik_seed) = q;
                    return Ok(());
                }
                Some(Err(why)) if Instant::now() >= deadline => {
                    st.rearm_requested = false;
                    return Err(RobotError::Fault(format!("cannot rearm: {why}")).into());
                }
                // Not ready yet (the program is starting): ask again next tick.
                Some(Err(_)) => st.rearm_requested = true,
                None if Instant::now() >= deadline => {
                    st.rearm_requested = false;
                    return Err(RobotError::Fault(
                        "cannot rearm: the control loop did not answer in time".into(),
                    )
                    .into());
                }
                None => {}
            }
        }
    }

    /// Brakes within the limits, stops the servo program, pauses the stream and disconnects.
    /// Idempotent; also what dropping the handle does.
    ///
    /// # Errors
    /// [`RobotError::Connection`] when the stop program cannot be sent (the connection is closed
    /// anyway).
    pub fn close(&self) -> Result<()> {
        if self.closed.swap(true, Ordering::AcqRel) {
            return Ok(());
        }
        self.shared.stop.store(true, Ordering::Release);
        let handle = lock(&self.thread).take();
        let session = handle.and_then(|h| h.join().ok()).flatten();
        let timeout = Duration::from_secs_f64(self.cfg.connect_timeout.min(2.0));
        let stop = script::stop_program(self.cfg.stop_deceleration);
        let sent = session::upload_script(&self.cfg.host, self.cfg.script_port, &stop, timeout);
        if let Some(mut s) = session {
            let _ = s.pause();
        }
        sent
    }
}

impl Drop for RobotLoop {
    fn drop(&mut self) {
        let _ = self.close();
    }
}

/// The measured TCP pose as a [`Pose`] array (helper for callers printing state).
#[must_use]
pub fn pose_of(kin: &Kinematics, q: &Joints) -> [f64; 6] {
    Pose::from_isometry(&kin.forward(q)).to_array()
}
