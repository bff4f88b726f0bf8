"""Scripted experts for the UR5e task families: waypoint state machines over privileged poses.

Each expert reads the simulator's object poses and the episode's variation (never the camera)
and emits the environment's own actions, TCP pose targets with the tool pointing straight down
plus a gripper opening in [0, 1]. Internally the plans think in jaw widths [m] (the ``width``
arguments below); `ScriptedExpert.act` normalises them by `GRIPPER_MAX_WIDTH`. Motions are
straight lines at a set speed, planned one control step at a time from the previous command, so
the arm follows smooth ramps:

- ``goto``: rise to the transit height (16 cm above the table) if lower, travel there while
  turning the jaws to the wanted yaw, then descend, fast to 6 cm above the goal and slowly after;
- ``pick``: open, ``goto`` the grasp point, close until both pads touch the object, lift, and
  check that both pads hold it (else open and try again, up to ``max_retries`` times);
- ``place``: ``goto`` the release point, open until the jaws stand apart, rise.

No primitive waits in place around the gripper: a policy that learns from these demos sees one
observation per step, and a wait repeats one observation with different next actions (stay,
then close; stay, then lift), an ambiguity a per-step policy resolves toward the majority,
i.e. by not moving on (docs/experiments.md has what the waits cost). The family plans keep
their two-step waits between sub-tasks (off the OM path).

The family plans are reactive: before each sub-task they look at the task's progress
(`lifd.envs.ur5e.tasks.TaskWorld.status`) and the object poses, so a failed placement is
redone. OM picks the pink block with the jaws along the bowl's near wall and puts it down
beside the bowl (`lifd.envs.ur5e.sampling.OM_PLACE_OFFSET`); SA inserts the blocks into the
container's two slots in the asked order (jaws across the container), then puts them back where
they started in the asked order; HTR lifts the occluder by its sides, sets it on the
variation's free spot, then picks up the target and holds it; LR carries the green block onto
the red one, aligned with it.

`evaluate_expert` measures how often each family's expert succeeds over a range of reset seeds
(each expert must succeed at least 90 % of the time over 50 seeds; docs/experiments.md has the
counts).

Example::

    env = UR5eTabletopEnv("SA", EnvConfig(rgb=False))
    expert = ScriptedExpert(env)
    obs, info = env.reset(seed=3)
    expert.reset()
    done = False
    while not done:
        obs, reward, terminated, truncated, info = env.step(expert.act(obs))
        done = terminated or truncated
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

from lifd.envs.ur5e.env import EnvConfig, UR5eTabletopEnv
from lifd.envs.ur5e.model import GRIPPER_MAX_WIDTH, matrix_to_ur_pose, ur_pose_to_matrix
from lifd.envs.ur5e.tasks import (
    BLOCK_HALF,
    BOWL_FLOOR,
    CONTAINER_FLOOR,
    CONTAINER_SLOT_X,
    TARGET_HALF,
    HTRVariation,
    LRVariation,
    OMVariation,
    SAVariation,
    quat_yaw,
    resolve_family,
)
from lifd.errors import ConfigError

__all__ = ["ExpertStats", "ScriptedExpert", "evaluate_expert", "run_episode"]

FloatArray = npt.NDArray[np.float64]

TRANSIT_Z = 0.16
"""Height of the TCP above the table while travelling [m] (base-frame z)."""
GRASP_OFFSET = 0.005
"""The pinch point grasps this far above an object's centre [m]."""
RELEASE_GAP = 0.004
"""A carried object is let go this far above its support [m]."""
SLOW_ZONE = 0.06
"""The last part of a descent, done at the approach speed [m]."""

Action = npt.NDArray[np.float32]
XY = Sequence[float] | FloatArray
YawRule = Callable[[float], float]
"""Maps an object's yaw to the jaw yaw to grasp it with."""
_V = TypeVar("_V", OMVariation, SAVariation, HTRVariation, LRVariation)


def _tool_down(yaw: float) -> FloatArray:
    """(3, 3) tool rotation pointing straight down with the jaws' axis at ``yaw`` (base frame).

    The tool's y axis (the direction the fingers slide in) is ``(cos yaw, sin yaw, 0)``, its z
    axis ``(0, 0, -1)``; at `lifd.envs.ur5e.model.HOME_Q` the yaw is 0.
    """
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[-s, c, 0.0], [c, s, 0.0], [0.0, 0.0, -1.0]])


def _nearest(angle: float, period: float, reference: float) -> float:
    """The angle ``angle + k * period`` closest to ``reference``."""
    return angle + period * round((reference - angle) / period)


class ScriptedExpert:
    """A scripted expert for one `UR5eTabletopEnv` (its family is the env's).

    Args:
        env: the environment (the expert reads its world's privileged state).
        transport_speed: travel speed [m/s].
        approach_speed: speed of the last centimetres of descents and of lifts [m/s].
        yaw_speed: jaw turning speed [rad/s].
        max_retries: extra attempts per grasp and per sub-task.
    """

    def __init__(
        self,
        env: UR5eTabletopEnv,
        *,
        transport_speed: float = 0.3,
        approach_speed: float = 0.1,
        yaw_speed: float = 1.5,
        max_retries: int = 2,
    ) -> None:
        if not (transport_speed > 0 and approach_speed > 0 and yaw_speed > 0 and max_retries >= 0):
            raise ConfigError("expert speeds must be positive and max_retries non-negative")
        self.env = env
        self.transport_speed = transport_speed
        self.approach_speed = approach_speed
        self.yaw_speed = yaw_speed
        self.max_retries = max_retries
        self._plan: Iterator[Action] | None = None
        self._pos = np.zeros(3)
        self._yaw = 0.0
        self._width = GRIPPER_MAX_WIDTH
        self._last: Action | None = None
        self.phase = "idle"
        """What the expert is doing (for logs)."""
        self.transporting = False
        """Whether the last action was a step of a travel at ``transport_speed`` (the moves
        between objects, not the slow final approach, the lifts or the gripper's steps)."""

    # -- public --------------------------------------------------------------------------------

    def reset(self) -> None:
        """Start a new plan from the current state (call after ``env.reset``)."""
        tcp = self.env.tcp_pose()
        self._pos = tcp[:3].copy()
        rot = _rotation(tcp[3:])
        self._yaw = math.atan2(float(rot[1, 1]), float(rot[0, 1]))
        self._width = GRIPPER_MAX_WIDTH
        plans = {"OM": self._om, "SA": self._sa, "HTR": self._htr, "LR": self._lr}
        self._plan = plans[self.env.family]()
        self._last = None
        self.phase = "start"
        self.transporting = False

    def act(self, obs: dict[str, Any] | None = None) -> Action:
        """The next action.

        Args:
            obs: the environment's observation (unused: the expert reads privileged state).

        Returns:
            (7,) float32 ``[x, y, z, rx, ry, rz, w]`` with the gripper opening ``w`` in [0, 1];
            after the plan ends, the last action.
        """
        del obs
        if self._plan is None:
            self.reset()
        assert self._plan is not None
        nxt = next(self._plan, None)
        if nxt is None:
            self.phase = "done"
            self.transporting = False
            nxt = self._last if self._last is not None else self._action()
        self._last = nxt
        return nxt

    @property
    def done(self) -> bool:
        """Whether the plan has ended."""
        return self.phase == "done"

    def nudge(self, offset: Sequence[float]) -> None:
        """Move the commanded TCP position by ``offset`` (3,) [m, base frame].

        For recording with perturbed actions (DART, Laskey et al. 2017): the robot was sent
        ``action + offset``, and the plan goes on from there, so the next actions steer back
        toward the same goal, labels of the states a drifting policy visits.
        """
        off = np.asarray(offset, dtype=np.float64)
        if off.shape != (3,) or not np.isfinite(off).all():
            raise ConfigError(f"a nudge is a finite (3,) offset, got {offset!r}")
        self._pos = self._pos + off

    # -- state ---------------------------------------------------------------------------------

    def _action(self) -> Action:
        pose = np.eye(4)
        pose[:3, :3] = _tool_down(self._yaw)
        pose[:3, 3] = self._pos
        out = np.empty(7, dtype=np.float32)
        out[:6] = matrix_to_ur_pose(pose)
        out[6] = self._width / GRIPPER_MAX_WIDTH
        return out

    def _base(self, name: str) -> tuple[FloatArray, float]:
        """Base-frame position and yaw of a body."""
        pos, quat = self.env.world.pose(name)
        wb = self.env.ik.world_from_base
        p = wb[:3, :3].T @ (pos - wb[:3, 3])
        base_yaw = math.atan2(float(wb[1, 0]), float(wb[0, 0]))
        return p, quat_yaw(quat) - base_yaw

    def _base_xy(self, xy: Sequence[float]) -> FloatArray:
        wb = self.env.ik.world_from_base
        p = wb[:3, :3].T @ (np.array([xy[0], xy[1], wb[2, 3]]) - wb[:3, 3])
        return np.asarray(p[:2], dtype=np.float64)

    # -- primitives ----------------------------------------------------------------------------

    def _line(self, target: FloatArray, yaw: float, speed: float) -> Iterator[Action]:
        dt = self.env.dt
        self.transporting = speed == self.transport_speed
        while True:
            d = target - self._pos
            dist = float(np.linalg.norm(d))
            dyaw = yaw - self._yaw
            step, ystep = speed * dt, self.yaw_speed * dt
            if dist <= step and abs(dyaw) <= ystep:
                self._pos = target.copy()
                self._yaw = yaw
                yield self._action()
                return
            if dist > 0:
                self._pos = self._pos + d * min(1.0, step / dist)
            self._yaw += float(np.clip(dyaw, -ystep, ystep))
            yield self._action()

    def _wait(self, steps: int) -> Iterator[Action]:
        self.transporting = False
        for _ in range(steps):
            yield self._action()

    def _goto(self, xy: XY, z: float, yaw: float) -> Iterator[Action]:
        if self._pos[2] < TRANSIT_Z - 1e-6:
            up = np.array([self._pos[0], self._pos[1], TRANSIT_Z])
            yield from self._line(up, self._yaw, self.approach_speed)
        above = np.array([xy[0], xy[1], max(TRANSIT_Z, z)])
        yield from self._line(above, yaw, self.transport_speed)
        slow = np.array([xy[0], xy[1], z + SLOW_ZONE])
        if slow[2] < above[2]:
            yield from self._line(slow, yaw, self.transport_speed)
        yield from self._line(np.array([xy[0], xy[1], z]), yaw, self.approach_speed)

    def _rise(self, z: float = TRANSIT_Z) -> Iterator[Action]:
        up = np.array([self._pos[0], self._pos[1], z])
        yield from self._line(up, self._yaw, self.approach_speed)

    def _grip(self, width: float, steps: int, done: Callable[[], bool]) -> Iterator[Action]:
        """Command the jaw ``width`` until ``done()`` holds, at most ``steps`` steps.

        ``done`` is checked before each step, so no two steps of one observation differ.
        """
        self._width = width
        self.transporting = False
        for _ in range(steps):
            if done():
                return
            yield self._action()

    def _opened(self, width: float) -> Callable[[], bool]:
        """Whether the jaws stand at least ``width`` apart (within 2 mm)."""
        world = self.env.world
        adr = world.handles.finger_qpos_adr
        return lambda: float(world.data.qpos[adr].sum()) >= width - 0.002

    def _pick(
        self,
        body: str,
        grasp_z: float,
        open_width: float,
        yaw_of: YawRule,
        lift_z: float = TRANSIT_Z,
    ) -> Iterator[Action]:
        """Grasp ``body`` and lift it; sets ``self._picked``."""
        self._picked = False
        world = self.env.world
        for _ in range(self.max_retries + 1):
            self.phase = f"pick {body}"
            pos, yaw = self._base(body)
            self._width = open_width
            yield from self._goto(pos[:2], grasp_z, float(yaw_of(yaw)))
            yield from self._grip(0.0, 5, lambda: world.held(body))
            yield from self._rise(lift_z)
            lifted = self._base(body)[0][2] > pos[2] + 0.5 * (lift_z - grasp_z)
            if world.held(body) and lifted:
                self._picked = True
                return
            yield from self._grip(open_width, 3, self._opened(open_width))

    def _place(self, xy: XY, z: float, yaw: float, release_width: float) -> Iterator[Action]:
        self.phase = "place"
        yield from self._goto(xy, z, yaw)
        yield from self._grip(release_width, 4, self._opened(release_width))
        yield from self._rise(max(TRANSIT_Z - 0.04, self._pos[2]))

    # -- family plans --------------------------------------------------------------------------

    def _block_yaw(self, period: float = math.pi / 2) -> YawRule:
        """Jaws along one of the object's face normals (every ``period``), nearest the current."""
        return lambda yaw: _nearest(yaw, period, self._yaw)

    def _om(self) -> Iterator[Action]:
        task = self._variation(OMVariation)
        for _ in range(self.max_retries + 1):
            if self.env.world.status.success:
                break
            # Jaws along the block's x axis: tangent to the near wall, so they fit inside.
            grasp_z = BOWL_FLOOR + BLOCK_HALF + GRASP_OFFSET
            yield from self._pick("pink_block", grasp_z, 0.055, self._block_yaw(math.pi))
            if not self._picked:
                continue
            place_z = BLOCK_HALF + GRASP_OFFSET + RELEASE_GAP
            yield from self._place(self._base_xy(task.place_xy), place_z, self._yaw, 0.065)
            yield from self._wait(2)
        yield from self._rise()

    def _sa(self) -> Iterator[Action]:
        task = self._variation(SAVariation)
        world = self.env.world
        cpos = self._base_xy(task.container_xy)
        cyaw = task.container_yaw
        axis = np.array([math.cos(cyaw), math.sin(cyaw)])
        slots = [cpos + CONTAINER_SLOT_X * side * axis for side in (-1.0, 1.0)]
        start = {"green": self._base_xy(task.green_xy), "pink": self._base_xy(task.pink_xy)}
        # The first block takes the slot nearer to where it starts, the second the other.
        first = task.insert_order[0]
        near = int(np.argmin([np.linalg.norm(start[first] - s) for s in slots]))
        slot_of = {first: slots[near], task.insert_order[1]: slots[1 - near]}
        across = cyaw + math.pi / 2  # jaws across the container's narrow side
        for _ in range(4 * (self.max_retries + 1)):
            stage = world.status.stage
            if world.status.success or world.status.failed:
                break
            if stage < 2:
                color = task.insert_order[stage]
                grasp_z = BLOCK_HALF + GRASP_OFFSET
                yield from self._pick(f"{color}_block", grasp_z, 0.065, self._block_yaw())
                if not self._picked:
                    continue
                z = CONTAINER_FLOOR + BLOCK_HALF + GRASP_OFFSET + RELEASE_GAP
                yaw = _nearest(across, math.pi, self._yaw)
                yield from self._place(slot_of[color], z, yaw, 0.055)
            else:
                color = task.remove_order[stage - 2]

                def across_block(yaw: float) -> float:
                    axis = _nearest(yaw, math.pi / 2, across)
                    return _nearest(axis, math.pi, self._yaw)

                grasp_z = CONTAINER_FLOOR + BLOCK_HALF + GRASP_OFFSET
                yield from self._pick(f"{color}_block", grasp_z, 0.055, across_block)
                if not self._picked:
                    continue
                z = BLOCK_HALF + GRASP_OFFSET + RELEASE_GAP
                yield from self._place(start[color], z, self._yaw, 0.065)
            yield from self._wait(2)
        yield from self._rise()

    def _htr(self) -> Iterator[Action]:
        task = self._variation(HTRVariation)
        world = self.env.world
        place = self._base_xy(task.place_xy)
        for _ in range(self.max_retries + 1):
            occ = self._base("occluder")[0]
            target = self._base("green_block")[0]
            if np.linalg.norm(occ[:2] - target[:2]) < 0.06:
                self.phase = "move occluder"
                yaw_of = (lambda _: self._yaw) if task.occluder == "cup" else self._block_yaw()
                yield from self._pick("occluder", 0.03, GRIPPER_MAX_WIDTH, yaw_of)
                if not self._picked:
                    continue
                yield from self._place(place, 0.03 + RELEASE_GAP, self._yaw, GRIPPER_MAX_WIDTH)
                continue
            grasp_z = TARGET_HALF + GRASP_OFFSET + 0.002
            yield from self._pick("green_block", grasp_z, 0.06, self._block_yaw(), TRANSIT_Z)
            if self._picked:
                self.phase = "hold target"
                while not world.status.success:
                    yield self._action()
                return
        yield from self._rise()

    def _lr(self) -> Iterator[Action]:
        self._variation(LRVariation)
        world = self.env.world
        for _ in range(self.max_retries + 1):
            if world.status.success:
                break
            grasp_z = BLOCK_HALF + GRASP_OFFSET
            yield from self._pick("green_block", grasp_z, 0.065, self._block_yaw())
            if not self._picked:
                continue
            red, red_yaw = self._base("red_block")
            z = red[2] + 2 * BLOCK_HALF + GRASP_OFFSET + RELEASE_GAP
            yaw = _nearest(red_yaw, math.pi / 2, self._yaw)
            yield from self._place(red[:2], z, yaw, 0.065)
            yield from self._wait(2)
        yield from self._rise()

    def _variation(self, kind: type[_V]) -> _V:
        var = self.env.variation
        if var is None or not isinstance(var.task, kind):
            raise ConfigError("reset the environment before the expert")
        return var.task


def _rotation(rotvec: FloatArray) -> FloatArray:
    pose = np.zeros(6)
    pose[3:] = rotvec
    return ur_pose_to_matrix(pose)[:3, :3]


# --------------------------------------------------------------------------------------------
# Evaluation.
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ExpertStats:
    """Success of the scripted expert on one family.

    Attributes:
        family: the family code.
        seeds: the reset seeds used.
        successes: per seed, whether the episode succeeded.
        steps: per seed, the steps the episode took.
    """

    family: str
    seeds: tuple[int, ...]
    successes: tuple[bool, ...]
    steps: tuple[int, ...]

    @property
    def rate(self) -> float:
        """Fraction of successful episodes."""
        return sum(self.successes) / max(1, len(self.successes))

    @property
    def mean_steps(self) -> float:
        """Mean episode length in steps over successful episodes (NaN if none)."""
        ok = [s for s, good in zip(self.steps, self.successes, strict=True) if good]
        return float(np.mean(ok)) if ok else math.nan


def run_episode(env: UR5eTabletopEnv, expert: ScriptedExpert, seed: int) -> tuple[bool, int]:
    """One expert episode.

    Returns:
        (success, steps taken).
    """
    obs, _ = env.reset(seed=seed)
    expert.reset()
    info: dict[str, Any] = {"success": False}
    steps = 0
    while True:
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        steps += 1
        if terminated or truncated:
            return bool(info["success"]), steps


def evaluate_expert(
    family: str, seeds: Sequence[int] | int = 50, *, config: EnvConfig | None = None
) -> ExpertStats:
    """Success rate of the scripted expert on a family (no rendering unless ``config`` asks).

    Args:
        family: task family name.
        seeds: the reset seeds, or a count n for seeds ``0 .. n-1``.
        config: environment options; None is the default config without RGB.

    Returns:
        Per-seed outcomes and the rate.
    """
    fam = resolve_family(family)
    seed_list = tuple(range(seeds)) if isinstance(seeds, int) else tuple(int(s) for s in seeds)
    cfg = config if config is not None else EnvConfig(task=fam, rgb=False)
    env = UR5eTabletopEnv(fam, cfg)
    expert = ScriptedExpert(env)
    results = [run_episode(env, expert, s) for s in seed_list]
    env.close()
    return ExpertStats(
        fam,
        seed_list,
        tuple(r[0] for r in results),
        tuple(r[1] for r in results),
    )
