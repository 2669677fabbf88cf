"""Window -> the learned model's inputs, written once for live (N=1) and offline (N=10^5).

The Damper-B-PINN sees the raw sensor state and what the linkage physics makes of it:
the physics-only Fz, the damper-axis force, the geometry gains from the hard-point table
and the wheel travel. The DPC module (paper Sec. III-D) sees x_t and x_{t-1}.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .physics.equilibrium import LinkageModel, SensorState
from .window import CORNERS, DPC_DIM, SensorWindow, dpc_state

FEATURE_NAMES: tuple[str, ...] = (
    tuple(f"x_d_{c}" for c in CORNERS) + tuple(f"v_d_{c}" for c in CORNERS) + ("x_a",)
    + ("accel_x", "accel_y", "accel_z", "roll_rate", "pitch_rate", "yaw_rate", "speed")
    + tuple(f"fz_phys_{c}" for c in CORNERS) + tuple(f"f_axis_{c}" for c in CORNERS)
    + tuple(f"g_axis_{c}" for c in CORNERS) + tuple(f"wheel_travel_{c}" for c in CORNERS)
)
FEATURE_UNITS: tuple[str, ...] = (
    ("m",) * 4 + ("m/s",) * 4 + ("m",) + ("m/s^2",) * 3 + ("rad/s",) * 3 + ("m/s",)
    + ("N",) * 4 + ("N",) * 4 + ("1",) * 4 + ("m",) * 4
)
N_FEATURES = len(FEATURE_NAMES)
DPC_NAMES: tuple[str, ...] = ("x_a",) + tuple(f"x_d_{c}" for c in CORNERS) + tuple(
    f"v_d_{c}" for c in CORNERS) + ("accel_x", "accel_y", "accel_z")


@dataclass(frozen=True)
class ModelInputs:
    features: np.ndarray  # (N, N_FEATURES)
    dpc_now: np.ndarray  # (N, DPC_DIM)
    dpc_prev: np.ndarray  # (N, DPC_DIM)
    fz_phys: np.ndarray  # (N, 4) the physics-only estimate (also the fallback)
    valid: np.ndarray  # (N,) every input finite


_REST_ACCEL = np.array([0.0, 0.0, 9.80665])


def _finite(x: np.ndarray, fill: float | np.ndarray = 0.0) -> np.ndarray:
    """x with non-finite entries replaced; returns x itself when all are finite (the live
    case: np.nan_to_num costs ~25 us a call on a logger-class CPU)."""
    ok = np.isfinite(x)
    return x if ok.all() else np.where(ok, x, fill)


def sensor_state(w: SensorWindow) -> SensorState:
    """The physics' view of a window; NaNs replaced so the physics never sees them
    (rows with NaN inputs are flagged invalid by `model_inputs`)."""
    upright = w.upright_accel if np.isfinite(w.upright_accel).any() else None
    return SensorState(
        x_d=_finite(w.x_d), v_d=_finite(w.v_d), x_a=_finite(w.x_a), accel=_finite(w.accel, _REST_ACCEL),
        yaw_rate=_finite(w.gyro[:, 2]), speed=_finite(w.speed), upright_accel_z=upright)


def model_inputs(model: LinkageModel, w: SensorWindow) -> ModelInputs:
    s = sensor_state(w)
    geo, in_range = model.geometry(s.x_d, s.x_a)
    det = model.fz_details(s, geo)
    feats = np.concatenate([
        w.x_d, w.v_d, w.x_a[:, None], w.accel, w.gyro, w.speed[:, None],
        det["fz"], det["f_axis"], model.coefficient(geo, "g_axis"),
        model.lut.field(geo, "wheel_travel"),
    ], axis=1)
    now = dpc_state(w.x_d, w.v_d, w.x_a, w.accel)
    valid = np.isfinite(feats).all(1) & np.isfinite(w.dpc_prev).all(1) & in_range.all(1)
    assert now.shape[1] == DPC_DIM
    return ModelInputs(feats, now, w.dpc_prev, det["fz"], valid)
