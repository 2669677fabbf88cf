"""Per-corner statics of the unsprung body -> Fz, batched (paper Eq. 2-25).

Free body: the upright with its wheel. Unknowns per corner (8):

    z = [F_s1 (3), F_s3 (3), F_t, F_z]

F_s1 / F_s3 are the ball-joint forces the UCA / LCA put on the upright. The paper writes
each wishbone as two two-force legs (Eq. 2: F_u1 e_u1s1 + F_u2 e_u2s1); the same thing,
written as a 3-vector plus the wishbone's moment balance about its pivot axis, also
covers a wishbone that carries the pushrod or the damper (then it is *not* two two-force
legs). So every corner, whatever its actuation, is one 8x8 system:

    rows 0-2  sum of forces on the upright = m_u (a_u - g)             (Eq. 24)
    rows 3-5  sum of moments about the wheel centre = I_u beta_u       (Eq. 25; Eq. 4 for r x F)
    row  6    UCA moment about u1-u2 = 0 (ball joint + anything attached to it)
    row  7    LCA moment about l1-l2 = 0 (ball joint + pushrod/damper + ARB torque)

The damper-axis force F_p (spring + damper + bump stop, from x_d and its rate) is known;
on a pushrod car the rocker's moment balance turns it (with the ARB torque) into the
pushrod force. The tyre force is F_z * (c_x, c_y, 1): Fx and Fy are tied to Fz through
the Magic Formula and scaled so the axle sums match the measured accelerations
(`tyre_force_shares`), iterated twice from the previous F_z. Beta_u is neglected (the
upright's angular acceleration is the body's, ~1 rad/s^2: below a newton).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import forces
from .lut import FIELDS, LookupTable
from .vehicle import G, Vehicle


def _unit(v: np.ndarray) -> np.ndarray:
    """Unit vectors; a zero vector (the unused pushrod of a direct-acting corner) stays zero."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


@dataclass(frozen=True)
class CornerConstants:
    """Chassis-fixed geometry of the four corners, stacked (4, ...) for batching."""

    u1: np.ndarray
    n_uca: np.ndarray
    l1: np.ndarray
    n_lca: np.ndarray
    p2: np.ndarray
    rocker_a: np.ndarray  # zeros where direct-acting
    n_rocker: np.ndarray
    pushrod: np.ndarray  # bool (4,)
    attach: np.ndarray  # (4,3) one-hot: lca, uca, upright
    carrier_sign: np.ndarray  # d(carrier angle)/d(x_d) sign: makes the ARB twist compression-positive
    unsprung_mass: np.ndarray  # (4,)
    brakes_outboard: np.ndarray  # bool (4,)
    drive_inboard: np.ndarray  # bool (4,)
    driven: np.ndarray  # bool (4,)
    wheel_per_damper: np.ndarray  # (4,) d(wheel travel)/d(x_d) at mid travel, centred rack (motion ratio^-1)

    @classmethod
    def from_vehicle(cls, v: Vehicle, lut: LookupTable) -> CornerConstants:
        cs = v.corners
        axles = [v.front, v.front, v.rear, v.rear]
        ang = lut.table[:, :, lut.shape[1] // 2, -4]  # carrier_angle along x_d at centred rack
        sign = np.sign(ang[:, -1] - ang[:, 0])
        rk = [c.rocker for c in cs]
        # Central difference of the table's wheel travel over the two nodes around mid travel.
        wt = lut.table[:, :, lut.shape[1] // 2, FIELDS["wheel_travel"]][..., 0]  # (4, nd)
        mid = lut.shape[0] // 2
        step = (lut.xd_max - lut.xd_min) / (lut.shape[0] - 1)
        ratio = (wt[:, mid + 1] - wt[:, mid - 1]) / (2.0 * step)
        return cls(
            u1=np.stack([c.points["u1"] for c in cs]),
            n_uca=_unit(np.stack([c.points["u2"] - c.points["u1"] for c in cs])),
            l1=np.stack([c.points["l1"] for c in cs]),
            n_lca=_unit(np.stack([c.points["l2"] - c.points["l1"] for c in cs])),
            p2=np.stack([c.damper_chassis for c in cs]),
            rocker_a=np.stack([r.pivot_a if r is not None else np.zeros(3) for r in rk]),
            n_rocker=np.stack([_unit(r.pivot_b - r.pivot_a) if r is not None else np.array([1.0, 0, 0])
                               for r in rk]),
            pushrod=np.array([c.actuation == "pushrod" for c in cs]),
            attach=np.array([[c.attach == b for b in ("lca", "uca", "upright")] for c in cs], dtype=float),
            carrier_sign=sign,
            unsprung_mass=np.array([a.unsprung_mass for a in axles]),
            brakes_outboard=np.array([a.brakes_outboard for a in axles]),
            drive_inboard=np.array([a.drive_inboard for a in axles]),
            driven=np.array([a.driven for a in axles]),
            wheel_per_damper=ratio,
        )


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis; np.cross costs ~30 us of axis bookkeeping per call at batch 1."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


def _cross_matrix(r: np.ndarray) -> np.ndarray:
    """[r]x for r (..., 3): (..., 3, 3)."""
    z = np.zeros(r.shape[:-1])
    x, y, w = r[..., 0], r[..., 1], r[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2)


@dataclass(frozen=True)
class CornerSystem:
    """The corner's 8x8 statics for one geometry, split by what multiplies what.

    A z = b with z = [F_s1, F_s3, F_t, F_z]; column 7 of A is Z + c_x X + c_y Y, so the tyre's
    Fx, Fy (tied to Fz) only change that column. b = m_u f_u (rows 0-2) + mag * b_act + M_lca e_7.
    """

    A0: np.ndarray  # (..., 8, 8), column 7 = Z (pure vertical tyre force at the contact point)
    b_act: np.ndarray  # (..., 8) load vector of a unit actuator force (pushrod or damper) on its body
    x_contact: np.ndarray  # (..., 8) column of a unit Fx at the contact point
    x_centre: np.ndarray  # (..., 8) column of a unit Fx at the wheel centre (inboard drive/brake)
    y_col: np.ndarray  # (..., 8) column of a unit Fy at the contact point
    mag_per_axis: np.ndarray  # (...) actuator force per unit damper-axis force (rocker ratio, or 1)
    mag_per_torque: np.ndarray  # (...) actuator force per unit ARB torque on the rocker (0 if direct)
    lca_torque: np.ndarray  # (...) 1 where the ARB torque acts on the LCA (direct-acting), else 0


def corner_system(k: CornerConstants, lut: LookupTable, geo: np.ndarray) -> CornerSystem:
    """Build the statics of every corner for table fields `geo` (..., 4, F)."""
    fld = lut.field
    s1, s2, s3, t = fld(geo, "s1"), fld(geo, "s2"), fld(geo, "s3"), fld(geo, "t")
    wc, cp, att = fld(geo, "wheel_centre"), fld(geo, "contact"), fld(geo, "attach")
    pi, p1 = fld(geo, "pushrod_inner"), fld(geo, "p1")
    # Rocker moment balance: tau_d F_axis + M_arb = tau_p F_push (pushrod cars).
    e21 = _unit(p1 - k.p2)
    e_pio = _unit(att - pi)
    tau_d = (k.n_rocker * _cross(p1 - k.rocker_a, e21)).sum(-1)
    tau_p = (k.n_rocker * _cross(pi - k.rocker_a, e_pio)).sum(-1)
    tau_p = np.where(np.abs(tau_p) < 1e-9, 1e-9, tau_p)
    direction = np.where(k.pushrod[:, None], e_pio, e21)
    shape = geo.shape[:-1]
    A = np.zeros(shape + (8, 8))
    e_t = _unit(s2 - t)
    eye = np.eye(3)
    A[..., 0:3, 0:3] = eye
    A[..., 0:3, 3:6] = eye
    A[..., 0:3, 6] = e_t
    A[..., 2, 7] = 1.0
    A[..., 3:6, 0:3] = _cross_matrix(s1 - wc)
    A[..., 3:6, 3:6] = _cross_matrix(s3 - wc)
    A[..., 3:6, 6] = _cross(s2 - wc, e_t)
    r_cp = cp - wc
    A[..., 3:6, 7] = _cross(r_cp, np.broadcast_to([0.0, 0.0, 1.0], r_cp.shape))
    A[..., 6, 0:3] = -_cross(np.broadcast_to(k.n_uca, s1.shape), s1 - k.u1)
    A[..., 7, 3:6] = -_cross(np.broadcast_to(k.n_lca, s3.shape), s3 - k.l1)
    w_lca, w_uca, w_up = k.attach[:, 0], k.attach[:, 1], k.attach[:, 2]
    b = np.zeros(shape + (8,))
    b[..., 0:3] = -w_up[:, None] * direction
    b[..., 3:6] = -w_up[:, None] * _cross(att - wc, direction)
    b[..., 6] = -w_uca * (k.n_uca * _cross(att - k.u1, direction)).sum(-1)
    b[..., 7] = -w_lca * (k.n_lca * _cross(att - k.l1, direction)).sum(-1)

    def column(force: np.ndarray, r: np.ndarray | None) -> np.ndarray:
        col = np.zeros(shape + (8,))
        col[..., 0:3] = force
        if r is not None:
            col[..., 3:6] = _cross(r, force)
        return col

    ex = np.broadcast_to([1.0, 0.0, 0.0], r_cp.shape)
    ey = np.broadcast_to([0.0, 1.0, 0.0], r_cp.shape)
    ones = np.ones(shape)
    return CornerSystem(A, b, column(ex, r_cp), column(ex, None), column(ey, r_cp),
                        np.where(k.pushrod, tau_d / tau_p, ones), np.where(k.pushrod, 1.0 / tau_p, 0.0),
                        np.where(k.pushrod, 0.0, ones))


@dataclass(frozen=True)
class CornerLoads:
    fz: np.ndarray  # (N,4) N, clamped >= 0
    fz_raw: np.ndarray  # (N,4) unclamped solution (negative = the statics says "lifted")
    ball_joint_uca: np.ndarray  # (N,4,3) force of the UCA on the upright
    ball_joint_lca: np.ndarray  # (N,4,3)
    tie_rod: np.ndarray  # (N,4) compression +
    actuator: np.ndarray  # (N,4) pushrod force (or damper-axis force when direct-acting)


def solve_corners(sys: CornerSystem, f_axis: np.ndarray, arb_torque: np.ndarray, c_x: np.ndarray,
                  c_y: np.ndarray, fx_at_contact: np.ndarray, m_u: np.ndarray,
                  f_unsprung: np.ndarray) -> CornerLoads:
    """Full 8x8 solve (every link force), e.g. for the round-trip test and the simulator.

    f_axis: damper-axis force (N,4), compression +; arb_torque on each carrier about its own
    axis (N,4); c_x, c_y: Fx/Fz, Fy/Fz in the vehicle frame; fx_at_contact: bool (N,4), False =
    Fx reacted at the wheel centre; f_unsprung: specific force a_u - g of each upright (N,4,3).
    """
    mag = sys.mag_per_axis * f_axis + sys.mag_per_torque * arb_torque
    xcol = np.where(fx_at_contact[..., None], sys.x_contact, sys.x_centre)
    A = sys.A0.copy()
    A[..., :, 7] += c_x[..., None] * xcol + c_y[..., None] * sys.y_col
    b = mag[..., None] * sys.b_act
    b[..., 0:3] += m_u[:, None] * f_unsprung
    b[..., 7] -= sys.lca_torque * arb_torque
    z = np.linalg.solve(A, b[..., None])[..., 0]
    return CornerLoads(np.maximum(z[..., 7], 0.0), z[..., 7], z[..., 0:3], z[..., 3:6], z[..., 6], mag)


# Influence coefficients: with l solving A0^T l = e_7, l^T A0 = e_7^T, so l kills the seven link
# unknowns and F_z = l.b / (1 + c_x l.X + c_y l.Y) exactly. l depends on geometry alone, so it
# is tabulated beside the hard points and the live loop does a few multiply-adds per corner.
INFLUENCE_FIELDS = ("l_fx", "l_fy", "l_fz", "g_axis", "g_torque", "l_x_contact", "l_x_centre", "l_y")


def influence_coefficients(sys: CornerSystem) -> np.ndarray:
    """(..., 8) in INFLUENCE_FIELDS order: F_z = (m_u l_F.f_u + g_axis F_axis + g_torque M_arb)
    / (1 + c_x l_x + c_y l_y)."""
    e7 = np.zeros(sys.A0.shape[:-1])
    e7[..., 7] = 1.0
    lam = np.linalg.solve(np.swapaxes(sys.A0, -1, -2), e7[..., None])[..., 0]
    g_act = (lam * sys.b_act).sum(-1)
    return np.concatenate([
        lam[..., 0:3],
        (g_act * sys.mag_per_axis)[..., None],
        (g_act * sys.mag_per_torque - sys.lca_torque * lam[..., 7])[..., None],
        (lam * sys.x_contact).sum(-1, keepdims=True),
        (lam * sys.x_centre).sum(-1, keepdims=True),
        (lam * sys.y_col).sum(-1, keepdims=True),
    ], -1)


@dataclass(frozen=True)
class SensorState:
    """One estimator input per row, SI, vehicle frame (ISO 8855)."""

    x_d: np.ndarray  # (N,4) damper travel, compression +
    v_d: np.ndarray  # (N,4) damper velocity, compression +
    x_a: np.ndarray  # (N,) rack travel, + left
    accel: np.ndarray  # (N,3) chassis specific force a - g (IMU; z reads +9.81 at rest)
    yaw_rate: np.ndarray  # (N,) rad/s
    speed: np.ndarray  # (N,) m/s
    upright_accel_z: np.ndarray | None = None  # (N,4) upright specific force z, if fitted
    yaw_accel: np.ndarray | None = None  # (N,) rad/s^2, if available
    damper_accel: np.ndarray | None = None  # (N,4) d^2 x_d/dt^2 [m/s^2] (timebase, deriv 2), if computed

    @property
    def n(self) -> int:
        return self.x_d.shape[0]


class LinkageModel:
    """Vehicle + lookup table + the equilibrium: the physics-only wheel-load estimate."""

    def __init__(self, vehicle: Vehicle, lut: LookupTable, passes: int = 2):
        lut.check_vehicle(vehicle)
        self.vehicle, self.lut, self.passes = vehicle, lut, passes
        self.k = CornerConstants.from_vehicle(vehicle, lut)
        v = vehicle
        self.a = float(v.front.left.points["wheel_centre"][0] - v.cg[0])  # CG to front axle
        self.b = float(v.cg[0] - v.rear.left.points["wheel_centre"][0])  # CG to rear axle
        self.L = self.a + self.b
        self.arb = np.array([v.front.springs.arb_rate] * 2 + [v.rear.springs.arb_rate] * 2)
        self.m_u = self.k.unsprung_mass
        self.axis_force = forces.AxisForceModel([a.springs for a in (v.front, v.front, v.rear, v.rear)])
        self._axle_split = np.array([self.b / self.L, self.a / self.L])
        self._drag = 0.5 * v.aero.air_density * v.aero.cda
        # Peak slip angle at the mean static load: the clip for the linearised reference slip.
        self.alpha_peak = float(np.nan_to_num(forces.peak_lateral(v.tyre, v.total_mass * G / 4)[0], posinf=0.3))
        # Geometry-only influence coefficients on the table's own nodes, interpolated with it.
        nodes = np.moveaxis(lut.table, 0, -2)  # (nd, na, 4, F): corners on the batch's corner axis
        coef = np.moveaxis(influence_coefficients(corner_system(self.k, lut, nodes)), -2, 0)
        self.n_geo = lut.table.shape[-1]
        self.table = LookupTable(np.concatenate([lut.table, coef], -1), lut.xd_min, lut.xd_max,
                                 lut.xa_min, lut.xa_max, lut.vehicle_hash, lut.path)

    @property
    def sprung_cg(self) -> np.ndarray:
        """Sprung-mass CG [m]: the total CG without the unsprung masses at their design wheel centres."""
        v = self.vehicle
        wc = np.stack([c.points["wheel_centre"] for c in v.corners])
        return (v.total_mass * v.cg - (self.m_u[:, None] * wc).sum(0)) / v.sprung_mass

    def geometry(self, x_d: np.ndarray, x_a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Interpolated hard points + influence coefficients (N,4,F), and the in-range mask."""
        return self.table.interpolate(x_d, x_a)

    def coefficient(self, geo: np.ndarray, name: str) -> np.ndarray:
        i = self.n_geo + INFLUENCE_FIELDS.index(name)
        return geo[..., i]

    # -- force elements -----------------------------------------------------------------
    def damper_axis_force(self, x_d: np.ndarray, v_d: np.ndarray) -> np.ndarray:
        """Spring + damper + bump stop on each damper axis (N,4), compression +."""
        return self.axis_force(x_d, v_d)

    def arb_torque(self, geo: np.ndarray) -> np.ndarray:
        """Bar torque on each carrier about its own axis, from the L-R twist (N,4)."""
        phi = self.lut.field(geo, "carrier_angle") * self.k.carrier_sign  # compression +
        twist = phi - phi[:, [1, 0, 3, 2]]
        return -self.arb * twist * self.k.carrier_sign

    # -- tyre force shares (Fx, Fy tied to Fz) ------------------------------------------
    def axle_forces(self, s: SensorState) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Tyre force totals the measured accelerations demand (independent of Fz):
        (Fy per axle (N,2), Fx total (N,), front share of Fx (N,) or None, Fx-at-contact mask (N,4))."""
        v, m = self.vehicle, self.vehicle.total_mass
        fy_tot = m * s.accel[:, 1]
        if s.yaw_accel is None:
            fy_axle = fy_tot[:, None] * self._axle_split
        else:
            iz = v.sprung_inertia[2] * s.yaw_accel
            fy_axle = np.stack([(fy_tot * self.b + iz) / self.L, (fy_tot * self.a - iz) / self.L], -1)
        fx_tot = m * s.accel[:, 0] + self._drag * s.speed**2
        braking = fx_tot < 0
        at_contact = np.where(braking[:, None], self.k.brakes_outboard, ~self.k.drive_inboard)
        return fy_axle, fx_tot, braking, at_contact

    def tyre_force_shares(self, totals: tuple, fz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(c_x, c_y) = (Fx/Fz, Fy/Fz) per wheel: axle totals split by the Magic Formula at Fz."""
        v = self.vehicle
        fy_axle, fx_tot, braking, _ = totals
        fz_ax = np.maximum(fz, 1.0).reshape(-1, 2, 2)
        fz_axle = fz_ax.sum(-1)
        # Both wheels of an axle share the slip angle (same x; Ackermann neglected): a
        # linearised reference slip, then Fy_i proportional to Fy0(alpha_ref, Fz_i). The
        # weights vanish only where Fy_axle does, and then so does every share.
        w = forces.axle_lateral_weights(v.tyre, fy_axle, fz_ax, self.alpha_peak)
        wsum = w.sum(-1)
        c_y = (fy_axle / np.where(wsum == 0.0, 1.0, wsum))[..., None] * w / fz_ax
        # Longitudinal: braking by the bias, driving on the driven axles; within an axle by
        # load, so both wheels of an axle carry the same Fx/Fz.
        if v.front.driven and v.rear.driven:
            drive_front = fz_axle[:, 0] / fz_axle.sum(-1)
        else:
            drive_front = 1.0 if v.front.driven else 0.0
        front_share = np.where(braking, v.brake_bias_front, drive_front)
        c_x = np.stack([fx_tot * front_share, fx_tot * (1 - front_share)], -1) / fz_axle
        # A near-lifted wheel would get an absurd force/load ratio; no tyre exceeds mu ~ 3.
        c_x = np.minimum(np.maximum(np.repeat(c_x, 2, axis=1), -3.0), 3.0)
        return c_x, np.minimum(np.maximum(c_y.reshape(-1, 4), -3.0), 3.0)

    def unsprung_specific_force(self, s: SensorState) -> np.ndarray:
        """a_u - g for each upright (N,4,3): the upright accelerometer's z where fitted, else the
        chassis IMU's plus the wheel's own bounce relative to the body where the damper
        acceleration is known, z_u'' ~ (dz_w/dx_d) x_d'' (docs/physics.md "Unsprung inertia
        without upright accelerometers"; the body's pitch/roll acceleration at the corner and
        d(motion ratio)/dx_d x_d'^2 are left out)."""
        f = np.repeat(s.accel[:, None, :], 4, axis=1)
        if s.damper_accel is not None:
            f[..., 2] += self.k.wheel_per_damper * s.damper_accel
        if s.upright_accel_z is not None:
            f[..., 2] = np.where(np.isfinite(s.upright_accel_z), s.upright_accel_z, f[..., 2])
        return f

    # -- the estimate ------------------------------------------------------------------
    def fz(self, s: SensorState, geo: np.ndarray | None = None) -> np.ndarray:
        """Physics-only Fz (N,4) >= 0 by the influence coefficients (the fast path)."""
        return self.fz_details(s, geo)["fz"]

    def fz_details(self, s: SensorState, geo: np.ndarray | None = None,
                   clamp: bool = True) -> dict[str, np.ndarray]:
        """Fz and the intermediate physics (damper force, geometry) the learned model also uses.

        clamp=False keeps the statics' negative Fz (a wheel the springs would lift) for solvers."""
        if geo is None:
            geo, _ = self.geometry(s.x_d, s.x_a)
        cf = self.coefficient
        f_axis = self.damper_axis_force(s.x_d, s.v_d)
        arb = self.arb_torque(geo)
        f_u = self.unsprung_specific_force(s)
        lf = geo[..., self.n_geo:self.n_geo + 3]
        num = self.m_u * (lf * f_u).sum(-1) + cf(geo, "g_axis") * f_axis + cf(geo, "g_torque") * arb
        lo = 0.0 if clamp else -np.inf
        fz = np.maximum(num, lo)
        totals = self.axle_forces(s)
        lx = np.where(totals[3], cf(geo, "l_x_contact"), cf(geo, "l_x_centre"))
        ly = cf(geo, "l_y")
        for _ in range(self.passes):
            c_x, c_y = self.tyre_force_shares(totals, fz)
            den = 1.0 + c_x * lx + c_y * ly
            fz = np.maximum(num / np.where(np.abs(den) < 1e-3, 1e-3, den), lo)
        return {"fz": fz, "f_axis": f_axis, "arb_torque": arb, "fz_vertical": num, "geo": geo}

    def solve(self, s: SensorState) -> CornerLoads:
        """Every link force by the full 8x8 solve, at the tyre shares of the fast path's Fz."""
        geo, _ = self.geometry(s.x_d, s.x_a)
        fz = self.fz(s, geo)
        totals = self.axle_forces(s)
        c_x, c_y = self.tyre_force_shares(totals, fz)
        at_contact = totals[3]
        sys = corner_system(self.k, self.lut, geo[..., :self.n_geo])
        return solve_corners(sys, self.damper_axis_force(s.x_d, s.v_d), self.arb_torque(geo), c_x, c_y,
                             at_contact, self.m_u, self.unsprung_specific_force(s))

    # -- statics of the whole car ------------------------------------------------------
    def static_state(self, speed: float = 0.0, iters: int = 30) -> tuple[np.ndarray, np.ndarray]:
        """Damper travel and Fz of the car at rest (or rolling straight at `speed`) on flat ground."""
        return self.steady_state(speed=speed, iters=iters)

    def steady_state(self, speed: float = 0.0, accel_x: float = 0.0, accel_y: float = 0.0,
                     iters: int = 40, rack: float = 0.0,
                     tyre_stiffness: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Quasi-static x_d and Fz under steady accelerations on flat ground (no dampers moving).

        Unknowns: the four x_d. Equations: the whole car's vertical force and its pitch and
        roll moment balances about the ground (d'Alembert forces -m a at the CG, downforce at
        the centre of pressure, drag at its height), plus coplanarity of the four contact
        points (the body is rigid). Each corner's Fz comes from its own linkage statics.
        `rack` holds the steering at x_a (caster / kingpin jacking moves load diagonally).
        `tyre_stiffness` [N/m]: the road under each wheel is its contact point pressed down by
        Fz / k_t, so the tyres take their share of the roll (None: rigid tyres, the estimator's
        own convention, which only ever sees damper travel).
        """
        v = self.vehicle
        m, h = v.total_mass, float(v.cg[2])
        q = 0.5 * v.aero.air_density * speed**2
        df, drag = q * v.aero.cla, q * v.aero.cda
        x = np.zeros(4)

        def state(xd: np.ndarray) -> SensorState:
            n = xd.shape[0]
            return SensorState(xd, np.zeros_like(xd), np.full(n, rack), np.tile([accel_x, accel_y, G], (n, 1)),
                               np.zeros(n), np.full(n, speed))

        def residual(xd: np.ndarray) -> np.ndarray:
            s = state(xd)
            geo, _ = self.geometry(xd, s.x_a)
            fz = self.fz_details(s, geo, clamp=False)["fz"]
            cp = self.lut.field(geo, "contact")
            road = cp[..., 2] + (0.0 if tyre_stiffness is None else fz / tyre_stiffness)
            r0 = fz.sum(-1) - m * G - df
            r1 = (fz * cp[..., 0]).sum(-1) - (m * G * v.cg[0] + df * v.aero.cop_x - m * accel_x * h
                                               - drag * v.aero.cop_z)
            r2 = (fz * cp[..., 1]).sum(-1) - (m * G * v.cg[1] - m * accel_y * h)
            pts = np.stack([cp[..., 0], cp[..., 1], road, np.ones_like(road)], -1)
            r3 = np.linalg.det(pts) / 1e-2  # coplanarity volume, scaled to ~N
            return np.stack([r0, r1 * 10, r2 * 10, r3 * 1e3], -1)

        hstep = 1e-6
        for _ in range(iters):
            r = residual(x[None])[0]
            if np.max(np.abs(r)) < 1e-8:
                break
            X = x[None] + np.concatenate([hstep * np.eye(4), -hstep * np.eye(4)])
            R = residual(X)
            J = (R[:4] - R[4:]).T / (2 * hstep)
            x = x - np.clip(np.linalg.solve(J, r), -0.01, 0.01)
        return x, self.fz(state(x[None]))[0]
