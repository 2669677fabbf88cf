"""`python -m tools.sim report DIR`: is a built dataset sound? Splits, bounds, loss-of-control segments,
and the held-out segments whose damper motion the train split never saw (where a learned model extrapolates).

Reads every segment's truth.npz (noise-free states at the internal rate) listed in DIR/index.json.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np

from fsae_wheelload.errors import ConfigError

SLOW_MPS = 2.0  # a non-acceleration segment below this after the first 2 s: the car spun or slid to a stop


def dataset_report(root: Path) -> dict:
    root = Path(root)
    idx_path = root / "index.json"
    try:
        idx = json.loads(idx_path.read_text())
    except (OSError, ValueError) as e:
        raise ConfigError(f"{idx_path}: not a dataset index ({e}); build one with `python -m tools.sim dataset`") from None
    rows, problems, slow = [], [], []
    for s in idx["segments"]:
        with np.load(root / s["path"] / "truth.npz") as z:
            fz, speed, roll = z["fz"], z["speed"], z["roll"]
            rate = float(z["rate_hz"])
            in_range = z["in_range"]
            v_d, x_d = np.abs(z["v_d"]), z["x_d"]
        finite = bool(np.isfinite(fz).all() and np.isfinite(speed).all())
        if not finite or fz.min() < 0:
            problems.append(f"{s['path']}: {'non-finite state' if not finite else 'negative Fz'}")
        after = speed[int(2 * rate):]
        if s["scenario"] != "acceleration" and after.size and after.min() < SLOW_MPS:
            slow.append({"segment": s["path"], "split": s["split"], "min_speed_mps": round(float(after.min()), 2),
                         "max_abs_roll_rad": round(float(np.abs(roll).max()), 3)})
        rows.append({"vehicle": s["vehicle"], "split": s["split"], "segment": s["path"],
                     "lift_off": float((fz <= 0).mean()), "out_of_table": float(1 - in_range.mean()),
                     "v_d_p999": float(np.percentile(v_d, 99.9)), "x_d_min": float(x_d.min()),
                     "x_d_max": float(x_d.max())})
    by_vehicle, outside = {}, []
    for v in sorted({r["vehicle"] for r in rows}):
        own = [r for r in rows if r["vehicle"] == v]
        train = [r for r in own if r["split"] == "train"]
        if train:  # held-out segments whose damper motion goes beyond anything the train split has
            v_hi = max(r["v_d_p999"] for r in train)
            x_lo, x_hi = min(r["x_d_min"] for r in train), max(r["x_d_max"] for r in train)
            for r in own:
                if r["split"] != "train" and (r["v_d_p999"] > v_hi or r["x_d_min"] < x_lo or r["x_d_max"] > x_hi):
                    outside.append({"segment": r["segment"], "split": r["split"],
                                    "v_d_p999_mps": round(r["v_d_p999"], 3), "train_v_d_p999_max_mps": round(v_hi, 3),
                                    "x_d_mm": [round(r["x_d_min"] * 1e3, 1), round(r["x_d_max"] * 1e3, 1)],
                                    "train_x_d_mm": [round(x_lo * 1e3, 1), round(x_hi * 1e3, 1)]})
        by_vehicle[v] = {"splits": dict(Counter(r["split"] for r in own)),
                         "lift_off_pct": round(100 * float(np.mean([r["lift_off"] for r in own])), 3),
                         "out_of_table_pct": round(100 * float(np.mean([r["out_of_table"] for r in own])), 3)}
    return {"segments": len(rows), "splits": dict(Counter(r["split"] for r in rows)), "vehicles": by_vehicle,
            "problems": problems, "loss_of_control": slow, "outside_train_envelope": outside}


def format_report(rep: dict) -> str:
    n = rep["segments"]
    lines = [f"{n} segments, splits " + ", ".join(f"{k} {v} ({100 * v / n:.0f} %)" for k, v in rep["splits"].items()),
             "vehicle      splits                         lift-off   outside table"]
    for v, r in rep["vehicles"].items():
        sp = " / ".join(f"{r['splits'].get(k, 0)}" for k in ("train", "val", "test"))
        lines.append(f"{v:12} train/val/test {sp:14} {r['lift_off_pct']:8.3f} % {r['out_of_table_pct']:10.3f} %")
    lines.append(f"problems (non-finite state or Fz < 0): {len(rep['problems'])}")
    lines += [f"  {p}" for p in rep["problems"]]
    lines.append(f"loss of control (below {SLOW_MPS:g} m/s after 2 s, acceleration excluded): {len(rep['loss_of_control'])}")
    lines += [f"  {s['segment']} ({s['split']}): min {s['min_speed_mps']} m/s, max |roll| {s['max_abs_roll_rad']} rad"
              for s in rep["loss_of_control"]]
    lines.append("held-out segments outside their vehicle's train envelope (99.9th-percentile |v_d|, x_d range): "
                 f"{len(rep['outside_train_envelope'])}")
    lines += [f"  {o['segment']} ({o['split']}): |v_d| p99.9 {o['v_d_p999_mps']} m/s (train max "
              f"{o['train_v_d_p999_max_mps']}), x_d {o['x_d_mm'][0]}..{o['x_d_mm'][1]} mm (train "
              f"{o['train_x_d_mm'][0]}..{o['train_x_d_mm'][1]})" for o in rep["outside_train_envelope"]]
    return "\n".join(lines)
