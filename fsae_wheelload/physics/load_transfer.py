"""Steady lateral load transfer by the textbook formula: roll stiffness split and roll centres.

Why a second, simpler model next to the linkage statics: a race engineer reasons in roll
stiffness, roll-centre heights and the front share of the lateral load transfer, and the
simulator's steady-skidpad validation needs an analytical value that does not come from the
equations it integrates. The ingredients are the linkage's own (wheel rates with the ARB and
the real motion ratios by the package's statics; kinematic roll centres), combined by the
classical formula (Milliken & Milliken, RCVD, ch. 18):

    K_i   = K_s,i K_t,i / (K_s,i + K_t,i),   K_t,i = k_t t_i^2 / 2      (axle roll stiffness at the ground)
    h'    = h_s - (h_rf + (h_rr - h_rf) a_s / L)                          (sprung CG above the roll axis)
    phi   = m_s a_y h' / (K_f + K_r - m_s g h')                           (roll angle, gravity included)
    dFz_i = [K_i phi + m_s a_y (l_i / L) h_rc,i + m_u,i a_y r_i] / t_i    (elastic + geometric + unsprung)

with dFz_i = (Fz_right - Fz_left) / 2 on axle i (positive for a left turn, a_y > 0), l_f = b_s,
l_r = a_s the sprung CG's distances to the other axle, r_i the wheel-centre height.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .equilibrium import LinkageModel, SensorState
from .vehicle import G

AXLES = ((0, 1), (2, 3))  # (left, right) corner indices of the front and rear axle


@dataclass(frozen=True)
class LateralTransfer:
    """Per axle (front, rear): load transfer [N] and its parts; roll angle [rad]."""

    transfer: np.ndarray  # (2,) (Fz_right - Fz_left) / 2
    elastic: np.ndarray  # (2,) through the springs / ARB: K_i phi / t_i
    geometric: np.ndarray  # (2,) through the roll centres
    unsprung: np.ndarray  # (2,) the unsprung masses' own inertia
    roll_angle: float
    roll_stiffness: np.ndarray  # (2,) at the ground [N m/rad]

    @property
    def front_share(self) -> float:
        """Front share of the total lateral load transfer (TLLTD)."""
        t = self.transfer
        return float(t[0] / t.sum())


def suspension_roll_stiffness(lm: LinkageModel, x_d: np.ndarray | None = None, step: float = 1e-4) -> np.ndarray:
    """Roll stiffness of each axle's suspension (springs + ARB through the linkage) [N m/rad].

    Antisymmetric damper travel +-step about x_d (default: the static state): the change of
    (Fz_L - Fz_R)/2 by the package's statics against the change of the contact points' height
    difference. K = dF t^2 / (2 dz) is the wheel rate k_w = dF/dz turned into k_w t^2 / 2.
    """
    if x_d is None:
        x_d, _ = lm.static_state()
    out = np.empty(2)
    for a, (i, j) in enumerate(AXLES):
        X = np.tile(x_d, (2, 1))
        X[0, i] += step
        X[0, j] -= step
        X[1, i] -= step
        X[1, j] += step
        s = SensorState(X, np.zeros_like(X), np.zeros(2), np.tile([0.0, 0.0, G], (2, 1)), np.zeros(2), np.zeros(2))
        geo, _ = lm.geometry(X, s.x_a)
        fz = lm.fz_details(s, geo, clamp=False)["fz"]
        cp = lm.lut.field(geo, "contact")
        d_f = ((fz[0, i] - fz[0, j]) - (fz[1, i] - fz[1, j])) / 4
        d_z = ((cp[0, i, 2] - cp[0, j, 2]) - (cp[1, i, 2] - cp[1, j, 2])) / 4
        t = abs(float(cp[0, i, 1] - cp[0, j, 1]))
        out[a] = abs(d_f) * t * t / (2 * abs(d_z))
    return out


def axle_roll_stiffness(lm: LinkageModel, tyre_stiffness: float | None = None) -> np.ndarray:
    """Roll stiffness of each axle at the ground [N m/rad]: the suspension's
    (`suspension_roll_stiffness`) in series with the tyres' k_t t^2 / 2 (None: rigid tyres)."""
    k = suspension_roll_stiffness(lm)
    if tyre_stiffness is None:
        return k
    wc = np.stack([c.points["wheel_centre"] for c in lm.vehicle.corners])
    t = np.array([abs(wc[i, 1] - wc[j, 1]) for i, j in AXLES])
    k_t = tyre_stiffness * t**2 / 2
    return k * k_t / (k + k_t)


def roll_centre_heights(corner_figures: dict[str, dict[str, float]]) -> np.ndarray:
    """(front, rear) kinematic roll-centre heights [m] from `geometry.corner_geometry_figures`."""
    return np.array([corner_figures["fl"]["roll_centre_height_mm"], corner_figures["rl"]["roll_centre_height_mm"]]) / 1e3


def lateral_load_transfer(lm: LinkageModel, accel_y: float, roll_centre_heights: np.ndarray,
                          tyre_stiffness: float | None = None) -> LateralTransfer:
    """The formula of the module docstring at lateral acceleration `accel_y` [m/s^2].

    roll_centre_heights (front, rear) [m] (`geometry.corner_geometry_figures`); tyre_stiffness
    [N/m] puts the tyres in series with the suspension (None: rigid tyres).
    """
    v = lm.vehicle
    m_u = lm.m_u
    wc = np.stack([c.points["wheel_centre"] for c in v.corners])
    m_s = v.sprung_mass
    cg_s = lm.sprung_cg
    t = np.array([abs(wc[i, 1] - wc[j, 1]) for i, j in AXLES])
    x_f, x_r = float(wc[0, 0]), float(wc[2, 0])
    L = x_f - x_r
    a_s, b_s = x_f - cg_s[0], cg_s[0] - x_r
    k = axle_roll_stiffness(lm, tyre_stiffness)
    h_rc = np.asarray(roll_centre_heights, dtype=float)
    h_ra = h_rc[0] + (h_rc[1] - h_rc[0]) * a_s / L
    h_arm = cg_s[2] - h_ra
    phi = m_s * accel_y * h_arm / (k.sum() - m_s * G * h_arm)
    elastic = k * phi / t
    geometric = m_s * accel_y * np.array([b_s, a_s]) / L * h_rc / t
    unsprung = np.array([m_u[0] + m_u[1], m_u[2] + m_u[3]]) * accel_y * wc[[0, 2], 2] / t
    return LateralTransfer(elastic + geometric + unsprung, elastic, geometric, unsprung, float(phi), k)
