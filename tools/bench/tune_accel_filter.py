"""Tune the damper-acceleration filter (timebase.py, deriv 2) on the val split by physics-only Fz RMSE.

    python -m tools.bench.tune_accel_filter                       # FS car + passenger cars, val
    python -m tools.bench.tune_accel_filter --vehicles fs_car --split test --samples 15 --orders 3

Without upright accelerometers the statics know only the chassis IMU's a_z at each upright,
so the wheel's own bounce, m_u z_u'', is missing from Fz (equilibrium.unsprung_specific_force).
The estimate adds (dz_w/dx_d) x_d'' with x_d'' a causal Savitzky-Golay second derivative of
the damper pot over K samples of order p on the sensor's time base. Per segment the log goes
through the runtime's own path (read_log -> decode_bulk -> windows_from_streams); only the
acceleration filter is swapped per candidate. Columns: physics-only RMSE [N] (mean of the
corners) without upright accelerometers and no estimate, with the estimate, both again with
extra white pot noise (``--noise-mm``: the filter must not be tuned to clean sensors alone), and
with the true upright channel (the ceiling).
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
from fsae_wheelload.timebase import ACCEL_ORDER, ACCEL_SAMPLES, damper_rate_offline
from fsae_wheelload.window import trigger_timebase, windows_from_streams

from .tune_rate_filter import segments

COLUMNS = ("none", "estimate", "noisy_none", "noisy", "upright")


def evaluate(logs: list[Path], linkage: LinkageModel, grid: list[tuple[int, int]], noise_m: float,
             seed: int = 0) -> dict[tuple[int, int], dict[str, float]]:
    """{(K, order): {column: RMSE mean over corners [N]}}."""
    tb = trigger_timebase(None)
    sq: dict[tuple[int, int], dict[str, np.ndarray]] = {k: {c: np.zeros(4) for c in COLUMNS} for k in grid}
    cnt = np.zeros(4)
    rng = np.random.default_rng(seed)
    for log in logs:
        la = read_log(log)
        w = windows_from_streams(decode_bulk(la.t, la.ids, la.data, la.dlc, flags=la.flags))
        truth = w.fz_true
        ok = np.isfinite(truth)
        cnt += ok.sum(0)
        s0 = replace(sensor_state(w), damper_accel=None)
        bare = replace(s0, upright_accel_z=None)
        geo, _ = linkage.geometry(s0.x_d, s0.x_a)
        x_noisy = w.x_d + rng.normal(0.0, noise_m, w.x_d.shape)
        geo_n, _ = linkage.geometry(x_noisy, s0.x_a)
        v_n = damper_rate_offline(x_noisy, w.run_index, period_s=tb.period_s)
        fixed = {"none": linkage.fz(bare, geo), "upright": linkage.fz(s0, geo),
                 "noisy_none": linkage.fz(replace(bare, x_d=x_noisy, v_d=v_n), geo_n)}
        for key in grid:
            k, p = key
            a = damper_rate_offline(w.x_d, w.run_index, k, p, tb.period_s, deriv=2)
            a_n = damper_rate_offline(x_noisy, w.run_index, k, p, tb.period_s, deriv=2)
            runs = fixed | {"estimate": linkage.fz(replace(bare, damper_accel=a), geo),
                            "noisy": linkage.fz(replace(bare, x_d=x_noisy, v_d=v_n, damper_accel=a_n), geo_n)}
            for c, fz in runs.items():
                sq[key][c] += np.where(ok, (fz - truth) ** 2, 0.0).sum(0)
    return {key: {c: float(np.sqrt(v / cnt).mean()) for c, v in d.items()} for key, d in sq.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("data/sim"))
    ap.add_argument("--models", type=Path, default=Path("models"))
    ap.add_argument("--vehicles", nargs="+", default=["fs_car", "compact", "sedan", "sports_car", "suv", "van"])
    ap.add_argument("--split", default="val")
    ap.add_argument("--samples", type=int, nargs="+", default=[7, 9, 11, 15, 19, 25])
    ap.add_argument("--orders", type=int, nargs="+", default=[2, 3, 4])
    ap.add_argument("--noise-mm", type=float, default=0.15, help="extra white noise on the damper pots [mm]")
    a = ap.parse_args(argv)
    grid = [(k, p) for p in a.orders for k in a.samples if k > p]
    print(f"physics-only Fz RMSE [N] on {a.split}, no upright accelerometers (mean of 4 corners); "
          f"runtime default K={ACCEL_SAMPLES} order {ACCEL_ORDER}; window ms = (K - 1) x 2 ms")
    for name in a.vehicles:
        vehicle = load_vehicle(a.models / name / "vehicle.toml")
        logs = [p for _, p in segments(a.data, name, a.split)]
        if not logs:
            raise SystemExit(f"{a.data}: no {name} segments in split {a.split!r}")
        t0 = time.perf_counter()
        res = evaluate(logs, LinkageModel(vehicle, lut_for(vehicle)), grid, a.noise_mm * 1e-3)
        r0 = next(iter(res.values()))
        print(f"\n{name}: {len(logs)} segments, {time.perf_counter() - t0:.0f} s; no estimate {r0['none']:.1f} N, "
              f"with +{a.noise_mm:g} mm pot noise {r0['noisy_none']:.1f} N; true upright channel {r0['upright']:.1f} N")
        print(f"{'K':>4}{'order':>6}{'window ms':>10}{'estimate':>10}{f'+{a.noise_mm:g}mm':>10}")
        best = {c: min((r[c], k) for k, r in res.items()) for c in ("estimate", "noisy")}
        for key in grid:
            r = res[key]
            cells = "".join(f"{r[c]:>9.1f}{'*' if best[c][1] == key else ' '}" for c in ("estimate", "noisy"))
            print(f"{key[0]:>4}{key[1]:>6}{(key[0] - 1) * 2:>10}{cells}")
    print("* best in its column")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
