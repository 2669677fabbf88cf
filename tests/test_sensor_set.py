"""Sensor sets as data: [logger] parsing, and channel gating in the estimator (never silently MODEL)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fsae_wheelload import sensor_set as S
from fsae_wheelload.backend import BackendOutput
from fsae_wheelload.canio.decode import decode_bulk, frames_to_arrays
from fsae_wheelload.canio.validity import StatusBits
from fsae_wheelload.estimator import Estimator, RowValidity
from fsae_wheelload.features import N_FEATURES
from fsae_wheelload.mode import EstimatorMode
from fsae_wheelload.physics.vehicle import VehicleConfigError, load_vehicle
from fsae_wheelload.window import UPRIGHT_CHANNELS, WHEEL_SPEED_CHANNELS, windows_from_streams

ROOT = Path(__file__).resolve().parents[1]
WS, UP = S.MASK_GROUPS.index("wheel_speed"), S.MASK_GROUPS.index("upright_accel")


def test_shipped_vehicles_have_the_default_fs_logger():
    for p in sorted((ROOT / "models").glob("*/vehicle.toml")):
        s = S.from_vehicle(load_vehicle(p))
        assert set(s.required) == set(S.MODEL_CORE), p
        assert s.status("wheel_speed") == "optional" and s.status("upright_accel") == "absent", p


@pytest.mark.parametrize("table, match", [
    ({"required": ["damper_fl"]}, r"logger.required.*lacks 'damper_fr'"),
    ({"required": list(S.MODEL_CORE) + ["dampr_fl"]}, r"logger.required.*unknown channel 'dampr_fl'"),
    ({"required": list(S.MODEL_CORE), "optional": ["upright_accel_fl"]}, r"all together"),
    ({"required": list(S.MODEL_CORE), "optional": ["speed"]}, r"also in 'logger.required'"),
    ({"required": list(S.MODEL_CORE), "extra": 1}, r"logger.extra.*unknown key"),
])
def test_bad_logger_table_names_file_and_key(tmp_path, table, match):
    with pytest.raises(S.SensorSetError, match=match):
        S.parse(table, "car.toml")
    # and through the vehicle loader, as a VehicleConfigError naming the file
    src = (ROOT / "models/fs_car/vehicle.toml").read_text().split("[logger]")[0]
    import json
    lines = [f"{k} = {json.dumps(v)}" for k, v in table.items()]
    f = tmp_path / "vehicle.toml"
    f.write_text(src + "[logger]\n" + "\n".join(lines) + "\n")
    with pytest.raises(VehicleConfigError, match=str(f).replace("\\", "/")):
        load_vehicle(f)


class _Model:
    """A model backend that knows its sensor set and history, and records what it was fed."""

    name = "fake"

    def __init__(self, sset: S.SensorSet, envelope_rows=()):
        self.sensor_set, self.lags = sset, (0, 5)
        self.masks, self.fz_phys, self.env_rows = [], [], set(envelope_rows)

    def predict(self, inputs):
        self.masks.append(inputs.mask.copy())
        self.fz_phys.append(inputs.fz_phys.copy())
        assert inputs.history.shape == (inputs.features.shape[0], 2, N_FEATURES)
        env = np.array([i in self.env_rows for i in range(inputs.features.shape[0])])
        return BackendOutput(inputs.fz_phys + 10.0, np.full_like(inputs.fz_phys, 5.0), env)


@pytest.fixture(scope="module")
def clean(rt_messages, rt_db):
    arr = frames_to_arrays(rt_messages)
    w = windows_from_streams(decode_bulk(arr.t, arr.ids, arr.data, arr.dlc, flags=arr.flags, db=rt_db))
    w = w.rows(slice(500, 520))
    w.wheel_speed[:] = np.where(np.isfinite(w.wheel_speed), w.wheel_speed, 40.0)
    w.upright_accel[:] = 9.81 + np.arange(w.n)[:, None] * 0.5  # upright accels logged (all channels are)
    return w


def _copy(w):
    return w.rows(np.arange(w.n))


def _est(rt_estimator, model, logger: S.SensorSet | None = None):
    from dataclasses import replace

    v = rt_estimator.vehicle
    if logger is not None:  # the same car with another [logger] table
        v = replace(v, extras={**v.extras, "logger": {"required": list(logger.required),
                                                      "optional": list(logger.optional)}})
    return Estimator(v, rt_estimator.lut, model, rt_estimator.channel_map)


def test_optional_group_absent_or_stale_takes_the_trained_absent_path(rt_estimator, clean):
    m = _Model(S.DEFAULT)
    est = _est(rt_estimator, m)
    r = est.estimate(clean)
    assert (r.mode == EstimatorMode.MODEL).all() and (m.masks[-1][:, WS] == 1).all()
    w = _copy(clean)
    w.wheel_speed[5:, :] = np.nan  # wheel speeds lost mid-run
    bad = np.zeros(w.n, bool)
    bad[2:4] = True  # and flagged stale by the tracker on rows 2-3
    val = RowValidity(np.where(bad, int(StatusBits.WHEEL_SPEEDS), 0), {c: bad for c in WHEEL_SPEED_CHANNELS})
    est.reset()
    r = est.estimate(w, val)
    mask = m.masks[-1][:, WS]
    assert mask[:2].all() and not mask[2:4].any() and mask[4] == 1 and not mask[5:].any()
    assert (r.mode == EstimatorMode.MODEL).all()  # the absent path was trained: still MODEL
    assert (r.stale_bits[2:4] & int(StatusBits.WHEEL_SPEEDS)).all()


def test_channels_outside_the_set_are_never_used(rt_estimator, clean):
    """The default set has no upright accelerometers: logged ones change nothing, physics included."""
    m = _Model(S.DEFAULT)
    est = _est(rt_estimator, m)
    a = est.estimate(clean)
    w = _copy(clean)
    w.upright_accel[:] = np.nan
    est.reset()
    b = est.estimate(w)
    np.testing.assert_array_equal(a.fz, b.fz)
    np.testing.assert_array_equal(a.physics_fz, b.physics_fz)
    assert (m.masks[0][:, UP] == 0).all()
    # ... while a set that has them does use them in the physics
    up = S.SensorSet(S.MODEL_CORE, WHEEL_SPEED_CHANNELS + UPRIGHT_CHANNELS, "with uprights")
    m2 = _Model(up)
    c = _est(rt_estimator, m2, logger=up).estimate(clean)
    assert (m2.masks[0][:, UP] == 1).all() and not np.allclose(c.physics_fz, a.physics_fz)


def test_required_group_missing_or_stale_is_not_model(rt_estimator, clean):
    req = S.SensorSet(S.MODEL_CORE + UPRIGHT_CHANNELS, WHEEL_SPEED_CHANNELS, "uprights required")
    est = _est(rt_estimator, _Model(req), logger=req)
    w = _copy(clean)
    w.upright_accel[10:, 1] = np.nan  # one upright accelerometer lost mid-run
    r = est.estimate(w)
    assert (r.mode[:10] == EstimatorMode.MODEL).all()
    assert (r.mode[10:] == EstimatorMode.PHYSICS_FALLBACK).all()
    # a required core channel (speed) stale: never MODEL, with the tracker's bit
    bad = np.zeros(w.n, bool)
    bad[:4] = True
    val = RowValidity(np.where(bad, int(StatusBits.VEHICLE_SPEED), 0), {"speed": bad})
    est2 = _est(rt_estimator, _Model(S.DEFAULT))
    r2 = est2.estimate(clean, val)
    assert (r2.mode[:4] == EstimatorMode.PHYSICS_FALLBACK).all() and (r2.mode[4:] == EstimatorMode.MODEL).all()
    assert (r2.stale_bits[:4] & int(StatusBits.VEHICLE_SPEED)).all()


def test_envelope_bit_set_on_rows_outside(rt_estimator, clean):
    est = _est(rt_estimator, _Model(S.DEFAULT, envelope_rows={3, 7}))
    r = est.estimate(clean)
    env = (r.stale_bits & int(StatusBits.ENVELOPE)) > 0
    assert env[[3, 7]].all() and env.sum() == 2
    assert (r.mode == EstimatorMode.MODEL).all()
    assert int(StatusBits.ENVELOPE) == 1 << 12


def test_history_is_in_sample_order_and_nan_keeps_rows_off_model(rt_estimator, clean):
    m = _Model(S.DEFAULT)
    est = _est(rt_estimator, m)
    w = _copy(clean)
    w.gyro[3, 0] = np.nan  # one bad sample: rows 3 and 8 (lag 5) see it
    r = est.estimate(w)
    off = np.flatnonzero(r.mode != EstimatorMode.MODEL)
    assert off.tolist() == [3, 8]


def test_shipped_model_loads_without_torch_for_the_shipped_logger():
    """models/fs_car: the ONNX file, vehicle and table go together, with onnxruntime alone (torch
    made impossible to import), the model was trained for the shipped logger (no upright
    accelerometers), and it estimates the shipped demo log in MODEL mode."""
    import subprocess
    import sys

    code = (
        "import sys, json; sys.modules['torch'] = None\n"
        "import numpy as np\n"
        "from fsae_wheelload.canio.logs import LogArrays, read_log\n"
        "from fsae_wheelload.estimator import build_estimator\n"
        "from fsae_wheelload.replay import replay_arrays\n"
        "est = build_estimator('models/fs_car/vehicle.toml', lut_path='models/fs_car/hardpoints_lut.npz',\n"
        "                    model_path='models/fs_car/damper_b_pinn.onnx', strict_model=True)\n"
        "m = est.model\n"
        "assert m is not None, est.model_unavailable_reason\n"
        "a = read_log('models/fs_car/demo/autocross_demo.blf')\n"
        "k = a.t < a.t[0] + 6.0\n"
        "_, r = replay_arrays(LogArrays(*(x[k] for x in a)), est)\n"
        "assert 'torch' not in [k for k, v in sys.modules.items() if v is not None]\n"
        "ok = r.mode == 0\n"
        "print(json.dumps({'req': m.sensor_set.required, 'opt': m.sensor_set.optional, 'lags': m.lags,\n"
        "    'backend': r.backend_name, 'n': int(r.n), 'model_rows': int(ok.sum()),\n"
        "    'finite': bool(np.isfinite(r.fz[ok]).all() and (r.sigma[ok] > 0).all()),\n"
        "    'vs_physics_n': float(np.nanmax(np.abs(r.fz[ok] - r.physics_fz[ok]))),\n"
        "    'total_n': float(np.median(r.fz[ok].sum(1)))}))\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300, check=False)
    assert r.returncode == 0, r.stderr[-2000:]
    import json
    d = json.loads(r.stdout.strip().splitlines()[-1])
    assert set(d["req"]) == set(S.MODEL_CORE)
    assert not any(c.startswith("upright_accel") for c in d["req"] + d["opt"])
    assert max(d["lags"]) >= 50  # >= 100 ms of history at 500 Hz
    # 6 s of Dampers at 500 Hz; all but the history warm-up answered by the model
    assert d["backend"] == "damper_b_pinn" and d["n"] >= 2900 and d["model_rows"] >= 0.95 * d["n"]
    assert d["finite"] and d["vs_physics_n"] > 1.0  # the model's own answer, not the physics passed through
    v = load_vehicle(ROOT / "models" / "fs_car" / "vehicle.toml")
    assert 0.8 < d["total_n"] / (v.total_mass * 9.80665) < 1.5  # the car's weight plus its downforce


def test_sensor_set_argument_overrides_the_vehicle_files_logger(rt_estimator, clean):
    """`Estimator(sensor_set=)`: a physics-only estimator for a logger other than the vehicle file's
    (fit_physics_band's upright rows) uses the upright accelerometers; the default blanks them."""
    up = S.SensorSet(S.MODEL_CORE, WHEEL_SPEED_CHANNELS + UPRIGHT_CHANNELS, "with uprights")
    v, lut, cmap = rt_estimator.vehicle, rt_estimator.lut, rt_estimator.channel_map
    default = Estimator(v, lut, None, cmap).estimate(clean)
    with_up = Estimator(v, lut, None, cmap, sensor_set=up).estimate(clean)
    same_file = _est(rt_estimator, None, logger=up).estimate(clean)  # the same set from a [logger] table
    assert not np.allclose(with_up.physics_fz, default.physics_fz)
    np.testing.assert_array_equal(with_up.physics_fz, same_file.physics_fz)
