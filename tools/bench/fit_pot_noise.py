"""Fit and check the pot-noise watch (fsae_wheelload/pot_noise.py): reference noise, k_model, k_physics.

    python -m tools.bench.fit_pot_noise [--data data/sim] [--vehicle fs_car] [--inject-mm 0.10] [--write]
    python -m tools.bench.fit_pot_noise --check data/fresh/pot_0.02mm data/fresh/pot_0.15mm [--vehicle fs_car]

Fit: the reference is the median of the live noise estimate over the vehicle's *train* segments
(the noise the model and the physics band were calibrated with). The gains come from its *val*
segments with white noise of --inject-mm added to the four pots (seeded per segment): k such that
95 % of the rows are inside 1.96 sqrt(sigma^2 + k^2 sigma_Fz^2), on the MODEL rows of the shipped
model (k_model) and the PHYSICS_FALLBACK rows of the physics-only estimator (k_physics). The test
split is never read. --write puts them in models/<vehicle>/pot_noise.json.

Check: replays folders of logs (e.g. `python -m tools.bench.fresh_check` writes fresh FS segments
at any pot noise under data/fresh) with the watch off and on, and prints RMSE, 95 % coverage and
mean sigma of the model and of physics-only, and the share of rows the watch widened.
"""

from __future__ import annotations

import argparse
import json
import time
import zlib
from dataclasses import replace
from pathlib import Path

import numpy as np

from fsae_wheelload.canio.database import load_database
from fsae_wheelload.canio.decode import read_log
from fsae_wheelload.estimator import Estimator, build_estimator
from fsae_wheelload.metrics import Z95
from fsae_wheelload.mode import EstimatorMode
from fsae_wheelload.pot_noise import NOISE_FILE, PotNoiseBand, PotNoiseWatch
from fsae_wheelload.replay import replay_arrays
from fsae_wheelload.timebase import NOISY_RATE_ORDER, RATE_SAMPLES
from fsae_wheelload.window import DAMPER_CHANNELS, trigger_timebase
from tools.bench.machine import load_line, machine_line

MODES = {"model": int(EstimatorMode.MODEL), "physics": int(EstimatorMode.PHYSICS_FALLBACK)}


def segments(data: Path, vehicle: str, split: str) -> list[Path]:
    from tools.train.data import discover

    return [s.log for s in discover(data) if s.vehicle == vehicle and s.split == split]


def watch(est: Estimator, band: PotNoiseBand, db) -> PotNoiseWatch:
    trig = est.channel_map["damper_fl"].message
    return PotNoiseWatch(band, est.linkage, trigger_timebase(db, trig).period_s, RATE_SAMPLES)


def injector(sigma_m: float, seed: int):
    """A `replay_arrays(perturb=)` that adds white noise of sigma_m to the four pots."""
    def perturb(decoded: dict) -> None:
        if sigma_m <= 0:
            return
        rng = np.random.default_rng(seed)
        for msg in decoded.values():
            for ch in DAMPER_CHANNELS:
                if ch in msg.channels:
                    v = np.asarray(msg.channels[ch], np.float64)
                    msg.channels[ch] = v + rng.normal(0.0, sigma_m, v.shape)
    return perturb


def rows(est: Estimator, w: PotNoiseWatch | None, logs: list[Path], db, inject_m: float = 0.0) -> dict[str, np.ndarray]:
    """Per row of every log, through the runtime's replay with watch ``w`` (None: off): error, sigma,
    sigma_Fz of the excess noise (k = 1), mode, the measured pot noise."""
    out: dict[str, list[np.ndarray]] = {k: [] for k in ("err", "sigma", "add", "mode", "sx")}
    for log in logs:
        seed = zlib.crc32(str(log).encode())
        win, res = replay_arrays(read_log(log), est, db=db, source=str(log), noise=w,
                                 perturb=injector(inject_m, seed))
        if win.fz_true is None:
            continue
        out["err"].append(res.fz - win.fz_true)
        out["sigma"].append(res.sigma)
        out["add"].append(w.sigma_fz(win.pot_noise, win.v_d) if w is not None else np.zeros((win.n, 4)))
        out["mode"].append(np.repeat(res.mode[:, None], 4, 1))
        out["sx"].append(win.pot_noise)
    return {k: np.concatenate(v) if v else np.zeros((0, 4)) for k, v in out.items()}


def coverage(r: dict[str, np.ndarray], mode: int, k: float | tuple[float, ...] = 0.0,
             corner: int | None = None) -> tuple[float, float, float, int]:
    """(RMSE, cov95, mean sigma, values) on the rows of ``mode`` with finite error (one ``corner``, or all),
    sigma widened by k (one gain, or one per corner)."""
    kk = np.broadcast_to(np.asarray(k, np.float64), (4,))
    sig = np.where(r["add"] > 0, np.sqrt(r["sigma"] ** 2 + (kk * r["add"]) ** 2), r["sigma"])
    m = (r["mode"] == mode) & np.isfinite(r["err"]) & np.isfinite(r["sigma"])
    if corner is not None:
        m &= np.arange(4) == corner
    e, s = r["err"][m], sig[m]
    if not e.size:
        return float("nan"), float("nan"), float("nan"), 0
    return float(np.sqrt(np.mean(e * e))), float(np.mean(np.abs(e) <= Z95 * s)), float(np.mean(s)), int(e.size)


def fit_k(r: dict[str, np.ndarray], mode: int, per_corner: bool, target: float = 0.95) -> float | list[float]:
    """The smallest k in [0, 5] with coverage >= target on the widened rows (bisection: coverage grows with
    k); ``per_corner``: one per corner (the FS car's fronts and rears differ: one k left the fronts at 0.934
    and the rears at 0.970 at 0.15 mm). Where the noise hardly moves the error (the passenger cars) a
    per-corner k would only fit the band's own corner-to-corner spread on val, so they get one."""
    keep = (r["add"] > 0).any(1)
    widened = {k: v[keep] for k, v in r.items()}
    out = []
    for c in (range(4) if per_corner else [None]):
        lo, hi = 0.0, 5.0
        if coverage(widened, mode, hi, c)[1] < target:
            out.append(hi)
            continue
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if coverage(widened, mode, mid, c)[1] >= target:
                hi = mid
            else:
                lo = mid
        out.append(round(hi, 3))
    return out if per_corner else out[0]


def estimators(toml: Path) -> dict[str, Estimator]:
    """The vehicle's model (where it has one beside its file) and physics-only estimators."""
    out = {"model": build_estimator(toml), "physics": build_estimator(toml, physics_only=True)}
    if out["model"].model is None:
        del out["model"]
    return out


def fit(a: argparse.Namespace) -> int:
    toml = a.models / a.vehicle / "vehicle.toml"
    db = load_database()
    ests = estimators(toml)
    t0 = time.perf_counter()
    tr, va = segments(a.data, a.vehicle, "train"), segments(a.data, a.vehicle, "val")
    if not tr or not va:
        raise SystemExit(f"{a.data}: no {a.vehicle} train/val segments (python -m tools.sim dataset)")
    ref = np.nanmedian(rows(ests["physics"], None, tr, db)["sx"], 0)
    band = PotNoiseBand(tuple(float(x) for x in ref), k_model=0.0, k_physics=0.0, alarm_ratio=a.alarm_ratio,
                        window_samples=a.window)  # k = 0: the replay switches the rate but leaves sigma alone
    print(f"{machine_line()}; {load_line()}")
    print(f"{a.vehicle}: reference pot noise (median over {len(tr)} train segments) "
          f"{', '.join(f'{1e3 * x:.4f}' for x in ref)} mm; val with +{a.inject_mm} mm injected ({len(va)} segments)")
    inj = a.inject_mm * 1e-3
    off = {n: rows(e, None, va, db, inj) for n, e in ests.items()}
    sw = {n: rows(e, watch(e, band, db), va, db, inj) for n, e in ests.items()}
    # keep the rate switch only where it pays on val, for every estimate the vehicle has
    switch = all(coverage(sw[n], MODES[n])[0] < coverage(off[n], MODES[n])[0] for n in ests)
    if not switch:
        band = replace(band, switch_rate=False)
        sw = {n: rows(e, watch(e, band, db), va, db, inj) for n, e in ests.items()}
    ks: dict[str, float | list[float]] = {"model": 1.0}  # a vehicle without a model: no MODEL rows to widen
    for name in ests:
        ks[name] = fit_k(sw[name], MODES[name], per_corner=switch)
        for label, rr, k in (("watch off", off[name], 0.0),
                             ("rate switched" if switch else "not switched", sw[name], 0.0),
                             (f"+ k = {ks[name]}", sw[name], ks[name])):
            rm, cov, ms, nv = coverage(rr, MODES[name], k)
            print(f"  {name:8s} val +{a.inject_mm} mm, {label:14s}: RMSE {rm:6.1f} N  cov95 {cov:.3f}  "
                  f"mean sigma {ms:6.1f} N  ({nv} values; rows widened {np.mean((rr['add'] > 0).any(1)):.3f})")
    print(f"  rate switch for noisy pots: {'kept' if switch else 'off (not better on val)'}")
    if a.write:
        p = toml.parent / NOISE_FILE
        p.write_text(json.dumps({
            "reference_mm": [round(1e3 * float(x), 5) for x in ref], "k_model": ks["model"], "k_physics": ks["physics"],
            "alarm_ratio": a.alarm_ratio, "window_samples": a.window, "switch_rate": switch,
            "fitted_by": f"python -m tools.bench.fit_pot_noise --vehicle {a.vehicle} --inject-mm {a.inject_mm} --write",
            "fitted_on": f"reference: median noise estimate over the {a.vehicle} train split of {a.data}; k: its val "
                         f"split with {a.inject_mm} mm of white noise added to the pots (95 % coverage), the rate "
                         f"of a noisy corner " + (f"switched to order {NOISY_RATE_ORDER}" if switch else
                                                  "not switched (the switch was not better on val)"),
            "model": str(ests["model"].model.path) if "model" in ests else None,
        }, indent=2) + "\n")
        print(f"wrote {p} ({time.perf_counter() - t0:.0f} s)")
    return 0


def check(a: argparse.Namespace) -> int:
    toml = a.models / a.vehicle / "vehicle.toml"
    band = PotNoiseBand.for_vehicle(toml)
    if band is None:
        raise SystemExit(f"{toml.parent / NOISE_FILE}: not found (fit it: python -m tools.bench.fit_pot_noise --write)")
    db = load_database()
    ests = estimators(toml)
    print(f"{machine_line()}; {load_line()}")
    print(f"{toml.parent / NOISE_FILE}: reference {', '.join(f'{1e3 * x:.4f}' for x in band.reference_m)} mm, "
          f"k_model {band.k_model}, k_physics {band.k_physics}, alarm x{band.alarm_ratio}")
    print("| logs | estimate | noise measured [mm] | RMSE watch off / on [N] | cov95 off / on | "
          "mean sigma off / on [N] | rows widened |")
    print("|---|---|---|---|---|---|---|")
    for folder in a.check:
        logs = sorted(Path(folder).rglob("can.blf"))
        for name, est in ests.items():
            off = rows(est, None, logs, db)
            on = rows(est, watch(est, band, db), logs, db)  # the runtime's widening is in its sigma
            r0, c0, s0, _ = coverage(off, MODES[name])
            r1, c1, s1, _ = coverage(on, MODES[name])
            print(f"| {folder} ({len(logs)}) | {name} | {1e3 * float(np.nanmedian(on['sx'])):.3f} | {r0:.1f} / {r1:.1f} | "
                  f"{c0:.3f} / {c1:.3f} | {s0:.1f} / {s1:.1f} | {np.mean((on['add'] > 0).any(1)):.3f} |")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("data/sim"))
    ap.add_argument("--models", type=Path, default=Path("models"))
    ap.add_argument("--vehicle", default="fs_car", help="a vehicle under --models (comma-separated: several)")
    ap.add_argument("--inject-mm", type=float, default=0.10, help="white noise added to the val pots for the gains")
    ap.add_argument("--alarm-ratio", type=float, default=1.5)
    ap.add_argument("--window", type=int, default=250, help="samples in the noise estimate's window")
    ap.add_argument("--write", action="store_true", help=f"write models/<vehicle>/{NOISE_FILE}")
    ap.add_argument("--check", nargs="+", default=None, metavar="DIR", help="folders of logs to check the watch on")
    a = ap.parse_args(argv)
    rc = 0
    for v in a.vehicle.split(","):
        rc |= (check if a.check else fit)(argparse.Namespace(**{**vars(a), "vehicle": v}))
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
