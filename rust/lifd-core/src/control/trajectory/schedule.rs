//! [`Schedule`]: timed joint-space waypoints with Diffusion Policy's `servo` /
//! `schedule_waypoint` semantics, and the targets a [`Streamer`](super::Streamer) follows
//! through them.

#![allow(
    clippy::doc_markdown,
    reason = "names in prose (documents, Diffusion Policy's terms) are not code"
)]

use super::{check_finite, check_time, JointLimits, JointTarget, DOF, TIME_EPS};
use crate::control::kinematics::Joints;
use crate::{InputError, Result};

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

/// A plan of timed joint-space waypoints with Diffusion Policy's semantics (`docs/dp-baseline.md`
/// §1).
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
            return Err(InputError::InvalidArgument(format!(
                "a schedule needs room for at least 4 waypoints, got capacity {capacity}"
            ))
            .into());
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
    /// [`InputError::NonFinite`] or [`InputError::InvalidArgument`] for a speed that is not in
    /// `(0, velocity limit]`.
    pub fn set_max_speed(&mut self, speed: Joints) -> Result<()> {
        check_finite(&speed, "max speed")?;
        if let Some(i) = (0..DOF).find(|&i| speed[i] <= 0.0 || speed[i] > self.limits.velocity[i]) {
            return Err(InputError::InvalidArgument(format!(
                "max speed of joint {i} must be in (0, {}], got {}",
                self.limits.velocity[i], speed[i]
            ))
            .into());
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
    /// [`InputError::NonFinite`] / [`InputError::InvalidArgument`] for a non-finite or out-of-limit
    /// target, a non-finite `now` or a negative or non-finite duration. The plan is then unchanged.
    pub fn servo(&mut self, target: &Joints, duration: f64, now: f64) -> Result<f64> {
        self.limits.check_position(target, "servo target")?;
        check_time(now, "now")?;
        if !(duration.is_finite() && duration >= 0.0) {
            return Err(InputError::InvalidArgument(format!(
                "servo duration must be finite and >= 0, got {duration}"
            ))
            .into());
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
    /// [`InputError::NonFinite`] / [`InputError::InvalidArgument`] for a non-finite or out-of-limit
    /// target, non-finite times, or a plan that would exceed its capacity. The plan is then
    /// unchanged.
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

    /// The target a [`Streamer`](super::Streamer) at time `t` should follow: the first waypoint
    /// after `t`, its time, and the velocity and acceleration to pass it with (the slope and
    /// curvature of the parabola through it and its neighbours, velocity zero for a joint that
    /// turns around there, both zero at the last waypoint, clamped into the limits). After the
    /// last waypoint: hold it, no arrival time.
    #[must_use]
    pub fn target(&self, t: f64) -> JointTarget {
        self.target_after(t, f64::NEG_INFINITY)
    }

    /// As [`Schedule::target`], but skipping waypoints not after `behind_until` (except the
    /// last one): what [`Streamer::follow`](super::Streamer::follow) asks for once it has
    /// fallen behind the plan, so that it catches up on a later waypoint instead of chasing each
    /// one late.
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
            return Err(InputError::InvalidArgument(format!(
                "the schedule holds at most {} waypoints",
                self.capacity
            ))
            .into());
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

#[cfg(test)]
#[allow(
    clippy::float_cmp,
    reason = "exact equality is the point: the plan is unchanged"
)]
mod tests {
    use super::super::test_support::{moved, schedule, HOME};
    use super::*;
    use crate::Error;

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
            Err(Error::Input(InputError::NonFinite { .. }))
        ));
        assert!(matches!(
            plan.servo(&nan, 1.0, 0.1),
            Err(Error::Input(InputError::NonFinite { .. }))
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
        assert!(matches!(
            last,
            Err(Error::Input(InputError::InvalidArgument(_)))
        ));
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
}
