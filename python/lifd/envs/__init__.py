"""Simulated worlds and their geometric ground truth.

- :mod:`lifd.envs.cameras`: the seven-view camera rig, intrinsics and extrinsics in one OpenCV
  convention, projection and unprojection (pure NumPy; MuJoCo models are only read or written).
- :mod:`lifd.envs.render`: a single-pass MuJoCo RGB-D (+ segmentation) renderer, metric depth,
  multi-view frames with their cameras, and body-anchored point tracks with visibility.
- :mod:`lifd.envs.occlusion`: the evaluation perturbations: random square occluders, a fixed gray
  ROI mask over chosen steps, and camera-extrinsic shifts.

The task worlds (the UR5e tabletop, the MetaWorld wrapper) build on these modules.
"""
