"""Truth vs estimate +- 2 sigma per wheel (matplotlib, headless Agg backend).

Imported lazily by replay and demo: matplotlib is an optional extra, and a logger in the
car never plots.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["PlotError", "plot_estimates", "plot_path"]

_NAMES = ("FL", "FR", "RL", "RR")


class PlotError(RuntimeError):
    """matplotlib missing or the plot could not be written (the message says which)."""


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


def plot_estimates(path: str | os.PathLike[str], t: np.ndarray, fz: np.ndarray, sigma: np.ndarray,
                   truth: np.ndarray | None = None, *, title: str = "", max_points: int = 20_000) -> Path:
    """Four panels (FL FR RL RR): estimate, +-2 sigma band, truth where present."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:
        raise PlotError(f"plotting needs matplotlib (pip install 'fsae-wheelload[plot]'): {e}") from None
    t = np.asarray(t, float)
    step = max(1, int(np.ceil(t.shape[0] / max_points)))
    sl = slice(None, None, step)
    t0 = t[0] if t.size else 0.0
    fig, axes = plt.subplots(2, 2, figsize=(12, 7), sharex=True)
    for i, ax in enumerate(axes.ravel()):
        x = t[sl] - t0
        m, s = fz[sl, i], sigma[sl, i]
        ax.fill_between(x, m - 2 * s, m + 2 * s, color="tab:blue", alpha=0.25, lw=0, label="estimate +-2 sigma")
        ax.plot(x, m, color="tab:blue", lw=0.8, label="estimate")
        if truth is not None:
            ax.plot(x, truth[sl, i], color="k", lw=0.8, alpha=0.8, label="truth (transducer)")
        ax.set_title(_NAMES[i])
        ax.set_ylabel("Fz [N]")
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("time [s]")
    axes[0, 0].legend(loc="upper right", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out = plot_path(path, fig)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=110)
    except OSError as e:
        raise PlotError(f"{out}: cannot write plot: {e}") from None
    finally:
        plt.close(fig)
    return out
