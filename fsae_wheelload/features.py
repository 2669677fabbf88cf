"""Window -> the learned model's inputs, written once for live (N=1) and offline (N=10^5).

The Damper-B-PINN sees the raw sensor state and what the linkage physics makes of it:
the physics-only Fz, the damper-axis force, the geometry gains from the hard-point table
and the wheel travel. The DPC module (paper Sec. III-D) sees x_t and x_{t-1}.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .physics.equilibrium import LinkageModel, SensorState
from .sensor_set import MASK_GROUPS
from .window import CORNERS, DPC_DIM, SensorWindow, dpc_state

FEATURE_NAMES: tuple[str, ...] = (
    tuple(f"x_d_{c}" for c in CORNERS) + tuple(f"v_d_{c}" for c in CORNERS) + ("x_a",)
    + ("accel_x", "accel_y", "accel_z", "roll_rate", "pitch_rate", "yaw_rate", "speed")
    + tuple(f"fz_phys_{c}" for c in CORNERS) + tuple(f"f_axis_{c}" for c in CORNERS)
    + tuple(f"g_axis_{c}" for c in CORNERS) + tuple(f"wheel_travel_{c}" for c in CORNERS)
    + tuple(f"wheel_speed_{c}" for c in CORNERS) + tuple(f"upright_accel_{c}" for c in CORNERS)
)
FEATURE_UNITS: tuple[str, ...] = (
    ("m",) * 4 + ("m/s",) * 4 + ("m",) + ("m/s^2",) * 3 + ("rad/s",) * 3 + ("m/s",)
    + ("N",) * 4 + ("N",) * 4 + ("1",) * 4 + ("m",) * 4 + ("rad/s",) * 4 + ("m/s^2",) * 4
)
N_FEATURES = len(FEATURE_NAMES)
#: Feature columns of each optional channel group (sensor_set.MASK_GROUPS order): zero-filled and
#: masked in the network where the group's presence-mask column is 0.
GROUP_FEATURES: tuple[tuple[int, ...], ...] = tuple(
    tuple(i for i, n in enumerate(FEATURE_NAMES) if n.startswith(g)) for g in MASK_GROUPS)
DPC_NAMES: tuple[str, ...] = ("x_a",) + tuple(f"x_d_{c}" for c in CORNERS) + tuple(
    f"v_d_{c}" for c in CORNERS) + ("accel_x", "accel_y", "accel_z")


@dataclass(frozen=True)
class ModelInputs:
    features: np.ndarray  # (N, N_FEATURES)
    dpc_now: np.ndarray  # (N, DPC_DIM)
    dpc_prev: np.ndarray  # (N, DPC_DIM)
    fz_phys: np.ndarray  # (N, 4) the physics-only estimate (also the fallback)
    valid: np.ndarray  # (N,) every input finite
    mask: np.ndarray | None = None  # (N, len(MASK_GROUPS)) float32 presence of each optional group
    history: np.ndarray | None = None  # (N, L, N_FEATURES) float32 feature rows at the model's lags

    def rows(self, sl: slice | np.ndarray) -> ModelInputs:
        g = lambda a: None if a is None else a[sl]
        return ModelInputs(self.features[sl], self.dpc_now[sl], self.dpc_prev[sl], self.fz_phys[sl],
                           self.valid[sl], g(self.mask), g(self.history))


_REST_ACCEL = np.array([0.0, 0.0, 9.80665])


def _finite(x: np.ndarray, fill: float | np.ndarray = 0.0) -> np.ndarray:
    """x with non-finite entries replaced; returns x itself when all are finite (the live
    case: np.nan_to_num costs ~25 us a call on a logger-class CPU)."""
    ok = np.isfinite(x)
    return x if ok.all() else np.where(ok, x, fill)


def group_presence(w: SensorWindow) -> np.ndarray:
    """(N, len(MASK_GROUPS)) float32: 1 where every channel of the group is finite (no sensor-set
    or validity gating: `sensor_set.presence` adds those)."""
    return np.stack([np.isfinite(w.wheel_speed).all(1), np.isfinite(w.upright_accel).all(1)], 1).astype(np.float32)


def sensor_state(w: SensorWindow, mask: np.ndarray | None = None) -> SensorState:
    """The physics' view of a window; NaNs replaced so the physics never sees them
    (rows with NaN inputs are flagged invalid by `model_inputs`). The upright accelerometers
    are used only on rows whose presence `mask` says so (the sensor set decides, not finiteness)."""
    up = w.upright_accel
    if mask is not None:
        on = mask[:, MASK_GROUPS.index("upright_accel")] > 0
        up = up if on.all() else np.where(on[:, None], up, np.nan)
    upright = up if np.isfinite(up).any() else None
    return SensorState(
        x_d=_finite(w.x_d), v_d=_finite(w.v_d), x_a=_finite(w.x_a), accel=_finite(w.accel, _REST_ACCEL),
        yaw_rate=_finite(w.gyro[:, 2]), speed=_finite(w.speed), upright_accel_z=upright)


def physics_details(model: LinkageModel, w: SensorWindow, mask: np.ndarray) -> tuple[dict[str, np.ndarray],
                                                                                      np.ndarray]:
    """(`LinkageModel.fz_details`, in_range (N,4)) of the window: the physics part of
    `model_inputs`, all a physics-only estimate needs (no feature rows built)."""
    s = sensor_state(w, mask)
    geo, in_range = model.geometry(s.x_d, s.x_a)
    return model.fz_details(s, geo), in_range


def model_inputs(model: LinkageModel, w: SensorWindow, mask: np.ndarray | None = None) -> ModelInputs:
    """The model's current feature row per trigger. `mask` (N, len(MASK_GROUPS)) is the presence of
    the optional groups (default: where they are finite); an absent group's features are 0 and its
    channels are kept out of the physics, so the row is what the model's 'absent' path was trained on."""
    if mask is None:
        mask = group_presence(w)
    det, in_range = physics_details(model, w, mask)
    geo = det["geo"]
    ws = w.wheel_speed if mask[:, 0].all() else np.where(mask[:, :1] > 0, w.wheel_speed, 0.0)
    ua = w.upright_accel if mask[:, 1].all() else np.where(mask[:, 1:2] > 0, w.upright_accel, 0.0)
    feats = np.concatenate([
        w.x_d, w.v_d, w.x_a[:, None], w.accel, w.gyro, w.speed[:, None],
        det["fz"], det["f_axis"], model.coefficient(geo, "g_axis"),
        model.lut.field(geo, "wheel_travel"), ws, ua,
    ], axis=1)
    now = dpc_state(w.x_d, w.v_d, w.x_a, w.accel)
    valid = np.isfinite(feats).all(1) & np.isfinite(w.dpc_prev).all(1) & in_range.all(1)
    assert now.shape[1] == DPC_DIM
    return ModelInputs(feats, now, w.dpc_prev, det["fz"], valid, mask)
