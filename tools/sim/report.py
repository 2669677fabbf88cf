"""`python -m tools.sim report DIR`: is a built dataset sound? Splits, bounds and loss-of-control segments.

Reads every segment's truth.npz (noise-free states at the internal rate) listed in DIR/index.json.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np

SLOW_MPS = 2.0  # a non-acceleration segment below this after the first 2 s: the car spun or slid to a stop


def dataset_report(root: Path) -> dict:
    root = Path(root)
    idx_path = root / "index.json"
    try:
        idx = json.loads(idx_path.read_text())
    except (OSError, ValueError) as e:
        raise SystemExit(f"{idx_path}: not a dataset index ({e}); build one with `python -m tools.sim dataset`")
    rows, problems, slow = [], [], []
    for s in idx["segments"]:
        with np.load(root / s["path"] / "truth.npz") as z:
            fz, speed, roll = z["fz"], z["speed"], z["roll"]
            rate = float(z["rate_hz"])
            in_range = z["in_range"]
        finite = bool(np.isfinite(fz).all() and np.isfinite(speed).all())
        if not finite or fz.min() < 0:
            problems.append(f"{s['path']}: {'non-finite state' if not finite else 'negative Fz'}")
        after = speed[int(2 * rate):]
        if s["scenario"] != "acceleration" and after.size and after.min() < SLOW_MPS:
            slow.append({"segment": s["path"], "split": s["split"], "min_speed_mps": round(float(after.min()), 2),
                         "max_abs_roll_rad": round(float(np.abs(roll).max()), 3)})
        rows.append({"vehicle": s["vehicle"], "split": s["split"], "lift_off": float((fz <= 0).mean()),
                     "out_of_table": float(1 - in_range.mean())})
    by_vehicle = {}
    for v in sorted({r["vehicle"] for r in rows}):
        own = [r for r in rows if r["vehicle"] == v]
        by_vehicle[v] = {"splits": dict(Counter(r["split"] for r in own)),
                         "lift_off_pct": round(100 * float(np.mean([r["lift_off"] for r in own])), 3),
                         "out_of_table_pct": round(100 * float(np.mean([r["out_of_table"] for r in own])), 3)}
    return {"segments": len(rows), "splits": dict(Counter(r["split"] for r in rows)), "vehicles": by_vehicle,
            "problems": problems, "loss_of_control": slow}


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
    return "\n".join(lines)
