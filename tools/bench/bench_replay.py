"""Replay throughput: `fsae-wheelload replay`'s pipeline vs a naive per-frame loop, same run, same log.

    python -m tools.bench.bench_replay [--frames 1000000] [--log out/bench/replay_1M.blf] [--naive-frames N]

Ours: read_log -> decode_bulk (vectorised per ID) -> windows_from_streams -> Estimator in
20k-row batches -> CSV. Naive: ``for msg in can.LogReader(f): db.decode_message(...)`` with a
per-sample estimate (one 1-row Estimator call per Dampers frame). The log is the synthetic
FS-car log (fsae_wheelload.demo.synthetic_messages) looped to >= --frames frames.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import can
import numpy as np


def machine() -> str:
    cpu = platform.processor() or "?"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{platform.platform()}; CPU {cpu}; {os.cpu_count()} cores; Python {platform.python_version()}"


def make_log(est, path: Path, frames: int) -> Path:
    from fsae_wheelload.demo import synthetic_messages

    base = synthetic_messages(est, duration=40.0, seed=7)
    period = 40.0
    with can.Logger(str(path)) as lg:
        n, k = 0, 0
        while n < frames:
            for m in base:
                lg.on_message_received(can.Message(timestamp=m.timestamp + k * period, arbitration_id=m.arbitration_id,
                                                   is_extended_id=False, dlc=m.dlc, data=m.data))
            n += len(base)
            k += 1
    return path


def naive(est, db, path: Path, limit: int | None) -> tuple[int, int, float, float]:
    """Per-frame cantools decode + per-sample estimate; returns (frames, estimates, wall, log seconds)."""
    from fsae_wheelload.window import DPC_DIM, SensorWindow, damper_rate, dpc_state

    cm = est.channel_map
    by_sig = cm.by_signal()
    vals: dict[str, float] = {}
    hist: list[tuple[float, list[float]]] = []
    prev = None
    n = n_est = 0
    t_first = t_last = None
    t0 = time.perf_counter()
    for msg in can.LogReader(str(path)):
        if limit is not None and n >= limit:
            break
        n += 1
        t_first = msg.timestamp if t_first is None else t_first
        t_last = msg.timestamp
        try:
            dbm = db.get_message_by_frame_id(msg.arbitration_id)
            dec = db.decode_message(msg.arbitration_id, msg.data, decode_choices=False)
        except Exception:  # noqa: BLE001, S112 - the naive loop skips what cantools cannot decode
            continue
        for sig, v in dec.items():
            spec = by_sig.get((dbm.name, sig))
            if spec is not None:
                vals[spec.name] = spec.to_si(float(v))
        if dbm.name == "Dampers":
            x = [vals.get(f"damper_{c}", np.nan) for c in ("fl", "fr", "rl", "rr")]
            hist = (hist + [(msg.timestamp, x)])[-5:]
            th = np.array([[h[0] for h in hist]])
            xh = np.array([[h[1] for h in hist]])
            v_d = damper_rate(xh, th)
            xd = np.array([x])
            xa = np.array([vals.get("rack", np.nan)])
            acc = np.array([[vals.get(c, np.nan) for c in ("accel_x", "accel_y", "accel_z")]])
            st = dpc_state(xd, v_d, xa, acc)
            w = SensorWindow(t=np.array([msg.timestamp]), x_d=xd, v_d=v_d, x_a=xa,
                             steer_wheel=np.array([vals.get("steer_wheel", np.nan)]), accel=acc,
                             gyro=np.array([[vals.get(c, np.nan) for c in ("roll_rate", "pitch_rate", "yaw_rate")]]),
                             speed=np.array([vals.get("speed", np.nan)]), wheel_speed=np.zeros((1, 4)),
                             upright_accel=np.full((1, 4), np.nan),
                             dpc_prev=st if prev is None else prev)
            prev = st
            assert w.dpc_prev.shape[1] == DPC_DIM
            est.estimate(w)
            n_est += 1
    return n, n_est, time.perf_counter() - t0, (t_last - t_first)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1_000_000)
    ap.add_argument("--log", type=Path, default=Path("out/bench/replay_1M.blf"))
    ap.add_argument("--model", action="store_true", help="use the ONNX model if present (default: physics only)")
    ap.add_argument("--naive-frames", type=int, help="limit the naive loop to the first N frames (extrapolated)")
    a = ap.parse_args()
    from fsae_wheelload.canio.database import load_database
    from fsae_wheelload.estimator import build_estimator
    from fsae_wheelload.replay import replay_logs, write_csv

    est = build_estimator("models/fs_car/vehicle.toml", physics_only=not a.model)
    db = load_database()
    a.log.parent.mkdir(parents=True, exist_ok=True)
    if not a.log.is_file():
        t0 = time.perf_counter()
        make_log(est, a.log, a.frames)
        print(f"generated {a.log} in {time.perf_counter() - t0:.1f} s")
    print(f"machine: {machine()}; load average {os.getloadavg()[0]:.2f}")
    print(f"backend: {est.backend_name}")
    t0 = time.perf_counter()
    r = replay_logs([a.log], est)
    t_est = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as d:
        write_csv(r, Path(d) / "est.csv")
    wall = time.perf_counter() - t0
    log_s = float(r.t[-1] - r.t[0])
    print(f"ours : {r.frames} frames, {r.n} estimates in {wall:.2f} s ({t_est:.2f} s without the CSV): "
          f"{r.frames / wall:,.0f} frames/s, {log_s / wall:.1f}x real time")
    n, n_est, nwall, nlog = naive(est, db, a.log, a.naive_frames)
    scale = r.frames / n
    print(f"naive: {n} frames, {n_est} estimates in {nwall:.2f} s: {n / nwall:,.0f} frames/s, "
          f"{nlog / nwall:.1f}x real time" + (f" (first {n} frames; whole log extrapolated {nwall * scale:.1f} s)"
                                              if n < r.frames else ""))
    print(f"speed-up: {(n / nwall) and (r.frames / wall) / (n / nwall):.1f}x the naive loop")


if __name__ == "__main__":
    main()
