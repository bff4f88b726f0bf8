"""Building MetaWorld's simulations with our camera rig, on our MuJoCo.

MetaWorld 3.1.1 pins ``mujoco==3.3.0``; lifd runs MuJoCo 3.17 (the package is installed with
``--no-deps``, see ``requirements-nodeps.txt``). One incompatibility was found and is fixed
here: MuJoCo grew ``eq_data`` from 11 to 12 numbers per equality constraint, and MetaWorld's
``reset_mocap_welds`` writes an 11-vector into every weld row (a broadcasting error at
construction). :func:`sim_class` overrides it to write the same 11 leading numbers (anchor,
relative pose, torque scale) and keep the compiler's value of the 12th.

Cameras: the env class compiles its XML through ``mujoco.MjSpec`` and adds the rig's cameras
to the world body before compiling. Cameras carry no degrees of freedom, so body, geom, site,
joint and actuator indices are the benchmark's own (camera indices are not: world cameras come
first, so the hand's ``behindGripper``/``gripperPOV`` move up by seven; use camera names).
Nothing under site-packages is changed: each task gets a subclass of its benchmark class
(``isinstance`` checks in MetaWorld's ``set_task`` still pass).

Seeded layouts (found by trying it): a v3 env ignores ``reset(seed=...)``. A layout
(the task's ``rand_vec``: object and goal positions) comes from the env's own generator when
``_freeze_rand_vec`` is off and ``seeded_rand_vec`` is on; :func:`new_sim` sets both, and
:func:`reset_layout` reseeds that generator, so layout ``seed`` is a pure function of the seed
(tasks that resample until object and goal are apart draw again from the same stream).
"""

from __future__ import annotations

import functools
import importlib
import pickle
import warnings
from typing import Any

import mujoco  # type: ignore[import-untyped]
import numpy as np
import numpy.typing as npt

from lifd.envs.cameras import CameraRig
from lifd.envs.metaworld.tasks import resolve_task
from lifd.errors import MetaWorldUnavailableError

__all__ = [
    "MetaWorldUnavailableError",
    "available",
    "new_sim",
    "reset_layout",
    "sim_class",
    "unavailable_reason",
]

_WELD_RESET = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0])
"""MetaWorld's mocap weld row: anchor (3), relative position (3), quaternion (4), torquescale."""


@functools.cache
def unavailable_reason() -> str | None:
    """Why ``metaworld`` cannot be used here, or None when it imports."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            importlib.import_module("metaworld")
    except Exception as exc:  # any import failure means the suite is unavailable
        return f"metaworld is not importable ({type(exc).__name__}: {exc})"
    return None


def available() -> bool:
    """Whether the ``metaworld`` package imports."""
    return unavailable_reason() is None


def _metaworld() -> Any:  # noqa: ANN401 (the untyped-here metaworld module)
    reason = unavailable_reason()
    if reason is not None:
        raise MetaWorldUnavailableError(
            f"{reason}; install it with `pip install --no-deps -r requirements-nodeps.txt` "
            "(make setup does)"
        )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return importlib.import_module("metaworld")


def _reset_mocap_welds(self: Any) -> None:  # noqa: ANN401 (a SawyerXYZEnv)
    model = self.model
    if model.nmocap > 0 and model.neq > 0:
        for i in range(model.neq):
            if model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
                model.eq_data[i, : _WELD_RESET.size] = _WELD_RESET


def _initialize_simulation(self: Any) -> tuple[Any, Any]:  # noqa: ANN401
    spec = mujoco.MjSpec.from_file(self.fullpath)
    rig: CameraRig | None = type(self).lifd_rig
    if rig is not None:
        rig.add_to_spec(spec)
    model = spec.compile()
    glob = model.vis.global_
    glob.offwidth = max(int(glob.offwidth), int(self.width))
    glob.offheight = max(int(glob.offheight), int(self.height))
    return model, mujoco.MjData(model)


def sim_class(task: str, rig: CameraRig | None) -> type[Any]:
    """The benchmark's env class of ``task`` with the rig's cameras and the MuJoCo fix.

    Args:
        task: a v3 task name (see :func:`lifd.envs.metaworld.tasks.resolve_task`).
        rig: cameras to add to the world body (None: the model's own cameras only).

    Returns:
        A subclass of ``metaworld.env_dict.ALL_V3_ENVIRONMENTS[task]``.

    Raises:
        MetaWorldUnavailableError: ``metaworld`` does not import.
        ConfigError: An unknown task.
    """
    name = resolve_task(task)
    base = _metaworld().env_dict.ALL_V3_ENVIRONMENTS[name]
    attrs = {
        "lifd_rig": rig,
        "_initialize_simulation": _initialize_simulation,
        "reset_mocap_welds": _reset_mocap_welds,
    }
    return type(f"Lifd{base.__name__}", (base,), attrs)


def new_sim(task: str, rig: CameraRig | None, seed: int = 0) -> Any:  # noqa: ANN401
    """A ready MetaWorld env of ``task`` (task set, goal observable, seeded layouts on).

    The task is set the way MT1 sets it (``partially_observable=False``: the 39-d state ends
    with the goal, which the scripted experts read), then layouts are switched to the env's
    own seeded generator (see the module docstring).

    Args:
        task: v3 task name.
        rig: cameras to add (None: none).
        seed: first layout seed (call :func:`reset_layout` before every episode).

    Returns:
        The ``SawyerXYZEnv`` (not reset yet).
    """
    name = resolve_task(task)
    mw = _metaworld()
    cls = sim_class(name, rig)
    base = cls.__mro__[1]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = cls()
        low = np.asarray(env._random_reset_space.low)
        data = {"rand_vec": np.zeros_like(low), "env_cls": base, "partially_observable": False}
        env.set_task(mw.types.Task(env_name=name, data=pickle.dumps(data)))
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True
    env.seed(int(seed))
    return env


def reset_layout(sim: Any, seed: int) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:  # noqa: ANN401
    """Reset a sim from :func:`new_sim` to layout ``seed``.

    Args:
        sim: the MetaWorld env.
        seed: layout seed (a non-negative integer).

    Returns:
        ``(state, rand_vec)``: the ``(39,)`` benchmark observation and the layout vector
        (object and goal positions, task-dependent length).
    """
    sim._freeze_rand_vec = False
    sim.seeded_rand_vec = True
    sim.seed(int(seed))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        state, _ = sim.reset()
    return np.asarray(state, dtype=np.float64), np.asarray(sim._last_rand_vec, dtype=np.float64)
