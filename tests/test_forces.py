"""Force elements and Magic Formula tyre: hand numbers from models/fs_car, MF characteristics."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from fsae_wheelload.physics import forces as F
from fsae_wheelload.physics.vehicle import load_vehicle

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def car():
    return load_vehicle(ROOT / "models/fs_car/vehicle.toml")


@pytest.fixture(scope="module")
def sd(car):
    return car.front.springs


@pytest.fixture(scope="module")
def tyre(car):
    return car.tyre


# ----------------------------------------------------------------------------- damper axis


def test_spring_hand_numbers_and_unseating(sd):
    # front: 35 N/mm, 548 N preload -> unseats at x_d = -15.66 mm
    assert F.spring_force(sd, 0.0) == pytest.approx(548.0)
    assert F.spring_force(sd, 0.010) == pytest.approx(898.0)
    assert F.spring_force(sd, -0.010) == pytest.approx(198.0)
    assert F.spring_force(sd, -548.0 / 35e3) == pytest.approx(0.0, abs=1e-9)
    assert F.spring_force(sd, -0.025) == 0.0  # full droop: no pull


def test_damper_table_values(sd):
    # bump 50 -> 100 mm/s: 420 -> 560 N; rebound 200 -> 400 mm/s: 1050 -> 1450 N
    assert F.damper_force(sd, 0.075) == pytest.approx(490.0)
    assert F.damper_force(sd, 0.025) == pytest.approx(250.0)
    assert F.damper_force(sd, -0.300) == pytest.approx(-1250.0)
    assert F.damper_force(sd, -0.025) == pytest.approx(-350.0)
    # extrapolation with the last segment's slope: (1100 - 760) / 0.2 = 1700 N s/m
    assert F.damper_force(sd, 0.600) == pytest.approx(1100.0 + 1700.0 * 0.2)
    assert F.damper_force(sd, -0.600) == pytest.approx(-(1450.0 + 2000.0 * 0.2))


def test_damper_continuous_and_signed_at_zero(sd):
    assert F.damper_force(sd, 0.0) == 0.0
    eps = 1e-9
    assert abs(F.damper_force(sd, eps)) < 1e-4 and abs(F.damper_force(sd, -eps)) < 1e-4
    v = np.linspace(-1.0, 1.0, 20001)
    f = F.damper_force(sd, v)
    assert np.all(np.sign(f) == np.sign(v))
    assert np.max(np.abs(np.diff(f))) < 2.0e4 * (v[1] - v[0])  # no jumps, slopes are < 2e4 N s/m
    assert np.all(np.diff(f) > 0)  # monotone: a damper always resists


def test_bumpstop(sd):
    assert F.bumpstop_force(sd, 0.021) == 0.0
    assert F.bumpstop_force(sd, 0.022) == 0.0
    # 5 mm into the stop: 150 N/mm * 5 mm + 5 N/mm^3 * 125 mm^3 = 750 + 625
    assert F.bumpstop_force(sd, 0.027) == pytest.approx(1375.0)


def test_damper_axis_force_sums(sd):
    x, v = 0.027, 0.075
    expected = (548 + 35e3 * x) + 490.0 + 1375.0 + 123.0
    assert F.damper_axis_force(sd, x, v, arb_equivalent=123.0) == pytest.approx(expected)
    assert F.damper_axis_force(sd, 0.0, 0.0) == pytest.approx(548.0)


def test_derivs_match_finite_differences(sd):
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.03, 0.035, 500)
    v = rng.uniform(-0.6, 0.6, 500)
    h = 1e-7
    dfdx, dfdv = F.damper_axis_force_derivs(sd, x, v)
    fd_x = (F.damper_axis_force(sd, x + h, v) - F.damper_axis_force(sd, x - h, v)) / (2 * h)
    fd_v = (F.damper_axis_force(sd, x, v + h) - F.damper_axis_force(sd, x, v - h)) / (2 * h)
    # keep away from kinks (unseating, contact, table points) where FD straddles two slopes
    kinks_x = np.array([-sd.spring_preload / sd.spring_rate, sd.bumpstop_gap])
    kinks_v = np.concatenate([sd.bump_velocity, -sd.rebound_velocity])
    ok_x = np.min(np.abs(x[:, None] - kinks_x), axis=1) > 1e-5
    ok_v = np.min(np.abs(v[:, None] - kinks_v), axis=1) > 1e-5
    np.testing.assert_allclose(dfdx[ok_x], fd_x[ok_x], rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(dfdv[ok_v], fd_v[ok_v], rtol=1e-5, atol=1e-3)
    # spot values: unseated spring has no rate; first bump segment 250 N / 25 mm/s
    dx, dv = F.damper_axis_force_derivs(sd, -0.025, 0.0)
    assert dx == 0.0 and dv == pytest.approx(1e4)
    dx, _ = F.damper_axis_force_derivs(sd, 0.027, 0.0)
    assert dx == pytest.approx(35e3 + 150e3 + 3 * 5e9 * 0.005**2)


def test_damper_axis_batched_shapes(car):
    rng = np.random.default_rng(1)
    x = rng.uniform(-0.03, 0.03, (64, 4))
    v = rng.uniform(-0.5, 0.5, (64, 4))
    for sd in (car.front.springs, car.rear.springs):
        assert F.damper_axis_force(sd, x, v).shape == (64, 4)
        assert F.damper_axis_force(sd, x, v, arb_equivalent=np.zeros(4)).shape == (64, 4)
        dx, dv = F.damper_axis_force_derivs(sd, x, 0.1)
        assert dx.shape == dv.shape == (64, 4)
        # same answer as one sample at a time
        assert F.damper_axis_force(sd, x[3, 2], v[3, 2]) == pytest.approx(F.damper_axis_force(sd, x, v)[3, 2])


# ----------------------------------------------------------------------------- slips


def test_slip_helpers_signs():
    # wheel sliding to the right (vy < 0) while pointing straight: alpha > 0 -> Fy > 0 (left)
    assert F.slip_angle(0.0, 20.0, -1.0) == pytest.approx(np.arctan2(1.0, 20.0))
    assert F.slip_angle(0.05, 20.0, 0.0) == pytest.approx(0.05)
    assert np.isfinite(F.slip_angle(0.0, 0.0, 0.3))  # standstill: bounded
    assert F.slip_ratio(110.0, 0.2, 20.0) == pytest.approx(0.1)  # driving
    assert F.slip_ratio(90.0, 0.2, 20.0) == pytest.approx(-0.1)  # braking
    assert F.slip_ratio(5.0, 0.2, 0.0) == pytest.approx(2.0)  # v_min = 0.5 m/s at standstill
    assert F.slip_ratio(0.0, 0.2, 0.0) == 0.0


# ----------------------------------------------------------------------------- Magic Formula


def test_mf_zero_crossings_and_odd_symmetry(tyre):
    fx, fy, mz = F.magic_formula(tyre, 0.0, 0.0, 800.0)
    assert fx == 0.0 and fy == 0.0 and mz == 0.0
    s = np.linspace(0.0, 0.5, 101)
    fz = np.array([300.0, 800.0, 1500.0])[:, None]
    _, fy_p, mz_p = F.magic_formula(tyre, 0.0, s, fz)
    _, fy_m, mz_m = F.magic_formula(tyre, 0.0, -s, fz)
    np.testing.assert_allclose(fy_m, -fy_p, atol=1e-9)
    np.testing.assert_allclose(mz_m, -mz_p, atol=1e-12)
    fx_p, _, _ = F.magic_formula(tyre, s, 0.0, fz)
    fx_m, _, _ = F.magic_formula(tyre, -s, 0.0, fz)
    np.testing.assert_allclose(fx_m, -fx_p, atol=1e-9)
    assert np.all(fy_p[:, 1:] > 0) and np.all(fx_p[:, 1:] > 0)  # alpha > 0 -> Fy > 0
    assert np.all(mz_p[:, 1:] < 0)  # self-aligning


@pytest.mark.parametrize("fz", [200.0, 800.0, 1400.0, 2500.0])
def test_mf_peaks_equal_D_and_match_helper(tyre, fz):
    dfz = (fz - tyre.fz0) / tyre.fz0
    dy = (tyre.pdy1 + tyre.pdy2 * dfz) * fz
    dx = (tyre.pdx1 + tyre.pdx2 * dfz) * fz
    a = np.linspace(0.0, 0.6, 200001)
    _, fy, _ = F.magic_formula(tyre, 0.0, a, fz)
    assert np.max(np.abs(fy)) == pytest.approx(dy, rel=1e-3)
    a_pk, fy_pk = F.peak_lateral(tyre, fz)
    assert fy_pk == pytest.approx(dy, rel=1e-12)
    assert a_pk == pytest.approx(a[np.argmax(fy)], abs=2 * (a[1] - a[0]))
    # the helper's peak really is the value there
    assert F.magic_formula(tyre, 0.0, a_pk, fz)[1] == pytest.approx(dy, rel=1e-9)
    k = np.linspace(0.0, 1.0, 200001)
    fx, _, _ = F.magic_formula(tyre, k, 0.0, fz)
    assert np.max(fx) == pytest.approx(dx, rel=1e-3)
    k_pk, fx_pk = F.peak_longitudinal(tyre, fz)
    assert k_pk == pytest.approx(k[np.argmax(fx)], abs=2 * (k[1] - k[0]))
    assert fx_pk == pytest.approx(dx)


def test_mf_load_dependence(tyre):
    fz = np.linspace(100.0, 3000.0, 60)
    _, mu_pk = F.peak_lateral(tyre, fz)
    assert tyre.pdy2 < 0 and np.all(np.diff(mu_pk / fz) < 0)  # load sensitivity
    assert np.all(np.diff(mu_pk) > 0)  # but more load still gives more force
    ky = F.lateral_stiffness(tyre, fz)
    fz_sat = tyre.pky2 * tyre.fz0
    rising = fz < fz_sat
    assert np.all(np.diff(ky[rising]) > 0)
    assert np.all(np.diff(np.diff(ky[rising])) < 0)  # concave while rising: saturates
    assert np.argmax(ky) in (np.sum(rising) - 1, np.sum(rising))  # peak at Fz = pky2 fz0
    assert np.max(ky) <= tyre.pky1 * tyre.fz0 * (1 + 1e-12)
    # Ky really is the slope at the origin
    h = 1e-6
    for f in (300.0, 800.0, 1500.0):
        slope = (F.magic_formula(tyre, 0.0, h, f)[1] - F.magic_formula(tyre, 0.0, -h, f)[1]) / (2 * h)
        assert slope == pytest.approx(F.lateral_stiffness(tyre, f), rel=1e-6)
        slope_x = (F.magic_formula(tyre, h, 0.0, f)[0] - F.magic_formula(tyre, -h, 0.0, f)[0]) / (2 * h)
        assert slope_x == pytest.approx(F.longitudinal_stiffness(tyre, f), rel=1e-6)


def test_combined_slip_reduces_forces(tyre):
    _, fy0, _ = F.magic_formula(tyre, 0.0, 0.08, 800.0)
    for k in (0.05, -0.05, 0.2):
        fx, fy, _ = F.magic_formula(tyre, k, 0.08, 800.0)
        assert 0 < fy < fy0
        assert fy == pytest.approx(fy0 * np.cos(np.arctan(tyre.rby1 * k)))
    fx0, _, _ = F.magic_formula(tyre, 0.1, 0.0, 800.0)
    fx, _, _ = F.magic_formula(tyre, 0.1, 0.1, 800.0)
    assert 0 < fx < fx0


def test_aligning_moment_trail(tyre):
    _, fy, mz = F.magic_formula(tyre, 0.0, 0.01, 800.0)
    t = tyre.trail0 * np.cos(np.arctan(tyre.qbz1 * 0.01))
    assert mz == pytest.approx(-t * fy)
    _, fy4, mz4 = F.magic_formula(tyre, 0.0, 0.01, 3200.0)
    assert -mz4 / fy4 == pytest.approx(2.0 * t)  # trail ~ sqrt(Fz / fz0)


def test_lifted_wheel_gives_zeros_without_nan(tyre):
    fz = np.array([0.0, -50.0, -0.0, 1e-300, 800.0])
    with np.errstate(divide="raise", invalid="raise", over="raise"):
        fx, fy, mz = F.magic_formula(tyre, 0.1, 0.1, fz)
    for arr in (fx, fy, mz):
        assert np.all(np.isfinite(arr))
        assert np.all(arr[:3] == 0.0)
    assert abs(fy[3]) < 1e-290 and fy[4] > 0
    assert np.all(F.lateral_stiffness(tyre, fz[:3]) == 0.0)
    a_pk, f_pk = F.peak_lateral(tyre, fz[:3])
    assert np.all(f_pk == 0.0) and np.all(np.isinf(a_pk))
    assert np.all(F.rolling_resistance_force(tyre, fz[:3], 10.0) == 0.0)
    # a NaN load is bad data, not a lift: it must stay visible
    assert np.isnan(F.magic_formula(tyre, 0.0, 0.1, np.nan)[1])


def test_mf_batched_shapes(tyre):
    rng = np.random.default_rng(2)
    k = rng.uniform(-0.2, 0.2, (50, 4))
    a = rng.uniform(-0.2, 0.2, (50, 4))
    fz = rng.uniform(-100.0, 2000.0, (50, 4))
    fx, fy, mz = F.magic_formula(tyre, k, a, fz)
    assert fx.shape == fy.shape == mz.shape == (50, 4)
    one = F.magic_formula(tyre, k[7, 1], a[7, 1], fz[7, 1])
    assert one[1] == pytest.approx(fy[7, 1]) and one[0] == pytest.approx(fx[7, 1])
    # broadcasting a per-corner load against a slip sweep
    fx, fy, mz = F.magic_formula(tyre, 0.0, np.linspace(-0.2, 0.2, 9)[:, None], fz[0])
    assert fy.shape == (9, 4)
    assert F.peak_lateral(tyre, fz)[0].shape == (50, 4)
    assert F.lateral_stiffness(tyre, fz).shape == (50, 4)
    assert F.slip_angle(np.zeros(4), np.full((50, 1), 10.0), a).shape == (50, 4)


def test_peak_helper_for_other_curvatures(tyre):
    # E > 0 (concave argument) and E at the clamp still give the true peak
    for e in (0.5, 0.95, 3.0):
        t = dataclasses.replace(tyre, pey1=e)
        a_pk, f_pk = F.peak_lateral(t, 800.0)
        a = np.linspace(0.0, 1.5, 300001)
        fy = F.magic_formula(t, 0.0, a, 800.0)[1]
        if np.isfinite(a_pk):
            assert a_pk == pytest.approx(a[np.argmax(fy)], abs=2 * (a[1] - a[0]))
            assert f_pk == pytest.approx(np.max(fy), rel=1e-6)
        else:  # no interior peak (E clamped to 1, target unreachable): f_pk is the asymptote
            assert e >= 1.0 and np.max(fy) <= f_pk * (1 + 1e-12)


def test_rolling_resistance(tyre):
    assert F.rolling_resistance_force(tyre, 800.0, 20.0) == pytest.approx(-0.015 * 800.0)
    assert F.rolling_resistance_force(tyre, 800.0, -20.0) == pytest.approx(0.015 * 800.0)
    assert F.rolling_resistance_force(tyre, 800.0, 0.0) == 0.0
