"""The fused per-trigger graph: raw sensor row(s) in, physics Fz and the model's mean/sigma out.

One onnxruntime call replaces `features.model_inputs` (hard-point table interpolation,
influence-coefficient statics, tyre-force shares) and `model.OnnxBackend.predict` (input
packing, noise draw, session.run). The graph is built offline by
`tools.train.physics_graph` - a torch transcription of the numpy physics, which stays the
reference (tests/test_physics_graph.py holds the two equal) - wrapped around the network
that `tools.train` exported, with the MC noise as a seeded constant bank (model card).

Graph inputs  : ``sensors`` (B, len(SENSOR_NAMES)) float64 raw SI, NaN where missing;
                ``dpc_prev`` (B, DPC_DIM) float64, the DPC state of the previous trigger.
Graph outputs : ``fz_mean``, ``fz_sigma`` (B,4) the model (clamped >= 0, like OnnxBackend);
                ``fz_phys`` (B,4) the physics Fz (NaN inputs replaced as `features.sensor_state`
                does); ``in_range`` (B,4) bool; ``model_valid`` (B,) bool (every model input finite
                and in the table: `ModelInputs.valid`).

The runtime never builds this graph (no torch on the logger); it only checks that the
file was made from the network it sits beside (``network_sha256``) and for the same
vehicle and table, and otherwise the estimator keeps its reference path.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from .window import CORNERS

FUSED_FORMAT_VERSION = 1
SENSOR_NAMES: tuple[str, ...] = (
    tuple(f"x_d_{c}" for c in CORNERS) + tuple(f"v_d_{c}" for c in CORNERS) + ("x_a",)
    + ("accel_x", "accel_y", "accel_z", "roll_rate", "pitch_rate", "yaw_rate", "speed")
    + tuple(f"upright_accel_{c}" for c in CORNERS) + tuple(f"wheel_speed_{c}" for c in CORNERS)
)
N_SENSORS = len(SENSOR_NAMES)
FUSED_OUTPUTS = ("fz_mean", "fz_sigma", "fz_phys", "in_range", "model_valid")
PHYSICS_OUTPUTS = ("fz_phys", "in_range", "model_valid")


def fused_path(model_path: str | Path) -> Path:
    """``damper_b_pinn.onnx`` -> ``damper_b_pinn_fused.onnx`` (written beside it by the export)."""
    p = Path(model_path)
    return p.with_name(p.stem + "_fused" + p.suffix)


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def sensor_rows(w) -> np.ndarray:
    """A `SensorWindow` as the graph's ``sensors`` input (N, N_SENSORS) float64 (batch path)."""
    return np.concatenate([w.x_d, w.v_d, w.x_a[:, None], w.accel, w.gyro, w.speed[:, None], w.upright_accel,
                           w.wheel_speed],
                          axis=1).astype(np.float64)
