"""Tune the damper-rate filter (timebase.py) on the val split by physics-only Fz RMSE.

    python -m tools.bench.tune_rate_filter                 # FS car, val: the table
    python -m tools.bench.tune_rate_filter --split test --samples 9 --orders 2   # one row on test

Per segment the log goes through the runtime's own path (read_log -> decode_bulk ->
windows_from_streams); only the damper rate is swapped per candidate (causal
Savitzky-Golay over K samples of order p on the sensor's time base, `damper_rate_offline`),
and the physics-only Fz (`LinkageModel.fz`) is scored against the transducer truth.
The first row is the rate the runtime used before (least-squares slope of 5 samples
against the frames' arrival stamps), for comparison.

Columns: RMSE [N] averaged over the four corners, as the logs decode (with the upright
accelerometers the simulator fits), without them (the default FS sensor set, issue 9),
and with extra white noise on the damper pots (``--noise-mm``, 0.15 mm as on a real car's
pots: the filter must not be tuned to the simulator's clean sensors alone); MaxError [N]: the
paper's mean over segments of each segment's largest error (with upright), mean of the corners.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from fsae_wheelload.canio.decode import decode_bulk, read_log
from fsae_wheelload.features import sensor_state
from fsae_wheelload.physics.equilibrium import LinkageModel
from fsae_wheelload.physics.lut import lut_for
from fsae_wheelload.physics.vehicle import load_vehicle
from fsae_wheelload.timebase import RATE_ORDER, RATE_SAMPLES, damper_rate_offline
from fsae_wheelload.window import trigger_timebase, windows_from_streams

LEGACY = (0, 0)  # key of the old arrival-stamp rate


def legacy_arrival_rate(x: np.ndarray, t: np.ndarray, k: int = 5) -> np.ndarray:
    """The rate before timebase.py: least-squares slope of the last k samples vs arrival stamps."""
    n = len(t)
    idx = np.arange(n)[:, None] + np.arange(-k + 1, 1)[None, :]
    ok = idx >= 0
    idx = np.clip(idx, 0, None)
    th = np.where(ok, t[idx] - t[:, None], 0.0)
    w = ok.astype(float)
    cnt = w.sum(1)
    tm = (w * th).sum(1) / cnt
    tc = np.where(ok, th - tm[:, None], 0.0)
    stt = (tc * tc).sum(1)
    good = (cnt >= 2) & (stt > 1e-12)
    slope = (tc[..., None] * np.where(ok[..., None], x[idx], 0.0)).sum(1) / np.where(good, stt, 1.0)[:, None]
    return np.where(good[:, None], slope, 0.0)


def segments(data: Path, vehicle: str, split: str) -> list[tuple[str, Path]]:
    from tools.train.data import discover

    return [(s.name, s.log) for s in discover(data) if s.vehicle == vehicle and s.split == split]


def evaluate(logs: list[tuple[str, Path]], linkage: LinkageModel, grid: list[tuple[int, int]],
             noise_m: float, seed: int = 0) -> dict[tuple[int, int], dict[str, float]]:
    """{(K, order): {"upright", "no_upright", "noisy"} -> RMSE mean over corners [N]} (+ per-corner)."""
    tb = trigger_timebase(None)
    acc: dict[tuple[int, int], dict[str, np.ndarray]] = {}
    cnt = np.zeros(4)
    rng = np.random.default_rng(seed)
    for _, log in logs:
        la = read_log(log)
        w = windows_from_streams(decode_bulk(la.t, la.ids, la.data, la.dlc, flags=la.flags))
        truth = w.fz_true
        s0 = sensor_state(w)
        ok = np.isfinite(truth)
        cnt += ok.sum(0)
        geo, _ = linkage.geometry(s0.x_d, s0.x_a)
        x_noisy = w.x_d + rng.normal(0.0, noise_m, w.x_d.shape)
        s_noisy = replace(s0, x_d=x_noisy)
        geo_noisy, _ = linkage.geometry(x_noisy, s0.x_a)
        for key in grid:
            if key == LEGACY:
                v, vn = legacy_arrival_rate(w.x_d, w.t), legacy_arrival_rate(x_noisy, w.t)
            else:
                k, p = key
                v = damper_rate_offline(w.x_d, w.run_index, k, p, tb.period_s)
                vn = damper_rate_offline(x_noisy, w.run_index, k, p, tb.period_s)
            runs = {"upright": linkage.fz(replace(s0, v_d=v), geo),
                    "no_upright": linkage.fz(replace(s0, v_d=v, upright_accel_z=None), geo),
                    "noisy": linkage.fz(replace(s_noisy, v_d=vn, upright_accel_z=None), geo_noisy)}
            d = acc.setdefault(key, {c: np.zeros(4) for c in runs} | {"max_upright": np.zeros(4)})
            for c, fz in runs.items():
                d[c] += np.where(ok, (fz - truth) ** 2, 0.0).sum(0)
            d["max_upright"] += np.where(ok, np.abs(runs["upright"] - truth), 0.0).max(0) / len(logs)
    return {key: {c: float(v.mean()) if c.startswith("max") else float(np.sqrt(v / cnt).mean()) for c, v in d.items()}
            for key, d in acc.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("data/sim"))
    ap.add_argument("--models", type=Path, default=Path("models"))
    ap.add_argument("--vehicle", default="fs_car")
    ap.add_argument("--split", default="val")
    ap.add_argument("--samples", type=int, nargs="+", default=[3, 5, 7, 9, 11, 13, 15, 19, 25, 31])
    ap.add_argument("--orders", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--noise-mm", type=float, default=0.15, help="extra white noise on the damper pots [mm]")
    a = ap.parse_args(argv)
    vehicle = load_vehicle(a.models / a.vehicle / "vehicle.toml")
    linkage = LinkageModel(vehicle, lut_for(vehicle))
    logs = segments(a.data, a.vehicle, a.split)
    if not logs:
        raise SystemExit(f"{a.data}: no {a.vehicle} segments in split {a.split!r}")
    grid = [LEGACY] + [(k, p) for p in a.orders for k in a.samples if k > p]
    t0 = time.perf_counter()
    res = evaluate(logs, linkage, grid, a.noise_mm * 1e-3)
    print(f"{a.vehicle} {a.split}: {len(logs)} segments, physics-only Fz RMSE [N] (mean of 4 corners); "
          f"runtime default K={RATE_SAMPLES} order {RATE_ORDER}; {time.perf_counter() - t0:.0f} s")
    print(f"{'rate filter':<34}{'K':>4}{'order':>6}{'window ms':>10}{'upright':>10}{'no upright':>12}"
          f"{f'+{a.noise_mm:g}mm':>10}{'MaxError':>10}")
    best = {c: min((r[c], k) for k, r in res.items()) for c in ("upright", "no_upright", "noisy", "max_upright")}
    for key in grid:
        r = res[key]
        name = "before: LSQ 5 vs arrival stamps" if key == LEGACY else "Savitzky-Golay, sample index x T"
        k, p = (5, 1) if key == LEGACY else key
        cells = "".join(f"{r[c]:>{w}.2f}{'*' if best[c][1] == key else ' '}"
                        for c, w in (("upright", 9), ("no_upright", 11), ("noisy", 9), ("max_upright", 9)))
        print(f"{name:<34}{k:>4}{p:>6}{(k - 1) * 2:>10}{cells}")
    print("* best in its column")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
