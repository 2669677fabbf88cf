"""Simulator speed: simulated seconds per wall second (FS car, per core) and dataset build time.

    python -m tools.bench.bench_sim [--duration 2] [--dataset]   (--dataset builds the default preset
    into a temporary folder on a 2-worker LocalCluster and reports the wall time)
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time

from fsae_wheelload.engine import EngineConfig
from tools.sim import generate as gen
from tools.sim.scenarios import SCENARIOS, STYLES


def machine() -> str:
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next(ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{platform.platform()} | {cpu} | {os.cpu_count()} cores | Python {platform.python_version()}"


def sim_speed(batch: int, duration: float, rate: float) -> float:
    segs = [gen.Segment("models/fs_car/vehicle.toml", SCENARIOS[i % len(SCENARIOS)], STYLES[i % 2], i, duration)
            for i in range(batch)]
    gen.simulator(segs[0].vehicle, rate)  # table build outside the timing
    t0 = time.perf_counter()
    gen.simulate(segs, rate)
    wall = time.perf_counter() - t0
    return batch * (duration + gen.PRE_ROLL) / wall


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--dataset", action="store_true")
    a = ap.parse_args()
    print(machine())
    for rate in (1000.0, 2000.0):
        for b in (1, 32, 40, 128):  # 40: the dataset build's group size
            print(f"FS car, {rate:.0f} Hz internal, batch {b:4d}: {sim_speed(b, a.duration, rate):7.1f} x real time (1 core)")
    if a.dataset:
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            idx = gen.build_dataset("default", d, EngineConfig(workers=2), progress=False)
            print(f"default dataset: {len(idx['segments'])} segments in {time.perf_counter() - t0:.0f} s (LocalCluster, 2 workers)")


if __name__ == "__main__":
    from fsae_wheelload.cli.common import guard  # user errors: one line, exit 3 (README)

    sys.exit(guard("python -m tools.bench.bench_sim", main))
