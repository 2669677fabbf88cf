"""Corner geometry figures at design from the kinematics: motion ratio, roll-centre height and
anti-dive / anti-squat. Physics that the load-transfer formula, the simulator's validations and
`vehicle check` all use (not report formatting: that is `report.py`)."""

from __future__ import annotations

import numpy as np

from .kinematics import CornerKinematics
from .vehicle import Vehicle


def contact_point_velocity(kin: CornerKinematics, x_d: float = 0.0, x_a: float = 0.0,
                           h: float = 1e-5) -> np.ndarray:
    """d(contact point as a point of the upright)/d(x_d) at a state: the virtual displacement
    that carries the tyre forces' work (not the moving geometric contact point)."""
    p0 = kin.solve(np.array([x_d]), np.array([x_a]))
    p1 = kin.solve(np.array([x_d + h]), np.array([x_a]))
    return (kin.upright_point(p0, p0.contact, p1) - p0.contact)[0] / h


def corner_geometry_figures(v: Vehicle) -> dict[str, dict[str, float]]:
    """Motion ratio, roll-centre height and anti-dive / anti-squat at design, per corner."""
    out: dict[str, dict[str, float]] = {}
    h_cg = float(v.cg[2])
    for c in v.corners:
        kin = CornerKinematics(c)
        dcp = contact_point_velocity(kin)
        p = kin.solve(np.array([-1e-5, 1e-5]))
        mr = 2e-5 / float(np.diff(kin.wheel_travel(p))[0])  # damper per wheel travel
        half_track = abs(float(c.points["wheel_centre"][1]))
        # Front-view: the force line through the contact point, normal to its path,
        # crosses the centreline at the roll-centre height.
        rc = half_track * c.side * dcp[1] / dcp[2]
        # Side-view: slope of the contact-point (outboard brakes) or wheel-centre (inboard
        # drive) path gives the anti- percentage against h / L.
        dwc = (p.wheel_centre[1] - p.wheel_centre[0]) / np.linalg.norm(p.wheel_centre[1] - p.wheel_centre[0])
        # Virtual work: a braking force at the contact (Fx < 0) resists bump when the contact
        # point moves forward in bump; a drive force at the wheel centre (inboard drive,
        # Fx > 0) resists squat when the wheel centre moves rearward in bump.
        if c.name[0] == "f":
            tan_sv = dcp[0] / dcp[2]
            anti = 100.0 * tan_sv * v.wheelbase / h_cg * v.brake_bias_front
            key = "anti_dive_pct"
        else:
            tan_sv = -dwc[0] / dwc[2]
            anti = 100.0 * tan_sv * v.wheelbase / h_cg
            key = "anti_squat_pct"
        out[c.name] = {"motion_ratio": mr, "roll_centre_height_mm": rc * 1e3, key: anti,
                       "camber_deg": 0.0}
    return out
