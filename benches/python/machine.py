"""The machine a benchmark ran on, in one line: every Python bench prints it before its numbers.

Benchmarks in this folder run as scripts (``python benches/python/bench_x.py``), so they import
this module by its bare name.
"""

from __future__ import annotations

import contextlib
import os
import platform
import sys


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what :mod:`platform` says."""
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine() or "unknown CPU"


def describe() -> str:
    """CPU, logical and usable cores, RAM, load averages and, when torch is loaded, its build,
    intra-op threads and GPU."""
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    parts = [cpu_model(), f"{os.cpu_count()} logical cores ({usable} usable)"]
    with contextlib.suppress(OSError, ValueError), open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemTotal:"):
                parts.append(f"{int(line.split()[1]) / 2**20:.1f} GiB RAM")
                break
    if hasattr(os, "getloadavg"):
        parts.append("load avg {:.1f}/{:.1f}/{:.1f}".format(*os.getloadavg()))
    torch = sys.modules.get("torch")
    if torch is not None:
        gpu = torch.cuda.get_device_name() if torch.cuda.is_available() else "no GPU"
        parts.append(
            f"{gpu}, torch {torch.__version__}, {torch.get_num_threads()} intra-op threads"
        )
    parts.append(f"{platform.system()} {platform.machine()}, Python {platform.python_version()}")
    return ", ".join(parts)
