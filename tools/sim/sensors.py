"""Sensor models and CAN output: truth at the internal rate -> DBC frames at the DBC rates.

Per channel (seeded, configurable; all off in "clean" mode except the DBC quantisation, which
the encoder applies): constant bias, first-order bandwidth, latency (pure delay), white noise,
sampling at the message rate (with a fixed per-message phase and, when not clean, a few us of
jitter), optional frame dropouts (bursts) and stuck values. The wheel force transducer
(`fz_true_*`) is noise-free unless `wft_noise` is set.
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from fsae_wheelload.canio.database import load_database
from fsae_wheelload.canio.encode import encode_bulk
from fsae_wheelload.canio.logs import write_frames
from fsae_wheelload.canio.signals import DEFAULT_CHANNEL_MAP

CORNERS = ("fl", "fr", "rl", "rr")
T0_UNIX = 1717200000.0  # 2024-06-01T00:00:00Z: every log starts here (BLF header is then deterministic)

# message -> (period [s], {channel: (truth key, index or None, scale)})
MESSAGES: dict[str, tuple[float, dict[str, tuple[str, int | None, float]]]] = {
    "Dampers": (1 / 500, {f"damper_{c}": ("x_d", i, 1.0) for i, c in enumerate(CORNERS)}),
    "Steering": (1 / 200, {"rack": ("x_a", None, 1.0), "steer_wheel": ("x_a", None, np.nan)}),
    "ImuAccel": (1 / 500, {"accel_x": ("accel", 0, 1.0), "accel_y": ("accel", 1, 1.0), "accel_z": ("accel", 2, 1.0)}),
    "ImuGyro": (1 / 500, {"roll_rate": ("gyro", 0, 1.0), "pitch_rate": ("gyro", 1, 1.0), "yaw_rate": ("gyro", 2, 1.0)}),
    "WheelSpeeds": (1 / 200, {f"wheel_speed_{c}": ("wheel_speed", i, 1.0) for i, c in enumerate(CORNERS)}),
    "VehicleSpeed": (1 / 100, {"speed": ("speed", None, 1.0)}),
    "UprightAccel": (1 / 500, {f"upright_accel_{c}": ("upright_accel_z", i, 1.0) for i, c in enumerate(CORNERS)}),
    "WheelForceTransducer": (1 / 500, {f"fz_true_{c}": ("fz", i, 1.0) for i, c in enumerate(CORNERS)}),
}


@dataclass
class ChannelNoise:
    noise: float = 0.0  # 1-sigma white noise (SI)
    bias: float = 0.0  # 1-sigma of the per-segment constant bias (SI)
    cutoff_hz: float = 0.0  # first-order bandwidth (0 = none)
    latency_s: float = 0.0


def _default_noise() -> dict[str, ChannelNoise]:
    d = {}
    for c in CORNERS:
        d[f"damper_{c}"] = ChannelNoise(2e-5, 1e-4, 250.0, 0.001)
        d[f"wheel_speed_{c}"] = ChannelNoise(0.05, 0.0, 50.0, 0.004)
        d[f"upright_accel_{c}"] = ChannelNoise(0.3, 0.05, 250.0, 0.001)
        d[f"fz_true_{c}"] = ChannelNoise()
    d["rack"] = ChannelNoise(2e-5, 5e-5, 100.0, 0.002)
    d["steer_wheel"] = ChannelNoise(np.deg2rad(0.05), np.deg2rad(0.2), 50.0, 0.005)
    for a in ("accel_x", "accel_y", "accel_z"):
        d[a] = ChannelNoise(0.05, 0.03, 100.0, 0.002)
    for a in ("roll_rate", "pitch_rate", "yaw_rate"):
        d[a] = ChannelNoise(np.deg2rad(0.1), np.deg2rad(0.05), 100.0, 0.002)
    d["speed"] = ChannelNoise(0.05, 0.0, 10.0, 0.05)
    return d


@dataclass
class SensorConfig:
    clean: bool = False
    channels: dict[str, ChannelNoise] = field(default_factory=_default_noise)
    dropout_prob: float = 0.0  # probability per frame that a dropout burst starts
    dropout_len: int = 5  # frames per burst
    stuck_prob: float = 0.0  # probability per segment and channel of one stuck interval
    stuck_s: float = 0.5
    wft_noise: float = 0.0  # N, 1-sigma, on the transducer frames (ground truth stays clean by default)
    jitter_s: float = 20e-6
    # Known damper potentiometer zero offsets [m] (FL FR RL RR), added on top of the random bias,
    # also in clean mode: a pot not re-zeroed after a set-up change (self-calibration tests).
    damper_offset: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)


def sensor_signals(truth: dict[str, np.ndarray], rate: float, rack_per_steer: float, seed: int,
                   cfg: SensorConfig, biases: dict[str, float] | None = None
                   ) -> dict[str, tuple[np.ndarray, dict[str, np.ndarray]]]:
    """{message: (t [s from segment start], {channel: SI values before quantisation})}.

    `biases`, if given, is filled with every channel's constant offset (random bias + the
    configured damper offset), SI: the known answer for calibration tests.

    rack_per_steer is signed (`Simulator.rack_per_steer_signed` = sign(d steer_FL / d x_a) x the
    vehicle's ratio), so SteerWheelAngle = x_a / rack_per_steer is positive for a left turn."""
    rng = np.random.default_rng([seed, 4242])
    n = truth["fz"].shape[0]
    names, cols, nzs = [], [], []
    for msg, (period, chans) in MESSAGES.items():
        for ch, (key, idx, scale) in chans.items():
            x = truth[key].astype(np.float64)
            x = x if idx is None else x[:, idx]
            if np.isnan(scale):  # steering-wheel angle = rack / (signed) rack_per_steer, ISO 8855 + = left
                x = x / rack_per_steer
            nz = ChannelNoise(noise=cfg.wft_noise) if ch.startswith("fz_true") else cfg.channels.get(ch, ChannelNoise())
            off = 0.0
            if not cfg.clean and nz.bias > 0:
                off = float(rng.normal(0.0, nz.bias))
            if ch.startswith("damper_"):
                off += float(cfg.damper_offset[CORNERS.index(ch[len("damper_"):])])
            if off != 0.0:
                x = x + off
            if biases is not None:
                biases[ch] = off
            names.append(ch)
            cols.append(x)
            nzs.append(nz)
    X = np.stack(cols, 1)
    if not cfg.clean:
        fc = np.array([z.cutoff_hz for z in nzs])
        a = np.where(fc > 0, np.exp(-2 * np.pi * np.maximum(fc, 1e-9) / rate), 0.0)
        X = _lowpass(X, a)
    col = {c: i for i, c in enumerate(names)}
    out = {}
    for mi, (msg, (period, chans)) in enumerate(MESSAGES.items()):
        phase = (mi * 97e-6) % period
        t = phase + np.arange(int((n / rate - phase) / period)) * period
        if not cfg.clean and cfg.jitter_s > 0:
            t = t + rng.uniform(-cfg.jitter_s, cfg.jitter_s, t.size)
        t = np.clip(np.round(t * 1e6) / 1e6, 0, None)
        vals = {}
        for ch in chans:
            nz = nzs[col[ch]]
            lat = 0.0 if cfg.clean else nz.latency_s
            k = np.clip(np.round((t - lat) * rate).astype(np.int64), 0, n - 1)
            y = X[k, col[ch]]
            if not cfg.clean and nz.noise > 0:
                y = y + rng.normal(0.0, nz.noise, y.size)
            if not cfg.clean and cfg.stuck_prob > 0 and rng.random() < cfg.stuck_prob:
                i0 = int(rng.integers(0, y.size))
                y[i0:i0 + int(cfg.stuck_s / period)] = y[i0]
            if msg in ("WheelSpeeds", "VehicleSpeed", "WheelForceTransducer"):
                y = np.maximum(y, 0.0)
            vals[ch] = y
        keep = np.ones(t.size, bool)
        if not cfg.clean and cfg.dropout_prob > 0:
            for s0 in np.flatnonzero(rng.random(t.size) < cfg.dropout_prob):
                keep[s0:s0 + cfg.dropout_len] = False
        out[msg] = (t[keep], {c: v[keep] for c, v in vals.items()})
    return out


def _lowpass(X: np.ndarray, a: np.ndarray) -> np.ndarray:
    """First-order low-pass y[k] = a y[k-1] + (1 - a) x[k] per column (a = 0: pass-through)."""
    Y = np.empty_like(X)
    y = X[0].copy()
    b = 1.0 - a
    for k in range(X.shape[0]):
        y = a * y + b * X[k]
        Y[k] = y
    return Y


def frames(signals: dict[str, tuple[np.ndarray, dict[str, np.ndarray]]], db=None,
           include_wft: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Encode every message with the DBC (vectorised) and interleave by time: (t, ids, data)."""
    db = db or load_database()
    ts, ids, data = [], [], []
    for msg, (t, vals) in signals.items():
        if msg == "WheelForceTransducer" and not include_wft:
            continue
        d = encode_bulk(db, msg, DEFAULT_CHANNEL_MAP, vals)
        ts.append(t)
        ids.append(np.full(t.size, db.get_message_by_name(msg).frame_id))
        data.append(d)
    t = np.concatenate(ts)
    i = np.concatenate(ids)
    d = np.concatenate(data)
    order = np.lexsort((i, t))
    return t[order], i[order], d[order]


def write_log(path: Path, t: np.ndarray, ids: np.ndarray, data: np.ndarray, fast: bool = True) -> Path:
    """Write frames (t in s from the segment start, T0_UNIX added) with the package's log writer.

    `.blf` (the default format) goes through the numpy BLF writer (`canio.blf.write_blf`, bytes
    identical to python-can's message-by-message `BLFWriter` path, which `fast=False` takes;
    tested); `.asc` / `.log` through python-can's writers; deterministic bytes either way."""
    return write_frames(path, T0_UNIX + np.asarray(t, dtype=np.float64), ids, data, channel=0, fast=fast)


def save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """np.savez_compressed without the wall-clock member timestamps (bit-identical files)."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for k, v in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asanyarray(v), allow_pickle=False)
            zi = zipfile.ZipInfo(k + ".npy", date_time=(2024, 6, 1, 0, 0, 0))
            zi.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(zi, buf.getvalue())


def write_json(path: Path, obj: dict) -> None:
    Path(path).write_text(json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if hasattr(o, "__dataclass_fields__"):
        return asdict(o)
    raise TypeError(type(o))
