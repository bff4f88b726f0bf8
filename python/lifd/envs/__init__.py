"""Simulated worlds and their geometric ground truth.

- :mod:`lifd.envs.cameras`: the seven-view camera rig, intrinsics and extrinsics in one OpenCV
  convention, projection and unprojection (pure NumPy; MuJoCo models are only read or written).
- :mod:`lifd.envs.render`: a single-pass MuJoCo RGB-D (+ segmentation) renderer, metric depth,
  multi-view frames with their cameras, and body-anchored point tracks with visibility.
- :mod:`lifd.envs.occlusion`: the evaluation perturbations: random square occluders, a fixed gray
  ROI mask over chosen steps, and camera-extrinsic shifts.

The task worlds (the UR5e tabletop, the MetaWorld wrapper) build on these modules.
"""

import importlib
import importlib.util


def _load_triton_before_gl() -> None:
    """Import Triton (when installed) before any OpenGL context exists.

    Mesa's software rasteriser (llvmpipe, what EGL/OSMesa use on a CPU machine) and Triton (which
    the CUDA build of torch imports lazily, e.g. on the first optimiser) each carry their own
    LLVM. Importing Triton after Mesa has loaded its LLVM crashes the process with a segmentation
    fault (seen with torch 2.15 and Mesa's LLVM 15); in the other order both work. Every renderer
    of lifd lives under this package, so importing it first settles the order.
    """
    if importlib.util.find_spec("triton") is not None:
        importlib.import_module("triton")


_load_triton_before_gl()
