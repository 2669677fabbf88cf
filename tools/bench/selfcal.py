"""Self-calibration on simulated logs whose pot offsets are known (issue 9 item 4).

    python -m tools.bench.selfcal [--out data/selfcal] [--duration 20] [--seeds 3] [--json FILE]
    python -m tools.bench.selfcal --static-figures     # docs/physics.md: sensitivity, sigma, cost

Simulates FS-car `standstill` segments (parked 40 % of the log, drive, stop, parked), in two
batches: the car exactly as its vehicle file (`--symmetric`) and with the simulator's static
asymmetry (CG offset, spring-perch / corner-weight errors). Each simulated segment is written
twice from the same truth: with known damper offsets (`SensorConfig.damper_offset`, on top of
the random per-pot bias) and without (the reference). Then `replay_logs` (physics only) with
the self-calibration on and off. Reported per segment: offset error of the first calibration vs
the manifest's `damper_bias_mm` (the pots' whole constant offset), the time from the start of
the standstill to the solve, and the Fz RMSE vs the transducer truth on the rows after the solve:
offset + calibration, offset without it, and the offset-free reference without calibration.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

FS = "models/fs_car/vehicle.toml"
OFFSETS_MM = [(2.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 2.0), (2.0, -1.5, 1.0, 0.5), (-2.0, -2.0, -2.0, -2.0),
              (2.0, -2.0, -2.0, 2.0), (0.0, 2.0, 0.0, 0.0)]


def build(out: Path, duration: float, seeds: int) -> list[Path]:
    from tools.sim import generate as gen
    from tools.sim.sensors import SensorConfig

    dirs = []
    for asym in (False, True):
        segs = [gen.Segment(FS, "standstill", ("smooth", "aggressive")[k % 2], 500 + 10 * k + int(asym), duration)
                for k in range(seeds)]
        sim, truths = gen.simulate(segs, asymmetry=asym)
        for k, (seg, tr) in enumerate(zip(segs, truths)):
            off = OFFSETS_MM[(k + 3 * int(asym)) % len(OFFSETS_MM)]
            name = f"{'asym' if asym else 'sym'}_s{seg.seed}"
            for tag, o in (("offset", off), ("ref", (0.0,) * 4)):
                d = out / f"{name}_{tag}"
                gen.write_segment(d, seg, sim, tr, sensors=SensorConfig(damper_offset=tuple(x * 1e-3 for x in o)))
                dirs.append(d)
    return dirs


MODES = np.array([[1, 1, 1, 1], [1, 1, -1, -1], [1, -1, 1, -1], [1, -1, -1, 1]]) / 2.0  # heave pitch roll warp


def effective_offset(lm, x_m: np.ndarray, fz_true: np.ndarray, iters: int = 8) -> np.ndarray:
    """The offsets b with which the estimator's static Fz(x_m - b) equals the true loads (Newton):
    the pot offset plus what the corner-weight errors alias into (module doc of calibration.py)."""
    from fsae_wheelload.physics.equilibrium import SensorState
    from fsae_wheelload.physics.vehicle import G

    def fz(b: np.ndarray) -> np.ndarray:
        xc = x_m[None] - b
        k = xc.shape[0]
        s = SensorState(xc, np.zeros_like(xc), np.zeros(k), np.tile([0, 0, G], (k, 1)), np.zeros(k), np.zeros(k))
        return lm.fz_details(s, clamp=False)["fz"]

    b = np.zeros(4)
    h = 1e-6
    for _ in range(iters):
        f = fz(np.concatenate([b[None], b + h * np.eye(4), b - h * np.eye(4)]))
        jac = (f[1:5] - f[5:9]).T / (2 * h)
        b = b - np.linalg.solve(jac, f[0] - fz_true)
    return b


def _rmse(e: np.ndarray, rows: np.ndarray) -> float:
    e = e[rows]
    e = e[np.isfinite(e).all(1)]
    return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")


def evaluate(out: Path) -> list[dict]:
    from fsae_wheelload.calibration import SelfCalConfig
    from fsae_wheelload.estimator import build_estimator
    from fsae_wheelload.replay import replay_logs

    est = build_estimator(FS, physics_only=True)
    res = []
    for d in sorted(out.glob("*_offset")):
        man = json.loads((d / "manifest.json").read_text())
        ref = d.parent / d.name.replace("_offset", "_ref")
        r_cal = replay_logs([d / man["log"]], est)
        r_raw = replay_logs([d / man["log"]], est, selfcal=SelfCalConfig(enabled=False))
        r_ref = replay_logs([ref / man["log"]], est, selfcal=SelfCalConfig(enabled=False))
        bias = np.array(man["damper_bias_mm"])
        ev = r_cal.cal_events
        row = {"segment": d.name, "style": man["style"], "asymmetry": man["static_asymmetry"],
               "bias_mm": bias.round(3).tolist(), "events": len(ev)}
        if ev:
            first = ev[0]
            err = np.array(first["offsets_mm"]) - bias
            after = r_cal.calibration.active
            t_rel = r_cal.t - r_cal.t[0]
            parked = (t_rel > first["t_log"]) & (t_rel < 0.4 * man["duration_s"])
            win_x = _parked_travel(d / man["log"], est, parked)
            b_eff = effective_offset(est.linkage, win_x, np.nanmean(r_cal.truth[parked], 0)) * 1e3
            err_eff = np.array(first["offsets_mm"]) - b_eff
            row.update({
                "effective_offset_mm": b_eff.round(3).tolist(),
                "error_vs_effective_mm": err_eff.round(3).tolist(),
                "error_modes_vs_bias_mm": dict(zip(("heave", "pitch", "roll", "warp"),
                                                   (MODES @ err).round(3).tolist())),
                "error_modes_vs_effective_mm": dict(zip(("heave", "pitch", "roll", "warp"),
                                                        (MODES @ err_eff).round(3).tolist())),
                "parked_mean_fz_error_n": {k: np.round(np.nanmean((r.estimate.fz - r.truth)[parked], 0), 1).tolist()
                                           for k, r in (("calibrated", r_cal), ("uncalibrated", r_raw),
                                                        ("no_offset", r_ref))},
                "status": first["status"], "t_solve_s": first["t_log"], "offsets_mm": first["offsets_mm"],
                "sigma_mm": first["sigma_mm"], "error_mm": err.round(3).tolist(),
                "max_abs_error_mm": round(float(np.abs(err).max()), 3),
                "rmse_after_n": {k: round(_rmse(r.estimate.fz - r.truth, after), 1)
                                 for k, r in (("calibrated", r_cal), ("uncalibrated", r_raw), ("no_offset", r_ref))},
                "drift_rows": {"calibrated": int(r_cal.calibration.drift.sum())},
            })
        res.append(row)
    return res


def _parked_travel(log: Path, est, rows: np.ndarray) -> np.ndarray:
    """Mean pot readings (m) over the given rows of the log's windows."""
    from fsae_wheelload.canio.database import load_database
    from fsae_wheelload.canio.decode import decode_bulk, read_log
    from fsae_wheelload.window import windows_from_streams

    arr = read_log(log)
    dec = decode_bulk(arr.t, arr.ids, arr.data, arr.dlc, flags=arr.flags, db=load_database(),
                      channel_map=est.channel_map)
    return windows_from_streams(dec).x_d[rows].mean(0)


def table(rows: list[dict]) -> str:
    lines = [("| segment | pot offsets (injected + random bias) [mm] | error vs pot offsets [mm] (max) | "
              "error vs effective offsets [mm] | solve at [s] | Fz RMSE after the solve: calibrated / "
              "uncalibrated / no offset [N] | parked, max over corners of the mean Fz error: calibrated / "
              "uncalibrated / no offset [N] |"),
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        if not r["events"]:
            lines.append(f"| {r['segment']} | {r['bias_mm']} | no calibration | | | | |")
            continue
        a = r["rmse_after_n"]
        pm = {k: max(abs(x) for x in v) for k, v in r["parked_mean_fz_error_n"].items()}
        lines.append(f"| {r['segment']} ({r['style']}) | {r['bias_mm']} | {r['error_mm']} ({r['max_abs_error_mm']}) | "
                     f"{r['error_vs_effective_mm']} | {r['t_solve_s']:.2f} | "
                     f"{a['calibrated']} / {a['uncalibrated']} / {a['no_offset']} | "
                     f"{pm['calibrated']:.1f} / {pm['uncalibrated']:.1f} / {pm['no_offset']:.1f} |")
    return "\n".join(lines)


def static_figures(vehicle_path: str = FS) -> str:
    """docs/physics.md's self-calibration figures for a car at rest as its vehicle file says: the
    Fz an offset of 1 mm at each pot causes (the solve's input), the heave the drift alarm sees,
    the posterior sigma of each offset, and the cost of one solve."""
    import time

    from fsae_wheelload.calibration import SelfCalConfig, solve_offsets
    from fsae_wheelload.physics.equilibrium import LinkageModel, SensorState
    from fsae_wheelload.physics.lut import lut_for
    from fsae_wheelload.physics.vehicle import G, load_vehicle

    lm = LinkageModel(v := load_vehicle(vehicle_path), lut_for(v))
    x0, _ = lm.steady_state()

    def fz(x: np.ndarray) -> np.ndarray:
        s = SensorState(x, np.zeros_like(x), np.zeros(len(x)), np.tile([0.0, 0.0, G], (len(x), 1)),
                        np.zeros(len(x)), np.zeros(len(x)))
        return lm.fz(s)

    d = fz(x0[None] + 1e-3 * np.eye(4)) - fz(x0[None])  # row i: 1 mm read at pot i
    cfg = SelfCalConfig()
    t0 = time.perf_counter()
    solve_offsets(lm, x0, np.array([0.0, 0.0, G]), 0.0, 0.0, cfg)  # the first solve in the process
    first = time.perf_counter() - t0
    n = 20
    t0 = time.perf_counter()
    for _ in range(n):
        cal = solve_offsets(lm, x0, np.array([0.0, 0.0, G]), 0.0, 0.0, cfg)
    each = (time.perf_counter() - t0) / n
    lines = [f"{vehicle_path} at rest (steady_state), SelfCalConfig defaults:",
             "Fz change [N] (FL FR RL RR) per 1 mm offset read at one pot:"]
    lines += [f"  pot {c}: " + " ".join(f"{x:+7.1f}" for x in d[i]) for i, c in enumerate(("FL", "FR", "RL", "RR"))]
    lines.append("heave the drift alarm sees (sum Fz) per 1 mm [N]: " + " ".join(f"{x:.1f}" for x in d.sum(1)))
    lines.append("posterior sigma of each offset [mm]: " + " ".join(f"{x * 1e3:.2f}" for x in cal.sigma_m))
    lines.append(f"one solve: {each * 1e3:.1f} ms (first in the process {first * 1e3:.1f} ms); status {cal.status.name}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench.selfcal", description=__doc__.splitlines()[0])
    ap.add_argument("--static-figures", action="store_true",
                    help="print the offset sensitivity, posterior sigma and solve cost at rest, and stop")
    ap.add_argument("--out", type=Path, default=Path("data/selfcal"))
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--seeds", type=int, default=3, help="segments per batch (symmetric, asymmetric)")
    ap.add_argument("--reuse", action="store_true", help="evaluate the segments already in --out")
    ap.add_argument("--json", type=Path, help="write the rows as JSON")
    a = ap.parse_args(argv)
    if a.static_figures:
        print(static_figures())
        return 0
    if not a.reuse:
        build(a.out, a.duration, a.seeds)
    rows = evaluate(a.out)
    print(table(rows))
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
