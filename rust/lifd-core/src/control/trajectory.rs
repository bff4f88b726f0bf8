//! Jerk-limited joint-space streaming ([`Streamer`], on Ruckig) and the waypoint plan it follows
//! ([`Schedule`], Diffusion Policy's `servo` / `schedule_waypoint` semantics).
//!
//! # How the two fit together
//!
//! Every control period the loop calls [`Streamer::follow`] with the [`Schedule`]; it takes the
//! schedule's target at the streamer's clock ([`Schedule::target_after`]) and returns the next
//! commanded `(q, qd, qdd)`. The schedule is Diffusion Policy's piecewise-linear plan of timed
//! waypoints (ANCHOR_DP §1). The streamer does not chase the moving point of that polyline (a
//! state-to-state planner aimed at a point that keeps moving lags it by tens of milliseconds, and a
//! target velocity the state cannot reach in one tick makes it back up first: the "rollback" of
//! ANCHOR_DP §3). Instead it aims at the *next waypoint*, to be reached *at its time*, passing
//! through it with the velocity and acceleration of a smooth interpolation of the neighbouring
//! waypoints (at rest where a joint turns around, and at the last one). Ruckig's `minimum_duration`
//! makes the arrival exactly on time whenever the limits allow it. When they do not, the following
//! ticks aim at the waypoint after the missed one, so a stream that fell behind catches up along
//! the plan instead of arriving late at every waypoint in turn (each late arrival would start the
//! next segment behind, and the lag would compound). All joints stay time-synchronised (Ruckig's
//! mixed per-joint synchronisation stretches the synchronised joints to the slowest one anyway, and
//! in `rsruckig` 3.0.1 it produced profiles that broke the jerk limit in our tests). Re-planning
//! starts from the streamer's own previous output, never from the measured state, so the command is
//! continuous in position, velocity and acceleration across every change of plan and never exceeds
//! the velocity, acceleration and jerk limits.
//!
//! # Real time
//!
//! After construction, [`Streamer::update`], [`Streamer::follow`], [`Streamer::set_target`],
//! [`Schedule::target`], [`Schedule::sample`], [`Schedule::servo`] and
//! [`Schedule::schedule_waypoint`] do not allocate: Ruckig runs with stack storage for six
//! joints (`rsruckig`'s const-generic `Ruckig<6, _>`), and the schedule's waypoints live in a
//! `Vec` reserved once at its capacity. Only error paths allocate (their messages). The integration test
//! `tests/trajectory_no_alloc.rs` checks this with a counting allocator.
//!
//! # Why `rsruckig`
//!
//! The `ruckig` crate (0.19) binds the C++ library through `cxx`: it needs a C++ toolchain at
//! build time and keeps its vectors on the C++ heap with a run-time number of joints.
//! `rsruckig` (3.x) is a maintained pure-Rust port with the same online `update` interface,
//! compile-time joint count, position limits and the same time-optimal profiles.

#![allow(
    clippy::doc_markdown,
    reason = "robot and document names (UR5e, ANCHOR_DP) are not code"
)]

use rsruckig::prelude::{
    ControlInterface, DataArrayOrVec, InputParameter, OutputParameter, Ruckig, RuckigError,
    RuckigResult, ThrowErrorHandler,
};

use crate::control::kinematics::Joints;
use crate::error::{Error, Result};

/// Number of joints the streamer plans for.
pub const DOF: usize = 6;

/// Two waypoint times closer than this (seconds) are the same instant.
const TIME_EPS: f64 = 1e-9;

/// Per-joint kinematic limits of the commanded stream (radians, seconds).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointLimits {
    /// Lowest allowed position per joint.
    pub position_min: Joints,
    /// Highest allowed position per joint.
    pub position_max: Joints,
    /// Largest speed per joint, rad/s (> 0).
    pub velocity: Joints,
    /// Largest acceleration magnitude per joint, rad/s² (> 0).
    pub acceleration: Joints,
    /// Largest jerk magnitude per joint, rad/s³ (> 0).
    pub jerk: Joints,
}

impl JointLimits {
    /// UR5e defaults: positions `+-2 pi` and velocity `pi` rad/s (UR's description), the
    /// customary `pi` rad/s² acceleration (UR publishes none) and a jerk of `10 pi` rad/s³ (our
    /// choice: full acceleration is reached in 0.1 s).
    #[must_use]
    pub fn ur5e() -> Self {
        use std::f64::consts::{PI, TAU};
        Self {
            position_min: [-TAU; 6],
            position_max: [TAU; 6],
            velocity: [PI; 6],
            acceleration: [PI; 6],
            jerk: [10.0 * PI; 6],
        }
    }

    /// Checks that every bound is finite, every rate limit positive and every position range
    /// non-empty.
    ///
    /// # Errors
    /// [`Error::NonFinite`] or [`Error::InvalidArgument`] naming the bound and joint.
    pub fn validate(&self) -> Result<()> {
        let rows: [(&str, &Joints); 5] = [
            ("position_min", &self.position_min),
            ("position_max", &self.position_max),
            ("velocity", &self.velocity),
            ("acceleration", &self.acceleration),
            ("jerk", &self.jerk),
        ];
        for (name, row) in rows {
            check_finite(row, name)?;
        }
        for (name, row) in &rows[2..] {
            if let Some(i) = row.iter().position(|&v| v <= 0.0) {
                return Err(Error::InvalidArgument(format!(
                    "{name} limit of joint {i} must be positive, got {}",
                    row[i]
                )));
            }
        }
        if let Some(i) = (0..DOF).find(|&i| self.position_min[i] >= self.position_max[i]) {
            return Err(Error::InvalidArgument(format!(
                "joint {i}: position_min {} is not below position_max {}",
                self.position_min[i], self.position_max[i]
            )));
        }
        Ok(())
    }

    fn check_position(&self, q: &Joints, name: &str) -> Result<()> {
        check_finite(q, name)?;
        match (0..DOF).find(|&i| q[i] < self.position_min[i] || q[i] > self.position_max[i]) {
            Some(i) => Err(Error::InvalidArgument(format!(
                "{name}: joint {i} at {} rad is outside its limits [{}, {}]",
                q[i], self.position_min[i], self.position_max[i]
            ))),
            None => Ok(()),
        }
    }

    /// Accelerations within the limits, and such that the velocity on the way into the target
    /// state (a jerk-limited ramp of the acceleration from zero) stays within the limits too.
    fn check_acceleration(&self, qd: &Joints, qdd: &Joints, name: &str) -> Result<()> {
        check_finite(qdd, name)?;
        for i in 0..DOF {
            let (v, a) = (qd[i], qdd[i]);
            let ramp = a * a / (2.0 * self.jerk[i]);
            if a.abs() > self.acceleration[i]
                || (a < 0.0 && v + ramp > self.velocity[i])
                || (a > 0.0 && v - ramp < -self.velocity[i])
            {
                return Err(Error::InvalidArgument(format!(
                    "{name}: joint {i} at {a} rad/s² with velocity {v} rad/s does not fit the \
                     acceleration limit {} and velocity limit {}",
                    self.acceleration[i], self.velocity[i]
                )));
            }
        }
        Ok(())
    }

    /// The nearest velocity and acceleration pair that passes [`Self::check_acceleration`].
    fn feasible_pass_through(&self, j: usize, v: f64, a: f64) -> (f64, f64) {
        let v = v.clamp(-self.velocity[j], self.velocity[j]);
        let mut a = a.clamp(-self.acceleration[j], self.acceleration[j]);
        // Shrink |a| until the velocity before the target (v + a^2 / 2J while the acceleration
        // ramps down to a) stays within the limits; 0.999 keeps rounding on the safe side.
        let room = if a < 0.0 {
            self.velocity[j] - v
        } else {
            self.velocity[j] + v
        };
        let a_cap = 0.999 * (2.0 * self.jerk[j] * room.max(0.0)).sqrt();
        a = a.clamp(-a_cap, a_cap);
        (v, a)
    }

    fn check_velocity(&self, qd: &Joints, name: &str) -> Result<()> {
        check_finite(qd, name)?;
        match (0..DOF).find(|&i| qd[i].abs() > self.velocity[i]) {
            Some(i) => Err(Error::InvalidArgument(format!(
                "{name}: joint {i} at {} rad/s exceeds its velocity limit {}",
                qd[i], self.velocity[i]
            ))),
            None => Ok(()),
        }
    }
}

/// A commanded kinematic state: position, velocity and acceleration per joint.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JointState {
    /// Positions, rad.
    pub q: Joints,
    /// Velocities, rad/s.
    pub qd: Joints,
    /// Accelerations, rad/s².
    pub qdd: Joints,
}

impl JointState {
    /// At rest at `q`.
    #[must_use]
    pub fn at_rest(q: Joints) -> Self {
        Self {
            q,
            qd: [0.0; 6],
            qdd: [0.0; 6],
        }
    }
}

/// What the streamer moves to: a position, the velocity and acceleration to have there (zero:
/// arrive at rest), and optionally the time to arrive (on the streamer's clock; `None` or a past
/// time: as soon as the limits allow).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointTarget {
    /// Target positions, rad.
    pub q: Joints,
    /// Velocities at the target, rad/s.
    pub qd: Joints,
    /// Accelerations at the target, rad/s².
    pub qdd: Joints,
    /// Arrival time on the streamer's clock, seconds.
    pub at: Option<f64>,
}

impl JointTarget {
    /// Arrive at `q` at rest, as fast as the limits allow.
    #[must_use]
    pub fn position(q: Joints) -> Self {
        Self {
            q,
            qd: [0.0; 6],
            qdd: [0.0; 6],
            at: None,
        }
    }

    /// The same target, passed through with velocity `qd`.
    #[must_use]
    pub fn with_velocity(mut self, qd: Joints) -> Self {
        self.qd = qd;
        self
    }

    /// The same target, passed through with acceleration `qdd`.
    #[must_use]
    pub fn with_acceleration(mut self, qdd: Joints) -> Self {
        self.qdd = qdd;
        self
    }

    /// Whether the target is a state of rest (zero velocity and acceleration).
    #[must_use]
    pub fn is_at_rest(&self) -> bool {
        self.qd.iter().chain(&self.qdd).all(|v| *v == 0.0)
    }

    /// The same target, to be reached at time `at` (streamer clock).
    #[must_use]
    pub fn arriving_at(mut self, at: f64) -> Self {
        self.at = Some(at);
        self
    }
}

/// What the streamer is asked to do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Goal {
    /// Move to a target (and stay there; a pass-through velocity is followed by a stop).
    Target(JointTarget),
    /// Decelerate to rest as fast as the limits allow, wherever that is.
    Stop,
}

/// Which trajectory Ruckig currently follows.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Plan {
    /// To the goal's target.
    Target,
    /// To the goal's position at rest (the requested target failed to plan).
    TargetAtRest,
    /// Braking (a `Stop` goal, the end of a pass-through, or the last fallback).
    Brake,
}

/// Jerk-limited online trajectory generation in joint space, one sample per control period.
///
/// Holds the limits, the current commanded state (its own previous output) and the goal. Each
/// [`Streamer::update`] advances by `dt` along a time-optimal (or, with an arrival time,
/// exactly timed) Ruckig trajectory to the goal; the trajectory is recomputed only when the
/// goal changes, so a steady goal costs one evaluation per tick. No allocation after
/// construction (see the module docs).
#[derive(Debug)]
pub struct Streamer {
    otg: Ruckig<DOF, ThrowErrorHandler>,
    input: InputParameter<DOF>,
    output: OutputParameter<DOF>,
    limits: JointLimits,
    dt: f64,
    t0: f64,
    ticks: u64,
    state: JointState,
    goal: Goal,
    plan: Option<(Goal, Plan)>,
    finished: bool,
    resting: bool,
    plans: u64,
    fallbacks: u64,
    lateness: f64,
    behind_until: f64,
}

impl Streamer {
    /// A streamer at rest at `q0`, clock at `t0`, control period `dt` seconds (0.008 at 125 Hz,
    /// 0.002 at 500 Hz), holding `q0`.
    ///
    /// # Errors
    /// Invalid limits, a non-positive or non-finite `dt` or `t0`, or `q0` outside the limits.
    pub fn new(limits: JointLimits, dt: f64, q0: Joints, t0: f64) -> Result<Self> {
        limits.validate()?;
        if !(dt.is_finite() && dt > 0.0) {
            return Err(Error::InvalidArgument(format!(
                "control period dt must be positive and finite, got {dt}"
            )));
        }
        check_time(t0, "t0")?;
        limits.check_position(&q0, "initial q")?;
        let mut input = InputParameter::<DOF>::new(None);
        input.max_velocity = DataArrayOrVec::Stack(limits.velocity);
        input.max_acceleration = DataArrayOrVec::Stack(limits.acceleration);
        input.max_jerk = DataArrayOrVec::Stack(limits.jerk);
        input.min_position = Some(DataArrayOrVec::Stack(limits.position_min));
        input.max_position = Some(DataArrayOrVec::Stack(limits.position_max));
        let mut streamer = Self {
            otg: Ruckig::new(None, dt),
            input,
            output: OutputParameter::new(None),
            limits,
            dt,
            t0,
            ticks: 0,
            state: JointState::at_rest(q0),
            goal: Goal::Target(JointTarget::position(q0)),
            plan: None,
            finished: true,
            resting: false,
            plans: 0,
            fallbacks: 0,
            lateness: 0.0,
            behind_until: f64::NEG_INFINITY,
        };
        streamer.load_state();
        Ok(streamer)
    }

    /// The limits the stream respects.
    #[must_use]
    pub fn limits(&self) -> &JointLimits {
        &self.limits
    }

    /// The control period, seconds.
    #[must_use]
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// The time of [`Streamer::state`] on the streamer's clock: `t0 + ticks * dt`.
    #[must_use]
    pub fn time(&self) -> f64 {
        self.t0 + self.ticks as f64 * self.dt
    }

    /// Re-synchronises the clock so that the current state is at time `t` (for example to the
    /// controller's timestamp). The current trajectory is kept; arrival times of later targets
    /// are read against the new clock.
    ///
    /// # Errors
    /// [`Error::NonFinite`] for a non-finite `t`.
    pub fn set_time(&mut self, t: f64) -> Result<()> {
        check_time(t, "t")?;
        self.t0 = t;
        self.ticks = 0;
        Ok(())
    }

    /// The last commanded state (the initial state before the first update).
    #[must_use]
    pub fn state(&self) -> &JointState {
        &self.state
    }

    /// The current goal.
    #[must_use]
    pub fn goal(&self) -> &Goal {
        &self.goal
    }

    /// Whether the stream has reached its goal and is at rest.
    #[must_use]
    pub fn is_settled(&self) -> bool {
        self.resting
    }

    /// How much later than asked the current trajectory reaches a timed target, seconds (0 when
    /// on time or untimed).
    #[must_use]
    pub fn lateness(&self) -> f64 {
        self.lateness
    }

    /// One control period following a [`Schedule`]: takes [`Schedule::target_after`] at the
    /// streamer's clock and advances. When the waypoint aimed at cannot be reached on time,
    /// the following ticks aim at the waypoints after it (until its time has passed), so the
    /// stream catches up along the plan rather than arriving late at every waypoint in turn.
    ///
    /// # Errors
    /// As [`Streamer::step`] (the schedule's targets are valid by construction).
    pub fn follow(&mut self, schedule: &Schedule) -> Result<JointState> {
        let target = schedule.target_after(self.time(), self.behind_until);
        self.set_target(&target)?;
        let plans = self.plans;
        let state = self.update()?;
        if self.plans != plans && self.lateness > 1e-6 {
            if let Some(at) = target.at {
                self.behind_until = self.behind_until.max(at);
            }
        }
        Ok(state)
    }

    /// How many trajectories were computed so far (each goal change costs one).
    #[must_use]
    pub fn plan_count(&self) -> u64 {
        self.plans
    }

    /// How many times a goal could not be planned as asked and a fallback was used (arrive at
    /// rest instead of passing through, or brake).
    #[must_use]
    pub fn fallback_count(&self) -> u64 {
        self.fallbacks
    }

    /// Sets the goal to `target`. The next [`Streamer::update`] re-plans from the current
    /// commanded state if the target differs from the current one.
    ///
    /// # Errors
    /// [`Error::NonFinite`] for NaN or infinite values, [`Error::InvalidArgument`] for a
    /// position outside the limits or a velocity above them. The goal is then unchanged.
    pub fn set_target(&mut self, target: &JointTarget) -> Result<()> {
        self.limits.check_position(&target.q, "target q")?;
        self.limits.check_velocity(&target.qd, "target qd")?;
        self.limits
            .check_acceleration(&target.qd, &target.qdd, "target qdd")?;
        if let Some(at) = target.at {
            check_time(at, "target time")?;
        }
        self.goal = Goal::Target(*target);
        Ok(())
    }

    /// Sets the goal to braking: decelerate to rest as fast as the limits allow and hold.
    pub fn stop(&mut self) {
        self.goal = Goal::Stop;
    }

    /// Puts the stream at rest at `q` (after a protective stop, from the measured joints),
    /// holding `q`. The clock is kept.
    ///
    /// # Errors
    /// As [`Streamer::new`] for `q`.
    pub fn reset(&mut self, q: Joints) -> Result<()> {
        self.limits.check_position(&q, "reset q")?;
        self.state = JointState::at_rest(q);
        self.goal = Goal::Target(JointTarget::position(q));
        self.plan = None;
        self.finished = true;
        self.resting = false;
        self.lateness = 0.0;
        self.behind_until = f64::NEG_INFINITY;
        self.otg.reset();
        self.load_state();
        Ok(())
    }

    /// [`Streamer::set_target`] then [`Streamer::update`].
    ///
    /// # Errors
    /// As those two.
    pub fn step(&mut self, target: &JointTarget) -> Result<JointState> {
        self.set_target(target)?;
        self.update()
    }

    /// Advances one control period and returns the new commanded state.
    ///
    /// # Errors
    /// [`Error::InvalidArgument`] only when Ruckig finds no trajectory even for braking (it
    /// does not happen with valid limits); the state then stays where it was.
    pub fn update(&mut self) -> Result<JointState> {
        let goal = self.goal;
        let plan = match self.plan {
            Some((g, p)) if g == goal => {
                // A pass-through target that has been passed: brake instead of coasting on.
                let passed = matches!(goal, Goal::Target(t) if !t.is_at_rest());
                if p == Plan::Target && passed && self.finished {
                    Plan::Brake
                } else {
                    p
                }
            }
            _ => match goal {
                Goal::Target(_) => Plan::Target,
                Goal::Stop => Plan::Brake,
            },
        };
        if self.plan == Some((goal, plan)) && self.resting {
            // Holding still at the goal: nothing to compute.
            self.ticks += 1;
            return Ok(self.state);
        }
        if self.plan != Some((goal, plan)) {
            self.configure(goal, plan, true);
        }
        let mut result = self.run_ruckig();
        if ok(&result) && self.output.new_calculation {
            self.lateness = self.input.minimum_duration.map_or(0.0, |wanted| {
                (self.output.trajectory.get_duration() - wanted).max(0.0)
            });
        }
        if !ok(&result) {
            // The plan as asked is infeasible (e.g. a pass-through velocity next to a position
            // limit): arrive at rest instead, or else brake, without position limits last.
            let fallbacks: &[(Plan, bool)] = match goal {
                Goal::Target(_) => &[
                    (Plan::TargetAtRest, true),
                    (Plan::Brake, true),
                    (Plan::Brake, false),
                ],
                Goal::Stop => &[(Plan::Brake, false)],
            };
            for &(fallback, position_limits) in fallbacks {
                self.fallbacks += 1;
                self.configure(goal, fallback, position_limits);
                result = self.run_ruckig();
                if ok(&result) {
                    break;
                }
            }
        }
        let finished = match result {
            Ok(RuckigResult::Working) => false,
            Ok(RuckigResult::Finished) => true,
            Ok(other) => {
                self.plan = None;
                return Err(Error::InvalidArgument(format!(
                    "trajectory generation failed even for braking: {other:?}"
                )));
            }
            Err(e) => {
                self.plan = None;
                return Err(Error::InvalidArgument(format!(
                    "trajectory generation failed even for braking: {e}"
                )));
            }
        };
        self.finished = finished;
        self.state = JointState {
            q: to_joints(&self.output.new_position),
            qd: to_joints(&self.output.new_velocity),
            qdd: to_joints(&self.output.new_acceleration),
        };
        let plan = self.plan.map_or(plan, |(_, p)| p);
        let at_rest_goal = match (goal, plan) {
            (Goal::Target(t), Plan::Target) => t.is_at_rest().then_some(Some(t.q)),
            (Goal::Target(t), Plan::TargetAtRest) => Some(Some(t.q)),
            (_, Plan::Brake) => Some(None),
            _ => None,
        };
        if let (true, Some(hold)) = (finished, at_rest_goal) {
            // The trajectory has ended at rest: remove the last rounding (q within 1e-15 of the
            // target, velocity ~1e-17) so that holding is exact.
            if let Some(q) = hold {
                self.state.q = q;
            }
            self.state.qd = [0.0; 6];
            self.state.qdd = [0.0; 6];
            self.resting = true;
        }
        // The next tick starts from this output, not from any measurement.
        self.output.pass_to_input(&mut self.input);
        self.ticks += 1;
        Ok(self.state)
    }

    fn run_ruckig(&mut self) -> std::result::Result<RuckigResult, RuckigError> {
        let result = self.otg.update(&self.input, &mut self.output);
        if self.output.new_calculation {
            self.plans += 1;
        }
        result
    }

    /// Writes the goal into Ruckig's input. Ruckig re-plans on the next update because the
    /// input differs from the one its trajectory was computed for.
    fn configure(&mut self, goal: Goal, plan: Plan, position_limits: bool) {
        let now = self.time();
        // Start from the commanded state (it may have been rounded onto the goal at rest).
        self.load_state();
        self.resting = false;
        let input = &mut self.input;
        input.target_acceleration = DataArrayOrVec::Stack([0.0; 6]);
        input.minimum_duration = None;
        input.control_interface = ControlInterface::Position;
        match (goal, plan) {
            (Goal::Target(t), Plan::Target) => {
                input.target_position = DataArrayOrVec::Stack(t.q);
                input.target_velocity = DataArrayOrVec::Stack(t.qd);
                input.target_acceleration = DataArrayOrVec::Stack(t.qdd);
                input.minimum_duration = t.at.map(|at| at - now).filter(|d| *d > 0.0);
            }
            (Goal::Target(t), Plan::TargetAtRest) => {
                input.target_position = DataArrayOrVec::Stack(t.q);
                input.target_velocity = DataArrayOrVec::Stack([0.0; 6]);
            }
            _ => {
                input.control_interface = ControlInterface::Velocity;
                input.target_velocity = DataArrayOrVec::Stack([0.0; 6]);
            }
        }
        if position_limits {
            input.min_position = Some(DataArrayOrVec::Stack(self.limits.position_min));
            input.max_position = Some(DataArrayOrVec::Stack(self.limits.position_max));
        } else {
            input.min_position = None;
            input.max_position = None;
        }
        self.plan = Some((goal, plan));
    }

    fn load_state(&mut self) {
        let s = self.state;
        self.input.current_position = DataArrayOrVec::Stack(s.q);
        self.input.current_velocity = DataArrayOrVec::Stack(s.qd);
        self.input.current_acceleration = DataArrayOrVec::Stack(s.qdd);
    }
}

/// One waypoint of a [`Schedule`]: joint positions to be at time `t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Knot {
    /// Time, seconds (the schedule's clock).
    pub t: f64,
    /// Joint positions, rad.
    pub q: Joints,
}

/// What [`Schedule::schedule_waypoint`] did with a waypoint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum WaypointOutcome {
    /// Its time was not after `now`: ignored, the plan is unchanged.
    Ignored,
    /// Appended; `at` is its time after stretching to respect the speed limits (equal to the
    /// requested time when that was slow enough).
    Scheduled {
        /// The waypoint's time in the plan, seconds.
        at: f64,
    },
}

/// A plan of timed joint-space waypoints with Diffusion Policy's semantics (ANCHOR_DP §1).
///
/// The plan is a polyline through [`Knot`]s, held at its ends (before the first and after the
/// last knot the position is constant).
///
/// * [`Schedule::servo`]`(q, duration, now)` (DP's `drive_to_waypoint`, the `SERVOL` command):
///   the plan is cut at `now` and replaced by one segment to `q`, lasting
///   `max(duration, distance / speed)`.
/// * [`Schedule::schedule_waypoint`]`(q, t, now)`: a waypoint not after `now` is ignored. If
///   `t` is later than the previous waypoint's requested time, the plan is kept up to that time
///   and the waypoint appended after it; otherwise the plan is kept only up to `now` (the new
///   waypoint replaces the future). The new segment lasts `max(t - end, distance / speed)`.
///
/// Speeds are checked per joint (`|dq_i| / speed_i`), with the velocity limits as default
/// speeds ([`Schedule::set_max_speed`] lowers them). Acceleration and jerk are the streamer's
/// business. Waypoints are stored inline in a `Vec` reserved at construction; the plan never
/// grows past its capacity (an error instead), so no call allocates.
#[derive(Debug, Clone)]
pub struct Schedule {
    knots: Vec<Knot>,
    capacity: usize,
    last_waypoint_time: Option<f64>,
    max_speed: Joints,
    limits: JointLimits,
}

impl Schedule {
    /// Waypoints a schedule holds unless told otherwise (DP's command queue has 256 slots).
    pub const DEFAULT_CAPACITY: usize = 256;

    /// A plan holding `q0` from time `t0`.
    ///
    /// # Errors
    /// Invalid limits, a non-finite `t0`, or `q0` outside the limits.
    pub fn new(q0: Joints, t0: f64, limits: &JointLimits) -> Result<Self> {
        Self::with_capacity(q0, t0, limits, Self::DEFAULT_CAPACITY)
    }

    /// As [`Schedule::new`], holding at most `capacity` waypoints (at least 4).
    ///
    /// # Errors
    /// As [`Schedule::new`], or a capacity below 4.
    pub fn with_capacity(
        q0: Joints,
        t0: f64,
        limits: &JointLimits,
        capacity: usize,
    ) -> Result<Self> {
        limits.validate()?;
        check_time(t0, "t0")?;
        limits.check_position(&q0, "initial q")?;
        if capacity < 4 {
            return Err(Error::InvalidArgument(format!(
                "a schedule needs room for at least 4 waypoints, got capacity {capacity}"
            )));
        }
        let mut knots = Vec::with_capacity(capacity);
        knots.push(Knot { t: t0, q: q0 });
        Ok(Self {
            knots,
            capacity,
            last_waypoint_time: None,
            max_speed: limits.velocity,
            limits: *limits,
        })
    }

    /// Sets the per-joint speeds used to stretch segments (rad/s, positive, at most the
    /// velocity limits).
    ///
    /// # Errors
    /// [`Error::NonFinite`] or [`Error::InvalidArgument`] for a speed that is not in
    /// `(0, velocity limit]`.
    pub fn set_max_speed(&mut self, speed: Joints) -> Result<()> {
        check_finite(&speed, "max speed")?;
        if let Some(i) = (0..DOF).find(|&i| speed[i] <= 0.0 || speed[i] > self.limits.velocity[i]) {
            return Err(Error::InvalidArgument(format!(
                "max speed of joint {i} must be in (0, {}], got {}",
                self.limits.velocity[i], speed[i]
            )));
        }
        self.max_speed = speed;
        Ok(())
    }

    /// The waypoints of the plan, in time order (the first one is where the plan starts).
    #[must_use]
    pub fn knots(&self) -> &[Knot] {
        &self.knots
    }

    /// The time of the last waypoint, after which the plan holds still.
    #[must_use]
    pub fn end_time(&self) -> f64 {
        self.knots.last().map_or(0.0, |k| k.t)
    }

    /// Forgets the plan and holds `q` from time `t` (after a stop, with the streamer's state).
    ///
    /// # Errors
    /// A non-finite `t` or `q` outside the limits.
    pub fn reset(&mut self, q: Joints, t: f64) -> Result<()> {
        check_time(t, "t")?;
        self.limits.check_position(&q, "reset q")?;
        self.knots.clear();
        self.knots.push(Knot { t, q });
        self.last_waypoint_time = None;
        Ok(())
    }

    /// Replaces the plan from `now` by one segment to `target`, lasting `duration` seconds or
    /// longer if the speed limits need it. Returns the arrival time.
    ///
    /// # Errors
    /// [`Error::NonFinite`] / [`Error::InvalidArgument`] for a non-finite or out-of-limit target,
    /// a non-finite `now` or a negative or non-finite duration. The plan is then unchanged.
    pub fn servo(&mut self, target: &Joints, duration: f64, now: f64) -> Result<f64> {
        self.limits.check_position(target, "servo target")?;
        check_time(now, "now")?;
        if !(duration.is_finite() && duration >= 0.0) {
            return Err(Error::InvalidArgument(format!(
                "servo duration must be finite and >= 0, got {duration}"
            )));
        }
        self.trim(now, now)?;
        let from = self.knots[self.knots.len() - 1].q;
        let at = now + duration.max(self.min_duration(&from, target));
        self.push_knot(at, target);
        self.last_waypoint_time = Some(now + duration);
        Ok(at)
    }

    /// Adds a waypoint to be reached at time `t` (see the type's docs for what is kept).
    ///
    /// # Errors
    /// [`Error::NonFinite`] / [`Error::InvalidArgument`] for a non-finite or out-of-limit target,
    /// non-finite times, or a plan that would exceed its capacity. The plan is then unchanged.
    pub fn schedule_waypoint(
        &mut self,
        target: &Joints,
        t: f64,
        now: f64,
    ) -> Result<WaypointOutcome> {
        self.limits.check_position(target, "waypoint")?;
        check_time(t, "waypoint time")?;
        check_time(now, "now")?;
        if t <= now {
            return Ok(WaypointOutcome::Ignored);
        }
        let first = self.knots[0].t;
        let mut end = match self.last_waypoint_time {
            Some(last) if t > last => last.max(now),
            _ => now,
        };
        end = end.min(t);
        let start = now.max(first).min(end);
        self.trim(start, end)?;
        let from = self.knots[self.knots.len() - 1].q;
        let at = end + (t - end).max(self.min_duration(&from, target));
        self.push_knot(at, target);
        self.last_waypoint_time = Some(t);
        Ok(WaypointOutcome::Scheduled { at })
    }

    /// The plan's position and velocity at time `t` (the polyline itself: what Diffusion
    /// Policy would send; the streamer follows [`Schedule::target`] instead).
    #[must_use]
    pub fn sample(&self, t: f64) -> (Joints, Joints) {
        let k = &self.knots;
        let last = k.len() - 1;
        if t <= k[0].t || last == 0 {
            return (k[0].q, [0.0; 6]);
        }
        if t >= k[last].t {
            return (k[last].q, [0.0; 6]);
        }
        // The segment [i, i + 1] with k[i].t <= t < k[i + 1].t.
        let i = k.partition_point(|knot| knot.t <= t) - 1;
        let (a, b) = (&k[i], &k[i + 1]);
        let h = b.t - a.t;
        let s = (t - a.t) / h;
        let q = std::array::from_fn(|j| a.q[j] + s * (b.q[j] - a.q[j]));
        let qd = std::array::from_fn(|j| (b.q[j] - a.q[j]) / h);
        (q, qd)
    }

    /// The target a [`Streamer`] at time `t` should follow: the first waypoint after `t`, its
    /// time, and the velocity and acceleration to pass it with (the slope and curvature of the
    /// parabola through it and its neighbours, velocity zero for a joint that turns around
    /// there, both zero at the last waypoint, clamped into the limits). After the last
    /// waypoint: hold it, no arrival time.
    #[must_use]
    pub fn target(&self, t: f64) -> JointTarget {
        self.target_after(t, f64::NEG_INFINITY)
    }

    /// As [`Schedule::target`], but skipping waypoints not after `behind_until` (except the
    /// last one): what [`Streamer::follow`] asks for once it has fallen behind the plan, so
    /// that it catches up on a later waypoint instead of chasing each one late.
    #[must_use]
    pub fn target_after(&self, t: f64, behind_until: f64) -> JointTarget {
        let k = &self.knots;
        // Knot 0 is where the plan was last cut (the present of that edit), never a target.
        let mut next = k.partition_point(|knot| knot.t <= t + TIME_EPS).max(1);
        if next >= k.len() {
            return JointTarget::position(k[k.len() - 1].q);
        }
        while next + 1 < k.len() && k[next].t <= behind_until + TIME_EPS {
            next += 1;
        }
        let knot = &k[next];
        let mut target = JointTarget::position(knot.q).arriving_at(knot.t);
        if next + 1 < k.len() {
            let (prev, after) = (&k[next - 1], &k[next + 1]);
            let (h_in, h_out) = (knot.t - prev.t, after.t - knot.t);
            for j in 0..DOF {
                let s_in = (knot.q[j] - prev.q[j]) / h_in;
                let s_out = (after.q[j] - knot.q[j]) / h_out;
                // The parabola through the three points: its slope there is a convex
                // combination of the two segment slopes (never faster than the faster one), and
                // its curvature the acceleration. Where the joint turns around, pass at rest
                // (no overshoot), still with the curvature, so it turns smoothly.
                let v = if s_in * s_out > 0.0 {
                    (s_in * h_out + s_out * h_in) / (h_in + h_out)
                } else {
                    0.0
                };
                let a = 2.0 * (s_out - s_in) / (h_in + h_out);
                (target.qd[j], target.qdd[j]) = self.limits.feasible_pass_through(j, v, a);
            }
        }
        target
    }

    /// Shortest duration of a segment from `a` to `b` at the schedule's speeds.
    fn min_duration(&self, a: &Joints, b: &Joints) -> f64 {
        (0..DOF)
            .map(|j| (b[j] - a[j]).abs() / self.max_speed[j])
            .fold(0.0, f64::max)
    }

    /// Keeps the plan between `start` and `end` only, with waypoints at both cut points, and
    /// leaves room for one more waypoint.
    fn trim(&mut self, start: f64, end: f64) -> Result<()> {
        let inside = self
            .knots
            .iter()
            .filter(|k| k.t > start + TIME_EPS && k.t < end - TIME_EPS)
            .count();
        if inside + 3 > self.capacity {
            return Err(Error::InvalidArgument(format!(
                "the schedule holds at most {} waypoints",
                self.capacity
            )));
        }
        let (q_start, _) = self.sample(start);
        let (q_end, _) = self.sample(end);
        self.knots
            .retain(|k| k.t > start + TIME_EPS && k.t < end - TIME_EPS);
        self.knots.insert(
            0,
            Knot {
                t: start,
                q: q_start,
            },
        );
        if end > start + TIME_EPS {
            self.knots.push(Knot { t: end, q: q_end });
        }
        Ok(())
    }

    fn push_knot(&mut self, t: f64, q: &Joints) {
        let last = self.knots.len() - 1;
        if t <= self.knots[last].t + TIME_EPS {
            // Same instant as the cut point (a zero-length move): the new position wins.
            self.knots[last].q = *q;
        } else {
            self.knots.push(Knot { t, q: *q });
        }
    }
}

fn ok(result: &std::result::Result<RuckigResult, RuckigError>) -> bool {
    matches!(result, Ok(RuckigResult::Working | RuckigResult::Finished))
}

fn to_joints(v: &DataArrayOrVec<f64, DOF>) -> Joints {
    std::array::from_fn(|i| v[i])
}

fn check_finite(v: &Joints, name: &str) -> Result<()> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(Error::NonFinite {
            name: name.into(),
            location: format!("joint {i}"),
        }),
        None => Ok(()),
    }
}

fn check_time(t: f64, name: &str) -> Result<()> {
    if t.is_finite() {
        Ok(())
    } else {
        Err(Error::NonFinite {
            name: name.into(),
            location: format!("value {t}"),
        })
    }
}

#[cfg(test)]
#[allow(
    clippy::float_cmp,
    reason = "exact equality is the point: holding still, no change"
)]
mod tests {
    use super::*;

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
    }

    const HOME: Joints = [0.0, -1.57, 1.57, -1.57, -1.57, 0.0];

    /// Checks a sampled stream against the limits, from the reported states and from finite
    /// differences of the positions alone.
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

    fn random_joints(rng: &mut Rng, around: &Joints, spread: f64) -> Joints {
        std::array::from_fn(|j| around[j] + rng.uniform(-spread, spread))
    }

    #[test]
    fn random_retargeting_respects_all_limits() {
        let limits = JointLimits::ur5e();
        for (dt, seed) in [(0.008, 1_u64), (0.002, 2)] {
            let mut rng = Rng(seed);
            let mut s = Streamer::new(limits, dt, HOME, 0.0).unwrap();
            let mut samples = vec![*s.state()];
            let mut hold = 0;
            for _ in 0..6000 {
                if hold == 0 {
                    hold = (rng.next_u64() % 60) as usize + 1;
                    let mut target = JointTarget::position(random_joints(&mut rng, &HOME, 1.5));
                    if rng.uniform(0.0, 1.0) < 0.5 {
                        target =
                            target.with_velocity(std::array::from_fn(|_| rng.uniform(-1.0, 1.0)));
                    }
                    if rng.uniform(0.0, 1.0) < 0.5 {
                        target = target.arriving_at(s.time() + rng.uniform(0.0, 2.0));
                    }
                    s.set_target(&target).unwrap();
                }
                hold -= 1;
                samples.push(s.update().unwrap());
            }
            assert_within_limits(&samples, dt, &limits);
            assert!(s.plan_count() > 100);
        }
    }

    #[test]
    fn reaches_a_target_and_comes_to_rest() {
        let limits = JointLimits::ur5e();
        for dt in [0.008, 0.002] {
            let mut s = Streamer::new(limits, dt, HOME, 0.0).unwrap();
            let goal = [0.5, -1.0, 1.0, -2.0, -1.0, 1.0];
            let mut samples = vec![*s.state()];
            let mut ticks = 0;
            while !s.is_settled() || ticks == 0 {
                samples.push(s.step(&JointTarget::position(goal)).unwrap());
                ticks += 1;
                assert!(ticks < 5000, "never settled");
            }
            let last = *s.state();
            for (got, want) in last.q.iter().zip(&goal) {
                assert!((got - want).abs() < 1e-9);
            }
            assert_within_limits(&samples, dt, &limits);
            // One plan for the whole move: a steady target is not re-planned.
            assert_eq!(s.plan_count(), 1);
            // And it stays put.
            for _ in 0..100 {
                let held = s.update().unwrap();
                assert_eq!(held.q, last.q);
            }
        }
    }

    #[test]
    fn timed_target_arrives_on_time() {
        let limits = JointLimits::ur5e();
        for dt in [0.008, 0.002] {
            let mut s = Streamer::new(limits, dt, HOME, 10.0).unwrap();
            let goal = [0.2, -1.4, 1.3, -1.5, -1.6, 0.3];
            let arrival = 10.0 + 250.0 * dt * 4.0;
            s.set_target(&JointTarget::position(goal).arriving_at(arrival))
                .unwrap();
            while s.time() < arrival - dt / 2.0 {
                s.update().unwrap();
                if s.time() < arrival - 2.0 * dt {
                    assert!(!s.is_settled());
                }
            }
            assert!((s.time() - arrival).abs() < 1e-9);
            for (got, want) in s.state().q.iter().zip(&goal) {
                assert!((got - want).abs() < 1e-9, "{:?}", s.state());
            }
        }
    }

    #[test]
    fn passing_through_then_silence_brakes_to_rest() {
        let limits = JointLimits::ur5e();
        let mut s = Streamer::new(limits, 0.008, HOME, 0.0).unwrap();
        let mut target = JointTarget::position([0.5, -1.57, 1.57, -1.57, -1.57, 0.0]);
        target = target.with_velocity([0.8, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let mut samples = vec![*s.state()];
        for _ in 0..1000 {
            samples.push(s.step(&target).unwrap());
        }
        assert!(s.is_settled());
        let q0 = s.state().q[0];
        // It passed 0.5 at 0.8 rad/s, then stopped within the braking distance.
        assert!(
            q0 > 0.5 && q0 < 0.5 + 0.8 * 0.8 / limits.acceleration[0] + 0.1,
            "{q0}"
        );
        assert_within_limits(&samples, 0.008, &limits);
    }

    #[test]
    fn stop_decelerates_within_limits() {
        let limits = JointLimits::ur5e();
        let mut s = Streamer::new(limits, 0.002, HOME, 0.0).unwrap();
        let mut samples = vec![*s.state()];
        let far = [3.0, 1.0, -2.0, 2.0, 2.0, 3.0];
        for _ in 0..400 {
            samples.push(s.step(&JointTarget::position(far)).unwrap());
        }
        assert!(s.state().qd.iter().any(|v| v.abs() > 0.5));
        s.stop();
        let mut ticks = 0;
        while !s.is_settled() {
            samples.push(s.update().unwrap());
            ticks += 1;
            assert!(ticks < 2000);
        }
        assert_within_limits(&samples, 0.002, &limits);
        assert!(matches!(s.goal(), Goal::Stop));
    }

    #[test]
    fn invalid_targets_are_rejected_without_motion() {
        let limits = JointLimits::ur5e();
        let mut s = Streamer::new(limits, 0.008, HOME, 0.0).unwrap();
        let mut nan = HOME;
        nan[2] = f64::NAN;
        assert!(matches!(
            s.set_target(&JointTarget::position(nan)),
            Err(Error::NonFinite { .. })
        ));
        let mut out = HOME;
        out[0] = 7.0;
        assert!(matches!(
            s.set_target(&JointTarget::position(out)),
            Err(Error::InvalidArgument(_))
        ));
        let fast = JointTarget::position(HOME).with_velocity([4.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        assert!(matches!(
            s.set_target(&fast),
            Err(Error::InvalidArgument(_))
        ));
        let late = JointTarget::position(HOME).arriving_at(f64::INFINITY);
        assert!(matches!(s.set_target(&late), Err(Error::NonFinite { .. })));
        assert!(s.step(&JointTarget::position(out)).is_err());
        for _ in 0..10 {
            assert_eq!(s.update().unwrap().q, HOME);
        }
        assert!(Streamer::new(limits, 0.0, HOME, 0.0).is_err());
        assert!(Streamer::new(limits, 0.008, out, 0.0).is_err());
        let mut bad = limits;
        bad.jerk[3] = 0.0;
        assert!(Streamer::new(bad, 0.008, HOME, 0.0).is_err());
        bad = limits;
        bad.position_min[1] = bad.position_max[1];
        assert!(bad.validate().is_err());
    }

    #[test]
    fn ten_thousand_updates_stay_finite_and_bounded() {
        let limits = JointLimits::ur5e();
        let mut s = Streamer::new(limits, 0.002, HOME, 0.0).unwrap();
        let mut samples = Vec::with_capacity(10_001);
        samples.push(*s.state());
        for n in 0..10_000 {
            // A slowly moving target re-planned every tick: the worst case of the loop.
            let t = f64::from(n) * 0.002;
            let mut q = HOME;
            q[0] += 0.4 * (t * 1.3).sin();
            q[4] += 0.3 * (t * 0.7).cos();
            samples.push(s.step(&JointTarget::position(q)).unwrap());
        }
        assert_within_limits(&samples, 0.002, &limits);
        assert_eq!(s.plan_count(), 10_000);
    }

    fn schedule() -> Schedule {
        Schedule::new(HOME, 0.0, &JointLimits::ur5e()).unwrap()
    }

    fn moved(j: usize, by: f64) -> Joints {
        let mut q = HOME;
        q[j] += by;
        q
    }

    #[test]
    fn past_waypoints_are_ignored() {
        let mut plan = schedule();
        let before = plan.knots().to_vec();
        assert_eq!(
            plan.schedule_waypoint(&moved(0, 0.1), 1.0, 1.0).unwrap(),
            WaypointOutcome::Ignored
        );
        assert_eq!(
            plan.schedule_waypoint(&moved(0, 0.1), 0.5, 1.0).unwrap(),
            WaypointOutcome::Ignored
        );
        assert_eq!(plan.knots(), &before[..]);
    }

    #[test]
    fn later_waypoints_append_and_earlier_ones_replace_the_future() {
        let mut plan = schedule();
        let w = |t| WaypointOutcome::Scheduled { at: t };
        assert_eq!(
            plan.schedule_waypoint(&moved(0, 0.1), 1.0, 0.0).unwrap(),
            w(1.0)
        );
        assert_eq!(
            plan.schedule_waypoint(&moved(0, 0.2), 2.0, 0.1).unwrap(),
            w(2.0)
        );
        assert_eq!(
            plan.schedule_waypoint(&moved(0, 0.3), 3.0, 0.2).unwrap(),
            w(3.0)
        );
        let times: Vec<f64> = plan.knots().iter().map(|k| k.t).collect();
        assert_eq!(times, vec![0.2, 1.0, 2.0, 3.0]);
        // At 0.2 s the plan is 0.2 of the way from HOME to +0.1.
        assert!((plan.knots()[0].q[0] - 0.02).abs() < 1e-12);
        // A waypoint earlier than the last one replaces everything after now.
        assert_eq!(
            plan.schedule_waypoint(&moved(0, -0.1), 1.5, 0.5).unwrap(),
            w(1.5)
        );
        let times: Vec<f64> = plan.knots().iter().map(|k| k.t).collect();
        assert_eq!(times, vec![0.5, 1.5]);
        assert!((plan.knots()[0].q[0] - 0.05).abs() < 1e-12);
        assert_eq!(plan.knots()[1].q, moved(0, -0.1));
    }

    #[test]
    fn segments_are_stretched_to_the_speed_limit() {
        let mut plan = schedule();
        let limits = JointLimits::ur5e();
        // 1 rad in 0.1 s would need 10 rad/s: stretched to 1 / pi s.
        let out = plan.schedule_waypoint(&moved(1, 1.0), 0.1, 0.0).unwrap();
        let WaypointOutcome::Scheduled { at } = out else {
            panic!("ignored")
        };
        assert!((at - 1.0 / limits.velocity[1]).abs() < 1e-12);
        // The next waypoint goes after the stretched end of the requested time (DP keeps the
        // plan up to the requested time of the previous waypoint, cutting the stretched one).
        // Here the rest of the move is still too fast, so the arrival stays at 1 / pi.
        let out = plan.schedule_waypoint(&moved(1, 1.0), 0.2, 0.05).unwrap();
        let WaypointOutcome::Scheduled { at } = out else {
            panic!("ignored")
        };
        assert!((at - 1.0 / limits.velocity[1]).abs() < 1e-12, "{at}");
        assert_eq!(plan.knots().len(), 3);
        assert!((plan.knots()[1].t - 0.1).abs() < 1e-12);
        for k in plan.knots().windows(2) {
            let h = k[1].t - k[0].t;
            for j in 0..DOF {
                assert!((k[1].q[j] - k[0].q[j]).abs() / h <= limits.velocity[j] * (1.0 + 1e-12));
            }
        }
        plan.set_max_speed([0.5; 6]).unwrap();
        let at = plan.servo(&moved(2, 1.0), 0.1, 1.0).unwrap();
        assert!((at - (1.0 + 2.0)).abs() < 1e-12, "{at}");
        assert!(plan.set_max_speed([10.0; 6]).is_err());
    }

    #[test]
    fn servo_replaces_the_plan() {
        let mut plan = schedule();
        plan.schedule_waypoint(&moved(0, 0.3), 1.0, 0.0).unwrap();
        plan.schedule_waypoint(&moved(0, 0.6), 2.0, 0.0).unwrap();
        let at = plan.servo(&moved(3, 0.1), 0.5, 0.5).unwrap();
        assert!((at - 1.0).abs() < 1e-12);
        let k = plan.knots();
        assert_eq!(k.len(), 2);
        assert!((k[0].t - 0.5).abs() < 1e-12 && (k[0].q[0] - 0.15).abs() < 1e-12);
        assert_eq!(k[1].q, moved(3, 0.1));
        // A waypoint after the servo's time appends to it.
        plan.schedule_waypoint(&moved(3, 0.2), 1.5, 0.6).unwrap();
        assert_eq!(plan.knots().len(), 3);
    }

    #[test]
    fn schedule_rejects_bad_input_and_keeps_the_plan() {
        let mut plan = schedule();
        plan.schedule_waypoint(&moved(0, 0.3), 1.0, 0.0).unwrap();
        let before = plan.knots().to_vec();
        let mut nan = HOME;
        nan[5] = f64::NAN;
        assert!(matches!(
            plan.schedule_waypoint(&nan, 2.0, 0.1),
            Err(Error::NonFinite { .. })
        ));
        assert!(matches!(
            plan.servo(&nan, 1.0, 0.1),
            Err(Error::NonFinite { .. })
        ));
        assert!(plan.schedule_waypoint(&moved(0, 7.0), 2.0, 0.1).is_err());
        assert!(plan.schedule_waypoint(&HOME, f64::NAN, 0.1).is_err());
        assert!(plan.schedule_waypoint(&HOME, 2.0, f64::INFINITY).is_err());
        assert!(plan.servo(&HOME, -1.0, 0.1).is_err());
        assert_eq!(plan.knots(), &before[..]);
    }

    #[test]
    fn schedule_capacity_is_an_error_not_an_allocation() {
        let mut plan = Schedule::with_capacity(HOME, 0.0, &JointLimits::ur5e(), 8).unwrap();
        let mut last = Ok(WaypointOutcome::Ignored);
        for i in 1..20 {
            last = plan.schedule_waypoint(&moved(0, 0.01 * f64::from(i)), f64::from(i), 0.0);
            if last.is_err() {
                break;
            }
        }
        assert!(matches!(last, Err(Error::InvalidArgument(_))));
        assert!(plan.knots().len() <= 8);
        assert!(Schedule::with_capacity(HOME, 0.0, &JointLimits::ur5e(), 2).is_err());
    }

    #[test]
    fn sample_interpolates_and_holds_the_ends() {
        let mut plan = schedule();
        plan.schedule_waypoint(&moved(0, 1.0), 1.0, 0.0).unwrap();
        let (q, qd) = plan.sample(0.25);
        assert!((q[0] - 0.25).abs() < 1e-12 && (qd[0] - 1.0).abs() < 1e-12);
        assert_eq!(plan.sample(-1.0), (HOME, [0.0; 6]));
        assert_eq!(plan.sample(5.0), (moved(0, 1.0), [0.0; 6]));
    }

    #[test]
    fn targets_pass_waypoints_with_smooth_velocities() {
        let mut plan = schedule();
        plan.schedule_waypoint(&moved(0, 0.1), 1.0, 0.0).unwrap();
        plan.schedule_waypoint(&moved(0, 0.3), 2.0, 0.0).unwrap();
        // After the first request the second one replaced the future (2.0 > 1.0 appends).
        let t = plan.target(0.5);
        assert_eq!(t.at, Some(1.0));
        assert!((t.qd[0] - 0.15).abs() < 1e-12, "{:?}", t.qd);
        // Turning around: zero velocity there.
        plan.schedule_waypoint(&moved(0, 0.0), 3.0, 0.5).unwrap();
        let t = plan.target(1.5);
        assert_eq!(t.at, Some(2.0));
        assert_eq!(t.qd[0], 0.0);
        // The last waypoint is reached at rest; after it, hold.
        assert_eq!(plan.target(2.5).qd, [0.0; 6]);
        assert_eq!(plan.target(3.5), JointTarget::position(HOME));
    }

    #[test]
    fn streamed_waypoints_arrive_on_time() {
        let limits = JointLimits::ur5e();
        for dt in [0.008, 0.002] {
            let mut rng = Rng(7);
            let mut s = Streamer::new(limits, dt, HOME, 0.0).unwrap();
            let mut plan = schedule();
            let mut expected = Vec::new();
            for i in 1..=12 {
                // Feasible: 1 s apart, at most 0.15 rad per joint.
                let at = (f64::from(i) / dt).round() * dt;
                let q = random_joints(&mut rng, &HOME, 0.15);
                assert_eq!(
                    plan.schedule_waypoint(&q, at, 0.0).unwrap(),
                    WaypointOutcome::Scheduled { at }
                );
                expected.push((at, q));
            }
            let mut samples = vec![*s.state()];
            let (mut worst, mut late) = (0.0_f64, 0.0_f64);
            for _ in 0..(14.0 / dt) as usize {
                samples.push(s.follow(&plan).unwrap());
                late = late.max(s.lateness());
                for (at, q) in &expected {
                    if (s.time() - at).abs() < dt / 2.0 {
                        let err = (0..DOF)
                            .map(|j| (s.state().q[j] - q[j]).abs())
                            .fold(0.0, f64::max);
                        worst = worst.max(err);
                    }
                }
            }
            assert!(worst < 1e-6, "worst waypoint error {worst} rad at dt {dt}");
            assert!(
                late < 1e-9,
                "a feasible waypoint was planned late by {late} s"
            );
            assert!(s.is_settled());
            assert_within_limits(&samples, dt, &limits);
        }
    }

    #[test]
    fn chunked_policy_stream_is_smooth_and_close() {
        // A 10 Hz policy: every 0.1 s a chunk of 8 waypoints 0.1 s apart starting 0.1 s ahead,
        // each chunk a slightly different guess of a circle in two joints (DP's pattern).
        let limits = JointLimits::ur5e();
        let dt = 0.008;
        let mut rng = Rng(11);
        let mut s = Streamer::new(limits, dt, HOME, 0.0).unwrap();
        let mut plan = schedule();
        let reference = |t: f64| -> Joints {
            let mut q = HOME;
            q[0] += 0.2 * (std::f64::consts::TAU * 0.25 * t).sin();
            q[1] += 0.2 * (1.0 - (std::f64::consts::TAU * 0.25 * t).cos());
            q
        };
        let mut samples = vec![*s.state()];
        let (mut deviation, mut polyline_deviation, mut counted) = (0.0, 0.0, 0);
        let mut next_chunk = 0.0;
        let ticks = (8.0 / dt) as usize;
        for _ in 0..ticks {
            let now = s.time();
            if now >= next_chunk - 1e-12 {
                let noise: Joints = std::array::from_fn(|_| rng.uniform(-0.003, 0.003));
                for k in 1..=8 {
                    let t = now + 0.1 * f64::from(k);
                    let q: Joints = std::array::from_fn(|j| reference(t)[j] + noise[j]);
                    plan.schedule_waypoint(&q, t, now + dt).unwrap();
                }
                next_chunk += 0.1;
            }
            samples.push(s.follow(&plan).unwrap());
            // After the start-up (the reference starts at 0.31 rad/s, the stream at rest).
            if s.time() > 3.0 {
                let r = reference(s.time());
                let (p, _) = plan.sample(s.time());
                let max_abs =
                    |q: &Joints| (0..DOF).map(|j| (q[j] - r[j]).abs()).fold(0.0, f64::max);
                deviation += max_abs(&s.state().q);
                polyline_deviation += max_abs(&p);
                counted += 1;
            }
        }
        assert_within_limits(&samples, dt, &limits);
        let mean = deviation / f64::from(counted);
        let polyline = polyline_deviation / f64::from(counted);
        // The stream stays as close to the reference as Diffusion Policy's polyline does.
        assert!(
            mean < 2.0 * polyline && mean < 0.005,
            "mean deviation {mean} vs {polyline}"
        );
    }
}
