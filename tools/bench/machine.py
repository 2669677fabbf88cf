"""One line naming the machine a benchmark ran on (benchmarks print it with their figures)."""

from __future__ import annotations

import os
import platform


def machine_line() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return f"machine: {platform.system()} {platform.machine()}, {cpu}, {n} cores, Python {platform.python_version()}"


def load_line() -> str:
    """The 1/5/15-minute load average: figures from a loaded box are upper bounds."""
    try:
        return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "load average unknown"
