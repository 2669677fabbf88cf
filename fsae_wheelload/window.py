"""Sensor window: what the estimator sees at one trigger, the same live and offline.

A trigger is a `Dampers` frame. At each trigger the window holds the latest value of
every input channel (sample-and-hold, with its age), the last K damper samples and their
timestamps (for the rate), and the DPC state of the previous trigger (x_{t-1}, paper
Sec. III-D). Live, `live.WindowAssembler` fills one row per frame; offline,
`windows_from_streams` fills all rows of a log at once. Both end in the same functions
below (`damper_rate`, `dpc_state`), so the features cannot drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from .canio.decode import DecodedMessage

CORNERS = ("fl", "fr", "rl", "rr")
RATE_SAMPLES = 5  # damper samples in the least-squares rate (8 ms at 500 Hz)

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

    t: np.ndarray  # (N,) trigger time [s]
    x_d: np.ndarray  # (N,4) damper travel [m], compression +
    v_d: np.ndarray  # (N,4) damper velocity [m/s] from timestamps
    x_a: np.ndarray  # (N,) rack [m], + left
    steer_wheel: np.ndarray  # (N,) [rad]
    accel: np.ndarray  # (N,3) chassis specific force [m/s^2]
    gyro: np.ndarray  # (N,3) roll, pitch, yaw rate [rad/s]
    speed: np.ndarray  # (N,) [m/s]
    wheel_speed: np.ndarray  # (N,4) [rad/s]
    upright_accel: np.ndarray  # (N,4) [m/s^2], NaN where not fitted
    dpc_prev: np.ndarray  # (N, DPC_DIM) DPC state at the previous trigger
    fz_true: np.ndarray | None = None  # (N,4) transducer truth where logged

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


def damper_rate(x_hist: np.ndarray, t_hist: np.ndarray) -> np.ndarray:
    """Least-squares slope of the last K damper samples against their timestamps.

    x_hist (N,K,4), t_hist (N,K), oldest first. From timestamps, not sample counts: a
    dropped or late frame changes the spacing, not the answer. With fewer than two valid
    samples the rate is 0 (the damper force then falls back to its static part).
    """
    t = t_hist - t_hist[:, -1:]
    if np.isfinite(t).all() and np.isfinite(x_hist).all():
        # Every sample present (the normal case): the plain least-squares slope.
        tc = t - t.mean(1, keepdims=True)
        stt = (tc * tc).sum(1)[:, None]
        slope = (tc[..., None] * x_hist).sum(1) / np.where(stt > 1e-12, stt, 1.0)
        return np.where(stt > 1e-12, slope, 0.0)
    ok = np.isfinite(t)[..., None] & np.isfinite(x_hist)
    w = ok.astype(float)
    n = w.sum(1)
    tt = np.where(np.isfinite(t), t, 0.0)[..., None]
    xx = np.where(ok, x_hist, 0.0)
    sw_t = (w * tt).sum(1)
    sw_x = (w * xx).sum(1)
    sw_tt = (w * tt * tt).sum(1)
    sw_tx = (w * tt * xx).sum(1)
    den = n * sw_tt - sw_t**2
    good = (n >= 2) & (den > 1e-12)
    return np.where(good, (n * sw_tx - sw_t * sw_x) / np.where(good, den, 1.0), 0.0)


def _held(msg: DecodedMessage | None, channel: str, t: np.ndarray) -> np.ndarray:
    """Latest value of `channel` at or before each t (NaN before its first frame)."""
    if msg is None or channel not in msg.channels:
        return np.full(t.shape, np.nan)
    idx = np.searchsorted(msg.t, t, side="right") - 1
    vals = msg.channels[channel]
    out = vals[np.clip(idx, 0, None)]
    return np.where(idx >= 0, out, np.nan)


def windows_from_streams(decoded: dict[str, DecodedMessage], trigger: str = "Dampers") -> SensorWindow:
    """Every trigger of a bulk-decoded log as one SensorWindow (the offline path)."""
    trig = decoded[trigger]
    t = trig.t
    x_d = np.stack([trig.channels[c] for c in DAMPER_CHANNELS], -1)
    # Damper history (N, K, 4): row i holds samples i-K+1 .. i (NaN before the log starts).
    k = RATE_SAMPLES
    idx = np.arange(len(t))[:, None] + np.arange(-k + 1, 1)[None, :]
    valid = idx >= 0
    idx = np.clip(idx, 0, None)
    x_hist = np.where(valid[..., None], x_d[idx], np.nan)
    t_hist = np.where(valid, t[idx], np.nan)
    v_d = damper_rate(x_hist, t_hist)

    by_channel: dict[str, DecodedMessage] = {}
    for msg in decoded.values():
        for ch in msg.channels:
            by_channel.setdefault(ch, msg)

    def held(ch: str) -> np.ndarray:
        return _held(by_channel.get(ch), ch, t)

    x_a = held("rack")
    accel = np.stack([held(c) for c in ACCEL_CHANNELS], -1)
    state = dpc_state(x_d, v_d, x_a, accel)
    prev = np.concatenate([state[:1], state[:-1]], 0)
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
        dpc_prev=prev, fz_true=truth)
