//! RTDE's Cartesian pose (position + rotation vector) and its conversions to and from
//! rigid transforms.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use crate::{InputError, Result};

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
    /// [`InputError::NonFinite`] for a non-finite component.
    pub fn to_isometry(&self) -> Result<Isometry3<f64>> {
        let values = self.to_array();
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(InputError::NonFinite {
                name: "pose".into(),
                location: format!("component {i} of [x, y, z, rx, ry, rz]"),
            }
            .into());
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
