//! UR5e kinematics for Python: the analytic forward and nearest-solution inverse kinematics of
//! the Rust control loop; the simulated UR5e (`lifd.sim.robot.Kinematics.inverse`) uses the same
//! solver. The tabletop worlds solve differential IK on their MuJoCo model instead
//! (`lifd.envs.ur5e.ik`): it drives the gripper site of the simulated body itself.

use lifd_core::control::kinematics::{self, Pose};
use lifd_core::InputError;
use pyo3::prelude::*;

use crate::errors::raise;

fn finite(name: &str, values: &[f64; 6]) -> PyResult<()> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => raise(Err(InputError::NonFinite {
            name: name.into(),
            location: format!("element {i}"),
        }
        .into())),
    }
}

/// UR5e base-to-flange pose at joint positions q (UR's DH parameters, no TCP offset).
///
/// Args:
///     q: 6 joint positions in radians (RTDE order).
///
/// Returns:
///     The pose as [x, y, z, rx, ry, rz] (metres, rotation vector), RTDE's TCP layout.
///
/// Raises:
///     NonFiniteError: q holds NaN or inf.
#[pyfunction]
fn ur5e_forward(q: [f64; 6]) -> PyResult<[f64; 6]> {
    finite("q", &q)?;
    Ok(Pose::from_isometry(&kinematics::forward(&q)).to_array())
}

/// UR5e inverse kinematics: the solution for a flange pose nearest the current joints.
///
/// Args:
///     pose: [x, y, z, rx, ry, rz] base-to-flange pose (metres, rotation vector).
///     q_current: 6 current joint positions; every joint of the answer is the 2 pi turn of its
///         solution nearest this, within +-2 pi.
///
/// Returns:
///     6 joint positions in radians.
///
/// Raises:
///     NonFiniteError: NaN or inf in pose or q_current.
///     InvalidInputError: the pose is out of reach.
#[pyfunction]
fn ur5e_inverse_nearest(pose: [f64; 6], q_current: [f64; 6]) -> PyResult<[f64; 6]> {
    finite("q_current", &q_current)?;
    let iso = raise(Pose::from_array(&pose).to_isometry())?;
    raise(kinematics::inverse_nearest(&iso, &q_current))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(ur5e_forward, m)?)?;
    m.add_function(wrap_pyfunction!(ur5e_inverse_nearest, m)?)?;
    Ok(())
}
