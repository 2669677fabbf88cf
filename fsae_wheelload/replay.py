"""Offline replay: CAN logs -> bulk decode -> windows -> batched estimate -> CSV / metrics.

The same `Estimator` as the live service, fed thousands of rows per call instead of one.
Each log is one *segment* (the paper's MaxError averages each segment's largest error).

Offline validity is the live one: `canio.validity.ValidityRule.rows` evaluates the rule the live
`ValidityTracker` evaluates per frame (stale, SNA, out of range, stuck) at every trigger.
"""

from __future__ import annotations

import io
import json
import math
import os
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .calibration import CalRows, SelfCalConfig, SelfCalibration, estimate_calibrated
from .canio.database import load_database
from .canio.decode import FLAG_ERROR, DecodeCounters, DecodedMessage, decode_bulk, read_log, require_messages
from .canio.validity import ValidityConfig, ValidityTracker
from .estimator import EstimateResult, Estimator, RowValidity
from .metrics import coverage_95, gaussian_nll, max_error_mean_over_segments, mean_sigma, rmse
from .mode import EstimatorMode
from .window import CORNERS, SensorWindow, trigger_timebase, windows_from_streams

__all__ = ["ReplayResult", "metrics", "replay_arrays", "replay_logs", "row_validity", "write_csv"]

DEFAULT_BATCH = 20_000


@dataclass
class ReplayResult:
    """Estimates of every trigger of every log, in log order."""

    t: np.ndarray  # (N,) trigger time in its log's clock
    segment: np.ndarray  # (N,) index of the log
    estimate: EstimateResult
    truth: np.ndarray | None  # (N,4) transducer Fz, NaN where not logged
    frames: int
    counters: DecodeCounters
    logs: list[str] = field(default_factory=list)
    calibration: CalRows | None = None  # self-calibration per row (None: switched off)
    cal_events: list[dict[str, Any]] = field(default_factory=list)  # every solve, with its segment

    @property
    def n(self) -> int:
        return int(self.t.shape[0])

    def mode_counts(self) -> dict[str, int]:
        c = Counter(int(m) for m in self.estimate.mode)
        return {m.name: int(c.get(int(m), 0)) for m in EstimatorMode}


def needed_messages(estimator: Estimator) -> list[str]:
    """Messages without which no estimate is possible: dampers (trigger), rack, accelerometer."""
    cm = estimator.channel_map
    return list(dict.fromkeys(cm[c].message for c in ("damper_fl", "rack", "accel_x") if c in cm))


def row_validity(decoded: dict[str, DecodedMessage], t: np.ndarray, tracker: ValidityTracker,
                 estimator: Estimator | None = None, db: Any = None, lag: np.ndarray | None = None, *,
                 bus_errors: np.ndarray | None = None) -> RowValidity:
    """The tracker's rule at the trigger times ``t`` (`ValidityRule.rows`); ``lag`` (the trigger
    stream's backlog, `SensorWindow.clock_lag`) is taken off message ages, as live; ``bus_errors``
    the log's error-frame times (BUS_ERROR, as the live service marks them).
    ``estimator`` and ``db`` are unused (the tracker holds the compiled rule); kept for callers."""
    f = tracker.rule.rows(decoded, t, lag, bus_errors)
    return RowValidity(f.bitmask, f.invalid)


def replay_arrays(arrays: Any, estimator: Estimator, *, db: Any = None, source: str = "log",
                  batch: int = DEFAULT_BATCH, validity_config: ValidityConfig | None = None,
                  counters: DecodeCounters | None = None, selfcal: SelfCalibration | None = None
                  ) -> tuple[SensorWindow, EstimateResult]:
    """One log's `LogArrays` -> (windows, estimates); ``selfcal``: damper zeros self-calibrated
    (its rows in ``selfcal.last``)."""
    db = db if db is not None else load_database()
    decoded = decode_bulk(arrays.t, arrays.ids, arrays.data, arrays.dlc, flags=arrays.flags, db=db,
                          channel_map=estimator.channel_map, counters=counters)
    require_messages(decoded, needed_messages(estimator), source=source)
    trigger = estimator.channel_map["damper_fl"].message
    win = windows_from_streams(decoded, trigger=trigger, timebase=trigger_timebase(db, trigger))
    tracker = ValidityTracker(db, estimator.channel_map, validity_config)
    errs = np.sort(np.asarray(arrays.t, np.float64)[(np.asarray(arrays.flags) & FLAG_ERROR) != 0]) \
        if getattr(arrays, "flags", None) is not None else None
    val = row_validity(decoded, win.t, tracker, estimator, db, win.clock_lag, bus_errors=errs)
    estimator.reset()  # a new log is a new run: the model's history starts afresh
    return win, estimate_calibrated(estimator, selfcal, win, val, batch)[0]


def replay_logs(paths: Sequence[str | os.PathLike[str]], estimator: Estimator, *, db: Any = None,
                batch: int = DEFAULT_BATCH, validity_config: ValidityConfig | None = None,
                selfcal: SelfCalConfig | None = None, selfcal_state: str | os.PathLike[str] | None = None
                ) -> ReplayResult:
    """Every log through the estimator; raises LogReadError / MissingMessagesError naming the file.

    Each log is one run for the self-calibration (``selfcal``, default on; ``enabled=False``
    off): it starts uncalibrated, or from ``selfcal_state`` if given (read-only here)."""
    db = db if db is not None else load_database()
    counters = DecodeCounters()
    ts, segs, ests, truths = [], [], [], []
    cal_cfg = selfcal if selfcal is not None else SelfCalConfig()
    cal = SelfCalibration(estimator.linkage, cal_cfg, selfcal_state) if cal_cfg.enabled else None
    if cal is not None:
        cal.state_path = None  # replay reads a saved state, never writes one
    cal_rows: list[CalRows] = []
    cal_events: list[dict[str, Any]] = []
    frames = 0
    for i, p in enumerate(paths):
        arr = read_log(p)
        frames += int(arr.t.shape[0])
        if cal is not None:
            cal.reset()
        win, est = replay_arrays(arr, estimator, db=db, source=str(p), batch=batch,
                                 validity_config=validity_config, counters=counters, selfcal=cal)
        if cal is not None and cal.last is not None:
            cal_rows.append(cal.last)
            cal_events += [{"segment": i, "t_log": round(ev.t - float(win.t[0]), 4) if win.n else None, **ev.as_dict()}
                           for ev in cal.last.events]
        ts.append(win.t)
        segs.append(np.full(win.n, i, np.int64))
        ests.append(est)
        truths.append(win.fz_true if win.fz_true is not None else np.full((win.n, 4), np.nan))
    truth = np.concatenate(truths)
    return ReplayResult(np.concatenate(ts), np.concatenate(segs), EstimateResult.concat(ests),
                        truth if np.isfinite(truth).any() else None, frames, counters,
                        [str(p) for p in paths], CalRows.concat(cal_rows) if cal_rows else None, cal_events)


def metrics(r: ReplayResult) -> dict[str, Any]:
    """Per-corner accuracy (when truth exists), mode counts and frame counts."""
    out: dict[str, Any] = {}
    e = r.estimate
    if r.truth is not None:
        vals = {
            "rmse_n": rmse(e.fz, r.truth),
            "max_error_n": max_error_mean_over_segments(e.fz, r.truth, r.segment),
            "coverage_95": coverage_95(e.fz, e.sigma, r.truth),
            "mean_sigma_n": mean_sigma(e.sigma, r.truth),
            "nll": gaussian_nll(e.fz, e.sigma, r.truth),
            "physics_rmse_n": rmse(e.physics_fz, r.truth),
        }
        for i, c in enumerate(CORNERS):
            out[c] = {k: _num(v[i]) for k, v in vals.items()}
    out["mode_counts"] = r.mode_counts()
    out["frames"] = r.frames
    out["triggers"] = r.n
    out["decode"] = r.counters.as_dict()
    out["backend"] = e.backend_name
    out["segments"] = len(r.logs)
    if r.calibration is not None:
        c = r.calibration
        out["selfcal"] = {"events": r.cal_events, "cal_active_rows": int(c.active.sum()),
                          "drift_rows": int(c.drift.sum())}
    return out


def _num(x: float) -> float | None:
    x = float(x)
    return None if math.isnan(x) else round(x, 4)


def format_table(m: dict[str, Any]) -> str:
    lines = []
    if "fl" in m:
        lines.append(f"{'corner':<7}{'RMSE [N]':>10}{'MaxError [N]':>14}{'cov95':>8}{'mean sigma':>12}"
                     f"{'physics RMSE':>14}")
        for c in CORNERS:
            d = m[c]

            def f(k: str, fmt: str = ".1f", d: dict = d) -> str:
                return "n/a" if d[k] is None else format(d[k], fmt)
            lines.append(f"{c.upper():<7}{f('rmse_n'):>10}{f('max_error_n'):>14}{f('coverage_95', '.3f'):>8}"
                         f"{f('mean_sigma_n'):>12}{f('physics_rmse_n'):>14}")
    else:
        lines.append("no WheelForceTransducer frames: no accuracy metrics")
    modes = ", ".join(f"{k} {v}" for k, v in m["mode_counts"].items())
    lines.append(f"backend {m['backend']}; {m['frames']} frames, {m['triggers']} estimates "
                 f"over {m['segments']} log(s); modes: {modes}")
    return "\n".join(lines)


def write_csv(r: ReplayResult, path: str | os.PathLike[str]) -> Path:
    """t, segment, fz_est_*, fz_sigma_*, mode, stale_bits, fz_true_* (if logged), cal_offset_*_mm and
    cal_status (if the self-calibration ran)."""
    p = Path(path)
    if p.parent and not p.parent.exists():
        p.parent.mkdir(parents=True, exist_ok=True)
    e = r.estimate
    cols = ["t", "segment"] + [f"fz_est_{c}" for c in CORNERS] + [f"fz_sigma_{c}" for c in CORNERS] \
        + ["mode", "stale_bits"]
    data = [r.t[:, None], r.segment[:, None], e.fz, e.sigma, e.mode[:, None], e.stale_bits[:, None]]
    fmt = ["%.6f", "%d"] + ["%.2f"] * 8 + ["%d", "%d"]
    if r.truth is not None:
        cols += [f"fz_true_{c}" for c in CORNERS]
        data.append(r.truth)
        fmt += ["%.2f"] * 4
    if r.calibration is not None:  # damper zero offsets subtracted at each row (mm), CalStatus
        cols += [f"cal_offset_{c}_mm" for c in CORNERS] + ["cal_status"]
        data += [r.calibration.offsets * 1e3, r.calibration.status[:, None]]
        fmt += ["%.4f"] * 4 + ["%d"]
    arr = np.concatenate([np.asarray(d, float) for d in data], axis=1)
    buf = io.StringIO()
    np.savetxt(buf, arr, fmt=fmt, delimiter=",", header=",".join(cols), comments="")
    p.write_text(buf.getvalue().replace("nan", "NaN"))
    return p


def metrics_json(m: dict[str, Any]) -> str:
    return json.dumps(m)
