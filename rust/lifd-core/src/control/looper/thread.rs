//! The loop thread and the session set-up before it: recipes, program upload, the wait for
//! the program, and the per-tick read / compute / write / publish cycle.

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use super::core::{Core, Observation, Registers};
use super::{lock, HostClock, LoopConfig, Shared, TickRecord};
use crate::control::kinematics::{Joints, Kinematics, Pose};
use crate::control::protocol::ProtocolVersion;
use crate::control::recipe::{FieldType, Recipe, Value};
use crate::control::script::{self, MODE_HOLD};
use crate::control::session::{ReadOutcome, Session};
use crate::{InputError, Result, RobotError};

/// The output variables the loop reads, before the script's registers.
const OUTPUTS: [(&str, FieldType); 8] = [
    ("timestamp", FieldType::Double),
    ("actual_q", FieldType::Vector6d),
    ("actual_qd", FieldType::Vector6d),
    ("target_q", FieldType::Vector6d),
    ("actual_TCP_pose", FieldType::Vector6d),
    ("tcp_offset", FieldType::Vector6d),
    ("runtime_state", FieldType::Uint32),
    ("safety_status_bits", FieldType::Uint32),
];

/// Where each variable sits in the recipes, and the reusable value buffers.
#[derive(Debug)]
pub(super) struct Io {
    outputs: [usize; 8],
    script_state: usize,
    echo: usize,
    input: usize,
    gripper: Option<usize>,
    values: Vec<Value>,
    inputs: Vec<Value>,
}

impl Io {
    fn new(output: &Recipe, input: usize, cfg: &LoopConfig) -> Result<Self> {
        let mut outputs = [0; 8];
        for (slot, (name, ty)) in outputs.iter_mut().zip(OUTPUTS) {
            *slot = output.require(name, ty)?;
        }
        let [state, echo, _] = cfg.script.output_names();
        Ok(Self {
            outputs,
            script_state: output.require(&state, FieldType::Int32)?,
            echo: output.require(&echo, FieldType::Int32)?,
            input,
            gripper: match cfg.gripper_register {
                Some(r) => Some(output.require(&super::gripper_field(r), FieldType::Double)?),
                None => None,
            },
            values: output.zero_values(),
            inputs: {
                let mut v = vec![Value::Int32(0); 2];
                v.extend(std::iter::repeat_n(Value::Double(0.0), 10));
                v
            },
        })
    }

    fn f64_at(&self, i: usize) -> f64 {
        self.values
            .get(i)
            .and_then(Value::as_f64)
            .unwrap_or(f64::NAN)
    }

    fn v6_at(&self, i: usize) -> [f64; 6] {
        self.values
            .get(i)
            .and_then(Value::as_vector6d)
            .unwrap_or([f64::NAN; 6])
    }

    fn u32_at(&self, i: usize) -> u32 {
        self.values.get(i).and_then(Value::as_u32).unwrap_or(0)
    }

    fn i32_at(&self, i: usize) -> i32 {
        self.values.get(i).and_then(Value::as_i32).unwrap_or(0)
    }

    fn observe(&self, host_time: f64) -> Observation {
        let o = &self.outputs;
        Observation {
            controller_time: self.f64_at(o[0]),
            host_time,
            q: self.v6_at(o[1]),
            qd: self.v6_at(o[2]),
            target_q: self.v6_at(o[3]),
            tcp_pose: self.v6_at(o[4]),
            runtime_state: self.u32_at(o[6]),
            safety_bits: self.u32_at(o[7]),
            script_state: self.i32_at(self.script_state),
            echo_seq: self.i32_at(self.echo),
        }
    }

    /// The gripper opening of the newest package (NaN without a gripper register).
    pub(super) fn gripper(&self) -> f64 {
        self.gripper.map_or(f64::NAN, |i| self.f64_at(i))
    }

    fn tcp_offset(&self) -> [f64; 6] {
        self.v6_at(self.outputs[5])
    }

    fn send(&mut self, session: &mut Session, r: &Registers) -> Result<()> {
        let doubles = [
            r.q[0],
            r.q[1],
            r.q[2],
            r.q[3],
            r.q[4],
            r.q[5],
            r.t,
            r.lookahead,
            r.gain,
            r.deceleration,
        ];
        if let Some(v) = self.inputs.get_mut(0) {
            *v = Value::Int32(r.seq);
        }
        if let Some(v) = self.inputs.get_mut(1) {
            *v = Value::Int32(r.mode);
        }
        for (slot, d) in self.inputs.iter_mut().skip(2).zip(doubles) {
            *slot = Value::Double(d);
        }
        session.send_inputs(self.input, &self.inputs)
    }
}

fn hold(seq: i32, q: Joints, cfg: &LoopConfig) -> Registers {
    Registers {
        seq,
        mode: MODE_HOLD,
        q,
        t: 1.0 / cfg.frequency,
        lookahead: cfg.lookahead,
        gain: cfg.gain,
        deceleration: cfg.stop_deceleration,
    }
}

/// Opens the session, uploads the program and waits until it reports ready. Returns the
/// session, the recipe layout, the first observation with the program ready, the kinematics
/// with the controller's TCP offset, and the last sequence number sent.
pub(super) fn start_session(
    cfg: &LoopConfig,
    clock: &HostClock,
) -> Result<(Session, Io, Observation, Kinematics, i32)> {
    let timeout = Duration::from_secs_f64(cfg.connect_timeout);
    let mut session = Session::connect(&cfg.host, cfg.rtde_port, timeout)?;
    if session.protocol_version() == ProtocolVersion::V1 {
        // Protocol 1 streams at the controller's rate, whatever is asked for.
        let rate = session.controller_version().max_output_frequency();
        if (rate - cfg.frequency).abs() > 1e-9 {
            return Err(InputError::InvalidArgument(format!(
                "the controller speaks RTDE protocol 1 only, which streams at its own {rate} Hz; \
                 use frequency={rate}"
            ))
            .into());
        }
    }
    let mut names: Vec<String> = OUTPUTS.iter().map(|(n, _)| (*n).to_owned()).collect();
    names.extend(cfg.script.output_names());
    names.extend(cfg.gripper_register.map(super::gripper_field));
    let output = session.setup_outputs(&names, cfg.frequency)?.clone();
    let input = session.setup_inputs(&cfg.script.input_names())?;
    let mut io = Io::new(&output, input, cfg)?;
    session.start()?;

    let read = |session: &mut Session, io: &mut Io| -> Result<Observation> {
        let deadline = Instant::now() + timeout;
        match session.read_newest(deadline, &mut io.values)? {
            ReadOutcome::Data { .. } => Ok(io.observe(clock.now())),
            ReadOutcome::Timeout => Err(RobotError::Connection {
                addr: format!("{}:{}", cfg.host, cfg.rtde_port),
                message: format!("no RTDE output package within {timeout:?}"),
            }
            .into()),
        }
    };
    let first = read(&mut session, &mut io)?;
    let tcp = Pose::from_array(&io.tcp_offset()).to_isometry()?;
    let kinematics = Kinematics::ur5e()
        .with_tcp(tcp)?
        .with_joint_limits(cfg.limits.position_min, cfg.limits.position_max)?;
    super::targets::check_joints(&first.q, &cfg.limits, "the arm's measured joints")?;

    // Hold where the arm is, then start the program; keep the sequence moving meanwhile (the
    // program arms its watchdog as soon as it runs).
    let mut seq = first.echo_seq.wrapping_add(1000);
    io.send(&mut session, &hold(seq, first.q, cfg))?;
    let text = script::servo_program(&cfg.script)?;
    crate::control::session::upload_script(&cfg.host, cfg.script_port, &text, timeout)?;
    let start = Instant::now();
    loop {
        let obs = read(&mut session, &mut io)?;
        seq = seq.wrapping_add(1);
        io.send(&mut session, &hold(seq, first.q, cfg))?;
        if obs.runtime_state == 2 && obs.script_state >= 1 && obs.echo_seq != first.echo_seq {
            return Ok((session, io, obs, kinematics, seq));
        }
        if start.elapsed() > super::SCRIPT_START_TIMEOUT {
            let messages = session.messages().join("; ");
            return Err(RobotError::Fault(format!(
                "the lifd_servo program did not start within {:?} (runtime_state {}, script \
                 state {}); controller messages: [{messages}]",
                super::SCRIPT_START_TIMEOUT,
                obs.runtime_state,
                obs.script_state
            ))
            .into());
        }
    }
}

/// The record published for `obs` after `core` handled it.
pub(super) fn record(obs: &Observation, core: &Core, seq: i32, gripper: f64) -> TickRecord {
    TickRecord {
        controller_time: obs.controller_time,
        host_time: obs.host_time,
        clock_offset: core.clock_offset(),
        q: obs.q,
        qd: obs.qd,
        target_q: obs.target_q,
        tcp_pose: obs.tcp_pose,
        command: *core.command(),
        seq,
        mode: core.mode(),
        gripper,
    }
}

/// How long a read whose deadline already passed still waits for data: a deadline missed
/// while this thread was not running (a slow hand-over from `connect`, preemption) must look
/// at what arrived meanwhile, so that silence is judged by the socket, not by our lateness.
const LATE_READ_GRACE: Duration = Duration::from_micros(100);

/// Longest braking phase when closing [s].
const SHUTDOWN_BRAKE_LIMIT: Duration = Duration::from_secs(3);

/// The loop thread. Returns the session (for the pause and disconnect) unless it failed.
pub(super) fn run(
    mut session: Session,
    mut io: Io,
    shared: &Shared,
    clock: HostClock,
) -> Option<Session> {
    let mut inbox = Vec::with_capacity(super::COMMAND_CAPACITY);
    let mut shutdown: Option<Instant> = None;
    let mut deadline = lock(&shared.state).core.deadline();
    loop {
        if shutdown.is_none() && shared.stop.load(Ordering::Acquire) {
            lock(&shared.state).core.begin_shutdown();
            shutdown = Some(Instant::now());
        }
        if let Some(t0) = shutdown {
            let done = lock(&shared.state).core.shutdown_done();
            if done || t0.elapsed() > SHUTDOWN_BRAKE_LIMIT {
                break;
            }
        }
        let until = clock
            .instant(deadline)
            .max(Instant::now() + LATE_READ_GRACE);
        let outcome = session.read_newest(until, &mut io.values);
        let registers = match outcome {
            Ok(ReadOutcome::Data { skipped }) => {
                let obs = io.observe(clock.now());
                std::mem::swap(&mut *lock(&shared.commands), &mut inbox);
                let mut st = lock(&shared.state);
                if st.rearm_requested {
                    st.rearm_requested = false;
                    let result = st.core.rearm(&obs);
                    st.rearm_result = Some(result);
                }
                let r = st.core.on_package(&obs, skipped, &mut inbox, clock.now());
                inbox.clear();
                let rec = record(&obs, &st.core, r.seq, io.gripper());
                st.publish(&rec);
                st.last_obs = obs;
                deadline = st.core.deadline();
                Some(r)
            }
            Ok(ReadOutcome::Timeout) => {
                let mut st = lock(&shared.state);
                let r = st.core.on_silence(clock.now());
                deadline = st.core.deadline();
                r
            }
            Err(e) => {
                let mut st = lock(&shared.state);
                st.error = Some(e.to_string());
                st.alive = false;
                return None;
            }
        };
        if let Some(r) = registers {
            if let Err(e) = io.send(&mut session, &r) {
                let mut st = lock(&shared.state);
                st.error = Some(e.to_string());
                st.alive = false;
                return None;
            }
        }
    }
    // Braked (or faulted): let the program stop the arm for good.
    let mut st = lock(&shared.state);
    let last = st.core.stop_registers(clock.now());
    st.alive = false;
    drop(st);
    let _ = io.send(&mut session, &last);
    Some(session)
}
