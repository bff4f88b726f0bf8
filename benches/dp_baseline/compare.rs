//! Both 125 Hz consumers of one [`ChunkedStream`] and the motion metrics of what they command:
//! DP's interpolator sampled every cycle (what its controller sends with `servoL`) and our
//! [`Streamer`] following a [`Schedule`] of the same waypoints (converted to joints by the
//! nearest analytic IK solution).

use nalgebra::{Isometry3, Translation3, Vector3};

use super::{ChunkedStream, PoseInterpolator, SpeedLimits, StreamConfig};
use lifd_core::control::kinematics::{Joints, Kinematics, Pose};
use lifd_core::control::trajectory::{JointLimits, JointState, Schedule, Streamer};
use lifd_core::{InputError, Result};

/// A chunk counts as received at a tick at most this much before its time (rounding of
/// `k * dt` against `issued_at`).
const TICK_EPS: f64 = 1e-9;

/// The whole benchmark set-up: the stream, the consumer rate, the measured window and both
/// consumers' limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionBench {
    /// The policy stream.
    pub stream: StreamConfig,
    /// Consumer period, s (0.008: 125 Hz).
    pub dt: f64,
    /// Metrics skip the first `warmup` seconds (the start from rest), s (2).
    pub warmup: f64,
    /// Joints at the start; the circle starts at their flange pose.
    pub q0: Joints,
    /// DP's segment speed caps (`RealEnv`'s).
    pub speeds: SpeedLimits,
    /// Our streamer's joint limits.
    pub limits: JointLimits,
}

impl Default for MotionBench {
    /// The circle in front of the base with the tool pointing down, DP's `RealEnv` speeds,
    /// and our UR5e defaults ([`JointLimits::ur5e`]).
    fn default() -> Self {
        Self {
            stream: StreamConfig::default(),
            dt: 0.008,
            warmup: 2.0,
            q0: [0.0, -1.2, 1.6, -1.97, -1.571, 0.0],
            speeds: SpeedLimits::real_env(),
            limits: JointLimits::ur5e(),
        }
    }
}

impl MotionBench {
    /// The stream this set-up describes (its circle starts at the flange pose of `q0`).
    ///
    /// # Errors
    /// As [`ChunkedStream::new`].
    pub fn make_stream(&self) -> Result<ChunkedStream> {
        let start = Pose::from_isometry(&Kinematics::ur5e().forward(&self.q0));
        ChunkedStream::new(self.stream, &start)
    }

    fn ticks(&self) -> Result<usize> {
        if !(self.dt.is_finite() && self.dt > 0.0) {
            return Err(InputError::InvalidArgument(format!(
                "consumer period dt must be positive and finite, got {}",
                self.dt
            ))
            .into());
        }
        Ok((self.stream.duration / self.dt).round() as usize)
    }
}

/// What a consumer commanded, one entry per tick.
#[derive(Debug, Clone, Default)]
pub struct CommandTrace {
    /// Time of each command, s.
    pub times: Vec<f64>,
    /// Flange position commanded, m.
    pub tcp: Vec<Vector3<f64>>,
    /// Joints commanded, rad (DP: the nearest IK solution of its pose, as the controller's
    /// `servoL` computes it).
    pub joints: Vec<Joints>,
    /// Our streamer's full commanded states (empty for DP, which has none).
    pub commanded: Vec<JointState>,
}

/// Motion metrics of a [`CommandTrace`] from finite differences of the commanded positions.
/// Cartesian: Euclidean norms of the flange position's differences, in m/s, m/s² and m/s³;
/// joint space: the largest joint's magnitude, in rad/s, rad/s², rad/s³. Deviations are
/// from the true circle at the same time (m, or rad for the joint reference).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionMetrics {
    /// 99th percentile of the jerk magnitude.
    pub jerk_p99: f64,
    /// Largest jerk magnitude.
    pub jerk_max: f64,
    /// Largest acceleration magnitude.
    pub acceleration_max: f64,
    /// Largest velocity magnitude.
    pub velocity_max: f64,
    /// Mean distance from the reference.
    pub mean_deviation: f64,
    /// Largest distance from the reference.
    pub max_deviation: f64,
    /// How many commands the window holds.
    pub samples: usize,
}

impl MotionMetrics {
    /// Metrics of `values` (one per time of `times`) against `reference`, over the commands at
    /// `from` seconds and later; `norm` is the magnitude of a difference vector.
    fn measure<const N: usize>(
        times: &[f64],
        values: &[[f64; N]],
        reference: &[[f64; N]],
        from: f64,
        dt: f64,
        norm: fn(&[f64; N]) -> f64,
    ) -> Result<Self> {
        let first = times.partition_point(|&t| t < from);
        if values.len() < first + 4 {
            return Err(InputError::InvalidArgument(format!(
                "{} commands leave fewer than 4 after {from} s",
                values.len()
            ))
            .into());
        }
        let diff = |order: usize, i: usize| -> f64 {
            // Backward difference of the given order ending at sample i, scaled by dt^order.
            let weights: &[f64] = match order {
                1 => &[1.0, -1.0],
                2 => &[1.0, -2.0, 1.0],
                _ => &[1.0, -3.0, 3.0, -1.0],
            };
            let d: [f64; N] = std::array::from_fn(|j| {
                weights
                    .iter()
                    .enumerate()
                    .map(|(w, c)| c * values[i - w][j])
                    .sum::<f64>()
            });
            norm(&d) / dt.powi(order as i32)
        };
        let start = first.max(3);
        let range = start..values.len();
        let mut jerk: Vec<f64> = range.clone().map(|i| diff(3, i)).collect();
        let acceleration_max = range.clone().map(|i| diff(2, i)).fold(0.0, f64::max);
        let velocity_max = range.clone().map(|i| diff(1, i)).fold(0.0, f64::max);
        let deviation: Vec<f64> = range
            .map(|i| {
                let d: [f64; N] = std::array::from_fn(|j| values[i][j] - reference[i][j]);
                norm(&d)
            })
            .collect();
        jerk.sort_by(f64::total_cmp);
        Ok(Self {
            jerk_p99: quantile(&jerk, 0.99),
            jerk_max: jerk[jerk.len() - 1],
            acceleration_max,
            velocity_max,
            mean_deviation: deviation.iter().sum::<f64>() / deviation.len() as f64,
            max_deviation: deviation.iter().copied().fold(0.0, f64::max),
            samples: deviation.len(),
        })
    }
}

/// Linear interpolation between closest ranks of sorted `values` (numpy's default).
fn quantile(sorted: &[f64], q: f64) -> f64 {
    let pos = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

/// The result of [`compare`]: metrics of both consumers, Cartesian and joint space.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionComparison {
    /// The set-up.
    pub bench: MotionBench,
    /// DP's interpolator, flange position.
    pub dp_tcp: MotionMetrics,
    /// Our streamer, flange position.
    pub ours_tcp: MotionMetrics,
    /// DP's interpolator through the nearest IK, joints.
    pub dp_joint: MotionMetrics,
    /// Our streamer, joints.
    pub ours_joint: MotionMetrics,
}

impl MotionComparison {
    /// The targets: at least this many times lower jerk p99 and peak acceleration.
    pub const SMOOTHNESS_FACTOR: f64 = 10.0;
    /// The target: mean deviation at most this many times DP's.
    pub const DEVIATION_FACTOR: f64 = 2.0;

    /// DP's Cartesian jerk p99 over ours.
    #[must_use]
    pub fn jerk_ratio(&self) -> f64 {
        self.dp_tcp.jerk_p99 / self.ours_tcp.jerk_p99
    }

    /// DP's Cartesian peak acceleration over ours.
    #[must_use]
    pub fn acceleration_ratio(&self) -> f64 {
        self.dp_tcp.acceleration_max / self.ours_tcp.acceleration_max
    }

    /// Our Cartesian mean deviation over DP's.
    #[must_use]
    pub fn deviation_ratio(&self) -> f64 {
        self.ours_tcp.mean_deviation / self.dp_tcp.mean_deviation
    }

    /// Whether all three Cartesian targets hold.
    #[must_use]
    pub fn meets_targets(&self) -> bool {
        self.jerk_ratio() >= Self::SMOOTHNESS_FACTOR
            && self.acceleration_ratio() >= Self::SMOOTHNESS_FACTOR
            && self.deviation_ratio() <= Self::DEVIATION_FACTOR
    }
}

/// DP's controller on the stream: every tick `t` it sends the interpolator's pose at `t`,
/// then applies the chunks received by then (`curr_time = t + dt`, `last_waypoint_time` the
/// previous waypoint's requested time).
///
/// # Errors
/// Bad parameters, or a commanded pose the arm cannot reach.
pub fn run_dp(stream: &ChunkedStream, bench: &MotionBench) -> Result<CommandTrace> {
    let kin = Kinematics::ur5e();
    let dt = bench.dt;
    let mut interp = PoseInterpolator::new(0.0, stream.start(), bench.speeds)?;
    let mut last_waypoint_time = Some(0.0);
    let mut chunks = stream.chunks().iter().peekable();
    let mut q = bench.q0;
    let mut trace = CommandTrace::default();
    for k in 0..bench.ticks()? {
        let t = k as f64 * dt;
        let (position, rotation) = interp.sample(t);
        let pose = Isometry3::from_parts(Translation3::from(position), rotation);
        q = kin.inverse_nearest(&pose, &q)?;
        trace.times.push(t);
        trace.tcp.push(position);
        trace.joints.push(q);
        while let Some(chunk) = chunks.next_if(|c| c.issued_at <= t + TICK_EPS) {
            for (time, pose) in &chunk.waypoints {
                interp.schedule_waypoint(pose, *time, t + dt, last_waypoint_time)?;
                last_waypoint_time = Some(*time);
            }
        }
    }
    Ok(trace)
}

/// Our consumer on the stream: every tick the chunks received by then go into a [`Schedule`]
/// (each waypoint converted to joints by the IK solution nearest the previous waypoint's,
/// `now = t + dt`), and the [`Streamer`] follows it to the command for `t + dt`.
///
/// # Errors
/// Bad parameters or limits, or a waypoint the arm cannot reach.
pub fn run_streamer(stream: &ChunkedStream, bench: &MotionBench) -> Result<CommandTrace> {
    let kin = Kinematics::ur5e();
    let dt = bench.dt;
    let mut streamer = Streamer::new(bench.limits, dt, bench.q0, 0.0)?;
    let mut plan = Schedule::new(bench.q0, 0.0, &bench.limits)?;
    let mut chunks = stream.chunks().iter().peekable();
    let mut q_waypoint = bench.q0;
    let mut trace = CommandTrace::default();
    for _ in 0..bench.ticks()? {
        let t = streamer.time();
        while let Some(chunk) = chunks.next_if(|c| c.issued_at <= t + TICK_EPS) {
            for (time, pose) in &chunk.waypoints {
                q_waypoint = kin.inverse_nearest(&pose.to_isometry()?, &q_waypoint)?;
                plan.schedule_waypoint(&q_waypoint, *time, t + dt)?;
            }
        }
        let state = streamer.follow(&plan)?;
        trace.times.push(streamer.time());
        trace.tcp.push(kin.forward(&state.q).translation.vector);
        trace.joints.push(state.q);
        trace.commanded.push(state);
    }
    Ok(trace)
}

/// Runs both consumers on the set-up's stream and measures them after the warm-up.
///
/// # Errors
/// As [`run_dp`] and [`run_streamer`].
pub fn compare(bench: &MotionBench) -> Result<MotionComparison> {
    let stream = bench.make_stream()?;
    let dp = run_dp(&stream, bench)?;
    let ours = run_streamer(&stream, bench)?;
    let kin = Kinematics::ur5e();
    let cartesian = |trace: &CommandTrace| {
        let values: Vec<[f64; 3]> = trace.tcp.iter().map(|p| [p.x, p.y, p.z]).collect();
        let reference: Vec<[f64; 3]> = trace
            .times
            .iter()
            .map(|&t| {
                let p = stream.reference_position(t);
                [p.x, p.y, p.z]
            })
            .collect();
        MotionMetrics::measure(
            &trace.times,
            &values,
            &reference,
            bench.warmup,
            bench.dt,
            |d| d.iter().map(|v| v * v).sum::<f64>().sqrt(),
        )
    };
    let joint = |trace: &CommandTrace| -> Result<MotionMetrics> {
        let mut q = bench.q0;
        let mut reference = Vec::with_capacity(trace.times.len());
        for &t in &trace.times {
            q = kin.inverse_nearest(&stream.reference(t).to_isometry()?, &q)?;
            reference.push(q);
        }
        MotionMetrics::measure(
            &trace.times,
            &trace.joints,
            &reference,
            bench.warmup,
            bench.dt,
            |d| d.iter().fold(0.0, |m, v| m.max(v.abs())),
        )
    };
    Ok(MotionComparison {
        bench: *bench,
        dp_tcp: cartesian(&dp)?,
        ours_tcp: cartesian(&ours)?,
        dp_joint: joint(&dp)?,
        ours_joint: joint(&ours)?,
    })
}
