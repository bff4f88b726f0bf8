"""Side-by-side timing of streaming control under load, measured by the simulated UR5e.

Starts ``lifd sim-robot`` (UR5e, e-Series controller at 500 Hz, ``--timing-json``) as a
subprocess, loads the machine (a busy process on the other core, and in the client process a
Python thread spinning with the GIL), and runs in turn, ``--seconds`` each (default 60):

- ``dp125``, the baseline: a Diffusion Policy-style Python loop (docs/dp-baseline.md §1) driving
  ur_rtde's ``RTDEControlInterface.servoL`` at 125 Hz (``initPeriod`` / ``waitPeriod``,
  lookahead 0.1 s, gain 300), sampling a piecewise-linear pose plan with DP's
  ``schedule_waypoint`` rules each cycle, reading DP's eight state getters and writing them to
  a ring buffer, with a 10 Hz chunked policy stream (a 5 cm circle, a chunk of 7 waypoints
  every 0.6 s, each chunk off by up to 3 mm) fed into the loop;
- ``lifd125`` and ``lifd500``: our Rust loop through ``lifd.control.robot.UR5eController``
  at 125 and 500 Hz with the same policy stream sent by ``schedule_waypoint`` from the main
  thread (printed as "not available yet" when the module does not import).

The simulator stamps every output (state) package it sends and every input package it reads
(``lifd.sim.timing``): command latency is, for each state package, the delay until the
next command arrives; a period without a command is a state package that got none; sequence
echo loss counts sequence numbers (our protocol's ``input_int_register_24``) the controller
never consumed (ur_rtde sends none: n/a). The targets (docs/rtde.md §11.4): p99 < 2 ms and max
< 6 ms, zero periods without a command, zero sequence-echo loss over 60 s at 125 Hz.

The GIL spinner lives in the process that runs the loop, for both: DP runs its controller in
a process of its own, so in a real DP deployment it is the policy process that holds the GIL
and the baseline's numbers here are a harsher case than DP's own set-up (``--no-spin`` runs
without it). Timings depend on the machine and on everything else running on it; the machine
(``lscpu`` model, cores, load averages) is printed with the table.

``--rt-priority N`` runs our loop thread under SCHED_FIFO at N (``ControlLimits.rt_priority``;
needs CAP_SYS_NICE or ``ulimit -r``); the baseline runs as Diffusion Policy runs it, without.

The runs so far (machines, loads, options and tables) are in docs/experiments.md; the numbers
depend on the machine and its load, so compare only runs made side by side.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

HOST = "127.0.0.1"
POLICY_DT = 0.1
STEPS_PER_INFERENCE = 6
CHUNK = 7  # waypoints kept per chunk (8 predicted, the first one already late)
RADIUS, REVOLUTION_HZ, DISAGREEMENT = 0.05, 0.25, 0.003
CASES = {"dp125": ("dp", 125.0), "lifd125": ("lifd", 125.0), "lifd500": ("lifd", 500.0)}


# --- the policy stream and DP's interpolator -------------------------------------------------


class PolicyStream:
    """The 10 Hz chunked stream: a circle in the base's x-y plane starting at ``pose0``.

    Args:
        pose0: (6,) start pose [m, rotation vector rad]; the orientation is kept.
        t0: monotonic time [s] the circle starts.
        seed: seed of the chunk offsets.
    """

    def __init__(self, pose0: list[float], t0: float, seed: int = 4) -> None:
        self.pose0 = np.asarray(pose0, dtype=np.float64)
        self.t0 = t0
        self.rng = np.random.default_rng(seed)

    def chunk(self, now: float) -> list[tuple[float, np.ndarray]]:
        """One chunk of `CHUNK` (time, (6,) pose) waypoints 0.1 s apart after ``now``."""
        offset = self.rng.uniform(-DISAGREEMENT, DISAGREEMENT, size=3)
        out = []
        for k in range(1, CHUNK + 1):
            t = now + k * POLICY_DT
            w = 2.0 * math.pi * REVOLUTION_HZ * (t - self.t0)
            pose = self.pose0.copy()
            pose[0] += RADIUS * (math.cos(w) - 1.0) + offset[0]
            pose[1] += RADIUS * math.sin(w) + offset[1]
            pose[2] += offset[2]
            out.append((t, pose))
        return out


class DpPlan:
    """DP's pose plan: piecewise-linear waypoints held at the ends, ``schedule_waypoint``
    rules and speed caps of docs/dp-baseline.md §1 (the rotation vector is interpolated linearly,
    exact for the constant orientation of this stream).

    Args:
        t: monotonic time [s] of the start pose.
        pose: (6,) start pose.
    """

    MAX_POS_SPEED = 0.25 * math.sqrt(3.0)  # m/s, RealEnv

    def __init__(self, t: float, pose: np.ndarray) -> None:
        self.times = np.array([t])
        self.poses = np.asarray(pose, dtype=np.float64).reshape(1, 6)

    def __call__(self, t: float) -> np.ndarray:
        """(6,) pose at time ``t``."""
        return np.array([np.interp(t, self.times, self.poses[:, i]) for i in range(6)])

    def schedule_waypoint(
        self, pose: np.ndarray, t: float, curr_time: float, last_waypoint_time: float
    ) -> None:
        """Append ``pose`` at ``t`` (ignored when not after ``curr_time``)."""
        if t <= curr_time:
            return
        end = max(last_waypoint_time, curr_time) if t > last_waypoint_time else curr_time
        end = min(end, t)
        start = min(max(self.times[0], curr_time), end)
        keep = (self.times > start) & (self.times < end)
        times = np.unique(np.concatenate([[start], self.times[keep], [end]]))
        poses = np.stack([self(x) for x in times])
        duration = max(
            t - end, float(np.linalg.norm(pose[:3] - poses[-1, :3])) / self.MAX_POS_SPEED
        )
        if duration <= 0.0:
            poses[-1] = pose
            self.times, self.poses = times, poses
            return
        self.times = np.append(times, end + duration)
        self.poses = np.vstack([poses, pose])


def _spin(stop: threading.Event) -> None:
    """Hold the GIL as much as the interpreter lets a thread (pure-Python busy loop)."""
    n = 0
    while not stop.is_set():
        n += 1


@contextmanager
def _gil_spinner(enabled: bool) -> Iterator[None]:
    stop = threading.Event()
    thread = threading.Thread(target=_spin, args=(stop,), daemon=True)
    if enabled:
        thread.start()
    try:
        yield
    finally:
        stop.set()
        if enabled:
            thread.join()


def _stats_ms(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p99": None, "max": None}
    a = 1e3 * np.asarray(values)
    return {
        "p50": float(np.quantile(a, 0.5)),
        "p99": float(np.quantile(a, 0.99)),
        "max": float(a.max()),
    }


# --- the cases (run in a child process each) -------------------------------------------------


def run_dp(seconds: float, frequency: float, spin: bool) -> dict[str, Any]:
    """The baseline loop; returns its window and client-side loop periods."""
    import rtde_control
    import rtde_receive

    dt = 1.0 / frequency
    control = rtde_control.RTDEControlInterface(HOST, frequency)
    receive = rtde_receive.RTDEReceiveInterface(HOST, frequency)
    pose0 = receive.getActualTCPPose()
    t0 = time.monotonic()
    stream, plan = PolicyStream(pose0, t0), DpPlan(t0, np.asarray(pose0))
    last_waypoint_time = t0
    ring = np.zeros((math.ceil(frequency * 0.2 * 1.5) + 30, 8, 6))
    getters = [
        receive.getActualTCPPose,
        receive.getActualTCPSpeed,
        receive.getActualQ,
        receive.getActualQd,
        receive.getTargetTCPPose,
        receive.getTargetTCPSpeed,
        receive.getTargetQ,
        receive.getTargetQd,
    ]
    periods: list[float] = []
    failures = 0
    with _gil_spinner(spin):
        begin = time.monotonic()
        end, next_chunk, prev, n = begin + seconds, begin, None, 0
        while True:
            t_start = control.initPeriod()
            t_now = time.monotonic()
            if t_now >= end:
                break
            if prev is not None:
                periods.append(t_now - prev)
            prev = t_now
            if not control.servoL(plan(t_now).tolist(), 0.5, 0.5, dt, 0.1, 300):
                failures += 1
            ring[n % len(ring)] = [g() for g in getters]
            n += 1
            if t_now >= next_chunk:  # the policy's newest chunk reaches the controller
                for t, pose in stream.chunk(t_now):
                    plan.schedule_waypoint(pose, t, t_now + dt, last_waypoint_time)
                    last_waypoint_time = t
                next_chunk += STEPS_PER_INFERENCE * POLICY_DT
            control.waitPeriod(t_start)
        finish = time.monotonic()
    control.servoStop()
    control.stopScript()
    control.disconnect()
    receive.disconnect()
    return {
        "available": True,
        "window": [begin, finish],
        "client": {
            "period_ms": _stats_ms(periods),
            "late_periods": sum(p > 1.5 * dt for p in periods),
            "servo_failures": failures,
            "ticks": n,
        },
    }


def _field(obj: Any, name: str) -> Any:
    return obj.get(name) if isinstance(obj, dict) else getattr(obj, name, None)


def run_lifd(seconds: float, frequency: float, spin: bool, rt_priority: int = 0) -> dict[str, Any]:
    """Our loop (thread at SCHED_FIFO ``rt_priority``, 0: normal); window and stats, or
    ``available: False``."""
    try:
        from lifd.control.robot import ControlLimits, UR5eController
        from lifd.errors import RobotError
    except ImportError as e:
        return {"available": False, "why": f"lifd.control.robot: {e}"}
    import rtde_receive

    receive = rtde_receive.RTDEReceiveInterface(HOST)
    pose0 = receive.getActualTCPPose()
    receive.disconnect()
    try:
        limits = ControlLimits(rt_priority=rt_priority or None)
        robot = UR5eController(HOST, frequency=frequency, limits=limits)
    except AttributeError as e:  # the Python side landed before the native loop was built
        return {"available": False, "why": f"lifd._core: {e}"}
    with robot:
        stream = PolicyStream(pose0, time.monotonic())
        fault = None
        with _gil_spinner(spin):
            begin = time.monotonic()
            end = begin + seconds
            try:
                while (now := time.monotonic()) < end:
                    for t, pose in stream.chunk(now):
                        robot.schedule_waypoint(pose, t, frame="tcp")
                    time.sleep(max(0.0, now + STEPS_PER_INFERENCE * POLICY_DT - time.monotonic()))
            except RobotError as e:  # a fault the loop declared (e.g. the stream went silent)
                fault = f"after {time.monotonic() - begin:.1f} s: {e}"
            finish = time.monotonic()
        stats = robot.stats()
    names = (
        "period_p50",
        "period_p99",
        "period_max",
        "deadline_misses",
        "command_latency_p50",
        "command_latency_p99",
        "skipped_packages",
        "ticks",
        "lost_echoes",
    )
    return {
        "available": True,
        "window": [begin, finish],
        "client": {n: _field(stats, n) for n in names},
        "fault": fault,
    }


# --- the parent: simulator, load, table ------------------------------------------------------


def machine() -> dict[str, Any]:
    """CPU model, core count and load averages."""
    model = "unknown"
    lscpu = shutil.which("lscpu")
    if lscpu:
        out = subprocess.run([lscpu], capture_output=True, text=True, check=False).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                model = line.split(":", 1)[1].strip()
    return {"model": model, "cores": os.cpu_count(), "loadavg": list(os.getloadavg())}


def _sim_command() -> list[str]:
    lifd = Path(sys.executable).with_name("lifd")
    return (
        [str(lifd), "sim-robot"]
        if lifd.exists()
        else [sys.executable, "-m", "lifd.cli.main", "sim-robot"]
    )


@contextmanager
def simulator(
    json_path: Path, timeout: float, lines: list[str], rt_priority: int = 0
) -> Iterator[None]:
    """``lifd sim-robot`` at 500 Hz with timing on; stopped with SIGTERM (which writes the JSON).

    Its output after start-up is collected in ``lines`` (the tick timing JSON comes last).
    """
    cmd = [*_sim_command(), "--frequency", "500", "--timing", "--timing-json", str(json_path)]
    if rt_priority:
        cmd += ["--rt-priority", str(rt_priority)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert proc.stdout is not None
    deadline = time.monotonic() + timeout
    line = ""
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line and proc.poll() is not None:
            raise SystemExit(f"lifd sim-robot exited ({proc.returncode}) before listening")
        if "listening" in line:
            break
    else:
        proc.kill()
        raise SystemExit(f"lifd sim-robot did not come up in {timeout:g} s")
    drain = threading.Thread(target=lambda: lines.extend(proc.stdout or []), daemon=True)
    drain.start()
    try:
        yield
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
        drain.join(timeout=5)


@contextmanager
def busy_process(enabled: bool) -> Iterator[None]:
    """A process spinning on a core of its own (the other core's load)."""
    proc = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if enabled else None
    try:
        yield
    finally:
        if proc is not None:
            proc.kill()
            proc.wait()


def run_case(name: str, seconds: float, spin: bool, rt_priority: int = 0) -> dict[str, Any]:
    """One case in a fresh child process (this script with ``--child``)."""
    cmd = [sys.executable, __file__, "--child", name, "--seconds", str(seconds)]
    if not spin:
        cmd.append("--no-spin")
    if rt_priority:
        cmd += ["--rt-priority", str(rt_priority)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 300, check=False)
    for line in reversed(out.stdout.splitlines()):
        if line.startswith("RESULT "):
            result: dict[str, Any] = json.loads(line[len("RESULT ") :])
            return result
    tail = (out.stdout + out.stderr).strip().splitlines()[-5:]
    return {"available": False, "why": f"child failed ({out.returncode}): {' | '.join(tail)}"}


def sim_side(report: dict[str, Any], window: list[float]) -> dict[str, Any] | None:
    """The summary of the session that commanded most in ``window``."""
    from lifd.sim import timing as sim_timing

    best = None
    for s in report["sessions"]:
        summary = sim_timing.summarize(s["outputs"], s["inputs"], s["seqs"], *window)
        if summary["inputs"] and (best is None or summary["inputs"] > best["inputs"]):
            best = summary
    return best


def _fmt(v: Any, digits: int = 2) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def table(
    results: dict[str, dict[str, Any]], info: dict[str, Any], args: argparse.Namespace
) -> str:
    """The side-by-side table as text."""
    names = list(results)
    rows: list[tuple[str, Callable[[dict[str, Any]], Any]]] = [
        ("command latency p50 [ms] (sim)", lambda r: r["sim"]["latency_ms"]["p50"]),
        ("command latency p99 [ms] (sim)", lambda r: r["sim"]["latency_ms"]["p99"]),
        ("command latency max [ms] (sim)", lambda r: r["sim"]["latency_ms"]["max"]),
        ("state packages (periods)", lambda r: r["sim"]["periods"]),
        ("periods without a command", lambda r: r["sim"]["no_command_periods"]),
        ("commands superseded", lambda r: r["sim"]["superseded"]),
        ("sequence-echo loss", lambda r: r["sim"]["seq_lost"]),
        ("sim output period max [ms]", lambda r: r["sim"]["output_period_ms"]["max"]),
        ("client period p50 [ms]", lambda r: _client(r, "p50")),
        ("client period p99 [ms]", lambda r: _client(r, "p99")),
        ("client period max [ms]", lambda r: _client(r, "max")),
        ("client late / deadline misses", lambda r: _client(r, "misses")),
        ("client lost echoes", lambda r: r["client"].get("lost_echoes")),
    ]
    width = max(len(r[0]) for r in rows) + 2
    lines = [
        f"machine: {info['model']}, {info['cores']} cores; load average before "
        f"{' '.join(f'{x:.2f}' for x in info['loadavg'])}, after "
        f"{' '.join(f'{x:.2f}' for x in info['loadavg_after'])}",
        f"load: {'a GIL-spinning thread in the loop process, ' if args.spin else ''}"
        f"{'a busy process; ' if args.busy else ''}{args.seconds:g} s per case; simulator "
        "UR5e e-Series at 500 Hz"
        + (f", tick thread SCHED_FIFO {args.sim_rt_priority}" if args.sim_rt_priority else "")
        + (f"; our loop thread SCHED_FIFO {args.rt_priority}" if args.rt_priority else ""),
        "",
        "".ljust(width) + "".join(n.rjust(14) for n in names),
    ]
    for label, get in rows:
        cells = []
        for n in names:
            r = results[n]
            if not r.get("available") or r.get("sim") is None:
                cells.append("-")
                continue
            try:
                cells.append(_fmt(get(r)))
            except (KeyError, TypeError):
                cells.append("n/a")
        lines.append(label.ljust(width) + "".join(c.rjust(14) for c in cells))
    for n in names:
        if not results[n].get("available"):
            lines.append(f"{n}: not available yet ({results[n].get('why', '')})")
        elif results[n].get("sim") is None:
            lines.append(f"{n}: the simulator saw no commands in the case's window")
        if results[n].get("fault"):
            lines.append(f"{n}: the loop faulted {results[n]['fault']}")
    ticks = info.get("sim_ticks")
    if ticks and "interval_max" in ticks:
        lines.append(
            f"simulator tick ({1e3 * ticks['period']:g} ms, whole run): interval p99 "
            f"{1e3 * ticks['interval_p99']:.2f} ms, max {1e3 * ticks['interval_max']:.2f} ms, "
            f"late by more than a period {ticks['late_over_period']:.0f} times"
        )
    lines.append(
        "targets (docs/rtde.md §11.4): latency p99 < 2 ms, max < 6 ms, "
        "0 periods without a command, 0 sequence-echo loss at 125 Hz"
    )
    return "\n".join(lines)


def _client(r: dict[str, Any], what: str) -> Any:
    c = r["client"]
    if "period_ms" in c:  # the baseline's own measurement
        return c["late_periods"] if what == "misses" else c["period_ms"][what]
    if what == "misses":
        return c.get("deadline_misses")
    v = c.get(f"period_{what}")
    return None if v is None else 1e3 * v  # the controller's stats are in seconds


def main(argv: list[str] | None = None) -> int:
    """Parse options; run the child case or the whole benchmark."""
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--seconds", type=float, default=60.0, help="per case (default 60)")
    p.add_argument(
        "--cases", default=",".join(CASES), help=f"comma-separated, of {', '.join(CASES)}"
    )
    p.add_argument("--no-spin", dest="spin", action="store_false", help="no GIL-spinning thread")
    p.add_argument("--no-busy", dest="busy", action="store_false", help="no busy process")
    p.add_argument("--sim-timeout", type=float, default=180.0, help="simulator start-up limit [s]")
    p.add_argument(
        "--sim-rt-priority",
        type=int,
        default=0,
        metavar="N",
        help="run the simulator's tick thread SCHED_FIFO at N (its --rt-priority; default off)",
    )
    p.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="N",
        help="run our loop thread SCHED_FIFO at N (ControlLimits.rt_priority; default off; "
        "the dp125 baseline runs as Diffusion Policy does, without)",
    )
    p.add_argument("--json", type=Path, help="also write the results here")
    p.add_argument("--child", choices=list(CASES), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        kind, hz = CASES[args.child]
        if kind == "dp":
            result = run_dp(args.seconds, hz, args.spin)
        else:
            result = run_lifd(args.seconds, hz, args.spin, args.rt_priority)
        print("RESULT " + json.dumps(result), flush=True)
        return 0
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = sorted(set(cases) - set(CASES))
    if unknown:
        p.error(f"unknown cases {unknown}; choose from {sorted(CASES)}")
    info = machine()
    results: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        json_path = Path(tmp) / "sim_timing.json"
        sim_lines: list[str] = []
        sim = simulator(json_path, args.sim_timeout, sim_lines, args.sim_rt_priority)
        with sim, busy_process(args.busy):
            for name in cases:
                print(f"running {name} for {args.seconds:g} s ...", file=sys.stderr, flush=True)
                results[name] = run_case(name, args.seconds, args.spin, args.rt_priority)
        report = json.loads(json_path.read_text()) if json_path.exists() else {"sessions": []}
    for r in results.values():
        if r.get("available"):
            r["sim"] = sim_side(report, r["window"])
    info["loadavg_after"] = list(os.getloadavg())
    info["sim_ticks"] = next(
        (json.loads(x) for x in reversed(sim_lines) if x.startswith("{")), None
    )
    print(table(results, info, args))
    if args.json:
        args.json.write_text(json.dumps({"machine": info, "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
