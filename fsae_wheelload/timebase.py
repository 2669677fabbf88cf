"""The trigger stream's own time base, and the damper rate computed on it.

Why: frame *arrival* stamps are not sample times. An interface without hardware time
stamps (slcan, serial, udp_multicast) or a loaded logger delivers a stall followed by a
burst: frames that were sampled 2 ms apart arrive 1 us apart. A rate computed against
arrival stamps then explodes (a 20 ms stall moved the FL estimate by 32.6 kN, issue 10).
The damper sensor samples on its own clock at the DBC's ``GenMsgCycleTime`` (Dampers:
2 ms), so rates are computed from the sample index x that period, never from stamps.

The rule (one pure function of the stamps and the nominal period T, used live by
`SampleClock` one frame at a time and offline by `sample_clock` over a whole log;
integer nanoseconds, so the two agree bit for bit):

* Samples are contiguous, spaced exactly T by the sensor's clock, in arrival order.
* A sensor-clock estimate ``tau`` follows the *lower envelope* of the arrival stamps:
  ``tau_k = min(a_k, tau_{k-1} + T (1 + max_drift))``. Arrival = sample time + a latency
  >= 0, so the envelope is the best causal guess of the sample time; ``max_drift`` (1 %)
  lets it follow a sensor clock slower than nominal and work off a latency left over
  from a dropout (10 ms per second). ``lag = a_k - tau_k >= 0`` is the stream's backlog:
  during a burst it is the stall still being worked off, and the validity tracker
  subtracts it from message ages (a stalled IMU frame is not stale in sensor time).
* A REAL GAP (samples missing) is declared only when a stamp is later than ``tau + T``
  by more than ``gap_s`` (default 0.1 s: a 5, 20 or 50 ms stall + burst is absorbed as
  contiguous). Then the contiguous run restarts (history break: the rate starts afresh,
  the DPC's x_{t-1} is x_t), ``tau`` re-anchors to the stamp, and the row carries
  ``time_gap`` (StatusBits.TIME_GAP, bit 15) for ``hold_s`` (~1 s) of samples.
* Arrivals *ahead* of the clock (a log played at 2x, a clock glitch backwards) pull
  ``tau`` down to the stamp with no history break: no sample is missing.

Known limit: a short dropout (< gap_s, samples really missing) is indistinguishable
from a stall at the frame that follows it, so it is taken as contiguous; ``tau`` then
lags the stamps by the dropout and catches up at ``max_drift`` (if dropouts pile up
beyond gap_s faster than that, a gap is declared then).

The damper rate is a causal Savitzky-Golay derivative (order ``rate_order`` over the
last ``rate_samples`` samples of the run, evaluated at the newest sample; Savitzky &
Golay 1964). With fewer samples after a start, a history break or an SNA value on that
corner, the fit uses what is there (order reduced to n-1, rate 0 with one sample). The
weights are one table (`sg_rate_weights`) shared by both paths, and both sum the
products in the same order, so live == offline exactly. K and the order were tuned on
the val split by physics-only Fz RMSE: ``python -m tools.bench.tune_rate_filter``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from functools import lru_cache
from itertools import islice
from typing import Any, NamedTuple

import numpy as np

__all__ = [
    "ACCEL_ORDER",
    "ACCEL_SAMPLES",
    "DEFAULT_GAP_S",
    "DEFAULT_HOLD_S",
    "DEFAULT_MAX_DRIFT",
    "DEFAULT_PERIOD_S",
    "RATE_ORDER",
    "RATE_SAMPLES",
    "ClockRows",
    "DamperRateFilter",
    "SampleClock",
    "TimeBaseConfig",
    "damper_rate_offline",
    "message_period_s",
    "sample_clock",
    "sg_derivative_weights",
    "sg_rate_weights",
]

DEFAULT_PERIOD_S = 0.002  # Dampers GenMsgCycleTime in the project DBC (used only if a DBC has none)
DEFAULT_GAP_S = 0.1
DEFAULT_HOLD_S = 1.0
DEFAULT_MAX_DRIFT = 1e-2
# Tuned on val (tools/bench/tune_rate_filter.py; docs/physics.md has the table).
RATE_SAMPLES = 19
RATE_ORDER = 2
# On a corner whose pot is noisier than calibrated (pot_noise.py): the same 19 samples, order 1. Val with
# +0.15 mm on the pots: physics-only 100.5 N vs 171.2 N at order 2 (docs/physics.md table): a straight-line
# slope has a quarter of the endpoint quadratic's noise gain (21 vs 80 per second).
NOISY_RATE_ORDER = 1
# The damper acceleration (deriv 2): the FS car's val optimum for the unsprung inertia without upright
# accelerometers (tools/bench/tune_accel_filter.py). No runtime path uses it: on noisy pots it does not
# pay (docs/physics.md "Unsprung inertia without upright accelerometers").
ACCEL_SAMPLES = 15
ACCEL_ORDER = 3

_NS = 1_000_000_000


def _ns(stamp: float) -> int:
    """A stamp [s] as integer nanoseconds (round half to even, as numpy's rint)."""
    return round(stamp * 1e9)


def _ns_array(stamps: np.ndarray) -> np.ndarray:
    return np.rint(np.asarray(stamps, np.float64) * 1e9).astype(np.int64)


@dataclass(frozen=True)
class TimeBaseConfig:
    """Nominal period of the trigger message and the gap rule's thresholds."""

    period_s: float = DEFAULT_PERIOD_S
    gap_s: float = DEFAULT_GAP_S
    hold_s: float = DEFAULT_HOLD_S
    max_drift: float = DEFAULT_MAX_DRIFT

    def __post_init__(self) -> None:
        for k in ("period_s", "gap_s"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"TimeBaseConfig.{k}: expected a positive number of seconds, got {v!r}")
        if not (0 <= self.max_drift < 0.5) or not (self.hold_s >= 0):
            raise ValueError(f"TimeBaseConfig: max_drift in [0, 0.5) and hold_s >= 0 expected, got "
                             f"{self.max_drift!r}, {self.hold_s!r}")

    @property
    def period_ns(self) -> int:
        return _ns(self.period_s)

    @property
    def step_ns(self) -> int:
        """The most the clock estimate advances per sample (T plus the drift allowance)."""
        return self.period_ns + _ns(self.period_s * self.max_drift)

    @property
    def gap_ns(self) -> int:
        return _ns(self.gap_s)

    @property
    def hold_samples(self) -> int:
        return math.ceil(self.hold_s / self.period_s - 1e-9)


def message_period_s(db: Any, message: str, default: float = DEFAULT_PERIOD_S) -> float:
    """GenMsgCycleTime of ``message`` in seconds (``default`` if the DBC has none)."""
    try:
        ct = db.get_message_by_name(message).cycle_time
    except (KeyError, AttributeError):
        ct = None
    return float(ct) / 1000.0 if ct else float(default)


# ---------------------------------------------------------------------------- the clock rule
class SampleClock:
    """The rule, one stamp at a time (live). ``step`` -> (run_index, time_gap)."""

    __slots__ = ("_gap", "_hold", "_since_gap", "_step", "_t", "_tau", "lag_s", "run_index")

    def __init__(self, config: TimeBaseConfig | None = None) -> None:
        cfg = config if config is not None else TimeBaseConfig()
        self._t, self._step, self._gap, self._hold = cfg.period_ns, cfg.step_ns, cfg.gap_ns, cfg.hold_samples
        self._tau: int | None = None
        self._since_gap = self._hold  # no gap seen yet: flag off
        self.run_index = -1
        self.lag_s = 0.0  # arrival - sensor-clock estimate of the latest sample [s], >= 0

    def step(self, stamp: float) -> tuple[int, bool]:
        """Advance by one sample stamped ``stamp`` [s]; run_index 0 = a run starts here."""
        a = _ns(stamp)
        tau = self._tau
        if tau is None:
            self._tau, self.run_index = a, 0
        elif a - tau - self._t > self._gap:  # samples missing: history break
            self._tau, self.run_index, self._since_gap = a, 0, 0
        else:
            nxt = tau + self._step
            self._tau = min(nxt, a)
            self.run_index += 1
            if self._since_gap < self._hold:
                self._since_gap += 1
        self.lag_s = (a - self._tau) / _NS
        return self.run_index, self._since_gap < self._hold


class ClockRows(NamedTuple):
    run_index: np.ndarray  # (N,) int64, 0 = a run starts (log start or real gap)
    time_gap: np.ndarray  # (N,) bool, within hold_s of samples after a real gap
    lag_s: np.ndarray  # (N,) arrival - sensor-clock estimate [s], >= 0


def sample_clock(stamps: np.ndarray, config: TimeBaseConfig | None = None, chunk: int = 4096) -> ClockRows:
    """The rule over a whole log (offline): run_index, time_gap and lag per sample.

    Within a run started at s, tau_k = min_{s<=j<=k} (a_j + (k-j) c) = k c + cummin(a_j - j c):
    a cumulative minimum, restarted at each gap; exact in integers, so equal to `SampleClock`.
    Worked in chunks so a log with many gaps costs O(N + gaps x chunk).
    """
    cfg = config if config is not None else TimeBaseConfig()
    a = _ns_array(stamps)
    n = a.shape[0]
    T, c, gap = cfg.period_ns, cfg.step_ns, cfg.gap_ns
    gap_start = np.zeros(n, bool)
    tau_all = np.empty(n, np.int64)
    lo = 0
    carry: int | None = None  # min(a_j - j c) of the run so far (None: lo starts a run)
    tau_prev: int | None = None
    while lo < n:
        hi = min(n, lo + chunk)
        j = np.arange(lo, hi, dtype=np.int64)
        v = a[lo:hi] - j * c
        if carry is not None and carry < v[0]:
            v[0] = carry
        cm = np.minimum.accumulate(v)
        tau = cm + j * c
        prev = np.empty(hi - lo, np.int64)
        prev[1:] = tau[:-1]
        prev[0] = tau_prev if tau_prev is not None else a[lo]  # a run start is never a gap
        late = a[lo:hi] - prev - T > gap
        if tau_prev is None:
            late[0] = False
        g = int(np.argmax(late)) if late.any() else -1
        if g >= 0:
            tau_all[lo:lo + g] = tau[:g]
            lo += g
            gap_start[lo] = True
            carry, tau_prev = None, None
            continue
        tau_all[lo:hi] = tau
        carry, tau_prev = int(cm[-1]), int(tau[-1])
        lo = hi
    idx = np.arange(n, dtype=np.int64)
    start = gap_start.copy()
    if n:
        start[0] = True
    run_start = np.maximum.accumulate(np.where(start, idx, 0))
    last_gap = np.maximum.accumulate(np.where(gap_start, idx, -(1 << 40)))
    return ClockRows(idx - run_start, (idx - last_gap) < cfg.hold_samples, (a - tau_all) / _NS)


# ---------------------------------------------------------------------------- Savitzky-Golay rate
@lru_cache(maxsize=32)
def sg_derivative_weights(samples: int, order: int, period_s: float,
                          deriv: int = 1) -> tuple[tuple[float, ...], ...]:
    """Endpoint Savitzky-Golay weights of the ``deriv``-th derivative [1/s^deriv], for n = 0..samples points.

    Entry n (oldest first, length n) is the least-squares polynomial fit to n samples at
    -(n-1)..0 periods, differentiated ``deriv`` times at 0; n <= deriv: 0. While the run is
    shorter than ``samples`` the order drops to max(deriv, order x n // samples) (and never
    above n-1): a high-order endpoint derivative over a few points amplifies noise far more
    than it removes lag (order 2 over 3 points: 2.5 x the noise of the 2-point difference), so a
    start-up is a growing lowest-order fit until the full window is there.
    """
    if samples < 1 or order < deriv or deriv not in (1, 2):
        raise ValueError(f"Savitzky-Golay derivative {deriv}: samples >= 1, order >= {deriv} and deriv 1 or 2 "
                         f"expected, got samples {samples}, order {order}")
    out: list[tuple[float, ...]] = [()] + [(0.0,) * n for n in range(1, deriv + 1)]
    for n in range(deriv + 1, samples + 1):
        p = min(order, n - 1, max(deriv, order * n // samples))
        pos = np.arange(-(n - 1), 1, dtype=np.float64)
        V = np.vander(pos, p + 1, increasing=True)  # columns 1, j, j^2, ...
        # d/dt of the fit at j = 0 (1st derivative: c1 / T; 2nd: 2 c2 / T^2)
        w = np.linalg.pinv(V)[1] / period_s if deriv == 1 else np.linalg.pinv(V)[2] * 2.0 / (period_s * period_s)
        out.append(tuple(float(x) for x in w))
    return tuple(out[: samples + 1])


def sg_rate_weights(samples: int, order: int, period_s: float) -> tuple[tuple[float, ...], ...]:
    """`sg_derivative_weights` of the first derivative (the damper rate)."""
    return sg_derivative_weights(samples, order, period_s, 1)


class DamperRateFilter:
    """The live side: the last K samples of the run and the per-corner derivative, no numpy.

    ``push(x, run_index)`` with x the four travels [m] (NaN = SNA) returns the four rates
    [m/s] (``deriv`` 1) or accelerations [m/s^2] (``deriv`` 2). A corner's fit uses only its
    samples since the run start and since its last SNA. ``alt`` (four bools) takes the corners
    marked by the ``alt_order`` fit instead (a noisy pot, NOISY_RATE_ORDER), summed in the same order.
    """

    __slots__ = ("_count", "_ring", "_w", "_w_alt", "k")

    def __init__(self, samples: int = RATE_SAMPLES, order: int = RATE_ORDER,
                 period_s: float = DEFAULT_PERIOD_S, deriv: int = 1, alt_order: int = NOISY_RATE_ORDER) -> None:
        self.k = int(samples)
        self._w = sg_derivative_weights(self.k, int(order), float(period_s), int(deriv))
        self._w_alt = sg_derivative_weights(self.k, max(int(alt_order), int(deriv)), float(period_s), int(deriv))
        self._ring: deque[tuple[float, ...]] = deque(maxlen=self.k)
        self._count = [0, 0, 0, 0]

    def push(self, x: tuple[float, float, float, float], run_index: int,
             alt: tuple[bool, bool, bool, bool] | None = None) -> tuple[float, float, float, float]:
        out = self._push(x, run_index)
        if alt is None or not (alt[0] or alt[1] or alt[2] or alt[3]):
            return out
        cnt = self._count
        res = list(out)
        for c in range(4):
            if alt[c] and cnt[c]:
                res[c] = self._corner(self._w_alt[cnt[c]], c)
        return res[0], res[1], res[2], res[3]

    def _corner(self, w: tuple[float, ...], c: int) -> float:
        """One corner's fit over its last len(w) samples, oldest first (the summation order offline too)."""
        ring = self._ring
        m, n = len(ring), len(w)
        acc = 0.0
        for i in range(n):
            acc = acc + w[i] * ring[m - n + i][c]
        return acc

    def _push(self, x: tuple[float, float, float, float], run_index: int) -> tuple[float, float, float, float]:
        ring, cnt, k = self._ring, self._count, self.k
        if run_index == 0:
            ring.clear()
            cnt[0] = cnt[1] = cnt[2] = cnt[3] = 0
        ring.append(x)
        m = len(ring)
        c0 = cnt[0]
        if c0 == cnt[1] == cnt[2] == cnt[3] and x[0] == x[0] and x[1] == x[1] and x[2] == x[2] and x[3] == x[3]:
            # the common case (no SNA in the window): one pass, same per-corner summation order
            n = c0 + 1 if c0 < k else k
            cnt[0] = cnt[1] = cnt[2] = cnt[3] = n
            a0 = a1 = a2 = a3 = 0.0
            for wi, r in zip(self._w[n], islice(ring, m - n, m)):
                a0 = a0 + wi * r[0]
                a1 = a1 + wi * r[1]
                a2 = a2 + wi * r[2]
                a3 = a3 + wi * r[3]
            return a0, a1, a2, a3
        out = [0.0, 0.0, 0.0, 0.0]
        for c in range(4):
            xc = x[c]
            if xc != xc:  # noqa: PLR0124 - NaN (fastest test): this corner's history restarts
                cnt[c] = 0
                continue
            n = cnt[c] = cnt[c] + 1 if cnt[c] < k else k
            out[c] = self._corner(self._w[n], c)
        return out[0], out[1], out[2], out[3]


def damper_rate_offline(x: np.ndarray, run_index: np.ndarray, samples: int = RATE_SAMPLES,
                        order: int = RATE_ORDER, period_s: float = DEFAULT_PERIOD_S,
                        deriv: int = 1) -> np.ndarray:
    """`DamperRateFilter` over a whole log: x (N,4) [m], run_index (N,) -> rates (N,4) [m/s]
    (``deriv`` 2: accelerations [m/s^2]).

    Same weights, same summation order (padded positions add exactly 0.0), so bit-identical.
    Rows whose fit has all ``samples`` points (nearly all) take one scalar weight per lag over
    the whole array; the few others (a run start, after an SNA) are summed with their own row
    of the table, as before.
    """
    k = int(samples)
    table = sg_derivative_weights(k, int(order), float(period_s), int(deriv))
    x = np.asarray(x, np.float64)
    nrow, ncol = x.shape
    out = np.zeros((nrow, ncol), np.float64)
    if nrow == 0:
        return out
    idx = np.arange(nrow, dtype=np.int64)
    run_start = idx - np.asarray(run_index, np.int64)
    fin = np.isfinite(x)
    last_bad = np.maximum.accumulate(np.where(~fin, idx[:, None], -1), axis=0)
    first_ok = np.maximum(run_start[:, None], last_bad + 1)
    n = np.clip(idx[:, None] - first_ok + 1, 0, k)  # samples of each corner's fit (0 when x is NaN)
    # full fits: acc = 0.0 + w_0 x_{i-k+1} + ... + w_{k-1} x_i, lag by lag over all rows
    # (rows with a shorter fit get wrong sums here and are overwritten below)
    xp = np.concatenate([np.zeros((k - 1, ncol)), np.where(fin, x, 0.0)])
    tmp = np.empty_like(out)
    for j, wj in enumerate(table[k]):
        np.multiply(xp[j:j + nrow], wj, out=tmp)
        np.add(out, tmp, out=out)
    short = n < k
    if short.any():
        wfull = np.zeros((k + 1, k))
        for m in range(1, k + 1):
            wfull[m, k - m:] = table[m]
        rr, cc = np.nonzero(short)
        ns = n[rr, cc]
        g = wfull[ns]
        acc = np.zeros(rr.size)
        for j in range(k):
            src = rr - (k - 1) + j
            use = j >= k - ns
            xj = np.where(use, x[np.clip(src, 0, None), cc], 0.0)
            acc = acc + g[:, j] * xj
        out[rr, cc] = acc
    return out
