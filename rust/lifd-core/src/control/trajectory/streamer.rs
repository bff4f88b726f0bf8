//! [`Streamer`]: jerk-limited online trajectory generation on Ruckig, one sample per control
//! period, fed with its own previous output (see the parent module's docs).

use rsruckig::prelude::{
    ControlInterface, DataArrayOrVec, InputParameter, OutputParameter, Ruckig, RuckigError,
    RuckigResult, ThrowErrorHandler,
};

use super::{check_time, JointLimits, JointState, JointTarget, Schedule, DOF};
use crate::control::kinematics::Joints;
use crate::{InputError, Result};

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
            return Err(InputError::InvalidArgument(format!(
                "control period dt must be positive and finite, got {dt}"
            ))
            .into());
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
    /// [`InputError::NonFinite`] for a non-finite `t`.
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
    /// [`InputError::NonFinite`] for NaN or infinite values, [`InputError::InvalidArgument`] for a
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
    /// [`InputError::InvalidArgument`] only when Ruckig finds no trajectory even for braking (it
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
                return Err(InputError::InvalidArgument(format!(
                    "trajectory generation failed even for braking: {other:?}"
                ))
                .into());
            }
            Err(e) => {
                self.plan = None;
                return Err(InputError::InvalidArgument(format!(
                    "trajectory generation failed even for braking: {e}"
                ))
                .into());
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

fn ok(result: &std::result::Result<RuckigResult, RuckigError>) -> bool {
    matches!(result, Ok(RuckigResult::Working | RuckigResult::Finished))
}

fn to_joints(v: &DataArrayOrVec<f64, DOF>) -> Joints {
    std::array::from_fn(|i| v[i])
}

#[cfg(test)]
#[allow(
    clippy::float_cmp,
    reason = "exact equality is the point: holding still, no change"
)]
mod tests {
    use super::super::test_support::{assert_within_limits, random_joints, Rng, HOME};
    use super::*;
    use crate::Error;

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
            Err(Error::Input(InputError::NonFinite { .. }))
        ));
        let mut out = HOME;
        out[0] = 7.0;
        assert!(matches!(
            s.set_target(&JointTarget::position(out)),
            Err(Error::Input(InputError::InvalidArgument(_)))
        ));
        let fast = JointTarget::position(HOME).with_velocity([4.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        assert!(matches!(
            s.set_target(&fast),
            Err(Error::Input(InputError::InvalidArgument(_)))
        ));
        let late = JointTarget::position(HOME).arriving_at(f64::INFINITY);
        assert!(matches!(
            s.set_target(&late),
            Err(Error::Input(InputError::NonFinite { .. }))
        ));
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
}
