"""Live window assembly: decoded frames in, one `SensorWindow` row per trigger out.

The offline path (`window.windows_from_streams`) sees a whole log at once; the live
service sees one frame at a time. `WindowAssembler` keeps exactly the state the offline
path reads back from the log - the latest value of every channel (sample-and-hold), the
trigger stream's time base (`timebase.SampleClock`: sample index x the DBC period, real
gaps from the stamps), the damper rate on it (`timebase.DamperRateFilter`, the same
Savitzky-Golay weights and summation order as offline) and the DPC state of the previous
*sample* - so the two agree bit for bit (tests/test_estimator.py, tests/test_timebase.py).

`update` is on the per-frame hot path (~2 kHz): dict stores and, for a damper sample, a
few dozen float multiply-adds, no numpy. The numpy work happens once per trigger in
`window`.

One difference by design: the transducer truth (``fz_true``), a label and not an input, is
interpolated offline but held live (live cannot see the next sample).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .canio.decode import DecodedFrame
from .pot_noise import DEFAULT_WINDOW, PotNoiseBand, PotNoiseFilter
from .timebase import RATE_ORDER, DamperRateFilter, SampleClock, TimeBaseConfig
from .window import (
    DPC_DIM,
    GYRO_CHANNELS,
    RATE_SAMPLES,
    TRUTH_CHANNELS,
    UPRIGHT_CHANNELS,
    WHEEL_SPEED_CHANNELS,
    SensorWindow,
    trigger_timebase,
)

__all__ = ["WindowAssembler"]

_NAN = float("nan")


class WindowAssembler:
    """Per-frame state of the estimator inputs; ``window()`` gives the 1-row window.

    ``trigger`` is the message whose frames are damper samples (and, in the default
    trigger mode, the estimator triggers). Its period comes from ``timebase`` or else the
    DBC ``db`` (default: the project DBC). ``window`` may be called any number of times:
    the DPC state advances per damper sample in `update`, not per call.
    """

    def __init__(self, trigger: str = "Dampers", rate_samples: int = RATE_SAMPLES, *, rate_order: int = RATE_ORDER,
                 timebase: TimeBaseConfig | None = None, db: Any = None, pot_noise: PotNoiseBand | None = None) -> None:
        self.trigger = trigger
        self.k = int(rate_samples)
        self.order = int(rate_order)
        self.timebase = timebase if timebase is not None else trigger_timebase(db, trigger)
        self.values: dict[str, float] = {}  # channel -> latest SI value (NaN = SNA)
        self.stamps: dict[str, float] = {}  # channel -> timestamp of that value
        self.clock = SampleClock(self.timebase)
        self.rate = DamperRateFilter(self.k, self.order, self.timebase.period_s)
        # each pot's noise (pot_noise.py); with the vehicle's band a noisy corner's rate switches order
        self.pot_noise_band = pot_noise
        self.noise = PotNoiseFilter(pot_noise.window_samples if pot_noise is not None else DEFAULT_WINDOW)
        self._alarm = pot_noise.alarm_m if pot_noise is not None and pot_noise.switch_rate else None
        self._sx: tuple[float, ...] = (_NAN,) * 4
        self._x: tuple[float, ...] = (_NAN,) * 4
        self._v: tuple[float, ...] = (0.0,) * 4
        self._state: tuple[float, ...] | None = None  # x_t of the latest sample (DPC layout)
        self._prev: tuple[float, ...] | None = None  # x_{t-1}: the sample before it in the run
        self.run_index = -1
        self.time_gap = False
        self.gaps = 0  # real gaps seen
        self.last_trigger_t: float = _NAN
        self._clock_offset = 0.0  # frames' clock - the sample clock's, after stepped clocks (`clock_step`)
        self.frames = 0
        self.triggers = 0

    def reset(self) -> None:
        tb, k, order, trig, band = self.timebase, self.k, self.order, self.trigger, self.pot_noise_band
        self.__init__(trig, k, rate_order=order, timebase=tb, pot_noise=band)  # type: ignore[misc]

    def clock_step(self, dt: float) -> None:
        """The frames' clock was stepped by ``dt`` [s] while the samples kept coming (the service's resync):
        the sensor clock runs on (no gap, no history break), the stored stamps move with the frames' clock."""
        self._clock_offset += dt
        for k in self.stamps:
            self.stamps[k] += dt
        self.last_trigger_t += dt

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
        x = (g("damper_fl", _NAN), g("damper_fr", _NAN), g("damper_rl", _NAN), g("damper_rr", _NAN))
        run, gap = self.clock.step(ts - self._clock_offset)
        if run == 0 and self.triggers:
            self.gaps += 1
        sx = self._sx = self.noise.push(x, run)
        a = self._alarm
        v = self.rate.push(x, run, None if a is None else (sx[0] > a[0], sx[1] > a[1], sx[2] > a[2], sx[3] > a[3]))
        self._x, self._v = x, v
        gv = vals.get
        state = (gv("rack", _NAN),) + x + v + (gv("accel_x", _NAN), gv("accel_y", _NAN), gv("accel_z", _NAN))
        self._prev = state if run == 0 else self._state
        self._state = state
        self.run_index, self.time_gap = run, gap
        self.last_trigger_t = ts
        self.triggers += 1
        return True

    @property
    def clock_lag(self) -> float:
        """Backlog of the trigger stream [s] (arrival - sensor clock of the latest sample)."""
        return self.clock.lag_s

    def age(self, channel: str, now: float) -> float:
        """Seconds since ``channel`` last arrived (inf if never)."""
        s = self.stamps.get(channel)
        return float("inf") if s is None else now - s

    def _held(self, names: tuple[str, ...]) -> list[float]:
        g = self.values.get
        return [g(n, _NAN) for n in names]

    def window(self, t: float | None = None) -> SensorWindow:
        """The window at the latest damper sample (or at time ``t``, fixed-rate mode).

        Once per trigger: every value goes into one float row, and the window's fields are views of it
        (one array allocation instead of one per field)."""
        g = self.values.get
        x, v = self._x, self._v
        now = (g("rack", _NAN),) + x + v + (g("accel_x", _NAN), g("accel_y", _NAN), g("accel_z", _NAN))
        prev = now if self._prev is None else self._prev
        tt = self.last_trigger_t if t is None else float(t)
        flat = [*now, *prev, tt, g("steer_wheel", _NAN), g("speed", _NAN), self.clock.lag_s]
        flat += [g(n, _NAN) for n in _ROW_CHANNELS]
        flat += self._sx
        row = np.array(flat)[None, :]  # (1, 53)
        truth = None
        if all(c in self.values for c in TRUTH_CHANNELS):
            truth = np.array([self._held(TRUTH_CHANNELS)])
        return SensorWindow(
            t=row[0, 24:25], x_d=row[:, 1:5], v_d=row[:, 5:9], x_a=row[0, 0:1], steer_wheel=row[0, 25:26],
            accel=row[:, 9:12], gyro=row[:, 28:31], speed=row[0, 26:27], wheel_speed=row[:, 31:35],
            upright_accel=row[:, 35:39], dpc_prev=row[:, 12:24], fz_true=truth,
            run_index=np.array([max(self.run_index, 0)]), time_gap=np.array([self.time_gap]),
            clock_lag=row[0, 27:28], pot_noise=row[:, 39:43])


# `window`'s row after [x_t (DPC_DIM), x_{t-1} (DPC_DIM), t, steer_wheel, speed, clock lag]: gyro, wheel speeds, uprights.
_ROW_CHANNELS = GYRO_CHANNELS + WHEEL_SPEED_CHANNELS + UPRIGHT_CHANNELS
assert DPC_DIM == 12  # the row layout above: x_t at 0:12 (x_a, x_d, v_d, accel), x_{t-1} at 12:24
