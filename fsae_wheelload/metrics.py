"""Accuracy and uncertainty metrics, the paper's definitions, per corner.

All functions take (N,4) arrays (estimate, truth, sigma) and return (4,) per corner,
ignoring rows where any argument of that corner is not finite (a corner the estimator
could not estimate, or a sample before the transducer's first frame). A corner with no
usable row gives NaN. Replay, the accuracy benchmark and training all import these, so a
number in a table means the same thing everywhere.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["Z95", "binned_rmse", "coverage_95", "gaussian_nll", "max_error_mean_over_segments", "mean_sigma", "rmse"]

Z95 = 1.959963984540054  # central 95 % interval of a Gaussian: mean +- Z95 sigma


def _mask(*arrays: np.ndarray) -> np.ndarray:
    ok = np.ones(np.shape(arrays[0]), bool)
    for a in arrays:
        ok &= np.isfinite(a)
    return ok


def _mean(x: np.ndarray, ok: np.ndarray) -> np.ndarray:
    n = ok.sum(0)
    s = np.where(ok, x, 0.0).sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, s / np.maximum(n, 1), np.nan)


def rmse(est: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Root-mean-square error per corner [N]."""
    est, true = np.asarray(est, float), np.asarray(true, float)
    ok = _mask(est, true)
    return np.sqrt(_mean((est - true) ** 2, ok))


def max_error_mean_over_segments(est: np.ndarray, true: np.ndarray,
                                 segments: np.ndarray | Sequence[int] | None = None) -> np.ndarray:
    """MaxError: each segment's largest absolute error, averaged over segments [N].

    ``segments`` labels each row (e.g. the log it came from); None = one segment. A
    segment without a usable row for a corner is left out of that corner's mean.
    """
    est, true = np.asarray(est, float), np.asarray(true, float)
    seg = np.zeros(est.shape[0], int) if segments is None else np.asarray(segments).reshape(-1)
    ok = _mask(est, true)
    err = np.where(ok, np.abs(est - true), -np.inf)
    maxima = []
    for s in np.unique(seg):
        rows = seg == s
        m = err[rows].max(0) if rows.any() else np.full(est.shape[1], -np.inf)
        maxima.append(m)
    mx = np.array(maxima)
    good = np.isfinite(mx)
    return _mean(mx, good)


def coverage_95(est: np.ndarray, sigma: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Fraction of truth inside the central 95 % predictive interval."""
    est, sigma, true = (np.asarray(a, float) for a in (est, sigma, true))
    ok = _mask(est, sigma, true)
    inside = np.abs(true - est) <= Z95 * sigma
    return _mean(inside.astype(float), ok)


def mean_sigma(sigma: np.ndarray, true: np.ndarray | None = None) -> np.ndarray:
    """Mean predictive sigma [N] (over rows with truth, when ``true`` is given)."""
    sigma = np.asarray(sigma, float)
    ok = _mask(sigma) if true is None else _mask(sigma, np.asarray(true, float))
    return _mean(sigma, ok)


def gaussian_nll(est: np.ndarray, sigma: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Gaussian negative log-likelihood per sample (nats), mean per corner."""
    est, sigma, true = (np.asarray(a, float) for a in (est, sigma, true))
    ok = _mask(est, sigma, true) & (sigma > 0)
    s = np.where(ok, sigma, 1.0)
    nll = 0.5 * np.log(2 * np.pi * s**2) + 0.5 * ((true - est) / s) ** 2
    return _mean(nll, ok)


def binned_rmse(x: np.ndarray, est: np.ndarray, true: np.ndarray, edges: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """RMSE per corner in bins of a condition ``x`` (N,) (speed, lateral acceleration): the same
    `rmse` per bin. Returns rmse (B,4) [N] (NaN in an empty bin) and the usable rows per bin (B,4).
    Rows with ``x`` outside ``edges`` or not finite are left out."""
    x = np.asarray(x, float).reshape(-1)
    est, true = np.asarray(est, float), np.asarray(true, float)
    edges = np.asarray(edges, float)
    nb = edges.shape[0] - 1
    idx = np.digitize(x, edges) - 1
    idx[x == edges[-1]] = nb - 1  # the last bin is closed on the right
    ok_x = np.isfinite(x) & (idx >= 0) & (idx < nb)
    out = np.full((nb, est.shape[1]), np.nan)
    count = np.zeros((nb, est.shape[1]), np.int64)
    ok = _mask(est, true)
    for b in range(nb):
        rows = ok_x & (idx == b)
        if rows.any():
            out[b] = rmse(est[rows], true[rows])
            count[b] = ok[rows].sum(0)
    return out, count
