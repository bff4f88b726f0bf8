"""Image sources for deployment: the task simulator's camera endpoint or an OpenCV camera.

``--camera`` names one:

* ``sim://HOST:PORT``: `SimCamera`, the endpoint of ``lifd sim-robot --task``
  (`lifd.sim.camera`). Each `SimCamera.read` asks for a frame captured at the
  simulator's next tick; its capture time is the controller clock, turned into host time with
  the control loop's clock offset (`lifd.control.robot.RobotState.clock_offset`). The frame
  also carries the task's success flag, instruction and (for a mirroring scripted expert) the
  world's state.
* ``opencv:INDEX`` (or ``opencv:/dev/video0``, a file or URL): `OpenCVCamera`, through
  ``cv2.VideoCapture``; the capture time is the host time when the frame was read.

Frames are RGB ``(H, W, 3)`` uint8; `fit_image` centre-crops and resizes them to the policy's
input size when asked.
"""

from __future__ import annotations

import contextlib
import socket
import time
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from lifd.control.camera_wire import read_reply
from lifd.errors import CameraError, ConfigError

__all__ = [
    "CameraError",
    "CameraSource",
    "Frame",
    "OpenCVCamera",
    "SimCamera",
    "fit_image",
    "open_camera",
]

Image = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class Frame:
    """One image and when it was taken.

    Attributes:
        rgb: (H, W, 3) uint8.
        time: capture time, host ``time.monotonic()`` seconds.
        scene: the simulator's header for this frame (``success``, ``failed``,
            ``instruction``, ``task``, ``seed``, ``time`` on the controller clock, ``qpos``
            ...), None from a real camera.
    """

    rgb: Image
    time: float
    scene: dict[str, Any] | None = None


class CameraSource(Protocol):
    """What the deploy loop reads images from."""

    name: str

    def read(self, clock_offset: float) -> Frame:
        """The newest frame; ``clock_offset`` is host minus controller time [s]."""
        ...

    def close(self) -> None:
        """Release the device or connection."""
        ...


def fit_image(rgb: Image, size: tuple[int, int] | None) -> Image:
    """Centre-crop ``rgb`` to the aspect of ``size`` = (W, H) and resize (area filter).

    Args:
        rgb: (h, w, 3) uint8.
        size: (W, H) wanted, or None to keep the image as it is.

    Returns:
        (H, W, 3) uint8 (``rgb`` itself when it already has that size).
    """
    if size is None or (rgb.shape[1], rgb.shape[0]) == tuple(size):
        return rgb
    import cv2

    w, h = size
    ih, iw = rgb.shape[:2]
    scale = min(iw / w, ih / h)
    cw, ch = round(w * scale), round(h * scale)
    x0, y0 = (iw - cw) // 2, (ih - ch) // 2
    crop = rgb[y0 : y0 + ch, x0 : x0 + cw]
    out = cv2.resize(crop, (w, h), interpolation=cv2.INTER_AREA)
    return np.asarray(out, dtype=np.uint8)


class SimCamera:
    """The task simulator's camera endpoint (see `lifd.sim.camera`).

    Args:
        host: the simulator's host.
        port: its camera port.
        timeout: connect and per-request timeout [s].

    Raises:
        CameraError: nothing listens there, or it does not answer as the endpoint does.
    """

    def __init__(self, host: str, port: int, timeout: float = 5.0) -> None:
        self.name = f"sim://{host}:{port}"
        try:
            self._sock = socket.create_connection((host, port), timeout=timeout)
        except OSError as exc:
            raise CameraError(
                f"camera {self.name}: cannot connect ({exc}); is `lifd sim-robot --task ...` "
                "running with that --camera-port?"
            ) from exc
        self._stream = self._sock.makefile("rb")
        self.info = self._request("INFO")[0]

    def _request(self, line: str) -> tuple[dict[str, Any], bytes]:
        try:
            self._sock.sendall((line + "\n").encode())
            header, payload = read_reply(self._stream)
        except (OSError, ConnectionError) as exc:
            raise CameraError(f"camera {self.name}: {line} failed: {exc}") from exc
        if not header.get("ok"):
            raise CameraError(f"camera {self.name}: {line} refused: {header.get('error')}")
        return header, payload

    def read(self, clock_offset: float) -> Frame:
        """A frame from the simulator's next tick, stamped in host time.

        Args:
            clock_offset: host minus controller time [s] (the control loop's estimate).

        Raises:
            CameraError: the endpoint failed or went away.
        """
        header, payload = self._request("FRAME")
        h, w = int(header["height"]), int(header["width"])
        rgb = np.frombuffer(payload, dtype=np.uint8).reshape(h, w, 3).copy()  # writable
        return Frame(rgb=rgb, time=float(header["time"]) + clock_offset, scene=header)

    def reset(self, seed: int) -> dict[str, Any]:
        """Start the simulator's episode of reset seed ``seed`` (stops its running program).

        Returns:
            ``{"instruction", "task", "seed", "episode"}``.
        """
        return self._request(f"RESET {int(seed)}")[0]

    def close(self) -> None:
        """Close the connection."""
        with contextlib.suppress(OSError):
            self._stream.close()
            self._sock.close()


class OpenCVCamera:
    """A camera through ``cv2.VideoCapture`` (index, device path, file or URL).

    Args:
        source: an int index or a path / URL.

    Raises:
        CameraError: OpenCV cannot open it or read a first frame.
    """

    def __init__(self, source: int | str) -> None:
        import cv2

        self.name = f"opencv:{source}"
        self._cap = cv2.VideoCapture(source)
        if not self._cap.isOpened():
            self._cap.release()
            raise CameraError(f"camera {self.name}: OpenCV cannot open it (no such device?)")
        self.read(0.0)  # fail now, not at the first step

    def read(self, clock_offset: float) -> Frame:
        """The next frame, RGB, stamped with the host time it was read.

        ``clock_offset`` is unused: the host clock is the one the control loop uses too.

        Raises:
            CameraError: no frame.
        """
        del clock_offset
        import cv2

        ok, bgr = self._cap.read()
        t = time.monotonic()
        if not ok or bgr is None:
            raise CameraError(f"camera {self.name}: no frame (device gone or end of stream)")
        rgb = np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)
        return Frame(rgb=rgb, time=t)

    def close(self) -> None:
        """Release the device."""
        self._cap.release()


def open_camera(spec: str, timeout: float = 5.0) -> SimCamera | OpenCVCamera:
    """Open the image source a ``--camera`` value names (see the module docstring).

    Raises:
        ConfigError: a value of neither form.
        CameraError: the source cannot be opened.
    """
    if spec.startswith("sim://"):
        host, sep, port = spec[len("sim://") :].rpartition(":")
        if not sep or not host or not port.isdigit():
            raise ConfigError(
                f"--camera {spec!r}: write sim://HOST:PORT, e.g. sim://127.0.0.1:30010"
            )
        return SimCamera(host, int(port), timeout)
    if spec.startswith("opencv:"):
        rest = spec[len("opencv:") :]
        if not rest:
            raise ConfigError(f"--camera {spec!r}: write opencv:INDEX or opencv:PATH")
        return OpenCVCamera(int(rest) if rest.isdigit() else rest)
    raise ConfigError(f"--camera {spec!r}: use sim://HOST:PORT or opencv:INDEX")
