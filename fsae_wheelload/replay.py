"""Offline replay: CAN logs -> bulk decode -> windows -> batched estimate -> CSV / metrics.

The same `Estimator` as the live service, fed thousands of rows per call instead of one.
Each log is one *segment* (the paper's MaxError averages each segment's largest error).

Offline validity is the live one: `canio.validity.ValidityRule.rows` evaluates the rule the live
`ValidityTracker` evaluates per frame (stale, SNA, out of range, stuck) at every trigger.
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .calibration import CalRows, SelfCalConfig, SelfCalibration, estimate_calibrated
from .canio.database import load_database
from .canio.decode import FLAG_ERROR, DecodeCounters, DecodedMessage, decode_bulk, read_log, require_messages
from .canio.validity import ValidityConfig, ValidityTracker
from .estimator import EstimateResult, Estimator, RowValidity
from .metrics import ErrorSums
from .mode import EstimatorMode
from .pot_noise import PotNoiseWatch, watch_for
from .timebase import RATE_SAMPLES
from .window import CORNERS, SensorWindow, trigger_timebase, windows_from_streams

__all__ = ["INPUT_COLUMNS", "ReplayResult", "ReplayTotals", "metrics", "replay_arrays", "replay_logs", "row_validity",
           "write_csv"]

# Rows per estimator call. Why not more: a 20 000-row batch's temporaries (the (N,4,42) table
# lookup alone is 27 MB) are each mmap'ed, page-faulted in and unmapped again by the allocator;
# at 4096 they stay a few MB and are reused from the heap: -22 % CPU for the physics replay on
# the bench log, the same numbers (docs/runtime.md "Benchmarks").
DEFAULT_BATCH = 4096
INPUT_COLUMNS = ("speed_mps", "ax_mps2", "ay_mps2")  # ReplayResult.inputs, write_csv(inputs=True)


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
    inputs: np.ndarray | None = None  # (N,3) speed [m/s], a_x, a_y [m/s^2] of the window (INPUT_COLUMNS)

    @property
    def n(self) -> int:
        return int(self.t.shape[0])

    @staticmethod
    def concat(parts: Sequence[ReplayResult]) -> ReplayResult:
        """Several replays as one, segments renumbered in the order given: what `replay_logs`
        returns for several logs and what a season pools (the one way logs are put together)."""
        if not parts:
            raise ValueError("ReplayResult.concat: nothing to concatenate")
        cat = np.concatenate
        segs, truths, events, offset = [], [], [], 0
        for p in parts:  # a part's segments follow the previous parts' (one per log)
            segs.append(np.asarray(p.segment, np.int64) + offset)
            truths.append(p.truth if p.truth is not None else np.full((p.n, 4), np.nan))
            events += [{"segment": int(ev["segment"]) + offset, **{k: v for k, v in ev.items() if k != "segment"}}
                       for ev in p.cal_events]
            offset += max(len(p.logs), 1)
        truth = cat(truths)
        cals = [p.calibration for p in parts]
        inputs = [p.inputs for p in parts]
        return ReplayResult(cat([p.t for p in parts]), cat(segs), EstimateResult.concat([p.estimate for p in parts]),
                            truth if np.isfinite(truth).any() else None, sum(p.frames for p in parts),
                            DecodeCounters.total([p.counters for p in parts]), [lg for p in parts for lg in p.logs],
                            CalRows.concat(cals) if all(c is not None for c in cals) else None, events,
                            cat(inputs) if all(x is not None for x in inputs) else None)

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
                  counters: DecodeCounters | None = None, selfcal: SelfCalibration | None = None,
                  noise: PotNoiseWatch | None = None, perturb: Callable[[dict], None] | None = None
                  ) -> tuple[SensorWindow, EstimateResult]:
    """One log's `LogArrays` -> (windows, estimates); ``selfcal``: damper zeros self-calibrated
    (its rows in ``selfcal.last``); ``noise``: sigma widened where the pots are noisier than
    calibrated; ``perturb``: applied to the decoded streams before the windows (benchmarks inject
    sensor noise with it)."""
    db = db if db is not None else load_database()
    decoded = decode_bulk(arrays.t, arrays.ids, arrays.data, arrays.dlc, flags=arrays.flags, db=db,
                          channel_map=estimator.channel_map, counters=counters)
    require_messages(decoded, needed_messages(estimator), source=source)
    if perturb is not None:
        perturb(decoded)
    trigger = estimator.channel_map["damper_fl"].message
    win = windows_from_streams(decoded, trigger=trigger, timebase=trigger_timebase(db, trigger),
                               pot_noise=noise.band if noise is not None else None)
    tracker = ValidityTracker(db, estimator.channel_map, validity_config)
    errs = np.sort(np.asarray(arrays.t, np.float64)[(np.asarray(arrays.flags) & FLAG_ERROR) != 0]) \
        if getattr(arrays, "flags", None) is not None else None
    val = row_validity(decoded, win.t, tracker, estimator, db, win.clock_lag, bus_errors=errs)
    estimator.reset()  # a new log is a new run: the model's history starts afresh
    return win, estimate_calibrated(estimator, selfcal, win, val, batch, noise=noise)[0]


def replay_logs(paths: Sequence[str | os.PathLike[str]], estimator: Estimator, *, db: Any = None,
                batch: int = DEFAULT_BATCH, validity_config: ValidityConfig | None = None,
                selfcal: SelfCalConfig | None = None, selfcal_state: str | os.PathLike[str] | None = None,
                pot_noise: bool = True) -> ReplayResult:
    """Every log through the estimator; raises LogReadError / MissingMessagesError naming the file.

    Each log is one run for the self-calibration (``selfcal``, default on; ``enabled=False``
    off): it starts uncalibrated, or from ``selfcal_state`` if given (read-only here)."""
    db = db if db is not None else load_database()
    cal_cfg = selfcal if selfcal is not None else SelfCalConfig()
    cal = SelfCalibration(estimator.linkage, cal_cfg, selfcal_state) if cal_cfg.enabled else None
    if cal is not None:
        cal.state_path = None  # replay reads a saved state, never writes one
    trigger = estimator.channel_map["damper_fl"].message
    noise = watch_for(estimator, trigger_timebase(db, trigger).period_s, RATE_SAMPLES) if pot_noise else None
    return ReplayResult.concat([_replay_one(p, estimator, db, batch, validity_config, cal, noise) for p in paths])


def _replay_one(path: str | os.PathLike[str], estimator: Estimator, db: Any, batch: int,
                validity_config: ValidityConfig | None, cal: SelfCalibration | None,
                noise: PotNoiseWatch | None = None) -> ReplayResult:
    """One log as its own run (segment 0): the model's history and the self-calibration start afresh."""
    arr = read_log(path)
    counters = DecodeCounters()
    if cal is not None:
        cal.reset()
    win, est = replay_arrays(arr, estimator, db=db, source=str(path), batch=batch,
                             validity_config=validity_config, counters=counters, selfcal=cal, noise=noise)
    cal_rows, cal_events = None, []
    if cal is not None and cal.last is not None:
        cal_rows = cal.last
        cal_events = [{"segment": 0, "t_log": round(ev.t - float(win.t[0]), 4) if win.n else None, **ev.as_dict()}
                      for ev in cal.last.events]
    truth = win.fz_true if win.fz_true is not None and np.isfinite(win.fz_true).any() else None
    inputs = np.stack([win.speed, win.accel[:, 0], win.accel[:, 1]], axis=1)
    return ReplayResult(win.t, np.zeros(win.n, np.int64), est, truth, int(arr.t.shape[0]), counters, [str(path)],
                        cal_rows, cal_events, inputs)


@dataclass
class ReplayTotals:
    """Everything `metrics` reports, as totals that add log by log: a season's workers send
    these back (`replay_season`), not the logs' rows, and its pooled metrics are their sum.

    ``a + b`` is b's logs after a's (b's segments renumbered); `metrics` of a replay of several
    logs equals `metrics` of the sum of the logs' own totals (ErrorSums: bit for bit)."""

    errors: ErrorSums | None  # None: no transducer truth in any log
    mode_counts: dict[str, int]
    frames: int
    triggers: int
    counters: DecodeCounters
    backend: str
    segments: int
    cal: dict[str, Any] | None = None  # events, cal_active_rows, drift_rows (None: self-calibration off)

    @staticmethod
    def of(r: ReplayResult) -> ReplayTotals:
        e = r.estimate
        errors = None
        if r.truth is not None and np.isfinite(r.truth).any():
            errors = ErrorSums.of(e.fz, e.sigma, r.truth, e.physics_fz, r.segment)
        cal = None
        if r.calibration is not None:
            cal = {"events": list(r.cal_events), "cal_active_rows": int(r.calibration.active.sum()),
                   "drift_rows": int(r.calibration.drift.sum())}
        return ReplayTotals(errors, r.mode_counts(), r.frames, r.n, r.counters, e.backend_name, len(r.logs), cal)

    def __add__(self, other: ReplayTotals) -> ReplayTotals:
        if self.errors is None or other.errors is None:
            errors = self.errors if other.errors is None else other.errors
        else:
            errors = self.errors + other.errors
        cal = None
        if self.cal is not None and other.cal is not None:
            k = self.segments
            cal = {"events": self.cal["events"] + [{**ev, "segment": int(ev["segment"]) + k}
                                                    for ev in other.cal["events"]],
                   "cal_active_rows": self.cal["cal_active_rows"] + other.cal["cal_active_rows"],
                   "drift_rows": self.cal["drift_rows"] + other.cal["drift_rows"]}
        modes = {m: self.mode_counts.get(m, 0) + other.mode_counts.get(m, 0)
                 for m in dict.fromkeys([*self.mode_counts, *other.mode_counts])}
        return ReplayTotals(errors, modes, self.frames + other.frames, self.triggers + other.triggers,
                            DecodeCounters.total([self.counters, other.counters]), self.backend,
                            self.segments + other.segments, cal)

    def metrics(self) -> dict[str, Any]:
        """Per-corner accuracy (when truth exists), mode counts and frame counts."""
        out: dict[str, Any] = {}
        if self.errors is not None:
            vals = self.errors.figures()
            for i, c in enumerate(CORNERS):
                out[c] = {k: _num(v[i]) for k, v in vals.items()}
        out["mode_counts"] = dict(self.mode_counts)
        out["frames"] = self.frames
        out["triggers"] = self.triggers
        out["decode"] = self.counters.as_dict()
        out["backend"] = self.backend
        out["segments"] = self.segments
        if self.cal is not None:
            out["selfcal"] = dict(self.cal)
        return out


def metrics(r: ReplayResult) -> dict[str, Any]:
    """Per-corner accuracy (when truth exists), mode counts and frame counts (`ReplayTotals`)."""
    return ReplayTotals.of(r).metrics()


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


def write_csv(r: ReplayResult, path: str | os.PathLike[str], *, inputs: bool = False) -> Path:
    """t, segment, fz_est_*, fz_sigma_*, mode, stale_bits, fz_true_* (if logged), cal_offset_*_mm and
    cal_status (if the self-calibration ran); ``inputs``: then `INPUT_COLUMNS` (speed, a_x, a_y of
    the window: the season's per-log files, for error vs speed / lateral acceleration)."""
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
    if inputs:
        if r.inputs is None:
            raise ValueError("write_csv: inputs=True but the replay kept no inputs")
        cols += list(INPUT_COLUMNS)
        data.append(r.inputs)
        fmt += ["%.4f"] * 3
    arr = np.concatenate([np.asarray(d, float) for d in data], axis=1)
    p.write_text(_csv_text(arr, fmt, ",".join(cols)).replace("nan", "NaN"))
    return p


def _csv_text(arr: np.ndarray, fmt: list[str], header: str, rows_per_call: int = 4096) -> str:
    """``np.savetxt(buf, arr, fmt=fmt, delimiter=",", header=header, comments="")``, byte for byte:
    the same %-conversion of every value as Python floats (savetxt formats numpy float64 scalars,
    a float subclass: identical text), but one ``%`` over thousands of rows instead of one per row."""
    line = ",".join(fmt) + "\n"
    out = [header + "\n"]
    for i in range(0, arr.shape[0], rows_per_call):
        block = arr[i:i + rows_per_call]
        out.append((line * block.shape[0]) % tuple(block.ravel().tolist()))
    return "".join(out)


def metrics_json(m: dict[str, Any]) -> str:
    return json.dumps(m)
