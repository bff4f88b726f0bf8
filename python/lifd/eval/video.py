"""MP4 videos of rollouts through OpenCV (``cv2.VideoWriter`` with the ``mp4v`` codec)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import numpy.typing as npt

from lifd.errors import InvalidDtypeError, ShapeError, StoreIOError

__all__ = ["read_video", "write_video"]


def write_video(path: str | os.PathLike[str], frames: npt.ArrayLike, fps: float = 10.0) -> Path:
    """Write RGB frames as an MP4 file.

    Args:
        path: the ``.mp4`` file (its folder is created).
        frames: (T, H, W, 3) uint8 RGB, T >= 1.
        fps: frames per second (the policy rate).

    Returns:
        The path written.

    Raises:
        ShapeError: not (T, H, W, 3) with T >= 1.
        InvalidDtypeError: not uint8.
        StoreIOError: OpenCV could not open or write the file.
    """
    import cv2

    arr = np.asarray(frames)
    if arr.ndim != 4 or arr.shape[-1] != 3 or arr.shape[0] < 1:
        raise ShapeError(f"video frames must be (T, H, W, 3) with T >= 1, got {arr.shape}")
    if arr.dtype != np.uint8:
        raise InvalidDtypeError(f"video frames must be uint8, got {arr.dtype}")
    if not fps > 0:
        raise ShapeError(f"fps must be positive, got {fps!r}")
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    height, width = int(arr.shape[1]), int(arr.shape[2])
    fourcc = cv2.VideoWriter.fourcc(*"mp4v")
    writer = cv2.VideoWriter(str(out), fourcc, float(fps), (width, height))
    if not writer.isOpened():
        raise StoreIOError(f"OpenCV could not open an mp4v writer for {out}")
    try:
        for frame in arr:
            writer.write(np.ascontiguousarray(frame[:, :, ::-1]))  # RGB -> BGR
    finally:
        writer.release()
    if not out.is_file() or out.stat().st_size == 0:
        raise StoreIOError(f"OpenCV wrote nothing to {out}")
    return out


def read_video(path: str | os.PathLike[str]) -> npt.NDArray[np.uint8]:
    """Read a video back as RGB frames.

    Args:
        path: a video file OpenCV can decode.

    Returns:
        (T, H, W, 3) uint8 RGB.

    Raises:
        StoreIOError: the file is missing, unreadable or holds no frames.
    """
    import cv2

    if not Path(path).is_file():
        raise StoreIOError(f"no such video: {path}")
    cap = cv2.VideoCapture(str(path))
    frames = []
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            frames.append(frame[:, :, ::-1])
    finally:
        cap.release()
    if not frames:
        raise StoreIOError(f"{path} holds no decodable frames")
    return np.ascontiguousarray(np.stack(frames), dtype=np.uint8)
