"""The service's own cost per frame and per trigger, without a bus or other threads.

    python -m tools.bench.bench_trigger [--model]        # physics-only unless --model

Feeds the shipped demo log's frames straight into `EstimatorService.handle` (what the
Notifier thread calls on a logger) and times each call: the latency floor of the live loop
on this CPU, free of the in-process virtual bus (which deep-copies every frame per
receiver) and of feeder/reader threads sharing the GIL (`bench_latency` measures that).
"""

from __future__ import annotations

import argparse
import time

import can
import numpy as np

from fsae_wheelload.estimator import build_estimator
from fsae_wheelload.service import EstimatorService, ServiceConfig
from tools.bench.machine import machine_line

DEMO = "models/fs_car/demo/autocross_demo.blf"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--model", action="store_true", help="with the shipped ONNX Damper-B-PINN")
    ap.add_argument("--frames", type=int, default=30000)
    a = ap.parse_args()
    est = build_estimator("models/fs_car/vehicle.toml", physics_only=not a.model)
    # Log timestamps are not wall-clock: no deadline applies, every trigger is estimated.
    svc = EstimatorService(est, config=ServiceConfig(stats_interval_s=0))
    msgs = list(can.LogReader(DEMO))[: a.frames]
    warm = len(msgs) // 10
    for m in msgs[:warm]:
        svc.handle(m)
    trig_id = svc.db.get_message_by_name(svc.assembler.trigger).frame_id
    trig, other = [], []
    for m in msgs[warm:]:
        t0 = time.perf_counter()
        svc.handle(m)
        (trig if m.arbitration_id == trig_id else other).append(time.perf_counter() - t0)
    print(machine_line())
    for name, ts in (("trigger frame (decode + window + estimate + encode)", trig), ("other frame", other)):
        us = np.array(ts) * 1e6
        print(f"{est.backend_name:>14} {name:52} n={len(us):6d} p50 {np.median(us):7.1f} us  "
              f"p99 {np.percentile(us, 99):7.1f} us  max {us.max():8.1f} us")


if __name__ == "__main__":
    main()
