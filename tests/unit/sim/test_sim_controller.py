"""The simulated UR5e without sockets: kinematics, servoj filter, moves, programs, controller."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("mujoco")

from lifd.control.rtde_wire import OUTPUT_VARIABLES
from lifd.envs.ur5e import model as ur5e
from lifd.sim import programs as sp
from lifd.sim import robot as sr
from lifd.sim.controller import Controller, ControllerConfig
from lifd.sim.programs import ScriptAssembler
from lifd.sim.state import CB3, OUTPUT_GETTERS, InputState, RuntimeState

RNG = np.random.default_rng(20261214)
DT = 0.0005


# --- kinematics ---------------------------------------------------------------------------------


def test_the_python_chain_equals_the_rust_forward_kinematics():
    """The one Python FK (`model.dh_chain`) against the Rust solver's, an independent code."""
    from lifd import _core

    for q in RNG.uniform(-2 * np.pi, 2 * np.pi, (50, 6)):
        rots, poss = ur5e.dh_chain(q.tolist())
        flange = ur5e.ur_pose_to_matrix(_core.ur5e_forward(q.tolist()))
        np.testing.assert_allclose(np.array(rots[6]), flange[:3, :3], atol=1e-12)
        np.testing.assert_allclose(np.array(poss[6]), flange[:3, 3], atol=1e-12)
        assert ur5e.dh_frames(q).shape == (7, 4, 4)


def test_tcp_pose_equals_model_forward_kinematics():
    offset = (0.01, -0.02, 0.15, 0.1, -0.2, 0.3)
    kin = sr.Kinematics(offset)
    for q in RNG.uniform(-3, 3, (50, 6)):
        ref = ur5e.matrix_to_ur_pose(ur5e.dh_forward(q, offset))
        np.testing.assert_allclose(kin.pose(q), ref, atol=1e-12)
    rv = np.array([0.3, -2.0, 1.1])
    np.testing.assert_allclose(
        sr.rotvec_to_matrix(rv), ur5e.ur_pose_to_matrix([0, 0, 0, *rv])[:3, :3], atol=1e-12
    )


def test_inverse_kinematics_round_trip_and_unreachable():
    kin = sr.Kinematics((0, 0, 0.12, 0, 0, 0))
    for q in RNG.uniform(-3, 3, (40, 6)):
        pose = kin.pose(q)
        sol = kin.inverse(pose, q + RNG.normal(0, 0.05, 6))
        assert sol is not None
        np.testing.assert_allclose(kin.pose(sol), pose, atol=1e-9)
    assert kin.inverse([3.0, 0.0, 0.0, 0.0, 0.0, 0.0], ur5e.HOME_Q) is None


def test_twist_matches_finite_differences():
    kin = sr.Kinematics((0, 0, 0.12, 0, 0, 0))
    q = RNG.uniform(-2, 2, 6)
    qd = RNG.uniform(-1, 1, 6)
    rots, poss, _, pos = kin.tcp(q)
    v = kin.twist(rots, poss, pos, qd, 6)
    h = 1e-7
    fd = (np.array(kin.tcp(q + h * qd)[3]) - np.array(kin.tcp(q - h * qd)[3])) / (2 * h)
    np.testing.assert_allclose(v[:3], fd, atol=1e-6)


# --- servoj filter -------------------------------------------------------------------------------


def test_servo_bandwidth_clamps():
    assert sr.servo_bandwidth(0.1, 2000) == pytest.approx(20.0)
    assert sr.servo_bandwidth(0.1, 300) == pytest.approx(math.sqrt(300))
    assert sr.servo_bandwidth(0.001, 1e6) == pytest.approx(math.sqrt(2000))  # both clamp
    assert sr.servo_bandwidth(0.001, 5000) == pytest.approx(math.sqrt(2000))
    assert sr.servo_bandwidth(0.01, 1999.0) == pytest.approx(math.sqrt(1999.0))
    assert sr.servo_bandwidth(10.0, 1.0) == pytest.approx(10.0)  # sqrt(100) < 2 / 0.2


@pytest.mark.parametrize(("lookahead", "gain"), [(0.03, 2000.0), (0.1, 2000.0), (0.2, 300.0)])
def test_ramp_is_followed_with_lookahead_lag(lookahead, gain):
    f = sr.ServojFilter(np.zeros(6))
    speed = 0.4
    for k in range(8000):  # 4 s, a new target every 2 ms
        if k % 4 == 0:
            f.command(np.full(6, speed * (k * DT + 0.002)), 0.002)
        f.step(DT, lookahead, gain)
    lag = (speed * 8000 * DT - f.r[0]) / speed
    # a critically damped follower lags a ramp by 2 / w; w = 2 / lookahead unless the gain
    # is the tighter bound (at 0.03 s: sqrt(2000) = 44.7 rad/s, a 45 ms lag)
    expected = 2.0 / sr.servo_bandwidth(lookahead, gain)
    assert lag == pytest.approx(expected, abs=0.003)
    assert expected == pytest.approx(lookahead if lookahead >= 0.1 else 0.0447, abs=0.001)
    assert f.rd[0] == pytest.approx(speed, rel=1e-6)


def test_step_target_respects_clamps_and_settles():
    f = sr.ServojFilter(np.zeros(6), vmax=[1.0] * 6, amax=5.0)
    f.command([1.0, -1.0, 0.5, 0, 0, 0], 0.0)
    peak_v = peak_a = 0.0
    for _ in range(20000):
        f.step(DT, 0.05, 2000.0)
        peak_v = max(peak_v, max(abs(v) for v in f.rd))
        peak_a = max(peak_a, max(abs(a) for a in f.rdd))
    assert peak_v <= 1.0 + 1e-12
    assert peak_a <= 5.0 + 1e-9
    np.testing.assert_allclose(f.r[:3], [1.0, -1.0, 0.5], atol=1e-6)


def test_brake_stops_at_the_deceleration():
    f = sr.ServojFilter(np.zeros(6))
    f.reset(np.zeros(6), qd=[1.0, -0.5, 0, 0, 0, 0])
    n = 0
    while not f.brake(DT, 2.0):
        n += 1
    assert n * DT == pytest.approx(0.5, abs=2 * DT)
    assert f.r[0] == pytest.approx(0.25, abs=1e-3)  # v^2 / 2a
    assert f.target == f.r


def test_joint_move_is_synchronised_trapezoid():
    start = np.zeros(6)
    goal = np.array([1.0, -0.5, 0.25, 0, 0, 0])
    mv = sr.JointMove(start, goal, speed=1.05, accel=1.4)
    assert mv.duration == pytest.approx(1.0 / 1.05 + 1.05 / 1.4)
    ts = np.arange(0.0, mv.duration + 0.01, 0.001)
    samples = [mv.sample(t) for t in ts]
    qs = np.array([s[0] for s in samples])
    qds = np.array([s[1] for s in samples])
    assert np.abs(qds[:, 0]).max() <= 1.05 + 1e-12
    np.testing.assert_allclose(qs[-1], goal)
    np.testing.assert_allclose(qs[:, 1], -0.5 * qs[:, 0], atol=1e-12)  # same profile
    short = sr.JointMove(start, np.full(6, 0.1), speed=3.0, accel=1.0)
    assert short.duration == pytest.approx(2 * math.sqrt(0.1))


# --- the controller ------------------------------------------------------------------------------


def test_clock_is_deterministic_and_outputs_complete():
    c = Controller(ControllerConfig(realtime=False))
    snap = c.run_ticks(250)
    assert snap.timestamp == 100.0 + 250 * 0.002
    assert snap.tick == 250
    assert set(OUTPUT_GETTERS) == set(OUTPUT_VARIABLES)
    np.testing.assert_allclose(snap.actual_q, ur5e.HOME_Q)
    ref = ur5e.matrix_to_ur_pose(ur5e.dh_forward(ur5e.HOME_Q, c.kinematics.tcp_offset))
    np.testing.assert_allclose(snap.tcp_pose, ref, atol=1e-12)
    assert snap.robot_mode == 7
    assert snap.safety_mode == 1
    assert snap.safety_status_bits == 1
    cb3 = Controller(ControllerConfig(series=CB3))
    assert cb3.substeps == 16
    assert cb3.run_ticks(10).timestamp == pytest.approx(100.08, abs=1e-12)


def test_masked_digital_outputs():
    s = InputState()
    s.apply([("standard_digital_output_mask", 0b101), ("standard_digital_output", 0xFF)], 0.0)
    assert s.digital_out == 0b101
    s.apply([("standard_digital_output_mask", 0b001), ("standard_digital_output", 0)], 0.0)
    assert s.digital_out == 0b100
    s.apply([("tool_digital_output_mask", 3), ("tool_digital_output", 2)], 0.0)
    assert s.digital_out == 0b100 | (2 << 16)
    s.apply([("input_bit_register_64", True), ("input_bit_registers0_to_31", 5)], 0.0)
    assert s.in_bits == (1 << 64) | 5


def _lifd(c: Controller, seq: int, mode: int, q, t=0.002, la=0.1, gain=300.0, decel=4.0):
    items = [("input_int_register_24", seq), ("input_int_register_25", mode)]
    items += [(f"input_double_register_{24 + i}", float(v)) for i, v in enumerate(q)]
    items += [
        ("input_double_register_30", t),
        ("input_double_register_31", la),
        ("input_double_register_32", gain),
        ("input_double_register_33", decel),
    ]
    c.write_inputs(items)


LIFD_SCRIPT = (
    "# lifd_servo v1 base=24 max_speed=20\ndef lifd_servo():\n"
    '  rtde_set_watchdog("input_int_register_24", 20, "stop")\nend\n'
)


def test_lifd_servo_echo_rejection_and_watchdog():
    c = Controller()
    prog, name = sp.program_for_script(LIFD_SCRIPT)
    assert isinstance(prog, sp.LifdServo)
    assert prog.watchdog_hz == 20.0
    assert name == "lifd_servo"
    c.submit(lambda ctl: ctl.load_program(prog, name))
    q = list(ur5e.HOME_Q)
    for k in range(1, 301):
        q[0] = 0.3 * k / 300
        _lifd(c, k, 1, q)
        snap = c.run_ticks(1)
        assert snap.out_int[25] == k  # consumed at the next tick
        assert snap.out_double[24] == snap.timestamp
    assert snap.out_int[24] == sp.LIFD_SERVOING
    assert snap.runtime_state == RuntimeState.PLAYING
    _lifd(c, 301, 1, [*q[:5], q[5] + 1.0])  # 1 rad in 2 ms = 500 rad/s: refused
    assert c.run_ticks(1).out_int[24] == sp.LIFD_ERR_STEP
    _lifd(c, 302, 1, [math.nan] * 6)
    assert c.run_ticks(1).out_int[24] == sp.LIFD_ERR_NONFINITE
    _lifd(c, 303, 2, q, decel=8.0)
    assert c.run_ticks(1).out_int[24] == sp.LIFD_STOPPING
    for k in range(304, 504):  # keep the sequence going (hold) while the arm brakes
        _lifd(c, k, 0, q)
        snap = c.run_ticks(1)
    assert snap.out_int[24] == sp.LIFD_READY
    assert max(abs(v) for v in snap.actual_qd) == 0.0
    # seq frozen: the 20 Hz watchdog stops the program within 50 ms + one tick
    for _ in range(26):
        snap = c.run_ticks(1)
    assert snap.runtime_state == RuntimeState.STOPPED
    assert snap.out_int[24] == 0
    assert "watchdog" in " ".join(c.messages)


def test_ur_rtde_handshake():
    c = Controller()
    prog, name = sp.program_for_script("def rtde_control():\n  global reg_offset_int = 0\nend\n")
    assert isinstance(prog, sp.UrRtdeControl)
    assert prog.offset == 0
    c.submit(lambda ctl: ctl.load_program(prog, name))
    assert c.run_ticks(1).out_int[0] == sp.UR_RTDE_READY
    goal = np.add(ur5e.HOME_Q, [0.2, -0.1, 0.1, 0, 0, 0.3])
    items = [("input_int_register_0", sp.MOVEJ), ("input_int_register_1", 0)]
    items += [(f"input_double_register_{i}", float(v)) for i, v in enumerate(goal)]
    items += [("input_double_register_6", 1.05), ("input_double_register_7", 1.4)]
    c.write_inputs(items)
    assert c.run_ticks(1).out_int[0] == sp.UR_RTDE_BUSY
    snap = c.run_ticks(600)  # 0.3 rad at 1.05 rad/s, 1.4 rad/s²: 1.04 s
    assert snap.out_int[0] == sp.UR_RTDE_DONE
    np.testing.assert_allclose(snap.actual_q, goal, atol=1e-12)
    c.write_inputs([("input_int_register_0", 0)])
    assert c.run_ticks(1).out_int[0] == sp.UR_RTDE_READY
    c.write_inputs([("input_int_register_0", sp.STOP_SCRIPT)])
    assert c.run_ticks(1).runtime_state == RuntimeState.STOPPED


def test_other_programs_play_for_one_tick():
    c = Controller()
    prog, name = sp.program_for_script('def hello():\n  textmsg("hi")\nend\n')
    assert isinstance(prog, sp.OneTick)
    assert name == "hello"
    c.submit(lambda ctl: ctl.load_program(prog, name))
    assert c.run_ticks(1).runtime_state == RuntimeState.PLAYING
    assert c.run_ticks(1).runtime_state == RuntimeState.STOPPED


def test_protective_stop_pauses_and_estop_powers_off():
    c = Controller()
    c.submit(lambda ctl: ctl.load_program(sp.OneTick(), "x") and None)
    c.submit(lambda ctl: ctl.protective_stop())
    snap = c.run_ticks(1)
    assert snap.safety_mode == 3
    assert snap.safety_status_bits & (1 << 2)
    assert snap.runtime_state == RuntimeState.PAUSED
    assert snap.speed_scaling == 0.0
    c.submit(lambda ctl: ctl.unlock_protective_stop())
    c.submit(lambda ctl: ctl.emergency_stop())
    snap = c.run_ticks(1)
    assert snap.safety_mode == 7
    assert snap.safety_status_bits & (1 << 7)
    assert snap.robot_mode == 3
    assert snap.runtime_state == RuntimeState.STOPPED


def test_dynamic_mode_tracks_the_reference():
    c = Controller(ControllerConfig(physics="dynamic"))
    c.motion.move(np.add(ur5e.HOME_Q, [0.3, 0.2, -0.2, 0.1, 0.1, 0.1]), 1.0, 2.0)
    worst = 0.0
    for _ in range(300):
        snap = c.run_ticks(1)
        worst = max(worst, float(np.abs(np.subtract(snap.actual_q, snap.target_q)).max()))
    assert 0.0 < worst < 1e-3


# --- script ingest --------------------------------------------------------------------------------


def test_script_assembler_splits_programs_anywhere():
    prog = (
        "# header\n"
        "def prog():\n"
        '  textmsg("a # not a comment: end")\n'
        "  while True:  # loop\n"
        "    if x:\n"
        "      sync()\n"
        "    elif y:\n"
        "      sync()\n"
        "    else:\n"
        "      break\n"
        "    end\n"
        "  end\n"
        "  thread t():\n"
        "    sync()\n"
        "  end\n"
        "end\n"
    )
    stream = prog + "movej([0,0,0,0,0,0])\n" + prog
    for chunk in (1, 7, 64, len(stream)):
        a = ScriptAssembler()
        out = []
        for i in range(0, len(stream), chunk):
            out += a.feed(stream[i : i + chunk])
        assert out == [prog, "movej([0,0,0,0,0,0])\n", prog]
        assert not a.partial


def test_cli_options_map_to_the_config():
    import argparse

    from lifd.cli import sim_robot_cmd

    parser = argparse.ArgumentParser()
    sim_robot_cmd.add_arguments(parser)
    args = parser.parse_args(
        [
            "--frequency",
            "125",
            "--servoj",
            "dynamic",
            "--version",
            "3.14",
            "--not-found",
            "actual_q,timestamp",
            "--in-use",
            "input_int_register_24",
            "--text-at",
            "V,S",
            "--reject-v2",
            "--skip-every",
            "3",
            "--silence-after",
            "1.5",
            "--free-ports",
        ]
    )
    cfg = sim_robot_cmd.config_from_args(args)
    assert cfg.controller.series is CB3
    assert cfg.controller.physics == "dynamic"
    assert cfg.controller.controller_version == (3, 14, 0, 0)
    assert cfg.faults.not_found == {"actual_q", "timestamp"}
    assert cfg.faults.in_use == {"input_int_register_24"}
    assert cfg.faults.text_at == {"V", "S"}
    assert cfg.faults.reject_v2
    assert cfg.faults.output_skip_every == 3
    assert cfg.faults.silence_after == 1.5
    assert cfg.rtde_port == 0
    assert cfg.script_ports == (0, 0, 0)
    with pytest.raises(ValueError, match="handshake points"):
        sim_robot_cmd.config_from_args(parser.parse_args(["--text-at", "X"]))


def test_script_assembler_flushes_an_unterminated_program():
    a = ScriptAssembler()
    assert a.feed("def p():\n  sync()\n") == []
    assert a.partial
    assert a.flush() == "def p():\n  sync()\n"
    assert not a.partial
    assert a.feed("textmsg(1)") == []
    assert a.partial
    assert a.flush() == "textmsg(1)\n"
