"""The model's memory: feature rows at a few past sample lags, one implementation live and offline.

The Damper-B-PINN sees, per trigger, the current feature row and the rows `lags` samples
(Dampers frames) before it, within one contiguous run: tyre and unsprung-mass dynamics live
in the last 50-200 ms, which one time step cannot show. Before the run's first sample the
first row stands in (edge padding), the same offline and live.

* the rule: `lag_rows(i, lags, run_start)`, row max(i - k, run start) - a lag never reaches
  across the start of a run (a log's start, or a real gap the time base declared: TIME_GAP);
* offline: `lagged(rows, lags, run_index)` -> (N, L, F) (training, replay batches);
* live / streaming: `History.push(rows)` keeps the last max(lags) rows in a preallocated
  ring and returns the same (N, L, F) for any N >= 1, so a log fed in slices of any size,
  or one row per trigger, gives exactly `lagged` of the whole run (tests/test_history.py).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["DEFAULT_LAGS", "History", "lag_rows", "lagged", "run_starts"]

DEFAULT_LAGS: tuple[int, ...] = (0, 5, 10, 25, 50)  # samples; 50 = 100 ms at 500 Hz


def _check(lags: Sequence[int]) -> np.ndarray:
    a = np.asarray(lags, dtype=np.intp)
    if a.ndim != 1 or a.size == 0 or a[0] != 0 or np.any(np.diff(a) <= 0):
        raise ValueError(f"history lags must start at 0 and increase, got {list(lags)}")
    return a


def lag_rows(i: np.ndarray, lags: Sequence[int], run_start: np.ndarray | int = 0) -> np.ndarray:
    """(N,) row numbers -> (N, L) the row at each lag: max(i - k, the row's run start) (edge padding)."""
    lg = _check(lags)
    i = np.asarray(i, np.intp)
    return np.maximum(i[:, None] - lg[None, :], np.asarray(run_start, np.intp).reshape(-1, 1))


def run_starts(run_index: np.ndarray | None, n: int) -> np.ndarray:
    """(N,) the first row of each row's contiguous run, from the time base's ``run_index`` (None: one run)."""
    if run_index is None:
        return np.zeros(n, np.intp)
    return np.arange(n, dtype=np.intp) - np.minimum(np.asarray(run_index, np.intp), np.arange(n))


def lagged(rows: np.ndarray, lags: Sequence[int], run_index: np.ndarray | None = None) -> np.ndarray:
    """(N, F) rows -> (N, L, F) float32; row i, lag k = rows[max(i - k, run start of i)]."""
    n = rows.shape[0]
    return np.asarray(rows, np.float32)[lag_rows(np.arange(n), lags, run_starts(run_index, n))]


class History:
    """Streaming `lagged`: call `push` with consecutive rows of a run; `reset` at a new run."""

    def __init__(self, lags: Sequence[int], n_features: int):
        self.lags = _check(lags)
        self.depth = int(self.lags[-1])
        self.size = self.depth + 1
        self.n_features = int(n_features)
        self._ring = np.zeros((self.size, self.n_features), np.float32)
        self._out1 = np.zeros((1, self.lags.size, self.n_features), np.float32)
        self._count = 0  # rows pushed since reset
        self._lag_list = [int(k) for k in self.lags]

    def reset(self) -> None:
        self._count = 0

    @property
    def count(self) -> int:
        return self._count

    @property
    def ring(self) -> np.ndarray:
        """The ring itself (size, F), never reallocated: the fused graph binds it by reference."""
        return self._ring

    def lag_index_into(self, out: np.ndarray) -> None:
        """For the next row (before it is pushed): the row of [ring; that row] at each lag -> ``out`` (L,)
        int64; the row itself is index ``size`` (and, at a run's first row, every lag: edge padding)."""
        t, s = self._count, self.size
        for j, k in enumerate(self._lag_list):
            r = t - k if t > k else 0
            out[j] = s if r == t else r % s

    def tail(self) -> np.ndarray:
        """The last min(count, depth) rows pushed, oldest first (a copy): rows count - len .. count - 1."""
        keep = min(self._count, self.depth)
        return self._ring[np.arange(self._count - keep, self._count) % self.size]

    def hold(self) -> None:
        """A sample without a row (a trigger the live service shed under overload): the last row is
        repeated, so the lags keep counting samples, not answered triggers (a zero-order hold)."""
        t = self._count
        if t == 0:
            return  # nothing to hold yet: the next row starts the run
        self._ring[t % self.size] = self._ring[(t - 1) % self.size]
        self._count = t + 1

    def append(self, row: np.ndarray) -> None:
        """`push` of one (F,) row without building its (1, L, F) output (the fused row path)."""
        t = self._count
        self._ring[t % self.size] = row
        self._count = t + 1

    def push(self, rows: np.ndarray) -> np.ndarray:
        """Append (N, F) rows; -> (N, L, F) float32 (for N = 1 a reused buffer: copy it to keep it)."""
        n = rows.shape[0]
        if n == 1:
            t = self._count
            self._ring[t % self.size] = rows[0]
            src = np.maximum(t - self.lags, 0) % self.size
            np.take(self._ring, src, axis=0, out=self._out1[0])
            self._count = t + 1
            return self._out1
        if n == 0:
            return np.zeros((0, self.lags.size, self.n_features), np.float32)
        keep = min(self._count, self.depth)
        base = self._count - keep
        prev = self._ring[np.arange(base, self._count) % self.size]
        comb = np.concatenate([prev, np.asarray(rows, np.float32)], 0)
        t = np.arange(self._count, self._count + n)
        idx = np.maximum(t[:, None] - self.lags[None, :], 0) - base
        out = comb[idx]
        last = np.arange(max(0, comb.shape[0] - self.size), comb.shape[0])
        self._ring[(last + base) % self.size] = comb[last]
        self._count += n
        return out
