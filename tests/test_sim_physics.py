"""Simulator validation: statics, static asymmetry, steady load transfer, braking, step steer,
convergence. The measurements live in tools/sim/validation.py (also `python -m tools.sim validate`,
the table in docs/simulator.md); here each one must pass."""

import pytest

from tools.sim import validation as V


@pytest.fixture(scope="module")
def sim():
    return V.fs_simulator()


def _passes(check: V.Check) -> None:
    assert check.ok, (check.name, check.measured, check.reference, check.values)


def test_static_loads_match_runtime_statics(sim):
    _passes(V.static_loads(sim))


def test_static_cg_offset_moves_load_by_the_roll_stiffness_split(sim):
    _passes(V.static_cg_offset(sim))


def test_perch_offset_changes_only_the_cross_weight(sim):
    _passes(V.perch_offset(sim))


def test_sum_at_speed_includes_downforce(sim):
    _passes(V.sum_at_speed(sim))


@pytest.mark.parametrize("radius, v", [(15.0, 7.5), (9.125, 8.0)])  # 0.38 g; 0.71 g on the FS skidpad radius
def test_steady_skidpad_lateral_load_transfer(sim, radius, v):
    _passes(V.skidpad_transfer(sim, radius, v))


def test_straight_line_braking_transfer(sim):
    _passes(V.braking_transfer(sim))


def test_step_steer_settles_at_the_drivers_friction_circle(sim):
    _passes(V.step_steer(sim))


def test_coast_down_matches_the_closed_form(sim):
    """Independent of the package statics: drag + rolling resistance + spin inertia, solved by hand."""
    _passes(V.coast_down(sim))


def test_lateral_momentum_balance_in_the_skidpad(sim):
    """Independent of the package statics: m a_y (IMU) = sum of the tyres' body-frame Fy."""
    _passes(V.lateral_momentum(sim))


def test_coast_down_check_can_fail(sim):
    """The closed form is sharp: a reference that forgets the rolling resistance (drag alone,
    u = u0 / (1 + a u0 t)) misses the simulated car by 5x the check's 2 % limit."""
    c = V.coast_down(sim)
    m_eff = sim.m + float((sim.Iw / sim.R**2).sum())
    u_drag_only = 25.0 / (1 + sim.drag_coef / m_eff * 25.0 * 12.0)
    assert abs(u_drag_only - c.values["u_end"]) / (25.0 - c.values["u_end"]) > 0.05  # measured 0.106


@pytest.mark.parametrize("cls", "ABCD")
def test_iso8608_psd(cls):
    _passes(V.road_psd(cls))


def test_halving_the_step_changes_rms_fz_below_1pct():
    _passes(V.step_halving())


def test_a_failing_measurement_fails(sim):
    """The pass rule is real: the old, incomplete reference (rigid tyres, no rack) is more than
    3 % off the same simulated skidpad, so a check against it would fail."""
    import numpy as np

    check = V.skidpad_transfer(sim, 15.0, 7.5)
    _, fz = V.with_sim_arb(sim).steady_state(speed=7.5, accel_y=check.values["ay"])
    old = V.half_diff(fz)
    assert check.ok and np.any(np.abs(np.array(check.values["measured"]) - old) / old > 0.03)
