"""Linkage closure: rigid lengths, symmetry, smoothness, virtual work, travel limits."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fsae_wheelload.physics.kinematics import CornerKinematics, TravelError
from fsae_wheelload.physics.vehicle import load_vehicle

MODELS = Path(__file__).resolve().parents[1] / "models"
FS = load_vehicle(MODELS / "fs_car" / "vehicle.toml")
SEDAN = load_vehicle(MODELS / "sedan" / "vehicle.toml")


def _grid(c, v, n=9):
    xd = np.linspace(c.travel_min, c.travel_max, n)
    xa = np.linspace(-v.rack_travel, v.rack_travel, 7) if c.steered else np.zeros(1)
    XD, XA = np.meshgrid(xd, xa, indexing="ij")
    return XD.ravel(), XA.ravel()


def _dist(a, b):
    return np.linalg.norm(a - b, axis=-1)


@pytest.mark.parametrize("veh", [FS, SEDAN], ids=["fs_car", "sedan"])
def test_rigid_links_keep_their_length_over_travel_and_steer(veh):
    for c in veh.corners:
        k = CornerKinematics(c)
        xd, xa = _grid(c, veh)
        p = k.solve(xd, xa)
        d = c.points
        pairs = [  # (moving point, fixed or moving partner, design length)
            (p.s1, d["u1"], _dist(d["s1"], d["u1"])), (p.s1, d["u2"], _dist(d["s1"], d["u2"])),
            (p.s3, d["l1"], _dist(d["s3"], d["l1"])), (p.s3, d["l2"], _dist(d["s3"], d["l2"])),
            (p.s1, p.s3, _dist(d["s1"], d["s3"])), (p.s2, p.t, _dist(d["s2"], d["t"])),
            (p.s2, p.s1, _dist(d["s2"], d["s1"])), (p.s2, p.s3, _dist(d["s2"], d["s3"])),
            (p.wheel_centre, p.s1, _dist(d["wheel_centre"], d["s1"])),
            (p.wheel_centre, p.s3, _dist(d["wheel_centre"], d["s3"])),
        ]
        if c.rocker is not None:
            r = c.rocker
            pairs += [(p.pushrod_inner, p.attach, _dist(r.pushrod_inner, c.attach_point)),
                      (p.pushrod_inner, r.pivot_a, _dist(r.pushrod_inner, r.pivot_a)),
                      (p.p1, r.pivot_b, _dist(r.damper_point, r.pivot_b)),
                      (p.p1, p.pushrod_inner, _dist(r.damper_point, r.pushrod_inner))]
        for a, b, length in pairs:
            assert np.max(np.abs(_dist(a, b) - length)) < 1e-9
        # the damper length is what the input says
        assert np.max(np.abs(_dist(p.p1, c.damper_chassis) - (k.Ld0 - xd))) < 1e-9
        # the rack moved the inner tie-rod point by exactly x_a
        if c.steered:
            assert np.allclose(p.t[:, 1] - d["t"][1], xa, atol=1e-12)


def test_left_right_mirror_symmetry():
    mirror = np.array([1.0, -1.0, 1.0])
    for left, right in ((FS.front.left, FS.front.right), (FS.rear.left, FS.rear.right)):
        kl, kr = CornerKinematics(left), CornerKinematics(right)
        xd, xa = _grid(left, FS)
        pl, pr = kl.solve(xd, xa), kr.solve(xd, -xa)  # the rack moving left is "outward" for FL only
        for f in ("s1", "s2", "s3", "wheel_centre", "contact", "p1", "attach"):
            assert np.allclose(getattr(pl, f) * mirror, getattr(pr, f), atol=1e-10), f
        assert np.allclose(kl.camber(pl, 1.0), kr.camber(pr, -1.0), atol=1e-10)
        assert np.allclose(kl.steer_angle(pl, 1.0), -kr.steer_angle(pr, -1.0), atol=1e-10)


def test_sweeps_are_smooth_and_monotonic():
    for veh, c in [(FS, c) for c in FS.corners] + [(SEDAN, c) for c in SEDAN.corners]:
        k = CornerKinematics(c)
        xd = np.linspace(c.travel_min, c.travel_max, 121)
        p = k.solve(xd)
        wt = k.wheel_travel(p)
        assert np.all(np.diff(wt) > 0), "compressing the damper must raise the wheel"
        mr = np.diff(xd) / np.diff(wt)
        assert np.all(np.abs(np.diff(mr)) < 0.01), "motion ratio must vary smoothly"
        if c.steered:
            xa = np.linspace(-0.9, 0.9, 61) * veh.rack_travel
            steer = k.steer_angle(k.solve(np.zeros_like(xa), xa), c.side)
            assert np.all(np.diff(steer) < 0) or np.all(np.diff(steer) > 0), "steer must be monotonic in rack"


@pytest.mark.parametrize("veh", [FS, SEDAN], ids=["fs_car", "sedan"])
def test_motion_ratio_equals_force_ratio_by_virtual_work(veh):
    """Kinematic motion ratio dx_d/dz_cp (contact point as a point of the upright) equals the
    statics' Fz per unit damper force (no gravity, no inertia, no ARB) to 0.1 %."""
    from fsae_wheelload.physics.equilibrium import LinkageModel
    from fsae_wheelload.physics.geometry import contact_point_velocity
    from fsae_wheelload.physics.lut import build_lut

    model = LinkageModel(veh, build_lut(veh, n_xd=31, n_xa=11))
    for i, c in enumerate(veh.corners):
        k = CornerKinematics(c)
        for x_d in (c.travel_min * 0.8, 0.0, c.travel_max * 0.8):
            x_a = 0.4 * veh.rack_travel if c.steered else 0.0
            dcp = contact_point_velocity(k, x_d, x_a, h=1e-6)
            mr_kin = 1.0 / dcp[2]
            xd4 = np.zeros((1, 4))
            xd4[0, i] = x_d
            geo, _ = model.geometry(xd4, np.array([x_a]))
            force_ratio = model.coefficient(geo, "g_axis")[0, i]
            assert force_ratio == pytest.approx(mr_kin, rel=1e-3), (c.name, x_d)


def test_states_outside_travel_are_a_clear_error_not_nan():
    k = CornerKinematics(FS.front.left)
    with pytest.raises(TravelError, match=r"corner fl: damper travel x_d = 45\.000 mm is outside"):
        k.solve(np.array([0.0, 0.045]))
    with pytest.raises(TravelError, match="not finite"):
        k.solve(np.array([0.0]), np.array([np.inf]))
