"""The physics-only band: a calibrated file per vehicle read by the runtime, the fit's rule."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import FS_CAR

from fsae_wheelload.backend import BAND_FILE, UPRIGHT_KEY, BandConfigError, PhysicsBackend
from fsae_wheelload.estimator import Estimator, build_estimator
from fsae_wheelload.features import ModelInputs
from fsae_wheelload.sensor_set import MASK_GROUPS


def test_fs_car_band_file_is_the_default_and_is_used(rt_estimator):
    band = json.loads((FS_CAR.parent / BAND_FILE).read_text())
    pb = PhysicsBackend.for_vehicle(FS_CAR)
    assert (pb.sigma_floor_n, pb.sigma_rel) == (band["sigma_floor_n"], band["sigma_rel"])
    assert (pb.sigma_floor_n, pb.sigma_rel) == (PhysicsBackend().sigma_floor_n, PhysicsBackend().sigma_rel)
    up = band[UPRIGHT_KEY]
    assert (pb.upright_floor_n, pb.upright_rel) == (up["sigma_floor_n"], up["sigma_rel"])
    assert (pb.upright_floor_n, pb.upright_rel) == (PhysicsBackend().upright_floor_n, PhysicsBackend().upright_rel)
    assert 0.93 <= band["val_coverage_95"] <= 0.99 and 0.93 <= up["val_coverage_95"] <= 0.99
    assert rt_estimator.physics.sigma_floor_n == band["sigma_floor_n"]


def test_band_is_picked_per_row_by_the_upright_accelerometers_presence():
    pb = PhysicsBackend(50.0, 0.02, upright_floor_n=30.0, upright_rel=0.01)
    fz = np.full((3, 4), 1000.0)
    mask = np.zeros((3, len(MASK_GROUPS)), np.float32)
    mask[1, MASK_GROUPS.index("upright_accel")] = 1.0
    empty = np.empty((3, 0))
    out = pb.predict(ModelInputs(empty, empty, empty, fz, np.ones(3, bool), mask))
    assert np.allclose(out.sigma[:, 0], [70.0, 40.0, 70.0])
    no_mask = pb.predict(ModelInputs(empty, empty, empty, fz, np.ones(3, bool)))
    assert np.allclose(no_mask.sigma, 70.0)  # unknown presence: the wider band without them
    one = PhysicsBackend(50.0, 0.02, upright_floor_n=None, upright_rel=None)
    assert np.allclose(one.predict(ModelInputs(empty, empty, empty, fz, np.ones(3, bool), mask)).sigma, 70.0)


def test_physics_graph_row_uses_the_band_of_its_sensor_set(rt_db, rt_messages):
    """With upright accelerometers in the sensor set, the live physics graph path gives the reference
    path's sigma, which is the upright band; without them the wider band."""
    from test_fused_live import _compare, _serve

    from fsae_wheelload.mode import EstimatorMode
    from fsae_wheelload.sensor_set import MODEL_CORE, SensorSet
    from fsae_wheelload.window import UPRIGHT_CHANNELS, WHEEL_SPEED_CHANNELS

    base = build_estimator(FS_CAR, physics_only=True)
    no_up = SensorSet(MODEL_CORE, ("steer_wheel",) + WHEEL_SPEED_CHANNELS, "test: no upright")
    every = SensorSet(MODEL_CORE, no_up.optional + UPRIGHT_CHANNELS, "test: every channel")
    msgs = rt_messages[:6000]
    sig = {}
    for name, sset in (("no_up", no_up), ("every", every)):
        make = lambda sset=sset, **kw: Estimator(base.vehicle, base.lut, None, base.channel_map, physics=base.physics,
                                                 sensor_set=sset, model_unavailable_reason="physics only (test)", **kw)
        fast, ref = make(), make(fused=False)
        assert fast.phys_graph is not None
        a = _serve(fast, rt_db, msgs)
        assert fast.phys_graph_rows > 0
        _compare(a, _serve(ref, rt_db, msgs), atol=0.05, rtol=1e-5)
        phys = [r for r in a if int(r.mode[0]) == int(EstimatorMode.PHYSICS_FALLBACK)]
        sig[name] = (np.concatenate([r.sigma for r in phys]), np.concatenate([r.fz for r in phys]))
    pb = base.physics
    s, fz = sig["every"]
    assert np.allclose(s, pb.upright_floor_n + pb.upright_rel * np.abs(fz), rtol=1e-5)
    s, fz = sig["no_up"]
    assert np.allclose(s, pb.sigma_floor_n + pb.sigma_rel * np.abs(fz), rtol=1e-5)


def test_vehicle_without_a_band_file_gets_the_defaults(tmp_path):
    assert PhysicsBackend.for_vehicle(tmp_path / "vehicle.toml") == PhysicsBackend()


@pytest.mark.parametrize("text,key", [('{"sigma_floor_n": -1, "sigma_rel": 0.01}', "sigma_floor_n"),
                                      ('{"sigma_floor_n": 30}', "sigma_rel"),
                                      ('{"sigma_floor_n": 30, "sigma_rel": "6 %"}', "sigma_rel"),
                                      ('{"sigma_floor_n": 30, "sigma_rel": 0.01, "with_upright_accel": {"sigma_floor_n": 20}}',
                                       "with_upright_accel.sigma_rel"),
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
