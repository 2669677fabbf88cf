"""Corner statics and whole-car statics against hand calculations (paper Eq. 2-25)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fsae_wheelload.physics.equilibrium import (
    INFLUENCE_FIELDS,
    LinkageModel,
    SensorState,
    corner_system,
    influence_coefficients,
    solve_corners,
)
from fsae_wheelload.physics.lut import build_lut, load_lut
from fsae_wheelload.physics.vehicle import G, load_vehicle

MODELS = Path(__file__).resolve().parents[1] / "models"


@pytest.fixture(scope="module")
def fs():
    v = load_vehicle(MODELS / "fs_car" / "vehicle.toml")
    return LinkageModel(v, load_lut(MODELS / "fs_car" / "hardpoints_lut.npz", v))


@pytest.fixture(scope="module")
def sedan():
    v = load_vehicle(MODELS / "sedan" / "vehicle.toml")
    return LinkageModel(v, build_lut(v, n_xd=41, n_xa=21))


def _state(x_d, accel=(0.0, 0.0, G), speed=0.0, x_a=0.0, v_d=None):
    x_d = np.atleast_2d(x_d)
    n = x_d.shape[0]
    return SensorState(x_d, np.zeros_like(x_d) if v_d is None else v_d, np.full(n, x_a),
                       np.tile(accel, (n, 1)), np.zeros(n), np.full(n, speed))


@pytest.mark.parametrize("name", ["fs", "sedan"])
def test_car_at_rest_sums_to_mg_and_matches_the_cg(name, request):
    m = request.getfixturevalue(name)
    v = m.vehicle
    _, fz = m.static_state()
    assert fz.sum() == pytest.approx(v.total_mass * G, rel=1e-3)
    rear_x = v.rear.left.points["wheel_centre"][0]
    front_share = (v.cg[0] - rear_x) / v.wheelbase
    assert fz[:2].sum() / fz.sum() == pytest.approx(front_share, rel=1e-3)
    assert fz[0] == pytest.approx(fz[1], rel=1e-9) and fz[2] == pytest.approx(fz[3], rel=1e-9)


def test_offset_cg_loads_the_left_side_by_the_lever_rule(tmp_path):
    src = (MODELS / "fs_car" / "vehicle.toml").read_text()
    p = tmp_path / "vehicle.toml"
    p.write_text(src.replace("cg_mm = [-810.0, 0.0, 290.0]", "cg_mm = [-810.0, 30.0, 290.0]"))
    v = load_vehicle(p)
    m = LinkageModel(v, build_lut(v, n_xd=31, n_xa=11))
    _, fz = m.static_state()
    assert fz.sum() == pytest.approx(v.total_mass * G, rel=1e-3)
    # moment balance about the centreline with the tracks: sum(Fz y) = W y_cg
    y = np.array([c.points["wheel_centre"][1] for c in v.corners])
    assert (fz * y).sum() == pytest.approx(v.total_mass * G * 0.030, rel=5e-3)
    assert fz[0] > fz[1] and fz[2] > fz[3]


def test_round_trip_tyre_forces_to_link_forces_and_back(fs):
    """Prescribe Fx, Fy, Fz at the contact point, solve the damper force and link forces
    that hold them, feed that damper force back: Fz returns to 1e-6 relative."""
    rng = np.random.default_rng(2)
    n = 64
    x_d = rng.uniform(-0.02, 0.02, (n, 4))
    x_a = rng.uniform(-0.02, 0.02, n)
    geo, _ = fs.geometry(x_d, x_a)
    sys = corner_system(fs.k, fs.lut, geo[..., :fs.n_geo])
    fz_true = rng.uniform(300, 1500, (n, 4))
    c_x, c_y = rng.uniform(-1, 1, (n, 4)), rng.uniform(-1.5, 1.5, (n, 4))
    at_contact = rng.uniform(size=(n, 4)) > 0.5
    f_u = np.tile([1.0, -2.0, G + 3.0], (n, 4, 1))
    arb = rng.uniform(-20, 20, (n, 4))
    # Unknowns [F_s1, F_s3, F_t, F_axis] with Fz given: swap column 7 for the damper-force column.
    xcol = np.where(at_contact[..., None], sys.x_contact, sys.x_centre)
    col7 = sys.A0[..., :, 7] + c_x[..., None] * xcol + c_y[..., None] * sys.y_col
    A = sys.A0.copy()
    A[..., :, 7] = -(sys.mag_per_axis[..., None] * sys.b_act)
    b = -fz_true[..., None] * col7 + (sys.mag_per_torque * arb)[..., None] * sys.b_act
    b[..., 0:3] += fs.m_u[:, None] * f_u
    b[..., 7] -= sys.lca_torque * arb
    z = np.linalg.solve(A, b[..., None])[..., 0]
    f_axis = z[..., 7]
    back = solve_corners(sys, f_axis, arb, c_x, c_y, at_contact, fs.m_u, f_u)
    assert np.max(np.abs(back.fz_raw / fz_true - 1)) < 1e-6
    assert np.allclose(back.ball_joint_uca, z[..., 0:3], rtol=1e-6, atol=1e-6)
    # the influence-coefficient form is the same solution exactly ...
    def fast(coef):
        def cf(name):
            return coef[..., INFLUENCE_FIELDS.index(name)]
        num = (fs.m_u * (coef[..., 0:3] * f_u).sum(-1) + cf("g_axis") * f_axis + cf("g_torque") * arb)
        lx = np.where(at_contact, cf("l_x_contact"), cf("l_x_centre"))
        return num / (1 + c_x * lx + c_y * cf("l_y"))

    assert np.max(np.abs(fast(influence_coefficients(sys)) / fz_true - 1)) < 1e-9
    # ... and with the coefficients interpolated from the table nodes (the live path) within 1e-4
    assert np.max(np.abs(fast(geo[..., fs.n_geo:]) / fz_true - 1)) < 1e-4


def test_cornering_braking_and_aero_move_load_by_hand_calculation(fs):
    v = fs.vehicle
    m, h = v.total_mass, v.cg[2]
    _, f0 = fs.static_state()
    # left turn at 1 g: the right wheels gain; total transfer = m a_y h / (t/2) summed over axles
    _, fl = fs.steady_state(accel_y=G)
    y = np.array([c.points["wheel_centre"][1] for c in v.corners])
    assert fl[1] > f0[1] and fl[3] > f0[3] and fl[0] < f0[0] and fl[2] < f0[2]
    assert ((fl - f0) * y).sum() == pytest.approx(-m * G * h, rel=5e-3)
    assert fl.sum() == pytest.approx(f0.sum(), rel=1e-6)
    # braking at 1 g: front gains m a h / L
    _, fb = fs.steady_state(accel_x=-G)
    assert (fb[:2] - f0[:2]).sum() == pytest.approx(m * G * h / v.wheelbase, rel=1e-2)
    # downforce grows with speed squared and splits by the centre of pressure
    _, f20 = fs.static_state(speed=20.0)
    _, f40 = fs.static_state(speed=40.0)
    df20 = 0.5 * v.aero.air_density * v.aero.cla * 20.0**2
    assert (f20 - f0).sum() == pytest.approx(df20, rel=1e-6)
    assert (f40 - f0).sum() / (f20 - f0).sum() == pytest.approx(4.0, rel=1e-6)


def test_estimator_sign_sanity_from_measured_dampers(fs):
    """With the dampers where the steady state puts them, the physics-only estimate recovers
    the steady-state loads (the estimator and the whole-car statics are one physics)."""
    for ax, ay in ((0.0, 12.0), (-10.0, 0.0), (6.0, -8.0)):
        x_d, fz = fs.steady_state(speed=15.0, accel_x=ax, accel_y=ay)
        est = fs.fz(_state(x_d, accel=(ax, ay, G), speed=15.0))[0]
        assert np.allclose(est, fz, rtol=2e-3, atol=1.0), (ax, ay)


def test_batch_of_one_equals_batch(fs):
    rng = np.random.default_rng(5)
    n = 40
    s = SensorState(rng.uniform(-0.02, 0.02, (n, 4)), rng.uniform(-0.2, 0.2, (n, 4)), rng.uniform(-0.02, 0.02, n),
                    np.column_stack([rng.uniform(-10, 10, n), rng.uniform(-15, 15, n), np.full(n, G)]),
                    np.zeros(n), rng.uniform(0, 30, n))
    batch = fs.fz(s)
    one = np.concatenate([fs.fz(SensorState(*(getattr(s, f)[i:i + 1] for f in
                                               ("x_d", "v_d", "x_a", "accel", "yaw_rate", "speed"))))
                          for i in range(n)])
    assert np.allclose(batch, one, rtol=0, atol=1e-9)
    assert (batch >= 0).all()
