"""Vehicle catalog (models/*/vehicle.toml) and the loader's validation messages.

Every file must load, be self-consistent (mass, CG, wheelbase, mirrored right side) and its
linkage must close over the whole travel x rack range. Broken copies written to tmp_path must
fail with a VehicleConfigError that names the file, the dotted key and what was expected.
"""

from __future__ import annotations

import math
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

from fsae_wheelload.physics.kinematics import CornerKinematics, TravelError
from fsae_wheelload.physics.vehicle import G, VehicleConfigError, load_vehicle

MODELS = Path(__file__).resolve().parents[1] / "models"
FILES = sorted(MODELS.glob("*/vehicle.toml"))
PASSENGER = ("sedan", "compact", "suv", "sports_car", "van")
RACK = 0.050  # m, passenger rack travel each way swept by the kinematic checks


def _raw(path: Path) -> dict:
    return tomllib.loads(path.read_text())


# ----------------------------------------------------------------------------- text surgery


def _table_span(text: str, table: str) -> tuple[int, int]:
    """Character span of the body of [table] (up to the next header)."""
    m = re.search(rf"^\[{re.escape(table)}\][^\n]*\n", text, flags=re.MULTILINE)
    assert m, f"no [{table}] in the file"
    nxt = re.search(r"^\[", text[m.end():], flags=re.MULTILINE)
    return m.end(), m.end() + (nxt.start() if nxt else len(text) - m.end())


def edit(text: str, table: str, key: str, value: str | None) -> str:
    """Replace `key = ...` inside [table] by `key = value`, or delete the line when value is None."""
    a, b = _table_span(text, table)
    body, n = re.subn(rf"^{re.escape(key)}\s*=.*\n", "" if value is None else f"{key} = {value}\n",
                      text[a:b], count=1, flags=re.MULTILINE)
    assert n == 1, f"no {key} in [{table}]"
    return text[:a] + body + text[b:]


def vec(p) -> str:
    return "[" + ", ".join(repr(float(x)) for x in p) + "]"


@pytest.fixture(scope="module")
def sedan_text() -> str:
    return (MODELS / "sedan" / "vehicle.toml").read_text()


def write(tmp_path: Path, text: str, name: str = "vehicle.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


# ----------------------------------------------------------------------------- the catalog


def test_catalog_has_the_passenger_cars():
    names = {p.parent.name for p in FILES}
    assert set(PASSENGER) <= names
    assert "fs_car" in names


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.parent.name)
def test_every_model_loads_and_is_consistent(path: Path):
    v = load_vehicle(path)
    raw = _raw(path)
    assert v.name == raw.get("name", path.parent.name)
    assert len(v.file_hash) == 16
    # mass and CG
    assert v.total_mass == pytest.approx(raw["mass"]["total_mass_kg"])
    assert 0 < v.sprung_mass < v.total_mass
    np.testing.assert_allclose(v.cg, np.array(raw["mass"]["cg_mm"]) * 1e-3)
    x_f = v.front.left.points["wheel_centre"][0]
    x_r = v.rear.left.points["wheel_centre"][0]
    assert x_r < v.cg[0] < x_f
    assert abs(v.cg[1]) < 1e-3 and 0 < v.cg[2] < 1.0
    # wheelbase: as written, and from the wheel centres; front axle at the origin
    assert v.wheelbase == pytest.approx(raw["mass"]["wheelbase_mm"] * 1e-3, abs=2e-3)
    assert abs(x_f) < 5e-3
    # the linkage statics put the CG's axle loads on the ground (lever rule about the axles),
    # from the vehicle file's hard points, springs and masses alone
    from fsae_wheelload.physics.equilibrium import LinkageModel
    from fsae_wheelload.physics.lut import lut_for

    _, fz = LinkageModel(v, lut_for(v)).static_state()
    wf = v.total_mass * G * (v.cg[0] - x_r) / (x_f - x_r)
    assert fz[:2].sum() == pytest.approx(wf, rel=5e-3)
    assert fz.sum() == pytest.approx(v.total_mass * G, rel=1e-6)
    # ground, wheels, units
    for c in v.corners:
        assert c.points["wheel_centre"][2] == pytest.approx(c.loaded_radius, abs=2e-3)
        assert c.travel_min < 0 < c.travel_max
    assert v.front.left.steered and not v.rear.left.steered
    assert v.front.springs.arb_rate >= 0 and v.rear.springs.arb_rate >= 0


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.parent.name)
def test_right_side_mirrors_left(path: Path):
    v = load_vehicle(path)
    m = np.array([1.0, -1.0, 1.0])
    for ax in v.axles:
        L, R = ax.left, ax.right
        assert (L.name[1], R.name[1]) == ("l", "r") and L.side == 1.0 and R.side == -1.0
        assert set(L.points) == set(R.points)
        for k in L.points:
            np.testing.assert_allclose(R.points[k], L.points[k] * m, err_msg=k)
        np.testing.assert_allclose(R.damper_chassis, L.damper_chassis * m)
        np.testing.assert_allclose(R.attach_point, L.attach_point * m)
        assert (R.actuation, R.attach, R.loaded_radius, R.travel_min, R.travel_max) == \
               (L.actuation, L.attach, L.loaded_radius, L.travel_min, L.travel_max)
        if L.rocker is not None:
            for f in ("pivot_a", "pivot_b", "pushrod_inner", "damper_point"):
                np.testing.assert_allclose(getattr(R.rocker, f), getattr(L.rocker, f) * m)
        assert ax.track == pytest.approx(2 * L.points["wheel_centre"][1])


def test_explicit_right_table_equals_the_mirror(tmp_path, sedan_text):
    """An explicit [front.right] holding the mirrored points gives the same corner."""
    v0 = load_vehicle(MODELS / "sedan" / "vehicle.toml")
    L = v0.front.left
    m = np.array([1.0, -1.0, 1.0]) * 1e3
    lines = ["", "[front.right]", f"tyre_loaded_radius_mm = {L.loaded_radius * 1e3!r}", "",
             "[front.right.hardpoints_mm]"]
    lines += [f"{k} = {vec(p * m)}" for k, p in L.points.items()]
    lines += ["", "[front.right.actuation]", f'type = "{L.actuation}"', f'attach = "{L.attach}"',
              f"damper_lower_mm = {vec(L.attach_point * m)}", f"damper_chassis_mm = {vec(L.damper_chassis * m)}",
              "", "[front.right.travel]", f"damper_min_mm = {L.travel_min * 1e3!r}",
              f"damper_max_mm = {L.travel_max * 1e3!r}", ""]
    v = load_vehicle(write(tmp_path, sedan_text + "\n".join(lines)))
    for k in L.points:
        np.testing.assert_allclose(v.front.right.points[k], v0.front.right.points[k], atol=1e-12)
    np.testing.assert_allclose(v.front.right.attach_point, v0.front.right.attach_point, atol=1e-12)


# ----------------------------------------------------------------------------- passenger design


def _static_corner_loads(v) -> tuple[float, float]:
    x_r = v.rear.left.points["wheel_centre"][0]
    wf = v.total_mass * G * (v.cg[0] - x_r) / v.wheelbase / 2
    return wf, v.total_mass * G / 2 - wf


@pytest.mark.parametrize("name", PASSENGER)
def test_passenger_linkage_closes_over_travel_and_rack(name: str):
    v = load_vehicle(MODELS / name / "vehicle.toml")
    assert v.kind == "passenger"
    for ax in v.axles:
        assert ax.left.actuation == "direct" and ax.left.rocker is None
        for c in (ax.left, ax.right):
            k = CornerKinematics(c)
            xd = np.linspace(c.travel_min, c.travel_max, 25)
            racks = np.linspace(-RACK, RACK, 5) if c.steered else np.zeros(1)
            XD, XA = np.meshgrid(xd, racks)
            p = k.solve(XD.ravel(), XA.ravel())  # raises TravelError if any state does not close
            wt = k.wheel_travel(p).reshape(XD.shape)
            assert np.all(np.isfinite(wt))
            mr = np.gradient(wt, xd, axis=1)  # wheel travel per damper travel
            assert np.all(mr > 0.8) and np.all(mr < 2.2), (c.name, mr.min(), mr.max())
            # smooth: no kinks, the ratio changes by < 10 % over the whole travel
            assert np.all(np.ptp(mr, axis=1) < 0.1 * mr.mean()), (c.name, np.ptp(mr, axis=1))
            assert np.max(np.abs(np.diff(mr, 2, axis=1))) < 0.01
            # straight ahead: camber goes negative in bump, bump steer < 0.5 deg over the travel
            i = int(np.argmin(np.abs(racks)))
            cam = np.degrees(k.camber(p, c.side)).reshape(XD.shape)[i]
            steer = np.degrees(k.steer_angle(p, c.side)).reshape(XD.shape)[i]
            assert cam[-1] < -0.5 and cam[-1] < cam[len(xd) // 2], (c.name, cam)
            assert np.ptp(steer) < 0.5, (c.name, np.ptp(steer))
            if c.steered:  # the rack steers the wheel, both ways
                st_all = np.degrees(k.steer_angle(p, c.side)).reshape(XD.shape)
                assert np.ptp(st_all[:, len(xd) // 2]) > 30.0


@pytest.mark.parametrize("name", PASSENGER)
def test_passenger_springs_hold_design_ride_height(name: str):
    """preload ~ (static corner load - unsprung weight) * MR, ride frequency in the passenger band."""
    v = load_vehicle(MODELS / name / "vehicle.toml")
    loads = _static_corner_loads(v)
    band = {"sports_car": (1.6, 2.1)}.get(name, (1.1, 1.65))
    for ax, W in zip(v.axles, loads):
        k = CornerKinematics(ax.left)
        xd = np.array([-1e-4, 0.0, 1e-4])
        mr = np.gradient(k.wheel_travel(k.solve(xd)), xd)[1]
        need = (W - ax.unsprung_mass * G) * mr
        assert ax.springs.spring_preload == pytest.approx(need, rel=0.02), (ax.name, need)
        k_w = ax.springs.spring_rate / mr**2
        kt = v.tyre.vertical_stiffness
        k_ride = k_w * kt / (k_w + kt)
        f = math.sqrt(k_ride / (W / G - ax.unsprung_mass)) / (2 * math.pi)
        assert band[0] < f < band[1], (ax.name, f)
        # low-speed damping 0.25..0.6 of critical at the wheel (bump and rebound)
        c_crit = 2 * math.sqrt(k_ride * (W / G - ax.unsprung_mass))
        for vel, force in ((ax.springs.bump_velocity, ax.springs.bump_force),
                           (ax.springs.rebound_velocity, ax.springs.rebound_force)):
            c_w = np.interp(0.05, vel, force) / 0.05 / mr**2
            assert 0.25 < c_w / c_crit < 0.6, (ax.name, c_w / c_crit)
        assert 35 <= ax.unsprung_mass <= 60
        assert 0 < ax.springs.bumpstop_gap < ax.left.travel_max
    assert 4000 <= v.tyre.fz0 <= 6000 and 1.0e5 <= v.tyre.vertical_stiffness <= 3.0e5


def test_direct_damper_variants_are_exercised():
    attach = {(p.parent.name, ax.name): ax.left.attach
              for p in FILES for ax in load_vehicle(p).axles if ax.left.actuation == "direct"}
    assert "upright" in attach.values() and "uca" in attach.values() and "lca" in attach.values()


# ----------------------------------------------------------------------------- validation errors


def _expect(path: Path, key: str, expected: str) -> str:
    """Message pattern: file, quoted dotted key, then 'expected ...'."""
    return rf"^{re.escape(str(path))}: key '{re.escape(key)}': expected .*{expected}"


BROKEN = [
    # id, table, key, new value (None: delete), key in the message, expected-text pattern
    ("missing_hardpoint", "front.hardpoints_mm", "u1", None, "front.hardpoints_mm.u1",
     r"3 numbers in mm, got 'nothing \(missing\)'"),
    ("nan_number", "mass", "total_mass_kg", "nan", "mass.total_mass_kg", r"a finite number in kg, got nan"),
    ("nan_in_vector", "rear.hardpoints_mm", "l2", "[-2960.0, nan, 160.2]", "rear.hardpoints_mm.l2",
     r"a list of 3 finite numbers in mm"),
    ("inf_number", "front.spring", "preload_n", "inf", "front.spring.preload_n", r"a finite number in N, got inf"),
    ("string_for_number", "front.spring", "rate_n_per_mm", '"65.6"', "front.spring.rate_n_per_mm",
     r"a finite number in N/mm, got '65.6'"),
    ("bool_for_number", "tyre", "pdy1", "true", "tyre.pdy1", r"a finite number, got True"),
    ("short_vector", "front.actuation", "damper_chassis_mm", "[-70.0, 532.3]", "front.actuation.damper_chassis_mm",
     r"a list of 3 finite numbers in mm"),
    ("out_of_range", "mass", "total_mass_kg", "20000.0", "mass.total_mass_kg", r"a number in \[50, 5000\] kg"),
    ("travel_wrong_way_round", None, None, None, "front.travel.damper_min_mm", r"damper_min_mm < 0 < damper_max_mm"),
    ("damper_table_lengths", "front.damper", "bump_force_n", "[0.0, 105.0, 210.0, 425.0, 575.0, 870.0]",
     "front.damper.bump_force_n", r"as many entries as 'bump_velocity_mm_s' \(7\), got 6"),
    ("damper_velocities_not_ascending", "rear.damper", "rebound_velocity_mm_s",
     "[0.0, 25.0, 50.0, 50.0, 200.0, 400.0, 800.0]", "rear.damper.rebound_velocity_mm_s",
     r"strictly ascending velocities starting at 0"),
    ("cg_ahead_of_front_axle", "mass", "cg_mm", "[100.0, 0.0, 540.0]", "mass.cg_mm", r"a CG between the axles"),
    ("cg_behind_rear_axle", "mass", "cg_mm", "[-2800.0, 0.0, 540.0]", "mass.cg_mm", r"a CG between the axles"),
    ("wheelbase_mismatch", "mass", "wheelbase_mm", "2700.0", "mass.wheelbase_mm",
     r"the wheel-centre x distance 2750.0 mm"),
    ("bad_attach", "rear.actuation", "attach", '"rocker"', "rear.actuation.attach", r"one of 'lca', 'uca', 'upright'"),
    ("bad_drive", "drivetrain", "drive", '"4wd"', "drivetrain.drive", r"one of 'rwd', 'fwd', 'awd', got '4wd'"),
    ("pushrod_without_rocker", "front.actuation", "type", '"pushrod"', "front.actuation.pushrod_outer_mm",
     r"3 numbers in mm, got 'nothing \(missing\)'"),
    ("missing_table", None, None, None, "rear.spring", r"a table"),
]


def _break(text: str, case: tuple) -> str:
    cid, table, key, value = case[:4]
    if cid == "travel_wrong_way_round":
        text = edit(text, "front.travel", "damper_min_mm", "62.0")
        return edit(text, "front.travel", "damper_max_mm", "-69.0")
    if cid == "missing_table":
        a, b = _table_span(text, "rear.spring")
        return text[:a].replace("[rear.spring]\n", "") + text[b:]
    return edit(text, table, key, value)


@pytest.mark.parametrize("case", BROKEN, ids=[c[0] for c in BROKEN])
def test_broken_file_names_file_key_and_expected(tmp_path, sedan_text, case):
    path = write(tmp_path, _break(sedan_text, case))
    with pytest.raises(VehicleConfigError, match=_expect(path, case[4], case[5])):
        load_vehicle(path)


def test_coincident_pivots(tmp_path, sedan_text):
    u1 = _raw(MODELS / "sedan" / "vehicle.toml")["front"]["hardpoints_mm"]["u1"]
    path = write(tmp_path, edit(sedan_text, "front.hardpoints_mm", "u2", vec(u1)))
    with pytest.raises(VehicleConfigError,
                       match=_expect(path, "front.hardpoints_mm.u1", r"at least 1 mm away from 'u2' \(coincident")):
        load_vehicle(path)


def test_collinear_pivot(tmp_path, sedan_text):
    """Lower ball joint s3 on the l1-l2 hinge axis: the LCA cannot carry the upright."""
    hp = _raw(MODELS / "sedan" / "vehicle.toml")["rear"]["hardpoints_mm"]
    l1, l2 = np.array(hp["l1"]), np.array(hp["l2"])
    s3 = l1 + 0.4 * (l2 - l1)
    path = write(tmp_path, edit(sedan_text, "rear.hardpoints_mm", "s3", vec(s3)))
    with pytest.raises(VehicleConfigError,
                       match=_expect(path, "rear.hardpoints_mm.s3", r"5 mm off the l1-l2 axis \(collinear")):
        load_vehicle(path)


def test_unreadable_file(tmp_path):
    missing = tmp_path / "nope" / "vehicle.toml"
    with pytest.raises(VehicleConfigError, match=rf"^{re.escape(str(missing))}: cannot read vehicle file"):
        load_vehicle(missing)
    with pytest.raises(VehicleConfigError, match=rf"^{re.escape(str(tmp_path))}: cannot read vehicle file"):
        load_vehicle(tmp_path)  # a directory


def test_invalid_toml(tmp_path, sedan_text):
    path = write(tmp_path, sedan_text.replace("[front.spring]", "[front.spring", 1))
    with pytest.raises(VehicleConfigError, match=rf"^{re.escape(str(path))}: not valid TOML \(.*line"):
        load_vehicle(path)
    binary = tmp_path / "latin1.toml"
    binary.write_bytes(b'name = "caf\xe9"\n')
    with pytest.raises(VehicleConfigError, match=rf"^{re.escape(str(binary))}: not valid TOML"):
        load_vehicle(binary)


# ----------------------------------------------------------------------------- reach


def test_link_that_cannot_reach_at_full_travel(tmp_path):
    """Travel limits beyond what the geometry allows load, but the closure refuses them clearly.

    The sports car's front damper sits on the short upper arm: it cannot be compressed by
    200 mm (the arm would have to swing past the damper). Newton must not return NaN or a
    silently wrong pose: TravelError names the corner and the state.
    """
    text = (MODELS / "sports_car" / "vehicle.toml").read_text()
    path = write(tmp_path, edit(text, "front.travel", "damper_max_mm", "200.0"))
    v = load_vehicle(path)  # load_vehicle does not run the kinematics
    c = v.front.left
    assert c.travel_max == pytest.approx(0.2)
    k = CornerKinematics(c)
    with pytest.raises(TravelError, match=r"^corner fl: linkage does not close at x_d = 200\.000 mm, "
                                          r"x_a = 0\.000 mm \(residual .* m\): a link cannot reach"):
        k.solve(x_d=c.travel_max)
    # the same state in a batch with reachable ones: still an error, not NaN rows
    with pytest.raises(TravelError, match=r"x_d = 200\.000 mm"):
        k.solve(np.array([0.0, 0.02, c.travel_max]))
    # within the real reach the corner still closes
    assert np.all(np.isfinite(k.solve(np.array([0.0, 0.04, 0.08])).wheel_centre))


def test_state_outside_declared_travel(tmp_path):
    v = load_vehicle(MODELS / "sedan" / "vehicle.toml")
    c = v.rear.left
    k = CornerKinematics(c)
    with pytest.raises(TravelError, match=r"^corner rl: damper travel x_d = 70\.000 mm is outside \[-72\.0, 65\.0\] mm"):
        k.solve(0.070)
    with pytest.raises(TravelError, match=r"outside"):
        k.solve(np.array([0.0, np.nan]))


# ----------------------------------------------------------------------------- closed gaps
# Behaviour first reported missing by the catalog review, now enforced.


def test_explicit_right_table_on_the_left_side_is_rejected(tmp_path, sedan_text):
    raw = _raw(MODELS / "sedan" / "vehicle.toml")["front"]
    lines = ["", "[front.right]", "tyre_loaded_radius_mm = 310.0", "", "[front.right.hardpoints_mm]"]
    lines += [f"{k} = {vec(p)}" for k, p in raw["hardpoints_mm"].items()]  # NOT mirrored: y > 0
    lines += ["", "[front.right.actuation]"] + [f'{k} = "{v}"' if isinstance(v, str) else f"{k} = {vec(v)}"
                                                 for k, v in raw["actuation"].items()]
    lines += ["", "[front.right.travel]"] + [f"{k} = {v!r}" for k, v in raw["travel"].items()] + [""]
    path = write(tmp_path, sedan_text + "\n".join(lines))
    with pytest.raises(VehicleConfigError, match=r"front\.right\.hardpoints_mm\.wheel_centre"):
        load_vehicle(path)


def test_damper_on_the_hinge_axis_is_a_clear_error(tmp_path, sedan_text):
    hp = _raw(MODELS / "sedan" / "vehicle.toml")["front"]["hardpoints_mm"]
    on_axis = (np.array(hp["l1"]) + np.array(hp["l2"])) / 2
    path = write(tmp_path, edit(sedan_text, "front.actuation", "damper_lower_mm", vec(on_axis)))
    try:
        v = load_vehicle(path)
    except VehicleConfigError:
        return
    with pytest.raises(TravelError):
        CornerKinematics(v.front.left).solve(0.01)


def test_geometry_messages_print_plain_numbers(tmp_path, sedan_text):
    u1 = _raw(MODELS / "sedan" / "vehicle.toml")["front"]["hardpoints_mm"]["u1"]
    path = write(tmp_path, edit(sedan_text, "front.hardpoints_mm", "u2", vec(u1)))
    with pytest.raises(VehicleConfigError) as e:
        load_vehicle(path)
    assert "np.float64" not in str(e.value)


@pytest.mark.parametrize("name", ["fs_car", *PASSENGER])
def test_carrier_angles_of_mirrored_corners_are_opposite_in_heave(name: str):
    """docs/vehicle_toml.md (ARB): raw carrier angles of a mirrored pair are equal and opposite
    in heave, so the bar's L-R difference in raw angles is theta_L + theta_R."""
    v = load_vehicle(MODELS / name / "vehicle.toml")
    xd = np.array([-0.01, 0.01, 0.02])
    for ax in v.axles:
        kl, kr = CornerKinematics(ax.left), CornerKinematics(ax.right)
        pl, pr = kl.solve(xd), kr.solve(xd)
        np.testing.assert_allclose(kl.wheel_travel(pl), kr.wheel_travel(pr), atol=1e-9)
        np.testing.assert_allclose(kl.carrier_angle(pl), -kr.carrier_angle(pr), atol=1e-9)
        assert np.all(np.abs(kl.carrier_angle(pl)) > 1e-3)


def test_misspelt_key_is_rejected_not_defaulted(tmp_path):
    text = (MODELS / "fs_car" / "vehicle.toml").read_text().replace("rate3_n_per_mm3 = 5.0", "rate3_n_per_mm = 5.0", 1)
    bad = tmp_path / "vehicle.toml"
    bad.write_text(text)
    with pytest.raises(VehicleConfigError, match=r"front\.bumpstop\.rate3_n_per_mm'.*unknown key"):
        load_vehicle(bad)
