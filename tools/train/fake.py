"""A tiny fake dataset (CAN .blf + manifest.json per segment) for tests and smoke runs.

Not a simulator: the dampers and the IMU are smooth random signals, the "transducer" Fz is
the linkage physics plus an unsprung-inertia-like term and noise. It exercises the full
read_log -> decode_bulk -> windows -> model_inputs path and the manifest conventions of
`tools.sim dataset` (split, labelled, vehicle, style).
"""

from __future__ import annotations

import json
from pathlib import Path

import can
import numpy as np

from fsae_wheelload.canio.database import load_database
from fsae_wheelload.canio.encode import encode_bulk
from fsae_wheelload.features import sensor_state
from fsae_wheelload.physics.equilibrium import LinkageModel
from fsae_wheelload.physics.lut import lut_for
from fsae_wheelload.physics.vehicle import load_vehicle
from fsae_wheelload.window import SensorWindow, dpc_state

MESSAGES = {
    "Dampers": ("damper_fl", "damper_fr", "damper_rl", "damper_rr"),
    "Steering": ("rack", "steer_wheel"),
    "ImuAccel": ("accel_x", "accel_y", "accel_z"),
    "ImuGyro": ("roll_rate", "pitch_rate", "yaw_rate"),
    "VehicleSpeed": ("speed",),
    "WheelForceTransducer": ("fz_true_fl", "fz_true_fr", "fz_true_rl", "fz_true_rr"),
}


def _smooth(rng, n, k, scale, cutoff):
    x = rng.normal(size=(n + 200, k))
    a = np.exp(-cutoff)
    for i in range(1, len(x)):
        x[i] = a * x[i - 1] + (1 - a) * x[i]
    x = x[200:]
    return scale * x / (x.std(0) + 1e-12)


def make_segment(vehicle_path: str | Path, out: Path, seconds: float, seed: int, aggressive: bool,
                 rate: float = 500.0) -> dict[str, np.ndarray]:
    v = load_vehicle(vehicle_path)
    model = LinkageModel(v, lut_for(v))
    rng = np.random.default_rng(seed)
    n = int(seconds * rate)
    t = np.arange(n) / rate
    amp = 2.0 if aggressive else 1.0
    x_d = 0.004 + _smooth(rng, n, 4, 0.004 * amp, 0.05)
    x_a = _smooth(rng, n, 1, 0.008 * amp, 0.02)[:, 0]
    acc = _smooth(rng, n, 3, 3.0 * amp, 0.02) * np.array([1.0, 1.0, 0.2]) + [0, 0, 9.80665]
    gyro = _smooth(rng, n, 3, 0.2 * amp, 0.02)
    speed = 15 + 5 * _smooth(rng, n, 1, 1.0, 0.005)[:, 0]
    v_d = np.gradient(x_d, t, axis=0)
    w = SensorWindow(t, x_d, v_d, x_a, x_a / v.rack_per_steer, acc, gyro, speed, np.zeros((n, 4)),
                     np.full((n, 4), np.nan), dpc_state(x_d, v_d, x_a, acc))
    fz = model.fz(sensor_state(w))
    xdd = np.gradient(v_d, t, axis=0)
    truth = fz + 0.6 * model.m_u * (-xdd) * 3 + 40 * np.tanh(v_d / 0.05) + rng.normal(0, 8, (n, 4))
    vals = {"damper_fl": x_d[:, 0], "damper_fr": x_d[:, 1], "damper_rl": x_d[:, 2], "damper_rr": x_d[:, 3],
            "rack": x_a, "steer_wheel": x_a / v.rack_per_steer, "accel_x": acc[:, 0], "accel_y": acc[:, 1],
            "accel_z": acc[:, 2], "roll_rate": gyro[:, 0], "pitch_rate": gyro[:, 1], "yaw_rate": gyro[:, 2],
            "speed": speed, **{f"fz_true_{c}": np.maximum(truth[:, i], 0) for i, c in enumerate(("fl", "fr", "rl", "rr"))}}
    db = load_database()
    frames = []
    for j, (msg, chans) in enumerate(MESSAGES.items()):
        data = encode_bulk(db, msg, None, {c: vals[c] for c in chans})
        fid = db.get_message_by_name(msg).frame_id
        for i in range(n):
            frames.append((t[i] + 1e-5 * j, fid, bytes(data[i])))
    frames.sort()
    out.mkdir(parents=True, exist_ok=True)
    with can.BLFWriter(str(out / "log.blf")) as wr:
        for ts, fid, d in frames:
            wr.on_message_received(can.Message(timestamp=ts, arbitration_id=fid, data=d, is_extended_id=False))
    return vals


def make_dataset(out: str | Path, vehicle_path: str | Path = "models/fs_car/vehicle.toml", n_segments: int = 8,
                 seconds: float = 6.0, seed: int = 0) -> Path:
    out = Path(out)
    splits = ["train"] * max(1, n_segments - 4) + ["val", "val", "test", "test"]
    index = []
    for i, split in enumerate(splits[:n_segments]):
        name = f"seg{i:03d}"
        aggressive = i % 2 == 1
        make_segment(vehicle_path, out / name, seconds, seed + i, aggressive)
        m = {"name": name, "split": split, "labelled": not (split == "train" and i % 3 == 2), "vehicle": "fs_car",
             "style": "aggressive" if aggressive else "smooth", "log": "log.blf"}
        (out / name / "manifest.json").write_text(json.dumps(m, indent=1))
        index.append(m)
    (out / "index.json").write_text(json.dumps({"segments": index}, indent=1))
    return out


if __name__ == "__main__":
    import sys

    make_dataset(sys.argv[1] if len(sys.argv) > 1 else "/tmp/fake_sim")
