"""The project's matplotlib figures (headless Agg backend): truth vs estimate +- 2 sigma per wheel
(replay, demo, report), and the report's timeline of mode and status bits and its error-vs-condition
panels.

Imported lazily by replay, demo and report: matplotlib is an optional extra, and a logger in the
car never plots.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["PlotError", "binned_error_figure", "estimates_figure", "plot_estimates", "plot_path",
           "timeline_figure"]

_NAMES = ("FL", "FR", "RL", "RR")
_CORNER_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red")


class PlotError(RuntimeError):
    """matplotlib missing or the plot could not be written (the message says which)."""


def _pyplot():
    """pyplot on the Agg backend (no display in the pits or on CI), or a PlotError saying what to install."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:
        raise PlotError(f"plotting needs matplotlib (pip install 'fsae-wheelload[plot]'): {e}") from None
    return plt


def plot_path(path: str | os.PathLike[str], fig=None) -> Path:
    """The file matplotlib really writes: ``out/x`` (or ``x.v2``, no image suffix) gets ``.png``.

    savefig appends its default format to a name without a known suffix; naming that file
    here lets the CLI print the real name.
    """
    p = Path(path)
    known = {"png", "pdf", "svg", "jpg", "jpeg", "eps", "ps", "tif", "tiff", "webp", "pgf", "raw", "rgba",
             "svgz"}
    if fig is not None:
        known = set(fig.canvas.get_supported_filetypes())
    return p if p.suffix[1:].lower() in known else p.with_name(p.name + ".png")


def decimation(n: int, max_points: int) -> int:
    """Stride that keeps at most ``max_points`` of ``n`` samples (1 = every sample)."""
    return max(1, int(np.ceil(n / max(1, max_points))))


def estimates_figure(t: np.ndarray, fz: np.ndarray, sigma: np.ndarray, truth: np.ndarray | None = None, *,
                     title: str = "", max_points: int = 20_000, figsize: tuple[float, float] = (12, 7)):
    """Four panels (FL FR RL RR): estimate, +-2 sigma band, truth where present (a matplotlib Figure).

    Long logs are decimated to ``max_points`` by a stride, and the figure says so: a plotted peak
    may then be lower than the logged one."""
    plt = _pyplot()
    t = np.asarray(t, float)
    n = int(t.shape[0])
    step = decimation(n, max_points)
    sl = slice(None, None, step)
    t0 = t[0] if t.size else 0.0
    fig, axes = plt.subplots(2, 2, figsize=figsize, sharex=True)
    for i, ax in enumerate(axes.ravel()):
        x = t[sl] - t0
        m, s = fz[sl, i], sigma[sl, i]
        ax.fill_between(x, m - 2 * s, m + 2 * s, color="tab:blue", alpha=0.25, lw=0, label="estimate ±2σ")
        ax.plot(x, m, color="tab:blue", lw=0.8, label="estimate")
        if truth is not None:
            ax.plot(x, truth[sl, i], color="k", lw=0.8, alpha=0.8, label="truth (transducer)")
        ax.set_title(_NAMES[i])
        ax.set_ylabel("Fz [N]")
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("time since log start [s]")
    axes[0, 0].legend(loc="upper right", fontsize=8)
    note = f"1 in {step} of {n} samples plotted (peaks between them may not show)" if step > 1 else ""
    if title or note:
        fig.suptitle("\n".join(x for x in (title, note) if x), fontsize=11)
    fig.tight_layout()
    return fig


def save_figure(fig, path: str | os.PathLike[str], dpi: int = 110) -> Path:
    """Write ``fig`` (closing it) to ``path``; a PlotError names the file that cannot be written."""
    plt = _pyplot()
    out = plot_path(path, fig)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=dpi)
    except OSError as e:
        raise PlotError(f"{out}: cannot write plot: {e}") from None
    finally:
        plt.close(fig)
    return out


def plot_estimates(path: str | os.PathLike[str], t: np.ndarray, fz: np.ndarray, sigma: np.ndarray,
                   truth: np.ndarray | None = None, *, title: str = "", max_points: int = 20_000) -> Path:
    """`estimates_figure` written to ``path`` (PNG unless the suffix names another format)."""
    return save_figure(estimates_figure(t, fz, sigma, truth, title=title, max_points=max_points), path)


def runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive) indices of each run of True in ``mask``."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.diff(m.astype(np.int8))
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1)


def _spans(t: np.ndarray, mask: np.ndarray, dt: float, min_width: float = 0.0) -> list[tuple[float, float]]:
    s, e = runs(mask)
    return [(float(t[a]), max(min_width, float(t[b - 1] - t[a] + dt))) for a, b in zip(s, e, strict=True)]


def min_run_width(t: np.ndarray, fraction: float = 1 / 600) -> float:
    """Width [s] the timeline gives a run at least (``fraction`` of the log, about 1.5 px; wider,
    a hundred one-sample events in an hour paint the whole row): a single
    stale sample in an hour of driving must still show."""
    t = np.asarray(t, float)
    return float(t[-1] - t[0]) * fraction if t.size > 1 else 0.0


def _share(k: int, n: int) -> str:
    """``k`` of ``n`` samples as a percentage, or as a count when under 0.1 % (0.0 % would hide it)."""
    if k == 0 or k >= 0.001 * n:
        return f"{100 * k / max(n, 1):.1f} %"
    return f"{k} sample{'s' * (k > 1)}"


MODE_COLOURS = {"MODEL": "#2e7d32", "PHYSICS_FALLBACK": "#1e88e5", "DEGRADED": "#fb8c00", "NO_OUTPUT": "#c62828"}


def timeline_figure(t: np.ndarray, mode: np.ndarray, stale_bits: np.ndarray, *, title: str = "",
                    width: float = 12.0):
    """Which rule answered (mode) and every status bit that was ever set, against time (exact runs,
    no decimation; a run is drawn at least `min_run_width` wide, so one stale sample stays visible
    however long the log)."""
    from .canio.validity import StatusBits
    from .mode import EstimatorMode

    plt = _pyplot()
    from matplotlib.patches import Patch

    t = np.asarray(t, float)
    t0 = t[0] if t.size else 0.0
    x = t - t0
    dt = float(np.median(np.diff(x))) if x.size > 1 else 0.0
    w_min = min_run_width(x)
    mode = np.asarray(mode, np.int64)
    bits = np.asarray(stale_bits, np.int64)
    shown = [b for b in StatusBits if b and bool(((bits & int(b)) != 0).any())]
    rows = ["mode"] + [f"bit {int(b).bit_length() - 1} {b.name}" for b in shown]
    fig, ax = plt.subplots(figsize=(width, 1.3 + 0.32 * len(rows)))
    y_of = {r: len(rows) - 1 - i for i, r in enumerate(rows)}
    handles = []
    for m in EstimatorMode:
        sel = mode == int(m)
        ax.broken_barh(_spans(x, sel, dt, w_min), (y_of["mode"] - 0.4, 0.8), color=MODE_COLOURS[m.name], lw=0)
        handles.append(Patch(color=MODE_COLOURS[m.name], label=f"{m.name} {_share(int(sel.sum()), sel.size)}"))
    for b, r in zip(shown, rows[1:], strict=True):
        sel = (bits & int(b)) != 0
        ax.broken_barh(_spans(x, sel, dt, w_min), (y_of[r] - 0.3, 0.6), color="#555555", lw=0)
        ax.text(1.005, y_of[r], f"set: {_share(int(sel.sum()), sel.size)}", va="center", fontsize=7,
                color="#333333", transform=ax.get_yaxis_transform())
    ax.set_yticks([y_of[r] for r in rows], rows, fontsize=8)
    ax.set_ylim(-0.6, len(rows) - 0.4)
    end = float(x[-1] + dt) if x.size else 1.0
    ax.set_xlim(-0.01 * end, 1.01 * end)  # a margin: a run at the first or last sample is not under the spine
    ax.set_xlabel("time since log start [s]")
    ax.grid(axis="x", alpha=0.3)
    ax.legend(handles=handles, loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=4, fontsize=8, frameon=False,
              title="mode (share of estimates)", title_fontsize=8, alignment="left")
    if not shown:
        ax.text(0.5, 0.5 / len(rows), "no status bit set in this log", transform=ax.transAxes, ha="center",
                fontsize=8, color="#333333")
    if title:
        fig.suptitle(title, fontsize=11, x=0.01, ha="left")
    fig.tight_layout()
    return fig


def binned_error_figure(panels: Sequence[dict[str, Any]], *, title: str = "", min_count: int = 1,
                        width: float = 12.0):
    """Per-corner RMSE in bins of a driving condition, one panel per condition, sample count per bin
    as grey bars on the right axis; bins with fewer than ``min_count`` samples show a count only.

    Each panel: {"label": axis label, "edges": (B+1,), "rmse": (B,4), "count": (B,4)} (`metrics.binned_rmse`).
    """
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(width, 4.2), squeeze=False)
    for ax, p in zip(axes[0], panels, strict=True):
        edges = np.asarray(p["edges"], float)
        centre = 0.5 * (edges[1:] + edges[:-1])
        count = np.asarray(p["count"])
        n = count.max(1) if count.ndim == 2 else count
        ax2 = ax.twinx()
        ax2.bar(centre, n, width=np.diff(edges) * 0.9, color="#bbbbbb", alpha=0.5, zorder=0)
        ax2.set_ylabel("samples per bin", color="#777777")
        ax2.tick_params(axis="y", colors="#777777")
        ax.set_zorder(ax2.get_zorder() + 1)
        ax.patch.set_visible(False)
        for i in range(4):
            r = np.asarray(p["rmse"], float)[:, i].copy()
            r[(count[:, i] if count.ndim == 2 else count) < min_count] = np.nan
            ax.plot(centre, r, "o-", ms=3.5, lw=1.2, color=_CORNER_COLOURS[i], label=_NAMES[i])
        ax.set_xlabel(p["label"])
        ax.set_ylabel("RMSE of Fz [N]")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    from matplotlib.patches import Patch

    handles.append(Patch(color="#bbbbbb", alpha=0.5))
    labels.append("samples per bin (right axis)")
    fig.legend(handles, labels, loc="upper right", ncol=5, fontsize=8, frameon=False)
    if title:
        fig.suptitle(title, fontsize=11, x=0.01, ha="left")
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    return fig
