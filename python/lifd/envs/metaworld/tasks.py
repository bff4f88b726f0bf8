"""The 50 MetaWorld v3 tasks: names, benchmark subsets, instructions, expert reliability.

Everything here is plain data and imports without the ``metaworld`` package, so task names can
be checked (and errors raised) before a simulation is built.

Names are the benchmark's own (``"pick-place-v3"``); :func:`resolve_task` also accepts the name
without the version suffix, any case, and underscores for dashes (``"Pick_Place"``).
"""

from __future__ import annotations

from lifd.errors import ConfigError

__all__ = [
    "BENCHMARKS",
    "BORDERLINE_EXPERTS",
    "INSTRUCTIONS",
    "MT10",
    "RELIABLE_EXPERT_RATE",
    "TASKS",
    "UNRELIABLE_EXPERTS",
    "benchmark_tasks",
    "instruction",
    "reliable_tasks",
    "resolve_task",
]

INSTRUCTIONS: dict[str, str] = {
    "assembly-v3": "Pick up the ring by its handle and drop it over the peg.",
    "basketball-v3": "Pick up the ball and dunk it through the hoop.",
    "bin-picking-v3": "Move the cube from the left bin into the right bin.",
    "box-close-v3": "Pick up the lid and put it on the box.",
    "button-press-topdown-v3": "Press the button down from above.",
    "button-press-topdown-wall-v3": "Reach over the wall and press the button down from above.",
    "button-press-v3": "Push the button on the front of the box.",
    "button-press-wall-v3": "Reach around the wall and push the button on the box.",
    "coffee-button-v3": "Push the button on the coffee machine.",
    "coffee-pull-v3": "Pull the mug away from the coffee machine to the target.",
    "coffee-push-v3": "Push the mug under the coffee machine's spout.",
    "dial-turn-v3": "Turn the dial a quarter turn.",
    "disassemble-v3": "Lift the ring off the peg.",
    "door-close-v3": "Push the door shut.",
    "door-lock-v3": "Turn the door's lock down.",
    "door-open-v3": "Pull the door open by its handle.",
    "door-unlock-v3": "Turn the door's lock up to unlock it.",
    "hand-insert-v3": "Push the block into the hole in the table.",
    "drawer-close-v3": "Push the drawer closed.",
    "drawer-open-v3": "Pull the drawer open by its handle.",
    "faucet-open-v3": "Turn the faucet handle to open it.",
    "faucet-close-v3": "Turn the faucet handle to close it.",
    "hammer-v3": "Pick up the hammer and drive the nail into the wall.",
    "handle-press-side-v3": "Press the handle down from the side.",
    "handle-press-v3": "Press the handle down.",
    "handle-pull-side-v3": "Pull the handle up from the side.",
    "handle-pull-v3": "Pull the handle up.",
    "lever-pull-v3": "Pull the lever up.",
    "pick-place-wall-v3": "Pick up the puck, carry it over the wall and place it at the target.",
    "pick-out-of-hole-v3": "Pick the peg out of the hole and lift it to the target.",
    "pick-place-v3": "Pick up the puck and place it at the target.",
    "plate-slide-v3": "Slide the plate into the goal net.",
    "plate-slide-side-v3": "Slide the plate sideways into the goal net.",
    "plate-slide-back-v3": "Slide the plate back out of the goal net.",
    "plate-slide-back-side-v3": "Slide the plate sideways back out of the goal net.",
    "peg-insert-side-v3": "Pick up the peg and insert it sideways into the hole.",
    "peg-unplug-side-v3": "Pull the peg sideways out of the hole.",
    "soccer-v3": "Push the ball into the goal.",
    "stick-push-v3": "Grasp the stick and use it to push the bottle to the target.",
    "stick-pull-v3": "Grasp the stick and use it to pull the bottle to the target.",
    "push-v3": "Push the puck to the target.",
    "push-wall-v3": "Push the puck around the wall to the target.",
    "push-back-v3": "Push the puck back to the target.",
    "reach-v3": "Move the gripper to the red target.",
    "reach-wall-v3": "Reach over the wall to the red target.",
    "shelf-place-v3": "Pick up the puck and place it on the shelf.",
    "sweep-into-v3": "Sweep the puck into the hole.",
    "sweep-v3": "Sweep the puck off the edge of the table.",
    "window-open-v3": "Slide the window open.",
    "window-close-v3": "Slide the window closed.",
}
"""One English instruction per task (ours; docs/design.md §8), stored with every episode."""

TASKS: tuple[str, ...] = tuple(INSTRUCTIONS)
"""The 50 v3 task names, in the package's own order (``metaworld.env_dict.ALL_V3_ENVIRONMENTS``)."""

MT10: tuple[str, ...] = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
)
"""The MT10 benchmark's tasks (``metaworld.env_dict.MT10_V3``)."""

_ML10_TRAIN = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "sweep-v3",
    "basketball-v3",
)
_ML10_TEST = ("drawer-open-v3", "door-close-v3", "shelf-place-v3", "sweep-into-v3", "lever-pull-v3")
_ML45_TEST = ("bin-picking-v3", "box-close-v3", "hand-insert-v3", "door-lock-v3", "door-unlock-v3")

BENCHMARKS: dict[str, tuple[str, ...]] = {
    "MT10": MT10,
    "MT50": TASKS,
    "ML10-train": _ML10_TRAIN,
    "ML10-test": _ML10_TEST,
    "ML45-train": tuple(t for t in TASKS if t not in _ML45_TEST),
    "ML45-test": _ML45_TEST,
}
"""Task sets of the MT/ML benchmarks, by name (``benchmark_tasks`` looks them up)."""

RELIABLE_EXPERT_RATE = 0.9
"""A task's scripted expert counts as reliable at or above this success rate."""

UNRELIABLE_EXPERTS: dict[str, float] = {
    "peg-insert-side-v3": 0.82,
    "shelf-place-v3": 0.82,
    "soccer-v3": 0.86,
}
"""Tasks whose packaged expert succeeds less than :data:`RELIABLE_EXPERT_RATE` of the time.

Measured here (metaworld 3.1.1 on mujoco 3.17.0, layouts ``MetaWorldEnv.reset(seed=k)`` for
k = 0..49, an episode succeeds at the benchmark's first ``success`` within 500 steps) with
``python -m lifd.envs.metaworld.reliability``: 2454 of 2500 episodes (0.982), 41 tasks 50/50.
Below 90 %: peg-insert-side 41/50, shelf-place 41/50, soccer 43/50 (these three). Borderline:
stick-pull 45/50, disassemble, hand-insert and sweep-into 46/50; box-close and door-open 48/50.
So 47 of the 50 experts are reliable. Demo generation may still use the three (failed episodes
are retried with the next seed) but should say so; :func:`reliable_tasks` leaves them out.
"""

BORDERLINE_EXPERTS: dict[str, float] = {
    "stick-pull-v3": 0.90,
    "disassemble-v3": 0.92,
    "hand-insert-v3": 0.92,
    "sweep-into-v3": 0.92,
}
"""Reliable by the threshold but within a few layouts of it (success over seeds 0-49)."""


def resolve_task(task: str) -> str:
    """The canonical v3 name of a task.

    Args:
        task: ``"pick-place-v3"``, ``"pick-place"``, ``"Pick_Place"``, ...

    Returns:
        The name as the benchmark spells it, e.g. ``"pick-place-v3"``.

    Raises:
        ConfigError: Not a MetaWorld v3 task (the message lists close names).
    """
    key = str(task).strip().lower().replace("_", "-").replace(" ", "-")
    if not key.endswith("-v3"):
        key += "-v3"
    if key in INSTRUCTIONS:
        return key
    stem = key.removesuffix("-v3")
    close = [t for t in TASKS if stem in t or t.removesuffix("-v3") in stem]
    hint = f"; did you mean {close[:5]}" if close else ""
    raise ConfigError(
        f"unknown MetaWorld v3 task {task!r}{hint}; the 50 tasks are listed in "
        "lifd.envs.metaworld.tasks.TASKS"
    )


def instruction(task: str) -> str:
    """The instruction text of a task (see :data:`INSTRUCTIONS`)."""
    return INSTRUCTIONS[resolve_task(task)]


def benchmark_tasks(name: str) -> tuple[str, ...]:
    """Tasks of a benchmark set: ``MT10``, ``MT50``, ``ML10-train`` ... (see :data:`BENCHMARKS`).

    Raises:
        ConfigError: An unknown benchmark name.
    """
    for key, tasks in BENCHMARKS.items():
        if key.lower() == str(name).strip().lower():
            return tasks
    raise ConfigError(f"unknown MetaWorld benchmark {name!r}; known: {sorted(BENCHMARKS)}")


def reliable_tasks(tasks: tuple[str, ...] = TASKS) -> tuple[str, ...]:
    """``tasks`` without those in :data:`UNRELIABLE_EXPERTS`, order kept."""
    return tuple(t for t in (resolve_task(x) for x in tasks) if t not in UNRELIABLE_EXPERTS)
