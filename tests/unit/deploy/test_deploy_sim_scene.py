"""The simulator's task scene: the world's arm, the gripper register, frames, episode resets."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("mujoco")

from lifd.control.registers import GRIPPER_INPUT, GRIPPER_REGISTER
from lifd.errors import ConfigError
from lifd.sim.app import TaskSimulator
from lifd.sim.controller import Controller, ControllerConfig
from lifd.sim.server import ServerConfig
from lifd.sim.state import series_for_frequency
from lifd.sim.task import TaskScene


@pytest.fixture(scope="module")
def rig():
    scene = TaskScene("OM", seed=3, image_size=(64, 48))
    cfg = ControllerConfig(series=series_for_frequency(125.0), physics="dynamic", realtime=False)
    ctl = Controller(cfg, arm=scene.arm)
    scene.attach(ctl)
    yield scene, ctl
    scene.close()


def call(ctl):
    """What SimServer.call does, on this thread (the tick thread is not running)."""

    def run(fn, timeout=2.0):
        del timeout
        ctl.run_ticks(1)
        return fn(ctl)

    return run


def test_the_controller_drives_the_worlds_arm(rig):
    scene, ctl = rig
    assert ctl.arm.data is scene.env.world.data
    np.testing.assert_allclose(ctl.latest.actual_q, scene.env.world.data.qpos[:6], atol=1e-9)


def test_gripper_register_commands_and_reports_the_opening(rig):
    scene, ctl = rig
    ctl.run_ticks(2)
    assert ctl.out_double[GRIPPER_REGISTER] == pytest.approx(1.0, abs=0.02)  # open at reset
    ctl.write_inputs([(GRIPPER_INPUT, 0.0)])
    ctl.run_ticks(150)  # 1.2 s
    assert ctl.out_double[GRIPPER_REGISTER] < 0.2
    # a command from before a reset does not carry over: the jaws open for the new episode
    scene.reset(ctl, 4)
    ctl.run_ticks(150)
    assert ctl.out_double[GRIPPER_REGISTER] > 0.9


def test_capture_gives_the_image_its_time_and_the_task_state(rig):
    scene, ctl = rig
    cap = scene.capture(call(ctl))
    assert cap.rgb.shape == (48, 64, 3)
    assert cap.rgb.dtype == np.uint8
    assert cap.rgb.std() > 1.0  # the scene, not a blank frame
    assert cap.time == pytest.approx(ctl.now - ctl.tick_dt)
    assert cap.task == "OM"
    assert not cap.success
    assert cap.qpos.shape == (scene.env.world.model.nq,)


def test_reset_starts_the_seeds_episode(rig):
    scene, ctl = rig
    instruction = scene.reset(ctl, 7)
    var = scene.env.variation
    assert instruction == scene.instruction
    assert scene.seed == 7
    np.testing.assert_allclose(scene.arm.q, var.arm_q, atol=1e-6)
    ctl.run_ticks(5)
    np.testing.assert_allclose(ctl.latest.actual_q, var.arm_q, atol=1e-3)  # at rest there


def test_a_task_scene_needs_dynamic_physics():
    with pytest.raises(ConfigError, match="dynamic"):
        TaskSimulator(ServerConfig().with_free_ports(), "OM")


def test_a_plain_task_scene_has_no_distractors_and_a_bad_scene_is_named():
    scene = TaskScene("OM", seed=3, image_size=(32, 32), scene="plain")
    try:
        for seed in (3, 4, 5):
            scene.env.reset(seed=seed)
            assert scene.env.variation.distractors == ()
    finally:
        scene.close()
    with pytest.raises(ConfigError, match="scene must be one of"):
        TaskScene("OM", image_size=(32, 32), scene="dusk")
