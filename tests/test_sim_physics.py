"""Simulator validation: statics, steady load transfer, braking, step steer, convergence."""

import numpy as np
import pytest

from fsae_wheelload.physics.vehicle import G, load_vehicle
from tools.sim.model import SimConfig, Simulator
from tools.sim.scenarios import manual_inputs

FS = "models/fs_car/vehicle.toml"


@pytest.fixture(scope="module")
def sim():
    return Simulator(load_vehicle(FS), SimConfig(rate_hz=1000.0))


def test_static_loads_match_runtime_statics(sim):
    out = sim.run(manual_inputs(sim, np.zeros(400)), 1.0, pre_roll=0.0)
    _, fz_ref = sim.lm.static_state(0.0)
    fz = out["fz"][-200:, 0].mean(0)
    assert np.all(np.abs(fz - fz_ref) / fz_ref < 0.005)
    assert abs(fz.sum() - sim.m * G) / (sim.m * G) < 0.005
    assert out["fz"].min() > 0


def _at_rest(sim, asym=None):
    out = sim.run(manual_inputs(sim, np.zeros(600)), 3.0, pre_roll=0.0, asymmetry=asym)
    return out["fz"][-500:, 0].astype(float).mean(0)


def test_static_cg_offset_moves_load_by_the_roll_stiffness_split(sim):
    """A sprung-CG offset is a static roll moment m_s g dy: whole-car balance, and its split
    between the axles is the roll stiffness split at the ground (tyres in series)."""
    from fsae_wheelload.physics.load_transfer import suspension_roll_stiffness
    from tools.sim.model import StaticAsymmetry

    dy = 0.010
    base = _at_rest(sim)
    moved = _at_rest(sim, StaticAsymmetry(np.array([dy]), np.zeros((1, 4))))
    d = moved - base
    t = np.array([sim.v.front.track, sim.v.rear.track])
    assert abs(d.sum()) < 0.5
    axle_moment = np.array([d[0] - d[1], d[2] - d[3]]) / 2 * t
    assert axle_moment.sum() == pytest.approx(sim.ms * G * dy, rel=0.02)
    k = suspension_roll_stiffness(_with_sim_arb(sim))
    kt = sim.kt * t**2 / 2
    k = k * kt / (k + kt)
    assert axle_moment[0] / axle_moment.sum() == pytest.approx(k[0] / k.sum(), abs=0.01)


def test_perch_offset_changes_only_the_cross_weight(sim):
    """Spring-perch errors on a diagonal (corner-weight error): the car's weight, pitch and roll
    balance cannot change, only the diagonal (cross) weight, and by less than the perch force
    each corner would take if it were held rigidly (k delta MR)."""
    from fsae_wheelload.physics.report import corner_geometry_figures
    from tools.sim.model import StaticAsymmetry

    delta = 0.001
    base = _at_rest(sim)
    wedged = _at_rest(sim, StaticAsymmetry(np.zeros(1), np.array([[delta, 0.0, 0.0, delta]])))
    d = wedged - base
    xy = np.stack([c.points["wheel_centre"][:2] for c in sim.v.corners])
    assert abs(d.sum()) < 0.5
    assert abs((d * xy[:, 0]).sum()) < 1.0 and abs((d * xy[:, 1]).sum()) < 1.0  # N m
    cross = d[0] + d[3] - d[1] - d[2]
    assert cross > 0
    geo = corner_geometry_figures(sim.v)
    rigid = sim.lm._axis_force.rate * delta * np.array([geo[c]["motion_ratio"] for c in ("fl", "fr", "rl", "rr")])
    assert np.all(np.abs(d) < rigid)
    assert np.all(np.abs(d) > 0.1 * rigid)


def test_sum_at_speed_includes_downforce(sim):
    v = 20.0
    out = sim.run(manual_inputs(sim, np.full(800, v)), 2.0, pre_roll=1.0)
    sl = slice(-500, None)
    u = out["speed"][sl, 0].astype(float)
    th = out["pitch"][sl, 0].astype(float)
    df = sim.df_coef * u**2 * (1 + sim.cla_pitch * th)
    total = out["fz"][sl, 0].astype(float).sum(-1)
    assert abs(total.mean() - (sim.m * G + df.mean())) / (sim.m * G + df.mean()) < 0.005
    assert df.mean() > 0.15 * sim.m * G  # the FS car's downforce is really there


def _with_sim_arb(sim):
    """The package's LinkageModel at the simulator's effective (compliant) ARB rate."""
    import copy
    lm = copy.copy(sim.lm)
    lm.arb = sim.lm.arb * sim.cfg.arb_compliance
    return lm


def _half_diff(fz):
    """Per axle (Fz_right - Fz_left) / 2: positive for a left turn."""
    return np.array([fz[1] - fz[0], fz[3] - fz[2]]) / 2


@pytest.mark.parametrize("radius, v", [(15.0, 7.5), (9.125, 8.0)])  # 0.38 g; 0.71 g on the FS skidpad radius
def test_steady_skidpad_lateral_load_transfer(sim, radius, v):
    from fsae_wheelload.physics.load_transfer import lateral_load_transfer
    from fsae_wheelload.physics.report import corner_geometry_figures

    # FS car, flat road, left turn, steady
    out = sim.run(manual_inputs(sim, np.full(1600, v), radius=radius), 6.0, pre_roll=2.0)
    sl = slice(-2000, None)
    fz = out["fz"][sl, 0].astype(float).mean(0)
    u = float(out["speed"][sl, 0].mean())
    ay = float((out["speed"][sl, 0] * out["gyro"][sl, 0, 2]).mean())
    x_a = float(out["x_a"][sl, 0].mean())
    assert ay > 0.3 * G
    measured = _half_diff(fz)
    lm = _with_sim_arb(sim)
    # Analytical: the textbook formula (CG height, tracks, roll stiffness split with the tyres in
    # series, kinematic roll-centre heights, unsprung masses; fsae_wheelload.physics.load_transfer) ...
    geo = corner_geometry_figures(sim.v)
    h_rc = np.array([geo["fl"]["roll_centre_height_mm"], geo["rl"]["roll_centre_height_mm"]]) / 1e3
    lt = lateral_load_transfer(lm, ay, h_rc, tyre_stiffness=sim.kt)
    # ... plus what it has no term for and is not lateral load transfer: the car's own left/right
    # asymmetry (driver offset) and the steering jacking at this rack (caster / kingpin inclination
    # move load diagonally, ~10 N per corner here), both from the linkage at a_y = 0.
    _, fz_base = lm.steady_state(speed=u, rack=x_a, tyre_stiffness=sim.kt)
    expect = lt.transfer + _half_diff(fz_base)
    assert measured.min() > 0 and expect.min() > 0
    assert np.all(np.abs(measured - expect) / expect < 0.03), (measured, expect)
    # The whole-car linkage steady state at the same rack and tyre stiffness agrees too.
    _, fz_ref = lm.steady_state(speed=u, accel_y=ay, rack=x_a, tyre_stiffness=sim.kt)
    assert np.all(np.abs(measured - _half_diff(fz_ref)) / _half_diff(fz_ref) < 0.03), (measured, fz_ref)


def test_straight_line_braking_transfer(sim):
    v0, decel = 20.0, 0.5 * G
    t = np.arange(1600) / 200.0 - 1.0
    v_ref = np.clip(v0 - decel * np.clip(t - 1.0, 0, None), 3.0, None)
    out = sim.run(manual_inputs(sim, v_ref, style="aggressive"), 6.0, pre_roll=1.0)
    sl = slice(1800, 2600)  # steady deceleration window
    fz = out["fz"][sl, 0].astype(float)
    ax = out["accel"][sl, 0, 0].astype(float) + G * out["pitch"][sl, 0]  # accel_x = a_x - g_x(body)
    u = out["speed"][sl, 0].astype(float)
    v_ = sim.v
    x_f, x_r = v_.front.left.points["wheel_centre"][0], v_.rear.left.points["wheel_centre"][0]
    L = x_f - x_r
    df = sim.df_coef * u**2 * (1 + sim.cla_pitch * out["pitch"][sl, 0])
    drag = sim.drag_coef * u**2
    ws = out["wheel_speed"][:, 0].astype(float)
    wdot = np.gradient(ws, 1e-3, axis=0)[sl]
    iw = (sim.Iw * wdot).sum(-1)
    f_front = ((v_.cg[0] - x_r) * sim.m * G - sim.m * ax * v_.cg[2] - drag * v_.aero.cop_z
               + (v_.aero.cop_x - x_r) * df - iw) / L
    f_static = ((v_.cg[0] - x_r) * sim.m * G + (v_.aero.cop_x - x_r) * df - drag * v_.aero.cop_z) / L
    measured = fz[:, :2].sum(-1)
    assert ax.mean() < -0.4 * G
    transfer_expect = (f_front - f_static).mean()
    transfer_meas = (measured - f_static).mean()
    assert abs(transfer_meas - transfer_expect) / abs(transfer_expect) < 0.03, (transfer_meas, transfer_expect)


def test_step_steer_stable_and_saturates(sim):
    v = 15.0
    t = np.arange(2400) / 200.0 - 1.0
    delta = 0.95 * sim.delta_max * np.clip((t - 1.0) / 0.12, 0, 1)
    out = sim.run(manual_inputs(sim, np.full(t.size, v), steer_ol=delta, closed_loop=False, style="aggressive"),
                  10.0, pre_roll=1.0)
    r = out["gyro"][:, 0, 2].astype(float)
    ay = np.abs(out["speed"][:, 0] * r)
    assert np.isfinite(r).all()
    hold = slice(-3000, None)
    # stable: no divergence, small residual oscillation once settled
    assert np.std(r[hold]) < 0.1 * abs(r[hold].mean())
    # saturated: lateral acceleration at (not beyond) the friction limit, front slip past the peak
    u = out["speed"][hold, 0].astype(float)
    mu_eff = sim.mu_peak * (1 + sim.df_coef * (u**2).mean() / (sim.m * G))
    assert 0.7 * mu_eff * G < ay[hold].mean() < 1.1 * mu_eff * G
    from fsae_wheelload.physics.forces import peak_lateral
    fz_f = out["fz"][hold, 0, :2].astype(float)
    fy_f = np.abs(out["fy"][hold, 0, :2].astype(float).sum(-1))
    use = fy_f / peak_lateral(sim.v.tyre, fz_f)[1].sum(-1)
    # the front axle works at its friction limit: 0.80 of the peak, because the relaxation length and the
    # compliance steer keep the front just under its peak in a step (measured 0.818)
    assert use.mean() > 0.80, use.mean()


def test_halving_the_step_changes_rms_fz_below_1pct():
    from tools.sim.road import road_pair
    veh = load_vehicle(FS)
    res = []
    for rate in (1000.0, 2000.0):
        s = Simulator(veh, SimConfig(rate_hz=rate))
        rng = np.random.default_rng(3)
        road = road_pair(rng, 3000.0, 0.05, "B", veh.front.track, 0.6)
        out = s.run(manual_inputs(s, np.full(1200, 14.0), road=road), 4.0, pre_roll=0.5)
        fz = out["fz"][:, 0].astype(float)
        res.append(np.sqrt(((fz - fz.mean(0)) ** 2).mean(0)))
    rel = np.abs(res[1] - res[0]) / res[1]
    assert np.all(rel < 0.01), rel


def test_arb_matches_package_torque(sim):
    from fsae_wheelload.physics.equilibrium import LinkageModel
    lm: LinkageModel = sim.lm
    xd = np.array([[0.004, -0.003, 0.002, -0.001]])
    geo_full, _ = lm.geometry(xd, np.zeros(1))
    geo, _ = sim.tab.interpolate(xd, np.zeros(1))
    phic = geo[0, :, 7] * lm.k.carrier_sign
    mine = -lm.arb * (phic - phic[[1, 0, 3, 2]]) * lm.k.carrier_sign
    np.testing.assert_allclose(mine, lm.arb_torque(geo_full)[0], rtol=1e-9, atol=1e-9)
