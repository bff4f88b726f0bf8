"""The one image path into the encoder, shared by training caches, the policy and the teacher.

Camera images are ``(H, W, 3)`` uint8; the encoder E takes ``(3, S, S)`` floats in [0, 1] with
``S = encoder.image_size``. Images of another size are resized (bilinear, antialiased, then
clamped back into [0, 1]), so a non-square image is stretched, not cropped: crop before calling
if the aspect ratio matters. Training and deployment go through this function alone, so what the
policy sees when it acts is what it saw when it learned.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from numpy.typing import NDArray
from torch import Tensor

from lifd.errors import InvalidDtypeError, ShapeError

__all__ = ["images_to_tensor"]


def images_to_tensor(
    images: NDArray[Any] | Tensor,
    size: int,
    *,
    device: torch.device | str | None = None,
    name: str = "images",
) -> Tensor:
    """u8 images to the encoder's input: float in [0, 1], channels first, resized.

    Args:
        images: (..., H, W, 3) uint8, at least one image, H and W > 0.
        size: the encoder's square input side (``encoder.image_size``).
        device: where the result lives (None: where ``images`` are; arrays: the CPU); the
            bytes move before the conversion, so a GPU converts and resizes.
        name: what to call ``images`` in an error message.

    Returns:
        (..., 3, size, size) float32.

    Raises:
        InvalidDtypeError: not uint8.
        ShapeError: not (..., H, W, 3), or an empty axis.
    """
    if isinstance(images, Tensor):
        x = images
    else:
        array = np.asarray(images)
        if array.dtype != np.uint8:
            raise InvalidDtypeError(f"{name} must be uint8, got {array.dtype}")
        array = np.ascontiguousarray(array)
        if not array.flags.writeable:  # memory-mapped store reads: torch wants its own bytes
            array = array.copy()
        x = torch.from_numpy(array)
    if x.dtype != torch.uint8:
        raise InvalidDtypeError(f"{name} must be uint8, got {x.dtype}")
    if x.ndim < 3 or x.shape[-1] != 3 or 0 in x.shape:
        raise ShapeError(f"{name} must be (..., H, W, 3) with no empty axis, got {tuple(x.shape)}")
    if device is not None:
        x = x.to(device)
    lead = x.shape[:-3]
    flat = x.reshape(-1, *x.shape[-3:]).permute(0, 3, 1, 2).float().div_(255.0)
    if flat.shape[-2:] != (size, size):
        flat = F.interpolate(
            flat, size=(size, size), mode="bilinear", align_corners=False, antialias=True
        ).clamp_(0.0, 1.0)
    return flat.reshape(*lead, 3, size, size)
