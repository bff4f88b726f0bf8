//! The synthetic 10 Hz chunked policy stream of `docs/dp-baseline.md` §2.3: a circle traced by a
//! policy that predicts action chunks, each chunk off the true path by its own small offset,
//! scheduled the way Diffusion Policy's `eval_real_robot.py` schedules them.

use nalgebra::Vector3;

use lifd_core::control::kinematics::Pose;
use lifd_core::{InputError, Result};

/// The parameters of a [`ChunkedStream`] (times in seconds, lengths in metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StreamConfig {
    /// Circle radius, m (0.05).
    pub radius: f64,
    /// Revolutions per second, Hz (0.25).
    pub frequency: f64,
    /// Each chunk is offset from the circle by a constant vector with components drawn
    /// uniformly from `[-disagreement, disagreement]`, m (0.003).
    pub disagreement: f64,
    /// Policy step, s (0.1: 10 Hz).
    pub policy_dt: f64,
    /// Policy steps executed per inference (6): a new chunk every `6 * policy_dt`.
    pub steps_per_inference: usize,
    /// Actions per chunk (8, DP's `n_action_steps`).
    pub horizon: usize,
    /// Age of the newest observation when the inference cycle starts, s (0.03).
    pub observation_age: f64,
    /// Inference time: a chunk is handed to the controller this long after its cycle starts,
    /// s (0.05).
    pub inference_latency: f64,
    /// DP's `action_exec_latency`: actions not later than `now + this` are dropped, s (0.01).
    pub exec_latency: f64,
    /// Length of the stream, s (20).
    pub duration: f64,
    /// Seed of the chunk offsets.
    pub seed: u64,
}

impl Default for StreamConfig {
    fn default() -> Self {
        Self {
            radius: 0.05,
            frequency: 0.25,
            disagreement: 0.003,
            policy_dt: 0.1,
            steps_per_inference: 6,
            horizon: 8,
            observation_age: 0.03,
            inference_latency: 0.05,
            exec_latency: 0.01,
            duration: 20.0,
            seed: 4,
        }
    }
}

impl StreamConfig {
    fn validate(&self) -> Result<()> {
        let positive = [
            ("radius", self.radius),
            ("frequency", self.frequency),
            ("policy_dt", self.policy_dt),
            ("duration", self.duration),
        ];
        let non_negative = [
            ("disagreement", self.disagreement),
            ("observation_age", self.observation_age),
            ("inference_latency", self.inference_latency),
            ("exec_latency", self.exec_latency),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(InputError::InvalidArgument(format!(
                    "stream {name} must be positive and finite, got {v}"
                ))
                .into());
            }
        }
        for (name, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(InputError::InvalidArgument(format!(
                    "stream {name} must be finite and >= 0, got {v}"
                ))
                .into());
            }
        }
        if self.steps_per_inference == 0 || self.horizon < self.steps_per_inference {
            return Err(InputError::InvalidArgument(format!(
                "a chunk of {} actions cannot cover {} steps per inference (need horizon >= \
                 steps_per_inference >= 1)",
                self.horizon, self.steps_per_inference
            ))
            .into());
        }
        Ok(())
    }
}

/// One chunk as the policy hands it to the controller.
#[derive(Debug, Clone, PartialEq)]
pub struct Chunk {
    /// When the controller receives it, s.
    pub issued_at: f64,
    /// The waypoints that survived DP's lateness filter: (time, pose), in time order.
    pub waypoints: Vec<(f64, Pose)>,
}

/// The whole synthetic stream: the reference circle and the chunks that approximate it.
#[derive(Debug, Clone)]
pub struct ChunkedStream {
    config: StreamConfig,
    start: Pose,
    chunks: Vec<Chunk>,
}

impl ChunkedStream {
    /// The stream for a circle that starts at `start` (at time 0) and runs in the base's
    /// horizontal plane, at `start`'s orientation throughout.
    ///
    /// Chunk `i` comes from an inference cycle starting at `c = i * steps_per_inference *
    /// policy_dt`; its actions `k = 0..horizon` are stamped `c - observation_age + k *
    /// policy_dt` (`eval_real_robot.py` with `action_offset = 0`), it reaches the controller
    /// at `c + inference_latency`, and actions not later than that plus `exec_latency` are
    /// dropped; when none is left, the last one is kept at the next policy step boundary
    /// ("over budget"). Action times are computed from the step index, so the overlap of two
    /// chunks falls on bitwise-equal times.
    ///
    /// # Errors
    /// [`InputError::InvalidArgument`] or [`InputError::NonFinite`] for bad parameters or start
    /// pose.
    pub fn new(config: StreamConfig, start: &Pose) -> Result<Self> {
        config.validate()?;
        start.to_isometry()?;
        let mut stream = Self {
            config,
            start: *start,
            chunks: Vec::new(),
        };
        let mut rng = SplitMix(config.seed);
        let c = &config;
        let period = c.steps_per_inference as f64 * c.policy_dt;
        let count = (c.duration / period).floor() as usize + 1;
        for i in 0..count {
            let first_step = i * c.steps_per_inference;
            let cycle = first_step as f64 * c.policy_dt;
            let issued_at = cycle + c.inference_latency;
            let offset = Vector3::from_fn(|_, _| rng.uniform(-c.disagreement, c.disagreement));
            let mut waypoints: Vec<(f64, Pose)> = (0..c.horizon)
                .map(|k| (first_step + k) as f64 * c.policy_dt - c.observation_age)
                .filter(|&t| t > issued_at + c.exec_latency)
                .map(|t| (t, stream.offset_reference(t, &offset)))
                .collect();
            if waypoints.is_empty() {
                let t = (issued_at / c.policy_dt).ceil() * c.policy_dt;
                let last = (first_step + c.horizon - 1) as f64 * c.policy_dt - c.observation_age;
                waypoints.push((t, stream.offset_reference(last, &offset)));
            }
            stream.chunks.push(Chunk {
                issued_at,
                waypoints,
            });
        }
        Ok(stream)
    }

    /// The parameters.
    #[must_use]
    pub fn config(&self) -> &StreamConfig {
        &self.config
    }

    /// The chunks, in the order the controller receives them.
    #[must_use]
    pub fn chunks(&self) -> &[Chunk] {
        &self.chunks
    }

    /// The pose the circle starts at (time 0).
    #[must_use]
    pub fn start(&self) -> &Pose {
        &self.start
    }

    /// The true circle's position at time `t` (metres): starts at the start pose and runs
    /// counter-clockwise around a centre `radius` in `-x` from it.
    #[must_use]
    pub fn reference_position(&self, t: f64) -> Vector3<f64> {
        let (r, w) = (
            self.config.radius,
            std::f64::consts::TAU * self.config.frequency,
        );
        self.start.position + Vector3::new(r * ((w * t).cos() - 1.0), r * (w * t).sin(), 0.0)
    }

    /// The true circle's pose at time `t` (the start orientation throughout).
    #[must_use]
    pub fn reference(&self, t: f64) -> Pose {
        Pose {
            position: self.reference_position(t),
            rotvec: self.start.rotvec,
        }
    }

    fn offset_reference(&self, t: f64, offset: &Vector3<f64>) -> Pose {
        Pose {
            position: self.reference_position(t) + offset,
            rotvec: self.start.rotvec,
        }
    }
}

/// A seeded `SplitMix64` generator (deterministic on every platform, no dependency).
struct SplitMix(u64);

impl SplitMix {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * ((self.next_u64() >> 11) as f64 / (1_u64 << 53) as f64)
    }
}
