"""``lifd sim-robot``: the simulated UR5e that speaks RTDE, until Ctrl-C.

With ``--task FAMILY`` the arm lives in that family's tabletop world (episode ``--seed``;
`lifd.sim.task`), commands its gripper through RTDE register 40 and serves the policy
camera on ``--camera-port`` (`lifd.sim.camera`), which is what ``lifd deploy`` talks to.

Also runnable on its own: ``python -m lifd.cli.sim_robot_cmd [options]``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import sys
import threading
from collections.abc import Sequence
from typing import Any, Literal

from lifd.errors import ConfigError


def register(sub: Any) -> None:  # noqa: ANN401 - argparse's subparsers action is private
    """Registers ``lifd sim-robot``."""
    parser = sub.add_parser(
        "sim-robot",
        help="a simulated UR5e (MuJoCo) speaking RTDE, dashboard and script ingest",
        description="Listens on 127.0.0.1 only: RTDE 30004, dashboard 29999, script ingest "
        "30001-30003 (ur_rtde needs these three fixed ports). Runs until Ctrl-C.",
    )
    add_arguments(parser)
    parser.set_defaults(run=run)


def _names(values: list[str] | None) -> frozenset[str]:
    return frozenset(n.strip() for v in values or [] for n in v.split(",") if n.strip())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``lifd sim-robot`` (shared with the module's own ``main``)."""
    net = parser.add_argument_group("ports")
    net.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    net.add_argument("--rtde-port", type=int, default=30004)
    net.add_argument("--dashboard-port", type=int, default=29999)
    net.add_argument(
        "--script-ports", type=int, nargs="+", default=[30001, 30002, 30003], metavar="PORT"
    )
    net.add_argument(
        "--camera-port", type=int, default=30010, help="camera endpoint (with --task; 30010)"
    )
    net.add_argument("--free-ports", action="store_true", help="let the OS pick every port")
    task = parser.add_argument_group("task scene")
    task.add_argument(
        "--task",
        default=None,
        help="put the arm in a UR5e task world (OM, SA, HTR, LR) with a camera endpoint",
    )
    task.add_argument(
        "--scene",
        default="full",
        help="the task world's variation: full (default) or plain (fixed lighting, no "
        "distractors), as the policy was trained",
    )
    task.add_argument(
        "--camera-size",
        type=int,
        nargs="+",
        default=[112],
        metavar="PX",
        help="policy camera size: N (square) or W H (default 112)",
    )
    sim = parser.add_argument_group("controller")
    sim.add_argument(
        "--frequency",
        type=float,
        choices=[125.0, 500.0],
        default=500.0,
        help="controller rate: 125 = CB3 (8 ms tick), 500 = e-Series (2 ms tick; default)",
    )
    sim.add_argument(
        "--servoj",
        choices=["ideal", "dynamic"],
        default=None,
        help="ideal: the arm is the servoj reference (default); dynamic: computed-torque "
        "tracking (default and required with --task)",
    )
    sim.add_argument("--version", help="URControl version the 'v' request answers, e.g. 5.9.0.0")
    sim.add_argument("--boot-offset", type=float, default=100.0, help="controller clock start [s]")
    sim.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="N",
        help="run the tick thread and the RTDE reader threads SCHED_FIFO at priority N (needs "
        "CAP_SYS_NICE; default off)",
    )
    flt = parser.add_argument_group("fault injection")
    flt.add_argument("--reject-v2", action="store_true", help="refuse RTDE protocol 2")
    flt.add_argument("--not-found", action="append", metavar="NAMES", help="answer NOT_FOUND")
    flt.add_argument("--in-use", action="append", metavar="NAMES", help="answer IN_USE")
    flt.add_argument(
        "--text-at",
        action="append",
        metavar="POINTS",
        help="unsolicited text message at: connect, V, v, O, I, S, P",
    )
    flt.add_argument("--data-before-start-ack", action="store_true")
    flt.add_argument("--data-before-pause-ack", action="store_true")
    flt.add_argument(
        "--skip-every", type=int, default=0, metavar="N", help="drop every N-th output"
    )
    flt.add_argument("--burst", type=int, default=1, metavar="N", help="write N outputs at once")
    flt.add_argument("--delay", type=float, default=0.0, metavar="S", help="output latency [s]")
    flt.add_argument("--jitter", type=float, default=0.0, metavar="S", help="random extra [s]")
    flt.add_argument("--silence-after", type=float, metavar="S", help="stop output S s after S")
    flt.add_argument("--silence-for", type=float, default=math.inf, metavar="S")
    flt.add_argument("--drop-inputs-every", type=int, default=0, metavar="N")
    flt.add_argument("--input-id-offset", type=int, default=0, metavar="N")
    flt.add_argument("--protective-stop-at", type=float, metavar="S")
    flt.add_argument("--estop-at", type=float, metavar="S")
    flt.add_argument("--script-never-runs", action="store_true")
    flt.add_argument("--program-stops-after", type=float, metavar="S")
    flt.add_argument(
        "--seed",
        type=int,
        default=0,
        help="the first episode's reset seed (with --task) and the jitter's random numbers",
    )
    parser.add_argument("--log-level", default="WARNING", help="Python logging level")
    parser.add_argument(
        "--timing", action="store_true", help="print the tick timing (JSON) on exit"
    )
    parser.add_argument(
        "--timing-json",
        metavar="PATH",
        help="record each RTDE session's command timing; written as JSON to PATH on exit",
    )


def config_from_args(args: argparse.Namespace) -> Any:  # noqa: ANN401 - avoids a heavy import
    """The `ServerConfig` the options describe."""
    from lifd.sim.controller import ControllerConfig
    from lifd.sim.faults import FaultConfig
    from lifd.sim.server import ServerConfig
    from lifd.sim.state import series_for_frequency

    version = None
    if args.version:
        parts = [int(p) for p in args.version.split(".")]
        if not 1 <= len(parts) <= 4:
            raise ConfigError(f"--version takes major.minor.bugfix.build, not {args.version}")
        major, minor, bugfix, build = [*parts, 0, 0, 0][:4]
        version = (major, minor, bugfix, build)
    faults = FaultConfig(
        reject_v2=args.reject_v2,
        not_found=_names(args.not_found),
        in_use=_names(args.in_use),
        text_at=_names(args.text_at),
        data_before_start_ack=args.data_before_start_ack,
        data_before_pause_ack=args.data_before_pause_ack,
        output_skip_every=args.skip_every,
        output_burst=args.burst,
        output_delay=args.delay,
        output_jitter=args.jitter,
        silence_after=args.silence_after,
        silence_for=args.silence_for,
        drop_input_every=args.drop_inputs_every,
        input_id_offset=args.input_id_offset,
        protective_stop_at=args.protective_stop_at,
        estop_at=args.estop_at,
        script_never_runs=args.script_never_runs,
        program_stops_after=args.program_stops_after,
        seed=args.seed,
    )
    physics: Literal["ideal", "dynamic"] = args.servoj or ("dynamic" if args.task else "ideal")
    if args.task and physics != "dynamic":
        raise ConfigError("--task needs --servoj dynamic (objects only move under real physics)")
    controller = ControllerConfig(
        series=series_for_frequency(args.frequency),
        physics=physics,
        boot_offset=args.boot_offset,
        version=version,
        rt_priority=args.rt_priority,
    )
    cfg = ServerConfig(
        host=args.host,
        rtde_port=args.rtde_port,
        dashboard_port=args.dashboard_port,
        script_ports=tuple(args.script_ports),
        controller=controller,
        faults=faults,
    )
    return cfg.with_free_ports() if args.free_ports else cfg


def run(args: argparse.Namespace) -> int:
    """Executes ``lifd sim-robot``: serve until SIGINT/SIGTERM."""
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )
    # BLAS threads only add latency to the tiny products of the tick, and a short GIL switch
    # interval lets the tick thread in quickly when a session thread holds the GIL
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    sys.setswitchinterval(0.0005)
    from lifd.sim.server import SimServer

    cfg = config_from_args(args)
    if args.timing_json:
        from lifd.sim import timing as sim_timing

        sim_timing.enable(args.timing_json)
    task_sim: Any = None
    if args.task:
        from lifd.sim.app import TaskSimulator

        size = args.camera_size
        if len(size) not in (1, 2):
            raise ConfigError(f"--camera-size takes N or W H, got {size}")
        camera_port = 0 if args.free_ports else args.camera_port
        task_sim = TaskSimulator(
            cfg,
            args.task,
            args.seed,
            (size[0], size[-1]),
            camera_port=camera_port,
            scene=args.scene,
        )
        server = task_sim.server
    else:
        server = SimServer(cfg)
    try:
        if task_sim is not None:
            task_sim.start()
        else:
            server.start()
    except OSError as e:
        raise ConfigError(f"cannot listen: {e}") from e
    done = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        done.set()

    signal.signal(signal.SIGTERM, on_signal)
    ctl = cfg.controller
    p = server.ports
    scripts = " ".join(str(v) for k, v in sorted(p.items()) if k.startswith("script"))
    print(
        f"lifd sim-robot: {ctl.series.name} at {ctl.series.frequency:g} Hz, servoj {ctl.physics}, "
        f"URControl {'.'.join(map(str, ctl.controller_version))}; listening on {cfg.host}: "
        f"rtde {p['rtde']} dashboard {p['dashboard']} script {scripts}"
        + (
            f" camera {task_sim.camera_port}; task {task_sim.scene.task} seed {args.seed}"
            if task_sim is not None
            else ""
        ),
        flush=True,
    )
    try:
        while not done.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        timing = server.controller.timing()
        if task_sim is not None:
            task_sim.close()
        else:
            server.close()
        if args.timing_json:
            sim_timing.write()
    if args.timing:
        print(json.dumps(timing), flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m lifd.cli.sim_robot_cmd``: the same command without the ``lifd`` wrapper."""
    parser = argparse.ArgumentParser(prog="lifd sim-robot", description=__doc__)
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except ConfigError as e:
        print(f"lifd sim-robot: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
