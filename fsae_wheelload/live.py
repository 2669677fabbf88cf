"""Live window assembly: decoded frames in, one `SensorWindow` row per trigger out.

The offline path (`window.windows_from_streams`) sees a whole log at once; the live
service sees one frame at a time. `WindowAssembler` keeps exactly the state the offline
path reads back from the log - the latest value of every channel (sample-and-hold), the
last `window.RATE_SAMPLES` damper samples with their timestamps, and the DPC state of the
previous trigger - and builds the row with the same `damper_rate` and `dpc_state`, so the
two agree to round-off (tests/test_replay_live_equivalence.py proves it row by row).

`update` is on the per-frame hot path (~2 kHz): dict stores only, no numpy. The numpy
work happens once per trigger in `window`.

One difference by design: the transducer truth (``fz_true``), a label and not an input, is
interpolated offline but held live (live cannot see the next sample).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from .canio.decode import DecodedFrame
from .window import (
    ACCEL_CHANNELS,
    DPC_DIM,
    GYRO_CHANNELS,
    RATE_SAMPLES,
    TRUTH_CHANNELS,
    UPRIGHT_CHANNELS,
    WHEEL_SPEED_CHANNELS,
    SensorWindow,
    damper_rate,
    dpc_state,
)

__all__ = ["WindowAssembler"]

_NAN = float("nan")


class WindowAssembler:
    """Per-frame state of the estimator inputs; ``window()`` gives the 1-row window.

    ``trigger`` is the message whose frames are damper samples (and, in the default
    trigger mode, the estimator triggers). Call :meth:`window` once per trigger: it also
    advances the DPC state (x_{t-1} of the next row is x_t of this one).
    """

    def __init__(self, trigger: str = "Dampers", rate_samples: int = RATE_SAMPLES) -> None:
        self.trigger = trigger
        self.k = int(rate_samples)
        self.values: dict[str, float] = {}  # channel -> latest SI value (NaN = SNA)
        self.stamps: dict[str, float] = {}  # channel -> timestamp of that value
        self._ring: deque[tuple[float, tuple[float, float, float, float]]] = deque(maxlen=self.k)
        self._prev_state: np.ndarray | None = None
        self.last_trigger_t: float = _NAN
        self.frames = 0
        self.triggers = 0

    def reset(self) -> None:
        self.__init__(self.trigger, self.k)  # type: ignore[misc]

    def update(self, frame: DecodedFrame) -> bool:
        """Store a decoded frame; True if it is a damper sample (a trigger in trigger mode)."""
        ts = frame.timestamp
        ch = frame.channels
        vals, stamps = self.values, self.stamps
        for k, v in ch.items():
            vals[k] = v
            stamps[k] = ts
        self.frames += 1
        if frame.message != self.trigger:
            return False
        g = ch.get
        self._ring.append((ts, (g("damper_fl", _NAN), g("damper_fr", _NAN), g("damper_rl", _NAN), g("damper_rr", _NAN))))
        self.last_trigger_t = ts
        self.triggers += 1
        return True

    def age(self, channel: str, now: float) -> float:
        """Seconds since ``channel`` last arrived (inf if never)."""
        s = self.stamps.get(channel)
        return float("inf") if s is None else now - s

    def _held(self, names: tuple[str, ...]) -> list[float]:
        g = self.values.get
        return [g(n, _NAN) for n in names]

    def window(self, t: float | None = None) -> SensorWindow:
        """The window at the latest damper sample (or at time ``t``, fixed-rate mode)."""
        k = self.k
        ring = list(self._ring)
        pad = k - len(ring)
        t_hist = np.array([[_NAN] * pad + [r[0] for r in ring]])
        x_hist = np.array([[(_NAN,) * 4] * pad + [r[1] for r in ring]]).reshape(1, k, 4)
        x_d = x_hist[:, -1, :] if ring else np.full((1, 4), np.nan)
        v_d = damper_rate(x_hist, t_hist)
        v = self.values.get
        x_a = np.array([v("rack", _NAN)])
        accel = np.array([self._held(ACCEL_CHANNELS)])
        state = dpc_state(x_d, v_d, x_a, accel)
        prev = state if self._prev_state is None else self._prev_state
        self._prev_state = state
        truth = None
        if all(c in self.values for c in TRUTH_CHANNELS):
            truth = np.array([self._held(TRUTH_CHANNELS)])
        tt = self.last_trigger_t if t is None else float(t)
        assert prev.shape == (1, DPC_DIM)
        return SensorWindow(
            t=np.array([tt]), x_d=x_d, v_d=v_d, x_a=x_a, steer_wheel=np.array([v("steer_wheel", _NAN)]),
            accel=accel, gyro=np.array([self._held(GYRO_CHANNELS)]), speed=np.array([v("speed", _NAN)]),
            wheel_speed=np.array([self._held(WHEEL_SPEED_CHANNELS)]),
            upright_accel=np.array([self._held(UPRIGHT_CHANNELS)]), dpc_prev=prev, fz_true=truth)
