//! UR5e analytic kinematics: forward kinematics from UR's standard DH table, closed-form
//! inverse kinematics with all (up to eight) solutions, the solution nearest the current joints,
//! and RTDE's Cartesian pose (position + rotation vector).
//!
//! Conventions (`docs/design.md` §7): standard Denavit–Hartenberg, each link
//! `T_i = Rz(q_i) · Tz(d_i) · Tx(a_i) · Rx(alpha_i)`, with UR's table
//! `a = [0, a2, a3, 0, 0, 0]`, `d = [d1, 0, 0, d4, d5, d6]`,
//! `alpha = [pi/2, 0, 0, pi/2, -pi/2, 0]`. Every UR arm shares this structure, so
//! [`UrGeometry`] holds only the six non-zero lengths and [`UrGeometry::UR5E`] the UR5e's.
//! Poses are base-to-flange (or base-to-TCP with [`Kinematics::with_tcp`]) in metres.
//!
//! The inverse kinematics is derived here from that structure (nothing is taken from other
//! code). Three facts of the UR geometry make it closed-form:
//!
//! 1. the axes of joints 2, 3 and 4 are parallel to `z1 = (sin q1, -cos q1, 0)`, and the origin
//!    of frame 5 (the wrist centre `o5 = p - d6 z6`) lies `d4` along `z1`:
//!    `o5 . z1 = d4`, which gives two `q1` (shoulder left/right);
//! 2. `z1 . z6 = cos q5`, `z1 . x6 = sin q5 cos q6`, `z1 . y6 = -sin q5 sin q6`, which give two
//!    `q5` (wrist up/down) and then `q6`;
//! 3. what is left, frame 4 seen from frame 1, is a planar 2R arm (`a2`, `a3`) plus the sum
//!    `q2 + q3 + q4`, which give two `q3` (elbow up/down), then `q2` and `q4`.
//!
//! Singularities are handled deterministically: at the wrist singularity (`sin q5 ~ 0`, joint 6
//! parallel to joints 2-4) `q6` is not determined by the pose and takes the caller's hint (the
//! current `q6` in [`Kinematics::inverse_nearest`]); at the shoulder singularity (wrist centre
//! on the cylinder of radius `d4` around the base axis) and the elbow singularity (arm
//! stretched or folded) the two branches are snapped together, and duplicate solutions are
//! returned once. Nothing here allocates, so the real-time loop can call it every tick.

#![allow(
    clippy::doc_markdown,
    reason = "robot and document names in prose (UR5e, the docs) are not code"
)]

use std::f64::consts::{FRAC_PI_2, PI, TAU};

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::{Error, InputError, Result};

mod pose;

pub use pose::{quaternion_to_rotvec, rotvec_to_quaternion, Pose};

/// Joint positions of a six-axis arm, in radians, in the order of `docs/design.md` §7 (base to
/// wrist 3).
pub type Joints = [f64; 6];

/// Standard-DH twist angles `alpha_i` shared by all UR arms, in radians.
pub const UR_ALPHA: [f64; 6] = [FRAC_PI_2, 0.0, 0.0, FRAC_PI_2, -FRAC_PI_2, 0.0];

/// Joint position limits UR's description uses for every joint of the UR5e: `+-2 pi`.
pub const UR5E_JOINT_LIMIT: f64 = TAU;

/// Below this `|sin q5|` the wrist counts as singular and `q6` takes the caller's hint. The pose
/// error this costs is at most `d5 * 1e-10` m in position and `1e-10` rad in orientation.
const WRIST_SINGULAR: f64 = 1e-10;

/// Relative slack on the reach tests (`d4 / rho <= 1`, `|cos q3| <= 1`): a pose outside the
/// workspace by less than this, from rounding, is solved at the boundary instead of rejected.
const REACH_SLACK: f64 = 1e-9;

/// Within this of 1 the shoulder or elbow discriminant is snapped to 1, so the two branches
/// coincide exactly (and are returned once). The cost is a pose error of order
/// `length * 1e-12` m.
const BRANCH_SNAP: f64 = 1e-12;

/// Two wrapped solutions closer than this (every joint, radians) are the same solution.
const SAME_SOLUTION: f64 = 1e-9;

/// The six non-zero DH lengths of a UR arm, in metres (UR's signs: `a2`, `a3` negative).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UrGeometry {
    /// Base to shoulder height (`d1`).
    pub d1: f64,
    /// Upper-arm length (`a2`, negative in UR's convention).
    pub a2: f64,
    /// Forearm length (`a3`, negative in UR's convention).
    pub a3: f64,
    /// Shoulder offset between the arm plane and the base axis (`d4`).
    pub d4: f64,
    /// Wrist 1 to wrist 2 (`d5`).
    pub d5: f64,
    /// Wrist 2 to flange (`d6`).
    pub d6: f64,
}

impl UrGeometry {
    /// The UR5e's nominal parameters (`docs/design.md` §7).
    pub const UR5E: Self = Self {
        d1: 0.1625,
        a2: -0.425,
        a3: -0.3922,
        d4: 0.1333,
        d5: 0.0997,
        d6: 0.0996,
    };

    /// The DH `a` column, metres.
    #[must_use]
    pub fn a(&self) -> [f64; 6] {
        [0.0, self.a2, self.a3, 0.0, 0.0, 0.0]
    }

    /// The DH `d` column, metres.
    #[must_use]
    pub fn d(&self) -> [f64; 6] {
        [self.d1, 0.0, 0.0, self.d4, self.d5, self.d6]
    }

    fn validate(&self) -> Result<()> {
        let all = [self.d1, self.a2, self.a3, self.d4, self.d5, self.d6];
        if let Some(i) = all.iter().position(|v| !v.is_finite()) {
            return Err(InputError::NonFinite {
                name: "UR geometry".into(),
                location: format!("parameter {i} (d1, a2, a3, d4, d5, d6)"),
            }
            .into());
        }
        if self.a2 == 0.0 || self.a3 == 0.0 || self.d4 <= 0.0 {
            return Err(InputError::InvalidArgument(format!(
                "UR geometry needs a2 != 0, a3 != 0 and d4 > 0 for the closed-form inverse \
                 kinematics, got a2 = {}, a3 = {}, d4 = {}",
                self.a2, self.a3, self.d4
            ))
            .into());
        }
        Ok(())
    }
}

/// A rigid transform as rotation matrix and translation: the working form of the solver
/// (matrices compose and invert exactly enough; quaternions appear only at the API).
#[derive(Debug, Clone, Copy)]
struct Frame {
    r: Matrix3<f64>,
    p: Vector3<f64>,
}

impl Frame {
    /// One standard-DH link: `Rz(theta) Tz(d) Tx(a) Rx(alpha)`.
    fn dh(theta: f64, a: f64, d: f64, alpha: f64) -> Self {
        let (st, ct) = theta.sin_cos();
        let (sa, ca) = alpha.sin_cos();
        #[rustfmt::skip]
        let r = Matrix3::new(
            ct, -st * ca, st * sa,
            st, ct * ca, -ct * sa,
            0.0, sa, ca,
        );
        Self {
            r,
            p: Vector3::new(a * ct, a * st, d),
        }
    }

    fn compose(&self, other: &Self) -> Self {
        Self {
            r: self.r * other.r,
            p: self.r * other.p + self.p,
        }
    }

    fn inverse(&self) -> Self {
        let rt = self.r.transpose();
        Self {
            r: rt,
            p: -(rt * self.p),
        }
    }

    fn from_isometry(iso: &Isometry3<f64>) -> Self {
        Self {
            r: iso.rotation.to_rotation_matrix().into_inner(),
            p: iso.translation.vector,
        }
    }

    fn to_isometry(self) -> Isometry3<f64> {
        let rotation =
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(self.r));
        Isometry3::from_parts(Translation3::from(self.p), rotation)
    }
}

/// All inverse-kinematics solutions of one pose: at most eight, duplicates removed, each joint
/// wrapped into `(-pi, pi]`. Stored inline (no allocation).
///
/// Order: shoulder branch (`q1 = phi + psi`, then `phi + pi - psi`), within it wrist branch
/// (`sin q5 >= 0`, then `< 0`), within it elbow branch (`sin q3 >= 0`, then `< 0`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkSolutions {
    solutions: [Joints; 8],
    len: usize,
}

impl IkSolutions {
    const fn new() -> Self {
        Self {
            solutions: [[0.0; 6]; 8],
            len: 0,
        }
    }

    /// The solutions found.
    #[must_use]
    pub fn as_slice(&self) -> &[Joints] {
        &self.solutions[..self.len]
    }

    /// Iterates over the solutions found.
    pub fn iter(&self) -> std::slice::Iter<'_, Joints> {
        self.as_slice().iter()
    }

    /// How many distinct solutions there are (0 to 8).
    #[must_use]
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether no solution was found (never true for a value returned by `inverse`).
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    fn push_unique(&mut self, q: Joints) {
        let duplicate = self.as_slice().iter().any(|s| {
            s.iter()
                .zip(q.iter())
                .all(|(a, b)| wrap_angle(a - b).abs() < SAME_SOLUTION)
        });
        if !duplicate && self.len < self.solutions.len() {
            self.solutions[self.len] = q;
            self.len += 1;
        }
    }
}

impl<'a> IntoIterator for &'a IkSolutions {
    type Item = &'a Joints;
    type IntoIter = std::slice::Iter<'a, Joints>;

    fn into_iter(self) -> Self::IntoIter {
        self.iter()
    }
}

/// UR forward and inverse kinematics with an optional tool (TCP) offset and joint limits.
///
/// `Kinematics::ur5e()` (also `Default`) is the UR5e with the flange as TCP and the `+-2 pi`
/// limits of UR's description.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Kinematics {
    geometry: UrGeometry,
    tcp: Isometry3<f64>,
    tcp_inverse: Isometry3<f64>,
    q_min: Joints,
    q_max: Joints,
}

impl Default for Kinematics {
    fn default() -> Self {
        Self::ur5e()
    }
}

impl Kinematics {
    /// The UR5e: nominal DH parameters, TCP at the flange, joint limits `+-2 pi`.
    #[must_use]
    pub fn ur5e() -> Self {
        Self {
            geometry: UrGeometry::UR5E,
            tcp: Isometry3::identity(),
            tcp_inverse: Isometry3::identity(),
            q_min: [-UR5E_JOINT_LIMIT; 6],
            q_max: [UR5E_JOINT_LIMIT; 6],
        }
    }

    /// Another UR arm (or a calibrated UR5e), TCP at the flange, joint limits `+-2 pi`.
    ///
    /// # Errors
    /// [`InputError::NonFinite`] for a non-finite length, [`InputError::InvalidArgument`] when
    /// `a2`, `a3` is zero or `d4 <= 0` (the solver's derivation needs them).
    pub fn new(geometry: UrGeometry) -> Result<Self> {
        geometry.validate()?;
        Ok(Self {
            geometry,
            ..Self::ur5e()
        })
    }

    /// Sets the flange-to-TCP transform (`setTcp` on the controller); poses in and out are then
    /// base-to-TCP.
    ///
    /// # Errors
    /// [`InputError::NonFinite`] for a non-finite offset.
    pub fn with_tcp(mut self, tcp: Isometry3<f64>) -> Result<Self> {
        check_isometry(&tcp, "TCP offset")?;
        self.tcp = tcp;
        self.tcp_inverse = tcp.inverse();
        Ok(self)
    }

    /// Sets per-joint position limits (radians) that [`Kinematics::inverse_nearest`] respects.
    ///
    /// # Errors
    /// [`InputError::NonFinite`] for a non-finite bound, [`InputError::InvalidArgument`] when a
    /// minimum is not below its maximum.
    pub fn with_joint_limits(mut self, q_min: Joints, q_max: Joints) -> Result<Self> {
        check_joints(&q_min, "q_min")?;
        check_joints(&q_max, "q_max")?;
        if let Some(i) = (0..6).find(|&i| q_min[i] >= q_max[i]) {
            return Err(InputError::InvalidArgument(format!(
                "joint {i}: lower limit {} is not below upper limit {}",
                q_min[i], q_max[i]
            ))
            .into());
        }
        self.q_min = q_min;
        self.q_max = q_max;
        Ok(self)
    }

    /// The arm's DH lengths.
    #[must_use]
    pub fn geometry(&self) -> &UrGeometry {
        &self.geometry
    }

    /// The flange-to-TCP transform (identity unless set).
    #[must_use]
    pub fn tcp(&self) -> &Isometry3<f64> {
        &self.tcp
    }

    /// The joint position limits `(q_min, q_max)`, radians.
    #[must_use]
    pub fn joint_limits(&self) -> (&Joints, &Joints) {
        (&self.q_min, &self.q_max)
    }

    /// Base-to-TCP pose at joint positions `q` (the flange when no TCP offset is set).
    /// Non-finite joints give a non-finite pose; this function does not check (it is the
    /// cheap path of the loop).
    #[must_use]
    pub fn forward(&self, q: &Joints) -> Isometry3<f64> {
        self.forward_flange(q) * self.tcp
    }

    /// Base-to-flange pose at joint positions `q`, ignoring the TCP offset.
    #[must_use]
    pub fn forward_flange(&self, q: &Joints) -> Isometry3<f64> {
        self.flange_frame(q).to_isometry()
    }

    /// Base-to-frame-`i` poses for `i = 1..=6` (frame 6 is the flange): the DH frames at the
    /// end of each link, for drawing the arm or comparing with a simulator's bodies.
    #[must_use]
    pub fn joint_frames(&self, q: &Joints) -> [Isometry3<f64>; 6] {
        let (a, d) = (self.geometry.a(), self.geometry.d());
        let mut out = [Isometry3::identity(); 6];
        let mut acc = Frame {
            r: Matrix3::identity(),
            p: Vector3::zeros(),
        };
        for i in 0..6 {
            acc = acc.compose(&Frame::dh(q[i], a[i], d[i], UR_ALPHA[i]));
            out[i] = acc.to_isometry();
        }
        out
    }

    fn flange_frame(&self, q: &Joints) -> Frame {
        let (a, d) = (self.geometry.a(), self.geometry.d());
        let mut acc = Frame::dh(q[0], a[0], d[0], UR_ALPHA[0]);
        for i in 1..6 {
            acc = acc.compose(&Frame::dh(q[i], a[i], d[i], UR_ALPHA[i]));
        }
        acc
    }

    /// All inverse-kinematics solutions of a base-to-TCP `pose`, joints wrapped into
    /// `(-pi, pi]` (joint limits are not applied here; see [`Kinematics::inverse_nearest`]).
    ///
    /// `q6_hint` is the wrist-3 angle used where the pose does not determine it (wrist
    /// singularity, `|sin q5| < 1e-10`).
    ///
    /// # Errors
    /// [`InputError::NonFinite`] for a non-finite pose or hint; [`InputError::InvalidArgument`]
    /// when the pose is out of reach (the wrist centre too far from the shoulder, or within `d4` of
    /// the base axis).
    pub fn inverse(&self, pose: &Isometry3<f64>, q6_hint: f64) -> Result<IkSolutions> {
        check_isometry(pose, "pose")?;
        if !q6_hint.is_finite() {
            return Err(InputError::NonFinite {
                name: "q6_hint".into(),
                location: "value".into(),
            }
            .into());
        }
        let g = self.geometry;
        let flange = Frame::from_isometry(&(pose * self.tcp_inverse));
        let (x6, y6, z6) = (
            flange.r.column(0).into_owned(),
            flange.r.column(1).into_owned(),
            flange.r.column(2).into_owned(),
        );

        // Shoulder: o5 . z1 = d4 with z1 = (sin q1, -cos q1, 0), i.e. rho sin(q1 - phi) = d4.
        let o5 = flange.p - g.d6 * z6;
        let rho = o5.x.hypot(o5.y);
        let ratio = g.d4 / rho;
        if ratio > 1.0 + REACH_SLACK {
            return Err(InputError::InvalidArgument(format!(
                "pose unreachable: the wrist centre is {rho:.6} m from the base axis, inside \
                 the shoulder offset d4 = {} m",
                g.d4
            ))
            .into());
        }
        let psi = if ratio >= 1.0 - BRANCH_SNAP {
            FRAC_PI_2
        } else {
            ratio.asin()
        };
        let phi = o5.y.atan2(o5.x);

        let mut out = IkSolutions::new();
        let mut farthest_reach = 0.0_f64;
        for q1 in [phi + psi, phi + PI - psi] {
            let (s1, c1) = q1.sin_cos();
            let z1 = Vector3::new(s1, -c1, 0.0);
            let (zx, zy, zz) = (z1.dot(&x6), z1.dot(&y6), z1.dot(&z6));
            let s5_abs = zx.hypot(zy);
            let singular_wrist = s5_abs < WRIST_SINGULAR;
            let t01_inv = Frame::dh(q1, 0.0, g.d1, UR_ALPHA[0]).inverse();
            for wrist in [1.0, -1.0] {
                let (q5, q6) = if singular_wrist {
                    (0.0_f64.atan2(zz), q6_hint)
                } else {
                    ((wrist * s5_abs).atan2(zz), (-wrist * zy).atan2(wrist * zx))
                };
                let t46 = Frame::dh(q5, 0.0, g.d5, UR_ALPHA[4]).compose(&Frame::dh(
                    q6,
                    0.0,
                    g.d6,
                    UR_ALPHA[5],
                ));
                // Frame 4 seen from frame 1: Rz(q2) Tx(a2) Rz(q3) Tx(a3) Rz(q4) Tz(d4) Rx(pi/2).
                let t14 = t01_inv.compose(&flange).compose(&t46.inverse());
                let (px, py) = (t14.p.x, t14.p.y);
                let c3 = (px * px + py * py - g.a2 * g.a2 - g.a3 * g.a3) / (2.0 * g.a2 * g.a3);
                farthest_reach = farthest_reach.max(c3.abs());
                if c3.abs() > 1.0 + REACH_SLACK {
                    continue;
                }
                let c3 = if c3.abs() >= 1.0 - BRANCH_SNAP {
                    c3.signum()
                } else {
                    c3
                };
                let s3_abs = (1.0 - c3 * c3).max(0.0).sqrt();
                let q234 = t14.r[(1, 0)].atan2(t14.r[(0, 0)]);
                for elbow in [1.0, -1.0] {
                    let s3 = elbow * s3_abs;
                    let q3 = s3.atan2(c3);
                    let q2 = py.atan2(px) - (g.a3 * s3).atan2(g.a2 + g.a3 * c3);
                    let q4 = q234 - q2 - q3;
                    out.push_unique([q1, q2, q3, q4, q5, q6].map(wrap_angle));
                }
            }
        }
        if out.is_empty() {
            return Err(InputError::InvalidArgument(format!(
                "pose unreachable: the wrist is beyond the arm's reach |a2| + |a3| = {} m \
                 (cos q3 would be {farthest_reach:.6})",
                g.a2.abs() + g.a3.abs()
            ))
            .into());
        }
        Ok(out)
    }

    /// The inverse-kinematics solution of `pose` nearest `q_current`: each solution's joints
    /// are shifted by multiples of `2 pi` to the value within the joint limits closest to the
    /// current one, and the solution with the smallest Euclidean joint-space distance wins
    /// (ties go to the earlier solution in [`IkSolutions`] order, so the choice is
    /// deterministic). At the wrist singularity `q6` stays at `q_current[5]`.
    ///
    /// # Errors
    /// [`InputError::NonFinite`] for a non-finite pose or `q_current`;
    /// [`InputError::InvalidArgument`] for an unreachable pose or when no solution fits the joint
    /// limits.
    pub fn inverse_nearest(&self, pose: &Isometry3<f64>, q_current: &Joints) -> Result<Joints> {
        check_joints(q_current, "q_current")?;
        let solutions = self.inverse(pose, q_current[5])?;
        let mut best: Option<(f64, Joints)> = None;
        for solution in &solutions {
            let Some(candidate) = self.nearest_representation(solution, q_current) else {
                continue;
            };
            let distance: f64 = candidate
                .iter()
                .zip(q_current)
                .map(|(a, b)| (a - b) * (a - b))
                .sum();
            if best.is_none_or(|(d, _)| distance < d) {
                best = Some((distance, candidate));
            }
        }
        best.map(|(_, q)| q).ok_or_else(|| {
            Error::Input(InputError::InvalidArgument(format!(
                "none of the {} inverse-kinematics solutions of the pose lies within the joint \
                 limits",
                solutions.len()
            )))
        })
    }

    /// Per joint, the value `q + 2 pi k` within the limits closest to `near`; `None` when some
    /// joint has no such value.
    fn nearest_representation(&self, q: &Joints, near: &Joints) -> Option<Joints> {
        let mut out = [0.0; 6];
        for i in 0..6 {
            let k0 = ((near[i] - q[i]) / TAU).round();
            let mut best: Option<f64> = None;
            for k in [k0 - 1.0, k0, k0 + 1.0] {
                let value = q[i] + k * TAU;
                if value < self.q_min[i] || value > self.q_max[i] {
                    continue;
                }
                if best.is_none_or(|b| (value - near[i]).abs() < (b - near[i]).abs()) {
                    best = Some(value);
                }
            }
            out[i] = best?;
        }
        Some(out)
    }
}

/// Base-to-flange pose of the UR5e at joint positions `q` (no TCP offset).
#[must_use]
pub fn forward(q: &Joints) -> Isometry3<f64> {
    Kinematics::ur5e().forward(q)
}

/// The UR5e inverse-kinematics solution of a base-to-flange `pose` nearest `q_current`, within
/// the `+-2 pi` joint limits. See [`Kinematics::inverse_nearest`].
///
/// # Errors
/// As [`Kinematics::inverse_nearest`].
pub fn inverse_nearest(pose: &Isometry3<f64>, q_current: &Joints) -> Result<Joints> {
    Kinematics::ur5e().inverse_nearest(pose, q_current)
}

/// Wraps an angle into `(-pi, pi]`.
#[must_use]
pub fn wrap_angle(angle: f64) -> f64 {
    let wrapped = angle - TAU * (angle / TAU).round();
    if wrapped <= -PI {
        wrapped + TAU
    } else if wrapped > PI {
        wrapped - TAU
    } else {
        wrapped
    }
}

fn check_joints(q: &Joints, name: &str) -> Result<()> {
    match q.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(InputError::NonFinite {
            name: name.into(),
            location: format!("joint {i}"),
        }
        .into()),
        None => Ok(()),
    }
}

fn check_isometry(iso: &Isometry3<f64>, name: &str) -> Result<()> {
    let t = iso.translation.vector;
    let q = iso.rotation.quaternion();
    if t.iter().chain(q.coords.iter()).all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(InputError::NonFinite {
            name: name.into(),
            location: "translation or rotation of the transform".into(),
        }
        .into())
    }
}

#[cfg(test)]
#[allow(
    clippy::float_cmp,
    reason = "exact equality is the point: a deterministic choice"
)]
mod tests;
