"""The season report: one self-contained HTML file from a results folder of `fsae-wheelload replay --out`.

Why HTML and not a PDF or a dashboard: it opens on any laptop in the pits, offline, with no server
and nothing to install; it can be mailed or archived next to the logs. Every figure is a matplotlib
PNG embedded as a base64 ``data:`` URI, the style is inline, and there is no JavaScript at all.

The results folder (written by season replay; README "Season"):

    summary.csv            one row per log (log, log_id, date, car, hashes, minutes, RMSE, modes, status, error)
    summary.json           {"engine", "wall_s", "logs": [rows], "pooled": {...}, "failed": [log_ids]}
    logs/<log_id>/estimates.csv, logs/<log_id>/metrics.json

Per log the report shows Fz per corner with +-2 sigma and truth, a timeline of the mode and of every
status bit that was set, coverage and RMSE per corner, and RMSE in bins of speed and of lateral
acceleration. Optional columns may be missing (no transducers, no speed): the report says what it
cannot show instead of failing; a failed log is a red row with its error.

matplotlib is imported only when a figure is drawn (`fsae_wheelload.plotting`): the logger's lean
runtime never imports this module's plotting path.
"""

from __future__ import annotations

import base64
import csv
import datetime as _dt
import html
import io
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ConfigError
from .metrics import Z95, binned_rmse, coverage_95, mean_sigma, rmse
from .mode import EstimatorMode
from .season import corner_mean
from .window import CORNERS

__all__ = ["DEFAULT_MAX_POINTS", "LogData", "ReportError", "ReportResult", "Season", "load_season",
           "nice_edges", "render_html", "write_report"]

DEFAULT_MAX_POINTS = 5000  # samples per trace in the Fz figure: enough for the eye, a small PNG
MIN_BIN_COUNT = 50  # samples a bin needs before its RMSE is drawn (0.1 s at 500 Hz)
FIGURE_DPI = 100


class ReportError(ConfigError):
    """The results folder cannot be used (names the file and what was expected); exit 3."""


@dataclass
class LogData:
    """One outing: its summary row and, if it replayed, its estimates columns and metrics."""

    row: dict[str, str]
    log_id: str
    columns: dict[str, np.ndarray] | None = None
    metrics: dict[str, Any] | None = None
    problem: str | None = None  # why its estimates could not be read (the section says so)

    @property
    def ok(self) -> bool:
        return self.row.get("status", "ok").strip().lower() != "failed"

    @property
    def name(self) -> str:
        """The log's file name (its id if the summary has no path)."""
        return Path(self.row.get("log") or self.log_id).name

    @property
    def has_truth(self) -> bool:
        c = self.columns
        return c is not None and all(f"fz_true_{k}" in c for k in CORNERS) and bool(
            np.isfinite(np.stack([c[f"fz_true_{k}"] for k in CORNERS], -1)).any())

    def block(self, prefix: str) -> np.ndarray:
        assert self.columns is not None
        return np.stack([self.columns[f"{prefix}_{k}"] for k in CORNERS], -1)


@dataclass
class Season:
    root: Path
    logs: list[LogData]
    summary: dict[str, Any] = field(default_factory=dict)  # summary.json (engine, wall_s, pooled), if any


@dataclass
class ReportResult:
    path: Path
    logs: int
    failed: int
    figures: dict[str, list[str]]  # log_id -> figure names, in page order
    bytes: int

    def as_dict(self) -> dict[str, Any]:
        return {"path": str(self.path), "logs": self.logs, "failed": self.failed, "bytes": self.bytes,
                "figures": self.figures}


# ------------------------------------------------------------------------------------------ reading


def _read_estimates(path: Path) -> dict[str, np.ndarray]:
    with path.open() as f:
        header = f.readline().strip().split(",")
    if not header or header == [""]:
        raise ValueError("empty file")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    if data.size == 0:
        data = np.empty((0, len(header)))
    if data.shape[1] != len(header):
        raise ValueError(f"{data.shape[1]} columns per row, {len(header)} in the header")
    return {name: data[:, i] for i, name in enumerate(header)}


def load_season(results_dir: str | os.PathLike[str]) -> Season:
    """The results folder, read; a missing folder or summary is a ReportError naming it, a broken
    per-log file only marks that log (``LogData.problem``)."""
    root = Path(results_dir)
    if not root.is_dir():
        raise ReportError(f"{root}: not a folder; expected the --out folder of `fsae-wheelload replay LOGS --out`")
    summary: dict[str, Any] = {}
    sj = root / "summary.json"
    if sj.exists():
        try:
            summary = json.loads(sj.read_text())
        except (OSError, ValueError) as e:
            raise ReportError(f"{sj}: not readable JSON ({e})") from None
    sc = root / "summary.csv"
    if sc.exists():
        with sc.open(newline="") as f:
            rows = [{k: (v or "") for k, v in r.items() if k is not None} for r in csv.DictReader(f)]
    elif isinstance(summary.get("logs"), list):
        rows = [{k: "" if v is None else str(v) for k, v in r.items()} for r in summary["logs"]]
    else:
        raise ReportError(f"{sc}: missing; expected summary.csv with one row per log "
                          "(written by `fsae-wheelload replay LOGS --out DIR`)")
    logs = []
    for i, r in enumerate(rows):
        log_id = r.get("log_id") or Path(r.get("log", f"log{i}")).stem
        d = LogData(r, log_id)
        if d.ok:
            est = root / "logs" / log_id / "estimates.csv"
            try:
                d.columns = _read_estimates(est)
            except (OSError, ValueError) as e:
                d.problem = f"{est}: cannot read the estimates ({e})"
            mj = root / "logs" / log_id / "metrics.json"
            if mj.exists():
                try:
                    d.metrics = json.loads(mj.read_text())
                except (OSError, ValueError):
                    d.metrics = None
        logs.append(d)
    return Season(root, logs, summary if isinstance(summary, dict) else {})


# ------------------------------------------------------------------------------------------ numbers


def nice_edges(lo: float, hi: float, target: int = 12, *, symmetric: bool = False) -> np.ndarray:
    """Bin edges on a round step (1, 2, 2.5 or 5 x 10^k) covering [lo, hi] in about ``target`` bins."""
    if symmetric:
        a = max(abs(lo), abs(hi))
        lo, hi = -a, a
    span = hi - lo if hi > lo else 1.0
    raw = span / target
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(s * mag for s in (1.0, 2.0, 2.5, 5.0, 10.0) if s * mag >= raw * (1 - 1e-9))
    start = math.floor(lo / step + 1e-9) * step
    stop = max(math.ceil(hi / step - 1e-9) * step, start + step)
    return np.round(np.arange(start, stop + step / 2, step), 10)


def _f(row: dict[str, str], key: str) -> float | None:
    v = row.get(key, "")
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _fmt(x: float | None, fmt: str = ".1f", missing: str = "–") -> str:
    return missing if x is None or not math.isfinite(x) else format(x, fmt)


def _short(h: str, n: int = 8) -> str:
    return h[:n] if h else "–"


def _anchor(log_id: str) -> str:
    return "log-" + re.sub(r"[^A-Za-z0-9_-]", "_", log_id)


def _mode_fractions(d: LogData) -> dict[str, float | None]:
    out = {m.name: _f(d.row, f"frac_{m.name.lower()}") for m in EstimatorMode}
    if any(v is None for v in out.values()) and d.columns is not None and "mode" in d.columns:
        mode = d.columns["mode"].astype(np.int64)
        n = max(1, mode.size)
        out = {m.name: float((mode == int(m)).sum()) / n for m in EstimatorMode}
    return out


# ------------------------------------------------------------------------------------------ figures


def _png(fig) -> str:
    from .plotting import _pyplot

    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=FIGURE_DPI)
    finally:
        _pyplot().close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _figures(d: LogData, max_points: int) -> list[tuple[str, str, str, str]]:
    """(name, heading, caption, base64 PNG) per figure of one log."""
    from .plotting import binned_error_figure, decimation, estimates_figure, min_run_width, timeline_figure

    c = d.columns
    assert c is not None
    t = c["t"]
    n = int(t.shape[0])
    out = []
    truth = d.block("fz_true") if d.has_truth else None
    step = decimation(n, max_points)
    cap = (f"{n} estimates; the plot shows 1 in {step} (peaks between plotted samples may be hidden). "
           if step > 1 else f"{n} estimates, all plotted. ")
    cap += ("Black: wheel-force transducer. " if truth is not None else "No transducers on this outing. ")
    cap += "Blue band: estimate ± 2σ (the estimator's own uncertainty)."
    fig = estimates_figure(t, d.block("fz_est"), d.block("fz_sigma"), truth, max_points=max_points,
                           title=f"{d.name}: vertical load per corner", figsize=(12, 6.4))
    out.append(("fz", "Vertical load per corner", cap, _png(fig)))
    if "mode" in c and "stale_bits" in c:
        fig = timeline_figure(t, c["mode"], c["stale_bits"].astype(np.int64),
                              title=f"{d.name}: estimator mode and status bits")
        w = min_run_width(t)
        out.append(("timeline", "Mode and status bits",
                    ("Top row: which rule answered each estimate (MODEL, PHYSICS_FALLBACK, DEGRADED, NO_OUTPUT). "
                    "Grey rows: when each EstimatorStatus.StaleInputs bit was set (only bits set at least once "
                    f"are shown; every sample counted, nothing decimated; a run shorter than {w:.2g} s is drawn "
                    f"{w:.2g} s wide so that it shows)."), _png(fig)))
    if truth is not None:
        panels = []
        if "speed_mps" in c:
            v = c["speed_mps"]
            fin = v[np.isfinite(v)]
            if fin.size:
                edges = nice_edges(float(fin.min()), float(fin.max()))
                r, k = binned_rmse(v, d.block("fz_est"), truth, edges)
                panels.append({"label": "vehicle speed [m/s]", "edges": edges, "rmse": r, "count": k})
        if "ay_mps2" in c:
            a = c["ay_mps2"]
            fin = a[np.isfinite(a)]
            if fin.size:
                edges = nice_edges(float(fin.min()), float(fin.max()), symmetric=True)
                r, k = binned_rmse(a, d.block("fz_est"), truth, edges)
                panels.append({"label": "lateral acceleration a_y [m/s²] (+ left)", "edges": edges, "rmse": r,
                               "count": k})
        if panels:
            fig = binned_error_figure(panels, min_count=MIN_BIN_COUNT,
                                      title=f"{d.name}: Fz error against driving condition (RMSE per bin)")
            out.append(("error", "Error vs speed and lateral acceleration",
                        (f"RMSE of the estimate against the transducer in each bin (lines, left axis); samples "
                        f"per bin (grey bars, right axis). Bins with fewer than {MIN_BIN_COUNT} samples show their "
                        f"count only."), _png(fig)))
    return out


# ------------------------------------------------------------------------------------------ HTML

_CSS = """
body{font:14px/1.4 -apple-system,"Segoe UI",Roboto,"DejaVu Sans",Arial,sans-serif;color:#1a1a1a;margin:0;
 background:#f4f5f7}
main{max-width:1300px;margin:0 auto;padding:16px 24px 48px}
h1{font-size:24px;margin:8px 0 4px}h2{font-size:19px;margin:0 0 6px}h3{font-size:15px;margin:18px 0 4px}
.sub{color:#555;margin:0 0 12px}
section{background:#fff;border:1px solid #d8dbe0;border-radius:6px;padding:14px 18px;margin:16px 0}
.scroll{overflow-x:auto}
table{border-collapse:collapse;font-size:12.5px;font-variant-numeric:tabular-nums}
th,td{padding:3px 6px;border-bottom:1px solid #e4e6ea;text-align:right;white-space:nowrap}
th{background:#eef0f3;font-weight:600;vertical-align:bottom;line-height:1.2}
th.grp{text-align:center;border-bottom:1px solid #c8ccd2}
td.l,th.l{text-align:left}
tr.failed td{background:#fde2e2;color:#8b0000}
tr.pooled td{font-weight:600;border-top:2px solid #999}
td.err{text-align:left;white-space:normal;overflow-wrap:anywhere}
td.name{white-space:normal;overflow-wrap:anywhere;max-width:230px}
.hash{font-family:"DejaVu Sans Mono",monospace;font-size:11.5px}
.modebar{display:inline-flex;width:64px;height:11px;border:1px solid #999;vertical-align:middle}
.modebar span{display:block;height:100%}
.m0{background:#2e7d32}.m1{background:#1e88e5}.m2{background:#fb8c00}.m3{background:#c62828}
.key span{display:inline-block;width:10px;height:10px;margin:0 3px 0 10px;vertical-align:middle}
dl.meta{display:grid;grid-template-columns:max-content minmax(0,1fr) max-content minmax(0,1fr) max-content minmax(0,1fr);gap:2px 12px;
 margin:6px 0 8px;font-size:13px}
dl.meta dt{color:#555}dl.meta dd{margin:0;overflow-wrap:anywhere}
img{max-width:100%;height:auto;display:block;margin:4px 0}
.cap{color:#444;font-size:12.5px;margin:2px 0 8px}
.covbar{position:relative;display:inline-block;width:160px;height:12px;background:#e8eaed;vertical-align:middle}
.covbar span{position:absolute;left:0;top:0;bottom:0}
.covbar i{position:absolute;left:95%;top:-3px;bottom:-3px;border-left:2px solid #111}
.good{background:#43a047}.warn{background:#fb8c00}.bad{background:#e53935}
.notice{background:#fff6e0;border-left:4px solid #fb8c00;padding:6px 10px;margin:8px 0}
.failbox{background:#fde2e2;border-left:4px solid #c62828;padding:6px 10px;color:#8b0000}
a{color:#0b57d0;text-decoration:none}
"""


def _e(x: Any) -> str:
    return html.escape("" if x is None else str(x), quote=True)


def _modebar(fr: dict[str, float | None]) -> str:
    if any(v is None for v in fr.values()):
        return "–"
    parts = "".join(f'<span class="m{int(m)}" style="width:{100 * (fr[m.name] or 0):.2f}%"></span>'
                    for m in EstimatorMode)
    tip = ", ".join(f"{m.name} {100 * (fr[m.name] or 0):.1f} %" for m in EstimatorMode)
    return f'<span class="modebar" title="{_e(tip)}">{parts}</span> model {100 * (fr["MODEL"] or 0):.1f} %'


def _pooled_value(pooled: dict[str, Any], corner: str | None, key: str) -> float | None:
    """A pooled metric, per corner (``pooled[corner][key]``, as `replay.metrics` writes it) or overall."""
    v = pooled.get(key) if corner is None else (pooled.get(corner) or {}).get(key)
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


_SUMMARY_HEAD = ('<tr><th class=l rowspan=2>outing</th><th class=l rowspan=2>date</th><th class=l rowspan=2>car</th>'
                 '<th rowspan=2>min</th><th colspan=5 class=grp>RMSE [N]</th><th rowspan=2>physics<br>RMSE [N]</th>'
                 '<th rowspan=2>cov<br>95 %</th><th class=l rowspan=2>time in mode</th>'
                 '<th rowspan=2>drop-<br>outs</th><th rowspan=2>time<br>gaps</th><th rowspan=2>decode<br>errors</th>'
                 '<th class=l rowspan=2>backend</th><th class=l rowspan=2>sha256 of<br>vehicle / model</th></tr>'
                 '<tr><th>FL</th><th>FR</th><th>RL</th><th>RR</th><th>all</th></tr>')
_NCOLS = 17


def _date(text: str) -> str:
    """ISO 8601 as an engineer reads it (date and minute, the zone if not UTC); unparsable: as given."""
    try:
        d = _dt.datetime.fromisoformat(text)
    except (TypeError, ValueError):
        return text
    zone = "" if d.utcoffset() in (None, _dt.timedelta(0)) else d.strftime(" %z")
    return d.strftime("%Y-%m-%d %H:%M") + zone


def _summary_table(season: Season) -> str:
    rows = []
    for d in season.logs:
        r = d.row
        name = r.get("log") or d.log_id
        link = f'<a href="#{_anchor(d.log_id)}">{_e(d.name).replace("_", "_<wbr>")}</a>'
        head = (f'<td class="l name" title="{_e(name)}">{link}</td>'
                f'<td class=l title="{_e(r.get("date", ""))}">{_e(_date(r.get("date", "")))}</td>'
                f'<td class=l>{_e(r.get("car", ""))}</td><td>{_fmt(_f(r, "minutes"), ".1f")}</td>')
        if not d.ok:
            rows.append(f'<tr class="failed">{head}<td class="err" colspan="{_NCOLS - 4}"><b>FAILED</b>: '
                        f'{_e(r.get("error") or "no error message recorded")}</td></tr>')
            continue
        cov = _f(r, "coverage_95")
        cells = [f"<td>{_fmt(_f(r, f'rmse_{c}_n'))}</td>" for c in CORNERS]
        cells += [f"<td><b>{_fmt(_f(r, 'rmse_n'))}</b></td>", f"<td>{_fmt(_f(r, 'physics_rmse_n'))}</td>",
                  f"<td>{_fmt(None if cov is None else 100 * cov, '.1f')}</td>",
                  f"<td class=l>{_modebar(_mode_fractions(d))}</td>"]
        cells += [f"<td>{_e(r.get(k, '') or '–')}</td>" for k in ("dropouts", "time_gaps", "decode_errors")]
        cells += [f'<td class=l>{_e(r.get("backend", "") or "–")}</td>',
                  (f'<td class="l hash" title="vehicle {_e(r.get("vehicle_sha256", "") or "-")}, model '
                   f'{_e(r.get("model_sha256", "") or "- (physics only)")}">{_e(_short(r.get("vehicle_sha256", "")))}'
                   f' / {_e(_short(r.get("model_sha256", "")))}</td>')]
        rows.append(f"<tr>{head}{''.join(cells)}</tr>")
    pooled = season.summary.get("pooled")
    if isinstance(pooled, dict) and pooled:
        vals = [_pooled_value(pooled, c, "rmse_n") for c in CORNERS]
        if any(v is not None for v in vals):
            cov = corner_mean([_pooled_value(pooled, c, "coverage_95") for c in CORNERS])
            allv = _pooled_value(pooled, None, "rmse_n")
            allv = corner_mean(vals) if allv is None else allv  # as summary.csv's rmse_n
            phys = corner_mean([_pooled_value(pooled, c, "physics_rmse_n") for c in CORNERS])
            rows.append('<tr class="pooled"><td class=l colspan="4">pooled, all outings with transducers</td>'
                        + "".join(f"<td>{_fmt(v)}</td>" for v in vals)
                        + f"<td>{_fmt(allv)}</td><td>{_fmt(phys)}</td>"
                        + f"<td>{_fmt(None if cov is None else 100 * cov)}</td><td colspan={_NCOLS - 11}></td></tr>")
    key = "".join(f'<span class="m{int(m)}"></span>{m.name}' for m in EstimatorMode)
    return (f'<div class="scroll"><table class="summary"><thead>{_SUMMARY_HEAD}</thead><tbody>{"".join(rows)}'
            f'</tbody></table></div><p class="cap key">RMSE: estimate vs wheel-force transducer, blank where the '
            f'car had none. cov 95 %: share of transducer samples inside estimate ± {Z95:.2f}σ (95 % is the '
            f'target; the per-corner figure is in each outing below). Mode colours:{key}. Hashes: first 8 hex '
            f'digits of the sha256 (hover for all).</p>')


def _covbar(c: float | None) -> str:
    if c is None:
        return "–"
    cls = "good" if 0.90 <= c <= 0.99 else "warn" if 0.80 <= c else "bad"
    return (f'<span class="covbar" title="95 % target marked"><span class="{cls}" style="width:{100 * c:.1f}%">'
            f'</span><i></i></span> {100 * c:.1f} %')


def _accuracy_table(d: LogData) -> str:
    est, sig, true = d.block("fz_est"), d.block("fz_sigma"), d.block("fz_true")
    r, cov, ms = rmse(est, true), coverage_95(est, sig, true), mean_sigma(sig, true)
    n = np.isfinite(est).all(1) & np.isfinite(true).all(1)
    phys = None
    if d.metrics and all(isinstance(d.metrics.get(c), dict) for c in CORNERS):
        phys = [d.metrics[c].get("physics_rmse_n") for c in CORNERS]
    rows = []
    for i, c in enumerate(CORNERS):
        p = phys[i] if phys is not None else None
        rows.append(f"<tr><td class=l>{c.upper()}</td><td>{_fmt(float(r[i]))}</td>"
                    f"<td>{_fmt(None if p is None else float(p))}</td><td>{_fmt(float(ms[i]))}</td>"
                    f"<td class=l>{_covbar(None if math.isnan(cov[i]) else float(cov[i]))}</td></tr>")
    return ("<table><thead><tr><th class=l>corner</th><th>RMSE [N]</th><th>physics RMSE [N]</th>"
            "<th>mean σ [N]</th><th class=l>coverage of the 95 % interval (target 95 %, marked)</th></tr></thead>"
            f"<tbody>{''.join(rows)}</tbody></table><p class=cap>Over {int(n.sum())} samples with all four "
            "transducers and estimates. Coverage below 95 %: the estimator is over-confident; far above: its "
            "σ is wider than it needs to be.</p>")


def _log_section(d: LogData, max_points: int, figures: dict[str, list[str]]) -> str:
    r = d.row
    name = r.get("log") or d.log_id
    meta = [("car", r.get("car")), ("date", r.get("date")), ("minutes", _fmt(_f(r, "minutes"), ".2f")),
            ("model sha256", r.get("model_sha256")), ("vehicle sha256", r.get("vehicle_sha256")),
            ("backend", r.get("backend")), ("frames", r.get("frames")), ("estimates", r.get("triggers")),
            ("dropouts", r.get("dropouts")), ("time gaps", r.get("time_gaps")),
            ("decode errors", r.get("decode_errors")), ("log id", d.log_id)]
    dl = "".join(f'<dt>{_e(k)}</dt><dd class="{"hash" if "sha" in k else ""}">{_e(v or "–")}</dd>' for k, v in meta)
    parts = [(f'<section class="log" id="{_anchor(d.log_id)}"><h2>{_e(Path(name).name)}</h2>'
             f'<dl class="meta">{dl}</dl>')]
    figures[d.log_id] = []
    if not d.ok:
        parts.append(f'<div class="failbox"><b>This log failed</b> and has no estimates: '
                     f'{_e(r.get("error") or "no error message recorded")}</div></section>')
        return "".join(parts)
    if d.problem is not None or d.columns is None:
        parts.append(f'<div class="failbox">{_e(d.problem or "no estimates")}</div></section>')
        return "".join(parts)
    if d.columns["t"].size == 0:
        parts.append('<div class="notice">This log produced no estimates.</div></section>')
        return "".join(parts)
    if not d.has_truth:
        parts.append('<div class="notice">No transducers on this outing: estimates only, no error, '
                     'coverage or error-vs-condition figures.</div>')
    figs = _figures(d, max_points)
    for fname, heading, cap, b64 in figs:
        parts.append(f"<h3>{_e(heading)}</h3>"
                     f'<img data-figure="{fname}" alt="{_e(heading)}, {_e(Path(name).name)}" '
                     f'src="data:image/png;base64,{b64}"><p class="cap">{_e(cap)}</p>')
        figures[d.log_id].append(fname)
        if fname == "timeline" and d.has_truth:
            parts.append("<h3>Accuracy and coverage per corner</h3>" + _accuracy_table(d))
    if d.has_truth and ("speed_mps" not in d.columns or "ay_mps2" not in d.columns):
        parts.append('<div class="notice">This results folder has no speed / lateral acceleration column for '
                     'this log: the error-vs-condition figure is limited to what it has.</div>')
    parts.append("</section>")
    return "".join(parts)


def render_html(season: Season, *, max_points: int = DEFAULT_MAX_POINTS) -> tuple[str, dict[str, list[str]]]:
    """The whole page and, per log id, the figures it holds (name list, page order)."""
    figures: dict[str, list[str]] = {}
    n = len(season.logs)
    failed = sum(not d.ok for d in season.logs)
    s = season.summary
    extra = []
    if s.get("engine"):
        extra.append(f"engine {s['engine']}")
    if isinstance(s.get("wall_s"), (int, float)):
        extra.append(f"replay wall time {s['wall_s']:.1f} s")
    mins = [x for x in (_f(d.row, "minutes") for d in season.logs) if x is not None]
    now = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    sub = (f"{n} outing{'s' if n != 1 else ''} ({sum(mins):.1f} min on track), {failed} failed. "
           + "; ".join(extra) + (". " if extra else "") + f"Generated {now} from {season.root}.")
    sections = "".join(_log_section(d, max_points, figures) for d in season.logs)
    title = f"Wheel load season report: {season.root.resolve().name}"
    page = (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{_e(title)}</title>'
            f'<meta name="viewport" content="width=device-width, initial-scale=1"><style>{_CSS}</style></head>'
            f'<body><main><h1>{_e(title)}</h1><p class="sub">{_e(sub)}</p>'
            f'<section id="summary"><h2>Season summary: one row per outing</h2>{_summary_table(season)}</section>'
            f"{sections}</main></body></html>\n")
    return page, figures


def write_report(results_dir: str | os.PathLike[str], out: str | os.PathLike[str] | None = None, *,
                 max_points: int = DEFAULT_MAX_POINTS) -> ReportResult:
    """Read ``results_dir``, write the HTML (default ``results_dir/report.html``)."""
    season = load_season(results_dir)
    page, figures = render_html(season, max_points=max_points)
    path = Path(out) if out is not None else season.root / "report.html"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(page, encoding="utf-8")
    except OSError as e:
        raise ReportError(f"{path}: cannot write the report: {e}") from None
    return ReportResult(path, len(season.logs), sum(not d.ok for d in season.logs), figures,
                        len(page.encode("utf-8")))
