//! The real-time UR5e control loop for Python (use lifd.control.robot.UR5eController): a
//! handle on the Rust loop thread. Blocking calls (connect, rearm, close) release the GIL; the
//! loop itself never takes it. Errors go through the one table in `errors.rs`: connection
//! trouble raises `lifd.errors.RobotConnectionError`, faults and a closed loop
//! `RobotFaultError`, bad input the `InvalidInputError` family.

use std::collections::HashMap;

use lifd_core::control::kinematics::{Joints, Kinematics, Pose};
use lifd_core::control::looper::targets::{self, TargetFrame, Workspace};
use lifd_core::control::looper::{LoopConfig, RobotLoop, TickRecord};
use lifd_core::control::script::ScriptConfig;
use lifd_core::control::trajectory::JointLimits;
use pyo3::prelude::*;

use crate::errors::raise;

fn frame_of(name: &str) -> PyResult<TargetFrame> {
    raise(TargetFrame::parse(name))
}

/// The native control loop (use lifd.control.robot.UR5eController).
///
/// Connects to the controller at host, sets up RTDE at `frequency` Hz, uploads the lifd_servo
/// program and starts the loop thread. Limits are per joint (rad, rad/s, rad/s^2, rad/s^3);
/// the workspace box is in metres, base frame. `rt_priority` (1..=99) runs the loop thread
/// under SCHED_FIFO; a refused priority raises RobotConnectionError naming CAP_SYS_NICE.
/// `gripper_register` (0..=47) adds that output double register to the recipe and publishes
/// it as the state's "gripper" (NaN without one).
#[pyclass(name = "RobotLoop", module = "lifd._core", frozen)]
pub struct PyRobotLoop {
    inner: RobotLoop,
}

#[pymethods]
impl PyRobotLoop {
    #[new]
    #[pyo3(signature = (
        host, frequency, position_min, position_max, velocity, acceleration, jerk,
        workspace_min, workspace_max, *, rtde_port = 30004, script_port = 30003,
        dashboard_port = 29999, command_timeout = 1.0, lookahead = 0.1, gain = 300.0,
        stop_deceleration = 4.0, register_base = 24, watchdog_hz = 10.0, connect_timeout = 3.0,
        silence_hold = 1.5, silence_fault = 3.0, rt_priority = None, gripper_register = None
    ))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        host: String,
        frequency: f64,
        position_min: Joints,
        position_max: Joints,
        velocity: Joints,
        acceleration: Joints,
        jerk: Joints,
        workspace_min: [f64; 3],
        workspace_max: [f64; 3],
        rtde_port: u16,
        script_port: u16,
        dashboard_port: u16,
        command_timeout: f64,
        lookahead: f64,
        gain: f64,
        stop_deceleration: f64,
        register_base: u8,
        watchdog_hz: f64,
        connect_timeout: f64,
        silence_hold: f64,
        silence_fault: f64,
        rt_priority: Option<i32>,
        gripper_register: Option<u8>,
    ) -> PyResult<Self> {
        let cfg = LoopConfig {
            host,
            rtde_port,
            script_port,
            dashboard_port,
            frequency,
            limits: JointLimits {
                position_min,
                position_max,
                velocity,
                acceleration,
                jerk,
            },
            workspace: Workspace {
                min: workspace_min,
                max: workspace_max,
            },
            command_timeout,
            lookahead,
            gain,
            stop_deceleration,
            script: ScriptConfig {
                base: register_base,
                watchdog_hz,
                max_speed: 20.0,
            },
            connect_timeout,
            silence_hold,
            silence_fault,
            rt_priority,
            gripper_register,
        };
        raise(cfg.validate())?;
        let now: f64 = py.import("time")?.call_method0("monotonic")?.extract()?;
        let inner = py.detach(|| raise(RobotLoop::connect(cfg, now)))?;
        Ok(Self { inner })
    }

    /// Replace the plan from now by one segment to target lasting duration seconds (longer
    /// when the speed limits need it). frame: "tcp" (x, y, z m, rotation vector rad) or
    /// "joint" (rad).
    #[pyo3(signature = (target, duration, frame = "tcp"))]
    fn servo(&self, target: [f64; 6], duration: f64, frame: &str) -> PyResult<()> {
        let frame = frame_of(frame)?;
        raise(self.inner.servo(&target, frame, duration))
    }

    /// Reach target at host monotonic time t (time.monotonic() seconds); a time not in the
    /// future is ignored.
    #[pyo3(signature = (target, t, frame = "tcp"))]
    fn schedule_waypoint(&self, target: [f64; 6], t: f64, frame: &str) -> PyResult<()> {
        let frame = frame_of(frame)?;
        raise(self.inner.schedule_waypoint(&target, frame, t))
    }

    /// Decelerate within the limits and hold; the plan is dropped.
    fn stop_motion(&self) -> PyResult<()> {
        raise(self.inner.stop_motion())
    }

    /// The joints a target converts to (checks included), without moving.
    #[pyo3(signature = (target, frame = "tcp"))]
    fn resolve(&self, target: [f64; 6], frame: &str) -> PyResult<[f64; 6]> {
        let frame = frame_of(frame)?;
        raise(self.inner.resolve(&target, frame))
    }

    /// The newest tick as a dict (see UR5eController.state).
    fn state(&self) -> HashMap<&'static str, Vec<f64>> {
        record_dict(&self.inner.state())
    }

    /// The loop's mode: running, braking, hold, fault or shutting_down.
    fn mode(&self) -> &'static str {
        self.inner.state().mode.name()
    }

    /// Up to the last n ticks, oldest first: a dict of flat lists (6 values per tick for the
    /// vector fields).
    fn history(&self, n: usize) -> HashMap<&'static str, Vec<f64>> {
        let ticks = self.inner.history(n);
        let mut out: HashMap<&'static str, Vec<f64>> = HashMap::new();
        for t in &ticks {
            for (k, v) in record_dict(t) {
                out.entry(k).or_default().extend(v);
            }
        }
        out
    }

    /// Timing statistics (see UR5eController.stats).
    fn stats(&self) -> HashMap<&'static str, f64> {
        let s = self.inner.stats();
        HashMap::from([
            ("period_p50", s.period_p50),
            ("period_p99", s.period_p99),
            ("period_max", s.period_max),
            ("command_latency_p50", s.command_latency_p50),
            ("command_latency_p99", s.command_latency_p99),
            ("ticks", s.ticks as f64),
            ("deadline_misses", s.deadline_misses as f64),
            ("skipped_packages", s.skipped_packages as f64),
            ("lost_echoes", s.lost_echoes as f64),
            ("ignored_waypoints", s.ignored_waypoints as f64),
            ("watchdog_stops", s.watchdog_stops as f64),
            ("stream_holds", s.stream_holds as f64),
            ("last_hold_gap", s.last_hold_gap),
            ("last_fault_gap", s.last_fault_gap),
        ])
    }

    /// The fault in force (text), or None; a dead connection is reported too.
    fn fault(&self) -> Option<String> {
        match self.inner.fault() {
            (_, Some(e)) => Some(format!("connection lost: {e}")),
            (Some(f), None) => Some(f.to_string()),
            (None, None) => None,
        }
    }

    /// Host monotonic seconds on the loop's clock.
    fn now(&self) -> f64 {
        self.inner.now()
    }

    /// The controller's TCP offset on the flange (x, y, z, rx, ry, rz), used for "tcp" targets.
    fn tcp_offset(&self) -> [f64; 6] {
        Pose::from_isometry(self.inner.kinematics().tcp()).to_array()
    }

    /// Clear a fault once the robot is ready again (resumes or restarts the program).
    #[pyo3(signature = (timeout = 5.0))]
    fn rearm(&self, py: Python<'_>, timeout: f64) -> PyResult<()> {
        py.detach(|| raise(self.inner.rearm(timeout)))
    }

    /// Brake, stop the program, pause the stream and disconnect (idempotent).
    fn close(&self, py: Python<'_>) -> PyResult<()> {
        py.detach(|| raise(self.inner.close()))
    }

    /// Whether close() ran.
    fn closed(&self) -> bool {
        self.inner.is_closed()
    }
}

fn record_dict(t: &TickRecord) -> HashMap<&'static str, Vec<f64>> {
    HashMap::from([
        ("controller_time", vec![t.controller_time]),
        ("host_time", vec![t.host_time]),
        ("clock_offset", vec![t.clock_offset]),
        ("q", t.q.to_vec()),
        ("qd", t.qd.to_vec()),
        ("target_q", t.target_q.to_vec()),
        ("tcp_pose", t.tcp_pose.to_vec()),
        ("commanded_q", t.command.q.to_vec()),
        ("commanded_qd", t.command.qd.to_vec()),
        ("commanded_qdd", t.command.qdd.to_vec()),
        ("seq", vec![f64::from(t.seq)]),
        ("gripper", vec![t.gripper]),
    ])
}

/// Check a target and convert it to UR5e joints without a robot: the same checks as
/// RobotLoop.servo (finite, workspace box, IK nearest q_seed within the position limits).
///
/// Args:
///     target: 6 values; frame "tcp" (x, y, z m, rotation vector rad) or "joint" (rad).
///     q_seed: joints the IK solution is chosen nearest to.
///     tcp_offset: flange-to-TCP pose (x, y, z, rx, ry, rz).
///
/// Returns:
///     6 joint positions, rad.
#[pyfunction]
#[pyo3(signature = (
    target, frame, q_seed, tcp_offset, position_min, position_max, workspace_min, workspace_max
))]
#[allow(clippy::too_many_arguments)]
fn ur5e_resolve_target(
    target: [f64; 6],
    frame: &str,
    q_seed: Joints,
    tcp_offset: [f64; 6],
    position_min: Joints,
    position_max: Joints,
    workspace_min: [f64; 3],
    workspace_max: [f64; 3],
) -> PyResult<[f64; 6]> {
    let frame = frame_of(frame)?;
    let limits = JointLimits {
        position_min,
        position_max,
        ..JointLimits::ur5e()
    };
    raise(limits.validate())?;
    let workspace = Workspace {
        min: workspace_min,
        max: workspace_max,
    };
    raise(workspace.validate())?;
    let tcp = raise(Pose::from_array(&tcp_offset).to_isometry())?;
    let kin = raise(
        Kinematics::ur5e()
            .with_tcp(tcp)
            .and_then(|k| k.with_joint_limits(position_min, position_max)),
    )?;
    raise(targets::resolve(
        &target, frame, &q_seed, &kin, &limits, &workspace,
    ))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyRobotLoop>()?;
    m.add_function(wrap_pyfunction!(ur5e_resolve_target, m)?)?;
    Ok(())
}
