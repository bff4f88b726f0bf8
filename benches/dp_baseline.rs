//! The baseline of the motion-quality benchmark: Diffusion Policy's Cartesian pose-trajectory
//! interpolator ([`PoseInterpolator`], `docs/dp-baseline.md` §1), the synthetic 10 Hz chunked
//! policy stream it is fed with ([`ChunkedStream`], `docs/dp-baseline.md` §2.3) and the comparison
//! of both 125 Hz consumers, DP's interpolator and our
//! [`Streamer`](lifd_core::control::trajectory::Streamer) ([`compare`], [`MotionComparison`]).
//!
//! Written here from the description in `docs/dp-baseline.md`, not from Diffusion Policy's code.
//! The interpolator is the piecewise-linear position / spherical-linear orientation plan through
//! timed Cartesian waypoints that DP's controller samples once per cycle and sends with
//! `servoL`; its two edits are [`PoseInterpolator::drive_to_waypoint`] (DP's `SERVOL` command)
//! and [`PoseInterpolator::schedule_waypoint`] (DP's `SCHEDULE_WAYPOINT`). Segment speed is
//! capped (translation and rotation separately); acceleration and jerk are not.
//!
//! Nothing here runs in the real-time loop, and nothing in `lifd-core` uses it: it lives in the
//! benches crate so the benchmark (`benches/motion.rs`) and the tests measure the same thing.

#![allow(
    clippy::doc_markdown,
    reason = "document and project names in prose (the docs, Diffusion Policy) are not code"
)]

mod compare;
mod stream;
#[cfg(test)]
mod tests;

pub use compare::{
    compare, run_dp, run_streamer, CommandTrace, MotionBench, MotionComparison, MotionMetrics,
};
pub use stream::{Chunk, ChunkedStream, StreamConfig};

use nalgebra::{UnitQuaternion, Vector3};

use lifd_core::control::kinematics::{quaternion_to_rotvec, Pose};
use lifd_core::{InputError, Result};

/// Two waypoint times closer than this (seconds) are the same instant.
const SAME_TIME: f64 = 1e-12;

/// Speed caps of a [`PoseInterpolator`] segment: translation in m/s, rotation in rad/s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpeedLimits {
    /// Largest translational speed of a segment, m/s (> 0).
    pub position: f64,
    /// Largest rotational speed of a segment, rad/s (> 0).
    pub rotation: f64,
}

impl SpeedLimits {
    /// The values of DP's `RealEnv`: `0.25 sqrt 3` m/s and `0.6 sqrt 3` rad/s.
    #[must_use]
    pub fn real_env() -> Self {
        let s3 = 3.0_f64.sqrt();
        Self {
            position: 0.25 * s3,
            rotation: 0.6 * s3,
        }
    }

    fn validate(&self) -> Result<()> {
        for (name, v) in [("position", self.position), ("rotation", self.rotation)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(InputError::InvalidArgument(format!(
                    "{name} speed limit must be positive and finite, got {v}"
                ))
                .into());
            }
        }
        Ok(())
    }

    /// Shortest time to move from `a` to `b` at these speeds, seconds.
    fn min_duration(&self, a: &PoseKnot, b: &PoseKnot) -> f64 {
        let translation = (b.position - a.position).norm() / self.position;
        let rotation = a.rotation.angle_to(&b.rotation) / self.rotation;
        translation.max(rotation)
    }
}

/// One timed waypoint of a [`PoseInterpolator`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseKnot {
    /// Time, seconds (the interpolator's clock).
    pub t: f64,
    /// Position, metres.
    pub position: Vector3<f64>,
    /// Orientation.
    pub rotation: UnitQuaternion<f64>,
}

impl PoseKnot {
    /// A knot at time `t` from an RTDE pose.
    ///
    /// # Errors
    /// [`InputError::NonFinite`] for a non-finite `t` or pose component.
    pub fn new(t: f64, pose: &Pose) -> Result<Self> {
        if !t.is_finite() {
            return Err(InputError::NonFinite {
                name: "waypoint time".into(),
                location: format!("value {t}"),
            }
            .into());
        }
        let iso = pose.to_isometry()?;
        Ok(Self {
            t,
            position: iso.translation.vector,
            rotation: iso.rotation,
        })
    }

    /// The knot's pose as RTDE carries it.
    #[must_use]
    pub fn pose(&self) -> Pose {
        Pose {
            position: self.position,
            rotvec: quaternion_to_rotvec(&self.rotation),
        }
    }
}

/// Diffusion Policy's pose trajectory: timed Cartesian waypoints, linear in position and
/// spherical-linear in orientation between them, held constant before the first and after the
/// last one.
#[derive(Debug, Clone)]
pub struct PoseInterpolator {
    knots: Vec<PoseKnot>,
    speeds: SpeedLimits,
}

impl PoseInterpolator {
    /// A trajectory holding `pose` from time `t` on, with segment speed caps `speeds`.
    ///
    /// # Errors
    /// [`InputError::NonFinite`] for a non-finite time or pose, [`InputError::InvalidArgument`] for
    /// non-positive speed caps.
    pub fn new(t: f64, pose: &Pose, speeds: SpeedLimits) -> Result<Self> {
        speeds.validate()?;
        Ok(Self {
            knots: vec![PoseKnot::new(t, pose)?],
            speeds,
        })
    }

    /// The waypoints, in time order.
    #[must_use]
    pub fn knots(&self) -> &[PoseKnot] {
        &self.knots
    }

    /// Position (metres) and orientation at time `t`, clamped to the ends.
    #[must_use]
    pub fn sample(&self, t: f64) -> (Vector3<f64>, UnitQuaternion<f64>) {
        let k = &self.knots;
        let last = k.len() - 1;
        if last == 0 || t <= k[0].t {
            return (k[0].position, k[0].rotation);
        }
        if t >= k[last].t {
            return (k[last].position, k[last].rotation);
        }
        let i = k.partition_point(|knot| knot.t <= t) - 1;
        let (a, b) = (&k[i], &k[i + 1]);
        let s = (t - a.t) / (b.t - a.t);
        let position = a.position + (b.position - a.position) * s;
        // The relative rotation as a rotation vector (angle <= pi: the shorter way round).
        let step = quaternion_to_rotvec(&(a.rotation.inverse() * b.rotation));
        let rotation = a.rotation * UnitQuaternion::from_scaled_axis(step * s);
        (position, rotation)
    }

    /// The trajectory at time `t` as an RTDE pose.
    #[must_use]
    pub fn sample_pose(&self, t: f64) -> Pose {
        let (position, rotation) = self.sample(t);
        Pose {
            position,
            rotvec: quaternion_to_rotvec(&rotation),
        }
    }

    /// DP's `drive_to_waypoint` (the `SERVOL` command): the plan is cut at `curr_time` and one
    /// segment goes to `pose`, arriving at `max(time, curr_time + shortest duration)`. Returns
    /// the arrival time.
    ///
    /// # Errors
    /// [`InputError::NonFinite`] for non-finite input; the plan is then unchanged.
    pub fn drive_to_waypoint(&mut self, pose: &Pose, time: f64, curr_time: f64) -> Result<f64> {
        let target = PoseKnot::new(time, pose)?;
        check_time(curr_time, "curr_time")?;
        self.trim(curr_time, curr_time);
        let from = self.knots[self.knots.len() - 1];
        let duration = (time - curr_time).max(self.speeds.min_duration(&from, &target));
        let at = curr_time + duration;
        self.push(PoseKnot { t: at, ..target });
        Ok(at)
    }

    /// DP's `schedule_waypoint`: a waypoint not after `curr_time` is ignored (`Ok(None)`).
    /// Otherwise the plan is kept from `curr_time` up to `last_waypoint_time` when `time` is
    /// later than it (else only up to `curr_time`: the waypoint replaces the future), and
    /// `pose` is appended at `end + max(time - end, shortest duration)`. Returns the arrival
    /// time.
    ///
    /// # Errors
    /// [`InputError::NonFinite`] for non-finite input; the plan is then unchanged.
    pub fn schedule_waypoint(
        &mut self,
        pose: &Pose,
        time: f64,
        curr_time: f64,
        last_waypoint_time: Option<f64>,
    ) -> Result<Option<f64>> {
        let target = PoseKnot::new(time, pose)?;
        check_time(curr_time, "curr_time")?;
        if let Some(last) = last_waypoint_time {
            check_time(last, "last_waypoint_time")?;
        }
        if time <= curr_time {
            return Ok(None);
        }
        let mut end = match last_waypoint_time {
            Some(last) if time > last => last.max(curr_time),
            _ => curr_time,
        };
        end = end.min(time);
        let start = self.knots[0].t.max(curr_time).min(end);
        self.trim(start, end);
        let from = self.knots[self.knots.len() - 1];
        let duration = (time - end).max(self.speeds.min_duration(&from, &target));
        let at = end + duration;
        self.push(PoseKnot { t: at, ..target });
        Ok(Some(at))
    }

    /// Keeps the plan between `start` and `end`: interpolated knots at both (one if they
    /// coincide) and the knots strictly between them.
    fn trim(&mut self, start: f64, end: f64) {
        let at = |t: f64, plan: &Self| {
            let (position, rotation) = plan.sample(t);
            PoseKnot {
                t,
                position,
                rotation,
            }
        };
        let first = at(start, self);
        let last = at(end, self);
        self.knots
            .retain(|k| k.t > start + SAME_TIME && k.t < end - SAME_TIME);
        self.knots.insert(0, first);
        if end > start + SAME_TIME {
            self.knots.push(last);
        }
    }

    /// Appends a knot; at the same instant as the last one it replaces that one's pose.
    fn push(&mut self, knot: PoseKnot) {
        let last = self.knots.len() - 1;
        if knot.t <= self.knots[last].t + SAME_TIME {
            self.knots[last].position = knot.position;
            self.knots[last].rotation = knot.rotation;
        } else {
            self.knots.push(knot);
        }
    }
}

fn check_time(t: f64, name: &str) -> Result<()> {
    if t.is_finite() {
        Ok(())
    } else {
        Err(InputError::NonFinite {
            name: name.into(),
            location: format!("value {t}"),
        }
        .into())
    }
}
