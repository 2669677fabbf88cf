"""Damper-pot noise, measured from the signal itself, and the sigma it adds to Fz.

Why: the damper rate is a derivative of the pots (`timebase`, Savitzky-Golay over 19 samples at
500 Hz: white noise sigma_x becomes ~80 sigma_x per second of rate), and the damper's slope turns
that into force. The model and the physics band were calibrated on the pots they were trained
with (the simulator's 0.02 mm). On a noisier logger (0.15 mm: a worn pot, an unshielded loom)
every estimate loses most of its accuracy while its sigma stays that of the quiet pots: coverage
0.79-0.88 for the model, and nothing in the status says why. The feature-space envelope cannot
see it: noisy rates stay inside the training ranges.

So the estimator watches the noise. The fourth difference of consecutive samples,
d4 = x_t - 4 x_{t-1} + 6 x_{t-2} - 4 x_{t-3} + x_{t-4}, is blind to the car's motion at 500 Hz
(a 15 Hz wheel hop of 2 mm gives 2.5 um) and to white noise has E|d4| = sqrt(70) sqrt(2/pi) sigma_x.
The median of its 50 ms block means over the last ``window_samples`` of the run gives sigma_x per
corner (a median, so a glitch or a step in one pot does not read as noise). Where sigma_x exceeds
``alarm_ratio`` x the reference the model was calibrated with, that corner's rate is the straight-line
fit over the same samples (`timebase.NOISY_RATE_ORDER`: a quarter of the noise gain; the window
assembly and `windows_from_streams` switch it), and the excess sigma_ex = sqrt(sigma_x^2 - sigma_ref^2)
is carried through the physics,

    sigma_Fz = g_axis * sqrt((dF_damper/dv * |w_rate|)^2 + k_spring^2) * sigma_ex,

(g_axis the influence coefficient of the damper force at the static pose, paper Eq. 25 via the
influence coefficients; |w_rate| the norm of the order-1 rate weights), scaled by a factor fitted on
val with noise injected (``k_model`` for MODEL rows, ``k_physics`` for the physics band), added to
sigma in quadrature, and bit 12 (ENVELOPE) is set. `tools.bench.fit_pot_noise` fits and checks it.

The live side (`PotNoiseFilter`, pure Python, per damper sample) and the offline side
(`pot_noise_offline`, vectorised over a log) sum |d4| in integer nanometres, so they agree to the bit.
"""

from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ConfigError

NOISE_FILE = "pot_noise.json"  # beside the vehicle file, written by `python -m tools.bench.fit_pot_noise --write`
D4_GAIN = math.sqrt(70.0) * math.sqrt(2.0 / math.pi)  # E|d4| / sigma for white noise
NM = 1e9  # |d4| is summed in integer nanometres: exact, the same live and offline
DEFAULT_WINDOW = 250  # samples (0.5 s of the 500 Hz Dampers stream)
BLOCK = 25  # samples per block (50 ms); a block's mean |d4| has a spread of 0.76 / sqrt(25) = 15 %
BLOCK_MIN = 20  # valid d4 a block needs
MIN_BLOCKS = 5  # blocks the median needs (0.25 s of the run)


class PotNoiseError(ConfigError):
    """A pot-noise file is unreadable or holds a wrong value (a ConfigError: the CLIs exit with one line)."""


@dataclass(frozen=True)
class PotNoiseBand:
    """What `pot_noise.json` holds: the reference noise and the fitted gains."""

    reference_m: tuple[float, float, float, float]  # sigma_x per corner the model and the band were calibrated with
    k_model: float | tuple[float, ...] = 1.0  # one gain, or one per corner (FL FR RL RR)
    k_physics: float | tuple[float, ...] = 1.0
    alarm_ratio: float = 1.5  # widen (and set ENVELOPE) only above this multiple of the reference
    window_samples: int = DEFAULT_WINDOW
    switch_rate: bool = True  # a noisy corner takes the NOISY_RATE_ORDER rate (fit_pot_noise keeps it only where val gains)

    @classmethod
    def from_file(cls, path: str | Path) -> PotNoiseBand:
        p = Path(path)
        try:
            d = json.loads(p.read_text())
        except (OSError, ValueError) as e:
            raise PotNoiseError(f"{p}: not a readable JSON file ({e})") from None
        ref = d.get("reference_mm")
        if not (isinstance(ref, list) and len(ref) == 4
                and all(isinstance(x, (int, float)) and not isinstance(x, bool) and 0 < x < 10 for x in ref)):
            raise PotNoiseError(f"{p}: key 'reference_mm': expected 4 numbers in (0, 10) mm (FL FR RL RR), got {ref!r}")
        vals: dict[str, Any] = {}
        for key in ("k_model", "k_physics"):
            v = d.get(key, 1.0)
            four = isinstance(v, list) and len(v) == 4
            items = v if four else [v]
            if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and 0.0 <= x <= 10.0 for x in items):
                raise PotNoiseError(f"{p}: key '{key}': expected a number in [0, 10] or 4 of them (FL FR RL RR), "
                                    f"got {v!r}")
            vals[key] = tuple(float(x) for x in v) if four else float(v)
        for key, lo, hi, kind in (("alarm_ratio", 1.0, 100.0, float), ("window_samples", 8, 100000, int)):
            v = d.get(key, getattr(cls, key))
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (lo <= v <= hi) or (
                    kind is int and v != int(v)):
                raise PotNoiseError(f"{p}: key '{key}': expected {'an integer' if kind is int else 'a number'} "
                                    f"in [{lo:g}, {hi:g}], got {v!r}")
            vals[key] = kind(v)
        sw = d.get("switch_rate", True)
        if not isinstance(sw, bool):
            raise PotNoiseError(f"{p}: key 'switch_rate': expected true or false, got {sw!r}")
        vals["switch_rate"] = sw
        return cls(tuple(float(x) * 1e-3 for x in ref), **vals)  # type: ignore[arg-type]

    @property
    def alarm_m(self) -> tuple[float, float, float, float]:
        """sigma_x [m] above which a corner is noisy (its rate switches order, its sigma widens)."""
        return tuple(r * self.alarm_ratio for r in self.reference_m)  # type: ignore[return-value]

    def noisy(self, sigma_x: np.ndarray) -> np.ndarray:
        """(N,4) bool: corners above the alarm level (no estimate yet: not noisy). The live row's tuple
        compares (`WindowAssembler.update`, `PotNoiseWatch.widen`) are this rule without numpy."""
        return np.nan_to_num(sigma_x, nan=0.0) > np.asarray(self.alarm_m)

    @classmethod
    def for_vehicle(cls, vehicle_path: str | Path) -> PotNoiseBand | None:
        """The vehicle's file (``pot_noise.json`` beside it), or None: no noise watch."""
        p = Path(vehicle_path).parent / NOISE_FILE
        return cls.from_file(p) if p.is_file() else None


# ---------------------------------------------------------------------------- the noise estimate
class PotNoiseFilter:
    """Live: the four pots' noise sigma [m] after each damper sample, no numpy.

    ``push(x, run_index)`` like `timebase.DamperRateFilter`: a run start clears everything; a NaN
    sample makes the next five d4 of that corner invalid (left out). The run is cut into blocks of
    BLOCK samples; a block's mean |d4| (NaN with fewer than BLOCK_MIN valid) is its noise, and the
    estimate is the median of the last ``window_samples // BLOCK`` blocks' (NaN with fewer than
    MIN_BLOCKS finite), updated when a block completes. The median is why: a glitch or a step in a
    pot (a fault, a connector) makes five huge d4 in one or two blocks and moves a mean, not a median."""

    __slots__ = ("_blocks", "_cnt", "_last", "_n_ok", "_out", "_sum")

    def __init__(self, window_samples: int = DEFAULT_WINDOW) -> None:
        self._blocks: deque[tuple[float, ...]] = deque(maxlen=max(int(window_samples) // BLOCK, 1))
        self.reset()

    def reset(self) -> None:
        self._last: deque[tuple[float, ...]] = deque(maxlen=5)
        self._n_ok = [0, 0, 0, 0]  # consecutive finite samples per corner
        self._sum = [0, 0, 0, 0]  # this block's |d4| [nm] per corner
        self._cnt = [0, 0, 0, 0]
        self._blocks.clear()
        self._out: tuple[float, float, float, float] = (math.nan,) * 4  # type: ignore[assignment]

    def push(self, x: tuple[float, float, float, float], run_index: int) -> tuple[float, float, float, float]:
        if run_index == 0:
            self.reset()
        last, n_ok, s, cnt = self._last, self._n_ok, self._sum, self._cnt
        last.append(x)
        for c in range(4):
            xc = x[c]
            if xc != xc:  # noqa: PLR0124 - NaN
                n_ok[c] = 0
                continue
            n_ok[c] += 1
            if n_ok[c] >= 5:
                a, b, m, d, e = (r[c] for r in last)
                s[c] += round(abs(a - 4.0 * b + 6.0 * m - 4.0 * d + e) * NM)
                cnt[c] += 1
        if run_index % BLOCK == BLOCK - 1:  # a block completes
            self._blocks.append(tuple(s[c] / cnt[c] / NM / D4_GAIN if cnt[c] >= BLOCK_MIN else math.nan
                                      for c in range(4)))
            s[0] = s[1] = s[2] = s[3] = cnt[0] = cnt[1] = cnt[2] = cnt[3] = 0
            out = []
            for c in range(4):
                v = sorted(b[c] for b in self._blocks if b[c] == b[c])
                k = len(v)
                out.append(math.nan if k < MIN_BLOCKS else (v[k // 2] if k % 2 else (v[k // 2 - 1] + v[k // 2]) / 2))
            self._out = tuple(out)  # type: ignore[assignment]
        return self._out


def pot_noise_offline(x: np.ndarray, run_index: np.ndarray, window_samples: int = DEFAULT_WINDOW) -> np.ndarray:
    """`PotNoiseFilter` over a whole log: x (N,4) [m], run_index (N,) -> sigma_x (N,4) [m], NaN until MIN_BLOCKS
    blocks of the run are in."""
    x = np.asarray(x, np.float64)
    n = x.shape[0]
    out = np.full(x.shape, np.nan)
    if n == 0:
        return out
    nb = max(int(window_samples) // BLOCK, 1)
    idx = np.arange(n, dtype=np.int64)
    ri = np.asarray(run_index, np.int64)
    run_start = idx - ri
    fin = np.isfinite(x)
    if fin.all():  # the common log: only the run starts break the 5-sample stencil
        ok = np.repeat((ri >= 4)[:, None], 4, 1)
        xf = x
    else:
        last_bad = np.maximum.accumulate(np.where(~fin, idx[:, None], -1), axis=0)
        ok = (idx[:, None] - np.maximum(last_bad + 1, run_start[:, None]) >= 4) & fin  # 5 finite samples of the run
        xf = np.where(fin, x, 0.0)
    # the live order of operations: a - 4b + 6c - 4d + e, left to right, for rows 4.. (rows 0-3 have no stencil)
    q = np.zeros((n, 4), np.int64)
    if n > 4:
        d4 = xf[:-4] - 4.0 * xf[1:-3]
        d4 += 6.0 * xf[2:-2]
        d4 -= 4.0 * xf[3:-1]
        d4 += xf[4:]
        np.abs(d4, out=d4)
        d4 *= NM
        q[4:] = np.round(d4)
        q[~ok] = 0
    cs = np.zeros((n + 1, 4), np.int64)
    np.cumsum(q, 0, out=cs[1:])
    cc = np.zeros((n + 1, 4), np.int64)
    np.cumsum(ok, 0, dtype=np.int64, out=cc[1:])
    ends = np.flatnonzero(ri % BLOCK == BLOCK - 1)  # rows where a block completes
    if not ends.size:
        return out
    starts = ends - (BLOCK - 1)
    bs, bc = cs[ends + 1] - cs[starts], cc[ends + 1] - cc[starts]
    with np.errstate(invalid="ignore", divide="ignore"):
        bm = np.where(bc >= BLOCK_MIN, bs / np.maximum(bc, 1) / NM / D4_GAIN, np.nan)  # (B,4) block noise
    # the last nb blocks of the same run: each block's position in its run
    pos = ri[ends] // BLOCK
    pad = np.concatenate([np.full((nb - 1, 4), np.nan), bm])
    win = np.lib.stride_tricks.sliding_window_view(pad, nb, axis=0)  # (B, 4, nb), oldest first
    age = np.arange(nb - 1, -1, -1)  # blocks back from the newest
    same_run = age[None, :] <= pos[:, None]  # older blocks of another run are out
    win = np.where(same_run[:, None, :], win, np.nan)
    k = np.isfinite(win).sum(-1)
    with np.errstate(all="ignore"):
        srt = np.sort(win, -1)  # NaN last
        lo = np.take_along_axis(srt, np.maximum((k - 1) // 2, 0)[..., None], -1)[..., 0]
        hi = np.take_along_axis(srt, np.maximum(k // 2, 0)[..., None], -1)[..., 0]
        med = np.where(k % 2 == 1, hi, (lo + hi) / 2)
    med = np.where(k >= MIN_BLOCKS, med, np.nan)
    # each row: the latest completed block of its run
    j = np.searchsorted(ends, idx, side="right") - 1
    have = (j >= 0) & (np.where(j >= 0, ends[np.maximum(j, 0)], -1) >= run_start)
    out[have] = med[j[have]]
    return out


# ---------------------------------------------------------------------------- what it does to sigma
class PotNoiseWatch:
    """The estimator's side: the widening of sigma where a pot is noisier than calibrated.

    The noise itself is measured where the rate is made (`WindowAssembler` live, `windows_from_streams`
    offline: `SensorWindow.pot_noise`), because a noisy corner's rate switches to the NOISY_RATE_ORDER fit
    there; this widens sigma for what is left."""

    def __init__(self, band: PotNoiseBand, linkage: Any, period_s: float, rate_samples: int) -> None:
        from .timebase import NOISY_RATE_ORDER, RATE_ORDER, sg_rate_weights

        self.band = band
        self.ref = np.asarray(band.reference_m, np.float64)
        self.alarm = np.asarray(band.alarm_m, np.float64)
        self._alarm = band.alarm_m
        # the rate a noisy corner gets: its gain turns pot noise [m] into rate noise [m/s]
        order = NOISY_RATE_ORDER if band.switch_rate else RATE_ORDER
        w = sg_rate_weights(int(rate_samples), order, float(period_s))[int(rate_samples)]
        self.rate_gain = math.sqrt(sum(v * v for v in w))
        self.axis = linkage.axis_force
        x0, _ = linkage.static_state()
        geo, _ = linkage.geometry(x0[None, :], np.zeros(1))
        self.g_axis = np.abs(linkage.coefficient(geo, "g_axis")[0])  # (4,) Fz per N of damper force, static pose

    def sigma_fz(self, sigma_x: np.ndarray, v_d: np.ndarray) -> np.ndarray:
        """(N,4) [N]: the Fz sigma of the excess pot noise (k = 1), 0 below the alarm level."""
        sx = np.nan_to_num(sigma_x, nan=0.0)
        ex = np.sqrt(np.maximum(sx * sx - self.ref * self.ref, 0.0))
        slope = self.axis.damper_slope(np.nan_to_num(v_d, nan=0.0))
        per_m = self.g_axis * np.sqrt((slope * self.rate_gain) ** 2 + self.axis.rate ** 2)
        return np.where(sx > self.alarm, per_m * ex, 0.0)

    def widen(self, res: Any, win: Any) -> None:
        """In place on an `EstimateResult`: sigma^2 += (k sigma_Fz)^2 where a corner is noisy, ENVELOPE set.

        The live row returns at once unless a pot is above its alarm level (the common case costs a
        few float compares)."""
        sigma_x = win.pot_noise
        if sigma_x is None:
            return
        if win.n == 1:
            a = self._alarm
            s = sigma_x[0].tolist()
            if not (s[0] > a[0] or s[1] > a[1] or s[2] > a[2] or s[3] > a[3]):
                return
        from .canio.validity import StatusBits
        from .mode import EstimatorMode

        rows = np.flatnonzero(self.band.noisy(sigma_x).any(1))  # a quiet log stops here (no damper slopes)
        if not rows.size:
            return
        add = self.sigma_fz(sigma_x[rows], win.v_d[rows])
        hit = add > 0.0
        km, kp = (np.broadcast_to(np.asarray(g, np.float64), (4,)) for g in (self.band.k_model, self.band.k_physics))
        k = np.where((res.mode[rows] == int(EstimatorMode.MODEL))[:, None], km, kp)
        sig = res.sigma[rows]
        res.sigma = np.array(res.sigma, dtype=np.float64, copy=True)
        res.sigma[rows] = np.where(hit & np.isfinite(sig), np.sqrt(sig * sig + (k * add) ** 2), sig)
        bits = np.array(res.stale_bits, copy=True)
        bits[rows] |= int(StatusBits.ENVELOPE)
        res.stale_bits = bits


def band_for(estimator: Any) -> PotNoiseBand | None:
    """The band of an estimator's vehicle (its ``pot_noise.json``), or None where it has none. A wrong file
    raises `PotNoiseError` naming it, the key and the expected value."""
    path = getattr(estimator.vehicle, "path", None)
    return PotNoiseBand.for_vehicle(path) if path is not None else None


def watch_for(estimator: Any, period_s: float, rate_samples: int) -> PotNoiseWatch | None:
    """`band_for` as a watch (None without a band)."""
    band = band_for(estimator)
    return None if band is None else PotNoiseWatch(band, estimator.linkage, period_s, rate_samples)
