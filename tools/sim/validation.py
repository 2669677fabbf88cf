"""The simulator's physical validations, as measurements: each returns what it measured, what the
reference says and the limit. `tests/test_sim_physics.py` asserts them; `python -m tools.sim
validate` prints them as the table in docs/simulator.md (one implementation of each check).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from fsae_wheelload.physics.forces import peak_lateral
from fsae_wheelload.physics.geometry import corner_geometry_figures
from fsae_wheelload.physics.load_transfer import (
    axle_roll_stiffness,
    lateral_load_transfer,
    roll_centre_heights,
)
from fsae_wheelload.physics.vehicle import G, load_vehicle

from .road import ISO8608, psd_slope, road_pair
from .scenarios import manual_inputs
from .vehicle_model import SimConfig, Simulator, StaticAsymmetry

FS = "models/fs_car/vehicle.toml"


@dataclass
class Check:
    """One validation: `ok` is the pass rule the tests assert; numbers are for the table."""

    name: str
    measured: str
    reference: str
    limit: str
    ok: bool
    values: dict


def fs_simulator(rate_hz: float = 1000.0) -> Simulator:
    return Simulator(load_vehicle(FS), SimConfig(rate_hz=rate_hz))


def with_sim_arb(sim: Simulator):
    """The package's LinkageModel at the simulator's effective (compliant) ARB rate."""
    lm = copy.copy(sim.lm)
    lm.arb = sim.lm.arb * sim.cfg.arb_compliance
    return lm


def half_diff(fz: np.ndarray) -> np.ndarray:
    """Per axle (Fz_right - Fz_left) / 2: positive for a left turn."""
    return np.array([fz[1] - fz[0], fz[3] - fz[2]]) / 2


def _at_rest(sim: Simulator, asym: StaticAsymmetry | None = None) -> np.ndarray:
    out = sim.run(manual_inputs(sim, np.zeros(600)), 3.0, pre_roll=0.0, asymmetry=asym)
    return out["fz"][-500:, 0].astype(float).mean(0)


def static_loads(sim: Simulator) -> Check:
    out = sim.run(manual_inputs(sim, np.zeros(400)), 1.0, pre_roll=0.0)
    _, fz_ref = sim.lm.static_state(0.0)
    fz = out["fz"][-200:, 0].astype(float).mean(0)
    corner = float(np.max(np.abs(fz - fz_ref) / fz_ref))
    total = float(abs(fz.sum() - sim.m * G) / (sim.m * G))
    return Check("static corner loads = runtime static solve; sum = m g", f"max {100 * corner:.3f} %, sum {100 * total:.3f} %",
                 "LinkageModel.static_state; m g", "0.5 %", corner < 0.005 and total < 0.005 and out["fz"].min() > 0,
                 {"corner_rel": corner, "sum_rel": total})


def sum_at_speed(sim: Simulator, v: float = 20.0) -> Check:
    out = sim.run(manual_inputs(sim, np.full(800, v)), 2.0, pre_roll=1.0)
    sl = slice(-500, None)
    u = out["speed"][sl, 0].astype(float)
    df = sim.df_coef * u**2 * (1 + sim.cla_pitch * out["pitch"][sl, 0].astype(float))
    total = out["fz"][sl, 0].astype(float).sum(-1).mean()
    ref = sim.m * G + df.mean()
    rel = float(abs(total - ref) / ref)
    return Check(f"sum Fz at {v:g} m/s = m g + downforce", f"{total:.1f} N ({100 * rel:.3f} %)", f"{ref:.1f} N",
                 "0.5 %", rel < 0.005 and df.mean() > 0.15 * sim.m * G, {"rel": rel, "downforce": float(df.mean())})


def static_cg_offset(sim: Simulator, dy: float = 0.010) -> Check:
    """A sprung-CG offset is a static roll moment m_s g dy; its split between the axles is the
    roll stiffness split at the ground (tyres in series)."""
    d = _at_rest(sim, StaticAsymmetry(np.array([dy]), np.zeros((1, 4)))) - _at_rest(sim)
    t = np.array([sim.v.front.track, sim.v.rear.track])
    moment = np.array([d[0] - d[1], d[2] - d[3]]) / 2 * t
    k = axle_roll_stiffness(with_sim_arb(sim), sim.kt)
    rel = float(moment.sum() / (sim.ms * G * dy) - 1)
    share, share_ref = float(moment[0] / moment.sum()), float(k[0] / k.sum())
    return Check(f"CG {dy * 1e3:g} mm left: roll moment, front share", f"{moment.sum():.2f} N m, {100 * share:.1f} %",
                 f"m_s g dy = {sim.ms * G * dy:.2f} N m, K_f/K = {100 * share_ref:.1f} %", "2 %, 1 point",
                 abs(d.sum()) < 0.5 and abs(rel) < 0.02 and abs(share - share_ref) < 0.01,
                 {"rel": rel, "share": share, "share_ref": share_ref})


def perch_offset(sim: Simulator, delta: float = 0.001) -> Check:
    """Perch errors on a diagonal change only the cross weight, each corner by less than the perch
    force a rigidly held corner would take (k delta MR) and by more than a tenth of it."""
    d = _at_rest(sim, StaticAsymmetry(np.zeros(1), np.array([[delta, 0.0, 0.0, delta]]))) - _at_rest(sim)
    xy = np.stack([c.points["wheel_centre"][:2] for c in sim.v.corners])
    geo = corner_geometry_figures(sim.v)
    rigid = sim.lm.axis_force.rate * delta * np.array([geo[c]["motion_ratio"] for c in ("fl", "fr", "rl", "rr")])
    cross = float(d[0] + d[3] - d[1] - d[2])
    mx, my = float((d * xy[:, 1]).sum()), float((d * xy[:, 0]).sum())
    ok = (abs(d.sum()) < 0.5 and abs(mx) < 1.0 and abs(my) < 1.0 and cross > 0
          and bool(np.all(np.abs(d) < rigid)) and bool(np.all(np.abs(d) > 0.1 * rigid)))
    return Check(f"perch +{delta * 1e3:g} mm FL and RR: only the cross weight changes",
                 f"cross {cross:+.1f} N; sum {d.sum():+.3f} N, roll {mx:+.2f}, pitch {my:+.2f} N m",
                 f"per corner < k delta MR = {rigid.min():.1f}-{rigid.max():.1f} N", "0.5 N, 1 N m", ok,
                 {"cross": cross, "d": d.tolist()})


def skidpad_transfer(sim: Simulator, radius: float, v: float) -> Check:
    """Steady left turn, flat road: per-axle lateral load transfer vs the textbook formula
    (`physics.load_transfer`, tyres in series) plus what it has no term for and is not lateral
    load transfer (the steering jacking at this rack, from the linkage at a_y = 0), and vs the
    whole-car linkage steady state at the same rack and tyre stiffness."""
    out = sim.run(manual_inputs(sim, np.full(1600, v), radius=radius), 6.0, pre_roll=2.0)
    sl = slice(-2000, None)
    fz = out["fz"][sl, 0].astype(float).mean(0)
    u = float(out["speed"][sl, 0].mean())
    ay = float((out["speed"][sl, 0] * out["gyro"][sl, 0, 2]).mean())
    x_a = float(out["x_a"][sl, 0].mean())
    measured = half_diff(fz)
    lm = with_sim_arb(sim)
    lt = lateral_load_transfer(lm, ay, roll_centre_heights(corner_geometry_figures(sim.v)), tyre_stiffness=sim.kt)
    _, fz_base = lm.steady_state(speed=u, rack=x_a, tyre_stiffness=sim.kt)
    formula = lt.transfer + half_diff(fz_base)
    _, fz_ref = lm.steady_state(speed=u, accel_y=ay, rack=x_a, tyre_stiffness=sim.kt)
    linkage = half_diff(fz_ref)
    err_f, err_l = (measured - formula) / formula, (measured - linkage) / linkage
    ok = ay > 0.3 * G and measured.min() > 0 and formula.min() > 0 and bool(np.all(np.abs(err_f) < 0.03)) \
        and bool(np.all(np.abs(err_l) < 0.03))
    return Check(f"skidpad R {radius:g} m, {ay / G:.2f} g: lateral transfer F / R",
                 f"{measured[0]:.1f} / {measured[1]:.1f} N",
                 f"formula {formula[0]:.1f} / {formula[1]:.1f} N ({100 * err_f[0]:+.1f} / {100 * err_f[1]:+.1f} %); "
                 f"linkage {linkage[0]:.1f} / {linkage[1]:.1f} N ({100 * err_l[0]:+.1f} / {100 * err_l[1]:+.1f} %)",
                 "3 % per axle", ok, {"measured": measured.tolist(), "formula": formula.tolist(),
                                      "linkage": linkage.tolist(), "ay": ay})


def braking_transfer(sim: Simulator, v0: float = 20.0, decel: float = 0.5 * G) -> Check:
    """Steady straight-line braking: front load transfer vs the whole-car pitch balance (CG height,
    wheelbase, drag at its height, pitch-sensitive downforce at the centre of pressure, wheel-spin inertia)."""
    t = np.arange(1600) / 200.0 - 1.0
    v_ref = np.clip(v0 - decel * np.clip(t - 1.0, 0, None), 3.0, None)
    out = sim.run(manual_inputs(sim, v_ref, style="aggressive"), 6.0, pre_roll=1.0)
    sl = slice(1800, 2600)  # steady deceleration window
    fz = out["fz"][sl, 0].astype(float)
    ax = out["accel"][sl, 0, 0].astype(float) + G * out["pitch"][sl, 0]  # accel_x = a_x - g_x(body)
    u = out["speed"][sl, 0].astype(float)
    v_ = sim.v
    x_r = v_.rear.left.points["wheel_centre"][0]
    L = v_.front.left.points["wheel_centre"][0] - x_r
    df = sim.df_coef * u**2 * (1 + sim.cla_pitch * out["pitch"][sl, 0])
    drag = sim.drag_coef * u**2
    wdot = np.gradient(out["wheel_speed"][:, 0].astype(float), sim.cfg.dt, axis=0)[sl]
    iw = (sim.Iw * wdot).sum(-1)
    f_front = ((v_.cg[0] - x_r) * sim.m * G - sim.m * ax * v_.cg[2] - drag * v_.aero.cop_z
               + (v_.aero.cop_x - x_r) * df - iw) / L
    f_static = ((v_.cg[0] - x_r) * sim.m * G + (v_.aero.cop_x - x_r) * df - drag * v_.aero.cop_z) / L
    expect = float((f_front - f_static).mean())
    meas = float((fz[:, :2].sum(-1) - f_static).mean())
    rel = (meas - expect) / abs(expect)
    return Check(f"braking {-ax.mean() / G:.2f} g: front load transfer", f"{meas:.1f} N", f"{expect:.1f} N ({100 * rel:+.2f} %)",
                 "3 %", ax.mean() < -0.4 * G and abs(rel) < 0.03, {"measured": meas, "expected": expect})


def step_steer(sim: Simulator, v: float = 15.0) -> Check:
    """Open-loop step to 0.95 of full lock: settles (no growing oscillation) where the driver model
    holds it. The limits come from the model, not from the result: the driver's friction circle
    (`Simulator._driver`: throttle x max(1 - (use / 0.8)^2, 0) + 0.02 with use = |u r| / (mu g))
    lets the speed fall until |u r| is just under 0.8 mu g, so the steady state is driver-limited
    in [0.7, 0.8] mu g and the front axle stays below its peak slip angle (`forces.peak_lateral`:
    not sliding, which is why it is stable; a front at its peak would be the tyre-limited case)."""
    t = np.arange(2400) / 200.0 - 1.0
    delta = 0.95 * sim.delta_max * np.clip((t - 1.0) / 0.12, 0, 1)
    out = sim.run(manual_inputs(sim, np.full(t.size, v), steer_ol=delta, closed_loop=False, style="aggressive"),
                  10.0, pre_roll=1.0)
    r = out["gyro"][:, 0, 2].astype(float)
    hold = slice(-3000, None)
    u = out["speed"][hold, 0].astype(float)
    ripple = float(np.std(r[hold]) / abs(r[hold].mean()))
    use = float(np.abs(u * r[hold]).mean() / (sim.mu_peak * G))
    fz_f = out["fz"][hold, 0, :2].astype(float)
    alpha_f = np.abs(out["slip_angle"][hold, 0, :2].astype(float))
    slip_over_peak = float((alpha_f / peak_lateral(sim.v.tyre, fz_f)[0]).max(1).mean())
    ok = bool(np.isfinite(r).all()) and ripple < 0.1 and 0.7 <= use <= 0.8 and slip_over_peak < 1.0
    return Check("step steer 15 m/s: settled where the driver's friction circle holds it",
                 f"yaw-rate std/mean {ripple:.4f}; |u r| {use:.3f} mu g; outer front slip {slip_over_peak:.2f} x its "
                 "peak slip", "stable; driver set point 0.8 mu g; front below its peak slip",
                 "< 0.1; 0.7-0.8; < 1", ok, {"ripple": ripple, "use": use, "slip_over_peak": slip_over_peak})


def coast_down(sim: Simulator, v0: float = 25.0, seconds: float = 12.0) -> Check:
    """Momentum / energy balance in closed form, without the package statics: no drive or brake
    torque on a flat straight, so drag, rolling resistance (on the weight and the downforce) and
    the wheels' spin inertia are all that act:
        m_eff u' = -(D + c_rr K) u^2 - c_rr m g,   m_eff = m + sum I_w / R^2,
    D = rho CdA / 2, K = rho ClA / 2, whose solution with a = (D + c_rr K) / m_eff, b = c_rr m g / m_eff is
        u(t) = sqrt(b / a) tan(atan(u0 sqrt(a / b)) - sqrt(a b) t)."""
    n = int(seconds * 200)
    drv = manual_inputs(sim, np.full(n, v0))
    drv.drive_max_g[:] = 0.0  # the driver's force command is clipped to exactly 0: coasting
    drv.brake_max_g[:] = 0.0
    out = sim.run(drv, seconds, pre_roll=0.0)
    t = (np.arange(out["speed"].shape[0]) + 1) * sim.cfg.dt
    u_sim = out["speed"][:, 0].astype(float)
    c_rr = sim.v.tyre.rolling_resistance
    m_eff = sim.m + float((sim.Iw / sim.R**2).sum())
    a = (sim.drag_coef + c_rr * sim.df_coef) / m_eff
    b = c_rr * sim.m * G / m_eff
    u_ref = np.sqrt(b / a) * np.tan(np.arctan(v0 * np.sqrt(a / b)) - np.sqrt(a * b) * t)
    sl = slice(int(0.5 / sim.cfg.dt), None)  # after the tyres' first half second of relaxation
    lost = v0 - u_ref[-1]
    err = float(np.max(np.abs(u_sim[sl] - u_ref[sl])) / lost)
    return Check(f"coast-down {v0:g} m/s, {seconds:g} s: speed vs closed form (drag, rolling resistance, spin inertia)",
                 f"{u_sim[-1]:.3f} m/s at the end, max error {100 * err:.2f} % of the {lost:.2f} m/s lost",
                 f"{u_ref[-1]:.3f} m/s", "2 % of the speed lost", err < 0.02 and lost > 2.0,
                 {"err": err, "u_end": float(u_sim[-1]), "u_ref_end": float(u_ref[-1])})


def lateral_momentum(sim: Simulator, radius: float = 15.0, v: float = 10.0) -> Check:
    """Newton's second law sideways in the steady skidpad, without the package statics: the IMU's
    lateral specific force times the whole car's mass equals the sum of the tyres' lateral forces in
    the body frame, Fy + phi Fz per wheel (the rolled body sees the vertical tyre force tilted by the
    roll angle). The wheels' centripetal terms cancel left against right about the CG."""
    out = sim.run(manual_inputs(sim, np.full(1600, v), radius=radius), 6.0, pre_roll=2.0)
    sl = slice(-2000, None)
    m_ay = sim.m * out["accel"][sl, 0, 1].astype(float)
    fy_b = (out["fy"][sl, 0].astype(float) + out["roll"][sl, 0, None].astype(float) * out["fz"][sl, 0].astype(float))
    tyres = fy_b.sum(-1)
    rel = float(abs(tyres.mean() - m_ay.mean()) / abs(m_ay.mean()))
    return Check(f"skidpad R {radius:g} m, {v:g} m/s: m a_y (IMU) = sum of tyre Fy (body frame)",
                 f"{tyres.mean():.1f} N ({100 * rel:.2f} %)", f"{m_ay.mean():.1f} N", "1 %",
                 rel < 0.01 and m_ay.mean() > 0.3 * sim.m * G, {"rel": rel})


def road_psd(cls: str) -> Check:
    # one independent road per class: a shared draw would make the four checks one check, scaled
    zl, zr = road_pair(np.random.default_rng(1 + "ABCD".index(cls)), 4000.0, 0.05, cls, 1.5, run_in=0.0)
    fits = [psd_slope(z, 0.05) for z in (zl, zr)]
    ok = all(abs(k + 2.0) < 0.1 and abs(g / ISO8608[cls] - 1) < 0.15 for k, g in fits)
    return Check(f"ISO 8608 class {cls}: PSD slope, G_d(n0) L / R",
                 " / ".join(f"{k:.3f}, {g / ISO8608[cls]:.2f}x" for k, g in fits), "-2, class G_d(n0)",
                 "0.1, 15 %", ok, {"fits": fits})


def step_halving() -> Check:
    veh = load_vehicle(FS)
    res = []
    for rate in (1000.0, 2000.0):
        s = Simulator(veh, SimConfig(rate_hz=rate))
        road = road_pair(np.random.default_rng(3), 3000.0, 0.05, "B", veh.front.track, 0.6)
        out = s.run(manual_inputs(s, np.full(1200, 14.0), road=road), 4.0, pre_roll=0.5)
        fz = out["fz"][:, 0].astype(float)
        res.append(np.sqrt(((fz - fz.mean(0)) ** 2).mean(0)))
    rel = np.abs(res[1] - res[0]) / res[1]
    return Check("1 kHz vs 2 kHz, class B road at 14 m/s: RMS of dynamic Fz", f"max change {100 * rel.max():.2f} %",
                 "2 kHz", "1 %", bool(np.all(rel < 0.01)), {"rel": rel.tolist()})


def all_checks() -> list[Check]:
    sim = fs_simulator()
    return [static_loads(sim), sum_at_speed(sim), static_cg_offset(sim), perch_offset(sim),
            skidpad_transfer(sim, 15.0, 7.5), skidpad_transfer(sim, 15.0, 10.0), skidpad_transfer(sim, 9.125, 8.0), braking_transfer(sim),
            step_steer(sim), coast_down(sim), lateral_momentum(sim), *(road_psd(c) for c in "ABCD"), step_halving()]


def format_table(checks: list[Check]) -> str:
    lines = ["| validation (FS car) | simulator | reference | limit | |", "|---|---|---|---|---|"]
    lines += [f"| {c.name} | {c.measured} | {c.reference} | {c.limit} | {'pass' if c.ok else '**FAIL**'} |"
              for c in checks]
    return "\n".join(lines)
