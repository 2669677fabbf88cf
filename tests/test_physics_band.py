"""The physics-only band: a calibrated file per vehicle read by the runtime, the fit's rule."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import FS_CAR

from fsae_wheelload.backend import BAND_FILE, BandConfigError, PhysicsBackend
from fsae_wheelload.estimator import build_estimator


def test_fs_car_band_file_is_the_default_and_is_used(rt_estimator):
    band = json.loads((FS_CAR.parent / BAND_FILE).read_text())
    pb = PhysicsBackend.for_vehicle(FS_CAR)
    assert (pb.sigma_floor_n, pb.sigma_rel) == (band["sigma_floor_n"], band["sigma_rel"])
    assert (pb.sigma_floor_n, pb.sigma_rel) == (PhysicsBackend().sigma_floor_n, PhysicsBackend().sigma_rel)
    assert 0.93 <= band["val_coverage_95"] <= 0.99
    assert rt_estimator.physics.sigma_floor_n == band["sigma_floor_n"]


def test_vehicle_without_a_band_file_gets_the_defaults(tmp_path):
    assert PhysicsBackend.for_vehicle(tmp_path / "vehicle.toml") == PhysicsBackend()


@pytest.mark.parametrize("text,key", [('{"sigma_floor_n": -1, "sigma_rel": 0.01}', "sigma_floor_n"),
                                      ('{"sigma_floor_n": 30}', "sigma_rel"),
                                      ('{"sigma_floor_n": 30, "sigma_rel": "6 %"}', "sigma_rel"),
                                      ("not json", None)])
def test_bad_band_file_names_file_and_key(tmp_path, text, key):
    p = tmp_path / BAND_FILE
    p.write_text(text)
    with pytest.raises(BandConfigError) as e:
        PhysicsBackend.from_file(p)
    assert str(p) in str(e.value) and (key is None or f"'{key}'" in str(e.value))


def test_build_estimator_reads_the_vehicle_band(tmp_path):
    for f in ("vehicle.toml", "hardpoints_lut.npz"):
        (tmp_path / f).write_bytes((FS_CAR.parent / f).read_bytes())
    (tmp_path / BAND_FILE).write_text('{"sigma_floor_n": 12.5, "sigma_rel": 0.02}')
    est = build_estimator(tmp_path / "vehicle.toml", physics_only=True)
    assert (est.physics.sigma_floor_n, est.physics.sigma_rel) == (12.5, 0.02)


def test_fit_is_calibrated_at_95_percent():
    from tools.bench.fit_physics_band import fit, score

    rng = np.random.default_rng(0)
    fz = rng.uniform(200, 1500, 200_000)
    truth = fz + rng.normal(0, 1, fz.size) * (30 + 0.05 * fz)
    floor, rel = fit(fz, truth)
    assert abs(score(fz, truth, floor, rel)["coverage_95"] - 0.95) < 0.002
    assert abs(floor - 30) < 6 and abs(rel - 0.05) < 0.01  # a Gaussian band is recovered
