"""The seven training views around MetaWorld's table.

MetaWorld's world frame: the Sawyer's base near the origin, the arm reaching along +y, the
table top at ``z = 0`` and the workspace (hand range) about ``x in [-0.5, 0.5]``,
``y in [0.35, 1.0]``. The rig looks at :data:`TABLE_CENTER` from a circle around it: ``front``
(the anchor and policy view) stands on the far side of the table facing the robot, so the
arm, the objects and the goal are all in view; ``back`` looks over the robot's shoulder, higher
than the side views so the arm does not hide the table; ``top`` looks straight down with the
image's up pointing away from the front camera. Intrinsics and extrinsics follow
:mod:`lifd.envs.cameras` (OpenCV camera-from-world, pixel-index ``K``).
"""

from __future__ import annotations

import numpy as np

from lifd.envs.cameras import CameraRig, CameraSpec, check_resolution, default_rig

__all__ = [
    "BACK_DISTANCE",
    "BACK_ELEVATION",
    "ELEVATION",
    "RADIUS",
    "TABLE_CENTER",
    "TOP_HEIGHT",
    "metaworld_rig",
]

TABLE_CENTER: tuple[float, float, float] = (0.0, 0.65, 0.05)
"""World point (metres) every rig camera looks at: the middle of the task workspace."""

RADIUS = 0.9
"""Horizontal distance of the side cameras from :data:`TABLE_CENTER`, metres."""

ELEVATION = 0.7
"""Height of the side cameras above :data:`TABLE_CENTER`, metres."""

BACK_ELEVATION = 1.15
"""Height of the ``back`` camera above the centre (over the robot's shoulder), metres."""

BACK_DISTANCE = 0.3
"""Horizontal distance of the ``back`` camera behind :data:`TABLE_CENTER`, metres."""

TOP_HEIGHT = 1.2
"""Height of the ``top`` camera above the centre, metres."""


def metaworld_rig(
    resolution: tuple[int, int] = (224, 224),
    *,
    policy_resolution: tuple[int, int] | None = None,
    fovy: float = 45.0,
) -> CameraRig:
    """The seven views (``front`` first, :data:`lifd.envs.cameras.VIEW_NAMES` order).

    Args:
        resolution: ``(W, H)`` of the training views, pixels.
        policy_resolution: ``(W, H)`` of ``front`` (default: ``resolution``).
        fovy: vertical field of view of every camera, degrees.

    Returns:
        The rig; add it to a MetaWorld model with :func:`lifd.envs.metaworld.sim.sim_class`.

    Raises:
        InvalidInputError: A bad resolution or field of view.
    """
    check_resolution(*resolution)
    rig = default_rig(
        TABLE_CENTER,
        front_azimuth_deg=90.0,
        radius=RADIUS,
        elevation=ELEVATION,
        top_height=TOP_HEIGHT,
        fovy=fovy,
        resolution=resolution,
        policy_resolution=policy_resolution,
    )
    center = np.asarray(TABLE_CENTER)
    back = rig["back"]
    pos = center + np.array([0.0, -BACK_DISTANCE, BACK_ELEVATION])
    raised = CameraSpec.looking_at(
        "back",
        pos.tolist(),
        list(TABLE_CENTER),
        fovy=back.fovy,
        width=back.width,
        height=back.height,
    )
    return rig.replace_camera(raised)
