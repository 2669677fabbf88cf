"""Live latency: Dampers frame sent on the virtual bus -> WheelLoadEstimate received.

    python -m tools.bench.bench_latency [--seconds 10] [--rates 500 1000] [--background 4000]

One process, python-can ``virtual`` bus: a feeder thread sends the sensor frames (Dampers
at the trigger rate, IMU at the same rate, steering/wheel speeds 200 Hz, speed 100 Hz) plus
``--background`` frames/s of unrelated IDs; the service (its Notifier thread) answers; a
reader thread receives. The service bus keeps timestamps (``preserve_timestamps``), so each
WheelLoadEstimate carries its Dampers frame's send time and latency = receive time - that.
CPU per estimate is the service thread's CPU time (``time.thread_time``) over the run
divided by the estimates (it includes decoding every frame). Feeder and reader share the
GIL with the service here; on the logger the service runs alone.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time

import can
import numpy as np

from tools.bench.bench_replay import machine


def run_one(est, rate: float, background: float, seconds: float, chan: str, deadline_s: float = 0.004) -> dict:
    from fsae_wheelload.canio.database import load_database
    from fsae_wheelload.demo import demo_messages
    from fsae_wheelload.service import EstimatorService, ServiceConfig, make_bus_factory

    db = load_database()
    src, _ = demo_messages()  # the shipped demo log's sensor frames, replayed in a loop below
    src = [m for m in src if m.timestamp < src[0].timestamp + min(seconds, 20.0)]
    by_id: dict[int, list[can.Message]] = {}
    for m in src:
        by_id.setdefault(m.arbitration_id, []).append(m)
    cpu = {"t0": None, "t1": None}

    def on_est(_res, _frames):
        t = time.thread_time()
        if cpu["t0"] is None:
            cpu["t0"] = t
        cpu["t1"] = t

    svc = EstimatorService(est, make_bus_factory("virtual", chan, preserve_timestamps=True), db=db,
                           config=ServiceConfig(stats_interval_s=0, deadline_s=deadline_s), on_estimate=on_est)
    th = threading.Thread(target=svc.run, daemon=True)
    th.start()
    while svc.bus is None:
        time.sleep(0.01)
    reader = can.Bus(interface="virtual", channel=chan)
    feeder = can.Bus(interface="virtual", channel=chan)
    lat: list[float] = []
    stop = threading.Event()

    def read():
        while not stop.is_set():
            m = reader.recv(timeout=0.1)
            if m is not None and m.arbitration_id == 768:
                lat.append(time.time() - m.timestamp)

    rt = threading.Thread(target=read, daemon=True)
    rt.start()
    # schedule: per 1 ms slot, which frames go out
    rates = {258: rate, 259: rate, 257: 200.0, 260: 200.0, 261: 100.0, 256: rate}  # Dampers last
    acc = dict.fromkeys(rates, 0.0)
    idx = dict.fromkeys(rates, 0)
    bg_acc = 0.0
    bg = can.Message(arbitration_id=0x456, data=bytes(8))
    t_start = time.monotonic()
    slot = 0
    n_sent = 0
    while time.monotonic() - t_start < seconds:
        due = t_start + slot * 0.001
        d = due - time.monotonic()
        if d > 0:
            time.sleep(d)
        slot += 1
        bg_acc += background / 1000.0
        while bg_acc >= 1.0:
            feeder.send(bg)
            bg_acc -= 1.0
            n_sent += 1
        for fid, r in rates.items():
            acc[fid] += r / 1000.0
            if acc[fid] >= 1.0:
                acc[fid] -= 1.0
                lst = by_id[fid]
                m = lst[idx[fid] % len(lst)]
                idx[fid] += 1
                feeder.send(m)
                n_sent += 1
    time.sleep(0.3)
    stop.set()
    svc.stop()
    th.join(5)
    rt.join(2)
    reader.shutdown()
    feeder.shutdown()
    return {"lat": np.array(lat), "stats": svc.stats, "cpu": cpu, "sent": n_sent}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rates", type=float, nargs="+", default=[500.0, 1000.0])
    ap.add_argument("--background", type=float, default=4000.0)
    ap.add_argument("--deadline-ms", type=float, default=4.0, help="service deadline (default: the service's 4 ms)")
    ap.add_argument("--switch-interval", type=float, default=0.0005,
                    help="sys.setswitchinterval for this process (3 busy threads share the GIL)")
    a = ap.parse_args()
    from fsae_wheelload.estimator import build_estimator

    sys.setswitchinterval(a.switch_interval)
    print(f"machine: {machine()}; load average {os.getloadavg()[0]:.2f}")
    logging.getLogger("fsae_wheelload.service").setLevel(logging.ERROR)
    configs = [("physics", build_estimator("models/fs_car/vehicle.toml", physics_only=True))]
    model = build_estimator("models/fs_car/vehicle.toml")
    if model.model is not None:
        configs.append((model.backend_name, model))
    else:
        print(f"(no ONNX model run: {model.model_unavailable_reason})")
    for name, est in configs:
        for rate in a.rates:
            r = run_one(est, rate, a.background, a.seconds, f"bench-{name}-{rate}", a.deadline_ms / 1e3)
            lat = r["lat"] * 1e6
            st = r["stats"]
            c = r["cpu"]
            cpu_us = (c["t1"] - c["t0"]) / max(st.estimates - 1, 1) * 1e6 if c["t0"] is not None else float("nan")
            print(f"{name:>14} {rate:6.0f} Hz + {a.background:.0f} fps bg: n={lat.size} "
                  f"p50 {np.percentile(lat, 50):7.0f} us  p99 {np.percentile(lat, 99):7.0f} us  "
                  f"max {lat.max():7.0f} us  | estimate (inference) last {st.inference_us_last} us, "
                  f"service CPU/estimate {cpu_us:.0f} us | triggers {st.triggers} dropped {st.dropped} "
                  f"frames in {st.frames_in}; load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    from fsae_wheelload.cli.common import guard  # user errors: one line, exit 3 (README)

    sys.exit(guard("python -m tools.bench.bench_latency", main))
