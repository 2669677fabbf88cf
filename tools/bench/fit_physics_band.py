"""Calibrate the physics-only band (PhysicsBackend: sigma = floor + rel * |Fz|) on the val split.

    python -m tools.bench.fit_physics_band                    # FS car: fit on val, print val/test
    python -m tools.bench.fit_physics_band --vehicles all --write   # every car, write the files

Per vehicle the val logs go through the runtime's path (read_log -> decode_bulk ->
windows_from_streams -> physics-only `Estimator`), rows where all four corners are
physics estimates and the transducer truth exists. Twice: as the logs decode (with the
upright accelerometers the simulator fits) and without them (the default FS sensor set,
issue 9); each sensor set gets its own band (`PhysicsBackend` picks it per row from the
presence mask), since the physics knows the wheel's bounce only with the upright channel.

The fit: for a given rel, the floor that gives exactly 95 % val coverage is the 95 %
quantile of |e| / 1.96 - rel |Fz| (coverage is monotone in the floor); among those
calibrated pairs the one with the lowest Gaussian NLL on val is kept (the sharpest band
that is calibrated at 95 %, and as good a Gaussian as this form allows). ``--write`` stores
it as ``models/<vehicle>/physics_band.json`` (`PhysicsBackend.for_vehicle` reads it; the
vehicle file is not touched, since its hash stamps the lookup table and the models). The test
split is only reported, never used.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from fsae_wheelload.backend import BAND_FILE, UPRIGHT_KEY, PhysicsBackend
from fsae_wheelload.canio.decode import decode_bulk, read_log
from fsae_wheelload.estimator import Estimator, build_estimator
from fsae_wheelload.metrics import Z95
from fsae_wheelload.mode import EstimatorMode
from fsae_wheelload.sensor_set import MODEL_CORE, SensorSet
from fsae_wheelload.timebase import RATE_ORDER, RATE_SAMPLES
from fsae_wheelload.window import UPRIGHT_CHANNELS, WHEEL_SPEED_CHANNELS, windows_from_streams

VEHICLES = ("fs_car", "compact", "sedan", "sports_car", "suv", "van")
RELS = np.round(np.arange(0.0, 0.2001, 0.0025), 4)


def estimators(toml: Path) -> dict[str, Estimator]:
    """{"upright": every channel the logs carry, "no_upright": without the upright accelerometers}, physics
    only. The vehicle file's [logger] set is not used: the default FS car has no upright accelerometers,
    and the band must suit a logger with them too."""
    base = build_estimator(toml, physics_only=True)
    no_up = SensorSet(MODEL_CORE, ("steer_wheel",) + WHEEL_SPEED_CHANNELS, "fit_physics_band: no upright accelerometers")
    every = SensorSet(MODEL_CORE, no_up.optional + UPRIGHT_CHANNELS, "fit_physics_band: every channel")
    return {k: Estimator(base.vehicle, base.lut, None, base.channel_map, physics=base.physics, sensor_set=s,
                         model_unavailable_reason="physics only (requested)")
            for k, s in (("upright", every), ("no_upright", no_up))}


def errors(ests: dict[str, Estimator], logs: list[Path]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{"upright", "no_upright"} -> (physics Fz, truth) flattened over rows x corners."""
    out: dict[str, list] = {"upright": [], "no_upright": []}
    for log in logs:
        la = read_log(log)
        w = windows_from_streams(decode_bulk(la.t, la.ids, la.data, la.dlc, flags=la.flags))
        if w.fz_true is None:
            continue
        for key, parts in out.items():
            r = ests[key].estimate_batched(w)
            ok = (r.mode == int(EstimatorMode.PHYSICS_FALLBACK))[:, None] & np.isfinite(w.fz_true) \
                & np.isfinite(r.physics_fz)
            parts.append((r.physics_fz[ok], w.fz_true[ok]))
    return {k: (np.concatenate([a for a, _ in v]), np.concatenate([b for _, b in v])) for k, v in out.items() if v}


def score(fz: np.ndarray, truth: np.ndarray, floor: float, rel: float) -> dict[str, float]:
    s = floor + rel * np.abs(fz)
    e = fz - truth
    return {"coverage_95": float((np.abs(e) <= Z95 * s).mean()), "mean_sigma_n": float(s.mean()),
            "nll": float((0.5 * np.log(2 * np.pi * s**2) + 0.5 * (e / s) ** 2).mean()),
            "rmse_n": float(np.sqrt((e**2).mean()))}


def fit(fz: np.ndarray, truth: np.ndarray, min_floor_n: float = 1.0) -> tuple[float, float]:
    """(floor, rel): 95 % val coverage, the lowest NLL over the rel grid."""
    a, e = np.abs(fz), np.abs(fz - truth)
    best = None
    for rel in RELS:
        floor = max(float(np.quantile(e / Z95 - rel * a, 0.95)), min_floor_n)
        nll = score(fz, truth, floor, float(rel))["nll"]
        if best is None or nll < best[0]:
            best = (nll, floor, float(rel))
    assert best is not None
    return round(best[1], 2), best[2]


def segments(data: Path, vehicle: str, split: str) -> list[Path]:
    from tools.train.data import discover

    return [s.log for s in discover(data) if s.vehicle == vehicle and s.split == split]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("data/sim"))
    ap.add_argument("--models", type=Path, default=Path("models"))
    ap.add_argument("--vehicles", default="fs_car", help="comma-separated, or 'all'")
    ap.add_argument("--write", action="store_true", help=f"write models/<vehicle>/{BAND_FILE}")
    a = ap.parse_args(argv)
    names = VEHICLES if a.vehicles == "all" else tuple(a.vehicles.split(","))
    old = PhysicsBackend(40.0, 0.06, upright_floor_n=None, upright_rel=None)
    print(f"physics-only band sigma = floor + rel |Fz|, fitted on val for each sensor set (rows without and with "
          f"upright accelerometers); damper rate SG K={RATE_SAMPLES} order {RATE_ORDER}")
    print(f"{'vehicle':<11}{'band':<30}{'split':<6}{'sensors':<12}{'RMSE':>7}{'cov95':>7}{'mean sigma':>11}"
          f"{'NLL':>7}")
    for name in names:
        t0 = time.perf_counter()
        toml = a.models / name / "vehicle.toml"
        ests = estimators(toml)
        val = errors(ests, segments(a.data, name, "val"))
        test = errors(ests, segments(a.data, name, "test"))
        if not val:
            print(f"{name:<11}no val segments with truth under {a.data}")
            continue
        bands = {k: fit(*val[k]) for k in ("no_upright", "upright")}
        fitted = f"{bands['no_upright'][0]:.1f}+{100 * bands['no_upright'][1]:.2f}% / " \
                 f"{bands['upright'][0]:.1f}+{100 * bands['upright'][1]:.2f}%"
        for label, get in ((fitted, bands.__getitem__),
                           (f"before {old.sigma_floor_n:.0f} N + {100 * old.sigma_rel:.0f} %",
                            lambda k: (old.sigma_floor_n, old.sigma_rel))):
            for split, d in (("val", val), ("test", test)):
                for sensors, (f, t) in d.items():
                    sc = score(f, t, *get(sensors))
                    print(f"{name:<11}{label:<30}{split:<6}{sensors:<12}{sc['rmse_n']:>7.1f}{sc['coverage_95']:>7.3f}"
                          f"{sc['mean_sigma_n']:>11.1f}{sc['nll']:>7.2f}")
        if a.write:
            p = toml.parent / BAND_FILE
            entry = {}
            for k in ("no_upright", "upright"):
                fl, rl = bands[k]
                sc = score(*val[k], fl, rl)
                entry[k] = {"sigma_floor_n": fl, "sigma_rel": rl, "val_coverage_95": round(sc["coverage_95"], 4),
                            "val_mean_sigma_n": round(sc["mean_sigma_n"], 2), "val_values": int(val[k][0].size)}
            no_up = entry["no_upright"]
            p.write_text(json.dumps({
                **no_up,
                UPRIGHT_KEY: entry["upright"],
                "fitted_by": "python -m tools.bench.fit_physics_band --write",
                "fitted_on": f"{name} val split of {a.data}: the top-level band on the rows without upright "
                             f"accelerometers, '{UPRIGHT_KEY}' on the same rows with them",
                "rate_filter": f"Savitzky-Golay K={RATE_SAMPLES} order {RATE_ORDER} (fsae_wheelload/timebase.py)",
            }, indent=2) + "\n")
            print(f"{name:<11}wrote {p} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
