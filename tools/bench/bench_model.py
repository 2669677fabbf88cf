"""python -m tools.bench.bench_model [--model M] : onnxruntime latency and offline throughput.

* latency: one window (B = 1) with 32 MC samples through OnnxBackend.predict (noise draw +
  session.run), 1 intra-op thread, p50/p99 over --n calls;
* throughput: batches of 4096 windows, windows per second and x real time at 500 Hz.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from fsae_wheelload.features import N_FEATURES, ModelInputs
from fsae_wheelload.onnx_model import OnnxBackend
from fsae_wheelload.physics.lut import lut_for
from fsae_wheelload.physics.vehicle import load_vehicle
from fsae_wheelload.window import DPC_DIM
from tools.bench.machine import machine_line


def _inputs(n: int, rng) -> ModelInputs:
    f = rng.normal(size=(n, N_FEATURES))
    return ModelInputs(f, rng.normal(size=(n, DPC_DIM)), rng.normal(size=(n, DPC_DIM)),
                       rng.uniform(300, 1200, (n, 4)), np.ones(n, bool))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.bench.bench_model")
    p.add_argument("--model", default="models/fs_car/damper_b_pinn.onnx")
    p.add_argument("--vehicle", default="models/fs_car/vehicle.toml")
    p.add_argument("--samples", type=int, default=32)
    p.add_argument("--n", type=int, default=3000)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    v = load_vehicle(a.vehicle)
    be = OnnxBackend(a.model, v, lut_for(v), n_samples=a.samples, seed=0, threads=a.threads)
    rng = np.random.default_rng(0)
    one = _inputs(1, rng)
    for _ in range(200):
        be.predict(one)
    ts = np.empty(a.n)
    for i in range(a.n):
        t = time.perf_counter()
        be.predict(one)
        ts[i] = time.perf_counter() - t
    print(machine_line())
    print(f"model {a.model}; onnxruntime, {a.threads} thread(s), {a.samples} MC samples")
    print(f"latency, one window: p50 {1e6 * np.percentile(ts, 50):.0f} us, p99 {1e6 * np.percentile(ts, 99):.0f} us, "
          f"max {1e6 * ts.max():.0f} us over {a.n} calls (budget at 500 Hz: 2000 us)")
    big = _inputs(4096, rng)
    be.predict(big)
    t = time.perf_counter()
    reps = 5
    for _ in range(reps):
        be.predict(big)
    dt = (time.perf_counter() - t) / reps
    wps = 4096 / dt
    print(f"offline throughput, batches of 4096: {wps:,.0f} windows/s = {wps / 500:.0f} x real time at 500 Hz "
          f"({1e6 / wps:.1f} us/window)")
    return 0


if __name__ == "__main__":
    from fsae_wheelload.cli.common import guard  # user errors: one line, exit 3 (README)

    sys.exit(guard("python -m tools.bench.bench_model", main))
