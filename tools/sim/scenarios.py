"""Scenario catalog and driver programmes: paths, target speeds, open-loop steering, roads.

Every scenario returns one `Programme` per segment (deterministic from the seed). The path-
following driver (pure pursuit + lateral-error integral) and the PI speed controller live in
the integrator (`model.Simulator.run`); here are their references. Geometry scales with the
vehicle: paths never ask for a radius below 1.6 x the kinematic minimum of its rack travel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fsae_wheelload.physics.vehicle import G

from .road import road_pair
from .vehicle_model import DriverInputs, Simulator, StaticAsymmetry

SCENARIOS = ("skidpad", "acceleration", "autocross", "endurance", "slalom", "double_lane_change",
             "step_steer", "sine_with_dwell", "braking_in_turn", "rough_road")
# Not in the dataset (its plan enumerates SCENARIOS): test scenarios for the runtime.
# standstill: parked, drive a lap of straight road, stop, parked again (self-calibration).
EXTRA_SCENARIOS = ("standstill",)
STYLES = ("smooth", "aggressive")
PATH_DS = 0.5
ROAD_DS = 0.05
FS_EVENTS = ("skidpad", "acceleration", "autocross", "endurance")


@dataclass
class Style:
    lat: float  # share of the friction limit the target speed uses in corners
    acc: float  # longitudinal accel of the speed profile [g]
    brk: float  # braking of the speed profile [g]
    lookahead: float  # pure-pursuit preview [s]
    steer_tau: float  # steering lag [s]
    kp: float  # speed loop gain [1/s]
    noise: float  # road-wheel angle noise [rad]
    drive_max: float  # traction request limit [g]
    brake_max: float  # braking request limit [g]


STYLE = {
    "smooth": Style(0.45, 0.2, 0.3, 1.0, 0.15, 1.0, 0.0015, 0.35, 0.5),
    "aggressive": Style(0.78, 0.8, 1.1, 0.55, 0.05, 3.0, 0.004, 1.6, 1.6),
}


@dataclass
class Programme:
    path: np.ndarray  # (N, 2)
    v_ref_s: np.ndarray  # (N,)
    v_ref_t: np.ndarray  # (NT,) at the driver rate, including the pre-roll
    steer_ol: np.ndarray  # (NT,)
    closed_loop: bool
    speed_by_time: bool
    v0: float
    start_index: int
    road_class: str | None
    road_scale: float
    kerbs: int
    bumps: int
    drive_cap: float = 10.0  # [g] cap on the drive request (open-loop manoeuvres coast-ish)


def path_from_curvature(kappa: np.ndarray, ds: float = PATH_DS, psi0: float = 0.0) -> np.ndarray:
    psi = psi0 + np.concatenate([[0.0], np.cumsum(kappa[:-1]) * ds])
    xy = np.zeros((kappa.size, 2))
    xy[1:, 0] = np.cumsum(np.cos(psi[:-1])) * ds
    xy[1:, 1] = np.cumsum(np.sin(psi[:-1])) * ds
    return xy


def curvature_of(xy: np.ndarray, ds: float = PATH_DS) -> np.ndarray:
    d1 = np.gradient(xy, ds, axis=0)
    d2 = np.gradient(d1, ds, axis=0)
    return (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.maximum(np.hypot(*d1.T) ** 3, 1e-9)


def resample(xy: np.ndarray, ds: float = PATH_DS) -> np.ndarray:
    seg = np.hypot(*np.diff(xy, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    si = np.arange(0.0, s[-1], ds)
    return np.stack([np.interp(si, s, xy[:, 0]), np.interp(si, s, xy[:, 1])], -1)


def speed_profile(kappa: np.ndarray, sim: Simulator, st: Style, v_max: float, ds: float = PATH_DS,
                  lat: float | None = None) -> np.ndarray:
    """Target speed from curvature (lateral limit, with downforce) + accel/brake passes."""
    mu = sim.mu_peak * (st.lat if lat is None else lat)
    c = 0.5 * sim.df_coef / sim.m  # count half the downforce: margin for load transfer
    k = np.abs(kappa) + 1e-9
    den = k - mu * c
    v = np.where(den > 0, np.sqrt(mu * G / np.maximum(den, 1e-12)), v_max)
    v = np.minimum(v, v_max)
    v = np.convolve(np.pad(v, 4, mode="edge"), np.ones(9) / 9, mode="valid")
    for i in range(1, v.size):
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * st.acc * G * ds))
    for i in range(v.size - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * st.brk * G * ds))
    return v


def _smooth_noise(rng: np.random.Generator, n: int, amp: float, rate: float, fc: float = 1.0) -> np.ndarray:
    w = rng.standard_normal(n + 400)
    a = np.exp(-2 * np.pi * fc / rate)
    y = np.zeros_like(w)
    for i in range(1, w.size):
        y[i] = a * y[i - 1] + (1 - a) * w[i]
    y = y[400:]
    return amp * y / max(y.std(), 1e-12)


def programme(sim: Simulator, scenario: str, style: str, seed: int, duration: float,
              pre_roll: float = 1.0) -> Programme:
    rng = np.random.default_rng(seed)
    st = STYLE[style]
    v = sim.v
    fs = v.kind == "fs"
    rate = sim.cfg.driver_rate_hz
    t_total = duration + pre_roll + 1.0
    nt = int(t_total * rate) + 2
    t = np.arange(nt) / rate - pre_roll  # recorded time (0 = first logged sample)
    r_min = 1.6 * sim.L / max(sim.delta_max, 1e-3)
    scale = max(1.0, r_min / 6.0)
    mu = sim.mu_peak
    agg = style == "aggressive"
    vmax = (30.0 if fs else 40.0) * rng.uniform(0.9, 1.0)
    steer_ol = np.zeros(nt)
    v_ref_t = np.zeros(nt)
    closed, by_time = True, False
    road_class, road_scale, kerbs, bumps = ("A", 0.05, 0, 0)  # smooth track
    start = 0

    def straight(length: float) -> np.ndarray:
        n = int(length / PATH_DS) + 1
        return np.stack([np.arange(n) * PATH_DS, np.zeros(n)], -1)

    def need(vv: float) -> float:
        return vv * t_total + 60.0

    if scenario == "skidpad":
        radius = (9.125 if fs else max(30.0, 1.3 * r_min)) * rng.uniform(1.0, 1.1)
        per = 2 * np.pi * radius
        laps = int(np.ceil(need(15.0 if fs else 25.0) / per)) + 1
        kap = np.concatenate([np.full(int(laps * per / PATH_DS), -1 / radius),
                              np.full(int(laps * per / PATH_DS), 1 / radius)])
        # figure eight: right-hand laps first (FS event), then left; start at a random lap phase
        path = path_from_curvature(kap)
        vs = speed_profile(kap, sim, st, vmax)
        vs[:] = vs[len(vs) // 4] * rng.uniform(0.95, 1.0)
        start = int(rng.uniform(0, 0.5) * per / PATH_DS) + int((laps - 2) * per / PATH_DS) * int(rng.random() < 0.5)
    elif scenario == "acceleration":
        path = straight(need(vmax))
        vs = np.full(len(path), vmax * 1.5)
        run = 75.0 * scale ** 0.5
        cyc = run + 60.0 * scale ** 0.5
        s = np.arange(len(path)) * PATH_DS
        ph = np.mod(s, cyc)
        vs[ph > run] = 3.0
        vs = speed_profile(np.zeros_like(vs), sim, st, vmax * 1.5) * 0 + vs
        for i in range(vs.size - 2, -1, -1):  # braking pass only: launch at full request
            vs[i] = min(vs[i], np.sqrt(vs[i + 1] ** 2 + 2 * st.brk * G * PATH_DS))
    elif scenario in ("autocross", "endurance"):
        if scenario == "endurance":  # closed cone track: r(theta) with a few harmonics, fixed layout
            lay = np.random.default_rng(1234)
            th = np.linspace(0, 2 * np.pi, 4000, endpoint=False)
            rr = 1.0 + sum(lay.uniform(0.05, 0.16) * np.sin(k * th + lay.uniform(0, 6.3)) for k in (2, 3, 5))
            base = 38.0 * scale
            xy = np.stack([base * rr * np.cos(th), base * rr * np.sin(th)], -1)
            lap = resample(np.vstack([xy, xy[:1]]))
            n_laps = int(np.ceil(need(vmax) / (len(lap) * PATH_DS))) + 1
            path = np.vstack([lap] * n_laps)
            start = int(rng.integers(0, len(lap)))
            kerbs = 3 if agg else 1
        else:  # autocross: random sequence of straights, arcs and hairpins
            kap = []
            while len(kap) * PATH_DS < need(vmax) + 200:
                kind = rng.choice(["straight", "arc", "hairpin", "chicane"], p=[0.3, 0.35, 0.1, 0.25])
                sgn = rng.choice([-1.0, 1.0])
                if kind == "straight":
                    kap += [0.0] * int(rng.uniform(10, 40) * scale / PATH_DS)
                elif kind == "arc":
                    rad = rng.uniform(8, 25) * scale
                    kap += [sgn / rad] * int(rad * rng.uniform(0.5, 1.6) / PATH_DS)
                elif kind == "hairpin":
                    rad = rng.uniform(6.5, 9) * scale
                    kap += [sgn / rad] * int(rad * np.pi / PATH_DS)
                else:
                    rad = rng.uniform(8, 14) * scale
                    n = int(rad * 0.7 / PATH_DS)
                    kap += [sgn / rad] * n + [-sgn / rad] * 2 * n + [sgn / rad] * n
            kap = np.convolve(np.array(kap), np.ones(8) / 8, mode="same")
            path = path_from_curvature(kap)
            kerbs = 2 if agg else 0
        vs = speed_profile(curvature_of(path), sim, st, vmax)
    elif scenario == "slalom":
        sp = (12.0 if fs else 18.0) * max(1.0, scale ** 0.5) * rng.uniform(0.95, 1.1)
        amp = (1.0 if fs else 1.2) * rng.uniform(0.9, 1.1)
        path = straight(need(25.0))
        x = path[:, 0]
        path[:, 1] = amp * np.sin(np.pi * np.clip(x - 40, 0, None) / sp) * np.clip((x - 40) / sp, 0, 1)
        vs = speed_profile(curvature_of(path), sim, st, vmax)
        vs[:] = np.min(vs[int(60 / PATH_DS):int(200 / PATH_DS)]) * np.ones_like(vs)
    elif scenario == "double_lane_change":
        vset = (18.0 if fs else 22.0) * (1.0 if agg else 0.75) * rng.uniform(0.95, 1.05)
        path = straight(need(vset))
        x = path[:, 0]
        y = np.zeros_like(x)
        period = 220.0
        ph = np.mod(x - 30, period)
        # ISO 3888-1: 15 m entry, 30 m offset transition, 25 m in the offset lane, 25 m back
        up = np.clip((ph - 15) / 30, 0, 1)
        dn = np.clip((ph - 70) / 25, 0, 1)
        y = 3.5 * (0.5 - 0.5 * np.cos(np.pi * up)) * (1 - (0.5 - 0.5 * np.cos(np.pi * dn)))
        path[:, 1] = np.where(x > 30, y, 0.0)
        vs = np.full(len(path), vset)
        road_class = "A"
        road_scale = 1.0
    elif scenario in ("step_steer", "sine_with_dwell"):
        vset = (15.0 if fs else 27.0) * rng.uniform(0.9, 1.1) if scenario == "step_steer" else \
            (17.0 if fs else 22.2) * rng.uniform(0.95, 1.05)
        path = straight(need(vset))
        vs = np.full(len(path), vset)
        closed, by_time = False, True
        v_ref_t[:] = vset
        ay03 = 0.3 * G
        d03 = sim.L * ay03 / vset ** 2 * 1.3  # ~0.3 g (with some understeer)
        if scenario == "step_steer":
            amp = (d03 * (1.8 * mu / 0.3) if agg else d03 * (0.35 * mu / 0.3)) * rng.uniform(0.9, 1.1)
            amp = min(amp, 0.95 * sim.delta_max)
            ramp = 0.12 if agg else 0.4
            prof = np.clip(t / ramp, 0, 1) * (t < 9) + 0.0
            step = lambda t0: np.clip((t - t0) / ramp, 0, 1)
            prof = step(1.0) - step(8.0) - step(11.0) + step(18.0)
            steer_ol = amp * prof * rng.choice([-1.0, 1.0])
        else:
            amp = min(d03 * (5.0 if agg else 1.5) * rng.uniform(0.9, 1.1), 0.95 * sim.delta_max)
            f = 0.7
            steer_ol = np.zeros(nt)
            for t0 in (1.0, 8.0, 15.0):
                tau = t - t0
                s1 = (tau >= 0) & (tau < 0.75 / f)
                steer_ol[s1] = amp * np.sin(2 * np.pi * f * tau[s1])
                s2 = (tau >= 0.75 / f) & (tau < 0.75 / f + 0.5)
                steer_ol[s2] = -amp
                tau3 = tau - 0.5
                s3 = (tau3 >= 0.75 / f) & (tau3 < 1.0 / f)
                steer_ol[s3] = amp * np.sin(2 * np.pi * f * tau3[s3])
            steer_ol *= rng.choice([-1.0, 1.0])
    elif scenario == "braking_in_turn":
        radius = (15.0 if fs else max(40.0, 1.5 * r_min)) * rng.uniform(0.95, 1.1)
        per = 2 * np.pi * radius
        laps = int(np.ceil(need(20.0) / per)) + 1
        path = path_from_curvature(np.full(int(laps * per / PATH_DS), rng.choice([-1.0, 1.0]) / radius))
        a_lat = (0.55 if agg else 0.35) * mu
        vset = np.sqrt(a_lat * G * radius)
        vs = np.full(len(path), vset)
        by_time = True
        brk = (0.5 if agg else 0.25) * mu * G
        v_ref_t[:] = vset
        for t0 in (2.0, 9.0, 16.0):
            tau = t - t0
            drop = np.clip(tau, 0, 1.5) * brk
            rec = np.clip(tau - 3.0, 0, None) * 0.15 * G
            v_ref_t = np.where((tau >= 0) & (tau < 7), np.maximum(vset - drop + rec, 0.4 * vset).clip(None, vset),
                               v_ref_t)
    elif scenario == "rough_road":
        # aggressive passenger cars: 1.1x (not 1.25x, ~100 km/h on an ISO class D road, where the SUV lost
        # control and rolled over once the body equations' sign errors were fixed)
        vset = (14.0 if fs else 22.0) * (1.0 if not agg else (1.25 if fs else 1.1)) * rng.uniform(0.9, 1.1)
        kap = np.zeros(int(need(vset) / PATH_DS))
        s = np.arange(kap.size) * PATH_DS
        kap += 0.25 / (60 * scale) * np.sin(2 * np.pi * s / (150 * scale) + rng.uniform(0, 6.3))
        path = path_from_curvature(kap)
        vs = np.full(len(path), vset)
        road_class = ("B" if fs else "C") if not agg else ("B" if fs else "D")
        road_scale = 1.0 if not fs else 0.6
        bumps = 2 if agg else 1
    elif scenario == "standstill":
        # Parked for the first 40 % of the log (and the pre-roll), drive straight at a few m/s,
        # stop, parked for the last 25 %: standstill phases for the self-calibration.
        vset = (10.0 if fs else 14.0) * (1.0 if not agg else 1.4) * rng.uniform(0.9, 1.1)
        path = straight(need(vset))
        vs = np.full(len(path), vset)
        by_time = True
        t_go, t_stop = 0.4 * duration, 0.75 * duration
        ramp = vset / (0.25 * G)
        v_ref_t = vset * np.clip((t - t_go) / ramp, 0, 1) * np.clip((t_stop - t) / ramp, 0, 1)
        road_class, road_scale = "A", 0.02
    else:
        raise ValueError(f"unknown scenario {scenario!r}; choose from {', '.join(SCENARIOS + EXTRA_SCENARIOS)}")
    if not by_time:
        v_ref_t[:] = vs[min(start, len(vs) - 1)]
    v0 = float(max(v_ref_t[0] if by_time else vs[min(start + 4, len(vs) - 1)], 2.0))
    if scenario == "acceleration":
        v0 = 3.0
    elif scenario == "standstill":
        v0 = 0.0
    cap = 0.08 if scenario in ("step_steer", "sine_with_dwell") else 10.0
    return Programme(path, vs, v_ref_t, steer_ol, closed, by_time, v0, start, road_class, road_scale, kerbs, bumps,
                     cap)


def pad_spec(progs: list[Programme]) -> tuple[int, int, float]:
    """What `driver_inputs` pads a batch to: (path points, driver-rate samples, top target speed).

    The road length follows the top speed, and a road profile depends on its length, so a
    segment's road (and so its data) depends on the batch it was padded with. Simulating a
    sub-batch with the pad spec of its whole group gives exactly the group's results."""
    return (max(len(pg.path) for pg in progs), max(len(pg.v_ref_t) for pg in progs),
            max(float(np.max(pg.v_ref_s)) for pg in progs))


def driver_inputs(sim: Simulator, progs: list[Programme], seeds: list[int], styles: list[str],
                  duration: float, pre_roll: float = 1.0, pad: tuple[int, int, float] | None = None) -> DriverInputs:
    """Pad the segment programmes into one batch (to `pad`, see `pad_spec`, if given)."""
    B = len(progs)
    npth, nt, vmax = pad if pad is not None else pad_spec(progs)
    path = np.zeros((B, npth, 2))
    vrs = np.zeros((B, npth))
    for b, pg in enumerate(progs):
        n = len(pg.path)
        path[b, :n] = pg.path
        d = pg.path[-1] - pg.path[-2]
        path[b, n:] = pg.path[-1] + np.arange(1, npth - n + 1)[:, None] * d
        vrs[b, :n] = pg.v_ref_s
        vrs[b, n:] = pg.v_ref_s[-1]

    def pad_t(a: np.ndarray) -> np.ndarray:
        return np.concatenate([a, np.full(nt - len(a), a[-1])])

    rate = sim.cfg.driver_rate_hz
    noise = np.zeros((B, nt))
    length = 25.0 + min(vmax, 45.0) * (duration + pre_roll + 2.0) + 50.0
    n_road = int(np.ceil(length / ROAD_DS)) + 2
    n_road += n_road % 2
    rl = np.zeros((B, n_road))
    rrd = np.zeros((B, n_road))
    track = float(sim.v.front.track)
    for b, (pg, seed, sty) in enumerate(zip(progs, seeds, styles)):
        rng = np.random.default_rng([seed, 77])
        noise[b] = _smooth_noise(rng, nt, STYLE[sty].noise, rate)
        zl, zr = road_pair(rng, length, ROAD_DS, pg.road_class, track, pg.road_scale, pg.kerbs, pg.bumps)
        rl[b, :len(zl)] = zl[:n_road]
        rrd[b, :len(zr)] = zr[:n_road]
    st = [STYLE[s] for s in styles]
    return DriverInputs(
        path_xy=path, path_ds=PATH_DS, v_ref_s=vrs,
        v_ref_t=np.stack([pad_t(pg.v_ref_t) for pg in progs]),
        steer_ol=np.stack([pad_t(pg.steer_ol) for pg in progs]),
        steer_noise=noise,
        closed_loop=np.array([pg.closed_loop for pg in progs]),
        speed_by_time=np.array([pg.speed_by_time for pg in progs]),
        lookahead_s=np.array([s.lookahead for s in st]),
        steer_tau=np.array([s.steer_tau for s in st]),
        speed_kp=np.array([s.kp for s in st]),
        brake_max_g=np.array([s.brake_max for s in st]),
        drive_max_g=np.array([min(s.drive_max, pg.drive_cap) for s, pg in zip(st, progs)]),
        start_index=np.array([pg.start_index for pg in progs]),
        v0=np.array([pg.v0 for pg in progs]),
        road_left=rl, road_right=rrd, road_ds=ROAD_DS,
    )


# Static load asymmetry per segment (StaticAsymmetry), drawn from its own stream of the segment seed
# so the programme, road and sensor draws are untouched: FS car, driver and ballast near the centreline
# and a car scaled to about +-1 % cross weight; passenger cars, a 75 kg driver on the left
# (0.37 m off the centreline) plus passengers / luggage, and a perch error of up to 2.5 mm.
ASYMMETRY = {"fs": {"cg_y_sd": 0.004, "cg_y_max": 0.010, "perch_sd": 0.0005, "perch_max": 0.0012},
             "car": {"cg_y_sd": 0.008, "cg_y_max": 0.025, "perch_sd": 0.001, "perch_max": 0.0025,
                     "driver_kg": 75.0, "driver_y": 0.37}}


def static_asymmetry(sim: Simulator, seeds: list[int]) -> StaticAsymmetry:
    """Seeded per-segment CG offset and spring-perch (corner-weight) errors (see ASYMMETRY)."""
    p = ASYMMETRY["fs" if sim.v.kind == "fs" else "car"]
    cg_y = np.empty(len(seeds))
    perch = np.empty((len(seeds), 4))
    for b, sd in enumerate(seeds):
        rng = np.random.default_rng([sd, 7])
        cg_y[b] = np.clip(rng.normal(0.0, p["cg_y_sd"]), -p["cg_y_max"], p["cg_y_max"])
        perch[b] = np.clip(rng.normal(0.0, p["perch_sd"], 4), -p["perch_max"], p["perch_max"])
    cg_y += p.get("driver_kg", 0.0) * p.get("driver_y", 0.0) / sim.ms
    return StaticAsymmetry(cg_y, perch)


def manual_inputs(sim: Simulator, v_ref_t: np.ndarray, steer_ol: np.ndarray | None = None,
                  radius: float | None = None, closed_loop: bool = True, road: tuple | None = None,
                  style: str = "smooth", length: float = 3000.0) -> DriverInputs:
    """One segment with a hand-made programme (tests): straight path or a circle of `radius`
    (left turn), speed target in time, optional open-loop steering; flat road unless given."""
    n = int(length / PATH_DS)
    if radius is None:
        path = np.stack([np.arange(n) * PATH_DS, np.zeros(n)], -1)
    else:
        path = path_from_curvature(np.full(n, 1.0 / radius))
    nt = v_ref_t.size
    st = STYLE[style]
    n_road = int(length / ROAD_DS) + 2
    rl, rr = (np.zeros(n_road), np.zeros(n_road)) if road is None else road
    return DriverInputs(
        path_xy=path[None], path_ds=PATH_DS, v_ref_s=np.full((1, n), float(v_ref_t[0])),
        v_ref_t=v_ref_t[None], steer_ol=(np.zeros(nt) if steer_ol is None else steer_ol)[None],
        steer_noise=np.zeros((1, nt)), closed_loop=np.array([closed_loop]), speed_by_time=np.array([True]),
        lookahead_s=np.array([st.lookahead]), steer_tau=np.array([st.steer_tau]), speed_kp=np.array([st.kp]),
        brake_max_g=np.array([st.brake_max]), drive_max_g=np.array([st.drive_max]), start_index=np.array([0]),
        v0=np.array([float(v_ref_t[0])]), road_left=rl[None], road_right=rr[None], road_ds=ROAD_DS)
