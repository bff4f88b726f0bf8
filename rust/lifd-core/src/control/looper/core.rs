//! The loop's per-tick logic, free of sockets and clocks so it can be tested on a simulated
//! clock: timing and echo bookkeeping, the state checks, commands into the schedule, the
//! command watchdog, stream-silence hold and fault, and the registers to send.

use std::fmt;

use super::stats::LoopCounters;
use super::targets::{tcp_position, Workspace};
use crate::control::kinematics::{Joints, Kinematics};
use crate::control::script::{MODE_HOLD, MODE_SERVOJ, MODE_STOP};
use crate::control::trajectory::{JointLimits, JointState, Schedule, Streamer, WaypointOutcome};
use crate::Result;

/// Sequence numbers remembered for the latency of their echo.
const SENT_SLOTS: usize = 256;
/// The most missed control periods one package catches up along the trajectory (bounded work
/// per tick; a longer gap is a stream fault long before this at the default silence limits).
const MAX_CATCH_UP: usize = 64;
/// How far the commanded TCP may stray outside the workspace box before the loop faults [m]
/// (joint-space motion between two targets inside the box can bulge slightly out of it).
pub const WORKSPACE_MARGIN: f64 = 0.02;

/// One output package's worth of robot state, as the loop reads it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Observation {
    /// Controller `timestamp` [s].
    pub controller_time: f64,
    /// Host monotonic time the package was read [s].
    pub host_time: f64,
    /// `actual_q` [rad].
    pub q: Joints,
    /// `actual_qd` [rad/s].
    pub qd: Joints,
    /// `target_q` [rad].
    pub target_q: Joints,
    /// `actual_TCP_pose` (x, y, z [m], rotation vector [rad]).
    pub tcp_pose: [f64; 6],
    /// `runtime_state` (2: playing).
    pub runtime_state: u32,
    /// `safety_status_bits` (bit 0 normal, 1 reduced, 2 protective stop, ...).
    pub safety_bits: u32,
    /// The script's state register (1 ready, 2 servoing, 3 stopping, <0 error, 0 not running).
    pub script_state: i32,
    /// The script's echo of the last sequence number it consumed.
    pub echo_seq: i32,
}

/// A command from the user, already checked and in joint space.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    /// Diffusion Policy's `servoL`: replace the plan by one segment to `q` lasting `duration`.
    Servo {
        /// Target joints [rad].
        q: Joints,
        /// Segment duration [s] (stretched when the speed limits need it).
        duration: f64,
    },
    /// Diffusion Policy's `schedule_waypoint`: reach `q` at host monotonic time `t`.
    Waypoint {
        /// Target joints [rad].
        q: Joints,
        /// Host monotonic time [s].
        t: f64,
    },
    /// Decelerate within the limits and hold.
    Stop,
}

/// Why the loop stopped commanding motion; cleared only by a re-arm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Fault {
    /// Protective stop (`safety_status_bits` bit 2).
    ProtectiveStop {
        /// The safety bits seen.
        bits: u32,
    },
    /// Another safety stop (e-stop, safeguard stop, violation, fault).
    SafetyStop {
        /// The safety bits seen.
        bits: u32,
    },
    /// The program is not playing (`runtime_state` other than 2).
    ScriptStopped {
        /// The runtime state seen.
        runtime_state: u32,
    },
    /// The servo program reported an error code (-1 step too fast, -2 not finite, -3 mode)
    /// or is not running (0).
    ScriptError {
        /// The script state register.
        code: i32,
    },
    /// No output package for `silence_fault` periods (3 by default).
    StreamSilent {
        /// The gap since the last package [s].
        gap: f64,
    },
    /// The commanded TCP left the workspace box.
    Workspace {
        /// The commanded TCP position [m].
        position: [f64; 3],
    },
    /// The trajectory generator found no trajectory (not expected with valid limits).
    Planning,
}

impl fmt::Display for Fault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Self::ProtectiveStop { bits } => write!(
                f,
                "protective stop (safety_status_bits {bits:#x}); clear it on the controller, then \
                 rearm()"
            ),
            Self::SafetyStop { bits } => write!(
                f,
                "safety stop (safety_status_bits {bits:#x}: not normal); clear it, then rearm()"
            ),
            Self::ScriptStopped { runtime_state } => write!(
                f,
                "the servo program is not playing (runtime_state {runtime_state}); rearm() \
                 restarts it"
            ),
            Self::ScriptError { code: 0 } => {
                write!(f, "the servo program is not running; rearm() restarts it")
            }
            Self::ScriptError { code } => write!(
                f,
                "the servo program refused a command (state {code}: -1 step too fast, -2 not \
                 finite, -3 unknown mode)"
            ),
            Self::StreamSilent { gap } => write!(
                f,
                "RTDE stream silent for {:.1} ms; the arm was stopped",
                gap * 1e3
            ),
            Self::Workspace { position: p } => write!(
                f,
                "commanded TCP at ({:.3}, {:.3}, {:.3}) m left the workspace box; the arm was \
                 stopped",
                p[0], p[1], p[2]
            ),
            Self::Planning => write!(f, "the trajectory generator found no trajectory"),
        }
    }
}

/// What the loop is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LoopMode {
    /// Following the plan.
    Running,
    /// Braking to rest and holding (command watchdog or a stop command).
    Braking,
    /// The stream has a gap of `silence_hold` periods or more: holding the last command.
    Hold,
    /// Faulted: stopped until re-armed.
    Fault,
    /// Braking before the connection closes.
    ShuttingDown,
}

impl LoopMode {
    /// Lower-case name (`running`, `braking`, `hold`, `fault`, `shutting_down`).
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::Running => "running",
            Self::Braking => "braking",
            Self::Hold => "hold",
            Self::Fault => "fault",
            Self::ShuttingDown => "shutting_down",
        }
    }
}

/// The input registers of one tick (the `lifd_servo` recipe).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Registers {
    /// Sequence number.
    pub seq: i32,
    /// Mode ([`MODE_HOLD`], [`MODE_SERVOJ`], [`MODE_STOP`]).
    pub mode: i32,
    /// Target joints [rad].
    pub q: Joints,
    /// servoj `t` [s].
    pub t: f64,
    /// servoj lookahead [s].
    pub lookahead: f64,
    /// servoj gain.
    pub gain: f64,
    /// stopj deceleration [rad/s²].
    pub deceleration: f64,
}

/// Fixed parameters of the loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoreConfig {
    /// Control period [s] (1 / output frequency).
    pub dt: f64,
    /// Joint limits of the commanded stream.
    pub limits: JointLimits,
    /// TCP workspace box.
    pub workspace: Workspace,
    /// Kinematics with the controller's TCP offset.
    pub kinematics: Kinematics,
    /// No new command for this long [s]: decelerate and hold (infinite: never).
    pub command_timeout: f64,
    /// servoj lookahead [s].
    pub lookahead: f64,
    /// servoj gain.
    pub gain: f64,
    /// Deceleration of stops the controller performs [rad/s²].
    pub stop_deceleration: f64,
    /// Stream gap that makes the loop hold, in periods (`docs/rtde.md` §9: 1.5).
    pub silence_hold: f64,
    /// Stream gap that faults the loop, in periods (`docs/rtde.md` §9: 3).
    pub silence_fault: f64,
}

/// The loop's state between ticks.
#[derive(Debug)]
pub struct Core {
    cfg: CoreConfig,
    streamer: Streamer,
    schedule: Schedule,
    command: JointState,
    seq: i32,
    sent: [(i32, f64); SENT_SLOTS],
    last_echo: i32,
    offset: f64,
    last_host: f64,
    last_resend: f64,
    last_ts: f64,
    last_command: f64,
    mode: LoopMode,
    /// The mode a stream hold interrupted, restored when packages come back (a hold during a
    /// stop must not resume the abandoned plan).
    held_from: LoopMode,
    fault: Option<Fault>,
    /// Counters and timing rings.
    pub counters: LoopCounters,
}

impl Core {
    /// A loop holding the arm where `first` says it is; `seq` is the last sequence number
    /// sent before (the next one is `seq + 1`).
    ///
    /// # Errors
    /// Invalid limits or period, or measured joints outside the limits.
    pub fn new(cfg: CoreConfig, first: &Observation, seq: i32) -> Result<Self> {
        cfg.workspace.validate()?;
        let streamer = Streamer::new(cfg.limits, cfg.dt, first.q, first.controller_time)?;
        let schedule = Schedule::new(first.q, first.controller_time, &cfg.limits)?;
        Ok(Self {
            cfg,
            streamer,
            schedule,
            command: JointState::at_rest(first.q),
            seq,
            sent: [(i32::MIN, 0.0); SENT_SLOTS],
            last_echo: first.echo_seq,
            offset: first.host_time - first.controller_time,
            last_host: first.host_time,
            last_resend: first.host_time,
            last_ts: first.controller_time,
            last_command: first.host_time,
            mode: LoopMode::Running,
            held_from: LoopMode::Running,
            fault: None,
            counters: LoopCounters::new(8192),
        })
    }

    /// The configuration.
    #[must_use]
    pub fn config(&self) -> &CoreConfig {
        &self.cfg
    }

    /// The last commanded state (the target of the last servoj).
    #[must_use]
    pub fn command(&self) -> &JointState {
        &self.command
    }

    /// What the loop is doing.
    #[must_use]
    pub fn mode(&self) -> LoopMode {
        self.mode
    }

    /// The fault in force, if any.
    #[must_use]
    pub fn fault(&self) -> Option<Fault> {
        self.fault
    }

    /// Estimated `host time - controller time` [s] (a slowly rising minimum of the samples).
    #[must_use]
    pub fn clock_offset(&self) -> f64 {
        self.offset
    }

    /// Whether a shutdown has braked to rest.
    #[must_use]
    pub fn shutdown_done(&self) -> bool {
        self.fault.is_some() || (self.mode == LoopMode::ShuttingDown && self.streamer.is_settled())
    }

    /// The host time by which the next package is due before the loop acts on silence:
    /// `silence_hold` periods after the last package (1.5 by default: hold), then
    /// `silence_fault` (3: fault), then once per period (the
    /// hold or stop is re-sent so the controller's watchdog keeps seeing the sequence move).
    #[must_use]
    pub fn deadline(&self) -> f64 {
        let dt = self.cfg.dt;
        match (self.mode, self.fault) {
            (LoopMode::Hold, None) => self.last_host + self.cfg.silence_fault * dt,
            (_, None) if self.last_resend <= self.last_host => {
                self.last_host + self.cfg.silence_hold * dt
            }
            _ => self.last_resend.max(self.last_host) + dt,
        }
    }

    /// One output package: bookkeeping, checks, `commands` (drained), the next commanded
    /// state, and the registers to send at host time `now`.
    pub fn on_package(
        &mut self,
        obs: &Observation,
        skipped: usize,
        commands: &mut Vec<Command>,
        now: f64,
    ) -> Registers {
        let dt = self.cfg.dt;
        let c = &mut self.counters;
        if c.ticks > 0 {
            let period = obs.host_time - self.last_host;
            c.periods.push(period);
            if period > 1.5 * dt {
                c.deadline_misses += 1;
            }
        }
        c.ticks += 1;
        c.skipped_packages += skipped as u64;
        let sample = obs.host_time - obs.controller_time;
        self.offset =
            sample.min(self.offset + 1e-3 * (obs.controller_time - self.last_ts).max(0.0));
        self.last_host = obs.host_time;
        self.last_resend = obs.host_time;
        self.last_ts = obs.controller_time;
        self.note_echo(obs);
        if self.mode == LoopMode::Hold {
            self.mode = self.held_from;
        }
        if self.fault.is_none() {
            if let Some(f) = check(obs) {
                self.enter_fault(f);
            }
        }
        for command in commands.drain(..) {
            self.apply(command, obs);
        }
        self.run_watchdog(obs.host_time);
        let mut registers = self.advance(obs.controller_time);
        registers.seq = self.next_seq(now);
        registers
    }

    /// The loop woke up at host time `now` without a package: hold after 1.5 periods, fault
    /// after 3, and re-send the hold or stop once per period. `None`: nothing to send yet.
    pub fn on_silence(&mut self, now: f64) -> Option<Registers> {
        let dt = self.cfg.dt;
        let gap = now - self.last_host;
        if gap < self.cfg.silence_hold * dt {
            return None;
        }
        if self.fault.is_none() && gap >= self.cfg.silence_fault * dt {
            self.counters.last_fault_gap = gap;
            self.enter_fault(Fault::StreamSilent { gap });
        } else if self.fault.is_none() && self.mode != LoopMode::Hold {
            self.held_from = self.mode;
            self.mode = LoopMode::Hold;
            self.counters.stream_holds += 1;
            self.counters.last_hold_gap = gap;
        } else if now - self.last_resend < dt {
            return None;
        }
        self.last_resend = now;
        let mut registers = self.registers(if self.fault.is_some() {
            MODE_STOP
        } else {
            MODE_HOLD
        });
        registers.seq = self.next_seq(now);
        Some(registers)
    }

    /// Clears a fault if `obs` shows the robot ready again: the stream restarts at rest at the
    /// measured joints, with an empty plan.
    ///
    /// # Errors
    /// The fault still in force, as text.
    pub fn rearm(&mut self, obs: &Observation) -> std::result::Result<(), String> {
        if let Some(f) = check(obs) {
            return Err(f.to_string());
        }
        if let Some(Fault::ScriptError { code }) = self.fault {
            if obs.script_state == code {
                return Err(Fault::ScriptError { code }.to_string());
            }
        }
        self.streamer.reset(obs.q).map_err(|e| e.to_string())?;
        self.streamer
            .set_time(obs.controller_time)
            .map_err(|e| e.to_string())?;
        self.schedule
            .reset(obs.q, obs.controller_time)
            .map_err(|e| e.to_string())?;
        self.command = JointState::at_rest(obs.q);
        self.fault = None;
        self.mode = LoopMode::Running;
        self.last_command = obs.host_time;
        Ok(())
    }

    /// The registers of a final controller-side stop (`stopj`), with the next sequence number.
    pub fn stop_registers(&mut self, now: f64) -> Registers {
        let mut r = self.registers(MODE_STOP);
        r.seq = self.next_seq(now);
        r
    }

    /// Starts braking to rest before the connection closes.
    pub fn begin_shutdown(&mut self) {
        if self.fault.is_none() {
            self.mode = LoopMode::ShuttingDown;
            self.streamer.stop();
        }
    }

    fn note_echo(&mut self, obs: &Observation) {
        let echo = obs.echo_seq;
        if echo == self.last_echo {
            return;
        }
        if let Some(&(seq, sent_at)) = self.sent.get(slot(echo)) {
            if seq == echo {
                self.counters.latencies.push(obs.host_time - sent_at);
            }
        }
        let gap = i64::from(echo) - i64::from(self.last_echo) - 1;
        if (1..1000).contains(&gap) && self.counters.ticks > 2 {
            self.counters.lost_echoes += gap as u64;
        }
        self.last_echo = echo;
    }

    fn enter_fault(&mut self, fault: Fault) {
        self.fault = Some(fault);
        self.mode = LoopMode::Fault;
        self.streamer.stop();
    }

    fn apply(&mut self, command: Command, obs: &Observation) {
        if self.fault.is_some() || self.mode == LoopMode::ShuttingDown {
            return;
        }
        let now = obs.controller_time;
        if matches!(command, Command::Servo { .. } | Command::Waypoint { .. })
            && self.mode == LoopMode::Braking
        {
            let q = self.streamer.state().q;
            if self.schedule.reset(q, now).is_err() {
                return;
            }
            self.mode = LoopMode::Running;
        }
        self.last_command = obs.host_time;
        match command {
            Command::Servo { q, duration } => {
                if self.schedule.servo(&q, duration, now).is_err() {
                    self.counters.ignored_waypoints += 1;
                }
            }
            Command::Waypoint { q, t } => {
                let at = t - self.offset;
                match self.schedule.schedule_waypoint(&q, at, now) {
                    Ok(WaypointOutcome::Scheduled { .. }) => {}
                    Ok(WaypointOutcome::Ignored) | Err(_) => self.counters.ignored_waypoints += 1,
                }
            }
            Command::Stop => {
                self.mode = LoopMode::Braking;
                self.streamer.stop();
            }
        }
    }

    fn run_watchdog(&mut self, host: f64) {
        if self.mode != LoopMode::Running || host - self.last_command <= self.cfg.command_timeout {
            return;
        }
        let moving = !self.streamer.is_settled() || self.schedule.end_time() > self.last_ts;
        if moving {
            self.mode = LoopMode::Braking;
            self.streamer.stop();
            self.counters.watchdog_stops += 1;
        }
    }

    /// The next commanded state and the registers carrying it (sequence number unset).
    fn advance(&mut self, ts: f64) -> Registers {
        // The last command was for the streamer's time; packages the host missed since then
        // (the controller's clock moved on by more than one period) are caught up along the
        // same trajectory, so the stream stays on the controller's clock instead of falling one
        // period behind per missed package. The commands for those periods were never sent.
        let missed = ((ts - self.streamer.time()) / self.cfg.dt).round();
        let steps = if missed.is_finite() && missed > 0.0 {
            1 + (missed as usize).min(MAX_CATCH_UP)
        } else {
            1
        };
        let mut next = Ok(self.command);
        for step in 0..steps {
            if step + 1 == steps {
                // The state about to be computed is for `ts + dt`: the current one is "at" `ts`.
                let _ = self.streamer.set_time(ts);
            }
            next = match self.mode {
                LoopMode::Running | LoopMode::Hold => self.streamer.follow(&self.schedule),
                LoopMode::Braking | LoopMode::ShuttingDown | LoopMode::Fault => {
                    self.streamer.update()
                }
            };
            if next.is_err() {
                break;
            }
        }
        match next {
            Ok(state) => self.command = state,
            Err(_) => self.enter_fault(Fault::Planning),
        }
        if self.fault.is_none() {
            let p = tcp_position(&self.cfg.kinematics, &self.command.q);
            if !self.cfg.workspace.contains(&p, WORKSPACE_MARGIN) {
                self.enter_fault(Fault::Workspace { position: p });
            }
        }
        self.registers(if self.fault.is_some() {
            MODE_STOP
        } else {
            MODE_SERVOJ
        })
    }

    fn registers(&self, mode: i32) -> Registers {
        Registers {
            seq: self.seq,
            mode,
            q: self.command.q,
            t: self.cfg.dt,
            lookahead: self.cfg.lookahead,
            gain: self.cfg.gain,
            deceleration: self.cfg.stop_deceleration,
        }
    }

    fn next_seq(&mut self, now: f64) -> i32 {
        self.seq = self.seq.wrapping_add(1);
        if let Some(entry) = self.sent.get_mut(slot(self.seq)) {
            *entry = (self.seq, now);
        }
        self.seq
    }
}

fn slot(seq: i32) -> usize {
    (seq as u32 as usize) % SENT_SLOTS
}

/// The first thing in `obs` that forbids motion: a safety stop, a program that is not
/// playing, or a servo program that reports an error or is not running.
#[must_use]
pub fn check(obs: &Observation) -> Option<Fault> {
    let bits = obs.safety_bits;
    if bits.trailing_zeros() >= 2 || bits & (1 << 10) != 0 {
        return Some(if bits & (1 << 2) != 0 {
            Fault::ProtectiveStop { bits }
        } else {
            Fault::SafetyStop { bits }
        });
    }
    if obs.runtime_state != 2 {
        return Some(Fault::ScriptStopped {
            runtime_state: obs.runtime_state,
        });
    }
    if obs.script_state <= 0 {
        return Some(Fault::ScriptError {
            code: obs.script_state,
        });
    }
    None
}
