"""Cost of the hard-point lookup and the physics-only Fz: 4 corners x 1 sample, and 10^5 samples.

    python -m tools.bench.bench_lut [--vehicle models/fs_car/vehicle.toml]

Prints per-call times measured here, with the machine; compare ratios within one run.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from fsae_wheelload.physics.equilibrium import LinkageModel, SensorState
from fsae_wheelload.physics.kinematics import CornerKinematics
from fsae_wheelload.physics.lut import lut_for
from fsae_wheelload.physics.vehicle import G, load_vehicle
from tools.bench.machine import machine_line


def _time(fn, repeat: int) -> tuple[float, float]:
    for _ in range(min(50, repeat)):
        fn()
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    ts = np.array(ts)
    return float(np.median(ts)), float(np.percentile(ts, 99))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--vehicle", default="models/fs_car/vehicle.toml")
    a = ap.parse_args()
    v = load_vehicle(a.vehicle)
    lut = lut_for(v)
    model = LinkageModel(v, lut)
    rng = np.random.default_rng(0)
    print(machine_line())
    rows = []
    for n, repeat in ((1, 3000), (100_000, 5)):
        x_d = rng.uniform(-0.02, 0.02, (n, 4))
        x_a = rng.uniform(-0.02, 0.02, n)
        s = SensorState(x_d, rng.uniform(-0.2, 0.2, (n, 4)), x_a,
                        np.column_stack([rng.uniform(-10, 10, n), rng.uniform(-15, 15, n), np.full(n, G)]),
                        np.zeros(n), np.full(n, 15.0))
        rows.append((f"LUT lookup, 4 corners x {n}", *_time(lambda x_d=x_d, x_a=x_a: lut.interpolate(x_d, x_a), repeat), n))
        rows.append((f"physics-only Fz, 4 corners x {n}", *_time(lambda s=s: model.fz(s), repeat), n))
    kin = CornerKinematics(v.front.left)
    xd1 = np.array([0.01])
    rows.append(("exact Newton closure, 1 corner x 1", *_time(lambda: kin.solve(xd1, xd1), 50), 1))
    print(f"{'what':42} {'p50':>12} {'p99':>12} {'per sample':>12}")
    for name, p50, p99, n in rows:
        print(f"{name:42} {p50 * 1e6:10.1f}us {p99 * 1e6:10.1f}us {p50 / n * 1e6:10.3f}us")


if __name__ == "__main__":
    from fsae_wheelload.cli.common import guard  # user errors: one line, exit 3 (README)

    sys.exit(guard("python -m tools.bench.bench_lut", main))
