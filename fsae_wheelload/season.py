"""A season of logs: one engine task per log, per-log results, a summary table and pooled metrics.

`fsae-wheelload replay LOGS... --out RESULTS/` (a folder) runs here; docs/season.md has the
commands and the results-folder layout (another tool, `report`, reads it: keep it stable).

Each task gets only paths and a small picklable `ReplayConfig`; the worker builds its own
estimator (an onnxruntime session is never pickled), replays its log exactly as `replay` does
for that log alone (`replay_logs([log])`), writes ``logs/<log_id>/`` itself and sends back its
`ReplayTotals` (sums, counts and maxima: a few kB, not the log's rows). The client adds the
totals of the logs that worked, in log order, so the pooled metrics are those of `replay --json`
over the same logs (tests/test_season_replay.py), whatever the number of workers, and a season of
100 h needs no client holding 100 h of rows. A failing log becomes a ``status=failed`` row; the
others go on.
"""

from __future__ import annotations

import csv
import datetime
import functools
import glob
import hashlib
import io
import json
import operator
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .canio.validity import StatusBits
from .errors import ConfigError
from .mode import EstimatorMode
from .replay import DEFAULT_BATCH, ReplayResult, ReplayTotals, replay_logs, write_csv
from .window import CORNERS

__all__ = ["DROPOUT_BITS", "LOG_SUFFIXES", "SUMMARY_COLUMNS", "ReplayConfig", "SeasonResult", "expand_logs",
           "log_ids", "replay_season", "summary_row"]

LOG_SUFFIXES = (".blf", ".asc", ".log", ".trc", ".csv", ".mf4")  # the CAN log formats replay reads
# What a folder given as input is searched for: the log formats that are not also every other
# tool's text output (.csv and .log files are taken only when named or globbed), and never inside a
# results folder (one holding summary.csv) of an earlier season run.
FOLDER_SUFFIXES = (".blf", ".asc", ".trc", ".mf4")

# A row is a dropout when an input is missing or unusable: the stale bits (0-6), NaN / range / stuck,
# bus errors and a gap in the Dampers stream. Not MODEL (physics-only runs set it on every row),
# ENVELOPE, CAL_DRIFT or CAL_ACTIVE: those describe the estimate, not lost input.
DROPOUT_BITS = int(StatusBits.DAMPERS | StatusBits.STEERING | StatusBits.IMU_ACCEL | StatusBits.IMU_GYRO
                   | StatusBits.WHEEL_SPEEDS | StatusBits.VEHICLE_SPEED | StatusBits.UPRIGHT_ACCEL
                   | StatusBits.NAN_INPUT | StatusBits.OUT_OF_RANGE | StatusBits.STUCK | StatusBits.BUS_ERROR
                   | StatusBits.TIME_GAP)

SUMMARY_COLUMNS = (
    "log", "log_id", "date", "car", "vehicle_sha256", "model_sha256", "backend", "minutes", "frames", "triggers",
    *(f"rmse_{c}_n" for c in CORNERS), "rmse_n", "physics_rmse_n", "coverage_95",
    "frac_model", "frac_physics_fallback", "frac_degraded", "frac_no_output",
    "dropouts", "time_gaps", "decode_errors", "status", "error",
)


@dataclass(frozen=True)
class ReplayConfig:
    """What a worker needs to build the estimator and replay one log (paths, absolute; picklable)."""

    vehicle: str
    model: str | None = None
    physics_only: bool = False
    lut: str | None = None
    channels: str | None = None
    batch: int = DEFAULT_BATCH
    selfcal: bool = True
    selfcal_state: str | None = None
    pot_noise: bool = True  # widen sigma where the pots are noisier than calibrated (pot_noise.json)

    def build_estimator(self) -> Any:
        from .estimator import build_estimator

        return build_estimator(self.vehicle, lut_path=self.lut, model_path=self.model,
                               channels_path=self.channels, physics_only=self.physics_only, strict_model=True)

    def replay(self, log: str | os.PathLike[str]) -> ReplayResult:
        """`replay_logs([log])` with a fresh estimator: the result of `replay` on this log alone."""
        from .calibration import SelfCalConfig

        return replay_logs([log], self.build_estimator(), batch=self.batch,
                           selfcal=SelfCalConfig(enabled=self.selfcal), selfcal_state=self.selfcal_state,
                           pot_noise=self.pot_noise)


# --------------------------------------------------------------------------- inputs
def _is_glob(s: str) -> bool:
    return any(ch in s for ch in "*?[")


def expand_logs(specs: Sequence[str | os.PathLike[str]], *, exclude: str | os.PathLike[str] | None = None
                ) -> list[Path]:
    """Files, folders (searched for `FOLDER_SUFFIXES`, outside results folders) and globs (``**``) ->
    log paths. A folder's or a glob's matches are sorted; explicit files keep their place;
    a path found twice is kept once; anything under ``exclude`` (the results folder) is skipped.
    A folder or glob that matches nothing is a `ConfigError` naming it; a missing explicit file
    is left for the reader to report (naming the file)."""
    ex = os.path.abspath(exclude) if exclude is not None else None
    out: list[Path] = []
    seen: set[str] = set()
    for spec in specs:
        s = os.fspath(spec)
        if os.path.isdir(s):
            found = sorted(str(p) for p in Path(s).rglob("*") if p.is_file() and p.suffix.lower() in FOLDER_SUFFIXES
                           and not _in_results_folder(p, Path(s)))
            what = (f"folder {s}: no CAN logs ({' '.join(FOLDER_SUFFIXES)}) in it or below, outside results "
                    "folders (.csv and .log logs: name them or use a glob)")
        elif _is_glob(s) and not os.path.exists(s):
            found = sorted(p for p in glob.glob(s, recursive=True) if os.path.isfile(p))
            what = f"glob {s!r}: matches no file"
        else:
            found, what = [s], ""
        if ex is not None:
            found = [f for f in found if not (os.path.abspath(f) + os.sep).startswith(ex + os.sep)]
        if not found:
            raise ConfigError(f"replay: {what}")
        for f in found:
            key = os.path.abspath(f)
            if key not in seen:
                seen.add(key)
                out.append(Path(f))
    return out


def _in_results_folder(p: Path, top: Path) -> bool:
    """``p`` lies in a folder (at or below ``top``) that holds a summary.csv: an earlier run's output."""
    for d in p.parents:
        if (d / "summary.csv").is_file():
            return True
        if d == top:
            return False
    return False


def log_ids(paths: Sequence[str | os.PathLike[str]]) -> list[str]:
    """Each log's path relative to the inputs' common folder, ``/`` -> ``__``, suffix kept:
    ``a/run1.blf`` and ``b/run1.blf`` stay apart (``a__run1.blf``, ``b__run1.blf``). Two logs
    that would share an id (``a/run1.blf`` and a file named ``a__run1.blf``) are a `ConfigError`:
    their tasks would write one folder."""
    absp = [os.path.abspath(p) for p in paths]
    if not absp:
        return []
    root = os.path.commonpath([os.path.dirname(p) for p in absp])
    ids = [Path(os.path.relpath(p, root)).as_posix().replace("/", "__") for p in absp]
    seen: dict[str, str] = {}
    for i, p in zip(ids, absp):
        if i in seen:
            raise ConfigError(f"replay: {seen[i]} and {p} would both be written to logs/{i}/: rename one")
        seen[i] = p
    return ids


def log_date(path: str | os.PathLike[str]) -> str:
    """ISO 8601 UTC start of the log: the BLF header's start time, else the file's mtime."""
    ts = 0.0
    if str(path).lower().endswith(".blf"):
        from .canio import blf

        try:
            ts = float(blf.read_blf_header(path).start_timestamp)
        except (OSError, blf.BlfFallback):
            ts = 0.0
    if not ts > 0:
        try:
            ts = os.stat(path).st_mtime
        except OSError:
            return ""
    return datetime.datetime.fromtimestamp(ts, tz=datetime.UTC).isoformat(timespec="seconds").replace("+00:00", "Z")


def file_sha256(path: str | os.PathLike[str] | None) -> str:
    if path is None:
        return ""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# --------------------------------------------------------------------------- one log
def corner_mean(vals: list[float | None]) -> float | None:
    """The mean over the corners, as summary.csv's rmse_n / coverage_95: blank if any corner is."""
    if not vals or any(v is None for v in vals):
        return None
    return round(float(np.mean(vals)), 4)


def summary_row(r: ReplayResult, m: dict[str, Any], base: dict[str, Any]) -> dict[str, Any]:
    """One log's row of summary.csv (``base``: log, log_id, date, car and the hashes)."""
    row = dict.fromkeys(SUMMARY_COLUMNS)
    row.update(base)
    n = max(r.n, 1)
    row["backend"] = m["backend"]
    row["minutes"] = round(float(r.t[-1] - r.t[0]) / 60.0, 4) if r.n > 1 else 0.0
    row["frames"], row["triggers"] = m["frames"], m["triggers"]
    if "fl" in m:
        for c in CORNERS:
            row[f"rmse_{c}_n"] = m[c]["rmse_n"]
        row["rmse_n"] = corner_mean([m[c]["rmse_n"] for c in CORNERS])
        row["physics_rmse_n"] = corner_mean([m[c]["physics_rmse_n"] for c in CORNERS])
        row["coverage_95"] = corner_mean([m[c]["coverage_95"] for c in CORNERS])
    for mode in EstimatorMode:
        row[f"frac_{mode.name.lower()}"] = round(m["mode_counts"][mode.name] / n, 6)
    bits = np.asarray(r.estimate.stale_bits, np.int64)
    row["dropouts"] = int(np.count_nonzero(bits & DROPOUT_BITS))
    gap = (bits & int(StatusBits.TIME_GAP)) != 0
    row["time_gaps"] = int(np.count_nonzero(gap & ~np.concatenate([[False], gap[:-1]])))
    d = m["decode"]
    row["decode_errors"] = int(d["received"] - d["decoded"])
    row["status"], row["error"] = "ok", ""
    return row


def _peak_rss_mib() -> float | None:
    try:
        import resource
    except ImportError:  # pragma: no cover - not POSIX
        return None
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)  # Linux: KiB


def replay_one_log(log: str, given: str, log_id: str, out_dir: str, config: ReplayConfig,
                   base: dict[str, Any]) -> tuple[ReplayTotals, dict[str, Any], float | None]:
    """The engine task: replay one log, write ``logs/<log_id>/`` (estimates.csv, metrics.json);
    returns the log's totals (not its rows: the client pools a season from these), its summary
    row and the process's peak RSS (MiB) after it."""
    r = config.replay(log)
    r.logs = [given]
    totals = ReplayTotals.of(r)
    m = totals.metrics()
    row = summary_row(r, m, {**base, "log": given, "log_id": log_id, "date": log_date(log)})
    d = Path(out_dir) / "logs" / log_id
    d.mkdir(parents=True, exist_ok=True)
    write_csv(r, d / "estimates.csv", inputs=True)
    (d / "metrics.json").write_text(json.dumps({**m, "summary": row}, indent=1) + "\n")
    return totals, row, _peak_rss_mib()


# --------------------------------------------------------------------------- the season
@dataclass
class SeasonResult:
    rows: list[dict[str, Any]]
    pooled: dict[str, Any] | None  # None: no log worked
    failed: list[str]  # log_ids
    errors: dict[str, str]  # log -> the first line of its error
    wall_s: float
    peak_rss_mib: float | None = None  # largest peak RSS of a process that ran a task (a worker, or this one)
    task_s: list[float] | None = None  # seconds of each task on its worker, in log order

    @property
    def ok(self) -> bool:
        return not self.failed


def _first_line(err: str) -> str:
    return next((ln.strip() for ln in err.splitlines() if ln.strip()), "unknown error")


def _write_summary_csv(rows: list[dict[str, Any]], path: Path) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(SUMMARY_COLUMNS), lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: "" if row.get(k) is None else row[k] for k in SUMMARY_COLUMNS})
    path.write_text(buf.getvalue())


def replay_season(logs: Sequence[str | os.PathLike[str]], out_dir: str | os.PathLike[str], config: ReplayConfig,
                  engine: Any, *, car: str = "", model_path: str | os.PathLike[str] | None = None,
                  progress: Any = "stderr") -> SeasonResult:
    """Replay every log on the engine (`fsae_wheelload.engine.EngineConfig`) and write the results folder."""
    import sys

    from .engine import map_tasks

    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    given = [os.fspath(p) for p in logs]
    ids = log_ids(given)
    base = {"car": car, "vehicle_sha256": file_sha256(config.vehicle),
            "model_sha256": "" if config.physics_only or model_path is None else file_sha256(model_path)}
    tasks = [(lid, (os.path.abspath(g), g, lid, os.path.abspath(out), config, base), {}) for g, lid in zip(given, ids)]
    outcomes = map_tasks(replay_one_log, tasks, engine, label="replay",
                         progress=sys.stderr if progress == "stderr" else progress)
    rows: list[dict[str, Any]] = []
    parts: list[ReplayTotals] = []
    failed: list[str] = []
    errors: dict[str, str] = {}
    peaks: list[float | None] = []
    for g, lid, o in zip(given, ids, outcomes):
        if o.ok:
            totals, row, rss = o.value
            peaks.append(rss)
            parts.append(totals)
            rows.append(row)
            continue
        first = _first_line(o.error or "")
        row = dict.fromkeys(SUMMARY_COLUMNS)
        row.update({**base, "log": g, "log_id": lid, "date": log_date(g), "status": "failed", "error": first})
        rows.append(row)
        failed.append(lid)
        errors[g] = first
        stale = out / "logs" / lid
        if stale.is_dir():  # an earlier run's results for this log would look current
            shutil.rmtree(stale)
    pooled = functools.reduce(operator.add, parts).metrics() if parts else None
    wall = round(time.perf_counter() - t0, 3)
    _write_summary_csv(rows, out / "summary.csv")
    (out / "pooled_metrics.json").write_text(json.dumps(pooled, indent=1) + "\n")
    peak = max((p for p in peaks if p is not None), default=None)
    summary = {"engine": engine.describe(), "wall_s": wall, "logs": rows, "pooled": pooled, "failed": failed,
               "config": asdict(config), "peak_rss_mib": peak,
               "task_s": {lid: round(o.seconds, 3) for lid, o in zip(ids, outcomes)}}
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return SeasonResult(rows, pooled, failed, errors, wall, peak, [o.seconds for o in outcomes])
