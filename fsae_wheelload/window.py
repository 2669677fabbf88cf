"""Sensor window: what the estimator sees at one trigger, the same live and offline.

A trigger is a `Dampers` frame. At each trigger the window holds the latest value of
every input channel (sample-and-hold), the damper rate from the trigger stream's own
time base (`timebase`: sample index x the DBC period, a causal Savitzky-Golay fit over
the current contiguous run, never arrival stamps), and the DPC state of the previous
*sample* of the run (x_{t-1}, paper Sec. III-D; x_t itself at a run start). Live,
`window_assembler.WindowAssembler` fills one row per frame; offline, `windows_from_streams` fills all
rows of a log at once. Both use the same rule (`timebase.SampleClock` / `sample_clock`,
`DamperRateFilter` / `damper_rate_offline`, bit-identical) and `dpc_state`, so the
features cannot drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from functools import lru_cache
from typing import Any

import numpy as np

from .canio.decode import DecodedMessage
from .pot_noise import DEFAULT_WINDOW, PotNoiseBand, pot_noise_offline
from .timebase import (
    NOISY_RATE_ORDER,
    RATE_ORDER,
    RATE_SAMPLES,
    TimeBaseConfig,
    damper_rate_offline,
    message_period_s,
    sample_clock,
)

CORNERS = ("fl", "fr", "rl", "rr")

# Logical channels (fsae_wheelload.canio.signals) grouped the way the estimator uses them.
DAMPER_CHANNELS = tuple(f"damper_{c}" for c in CORNERS)
ACCEL_CHANNELS = ("accel_x", "accel_y", "accel_z")
GYRO_CHANNELS = ("roll_rate", "pitch_rate", "yaw_rate")
WHEEL_SPEED_CHANNELS = tuple(f"wheel_speed_{c}" for c in CORNERS)
UPRIGHT_CHANNELS = tuple(f"upright_accel_{c}" for c in CORNERS)
TRUTH_CHANNELS = tuple(f"fz_true_{c}" for c in CORNERS)
HELD_CHANNELS = ("rack", "steer_wheel", "speed") + ACCEL_CHANNELS + GYRO_CHANNELS + WHEEL_SPEED_CHANNELS \
    + UPRIGHT_CHANNELS


@dataclass
class SensorWindow:
    """Estimator input, one row per trigger, SI units, NaN where a channel has no value."""

    t: np.ndarray  # (N,) trigger time [s] (its frame's arrival stamp)
    x_d: np.ndarray  # (N,4) damper travel [m], compression +
    v_d: np.ndarray  # (N,4) damper velocity [m/s] on the sensor's time base (timebase.py)
    x_a: np.ndarray  # (N,) rack [m], + left
    steer_wheel: np.ndarray  # (N,) [rad]
    accel: np.ndarray  # (N,3) chassis specific force [m/s^2]
    gyro: np.ndarray  # (N,3) roll, pitch, yaw rate [rad/s]
    speed: np.ndarray  # (N,) [m/s]
    wheel_speed: np.ndarray  # (N,4) [rad/s]
    upright_accel: np.ndarray  # (N,4) [m/s^2], NaN where not fitted
    dpc_prev: np.ndarray  # (N, DPC_DIM) DPC state at the previous trigger
    fz_true: np.ndarray | None = None  # (N,4) transducer truth where logged
    run_index: np.ndarray | None = None  # (N,) samples since the contiguous run began (0 = start/break)
    time_gap: np.ndarray | None = None  # (N,) bool: a real gap in the trigger stream within hold_s
    clock_lag: np.ndarray | None = None  # (N,) [s] arrival - sensor-clock estimate (the stream's backlog)
    pot_noise: np.ndarray | None = None  # (N,4) [m] each pot's noise sigma measured from the run (pot_noise.py), NaN early

    @property
    def n(self) -> int:
        return int(self.t.shape[0])

    def rows(self, sl: slice | np.ndarray) -> SensorWindow:
        """A sub-window (batching, splitting by segment)."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = None if v is None else v[sl]
        return SensorWindow(**out)


def dpc_state(x_d: np.ndarray, v_d: np.ndarray, x_a: np.ndarray, accel: np.ndarray) -> np.ndarray:
    """The paper's state x = [x_a, x_d, xdot_d, a] (Sec. III-B end; DPC input, Sec. III-D)."""
    return np.concatenate([x_a[:, None], x_d, v_d, accel], axis=1)


DPC_DIM = 1 + 4 + 4 + 3


def trigger_timebase(db: Any = None, trigger: str = "Dampers", **overrides: Any) -> TimeBaseConfig:
    """The trigger message's time base: its DBC GenMsgCycleTime (default: the project DBC)."""
    period = _default_period(trigger) if db is None else message_period_s(db, trigger)
    return TimeBaseConfig(period_s=period, **overrides)


@lru_cache(maxsize=8)
def _default_period(trigger: str) -> float:
    from .canio.database import load_database

    return message_period_s(load_database(), trigger)


def windows_from_streams(decoded: dict[str, DecodedMessage], trigger: str = "Dampers", *,
                         timebase: TimeBaseConfig | None = None, rate_samples: int = RATE_SAMPLES,
                         rate_order: int = RATE_ORDER, pot_noise: PotNoiseBand | None = None) -> SensorWindow:
    """Every trigger of a bulk-decoded log as one SensorWindow (the offline path).

    ``timebase`` defaults to the project DBC's period of ``trigger``. With ``pot_noise`` (the vehicle's
    band) a corner whose pot is noisier than its alarm level takes the NOISY_RATE_ORDER rate."""
    trig = decoded[trigger]
    t = trig.t
    tb = timebase if timebase is not None else trigger_timebase(None, trigger)
    x_d = np.stack([trig.channels[c] for c in DAMPER_CHANNELS], -1)
    run_index, time_gap, lag = sample_clock(t, tb)
    v_d = damper_rate_offline(x_d, run_index, rate_samples, rate_order, tb.period_s)
    sx = pot_noise_offline(x_d, run_index, pot_noise.window_samples if pot_noise is not None else DEFAULT_WINDOW)
    if pot_noise is not None and pot_noise.switch_rate:
        noisy = pot_noise.noisy(sx)
        if noisy.any():
            alt = damper_rate_offline(x_d, run_index, rate_samples, NOISY_RATE_ORDER, tb.period_s)
            v_d = np.where(noisy, alt, v_d)

    by_channel: dict[str, DecodedMessage] = {}
    for msg in decoded.values():
        for ch in msg.channels:
            by_channel.setdefault(ch, msg)

    last: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # per message: one search for all its channels

    def held(ch: str) -> np.ndarray:
        msg = by_channel.get(ch)
        if msg is None:
            return np.full(t.shape, np.nan)
        if id(msg) not in last:
            i = np.searchsorted(msg.t, t, side="right") - 1
            last[id(msg)] = (np.clip(i, 0, None), i < 0)
        i, before = last[id(msg)]
        out = np.asarray(msg.channels[ch], np.float64)[i] if len(msg.t) else np.full(t.shape, np.nan)
        out[before] = np.nan  # NaN before the message's first frame
        return out

    x_a = held("rack")
    accel = np.stack([held(c) for c in ACCEL_CHANNELS], -1)
    state = dpc_state(x_d, v_d, x_a, accel)
    prev = np.concatenate([state[:1], state[:-1]], 0)
    prev[run_index == 0] = state[run_index == 0]  # x_{t-1} of a run's first sample is x_t
    truth = None
    if all(c in by_channel for c in TRUTH_CHANNELS):
        # The label, not an input: interpolated to the trigger time rather than held.
        m = by_channel[TRUTH_CHANNELS[0]]
        inside = (t >= m.t[0]) & (t <= m.t[-1]) if len(m.t) else np.zeros(t.shape, bool)
        truth = np.stack([np.where(inside, np.interp(t, m.t, m.channels[c]), np.nan)
                          for c in TRUTH_CHANNELS], -1)
    return SensorWindow(
        t=t, x_d=x_d, v_d=v_d, x_a=x_a, steer_wheel=held("steer_wheel"), accel=accel,
        gyro=np.stack([held(c) for c in GYRO_CHANNELS], -1), speed=held("speed"),
        wheel_speed=np.stack([held(c) for c in WHEEL_SPEED_CHANNELS], -1),
        upright_accel=np.stack([held(c) for c in UPRIGHT_CHANNELS], -1),
        dpc_prev=prev, fz_true=truth, run_index=run_index, time_gap=time_gap,
        clock_lag=lag, pot_noise=sx)
