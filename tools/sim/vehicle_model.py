"""14-DOF full-vehicle model, batched over B segments of one vehicle.

Degrees of freedom (per segment): sprung body x, y, z, roll, pitch (small angles), yaw (full);
four unsprung corners in their generalized coordinate q = x_d (damper travel, compression +);
four wheel spins. Plus first-order internal states that make the simulator richer than the
estimator: damper-force lag (hysteresis), tyre relaxation (transient slip), steering actuator.

The suspension is not re-derived here: every corner uses `fsae_wheelload`'s lookup table and
the influence coefficients of its statics. The estimator's per-corner statics

    F_z (1 + c_x l_x + c_y l_y) = m_u l_F . f_u + g_axis F_axis + g_torque M_arb

read, with f_u = a_u - g and a_u = a_body(wc) + J_wc q'' (J_wc = d wheel_centre / d x_d), as the
corner's equation of motion in q (virtual work):

    m_u (l_F . J_wc) q'' = F_z + l_x F_x + l_y F_y - m_u l_F.(a_body(wc) - g) - g_axis F_axis - g_torque M_arb

and the body sees, from each corner, F_tyre + m_u (g - a_u) with the moment
(cp - cg) x F_tyre + (wc - cg) x m_u (g - a_u) + Mz. Body and corner accelerations are coupled
and solved together: one (B, 10, 10) linear solve per step. See docs/simulator.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from fsae_wheelload.physics import forces
from fsae_wheelload.physics.equilibrium import INFLUENCE_FIELDS, LinkageModel
from fsae_wheelload.physics.lut import FIELDS, LookupTable, build_lut
from fsae_wheelload.physics.vehicle import G, Vehicle

_LUT_CACHE: dict[str, tuple[LinkageModel, LookupTable]] = {}


@dataclass
class SimConfig:
    """Numerical and 'richer than the estimator' parameters (defaults documented in docs/simulator.md)."""

    rate_hz: float = 2000.0
    damper_lag_s: float = 0.004  # first-order lag of the damper (velocity) force: hysteresis
    damper_friction_n: float | None = None  # Coulomb friction on the damper axis (None: 40 N FS, 60 N cars)
    friction_v_eps: float = 0.004  # m/s, tanh smoothing of the friction
    arb_compliance: float = 0.85  # effective / nominal bar rate (drop links, bar mounts)
    relax_lat_r: float = 0.6  # lateral relaxation length / loaded radius
    relax_long_r: float = 0.4  # longitudinal relaxation length / loaded radius
    compliance_steer_rad_per_n: float | None = None  # toe change per N lateral force (bushings)
    topout_rate_n_per_m: float = 2.0e6  # droop stop on the damper axis at the table edge
    topout_margin_m: float = 0.001
    driver_rate_hz: float = 200.0
    power_w: float | None = None  # drive power limit (None: 80 kW FS, 110 W/kg cars)
    record_rate_hz: float | None = None  # None: record at the internal rate

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz


# Fields the integrator reads, in the reduced table's order (geometry, influence coefficients,
# and the x_d-derivatives of the wheel centre / contact point for the corner's inertia).
SIM_FIELDS = ("wc_x", "wc_y", "wc_z", "cp_x", "cp_y", "cp_z", "steer", "carrier_angle",
              "l_fx", "l_fy", "l_fz", "g_axis", "g_torque", "l_x_contact", "l_x_centre", "l_y",
              "jwc_x", "jwc_y", "jwc_z", "jcp_z", "camber")
SF = {n: i for i, n in enumerate(SIM_FIELDS)}


def linkage_for(vehicle: Vehicle) -> tuple[LinkageModel, LookupTable]:
    """LinkageModel + a reduced table of exactly the fields the integrator reads (SIM_FIELDS).

    The values are the package's own (hard-point table + influence coefficients of its statics);
    only d(wheel_centre)/dx_d and d(contact_z)/dx_d are added, by central differences over the
    table nodes. Interpolated with the package's `LookupTable.interpolate`.
    """
    key = vehicle.file_hash + str(vehicle.path)
    if key in _LUT_CACHE:
        return _LUT_CACHE[key]
    lut = build_lut(vehicle)
    lm = LinkageModel(vehicle, lut)
    tab = lm.table.table  # (4, nd, na, F): geometry fields then INFLUENCE_FIELDS
    nd = tab.shape[1]
    xd = np.linspace(lut.xd_min, lut.xd_max, nd, axis=-1)  # (4, nd)
    step = np.gradient(xd, axis=1)[:, :, None]

    def col(name: str) -> np.ndarray:
        if name in INFLUENCE_FIELDS:
            return tab[..., lm.n_geo + INFLUENCE_FIELDS.index(name)]
        return tab[..., FIELDS[name]][..., 0]

    cols = []
    for n in SIM_FIELDS:
        if n[:3] in ("wc_", "cp_"):
            base = "wheel_centre" if n.startswith("wc") else "contact"
            cols.append(tab[..., FIELDS[base]][..., "xyz".index(n[3])])
        elif n[:4] in ("jwc_", "jcp_"):
            base = "wheel_centre" if n.startswith("jwc") else "contact"
            f = tab[..., FIELDS[base]][..., "xyz".index(n[4])]
            cols.append(np.gradient(f, axis=1) / step)
        else:
            cols.append(col(n))
    red = LookupTable(np.stack(cols, -1), lut.xd_min, lut.xd_max, lut.xa_min, lut.xa_max,
                      lut.vehicle_hash, lut.path)
    _LUT_CACHE[key] = (lm, red)
    return lm, red


@dataclass
class DriverInputs:
    """Per-segment driver programme, arrays (B, ...) sampled at the driver rate or along the path."""

    path_xy: np.ndarray  # (B, NP, 2) path points, ds apart
    path_ds: float
    v_ref_s: np.ndarray  # (B, NP) target speed along the path
    v_ref_t: np.ndarray  # (B, NT) target speed in time (driver rate)
    steer_ol: np.ndarray  # (B, NT) open-loop road-wheel angle [rad]
    steer_noise: np.ndarray  # (B, NT) additive road-wheel angle noise [rad]
    closed_loop: np.ndarray  # (B,) bool: path-following steering, else open loop
    speed_by_time: np.ndarray  # (B,) bool: v_ref_t, else v_ref_s
    lookahead_s: np.ndarray  # (B,) pure-pursuit preview time
    steer_tau: np.ndarray  # (B,) steering actuator lag
    speed_kp: np.ndarray  # (B,) 1/s
    brake_max_g: np.ndarray  # (B,) driver braking limit [g]
    drive_max_g: np.ndarray  # (B,) driver drive limit [g] (wheelspin possible above grip)
    start_index: np.ndarray  # (B,) path index of the start
    v0: np.ndarray  # (B,) initial speed
    road_left: np.ndarray  # (B, NR) road height along the travelled distance, left track [m]
    road_right: np.ndarray  # (B, NR)
    road_ds: float


@dataclass
class StaticAsymmetry:
    """Per-segment static load asymmetry that the vehicle file (and so the estimator) does not know.

    cg_offset_y: (B,) lateral offset of the sprung CG [m], + left (driver seat, ballast, passengers).
    perch_offset: (B, 4) spring-perch offset on each damper axis [m], + = more preload: the
    corner-weight (cross-weight) error of a car that was not scaled after a setup change. The
    spring force is max(preload + k (x_d + perch_offset), 0) while the estimator assumes
    preload + k x_d: a real, unmodelled, per-run offset."""

    cg_offset_y: np.ndarray
    perch_offset: np.ndarray

    @classmethod
    def none(cls, batch: int) -> StaticAsymmetry:
        return cls(np.zeros(batch), np.zeros((batch, 4)))


def _interp_rows(table: np.ndarray, dx: float, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of each row of table (B, N) at x (B, k) on a grid 0, dx, 2dx...;
    returns (value, slope)."""
    n = table.shape[1]
    f = np.clip(x / dx, 0.0, n - 1.000001)
    i = f.astype(np.intp)
    w = f - i
    flat = table.reshape(-1)
    base = (np.arange(table.shape[0]) * n)[:, None] + i
    a, b = flat[base], flat[base + 1]
    return a + (b - a) * w, (b - a) / dx


class Simulator:
    """One vehicle; `run` integrates B segments at once."""

    def __init__(self, vehicle: Vehicle, config: SimConfig | None = None):
        self.v = v = vehicle
        self.cfg = cfg = config or SimConfig()
        self.lm, self.tab = linkage_for(vehicle)
        lm = self.lm
        self.mu = lm.m_u.copy()  # (4,)
        self.m = v.total_mass
        self.ms = v.sprung_mass
        self.cg = lm.sprung_cg
        self.Is = np.diag(v.sprung_inertia)
        self.R = np.array([c.loaded_radius for c in v.corners])
        self.Iw = np.array([a.unsprung_inertia[1] for a in (v.front, v.front, v.rear, v.rear)])
        self.kt, self.ct = v.tyre.vertical_stiffness, v.tyre.vertical_damping
        self.side = np.array([1.0, -1.0, 1.0, -1.0])
        fs = v.kind == "fs"
        self.friction = cfg.damper_friction_n if cfg.damper_friction_n is not None else (40.0 if fs else 60.0)
        self.cs = (cfg.compliance_steer_rad_per_n if cfg.compliance_steer_rad_per_n is not None
                   else np.deg2rad(0.05 if fs else 0.12) / 1000.0)
        self.power = cfg.power_w if cfg.power_w is not None else (80e3 if fs else 110.0 * v.total_mass)
        self.xd_lo = np.array([c.travel_min for c in v.corners])
        self.xd_hi = np.array([c.travel_max for c in v.corners])
        self.driven = lm.k.driven.astype(float)
        self.n_driven = self.driven.sum()
        self.drive_inboard = lm.k.drive_inboard.astype(float)
        self.brakes_inboard = (~lm.k.brakes_outboard).astype(float)
        bf = v.brake_bias_front
        self.brake_split = np.array([bf / 2, bf / 2, (1 - bf) / 2, (1 - bf) / 2])
        self.sig_lat = cfg.relax_lat_r * self.R
        self.sig_long = cfg.relax_long_r * self.R
        self.L = v.wheelbase
        self.x_rear = float(v.rear.left.points["wheel_centre"][0])
        # Rack -> road-wheel angle slope (front mean) at the design ride height, for the driver.
        g1, _ = self.tab.interpolate(np.zeros((1, 4)), np.array([1e-3]))
        g0, _ = self.tab.interpolate(np.zeros((1, 4)), np.array([-1e-3]))
        st = lambda g: g[0, :2, SF["steer"]].mean()
        self.steer_per_rack = float((st(g1) - st(g0)) / 2e-3)
        # Steering-wheel sign (ISO 8855: + = left turn) from d(road-wheel angle FL)/d(x_a): on the
        # catalog cars a positive rack (moving left) steers right, so SteerWheelAngle = -x_a / ratio.
        self.steer_sign = 1.0 if float(g1[0, 0, SF["steer"]] - g0[0, 0, SF["steer"]]) >= 0 else -1.0
        self.rack_per_steer_signed = self.steer_sign * v.rack_per_steer  # x_a / this = steering-wheel angle
        self.rack_max = 0.97 * v.rack_travel
        self.delta_max = abs(self.steer_per_rack) * self.rack_max
        self.df_coef = 0.5 * v.aero.air_density * v.aero.cla
        self.drag_coef = 0.5 * v.aero.air_density * v.aero.cda
        self.cop = np.array([v.aero.cop_x, 0.0, v.aero.cop_z]) - self.cg
        self.cla_pitch = v.aero.cla_pitch_sensitivity
        self.mu_peak = float(v.tyre.pdy1)
        kpk = forces.peak_longitudinal(v.tyre, v.total_mass * G / 4)[0]
        self.kappa_peak = float(np.clip(np.nan_to_num(kpk, posinf=0.15), 0.03, 0.3))

    # ------------------------------------------------------------------ initial state
    def initial_state(self, v0: float, road_l: float = 0.0, road_r: float = 0.0):
        """Body pose, damper travel and tyre loads of the car rolling straight at v0 (static solve)."""
        xd, fz = self.lm.static_state(float(v0))
        geo, _ = self.tab.interpolate(xd[None], np.zeros(1))
        cp = geo[0, :, SF["cp_x"]:SF["cp_z"] + 1]
        road = np.array([road_l, road_r, road_l, road_r])
        target = road - fz / self.kt
        # z_c + cp_z + phi (cp_y - c_y) - theta (cp_x - c_x) = target
        A = np.stack([np.ones(4), cp[:, 1] - self.cg[1], -(cp[:, 0] - self.cg[0])], -1)
        sol = np.linalg.lstsq(A, target - cp[:, 2], rcond=None)[0]
        return xd, fz, sol  # sol = (z_c, phi, theta)

    # ------------------------------------------------------------------ the integrator
    def run(self, drv: DriverInputs, duration: float, pre_roll: float = 1.0,
            record_fields: tuple[str, ...] | None = None,
            asymmetry: StaticAsymmetry | None = None) -> dict[str, np.ndarray]:
        """Integrate B segments for pre_roll + duration seconds; the recorded truth arrays (T, B, ...).

        One step = driver (at the driver rate) -> geometry -> tyre vertical -> tyre horizontal ->
        suspension force elements -> coupled body + corner solve -> record -> integrate; each
        sub-step is a method below with its equations. Every expression keeps the operation order of
        the reference formulas (docs/simulator.md), so results are bit-identical to the straightforward
        per-component code; the speed comes from fewer, larger numpy calls (x/y/z stacked on a leading
        axis) and the buffers preallocated in `_StepConstants`."""
        cfg = self.cfg
        B = drv.v0.shape[0]
        asym = asymmetry if asymmetry is not None else StaticAsymmetry.none(B)
        n_pre = round(pre_roll * cfg.rate_hz)
        n_rec = round(duration * cfg.rate_hz)
        n_drv = max(1, round(cfg.rate_hz / cfg.driver_rate_hz))
        rec_every = 1 if cfg.record_rate_hz is None else max(1, round(cfg.rate_hz / cfg.record_rate_hz))
        n_out = n_rec // rec_every
        out = _record_buffers(n_out, B)
        if record_fields is not None:
            out = {k: a for k, a in out.items() if k in record_fields}
        s = self._initial_batch_state(drv)
        c = _StepConstants(self, drv, asym)
        k_drv = 0
        for step in range(n_pre + n_rec):
            if step % n_drv == 0:  # driver: zero-order hold at the driver rate
                self._driver(s, drv, c, min(k_drv, c.nt_drv - 1))
                k_drv += 1
            s.x_a = s.x_a + (s.x_a_cmd - s.x_a) * c.dt_tau  # steering actuator: first-order lag
            geo = self._geometry(s, c)
            fz, z_road = self._tyre_vertical(s, geo, c)
            tyre = self._tyre_horizontal(s, geo, fz, c)
            susp = self._suspension(s, geo, tyre, c)
            body = self._body_solve(s, geo, tyre, susp, c)
            if step >= n_pre and (step - n_pre) % rec_every == 0:
                k = (step - n_pre) // rec_every
                if k < n_out:
                    _record(out, k, s, geo, fz, z_road, tyre, susp, body, c)
            self._integrate(s, fz, tyre, susp, body, c)
        return out

    def _initial_batch_state(self, drv: DriverInputs) -> _State:
        """Each segment rolling straight at its v0 from the static solve, on its path heading."""
        B = drv.v0.shape[0]
        R = self.R
        z = lambda *shape: np.zeros((B, *shape))
        pts = drv.path_xy
        bi = np.arange(B)
        i0 = drv.start_index
        i1 = np.minimum(i0 + 1, pts.shape[1] - 1)
        d = pts[bi, i1] - pts[bi, i0]
        psi = np.zeros(B)
        psi[:] = np.arctan2(d[:, 1], d[:, 0])
        u = drv.v0.astype(float).copy()
        xd, zc, phi, th = z(4), z(), z(), z()
        cache: dict[float, tuple] = {}
        for b in range(B):
            key = round(float(drv.v0[b]), 3)
            if key not in cache:
                cache[key] = self.initial_state(key)
            xd0, _, (z0, ph0, t0) = cache[key]
            xd[b] = xd0
            zc[b], phi[b], th[b] = z0, ph0, t0
        # Path start: CG on the path point, heading along it (roads are flat over the run-in).
        X, Y = z(), z()
        X[:] = pts[bi, i0, 0]
        Y[:] = pts[bi, i0, 1]
        i2 = np.minimum(i0 + 2, pts.shape[1] - 1)
        d2 = pts[bi, i2] - pts[bi, i1]
        kap0 = np.where(drv.closed_loop, (np.arctan2(d2[:, 1], d2[:, 0]) - psi[:]) / drv.path_ds, 0.0)
        kap0 = np.arctan2(np.sin(kap0 * drv.path_ds), np.cos(kap0 * drv.path_ds)) / drv.path_ds
        r = z()
        r[:] = u * kap0
        x_a = np.clip(self.L * kap0 / self.steer_per_rack, -self.rack_max, self.rack_max)
        return _State(
            X=X, Y=Y, psi=psi, u=u, vy=z(), r=r, zc=zc, phi=phi, th=th, zd=z(), p=z(), q=z(),
            xd=xd, vd=z(4), omega=(u[:, None] / R).copy(), f_lag=z(4), a_l=z(4), k_l=z(4), fy_prev=z(4),
            wdot=z(4), s_trav=np.full(B, 20.0), x_a=x_a, x_a_cmd=x_a.copy(),
            idx=drv.start_index.astype(np.intp).copy(), e_int=z(), v_int=z(),
            t_drive=z(4), t_brake=z(4), t_inb_d=z(4), t_inb_b=z(4))

    def _driver(self, s: _State, drv: DriverInputs, c: _StepConstants, kk: int) -> None:
        """Pure-pursuit steering from the rear axle with an integral term on the lateral error, and a PI
        speed controller on a previewed target with drag feed-forward, limited by a friction circle,
        the power, traction control and ABS. Sets the rack command and the wheel torques."""
        m, L, pts, NP, bi = self.m, self.L, drv.path_xy, c.NP, c.bi
        spd = np.maximum(s.u, 0.5)
        cpsi, spsi = np.cos(s.psi), np.sin(s.psi)
        # rear-axle reference point for pure pursuit
        xr = s.X + cpsi * c.x_rear_cg
        yr = s.Y + spsi * c.x_rear_cg
        cand = np.minimum(np.maximum(s.idx[:, None] + c.win, 0), NP - 1)
        pc = pts[c.bcol, cand]
        ex_all = pc[..., 0] - xr[:, None]
        ey_all = pc[..., 1] - yr[:, None]
        j = np.argmin(ex_all * ex_all + ey_all * ey_all, 1)
        s.idx = cand[bi, j]
        look = np.maximum(drv.lookahead_s * spd, 2.5 * L)
        it = np.minimum(np.maximum(s.idx + (look / drv.path_ds).astype(np.intp), 0), NP - 1)
        pt = pts[bi, it]
        tx, ty = pt[:, 0] - xr, pt[:, 1] - yr
        lx = cpsi * tx + spsi * ty
        ly = -spsi * tx + cpsi * ty
        ld2 = np.maximum(lx * lx + ly * ly, 1e-6)
        d_pp = np.arctan(2.0 * L * ly / ld2)
        # lateral error at the rear axle (left +) for the integral (understeer) term
        ex, ey = ex_all[bi, j], ey_all[bi, j]
        e_lat = spsi * ex - cpsi * ey
        s.e_int = np.minimum(np.maximum(s.e_int + e_lat / c.drv_rate, -2.0), 2.0)
        d_cl = d_pp - 0.03 * s.e_int
        delta = np.where(drv.closed_loop, d_cl, drv.steer_ol[:, kk]) + drv.steer_noise[:, kk]
        s.x_a_cmd = np.minimum(np.maximum(delta / self.steer_per_rack, -self.rack_max), self.rack_max)
        # speed: PI on a previewed target + drag feed-forward
        ipv = np.minimum(np.maximum(s.idx + (0.6 * spd / drv.path_ds).astype(np.intp), 0), NP - 1)
        v_ref = np.where(drv.speed_by_time, drv.v_ref_t[:, kk], drv.v_ref_s[bi, ipv])
        ev = v_ref - s.u
        s.v_int = np.minimum(np.maximum(s.v_int + ev / c.drv_rate, -3.0), 3.0)
        f_cmd = m * drv.speed_kp * (ev + 0.3 * s.v_int) + self.drag_coef * s.u * s.u
        # friction-circle driver: less throttle/brake the more lateral grip is in use
        use = np.abs(s.u * s.r) / (self.mu_peak * G)
        circ = np.maximum(1.0 - (use / 0.8) ** 2, 0.0) + 0.02
        f_cmd = np.minimum(np.maximum(f_cmd, -drv.brake_max_g * m * G * circ),
                           np.minimum(drv.drive_max_g * m * G * circ, self.power / spd))
        # traction control / ABS: cut the wheel torque beyond 1.3x the peak slip ratio
        kp_ = self.kappa_peak
        tc = np.minimum(np.maximum(1.0 - 3.0 * (s.k_l - kp_) / kp_, 0.0), 1.0)
        abs_ = np.minimum(np.maximum(1.0 - 3.0 * (-s.k_l - 1.3 * kp_) / kp_, 0.0), 1.0)
        s.t_drive = (np.maximum(f_cmd, 0.0) / self.n_driven)[:, None] * self.driven * self.R * tc
        s.t_brake = np.maximum(-f_cmd, 0.0)[:, None] * self.brake_split * self.R * abs_
        s.t_inb_d = s.t_drive * self.drive_inboard
        s.t_inb_b = s.t_brake * self.brakes_inboard

    def _geometry(self, s: _State, c: _StepConstants) -> _Geometry:
        """The package's table (reduced to SIM_FIELDS) bilinear in (x_d, x_a); arms about the sprung CG."""
        geo, in_range = self.tab.interpolate(s.xd, s.x_a)
        gT = geo.transpose(2, 0, 1).copy()  # (F, B, 4): one contiguous row per field
        rw = gT[_WC] - c.cg3  # wheel centre - CG
        rc = gT[_CP] - c.cg3  # contact point - CG
        return _Geometry(gT, in_range, rw, rc, steer=gT[SF["steer"]] + self.cs * s.fy_prev,
                         lf=gT[_LF], J=gT[_JWC], P=s.p[:, None], Qr=s.q[:, None], Rr=s.r[:, None])

    def _tyre_vertical(self, s: _State, g: _Geometry, c: _StepConstants) -> tuple[np.ndarray, np.ndarray]:
        """Point-follower tyre on the road under the contact point (docs/simulator.md, tyre):
        Fz = max(k_t d + c_t (z_road' - h_cp'), 0) where d = z_road - h_cp > 0, else 0, with
        h_cp = z_c + cp_z + phi (cp_y - c_y) - theta (cp_x - c_x). Returns (Fz, z_road)."""
        gT, rc = g.gT, g.rc
        cpx, cpz = gT[SF["cp_x"]], gT[SF["cp_z"]]
        fr_ = (s.s_trav[:, None] + cpx) / c.road_ds
        np.nan_to_num(fr_, copy=False)  # a segment that lost control (NaN state) must not crash its batch
        np.maximum(fr_, 0.0, out=fr_)
        np.minimum(fr_, c.road_top, out=fr_)
        ir = fr_.astype(np.intp)
        wr = fr_ - ir
        ir += c.road_base
        ra = c.road_flat[ir]
        rd = c.road_flat[ir + 1] - ra
        z_road = ra + rd * wr
        dz_road = rd / c.road_ds * s.u[:, None]
        PH, TH = s.phi[:, None], s.th[:, None]
        h_cp = s.zc[:, None] + cpz + PH * rc[1] - TH * rc[0]
        hd_cp = s.zd[:, None] + g.P * rc[1] - g.Qr * rc[0] + gT[SF["jcp_z"]] * s.vd
        defl = z_road - h_cp
        fz = np.where(defl > 0.0, np.maximum(self.kt * defl + self.ct * (dz_road - hd_cp), 0.0), 0.0)
        return fz, z_road

    def _tyre_horizontal(self, s: _State, g: _Geometry, fz: np.ndarray, c: _StepConstants) -> _TyreForces:
        """Wheel-centre velocity v + w x r_wc + J_wc q' -> slips (the package's slip_angle on the
        relaxed state) -> Magic Formula at Fz -> forces in the heading frame, then in the body frame
        F_b = F_h - att x F_h with att = (phi, theta, 0) (the same small-angle rotation as gravity)."""
        rwx, rwy, rwz = g.rw
        jx, jy = g.J[0], g.J[1]
        P, Qr, Rr = g.P, g.Qr, g.Rr
        vxw = s.u[:, None] + Qr * rwz - Rr * rwy + jx * s.vd
        vyw = s.vy[:, None] + Rr * rwx - P * rwz + jy * s.vd
        cs, sn = np.cos(g.steer), np.sin(g.steer)
        vx_h = cs * vxw + sn * vyw  # along the wheel heading
        veff = np.maximum(np.abs(vx_h), forces.V_MIN)
        alpha_k = forces.slip_angle(g.steer, vxw, vyw)
        fxw, fyw, mz = forces.magic_formula(self.v.tyre, s.k_l, s.a_l, fz)
        fx_h = cs * fxw - sn * fyw
        fy_h = sn * fxw + cs * fyw
        s.fy_prev = fyw
        # body frame: att x F_h = (theta fz, -phi fz, phi fy - theta fx)
        PH, TH = s.phi[:, None], s.th[:, None]
        Fb = c.Fb
        np.subtract(fx_h, TH * fz, out=Fb[0])
        np.add(fy_h, PH * fz, out=Fb[1])
        np.subtract(fz + TH * fx_h, PH * fy_h, out=Fb[2])
        return _TyreForces(fxw, mz, fx_h, fy_h, Fb, vx_h, veff, alpha_k)

    def _suspension(self, s: _State, g: _Geometry, t: _TyreForces, c: _StepConstants) -> _Suspension:
        """Damper-axis force from the package's AxisForceModel parts: spring (with the perch offset of
        StaticAsymmetry) + bump stop + the damper part through a first-order lag (hysteresis) + tanh
        Coulomb friction + the droop/bump stops at the table edge; ARB torque from the L-R carrier
        twist; and the corner's generalised force
        Q = F_z + l_x F_x + l_y F_y - g_axis F_axis - g_torque M_arb (inboard torques at the centre)."""
        gT = g.gT
        f_spr, damper, f_bs = self.lm.axis_force.parts(s.xd, s.vd)
        f_spr = np.maximum(f_spr + c.perch_force, 0.0)  # spring perch offset (StaticAsymmetry)
        f_static = f_spr + f_bs  # = the axis force at v = 0 (damper exactly 0 there)
        f_damp = (f_spr + damper + f_bs) - f_static
        s.f_lag = s.f_lag + (f_damp - s.f_lag) * c.lag_a
        f_axis = (f_static + s.f_lag + c.fric * np.tanh(s.vd / c.veps)
                  + c.ktop * (np.maximum(s.xd - c.xd_stop_hi, 0.0) - np.maximum(c.xd_stop - s.xd, 0.0)))
        phi_c = gT[SF["carrier_angle"]] * c.csign
        m_arb = c.neg_arb * (phi_c - phi_c[:, _OPPOSITE]) * c.csign
        lxc, lxw = gT[SF["l_x_contact"]], gT[SF["l_x_centre"]]
        th_om = np.tanh(s.omega / 0.5)
        t_inb = s.t_inb_d - s.t_inb_b * th_om
        fbx, fby, fbz = t.Fb
        Qg = (fbz + lxc * fbx - (lxc - lxw) * t_inb / self.R + gT[SF["l_y"]] * fby
              - gT[SF["g_axis"]] * f_axis - gT[SF["g_torque"]] * m_arb)
        return _Suspension(f_axis, Qg, th_om)

    def _body_solve(self, s: _State, g: _Geometry, t: _TyreForces, sp: _Suspension, c: _StepConstants) -> _Body:
        """Body (a, alpha) and corner q'' together, one (B, 10, 10) solve M x = f:
        rows 0-2  m a + sum m_u (alpha x r_wc + J q'')            = sum F_tyre + m_u g_c + m_s g - aero
        rows 3-5  I_s alpha + sum m_u r_wc x (a + alpha x r + J q'') = sum moments - w x I_s w - wheel spin
        rows 6-9  m_u l_F.(a + alpha x r_wc) + m_u (l_F.J) q''      = Q + m_u l_F.g_c (the corner statics
                  as its equation of motion, virtual work), g_c = gravity - centripetal at the wheel centre."""
        A, Af, rhs_v, Gc = c.A, c.Af, c.rhs_v, c.Gc
        mu, ms = self.mu, self.ms
        rw, rc, J, lf = g.rw, g.rc, g.J, g.lf
        rwx, rwy, rwz = rw
        P, Qr, Rr = g.P, g.Qr, g.Rr
        p, q, r, th, phi, u = s.p, s.q, s.r, s.th, s.phi, s.u
        gbx, gby = G * th, -G * phi
        # centripetal acceleration of each wheel centre: w x (w x r)
        wrx = Qr * rwz - Rr * rwy
        wry = Rr * rwx - P * rwz
        wrz = P * rwy - Qr * rwx
        np.subtract(gbx[:, None], Qr * wrz - Rr * wry, out=Gc[0])  # g_body - centripetal
        np.subtract(gby[:, None], Rr * wrx - P * wrz, out=Gc[1])
        np.subtract(-G, P * wry - Qr * wrx, out=Gc[2])
        mr = mu * rw
        s3 = mr.sum(-1)
        sx, sy, sz = s3
        # rows 0-2: m a + sum mu (alpha x r) + sum mu J q'' ; alpha x r = -[r]x alpha = [s]x^T alpha
        A[:, 0, 4], A[:, 0, 5] = sz, -sy
        A[:, 1, 3], A[:, 1, 5] = -sz, sx
        A[:, 2, 3], A[:, 2, 4] = sy, -sx
        # rows 3-5, cols 0-2: sum r x mu a = [s]x a = -(block above) (antisymmetric: A symmetric)
        A[:, 3:6, 0:3] = -A[:, 0:3, 3:6]
        # rows 3-5: I_s alpha + sum mu r x (a + alpha x r + J q'')
        sxx, syy, szz, sxy, sxz, syz = (mr[_M6A] * rw[_M6B]).sum(-1)
        A[:, 3, 3], A[:, 4, 4], A[:, 5, 5] = c.Ixx + syy + szz, c.Iyy + sxx + szz, c.Izz + sxx + syy
        A[:, 3, 4] = A[:, 4, 3] = -sxy
        A[:, 3, 5] = A[:, 5, 3] = -sxz
        A[:, 4, 5] = A[:, 5, 4] = -syz
        A[:, 0:3, 6:] = (mu * J).transpose(1, 0, 2)
        A[:, 3:6, 6:] = (mr[_R1] * J[_R2] - mr[_R2] * J[_R1]).transpose(1, 0, 2)
        # rows 6-9: corner equations (estimator statics as equations of motion)
        ml = mu * lf
        A[:, 6:, 0:3] = ml.transpose(1, 2, 0)
        A[:, 6:, 3:6] = (rw[_R1] * ml[_R2] - rw[_R2] * ml[_R1]).transpose(1, 2, 0)
        lj = lf * J
        Af[:, c.diag_c] = mu * (lj[0] + lj[1] + lj[2])
        # aero (body frame): downforce with pitch sensitivity, drag
        q_dyn = u * u
        df = self.df_coef * q_dyn * np.maximum(1.0 + self.cla_pitch * th, 0.0)
        drag = self.drag_coef * q_dyn
        # external forces on the body (+ corner reactions): rhs
        Fb = t.Fb
        U = mu * Gc
        fs3 = Fb.sum(-1)
        us3 = U.sum(-1)
        rhs_v[:, 0] = fs3[0] + us3[0] + ms * gbx - drag
        rhs_v[:, 1] = fs3[1] + us3[1] + ms * gby
        rhs_v[:, 2] = fs3[2] + us3[2] - ms * G - df
        mom = rc[_R1] * Fb[_R2] - rc[_R2] * Fb[_R1]
        mom += rw[_R1] * U[_R2]
        mom -= rw[_R2] * U[_R1]
        mom[2] += t.mz
        mx, my, mzz = mom.sum(-1)
        mx = mx + c.copy_ * (-df)
        my = my + c.copz * (-drag) - c.copx * (-df)
        # gyroscopic: - w x I w
        Ixx, Iyy, Izz = c.Ixx, c.Iyy, c.Izz
        rhs_v[:, 3] = mx - (q * Izz * r - r * Iyy * q)
        # wheel-spin reaction: the body supplies -d(I_w omega)/dt about y (previous step's omega')
        rhs_v[:, 4] = my - (r * Ixx * p - p * Izz * r) - (self.Iw * s.wdot).sum(1)
        rhs_v[:, 5] = mzz - (p * Iyy * q - q * Ixx * p)
        mg = ml * Gc
        rhs_v[:, 6:] = sp.Qg + (mg[0] + mg[1] + mg[2])
        acc = np.linalg.solve(A, c.rhs)[..., 0]
        return _Body(acc, gbx, gby, wrx, wry)

    def _integrate(self, s: _State, fz: np.ndarray, t: _TyreForces, sp: _Suspension, b: _Body,
                   c: _StepConstants) -> None:
        """Symplectic Euler: velocities (body-frame kinematics with the small-angle gravity terms),
        wheel spin (drive, brake as a tanh friction torque, Fx R, rolling resistance), then positions
        and the damper travel (clipped to the table); tyre relaxation by its exact exponential step
        (relaxation lengths sigma: d alpha/ds = (alpha_k - alpha) / sigma) with the new wheel spin."""
        dt, acc = c.dt, b.acc
        ax, ay, az = acc[:, 0], acc[:, 1], acc[:, 2]
        u0 = s.u
        s.u = u0 + dt * (ax + s.th * az + s.vy * s.r)
        s.vy = s.vy + dt * (ay - s.phi * az - s.u * s.r)
        s.zd = s.zd + dt * (az - s.th * ax + s.phi * ay)
        s.p = s.p + dt * acc[:, 3]
        s.q = s.q + dt * acc[:, 4]
        s.r = s.r + dt * acc[:, 5]
        s.vd = s.vd + dt * acc[:, 6:]
        # wheel spin: brake as friction torque (tanh), rolling resistance as a moment
        m_rr = -forces.rolling_resistance_force(self.v.tyre, fz, t.vx_h) * self.R  # its moment about the axle
        s.wdot = (s.t_drive - s.t_brake * sp.th_om - t.fxw * self.R - m_rr) / self.Iw
        s.omega = s.omega + dt * s.wdot
        # positions
        cpsi, spsi = np.cos(s.psi), np.sin(s.psi)
        s.X = s.X + dt * (cpsi * s.u - spsi * s.vy)
        s.Y = s.Y + dt * (spsi * s.u + cpsi * s.vy)
        s.psi = s.psi + dt * s.r
        s.zc = s.zc + dt * s.zd
        s.phi = s.phi + dt * s.p
        s.th = s.th + dt * s.q
        s.xd = np.minimum(np.maximum(s.xd + dt * s.vd, self.xd_lo), self.xd_hi)
        s.s_trav = s.s_trav + dt * s.u
        # tyre relaxation (exact exponential step), with the new wheel spin
        kappa_k = forces.slip_ratio(s.omega, self.R, t.vx_h)
        vdt = -t.veff * dt
        ea = np.exp(vdt / self.sig_lat)
        ek = np.exp(vdt / self.sig_long)
        s.a_l = t.alpha_k + (s.a_l - t.alpha_k) * ea
        s.k_l = kappa_k + (s.k_l - kappa_k) * ek


# ---------------------------------------------------------------------- the step's data
_WC = slice(SF["wc_x"], SF["wc_z"] + 1)
_CP = slice(SF["cp_x"], SF["cp_z"] + 1)
_LF = slice(SF["l_fx"], SF["l_fz"] + 1)
_JWC = slice(SF["jwc_x"], SF["jwc_z"] + 1)
_OPPOSITE = [1, 0, 3, 2]  # the other wheel of the axle
_R1, _R2 = [1, 2, 0], [2, 0, 1]  # cyclic component shifts: (a x b)_i = a_R1 b_R2 - a_R2 b_R1
_M6A, _M6B = [0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]  # second moments xx yy zz xy xz yz


@dataclass(slots=True)
class _State:
    """The integrator's state, arrays over the batch B ((B,) body, (B, 4) per corner)."""

    X: np.ndarray
    Y: np.ndarray
    psi: np.ndarray
    u: np.ndarray
    vy: np.ndarray
    r: np.ndarray
    zc: np.ndarray
    phi: np.ndarray
    th: np.ndarray
    zd: np.ndarray
    p: np.ndarray
    q: np.ndarray
    xd: np.ndarray
    vd: np.ndarray
    omega: np.ndarray
    f_lag: np.ndarray  # lagged damper (velocity) force
    a_l: np.ndarray  # relaxed slip angle
    k_l: np.ndarray  # relaxed slip ratio
    fy_prev: np.ndarray  # last lateral tyre force (compliance steer)
    wdot: np.ndarray  # last wheel-spin acceleration (its reaction on the body)
    s_trav: np.ndarray  # distance along the road profile
    x_a: np.ndarray
    x_a_cmd: np.ndarray
    idx: np.ndarray  # driver's nearest path index
    e_int: np.ndarray
    v_int: np.ndarray
    t_drive: np.ndarray
    t_brake: np.ndarray
    t_inb_d: np.ndarray  # inboard drive torque (reacted by the chassis, not the upright)
    t_inb_b: np.ndarray  # inboard brake torque


class _StepConstants:
    """What the step needs that does not change during a run, and its preallocated buffers."""

    def __init__(self, sim: Simulator, drv: DriverInputs, asym: StaticAsymmetry):
        cfg, lm = sim.cfg, sim.lm
        B = drv.v0.shape[0]
        self.dt = cfg.dt
        self.bi = np.arange(B)
        self.bcol = self.bi[:, None]
        self.NP = drv.path_xy.shape[1]
        self.nt_drv = drv.v_ref_t.shape[1]
        self.win = np.arange(-4, 40)
        self.drv_rate = cfg.driver_rate_hz
        self.dt_tau = cfg.dt / drv.steer_tau
        self.x_rear_cg = sim.x_rear - sim.cg[0]
        self.A = np.zeros((B, 10, 10))
        self.A[:, 0:3, 0:3] = sim.m * np.eye(3)
        self.Af = self.A.reshape(B, 100)
        self.diag_c = (6 + np.arange(4)) * 11  # flat indices of the corner diagonal
        self.rhs = np.zeros((B, 10, 1))
        self.rhs_v = self.rhs[:, :, 0]
        self.Fb = np.empty((3, B, 4))  # body-frame tyre forces
        self.Gc = np.empty((3, B, 4))  # gravity - centripetal at the wheel centres
        self.lag_a = 1.0 - np.exp(-cfg.dt / cfg.damper_lag_s)
        self.neg_arb = -(lm.arb * cfg.arb_compliance)
        self.csign = lm.k.carrier_sign
        self.fric = sim.friction
        self.veps = cfg.friction_v_eps
        self.ktop = cfg.topout_rate_n_per_m
        self.xd_stop = sim.xd_lo + cfg.topout_margin_m
        self.xd_stop_hi = sim.xd_hi - cfg.topout_margin_m
        # sprung CG per segment (lateral offset): every moment arm is taken about it
        self.cg3 = (sim.cg[:, None] + np.stack([np.zeros(B), asym.cg_offset_y, np.zeros(B)]))[:, :, None]
        self.Ixx, self.Iyy, self.Izz = np.diag(sim.Is)
        self.copx, copy_, self.copz = sim.cop
        self.copy_ = copy_ - asym.cg_offset_y  # (B,): centre of pressure relative to each segment's CG
        self.perch_force = asym.perch_offset * lm.axis_force.rate  # (B, 4) corner-weight error
        # road under the contact points: both tracks in one table, row per (segment, side)
        assert drv.road_left.shape == drv.road_right.shape
        NR = drv.road_left.shape[1]
        self.road_flat = np.stack([drv.road_left, drv.road_right], 1).reshape(-1)
        self.road_base = (2 * self.bi[:, None] + np.array([0, 1, 0, 1])) * NR
        self.road_ds = drv.road_ds
        self.road_top = NR - 1.000001


class _Geometry(NamedTuple):
    gT: np.ndarray  # (F, B, 4) table fields (SIM_FIELDS order)
    in_range: np.ndarray
    rw: np.ndarray  # (3, B, 4) wheel centre - CG
    rc: np.ndarray  # (3, B, 4) contact point - CG
    steer: np.ndarray  # road-wheel angle incl. compliance steer
    lf: np.ndarray  # (3, B, 4) influence coefficients of the upright's inertial force
    J: np.ndarray  # (3, B, 4) d wheel_centre / d x_d
    P: np.ndarray  # body rates as (B, 1) columns
    Qr: np.ndarray
    Rr: np.ndarray


class _TyreForces(NamedTuple):
    fxw: np.ndarray  # wheel-frame Fx
    mz: np.ndarray
    fx_h: np.ndarray  # heading frame
    fy_h: np.ndarray
    Fb: np.ndarray  # (3, B, 4) body frame
    vx_h: np.ndarray  # wheel-centre speed along the heading
    veff: np.ndarray  # max(|vx_h|, V_MIN)
    alpha_k: np.ndarray  # kinematic slip angle (the relaxation target)


class _Suspension(NamedTuple):
    f_axis: np.ndarray
    Qg: np.ndarray
    th_om: np.ndarray


class _Body(NamedTuple):
    acc: np.ndarray  # (B, 10): a (3), alpha (3), q'' (4)
    gbx: np.ndarray  # gravity in the body frame (small angles)
    gby: np.ndarray
    wrx: np.ndarray  # w x r_wc
    wry: np.ndarray


def _record_buffers(n_out: int, B: int) -> dict[str, np.ndarray]:
    z = lambda *shape, dtype=np.float32: np.zeros((n_out, B, *shape), dtype)
    return {
        "x_d": z(4), "v_d": z(4), "x_a": z(), "fz": z(4), "fx": z(4), "fy": z(4), "accel": z(3), "gyro": z(3),
        "speed": z(), "wheel_speed": z(4), "upright_accel_z": z(4), "roll": z(), "pitch": z(), "heave": z(),
        "pos": z(3), "vel": z(2), "slip_angle": z(4), "slip_ratio": z(4), "f_axis": z(4), "road": z(4),
        "steer": z(4), "drive_torque": z(4), "brake_torque": z(4), "in_range": z(dtype=bool),
    }


def _record(out: dict[str, np.ndarray], k: int, s: _State, g: _Geometry, fz: np.ndarray, z_road: np.ndarray,
            t: _TyreForces, sp: _Suspension, b: _Body, c: _StepConstants) -> None:
    """Row k of the truth arrays: forces consistent with the state at this step (before integrating).
    The IMU reads the specific force a - g (z +9.81 at rest); an upright accelerometer the wheel
    centre's: a + alpha x r + w x (w x r) + J q'' - g (its z component)."""
    vals = {
        "x_d": s.xd, "v_d": s.vd, "in_range": g.in_range.all(-1), "x_a": s.x_a, "fz": fz, "fx": t.fx_h,
        "fy": t.fy_h, "wheel_speed": s.omega, "roll": s.phi, "pitch": s.th, "heave": s.zc, "slip_angle": s.a_l,
        "slip_ratio": s.k_l, "f_axis": sp.f_axis, "road": z_road, "steer": g.steer,
        "drive_torque": s.t_drive, "brake_torque": s.t_brake,
    }
    acc = b.acc
    ax, ay, az = acc[:, 0], acc[:, 1], acc[:, 2]
    for kname, arr in out.items():
        if kname in vals:
            arr[k] = vals[kname]
        elif kname == "speed":
            arr[k] = np.hypot(s.u, s.vy)
        elif kname == "accel":
            arr[k, :, 0], arr[k, :, 1], arr[k, :, 2] = ax - b.gbx, ay - b.gby, az + G
        elif kname == "gyro":
            arr[k, :, 0], arr[k, :, 1], arr[k, :, 2] = s.p, s.q, s.r
        elif kname == "pos":
            arr[k, :, 0], arr[k, :, 1], arr[k, :, 2] = s.X, s.Y, s.psi
        elif kname == "vel":
            arr[k, :, 0], arr[k, :, 1] = s.u, s.vy
        elif kname == "upright_accel_z":
            al0, al1 = acc[:, 3:4], acc[:, 4:5]
            rwx, rwy = g.rw[0], g.rw[1]
            arr[k] = (az[:, None] + al0 * rwy - al1 * rwx + (g.P * b.wry - g.Qr * b.wrx) + g.J[2] * acc[:, 6:]
                      + G)
