"""The "basic model": whole-vehicle wheel loads from the accelerometer alone, no linkage.

Static corner loads + longitudinal and lateral load transfer + aerodynamic downforce:

    Fz_i = Fz_static_i * a_z / g                                  (heave / bumps)
           -/+ m a_x h / (2 L)                                    (front -, rear +)
           -/+ m a_y h k_axle / t_axle                            (left -, right +)
           + D (x_cop - x_other_axle) / (2 L) on each axle,  D = 1/2 rho ClA v^2

with k_axle the axle's share of the total roll stiffness. It is the baseline the paper
compares against and the estimator's DEGRADED fallback for a corner whose damper (or, at
the front, the rack) cannot be trusted: it needs only the IMU and the speed.

The static loads and the roll-stiffness split come from the linkage model's own statics
(`LinkageModel.static_state`; `load_transfer.axle_roll_stiffness`, the suspension's roll
stiffness in series with the tyres, i.e. the split at the ground where the loads act), so the
basic model and the physics model agree on the car at rest by construction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .equilibrium import LinkageModel
from .load_transfer import axle_roll_stiffness
from .lut import LookupTable
from .vehicle import G, Vehicle

__all__ = ["BasicModel", "BasicParams", "basic_params"]


@dataclass(frozen=True)
class BasicParams:
    """Everything the basic model uses, SI (hand-checkable)."""

    static_fz: np.ndarray  # (4,) N, car at rest
    mass: float  # kg
    cg_height: float  # m
    wheelbase: float  # m
    track_front: float  # m
    track_rear: float  # m
    roll_share_front: float  # -, front share of the total roll stiffness
    x_front: float  # m, front axle x (vehicle frame)
    x_rear: float  # m
    aero_k: float  # N/(m/s)^2: 1/2 rho ClA
    cop_x: float  # m


def basic_params(vehicle: Vehicle, linkage: LinkageModel) -> BasicParams:
    _, fz0 = linkage.static_state()
    # lateral transfer splits by the roll stiffness at the ground (suspension in series with the tyres)
    k = axle_roll_stiffness(linkage, vehicle.tyre.vertical_stiffness)
    share = float(k[0] / k.sum()) if k.sum() > 0 else 0.5
    v = vehicle
    xf = float(v.front.left.points["wheel_centre"][0])
    xr = float(v.rear.left.points["wheel_centre"][0])
    return BasicParams(np.asarray(fz0, float), float(v.total_mass), float(v.cg[2]), xf - xr,
                       v.front.track, v.rear.track, share, xf, xr,
                       0.5 * v.aero.air_density * v.aero.cla, float(v.aero.cop_x))


class BasicModel:
    """Whole-vehicle load-transfer model; ``fz(accel, speed)`` is batched (N,3), (N,) -> (N,4).

    ``BasicModel(vehicle, lut)`` derives its parameters from the linkage statics (pass
    ``linkage=`` to reuse a built LinkageModel); ``BasicModel.from_params`` takes them as is.
    """

    def __init__(self, vehicle: Vehicle | None = None, lut: LookupTable | None = None, *,
                 linkage: LinkageModel | None = None, params: BasicParams | None = None) -> None:
        if params is None:
            if vehicle is None:
                raise ValueError("BasicModel needs a vehicle (with its lookup table) or params")
            if linkage is None:
                if lut is None:
                    raise ValueError("BasicModel needs the lookup table (or a LinkageModel) for the statics")
                linkage = LinkageModel(vehicle, lut)
            params = basic_params(vehicle, linkage)
        self.params = params

    @classmethod
    def from_params(cls, params: BasicParams) -> BasicModel:
        return cls(params=params)

    def fz(self, accel: np.ndarray, speed: np.ndarray | None = None) -> np.ndarray:
        """Wheel loads (N,4) >= 0 from chassis specific force (N,3) and speed (N,).

        A non-finite a_z counts as 1 g, a non-finite a_x / a_y / speed as 0: the model
        degrades to the static loads rather than to NaN.
        """
        p = self.params
        a = np.atleast_2d(np.asarray(accel, float))
        n = a.shape[0]
        ax = np.nan_to_num(a[:, 0])
        ay = np.nan_to_num(a[:, 1])
        az = np.where(np.isfinite(a[:, 2]), a[:, 2], G)
        v = np.zeros(n) if speed is None else np.nan_to_num(np.broadcast_to(np.asarray(speed, float), (n,)))
        fz = p.static_fz[None, :] * (az / G)[:, None]
        lon = p.mass * ax * p.cg_height / (2.0 * p.wheelbase)
        fz = fz + lon[:, None] * np.array([-1.0, -1.0, 1.0, 1.0])
        lat_f = p.mass * ay * p.cg_height * p.roll_share_front / p.track_front
        lat_r = p.mass * ay * p.cg_height * (1.0 - p.roll_share_front) / p.track_rear
        fz = fz + np.stack([-lat_f, lat_f, -lat_r, lat_r], -1)
        d = p.aero_k * v**2
        front = d * (p.cop_x - p.x_rear) / p.wheelbase / 2.0
        rear = d * (p.x_front - p.cop_x) / p.wheelbase / 2.0
        fz = fz + np.stack([front, front, rear, rear], -1)
        return np.maximum(fz, 0.0)
