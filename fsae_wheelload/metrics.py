"""Accuracy and uncertainty metrics, the paper's definitions, per corner.

All functions take (N,4) arrays (estimate, truth, sigma) and return (4,) per corner,
ignoring rows where any argument of that corner is not finite (a corner the estimator
could not estimate, or a sample before the transducer's first frame). A corner with no
usable row gives NaN. Replay, the accuracy benchmark and training all import these, so a
number in a table means the same thing everywhere.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np

__all__ = ["Z95", "ErrorSums", "binned_rmse", "coverage_95", "gaussian_nll", "max_error_mean_over_segments", "mean_sigma", "rmse"]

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


def _inside(est: np.ndarray, sigma: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(1.0 where truth is inside the central 95 % interval, rows where all three are finite)."""
    return (np.abs(true - est) <= Z95 * sigma).astype(float), _mask(est, sigma, true)


def _nll(est: np.ndarray, sigma: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Gaussian NLL per sample [nats], rows where it is defined: all finite and sigma > 0)."""
    ok = _mask(est, sigma, true) & (sigma > 0)
    s = np.where(ok, sigma, 1.0)
    return 0.5 * np.log(2 * np.pi * s**2) + 0.5 * ((true - est) / s) ** 2, ok


def coverage_95(est: np.ndarray, sigma: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Fraction of truth inside the central 95 % predictive interval."""
    est, sigma, true = (np.asarray(a, float) for a in (est, sigma, true))
    return _mean(*_inside(est, sigma, true))


def mean_sigma(sigma: np.ndarray, true: np.ndarray | None = None) -> np.ndarray:
    """Mean predictive sigma [N] (over rows with truth, when ``true`` is given)."""
    sigma = np.asarray(sigma, float)
    ok = _mask(sigma) if true is None else _mask(sigma, np.asarray(true, float))
    return _mean(sigma, ok)


def gaussian_nll(est: np.ndarray, sigma: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Gaussian negative log-likelihood per sample (nats), mean per corner."""
    est, sigma, true = (np.asarray(a, float) for a in (est, sigma, true))
    return _mean(*_nll(est, sigma, true))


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


_SUM_FIELDS = ("n_err", "se", "n_cov", "inside", "n_sig", "sig", "n_nll", "nll", "n_phys", "se_phys")


@dataclass(frozen=True)
class ErrorSums:
    """The additive per-corner sums behind the metrics above: a season pools its logs by adding
    these (a few hundred bytes a log), never by concatenating the logs' rows (~0.5 GB an hour).

    `of` sums each segment on its own and adds the segments in order, so the sums of one
    replay of several logs equal the sum of the logs' own sums bit for bit; the figures are the
    functions above up to the summation order (float round-off, ~1e-15 relative)."""

    n_err: np.ndarray  # (4,) rows with estimate and truth finite
    se: np.ndarray  # sum of squared errors [N^2] over those rows
    n_cov: np.ndarray  # rows with estimate, sigma and truth finite
    inside: np.ndarray  # of those, truth inside the 95 % interval
    n_sig: np.ndarray  # rows with sigma and truth finite
    sig: np.ndarray  # sum of sigma over those [N]
    n_nll: np.ndarray  # rows with estimate, sigma > 0 and truth finite
    nll: np.ndarray  # sum of the Gaussian NLL over those [nats]
    n_phys: np.ndarray  # rows with physics-only estimate and truth finite
    se_phys: np.ndarray  # sum of the physics-only squared errors [N^2]
    seg_max: np.ndarray  # (S, 4) each segment's largest |error| [N], -inf where it has no usable row

    @staticmethod
    def zero(corners: int = 4) -> ErrorSums:
        z = np.zeros(corners)
        return ErrorSums(*(z.copy() for _ in _SUM_FIELDS), np.empty((0, corners)))

    @staticmethod
    def of(est: np.ndarray, sigma: np.ndarray, true: np.ndarray, phys: np.ndarray,
           segments: np.ndarray | Sequence[int] | None = None) -> ErrorSums:
        """Sums of (N,4) estimate, sigma, truth and physics-only estimate; ``segments`` labels the rows."""
        est, sigma, true, phys = (np.asarray(a, float) for a in (est, sigma, true, phys))
        seg = np.zeros(est.shape[0], int) if segments is None else np.asarray(segments).reshape(-1)
        out = ErrorSums.zero(est.shape[1])
        for sv in np.unique(seg):
            rows = seg == sv
            out = out + ErrorSums._one(est[rows], sigma[rows], true[rows], phys[rows])
        return out

    @staticmethod
    def _one(est: np.ndarray, sigma: np.ndarray, true: np.ndarray, phys: np.ndarray) -> ErrorSums:
        def total(x: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return ok.sum(0).astype(float), np.where(ok, x, 0.0).sum(0)

        ok_e = _mask(est, true)
        err = est - true
        n_e, se = total(err**2, ok_e)
        n_c, inside = total(*_inside(est, sigma, true))
        n_s, sg = total(sigma, _mask(sigma, true))
        n_n, nl = total(*_nll(est, sigma, true))
        n_p, sp = total((phys - true) ** 2, _mask(phys, true))
        mx = np.where(ok_e, np.abs(err), -np.inf).max(0, initial=-np.inf)[None, :]
        return ErrorSums(n_e, se, n_c, inside, n_s, sg, n_n, nl, n_p, sp, mx)

    def __add__(self, other: ErrorSums) -> ErrorSums:
        return ErrorSums(*(getattr(self, f) + getattr(other, f) for f in _SUM_FIELDS),
                         np.concatenate([self.seg_max, other.seg_max]))

    def figures(self) -> dict[str, np.ndarray]:
        """(4,) per corner: rmse_n, max_error_n, coverage_95, mean_sigma_n, nll, physics_rmse_n (NaN: no row)."""
        def ratio(s: np.ndarray, n: np.ndarray) -> np.ndarray:
            with np.errstate(invalid="ignore", divide="ignore"):
                return np.where(n > 0, s / np.maximum(n, 1), np.nan)

        good = np.isfinite(self.seg_max)
        mx = ratio(np.where(good, self.seg_max, 0.0).sum(0), good.sum(0))
        return {"rmse_n": np.sqrt(ratio(self.se, self.n_err)), "max_error_n": mx,
                "coverage_95": ratio(self.inside, self.n_cov), "mean_sigma_n": ratio(self.sig, self.n_sig),
                "nll": ratio(self.nll, self.n_nll), "physics_rmse_n": np.sqrt(ratio(self.se_phys, self.n_phys))}

    def to_dict(self) -> dict[str, list]:
        return {f.name: getattr(self, f.name).tolist() for f in fields(self)}
