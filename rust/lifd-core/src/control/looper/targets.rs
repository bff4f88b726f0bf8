//! Checking and converting targets before they reach the loop: finite values, the frame (joint
//! positions or a TCP pose), inverse kinematics nearest the current joints, joint limits and
//! the Cartesian workspace box. A target that fails any check is refused with an error naming
//! the problem, and nothing moves.

use crate::control::kinematics::{Joints, Kinematics, Pose};
use crate::control::trajectory::JointLimits;
use crate::{Error, InputError, Result};

/// What a 6-vector target means.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TargetFrame {
    /// Joint positions, rad (RTDE order).
    Joint,
    /// A base-frame TCP pose: x, y, z [m] and a rotation vector rx, ry, rz [rad].
    Tcp,
}

impl TargetFrame {
    /// `"joint"` or `"tcp"`.
    ///
    /// # Errors
    /// [`InputError::InvalidArgument`] for any other name.
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "joint" => Ok(Self::Joint),
            "tcp" => Ok(Self::Tcp),
            other => Err(InputError::InvalidArgument(format!(
                "frame must be \"tcp\" or \"joint\", got {other:?}"
            ))
            .into()),
        }
    }
}

/// An axis-aligned box the TCP position must stay in (base frame, metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Workspace {
    /// Lower corner (x, y, z).
    pub min: [f64; 3],
    /// Upper corner (x, y, z).
    pub max: [f64; 3],
}

impl Workspace {
    /// The default box: x and y within +-0.9 m of the base axis, z from -0.1 m to 1.1 m (the
    /// whole reach of a `UR5e`, 0.85 m, with its flange and a short tool).
    pub const DEFAULT: Self = Self {
        min: [-0.9, -0.9, -0.1],
        max: [0.9, 0.9, 1.1],
    };

    /// Checks that the bounds are finite and each minimum is below its maximum.
    ///
    /// # Errors
    /// [`InputError::NonFinite`] / [`InputError::InvalidArgument`] naming the axis.
    pub fn validate(&self) -> Result<()> {
        for (i, axis) in ["x", "y", "z"].iter().enumerate() {
            let (lo, hi) = (self.min[i], self.max[i]);
            if !(lo.is_finite() && hi.is_finite()) {
                return Err(InputError::NonFinite {
                    name: "workspace".into(),
                    location: format!("axis {axis}"),
                }
                .into());
            }
            if lo >= hi {
                return Err(InputError::InvalidArgument(format!(
                    "workspace {axis}: minimum {lo} m is not below maximum {hi} m"
                ))
                .into());
            }
        }
        Ok(())
    }

    /// Whether `p` lies in the box grown by `margin` metres on every side.
    #[must_use]
    pub fn contains(&self, p: &[f64; 3], margin: f64) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] - margin && p[i] <= self.max[i] + margin)
    }

    /// [`InputError::InvalidArgument`] unless `p` lies in the box; `what` names the point.
    ///
    /// # Errors
    /// As described.
    pub fn check(&self, p: &[f64; 3], what: &str) -> Result<()> {
        if self.contains(p, 0.0) {
            return Ok(());
        }
        Err(InputError::InvalidArgument(format!(
            "{what} at ({:.4}, {:.4}, {:.4}) m is outside the workspace box x [{}, {}], \
             y [{}, {}], z [{}, {}] m",
            p[0],
            p[1],
            p[2],
            self.min[0],
            self.max[0],
            self.min[1],
            self.max[1],
            self.min[2],
            self.max[2]
        ))
        .into())
    }
}

/// Checks that joint positions are finite and inside the position limits.
///
/// # Errors
/// [`InputError::NonFinite`] or [`InputError::InvalidArgument`] naming the joint.
pub fn check_joints(q: &Joints, limits: &JointLimits, what: &str) -> Result<()> {
    if let Some(i) = q.iter().position(|v| !v.is_finite()) {
        return Err(InputError::NonFinite {
            name: what.into(),
            location: format!("element {i}"),
        }
        .into());
    }
    match (0..6).find(|&i| q[i] < limits.position_min[i] || q[i] > limits.position_max[i]) {
        Some(i) => Err(InputError::InvalidArgument(format!(
            "{what}: joint {i} at {} rad is outside its limits [{}, {}]",
            q[i], limits.position_min[i], limits.position_max[i]
        ))
        .into()),
        None => Ok(()),
    }
}

/// The TCP position at joints `q`.
#[must_use]
pub fn tcp_position(kin: &Kinematics, q: &Joints) -> [f64; 3] {
    let t = kin.forward(q).translation.vector;
    [t.x, t.y, t.z]
}

/// Turns a target into joint positions, checking everything: finite values; for a TCP pose
/// the workspace box and inverse kinematics (the solution nearest `seed`, within the joint
/// limits); for joints the limits and the workspace box of the TCP they put.
///
/// # Errors
/// [`InputError::NonFinite`] for NaN or inf, [`InputError::InvalidArgument`] for a pose out of
/// reach or out of the box, or joints out of limits.
pub fn resolve(
    target: &[f64; 6],
    frame: TargetFrame,
    seed: &Joints,
    kin: &Kinematics,
    limits: &JointLimits,
    workspace: &Workspace,
) -> Result<Joints> {
    if let Some(i) = target.iter().position(|v| !v.is_finite()) {
        return Err(InputError::NonFinite {
            name: "target".into(),
            location: format!("element {i}"),
        }
        .into());
    }
    match frame {
        TargetFrame::Tcp => {
            let p = [target[0], target[1], target[2]];
            workspace.check(&p, "target TCP position")?;
            let iso = Pose::from_array(target).to_isometry()?;
            let q = kin.inverse_nearest(&iso, seed).map_err(|e| {
                Error::Input(InputError::InvalidArgument(format!(
                    "target TCP pose {target:?} is unreachable by the UR5e: {e}"
                )))
            })?;
            check_joints(&q, limits, "joints of the target TCP pose")?;
            Ok(q)
        }
        TargetFrame::Joint => {
            check_joints(target, limits, "target")?;
            workspace.check(&tcp_position(kin, target), "TCP of the target joints")?;
            Ok(*target)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::kinematics::Pose;

    const HOME: Joints = [0.0, -1.2, 1.4, -1.8, -1.5, 0.3];

    fn setup() -> (Kinematics, JointLimits, Workspace) {
        (Kinematics::ur5e(), JointLimits::ur5e(), Workspace::DEFAULT)
    }

    #[test]
    fn tcp_target_round_trips_through_ik() {
        let (kin, lim, ws) = setup();
        let pose = Pose::from_isometry(&kin.forward(&HOME)).to_array();
        let q = resolve(&pose, TargetFrame::Tcp, &HOME, &kin, &lim, &ws).expect("reachable");
        for (a, b) in q.iter().zip(&HOME) {
            assert!((a - b).abs() < 1e-9, "{q:?} vs {HOME:?}");
        }
    }

    #[test]
    fn nan_unreachable_and_out_of_box_targets_are_refused() {
        let (kin, lim, ws) = setup();
        let mut pose = Pose::from_isometry(&kin.forward(&HOME)).to_array();
        pose[3] = f64::NAN;
        let e = resolve(&pose, TargetFrame::Tcp, &HOME, &kin, &lim, &ws).unwrap_err();
        assert!(
            matches!(e, Error::Input(InputError::NonFinite { .. })),
            "{e}"
        );
        // Inside the box but beyond the 0.85 m reach.
        let far = [0.85, 0.0, 0.85, 0.0, 3.1, 0.0];
        let e = resolve(&far, TargetFrame::Tcp, &HOME, &kin, &lim, &ws).unwrap_err();
        assert!(e.to_string().contains("unreachable"), "{e}");
        let low = [0.3, 0.0, -0.5, 0.0, 3.1, 0.0];
        let e = resolve(&low, TargetFrame::Tcp, &HOME, &kin, &lim, &ws).unwrap_err();
        assert!(e.to_string().contains("workspace"), "{e}");
        let mut q = HOME;
        q[2] = 7.0;
        let e = resolve(&q, TargetFrame::Joint, &HOME, &kin, &lim, &ws).unwrap_err();
        assert!(e.to_string().contains("joint 2"), "{e}");
    }

    #[test]
    fn joint_target_outside_the_box_is_refused() {
        let (kin, lim, _) = setup();
        let small = Workspace {
            min: [-0.1, -0.1, 0.0],
            max: [0.1, 0.1, 0.2],
        };
        let e = resolve(&HOME, TargetFrame::Joint, &HOME, &kin, &lim, &small).unwrap_err();
        assert!(e.to_string().contains("workspace box"), "{e}");
        assert!(TargetFrame::parse("base").is_err());
        assert!(Workspace {
            min: [0.0; 3],
            max: [0.0; 3]
        }
        .validate()
        .is_err());
    }
}
