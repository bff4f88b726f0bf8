"""The task simulator's camera endpoint: the policy camera's frames over TCP on 127.0.0.1.

The protocol is `lifd.control.camera_wire`'s. All rendering runs on one thread (the camera
thread owns the OpenGL context); requests from several connections are served in turn.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import socket
import threading
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any

from lifd.control.camera_wire import encode_header
from lifd.sim.task import Capture, TaskScene

log = logging.getLogger("lifd.sim")

__all__ = ["CameraServer", "frame_header"]


def frame_header(cap: Capture) -> dict[str, Any]:
    """The JSON header of a `Capture` (the image follows it)."""
    h, w = cap.rgb.shape[:2]
    return {
        "ok": True,
        "width": int(w),
        "height": int(h),
        "nbytes": int(cap.rgb.nbytes),
        "time": cap.time,
        "success": cap.success,
        "failed": cap.failed,
        "instruction": cap.instruction,
        "task": cap.task,
        "seed": cap.seed,
        "episode": cap.episode,
        "qpos": cap.qpos.tolist(),
        "qvel": cap.qvel.tolist(),
        "mocap_pos": cap.mocap_pos.tolist(),
        "mocap_quat": cap.mocap_quat.tolist(),
    }


class CameraServer:
    """Serves a `TaskScene`'s frames, resets and info on ``host:port`` (0: a free port).

    Args:
        scene: the task scene (attached to the controller that ``call`` runs on).
        call: ``SimServer.call``: runs a function on the controller's tick thread.
        host: bind address.
        port: TCP port; 0 picks a free one (see `port`).
    """

    def __init__(
        self,
        scene: TaskScene,
        call: Callable[..., Any],
        host: str = "127.0.0.1",
        port: int = 0,
    ) -> None:
        self.scene = scene
        self.call = call
        self.host = host
        self._jobs: queue.SimpleQueue[tuple[str, Future[bytes]] | None] = queue.SimpleQueue()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind((host, port))
        self._sock.listen(8)
        self._sock.settimeout(0.1)
        self.port: int = self._sock.getsockname()[1]
        self._stop = threading.Event()
        self._conns: set[socket.socket] = set()
        self._lock = threading.Lock()
        self._threads = [
            threading.Thread(target=self._camera_loop, name="lifd-sim-camera", daemon=True),
            threading.Thread(target=self._accept_loop, name="lifd-sim-camera-accept", daemon=True),
        ]
        for t in self._threads:
            t.start()

    def close(self) -> None:
        """Stop serving: sockets closed, threads joined (idempotent)."""
        self._stop.set()
        self._jobs.put(None)
        with contextlib.suppress(OSError):
            self._sock.close()
        with self._lock:
            conns = list(self._conns)
        for c in conns:
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=5.0)

    # -- threads ---------------------------------------------------------------------------

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.settimeout(None)
            with self._lock:
                self._conns.add(conn)
            t = threading.Thread(target=self._serve, args=(conn,), daemon=True)
            t.start()

    def _serve(self, conn: socket.socket) -> None:
        try:
            stream = conn.makefile("rb")
            while not self._stop.is_set():
                line = stream.readline(4096)
                if not line:
                    break
                request = line.decode("utf-8", "replace").strip()
                if not request:
                    continue
                done: Future[bytes] = Future()
                self._jobs.put((request, done))
                conn.sendall(done.result())
        except OSError:
            pass
        finally:
            with self._lock:
                self._conns.discard(conn)
            with contextlib.suppress(OSError):
                conn.close()

    def _camera_loop(self) -> None:
        try:
            while True:
                job = self._jobs.get()
                if job is None:
                    return
                request, done = job
                try:
                    done.set_result(self._answer(request))
                except Exception as exc:  # a failed render must not end the camera thread
                    log.exception("camera request %r failed", request)
                    done.set_result(encode_header({"ok": False, "error": str(exc)}))
        finally:
            self.scene.close()

    def _answer(self, request: str) -> bytes:
        words = request.split()
        verb = words[0].upper()
        scene = self.scene
        if verb == "FRAME" and len(words) == 1:
            cap = scene.capture(self.call)
            return encode_header(frame_header(cap)) + cap.rgb.tobytes()
        if verb == "RESET" and len(words) == 2 and words[1].isdigit():
            seed = int(words[1])
            instruction = self.call(lambda c: scene.reset(c, seed), 5.0)
            if instruction is None:
                return encode_header({"ok": False, "error": "reset timed out"})
            return encode_header(
                {
                    "ok": True,
                    "instruction": instruction,
                    "task": scene.task,
                    "seed": scene.seed,
                    "episode": scene.episode,
                }
            )
        if verb == "INFO" and len(words) == 1:
            w, h = scene.image_size
            return encode_header(
                {
                    "ok": True,
                    "task": scene.task,
                    "seed": scene.seed,
                    "episode": scene.episode,
                    "instruction": scene.instruction,
                    "width": w,
                    "height": h,
                }
            )
        return encode_header(
            {"ok": False, "error": f"unknown request {request!r}; use FRAME, RESET <seed>, INFO"}
        )
