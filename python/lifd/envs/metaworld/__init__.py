"""MetaWorld v3 with the seven-view rig, seeded layouts and the package's scripted experts.

- :mod:`~lifd.envs.metaworld.tasks`: the 50 task names, MT/ML subsets, one instruction per task,
  and which experts are unreliable (plain data, no ``metaworld`` needed);
- :mod:`~lifd.envs.metaworld.rig`: the seven views around MetaWorld's table;
- :mod:`~lifd.envs.metaworld.sim`: the benchmark's env classes with our cameras and a fix for
  MuJoCo 3.17, and seeded layouts;
- :mod:`~lifd.envs.metaworld.env`: :class:`MetaWorldEnv`, the Gymnasium environment (policy RGB,
  proprioception, RGB-D views with camera geometry, the benchmark's success);
- :mod:`~lifd.envs.metaworld.experts`: :class:`MetaWorldExpert`;
- :mod:`~lifd.envs.metaworld.suite`: :class:`MetaWorldSuite` for `lifd.envs.suite`;
- :mod:`~lifd.envs.metaworld.reliability`: measuring the experts' success per task.

The ``metaworld`` package (installed ``--no-deps`` from ``requirements-nodeps.txt``) is imported
only when a simulation is built; :func:`available` says whether it imports.

Example::

    from lifd.envs.metaworld import MetaWorldEnv, MetaWorldExpert

    env = MetaWorldEnv("pick-place-v3")
    obs, info = env.reset(seed=3)  # layout 3, every time
    expert = MetaWorldExpert(env)
    obs, reward, terminated, truncated, info = env.step(expert.act(obs))
    views = env.render_views()  # 7 x (224, 224) RGB-D with intrinsics/extrinsics
"""

from lifd.envs.metaworld.env import (
    MAX_STEPS,
    MetaWorldConfig,
    MetaWorldEnv,
    env_id,
    register_envs,
)
from lifd.envs.metaworld.experts import MetaWorldExpert
from lifd.envs.metaworld.rig import TABLE_CENTER, metaworld_rig
from lifd.envs.metaworld.sim import available, unavailable_reason
from lifd.envs.metaworld.suite import MetaWorldSuite
from lifd.envs.metaworld.tasks import (
    INSTRUCTIONS,
    MT10,
    TASKS,
    UNRELIABLE_EXPERTS,
    benchmark_tasks,
    instruction,
    reliable_tasks,
    resolve_task,
)
from lifd.errors import MetaWorldUnavailableError

__all__ = [
    "INSTRUCTIONS",
    "MAX_STEPS",
    "MT10",
    "TABLE_CENTER",
    "TASKS",
    "UNRELIABLE_EXPERTS",
    "MetaWorldConfig",
    "MetaWorldEnv",
    "MetaWorldExpert",
    "MetaWorldSuite",
    "MetaWorldUnavailableError",
    "available",
    "benchmark_tasks",
    "env_id",
    "instruction",
    "metaworld_rig",
    "register_envs",
    "reliable_tasks",
    "resolve_task",
    "unavailable_reason",
]
