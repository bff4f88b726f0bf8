"""End-to-end policy-update latency (image in, action out) at J = 50 / 35 / 20 RF steps.

Paper Table IV: the update rate is the reciprocal of the end-to-end latency. We time
``policy.act(observation)`` on fresh observations of a running episode (the policy's own
encoder, memory update, J-step integration, slots and head, and the copy back to the host),
after a few untimed calls (allocator and kernel warm-up). ``J`` is set through the policy's
``steps`` attribute. The device is named in the output.
"""

from __future__ import annotations

import os
import platform
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lifd.errors import ConfigError
from lifd.eval.diagnostics import Diagnostic, write_diagnostic
from lifd.eval.plots import bar_plot
from lifd.eval.policies import PolicyFactory
from lifd.eval.runner import EnvFactory

__all__ = ["LATENCY_STEPS", "describe_device", "latency_sweep"]

LATENCY_STEPS: tuple[int, ...] = (50, 35, 20)
"""J values of the paper's timing sweep."""


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def describe_device(device: str = "cpu") -> str:
    """A human name of a torch device: the GPU's name for CUDA, else the CPU model and cores."""
    torch = sys.modules.get("torch")
    if device.startswith("cuda") and torch is not None and torch.cuda.is_available():
        return f"{torch.cuda.get_device_name(torch.device(device))} ({device})"
    threads = torch.get_num_threads() if torch is not None else None
    extra = f", {threads} torch threads" if threads is not None else ""
    return f"CPU {_cpu_name()} ({os.cpu_count()} cores{extra})"


def latency_sweep(
    factory: PolicyFactory,
    env: EnvFactory,
    task: str,
    out_dir: str | os.PathLike[str],
    *,
    steps: Sequence[int] = LATENCY_STEPS,
    repeats: int = 20,
    warmup: int = 3,
    device: str = "cpu",
    seed: int = 0,
    context: dict[str, Any] | None = None,
) -> Diagnostic:
    """Time ``policy.act`` at each J and write the table, JSON and a bar plot.

    Args:
        factory: builds the policy (it must have a settable ``steps`` attribute).
        env: the environment factory.
        task: the task whose observations are used.
        out_dir: the output folder.
        steps: the J values.
        repeats: timed calls per J.
        warmup: untimed calls per J before timing.
        device: the device the policy runs on (for the name in the report).
        seed: the episode's reset seed.
        context: extra report keys.

    Raises:
        ConfigError: a policy without ``steps``, or bad counts.
    """
    if repeats < 1 or warmup < 0 or not steps:
        raise ConfigError("latency needs repeats >= 1, warmup >= 0 and at least one J")
    environment = env.make(task)
    policy = factory(environment)
    if not hasattr(policy, "steps"):
        raise ConfigError("the latency sweep needs a policy with a `steps` (J) attribute")
    rows: list[list[object]] = []
    data: dict[str, Any] = {
        "context": {**(context or {}), "device": describe_device(device)},
        "task": task,
        "results": [],
    }
    try:
        for j in steps:
            setattr(policy, "steps", int(j))  # noqa: B010 - the protocol has no `steps`
            obs = environment.reset(seed)
            policy.reset(instruction=obs["instruction"])
            times: list[float] = []
            for k in range(warmup + repeats):
                t0 = time.perf_counter()
                action = policy.act(obs)
                dt = time.perf_counter() - t0
                if k >= warmup:
                    times.append(dt)
                out = environment.step(action)
                obs = out.observation
                if out.done:
                    obs = environment.reset(seed)
                    policy.reset(instruction=obs["instruction"])
            median = statistics.median(times) * 1e3
            mean = statistics.fmean(times) * 1e3
            rows.append([int(j), f"{median:.1f}", f"{mean:.1f}", f"{1e3 / median:.2f}"])
            data["results"].append(
                {
                    "J": int(j),
                    "median_ms": median,
                    "mean_ms": mean,
                    "updates_per_s": 1e3 / median,
                    "samples_ms": [t * 1e3 for t in times],
                }
            )
    finally:
        environment.close()
    diag = Diagnostic(
        "latency",
        ["RF steps J", "median latency [ms]", "mean latency [ms]", "updates/s"],
        rows,
        data,
        notes=[
            f"Device: {data['context']['device']}. {repeats} timed calls per J after {warmup} "
            "untimed ones; updates/s = 1000 / median latency."
        ],
    )
    medians = [float(r["median_ms"]) for r in data["results"]]
    series = {"median latency": (medians, [float("nan")] * len(rows))}
    diag.paths.append(
        bar_plot(
            Path(out_dir) / "latency.png",
            [f"J={r[0]}" for r in rows],
            series,
            ylabel="ms",
            title="Policy update latency",
        )
    )
    return write_diagnostic(diag, out_dir)
