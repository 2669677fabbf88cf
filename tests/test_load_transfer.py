"""Textbook lateral load transfer (fsae_wheelload.physics.load_transfer): identities and trends."""

import copy

import numpy as np
import pytest

from fsae_wheelload.physics.equilibrium import LinkageModel
from fsae_wheelload.physics.load_transfer import lateral_load_transfer, suspension_roll_stiffness
from fsae_wheelload.physics.lut import lut_for
from fsae_wheelload.physics.vehicle import G, load_vehicle


@pytest.fixture(scope="module")
def lm():
    v = load_vehicle("models/fs_car/vehicle.toml")
    return LinkageModel(v, lut_for(v))


def force_based_roll_centres(lm) -> np.ndarray:
    """(front, rear) roll-centre heights [m] from the STATICS, not the kinematics: a lateral force Fy at
    the contact patch lifts the body by l_y Fy (the influence coefficient of the corner statics,
    Eq. 24-25), the tangent of the force line's angle, so h_rc = (t / 2) l_y at design."""
    x0, _ = lm.static_state()
    geo, _ = lm.geometry(x0[None], np.zeros(1))
    l_y = lm.coefficient(geo, "l_y")[0]
    cp = lm.lut.field(geo, "contact")[0]
    t = np.array([cp[0, 1] - cp[1, 1], cp[2, 1] - cp[3, 1]])
    return t / 2 * l_y[[0, 2]]


@pytest.fixture(scope="module")
def H_RC(lm):
    return force_based_roll_centres(lm)


def test_kinematic_roll_centres_agree_with_the_force_based_ones(lm, H_RC):
    """Two derivations of one thing: the front-view force line of geometry.corner_geometry_figures
    (kinematics: the contact point's path) and the statics' lateral-force coefficient."""
    from fsae_wheelload.physics.geometry import corner_geometry_figures
    from fsae_wheelload.physics.load_transfer import roll_centre_heights

    kin = roll_centre_heights(corner_geometry_figures(lm.vehicle))
    np.testing.assert_allclose(kin, H_RC, atol=0.5e-3)
    assert (H_RC > 0.01).all()


def test_total_moment_is_m_a_h_plus_the_gravity_overturn(lm, H_RC):
    v = lm.vehicle
    lt = lateral_load_transfer(lm, G, H_RC, tyre_stiffness=v.tyre.vertical_stiffness)
    t = np.array([v.front.track, v.rear.track])
    wc = np.stack([c.points["wheel_centre"] for c in v.corners])
    cg_s = lm.sprung_cg
    a_s = wc[0, 0] - cg_s[0]
    h_arm = cg_s[2] - (H_RC[0] + (H_RC[1] - H_RC[0]) * a_s / (wc[0, 0] - wc[2, 0]))
    # sum of axle roll moments = m a_y h_cg (lateral d'Alembert force) + m_s g h' phi (CG shifted by roll)
    total = (lt.transfer * t).sum()
    expect = v.total_mass * G * v.cg[2] + v.sprung_mass * G * h_arm * lt.roll_angle
    assert total == pytest.approx(expect, rel=1e-9)
    assert 0.3 < lt.front_share < 0.7
    # the elastic roll moments split like the axles' roll stiffness (both see the one body roll angle)
    m_el = lt.elastic * t
    assert m_el[0] / m_el.sum() == pytest.approx(lt.roll_stiffness[0] / lt.roll_stiffness.sum(), rel=1e-9)
    # roll axis through the sprung CG: no roll moment arm, no roll, all the sprung transfer goes through the links
    ground = lateral_load_transfer(lm, G, np.full(2, cg_s[2]))
    assert np.abs(ground.elastic).max() < 1e-9 and ground.roll_angle == pytest.approx(0.0, abs=1e-12)


def test_roll_stiffness_matches_wheel_rates(lm):
    """Without the ARB, K = k_spring MR^2 t^2 / 2 (MR = damper / wheel travel) within 4 %: the
    rest is the preloaded spring's force times the rocker's changing motion ratio (measured +2.1 %
    front), which the constant-MR formula has no term for."""
    from fsae_wheelload.physics.geometry import corner_geometry_figures
    no_arb = copy.copy(lm)
    no_arb.arb = np.zeros(4)
    k = suspension_roll_stiffness(no_arb)
    v = lm.vehicle
    fig = corner_geometry_figures(v)
    for a, (axle, c) in enumerate(((v.front, "fl"), (v.rear, "rl"))):
        mr = fig[c]["motion_ratio"]
        expect = axle.springs.spring_rate * mr**2 * axle.track**2 / 2
        assert k[a] == pytest.approx(expect, rel=0.04), (c, k[a], expect)
    assert np.all(suspension_roll_stiffness(lm) > k)  # the bar adds roll stiffness


def test_stiffer_front_bar_moves_transfer_forward_and_tyres_soften(lm, H_RC):
    base = lateral_load_transfer(lm, G, H_RC)
    stiff = copy.copy(lm)
    stiff.arb = lm.arb * np.array([2.0, 2.0, 1.0, 1.0])
    assert lateral_load_transfer(stiff, G, H_RC).front_share > base.front_share
    soft = lateral_load_transfer(lm, G, H_RC, tyre_stiffness=lm.vehicle.tyre.vertical_stiffness)
    assert np.all(soft.roll_stiffness < base.roll_stiffness)
    assert soft.roll_angle > base.roll_angle
