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
        cfg, v = self.cfg, self.v
        dt = cfg.dt
        B = drv.v0.shape[0]
        asym = asymmetry if asymmetry is not None else StaticAsymmetry.none(B)
        n_pre = round(pre_roll * cfg.rate_hz)
        n_rec = round(duration * cfg.rate_hz)
        n_tot = n_pre + n_rec
        n_drv = max(1, round(cfg.rate_hz / cfg.driver_rate_hz))
        tab, lm = self.tab, self.lm
        mu, cg, Is, R, Iw = self.mu, self.cg, self.Is, self.R, self.Iw
        kt, ct = self.kt, self.ct
        m = self.m
        tyre = v.tyre

        # ---- state
        X = np.zeros(B)
        Y = np.zeros(B)
        psi = np.zeros(B)
        pts = drv.path_xy
        bi = np.arange(B)
        i0 = drv.start_index
        i1 = np.minimum(i0 + 1, pts.shape[1] - 1)
        d = pts[bi, i1] - pts[bi, i0]
        psi[:] = np.arctan2(d[:, 1], d[:, 0])
        u = drv.v0.astype(float).copy()
        vy = np.zeros(B)
        r = np.zeros(B)
        zc = np.zeros(B)
        phi = np.zeros(B)
        th = np.zeros(B)
        zd = np.zeros(B)
        p = np.zeros(B)
        q = np.zeros(B)
        xd = np.zeros((B, 4))
        vd = np.zeros((B, 4))
        omega = (u[:, None] / R).copy()
        f_lag = np.zeros((B, 4))
        a_l = np.zeros((B, 4))  # relaxed slip angle
        k_l = np.zeros((B, 4))  # relaxed slip ratio
        fy_prev = np.zeros((B, 4))
        wdot = np.zeros((B, 4))
        s_trav = np.full(B, 20.0)  # distance along the road profile (20 m run-in)
        cache: dict[float, tuple] = {}
        for b in range(B):
            key = round(float(drv.v0[b]), 3)
            if key not in cache:
                cache[key] = self.initial_state(key)
            xd0, _, (z0, ph0, t0) = cache[key]
            xd[b] = xd0
            zc[b], phi[b], th[b] = z0, ph0, t0
        # Path start: CG on the path point, heading along it (roads are flat over the run-in).
        X[:] = pts[bi, i0, 0]
        Y[:] = pts[bi, i0, 1]
        i2 = np.minimum(i0 + 2, pts.shape[1] - 1)
        d2 = pts[bi, i2] - pts[bi, i1]
        kap0 = np.where(drv.closed_loop, (np.arctan2(d2[:, 1], d2[:, 0]) - psi[:]) / drv.path_ds, 0.0)
        kap0 = np.arctan2(np.sin(kap0 * drv.path_ds), np.cos(kap0 * drv.path_ds)) / drv.path_ds
        r[:] = u * kap0
        x_a = np.clip(self.L * kap0 / self.steer_per_rack, -self.rack_max, self.rack_max)
        x_a_cmd = x_a.copy()
        idx = drv.start_index.astype(np.intp).copy()
        e_int = np.zeros(B)
        v_int = np.zeros(B)
        t_drive = np.zeros((B, 4))
        t_brake = np.zeros((B, 4))
        k_drv = 0
        nt_drv = drv.v_ref_t.shape[1]
        NP = pts.shape[1]
        win = np.arange(-4, 40)

        # ---- recording
        rec_every = 1 if cfg.record_rate_hz is None else max(1, round(cfg.rate_hz / cfg.record_rate_hz))
        n_out = n_rec // rec_every
        out = {
            "x_d": np.zeros((n_out, B, 4), np.float32), "v_d": np.zeros((n_out, B, 4), np.float32),
            "x_a": np.zeros((n_out, B), np.float32), "fz": np.zeros((n_out, B, 4), np.float32),
            "fx": np.zeros((n_out, B, 4), np.float32), "fy": np.zeros((n_out, B, 4), np.float32),
            "accel": np.zeros((n_out, B, 3), np.float32), "gyro": np.zeros((n_out, B, 3), np.float32),
            "speed": np.zeros((n_out, B), np.float32), "wheel_speed": np.zeros((n_out, B, 4), np.float32),
            "upright_accel_z": np.zeros((n_out, B, 4), np.float32),
            "roll": np.zeros((n_out, B), np.float32), "pitch": np.zeros((n_out, B), np.float32),
            "heave": np.zeros((n_out, B), np.float32),
            "pos": np.zeros((n_out, B, 3), np.float32), "vel": np.zeros((n_out, B, 2), np.float32),
            "slip_angle": np.zeros((n_out, B, 4), np.float32), "slip_ratio": np.zeros((n_out, B, 4), np.float32),
            "f_axis": np.zeros((n_out, B, 4), np.float32), "road": np.zeros((n_out, B, 4), np.float32),
            "steer": np.zeros((n_out, B, 4), np.float32), "drive_torque": np.zeros((n_out, B, 4), np.float32),
            "brake_torque": np.zeros((n_out, B, 4), np.float32), "in_range": np.zeros((n_out, B), bool),
        }
        if record_fields is not None:
            out = {k: a for k, a in out.items() if k in record_fields}

        # ---- constants of the step, hoisted out of the loop. Every expression below keeps the
        # operation order of the reference formulas (docs/simulator.md), so results are bit-identical
        # to the straightforward per-component code; the speed comes from fewer, larger numpy calls
        # (x/y/z stacked on a leading axis) and preallocated buffers; the table lookup, damper-axis force and
        # Magic Formula are the package's own functions.
        A = np.zeros((B, 10, 10))
        A[:, 0:3, 0:3] = m * np.eye(3)
        Af = A.reshape(B, 100)
        diag_c = (6 + np.arange(4)) * 11  # flat indices of the corner diagonal
        rhs = np.zeros((B, 10, 1))
        rhs_v = rhs[:, :, 0]
        lag_a = 1.0 - np.exp(-dt / cfg.damper_lag_s)
        axis_parts = lm._axis_force.parts
        neg_arb = -(lm.arb * cfg.arb_compliance)
        csign = lm.k.carrier_sign
        fric = self.friction
        veps = cfg.friction_v_eps
        ktop = cfg.topout_rate_n_per_m
        xd_stop = self.xd_lo + cfg.topout_margin_m
        xd_stop_hi = self.xd_hi - cfg.topout_margin_m
        xd_lo, xd_hi = self.xd_lo, self.xd_hi
        rr = tyre.rolling_resistance
        cgx = cg[0]
        # sprung CG per segment (lateral offset): every moment arm below is taken about it
        cg3 = (cg[:, None] + np.stack([np.zeros(B), asym.cg_offset_y, np.zeros(B)]))[:, :, None]
        Ixx, Iyy, Izz = np.diag(Is)
        copx, copy_, copz = self.cop
        copy_ = copy_ - asym.cg_offset_y  # (B,): centre of pressure relative to each segment's CG
        perch_force = asym.perch_offset * lm._axis_force.rate  # (B, 4) corner-weight error
        opp = [1, 0, 3, 2]
        R1, R2 = [1, 2, 0], [2, 0, 1]  # cyclic component shifts: (a x b)_i = a_R1 b_R2 - a_R2 b_R1
        M6a, M6b = [0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]  # second moments xx yy zz xy xz yz
        ms, df_coef, drag_coef, cla_pitch = self.ms, self.df_coef, self.drag_coef, self.cla_pitch
        cs_steer, sig_lat, sig_long = self.cs, self.sig_lat, self.sig_long
        x_rear_cg = self.x_rear - cgx
        L, rack_max, steer_per_rack = self.L, self.rack_max, self.steer_per_rack
        mu_peak_g, power, n_driven, driven = self.mu_peak * G, self.power, self.n_driven, self.driven
        brake_split, drive_inboard, brakes_inboard = self.brake_split, self.drive_inboard, self.brakes_inboard
        kp_ = self.kappa_peak
        drv_rate = cfg.driver_rate_hz
        dt_tau = dt / drv.steer_tau
        V_MIN, V_RR = forces.V_MIN, forces.V_RR
        solve = np.linalg._umath_linalg.solve
        magic_formula = forces.magic_formula
        # road under the contact points: both tracks in one table, row per (segment, side)
        assert drv.road_left.shape == drv.road_right.shape
        NR = drv.road_left.shape[1]
        road_flat = np.stack([drv.road_left, drv.road_right], 1).reshape(-1)
        road_base = (2 * bi[:, None] + np.array([0, 1, 0, 1])) * NR
        road_ds = drv.road_ds
        road_top = NR - 1.000001
        # body-frame external force / moment buffers
        Fb = np.empty((3, B, 4))
        Gc = np.empty((3, B, 4))
        bcol = bi[:, None]

        for step in range(n_tot):
            # ================= driver (zero-order hold at the driver rate)
            if step % n_drv == 0:
                kk = min(k_drv, nt_drv - 1)
                k_drv += 1
                spd = np.maximum(u, 0.5)
                cpsi, spsi = np.cos(psi), np.sin(psi)
                # rear-axle reference point for pure pursuit
                xr = X + cpsi * x_rear_cg
                yr = Y + spsi * x_rear_cg
                cand = np.minimum(np.maximum(idx[:, None] + win, 0), NP - 1)
                pc = pts[bcol, cand]
                ex_all = pc[..., 0] - xr[:, None]
                ey_all = pc[..., 1] - yr[:, None]
                j = np.argmin(ex_all * ex_all + ey_all * ey_all, 1)
                idx = cand[bi, j]
                look = np.maximum(drv.lookahead_s * spd, 2.5 * L)
                it = np.minimum(np.maximum(idx + (look / drv.path_ds).astype(np.intp), 0), NP - 1)
                pt = pts[bi, it]
                tx, ty = pt[:, 0] - xr, pt[:, 1] - yr
                lx = cpsi * tx + spsi * ty
                ly = -spsi * tx + cpsi * ty
                ld2 = np.maximum(lx * lx + ly * ly, 1e-6)
                d_pp = np.arctan(2.0 * L * ly / ld2)
                # lateral error at the rear axle (left +) for the integral (understeer) term
                ex, ey = ex_all[bi, j], ey_all[bi, j]
                e_lat = spsi * ex - cpsi * ey
                e_int = np.minimum(np.maximum(e_int + e_lat / drv_rate, -2.0), 2.0)
                d_cl = d_pp - 0.03 * e_int
                delta = np.where(drv.closed_loop, d_cl, drv.steer_ol[:, kk]) + drv.steer_noise[:, kk]
                x_a_cmd = np.minimum(np.maximum(delta / steer_per_rack, -rack_max), rack_max)
                # speed: PI on a previewed target + drag feed-forward
                ipv = np.minimum(np.maximum(idx + (0.6 * spd / drv.path_ds).astype(np.intp), 0), NP - 1)
                v_ref = np.where(drv.speed_by_time, drv.v_ref_t[:, kk], drv.v_ref_s[bi, ipv])
                ev = v_ref - u
                v_int = np.minimum(np.maximum(v_int + ev / drv_rate, -3.0), 3.0)
                f_cmd = m * drv.speed_kp * (ev + 0.3 * v_int) + drag_coef * u * u
                # friction-circle driver: less throttle/brake the more lateral grip is in use
                use = np.abs(u * r) / mu_peak_g
                circ = np.maximum(1.0 - (use / 0.8) ** 2, 0.0) + 0.02
                f_cmd = np.minimum(np.maximum(f_cmd, -drv.brake_max_g * m * G * circ),
                                   np.minimum(drv.drive_max_g * m * G * circ, power / spd))
                # traction control / ABS: cut the wheel torque beyond 1.3x the peak slip ratio
                tc = np.minimum(np.maximum(1.0 - 3.0 * (k_l - kp_) / kp_, 0.0), 1.0)
                abs_ = np.minimum(np.maximum(1.0 - 3.0 * (-k_l - 1.3 * kp_) / kp_, 0.0), 1.0)
                t_drive = (np.maximum(f_cmd, 0.0) / n_driven)[:, None] * driven * R * tc
                t_brake = np.maximum(-f_cmd, 0.0)[:, None] * brake_split * R * abs_
                t_inb_d = t_drive * drive_inboard
                t_inb_b = t_brake * brakes_inboard
            # steering actuator: first-order lag
            x_a = x_a + (x_a_cmd - x_a) * dt_tau

            # ================= geometry (package table, reduced fields): bilinear in (x_d, x_a)
            geo, in_range = tab.interpolate(xd, x_a)
            gT = geo.transpose(2, 0, 1).copy()  # (F, B, 4): one contiguous row per field
            rw = gT[0:3] - cg3  # wheel centre - CG
            rc = gT[3:6] - cg3  # contact point - CG
            rwx, rwy, rwz = rw
            rcx, rcy = rc[0], rc[1]
            cpx, cpz = gT[3], gT[5]
            steer = gT[6] + cs_steer * fy_prev
            lf = gT[8:11]
            J = gT[16:19]
            jx, jy, jz = J
            P, Qr, Rr = p[:, None], q[:, None], r[:, None]

            # ================= tyre vertical: road under the contact point
            fr_ = (s_trav[:, None] + cpx) / road_ds
            np.maximum(fr_, 0.0, out=fr_)
            np.minimum(fr_, road_top, out=fr_)
            ir = fr_.astype(np.intp)
            wr = fr_ - ir
            ir += road_base
            ra = road_flat[ir]
            rd = road_flat[ir + 1] - ra
            z_road = ra + rd * wr
            dz_road = rd / road_ds * u[:, None]
            PH, TH = phi[:, None], th[:, None]
            h_cp = zc[:, None] + cpz + PH * rcy - TH * rcx
            hd_cp = zd[:, None] + P * rcy - Qr * rcx + gT[19] * vd
            defl = z_road - h_cp
            fz = np.where(defl > 0.0, np.maximum(kt * defl + ct * (dz_road - hd_cp), 0.0), 0.0)

            # ================= tyre horizontal (heading frame, then body frame)
            vxw = u[:, None] + Qr * rwz - Rr * rwy + jx * vd
            vyw = vy[:, None] + Rr * rwx - P * rwz + jy * vd
            cs, sn = np.cos(steer), np.sin(steer)
            vx_h = cs * vxw + sn * vyw  # along the wheel heading
            veff = np.maximum(np.abs(vx_h), V_MIN)
            alpha_k = steer - np.arctan2(vyw, np.maximum(np.abs(vxw), V_MIN))
            fxw, fyw, mz = magic_formula(tyre, k_l, a_l, fz)
            fx_h = cs * fxw - sn * fyw
            fy_h = sn * fxw + cs * fyw
            fy_prev = fyw
            # body frame: F_b = F_h - att x F_h, att = (phi, theta, 0)
            # att x F_h = (theta fz, -phi fz, phi fy - theta fx): same rotation as gravity below
            np.subtract(fx_h, TH * fz, out=Fb[0])
            np.add(fy_h, PH * fz, out=Fb[1])
            np.subtract(fz + TH * fx_h, PH * fy_h, out=Fb[2])
            fbx, fby, fbz = Fb
            gbx, gby = G * th, -G * phi

            # ================= suspension force elements (the package's AxisForceModel)
            f_spr, damper, f_bs = axis_parts(xd, vd)
            f_spr = np.maximum(f_spr + perch_force, 0.0)  # spring perch offset (StaticAsymmetry)
            f_static = f_spr + f_bs  # = the axis force at v = 0 (damper exactly 0 there)
            f_damp = (f_spr + damper + f_bs) - f_static
            f_lag = f_lag + (f_damp - f_lag) * lag_a
            f_axis = (f_static + f_lag + fric * np.tanh(vd / veps)
                      + ktop * (np.maximum(xd - xd_stop_hi, 0.0) - np.maximum(xd_stop - xd, 0.0)))
            phi_c = gT[7] * csign
            m_arb = neg_arb * (phi_c - phi_c[:, opp]) * csign
            lxc, lxw = gT[13], gT[14]
            th_om = np.tanh(omega / 0.5)
            t_inb = t_inb_d - t_inb_b * th_om
            Qg = (fbz + lxc * fbx - (lxc - lxw) * t_inb / R + gT[15] * fby
                  - gT[11] * f_axis - gT[12] * m_arb)

            # ================= coupled body + corner accelerations: (B,10,10) solve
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
            sxx, syy, szz, sxy, sxz, syz = (mr[M6a] * rw[M6b]).sum(-1)
            A[:, 3, 3], A[:, 4, 4], A[:, 5, 5] = Ixx + syy + szz, Iyy + sxx + szz, Izz + sxx + syy
            A[:, 3, 4] = A[:, 4, 3] = -sxy
            A[:, 3, 5] = A[:, 5, 3] = -sxz
            A[:, 4, 5] = A[:, 5, 4] = -syz
            A[:, 0:3, 6:] = (mu * J).transpose(1, 0, 2)
            A[:, 3:6, 6:] = (mr[R1] * J[R2] - mr[R2] * J[R1]).transpose(1, 0, 2)
            # rows 6-9: corner equations (estimator statics as equations of motion)
            ml = mu * lf
            A[:, 6:, 0:3] = ml.transpose(1, 2, 0)
            A[:, 6:, 3:6] = (rw[R1] * ml[R2] - rw[R2] * ml[R1]).transpose(1, 2, 0)
            lj = lf * J
            Af[:, diag_c] = mu * (lj[0] + lj[1] + lj[2])
            # aero (body frame): downforce with pitch sensitivity, drag
            q_dyn = u * u
            df = df_coef * q_dyn * np.maximum(1.0 + cla_pitch * th, 0.0)
            drag = drag_coef * q_dyn
            # external forces on the body (+ corner reactions): rhs
            U = mu * Gc
            fs3 = Fb.sum(-1)
            us3 = U.sum(-1)
            rhs_v[:, 0] = fs3[0] + us3[0] + ms * gbx - drag
            rhs_v[:, 1] = fs3[1] + us3[1] + ms * gby
            rhs_v[:, 2] = fs3[2] + us3[2] - ms * G - df
            mom = rc[R1] * Fb[R2] - rc[R2] * Fb[R1]
            mom += rw[R1] * U[R2]
            mom -= rw[R2] * U[R1]
            mom[2] += mz
            mx, my, mzz = mom.sum(-1)
            mx = mx + copy_ * (-df)
            my = my + copz * (-drag) - copx * (-df)
            # gyroscopic: - w x I w
            rhs_v[:, 3] = mx - (q * Izz * r - r * Iyy * q)
            # wheel-spin reaction: the body supplies -d(I_w omega)/dt about y (previous step's omega')
            rhs_v[:, 4] = my - (r * Ixx * p - p * Izz * r) - (Iw * wdot).sum(1)
            rhs_v[:, 5] = mzz - (p * Iyy * q - q * Ixx * p)
            mg = ml * Gc
            rhs_v[:, 6:] = Qg + (mg[0] + mg[1] + mg[2])
            acc = solve(A, rhs, signature="dd->d")[..., 0]
            ax, ay, az = acc[:, 0], acc[:, 1], acc[:, 2]
            qdd = acc[:, 6:]

            # ================= record (forces consistent with the state at this step)
            if step >= n_pre and (step - n_pre) % rec_every == 0:
                k = (step - n_pre) // rec_every
                if k < n_out:
                    vals = {
                        "x_d": xd, "v_d": vd, "in_range": in_range.all(-1), "x_a": x_a, "fz": fz, "fx": fx_h, "fy": fy_h,
                        "wheel_speed": omega,
                        "roll": phi, "pitch": th, "heave": zc, "slip_angle": a_l, "slip_ratio": k_l,
                        "f_axis": f_axis, "road": z_road, "steer": steer,
                        "drive_torque": t_drive, "brake_torque": t_brake,
                    }
                    for kname, arr in out.items():
                        if kname in vals:
                            arr[k] = vals[kname]
                        elif kname == "speed":
                            arr[k] = np.hypot(u, vy)
                        elif kname == "accel":
                            arr[k, :, 0], arr[k, :, 1], arr[k, :, 2] = ax - gbx, ay - gby, az + G
                        elif kname == "gyro":
                            arr[k, :, 0], arr[k, :, 1], arr[k, :, 2] = p, q, r
                        elif kname == "pos":
                            arr[k, :, 0], arr[k, :, 1], arr[k, :, 2] = X, Y, psi
                        elif kname == "vel":
                            arr[k, :, 0], arr[k, :, 1] = u, vy
                        elif kname == "upright_accel_z":
                            al0, al1 = acc[:, 3:4], acc[:, 4:5]
                            arr[k] = az[:, None] + al0 * rwy - al1 * rwx + (P * wry - Qr * wrx) + jz * qdd + G

            # ================= update velocities (symplectic Euler)
            u = u + dt * (ax + th * az + vy * r)
            vy = vy + dt * (ay - phi * az - u * r)
            zd = zd + dt * (az - th * ax + phi * ay)
            p = p + dt * acc[:, 3]
            q = q + dt * acc[:, 4]
            r = r + dt * acc[:, 5]
            vd = vd + dt * qdd
            # wheel spin: brake as friction torque (tanh), rolling resistance as a moment
            m_rr = rr * fz * R * np.tanh(vx_h / V_RR)
            wdot = (t_drive - t_brake * th_om - fxw * R - m_rr) / Iw
            omega = omega + dt * wdot
            # ================= update positions
            cpsi, spsi = np.cos(psi), np.sin(psi)
            X = X + dt * (cpsi * u - spsi * vy)
            Y = Y + dt * (spsi * u + cpsi * vy)
            psi = psi + dt * r
            zc = zc + dt * zd
            phi = phi + dt * p
            th = th + dt * q
            xd = np.minimum(np.maximum(xd + dt * vd, xd_lo), xd_hi)
            s_trav = s_trav + dt * u
            # ================= tyre relaxation (exact exponential step), with the new wheel spin
            kappa_k = (omega * R - vx_h) / veff
            vdt = -veff * dt
            ea = np.exp(vdt / sig_lat)
            ek = np.exp(vdt / sig_long)
            a_l = alpha_k + (a_l - alpha_k) * ea
            k_l = kappa_k + (k_l - kappa_k) * ek
        return out

