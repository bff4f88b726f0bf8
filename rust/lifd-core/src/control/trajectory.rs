//! Jerk-limited joint-space streaming ([`Streamer`], on Ruckig) and the waypoint plan it follows
//! ([`Schedule`], Diffusion Policy's `servo` / `schedule_waypoint` semantics).
//!
//! # How the two fit together
//!
//! Every control period the loop calls [`Streamer::follow`] with the [`Schedule`]; it takes the
//! schedule's target at the streamer's clock ([`Schedule::target_after`]) and returns the next
//! commanded `(q, qd, qdd)`. The schedule is Diffusion Policy's piecewise-linear plan of timed
//! waypoints (`docs/dp-baseline.md` §1). The streamer does not chase the moving point of that
//! polyline (a state-to-state planner aimed at a point that keeps moving lags it by tens of
//! milliseconds, and a target velocity the state cannot reach in one tick makes it back up first:
//! the "rollback" of `docs/dp-baseline.md` §3). Instead it aims at the *next waypoint*, to be
//! reached *at its time*, passing through it with the velocity and acceleration of a smooth
//! interpolation of the neighbouring waypoints (at rest where a joint turns around, and at the last
//! one). Ruckig's `minimum_duration` makes the arrival exactly on time whenever the limits allow
//! it. When they do not, the following ticks aim at the waypoint after the missed one, so a stream
//! that fell behind catches up along the plan instead of arriving late at every waypoint in turn
//! (each late arrival would start the next segment behind, and the lag would compound). All joints
//! stay time-synchronised (Ruckig's mixed per-joint synchronisation stretches the synchronised
//! joints to the slowest one anyway, and in `rsruckig` 3.0.1 it produced profiles that broke the
//! jerk limit in our tests). Re-planning starts from the streamer's own previous output, never from
//! the measured state, so the command is continuous in position, velocity and acceleration across
//! every change of plan and never exceeds the velocity, acceleration and jerk limits.
//!
//! # Real time
//!
//! After construction, [`Streamer::update`], [`Streamer::follow`], [`Streamer::set_target`],
//! [`Schedule::target`], [`Schedule::sample`], [`Schedule::servo`] and
//! [`Schedule::schedule_waypoint`] do not allocate: Ruckig runs with stack storage for six
//! joints (`rsruckig`'s const-generic `Ruckig<6, _>`), and the schedule's waypoints live in a
//! `Vec` reserved once at its capacity. Only error paths allocate (their messages). The
//! integration test `tests/trajectory_no_alloc.rs` checks this with a counting allocator.
//!
//! # Layout
//!
//! This file holds the shared types (limits, states, targets) and the tests that run both
//! halves together; `trajectory/streamer.rs` holds [`Streamer`], `trajectory/schedule.rs`
//! holds [`Schedule`].
//!
//! # Why `rsruckig`
//!
//! The `ruckig` crate (0.19) binds the C++ library through `cxx`: it needs a C++ toolchain at
//! build time and keeps its vectors on the C++ heap with a run-time number of joints.
//! `rsruckig` (3.x) is a maintained pure-Rust port with the same online `update` interface,
//! compile-time joint count, position limits and the same time-optimal profiles.

#![allow(
    clippy::doc_markdown,
    reason = "robot and document names in prose (UR5e, the docs) are not code"
)]

mod schedule;
mod streamer;

pub use schedule::{Knot, Schedule, WaypointOutcome};
pub use streamer::{Goal, Streamer};

use crate::control::kinematics::Joints;
use crate::{InputError, Result};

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
    /// [`InputError::NonFinite`] or [`InputError::InvalidArgument`] naming the bound and joint.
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
                return Err(InputError::InvalidArgument(format!(
                    "{name} limit of joint {i} must be positive, got {}",
                    row[i]
                ))
                .into());
            }
        }
        if let Some(i) = (0..DOF).find(|&i| self.position_min[i] >= self.position_max[i]) {
            return Err(InputError::InvalidArgument(format!(
                "joint {i}: position_min {} is not below position_max {}",
                self.position_min[i], self.position_max[i]
            ))
            .into());
        }
        Ok(())
    }

    fn check_position(&self, q: &Joints, name: &str) -> Result<()> {
        check_finite(q, name)?;
        match (0..DOF).find(|&i| q[i] < self.position_min[i] || q[i] > self.position_max[i]) {
            Some(i) => Err(InputError::InvalidArgument(format!(
                "{name}: joint {i} at {} rad is outside its limits [{}, {}]",
                q[i], self.position_min[i], self.position_max[i]
            ))
            .into()),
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
                return Err(InputError::InvalidArgument(format!(
                    "{name}: joint {i} at {a} rad/s² with velocity {v} rad/s does not fit the \
                     acceleration limit {} and velocity limit {}",
                    self.acceleration[i], self.velocity[i]
                ))
                .into());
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
            Some(i) => Err(InputError::InvalidArgument(format!(
                "{name}: joint {i} at {} rad/s exceeds its velocity limit {}",
                qd[i], self.velocity[i]
            ))
            .into()),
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

fn check_finite(v: &Joints, name: &str) -> Result<()> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(InputError::NonFinite {
            name: name.into(),
            location: format!("joint {i}"),
        }
        .into()),
        None => Ok(()),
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

/// Shared by the tests of the three files: a seeded generator, the home pose, and the limit
/// check on sampled streams.
#[cfg(test)]
pub(crate) mod test_support {
    use super::{JointLimits, JointState, Joints, Schedule, DOF};

    pub(crate) struct Rng(pub(crate) u64);

    impl Rng {
        pub(crate) fn next_u64(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^ (z >> 31)
        }

        pub(crate) fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * ((self.next_u64() >> 11) as f64 / (1u64 << 53) as f64)
        }
    }

    pub(crate) const HOME: Joints = [0.0, -1.57, 1.57, -1.57, -1.57, 0.0];

    /// Checks a sampled stream against the limits, from the reported states and from finite
    /// differences of the positions alone.
    pub(crate) fn assert_within_limits(samples: &[JointState], dt: f64, limits: &JointLimits) {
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

    pub(crate) fn random_joints(rng: &mut Rng, around: &Joints, spread: f64) -> Joints {
        std::array::from_fn(|j| around[j] + rng.uniform(-spread, spread))
    }

    pub(crate) fn schedule() -> Schedule {
        Schedule::new(HOME, 0.0, &JointLimits::ur5e()).unwrap()
    }

    pub(crate) fn moved(j: usize, by: f64) -> Joints {
        let mut q = HOME;
        q[j] += by;
        q
    }
}

#[cfg(test)]
mod tests {
    use super::test_support::{assert_within_limits, random_joints, schedule, Rng, HOME};
    use super::*;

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
