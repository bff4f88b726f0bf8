//! UR5e analytic kinematics: forward kinematics from UR's standard DH table, closed-form
//! inverse kinematics with all (up to eight) solutions, the solution nearest the current joints,
//! and RTDE's Cartesian pose (position + rotation vector).
//!
//! Conventions (DESIGN.md §7): standard Denavit–Hartenberg, each link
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
    reason = "robot and document names (UR5e, DESIGN.md) are not code"
)]

use std::f64::consts::{FRAC_PI_2, PI, TAU};

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::error::{Error, Result};

/// Joint positions of a six-axis arm, in radians, in the order of DESIGN.md §7 (base to wrist 3).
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
    /// The UR5e's nominal parameters (DESIGN.md §7).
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
            return Err(Error::NonFinite {
                name: "UR geometry".into(),
                location: format!("parameter {i} (d1, a2, a3, d4, d5, d6)"),
            });
        }
        if self.a2 == 0.0 || self.a3 == 0.0 || self.d4 <= 0.0 {
            return Err(Error::InvalidArgument(format!(
                "UR geometry needs a2 != 0, a3 != 0 and d4 > 0 for the closed-form inverse \
                 kinematics, got a2 = {}, a3 = {}, d4 = {}",
                self.a2, self.a3, self.d4
            )));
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
    /// [`Error::NonFinite`] for a non-finite length, [`Error::InvalidArgument`] when `a2`, `a3`
    /// is zero or `d4 <= 0` (the solver's derivation needs them).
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
    /// [`Error::NonFinite`] for a non-finite offset.
    pub fn with_tcp(mut self, tcp: Isometry3<f64>) -> Result<Self> {
        check_isometry(&tcp, "TCP offset")?;
        self.tcp = tcp;
        self.tcp_inverse = tcp.inverse();
        Ok(self)
    }

    /// Sets per-joint position limits (radians) that [`Kinematics::inverse_nearest`] respects.
    ///
    /// # Errors
    /// [`Error::NonFinite`] for a non-finite bound, [`Error::InvalidArgument`] when a minimum is
    /// not below its maximum.
    pub fn with_joint_limits(mut self, q_min: Joints, q_max: Joints) -> Result<Self> {
        check_joints(&q_min, "q_min")?;
        check_joints(&q_max, "q_max")?;
        if let Some(i) = (0..6).find(|&i| q_min[i] >= q_max[i]) {
            return Err(Error::InvalidArgument(format!(
                "joint {i}: lower limit {} is not below upper limit {}",
                q_min[i], q_max[i]
            )));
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
    /// [`Error::NonFinite`] for a non-finite pose or hint; [`Error::InvalidArgument`] when the
    /// pose is out of reach (the wrist centre too far from the shoulder, or within `d4` of the
    /// base axis).
    pub fn inverse(&self, pose: &Isometry3<f64>, q6_hint: f64) -> Result<IkSolutions> {
        check_isometry(pose, "pose")?;
        if !q6_hint.is_finite() {
            return Err(Error::NonFinite {
                name: "q6_hint".into(),
                location: "value".into(),
            });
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
            return Err(Error::InvalidArgument(format!(
                "pose unreachable: the wrist centre is {rho:.6} m from the base axis, inside \
                 the shoulder offset d4 = {} m",
                g.d4
            )));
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
            return Err(Error::InvalidArgument(format!(
                "pose unreachable: the wrist is beyond the arm's reach |a2| + |a3| = {} m \
                 (cos q3 would be {farthest_reach:.6})",
                g.a2.abs() + g.a3.abs()
            )));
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
    /// [`Error::NonFinite`] for a non-finite pose or `q_current`; [`Error::InvalidArgument`]
    /// for an unreachable pose or when no solution fits the joint limits.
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
            Error::InvalidArgument(format!(
                "none of the {} inverse-kinematics solutions of the pose lies within the joint \
                 limits",
                solutions.len()
            ))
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

/// A Cartesian pose as RTDE carries it (`actual_TCP_pose`, `target_TCP_pose`): position in
/// metres and a rotation vector (unit axis times angle in radians, angle in `[0, pi]`), both in
/// the base frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Pose {
    /// `(x, y, z)`, metres.
    pub position: Vector3<f64>,
    /// `(rx, ry, rz)`: axis times angle, radians.
    pub rotvec: Vector3<f64>,
}

impl Pose {
    /// A pose from position and rotation vector.
    #[must_use]
    pub fn new(position: [f64; 3], rotvec: [f64; 3]) -> Self {
        Self {
            position: Vector3::from(position),
            rotvec: Vector3::from(rotvec),
        }
    }

    /// From RTDE's 6-vector layout `[x, y, z, rx, ry, rz]`.
    #[must_use]
    pub fn from_array(v: &[f64; 6]) -> Self {
        Self::new([v[0], v[1], v[2]], [v[3], v[4], v[5]])
    }

    /// To RTDE's 6-vector layout `[x, y, z, rx, ry, rz]`.
    #[must_use]
    pub fn to_array(&self) -> [f64; 6] {
        let (p, r) = (self.position, self.rotvec);
        [p.x, p.y, p.z, r.x, r.y, r.z]
    }

    /// The rigid transform this pose stands for.
    ///
    /// # Errors
    /// [`Error::NonFinite`] for a non-finite component.
    pub fn to_isometry(&self) -> Result<Isometry3<f64>> {
        let values = self.to_array();
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(Error::NonFinite {
                name: "pose".into(),
                location: format!("component {i} of [x, y, z, rx, ry, rz]"),
            });
        }
        Ok(Isometry3::from_parts(
            Translation3::from(self.position),
            rotvec_to_quaternion(&self.rotvec),
        ))
    }

    /// The pose of a rigid transform, rotation vector with angle in `[0, pi]`.
    #[must_use]
    pub fn from_isometry(iso: &Isometry3<f64>) -> Self {
        Self {
            position: iso.translation.vector,
            rotvec: quaternion_to_rotvec(&iso.rotation),
        }
    }
}

/// Rotation of a rotation vector (axis times angle; any angle, zero gives the identity).
#[must_use]
pub fn rotvec_to_quaternion(rotvec: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::from_scaled_axis(*rotvec)
}

/// Rotation vector of a rotation, angle in `[0, pi]`.
///
/// Computed as `2 atan2(|v|, w)` on the quaternion with `w >= 0`, which stays accurate for
/// tiny angles (an `acos(w)` formulation loses half the digits there).
#[must_use]
pub fn quaternion_to_rotvec(rotation: &UnitQuaternion<f64>) -> Vector3<f64> {
    let q = rotation.quaternion();
    let (mut w, mut v) = (q.w, q.imag());
    if w < 0.0 {
        w = -w;
        v = -v;
    }
    let n = v.norm();
    if n == 0.0 {
        return Vector3::zeros();
    }
    v * (2.0 * n.atan2(w) / n)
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
        Some(i) => Err(Error::NonFinite {
            name: name.into(),
            location: format!("joint {i}"),
        }),
        None => Ok(()),
    }
}

fn check_isometry(iso: &Isometry3<f64>, name: &str) -> Result<()> {
    let t = iso.translation.vector;
    let q = iso.rotation.quaternion();
    if t.iter().chain(q.coords.iter()).all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(Error::NonFinite {
            name: name.into(),
            location: "translation or rotation of the transform".into(),
        })
    }
}

#[cfg(test)]
#[allow(
    clippy::float_cmp,
    reason = "exact equality is the point: a deterministic choice"
)]
mod tests {
    use super::*;

    /// `SplitMix64`: a seeded generator, so the random sweeps are reproducible without a
    /// dependency.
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

        fn joints(&mut self, limit: f64) -> Joints {
            std::array::from_fn(|_| self.uniform(-limit, limit))
        }
    }

    fn pose_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
        let dp = (a.translation.vector - b.translation.vector).norm();
        let dr = a.rotation.angle_to(&b.rotation);
        (dp, dr)
    }

    fn max_wrapped_diff(a: &Joints, b: &Joints) -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| wrap_angle(x - y).abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn zero_pose_matches_the_dh_table_by_hand() {
        // All q = 0. Frame 1 sits at (0, 0, d1) turned by Rx(pi/2): x1 = x0, y1 = z0, z1 = -y0.
        // Links 2 and 3 move along x1 by a2 + a3 = -0.8172 -> (-0.8172, 0, 0.1625). Link 4
        // moves d4 along z3 = z1 = -y0 -> y = -0.1333 and turns by another Rx(pi/2), so
        // z4 = -z0; link 5 moves d5 along it -> z = 0.1625 - 0.0997 = 0.0628 and turns by
        // Rx(-pi/2), so z5 = -y0; link 6 moves d6 along it -> y = -0.1333 - 0.0996 = -0.2329.
        // Flange orientation: Rx(pi/2) Rx(pi/2) Rx(-pi/2) = Rx(pi/2), rotvec (pi/2, 0, 0).
        let pose = forward(&[0.0; 6]);
        let p = pose.translation.vector;
        assert!(
            (p - Vector3::new(-0.8172, -0.2329, 0.0628)).norm() < 1e-12,
            "{p}"
        );
        let rv = quaternion_to_rotvec(&pose.rotation);
        assert!(
            (rv - Vector3::new(FRAC_PI_2, 0.0, 0.0)).norm() < 1e-12,
            "{rv}"
        );
    }

    #[test]
    fn upright_pose_by_hand() {
        // q2 = -pi/2 points the upper arm up (x2 = -z0, a2 < 0), q3 = 0 keeps the forearm in
        // line, q4 = -pi/2 turns z4 to +z0: height d1 + |a2| + |a3| + d5 = 1.0794, lateral
        // offset -(d4 + d6) = -0.2329 along y.
        let q = [0.0, -FRAC_PI_2, 0.0, -FRAC_PI_2, 0.0, 0.0];
        let p = forward(&q).translation.vector;
        assert!(
            (p - Vector3::new(0.0, -0.2329, 1.0794)).norm() < 1e-12,
            "{p}"
        );
    }

    #[test]
    fn base_rotation_turns_the_flange_about_z() {
        let q0 = [0.0, -1.0, 1.2, -0.4, 0.7, 0.3];
        let mut q1 = q0;
        q1[0] = 0.9;
        let (a, b) = (forward(&q0), forward(&q1));
        let turned =
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.9) * a.translation.vector;
        assert!((turned - b.translation.vector).norm() < 1e-12);
    }

    #[test]
    fn joint_frames_end_at_the_flange() {
        let kin = Kinematics::ur5e();
        let q = [0.3, -1.1, 1.4, -0.2, 0.9, -2.0];
        let frames = kin.joint_frames(&q);
        let (dp, dr) = pose_error(&frames[5], &kin.forward(&q));
        assert!(dp < 1e-14 && dr < 1e-12);
        // Frame 1 is the shoulder: on the base axis at height d1.
        assert!((frames[0].translation.vector - Vector3::new(0.0, 0.0, 0.1625)).norm() < 1e-15);
    }

    #[test]
    fn ik_round_trips_on_random_configurations() {
        let kin = Kinematics::ur5e();
        let mut rng = Rng(0x5EED_0001);
        let (mut worst_pose, mut worst_rot, mut worst_q) = (0.0_f64, 0.0_f64, 0.0_f64);
        for _ in 0..5000 {
            let q = rng.joints(PI);
            let pose = kin.forward(&q);
            let solutions = kin.inverse(&pose, q[5]).unwrap();
            assert!(!solutions.is_empty() && solutions.len() <= 8);
            for s in &solutions {
                let (dp, dr) = pose_error(&kin.forward(s), &pose);
                worst_pose = worst_pose.max(dp);
                worst_rot = worst_rot.max(dr);
            }
            let nearest = solutions
                .iter()
                .map(|s| max_wrapped_diff(s, &q))
                .fold(f64::INFINITY, f64::min);
            worst_q = worst_q.max(nearest);
        }
        assert!(worst_pose < 1e-9, "position error {worst_pose}");
        assert!(worst_rot < 1e-9, "rotation error {worst_rot}");
        assert!(worst_q < 1e-9, "joint error {worst_q}");
    }

    #[test]
    fn generic_poses_have_eight_solutions() {
        let kin = Kinematics::ur5e();
        let q = [0.4, -1.2, 1.5, -1.0, 1.1, 0.6];
        let solutions = kin.inverse(&kin.forward(&q), 0.0).unwrap();
        assert_eq!(solutions.len(), 8);
    }

    #[test]
    fn inverse_nearest_returns_the_current_branch_and_unwraps() {
        let kin = Kinematics::ur5e();
        let mut rng = Rng(0x5EED_0002);
        for _ in 0..2000 {
            // Joints anywhere in +-2 pi: the answer must come back in the same turn.
            let q = rng.joints(TAU - 0.01);
            let pose = kin.forward(&q);
            let got = kin.inverse_nearest(&pose, &q).unwrap();
            let err = got
                .iter()
                .zip(&q)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(err < 1e-9, "q {q:?} got {got:?}");
            // From a nearby start the answer is at least as close as q itself (near a
            // singularity another branch can be closer still) and reaches the pose.
            let mut q_near = q;
            for v in &mut q_near {
                *v += 0.01;
            }
            let got = kin.inverse_nearest(&pose, &q_near).unwrap();
            let dist = |a: &Joints| -> f64 {
                a.iter()
                    .zip(&q_near)
                    .map(|(x, y)| (x - y) * (x - y))
                    .sum::<f64>()
                    .sqrt()
            };
            assert!(
                dist(&got) <= dist(&q) + 1e-12,
                "from a nearby start: q {q:?} got {got:?}"
            );
            let (dp, dr) = pose_error(&kin.forward(&got), &pose);
            assert!(dp < 1e-9 && dr < 1e-9);
        }
    }

    #[test]
    fn inverse_nearest_picks_another_branch_when_it_is_closer() {
        let kin = Kinematics::ur5e();
        let q = [0.4, -1.2, 1.5, -1.0, 1.1, 0.6];
        let pose = kin.forward(&q);
        for s in &kin.inverse(&pose, q[5]).unwrap() {
            let got = kin.inverse_nearest(&pose, s).unwrap();
            assert!(max_wrapped_diff(&got, s) < 1e-9);
        }
    }

    #[test]
    fn joint_limits_exclude_solutions() {
        let q = [0.4, -1.2, 1.5, -1.0, 1.1, 0.6];
        let pose = forward(&q);
        // Only the branch with q3 > 0 is allowed.
        let kin = Kinematics::ur5e()
            .with_joint_limits([-TAU, -TAU, 0.1, -TAU, -TAU, -TAU], [TAU; 6])
            .unwrap();
        let got = kin
            .inverse_nearest(&pose, &[0.0, -1.0, -1.5, 0.0, 0.0, 0.0])
            .unwrap();
        assert!(got[2] > 0.1);
        let (dp, dr) = pose_error(&kin.forward(&got), &pose);
        assert!(dp < 1e-9 && dr < 1e-9);
        // No solution has q1 in [2.5, 2.6] (mod 2 pi): a clear error, no panic.
        let kin = Kinematics::ur5e()
            .with_joint_limits(
                [2.5, -TAU, -TAU, -TAU, -TAU, -TAU],
                [2.6, TAU, TAU, TAU, TAU, TAU],
            )
            .unwrap();
        assert!(matches!(
            kin.inverse_nearest(&pose, &q),
            Err(Error::InvalidArgument(_))
        ));
        assert!(Kinematics::ur5e()
            .with_joint_limits([1.0; 6], [0.0; 6])
            .is_err());
    }

    #[test]
    fn wrist_singularity_keeps_the_current_q6() {
        let kin = Kinematics::ur5e();
        for q5 in [0.0, PI, -PI, 1e-13] {
            let q = [0.3, -1.0, 1.2, -0.5, q5, 0.8];
            let pose = kin.forward(&q);
            let solutions = kin.inverse(&pose, 0.8).unwrap();
            // On this shoulder branch the two wrist branches are the same joint values (q5 = 0
            // and q5 = pi are their own sign flips); the other shoulder branch is regular:
            // 2 + 4 solutions instead of 8.
            assert_eq!(solutions.len(), 6, "q5 = {q5}");
            let singular: Vec<_> = solutions
                .iter()
                .filter(|s| s[4].sin().abs() < 1e-9)
                .collect();
            assert_eq!(singular.len(), 2);
            for s in &solutions {
                let (dp, dr) = pose_error(&kin.forward(s), &pose);
                assert!(dp < 1e-9 && dr < 1e-9, "q5 = {q5}: {dp} {dr}");
            }
            assert!(singular.iter().all(|s| (s[5] - 0.8).abs() < 1e-15));
            // Whatever q6 the caller holds, the answer keeps it and still reaches the pose.
            let current = [0.3, -1.0, 1.2, -0.5, q5, -2.0];
            let got = kin.inverse_nearest(&pose, &current).unwrap();
            assert!((got[5] - -2.0).abs() < 1e-15, "{got:?}");
            let (dp, dr) = pose_error(&kin.forward(&got), &pose);
            assert!(dp < 1e-9 && dr < 1e-9);
            assert_eq!(got, kin.inverse_nearest(&pose, &current).unwrap());
        }
    }

    #[test]
    fn shoulder_singularity_is_deterministic() {
        // q2 = -pi/2, q3 = 0, q4 = pi/2 put the wrist centre exactly d4 from the base axis.
        let kin = Kinematics::ur5e();
        let q = [0.3, -FRAC_PI_2, 0.0, FRAC_PI_2, 1.0, 0.5];
        let pose = kin.forward(&q);
        let solutions = kin.inverse(&pose, q[5]).unwrap();
        // Both shoulder branches coincide: at most 4 distinct solutions.
        assert!(solutions.len() <= 4, "{}", solutions.len());
        for s in &solutions {
            let (dp, dr) = pose_error(&kin.forward(s), &pose);
            assert!(dp < 1e-9 && dr < 1e-9, "{dp} {dr}");
        }
        let got = kin.inverse_nearest(&pose, &q).unwrap();
        assert!(max_wrapped_diff(&got, &q) < 1e-5, "{got:?}");
        assert_eq!(got, kin.inverse_nearest(&pose, &q).unwrap());
    }

    #[test]
    fn elbow_singularity_stretched_arm() {
        let kin = Kinematics::ur5e();
        let q = [0.2, -0.7, 0.0, -1.3, 0.9, 0.1];
        let pose = kin.forward(&q);
        let solutions = kin.inverse(&pose, q[5]).unwrap();
        assert!(solutions.len() <= 4);
        let got = kin.inverse_nearest(&pose, &q).unwrap();
        let (dp, dr) = pose_error(&kin.forward(&got), &pose);
        assert!(dp < 1e-9 && dr < 1e-9);
        assert!(max_wrapped_diff(&got, &q) < 1e-5);
    }

    #[test]
    fn unreachable_and_non_finite_poses_are_errors() {
        let kin = Kinematics::ur5e();
        let far = Isometry3::translation(2.0, 0.0, 0.3);
        assert!(matches!(
            kin.inverse(&far, 0.0),
            Err(Error::InvalidArgument(_))
        ));
        // Wrist centre on the base axis (flange pointing down at x = y = 0).
        let on_axis = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 0.4),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI),
        );
        assert!(matches!(
            kin.inverse(&on_axis, 0.0),
            Err(Error::InvalidArgument(_))
        ));
        let nan = Isometry3::translation(f64::NAN, 0.0, 0.3);
        assert!(matches!(
            kin.inverse(&nan, 0.0),
            Err(Error::NonFinite { .. })
        ));
        let ok = kin.forward(&[0.1, -1.0, 1.0, -1.0, 1.0, 0.0]);
        assert!(matches!(
            kin.inverse(&ok, f64::INFINITY),
            Err(Error::NonFinite { .. })
        ));
        let bad_q = [0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0];
        assert!(matches!(
            kin.inverse_nearest(&ok, &bad_q),
            Err(Error::NonFinite { .. })
        ));
        let pose = Pose::new([0.3, f64::INFINITY, 0.2], [0.0, 0.0, 0.0]);
        assert!(matches!(pose.to_isometry(), Err(Error::NonFinite { .. })));
    }

    #[test]
    fn tcp_offset_round_trips() {
        let tcp = Isometry3::from_parts(
            Translation3::new(0.0, 0.01, 0.15),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.3),
        );
        let kin = Kinematics::ur5e().with_tcp(tcp).unwrap();
        let q = [0.5, -1.3, 1.1, -0.9, -1.2, 2.0];
        let pose = kin.forward(&q);
        let flange = kin.forward_flange(&q);
        let (dp, dr) = pose_error(&(flange * tcp), &pose);
        assert!(dp < 1e-15 && dr < 1e-12);
        let got = kin.inverse_nearest(&pose, &q).unwrap();
        assert!(max_wrapped_diff(&got, &q) < 1e-9);
    }

    #[test]
    fn rotvec_round_trips() {
        let mut rng = Rng(0x5EED_0003);
        for _ in 0..5000 {
            let axis = Vector3::new(
                rng.uniform(-1.0, 1.0),
                rng.uniform(-1.0, 1.0),
                rng.uniform(-1.0, 1.0),
            );
            if axis.norm() < 1e-3 {
                continue;
            }
            let angle = rng.uniform(0.0, PI - 1e-6);
            let rv = axis.normalize() * angle;
            let back = quaternion_to_rotvec(&rotvec_to_quaternion(&rv));
            assert!((back - rv).norm() < 1e-12, "{rv} -> {back}");
        }
        // Tiny angles keep their relative precision.
        let tiny = Vector3::new(1e-12, -2e-12, 3e-13);
        let back = quaternion_to_rotvec(&rotvec_to_quaternion(&tiny));
        assert!((back - tiny).norm() < 1e-24);
        assert_eq!(
            quaternion_to_rotvec(&UnitQuaternion::identity()),
            Vector3::zeros()
        );
        // Angles beyond pi come back as the equivalent rotation with angle <= pi.
        let big = Vector3::new(0.0, 0.0, 1.5 * PI);
        let back = quaternion_to_rotvec(&rotvec_to_quaternion(&big));
        assert!((back - Vector3::new(0.0, 0.0, -0.5 * PI)).norm() < 1e-12);
    }

    #[test]
    fn pose_conversions_round_trip() {
        let kin = Kinematics::ur5e();
        let q = [0.5, -1.3, 1.1, -0.9, -1.2, 2.0];
        let iso = kin.forward(&q);
        let pose = Pose::from_isometry(&iso);
        let again = Pose::from_array(&pose.to_array()).to_isometry().unwrap();
        let (dp, dr) = pose_error(&iso, &again);
        assert!(dp < 1e-15 && dr < 1e-12);
        let got = kin.inverse_nearest(&again, &q).unwrap();
        assert!(max_wrapped_diff(&got, &q) < 1e-9);
    }

    #[test]
    fn wrap_angle_range() {
        for a in [-10.0, -PI, -3.0, 0.0, 3.0, PI, 7.0, 1e6] {
            let w = wrap_angle(a);
            assert!(w > -PI && w <= PI, "{a} -> {w}");
            assert!(((a - w) / TAU - ((a - w) / TAU).round()).abs() < 1e-9);
        }
    }
}
