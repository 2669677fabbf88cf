"""Estimator core: basic model by hand, the fallback rule row by row, live == offline assembly."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from fsae_wheelload.backend import BackendOutput
from fsae_wheelload.canio.decode import FrameDecoder, decode_bulk, frames_to_arrays
from fsae_wheelload.canio.validity import StatusBits, ValidityStatus
from fsae_wheelload.estimator import Estimator, RowValidity
from fsae_wheelload.mode import EstimatorMode
from fsae_wheelload.physics.basic import BasicModel, BasicParams
from fsae_wheelload.physics.vehicle import G
from fsae_wheelload.window import windows_from_streams
from fsae_wheelload.window_assembler import WindowAssembler

MODEL_BIT = int(StatusBits.MODEL)


# ---------------------------------------------------------------------------- basic model
@pytest.fixture(scope="module")
def hand():
    p = BasicParams(static_fz=np.array([600.0, 600.0, 700.0, 700.0]), mass=280.0, cg_height=0.3, wheelbase=1.5,
                    track_front=1.2, track_rear=1.2, roll_share_front=0.5, x_front=0.0, x_rear=-1.5,
                    aero_k=2.0, cop_x=-0.75)
    return BasicModel.from_params(p)


def test_basic_model_hand_calculations(hand):
    a = np.array([[0, 0, G], [-10, 0, G], [0, 10, G], [0, 0, G], [0, 0, 2 * G]], float)
    v = np.array([0, 0, 0, 10, 0], float)
    fz = hand.fz(a, v)
    np.testing.assert_allclose(fz[0], [600, 600, 700, 700])
    # braking 10 m/s^2: 280*10*0.3/1.5 = 560 N to the front axle, 280 per wheel
    np.testing.assert_allclose(fz[1], [880, 880, 420, 420])
    # left turn 10 m/s^2: 280*10*0.3 = 840 N m, half per axle: 420/1.2 = 350 N per wheel, right loaded
    np.testing.assert_allclose(fz[2], [250, 950, 350, 1050])
    # 10 m/s: D = 2*100 = 200 N, CoP mid-wheelbase: 100 per axle, 50 per wheel
    np.testing.assert_allclose(fz[3], [650, 650, 750, 750])
    np.testing.assert_allclose(fz[4], [1200, 1200, 1400, 1400])
    # a lifted wheel is 0, never negative; NaN inputs degrade to static, never NaN
    assert (hand.fz(np.array([[0, 40, G]]), np.zeros(1)) >= 0).all()
    np.testing.assert_allclose(hand.fz(np.array([[np.nan, np.nan, np.nan]]), np.array([np.nan]))[0],
                               [600, 600, 700, 700])


def test_basic_model_of_the_fs_car(rt_estimator):
    v = rt_estimator.vehicle
    b = BasicModel(v, rt_estimator.lut)
    p = b.params
    assert p.static_fz.sum() == pytest.approx(v.total_mass * G, rel=1e-6)
    assert 0.2 < p.roll_share_front < 0.8
    # a stiffer front bar moves lateral load transfer to the front (the share comes from the statics)
    stiff = copy.copy(rt_estimator.linkage)
    stiff.arb = rt_estimator.linkage.arb * np.array([3.0, 3.0, 1.0, 1.0])
    assert BasicModel(v, linkage=stiff).params.roll_share_front > p.roll_share_front + 0.02
    fz = b.fz(np.array([[3.0, 8.0, G]]), np.array([0.0]))[0]
    assert fz.sum() == pytest.approx(v.total_mass * G, rel=1e-9)  # transfers conserve the total
    assert fz[1] > fz[0] and fz[3] > fz[2]  # left turn loads the right wheels
    assert fz[2] + fz[3] > p.static_fz[2:].sum()  # accelerating loads the rear


# ---------------------------------------------------------------------------- fallback rule
class _Model:
    name = "fake"

    def __init__(self, mode="ok"):
        self.mode = mode
        self.calls = 0

    def predict(self, inputs):
        self.calls += 1
        if self.mode == "raise":
            raise RuntimeError("boom")
        mean = inputs.fz_phys + 10.0
        if self.mode == "nan":
            mean = mean * np.nan
        return BackendOutput(mean, np.full_like(mean, 5.0))


@pytest.fixture(scope="module")
def clean(rt_messages, rt_db, rt_estimator):
    arr = frames_to_arrays(rt_messages)
    w = windows_from_streams(decode_bulk(arr.t, arr.ids, arr.data, arr.dlc, flags=arr.flags, db=rt_db))
    return w.rows(slice(500, 520))  # well after start: every channel present


def _est(rt_estimator, model=None):
    return Estimator(rt_estimator.vehicle, rt_estimator.lut, model, rt_estimator.channel_map)


def _copy(w):
    return w.rows(np.arange(w.n))


def test_physics_only_is_physics_fallback_with_bit10(rt_estimator, clean):
    r = rt_estimator.estimate(clean)
    assert (r.mode == EstimatorMode.PHYSICS_FALLBACK).all()
    assert (r.stale_bits & MODEL_BIT).all()
    np.testing.assert_array_equal(r.fz, r.physics_fz)
    assert np.isfinite(r.sigma).all() and (r.sigma > 0).all()


def test_model_ok_gives_model_mode(rt_estimator, clean):
    est = _est(rt_estimator, _Model())
    r = est.estimate(clean)
    assert (r.mode == EstimatorMode.MODEL).all()
    assert not (r.stale_bits & MODEL_BIT).any()
    np.testing.assert_allclose(r.fz, r.physics_fz + 10.0)
    np.testing.assert_allclose(r.sigma, 5.0)


@pytest.mark.parametrize("kind", ["raise", "nan"])
def test_broken_model_falls_back_and_is_counted(rt_estimator, clean, kind):
    est = _est(rt_estimator, _Model(kind))
    r = est.estimate(clean)
    assert (r.mode == EstimatorMode.PHYSICS_FALLBACK).all()
    assert (r.stale_bits & MODEL_BIT).all()
    np.testing.assert_array_equal(r.fz, r.physics_fz)
    assert est.model_errors + est.model_bad_output > 0


def test_invalid_model_input_falls_back_then_recovers(rt_estimator, clean):
    est = _est(rt_estimator, _Model())
    w = _copy(clean)
    w.gyro[3:6, 2] = np.nan  # stale gyro on rows 3..5
    r = est.estimate(w)
    assert (r.mode[3:6] == EstimatorMode.PHYSICS_FALLBACK).all()
    assert (r.stale_bits[3:6] & int(StatusBits.NAN_INPUT)).all()
    assert (r.mode[6:] == EstimatorMode.MODEL).all() and (r.mode[:3] == EstimatorMode.MODEL).all()


def test_dead_damper_is_degraded_with_basic_model(rt_estimator, clean):
    w = _copy(clean)
    w.x_d[:, 0] = np.nan
    r = rt_estimator.estimate(w)
    assert (r.mode == EstimatorMode.DEGRADED).all()
    basic = rt_estimator.basic.fz(w.accel, w.speed)
    np.testing.assert_allclose(r.fz[:, 0], basic[:, 0])
    ref = rt_estimator.estimate(clean)
    assert (r.sigma[:, 0] > 2 * ref.sigma[:, 0]).all()  # inflated
    assert np.isnan(r.physics_fz[:, 0]).all()
    np.testing.assert_allclose(r.fz[:, 2:], ref.fz[:, 2:], rtol=0.2)  # rear still physics


def test_dead_rack_degrades_front_only(rt_estimator, clean):
    w = _copy(clean)
    w.x_a[:] = np.nan
    r = rt_estimator.estimate(w)
    assert (r.mode == EstimatorMode.DEGRADED).all()
    basic = rt_estimator.basic.fz(w.accel, w.speed)
    np.testing.assert_allclose(r.fz[:, :2], basic[:, :2])
    assert np.isfinite(r.physics_fz[:, 2:]).all()


def test_out_of_table_damper_sets_range_bit(rt_estimator, clean):
    w = _copy(clean)
    w.x_d[:, 3] = 0.5  # 500 mm: outside the lookup table
    r = rt_estimator.estimate(w)
    assert (r.mode == EstimatorMode.DEGRADED).all()
    assert (r.stale_bits & int(StatusBits.OUT_OF_RANGE)).all()


def test_no_dampers_no_accel_is_no_output(rt_estimator, clean):
    w = _copy(clean)
    w.x_d[:] = np.nan
    r = rt_estimator.estimate(w)
    assert (r.mode == EstimatorMode.DEGRADED).all()  # accelerometer: basic model on all four
    assert np.isfinite(r.fz).all()
    w.accel[:] = np.nan
    r = rt_estimator.estimate(w)
    assert (r.mode == EstimatorMode.NO_OUTPUT).all()
    assert np.isnan(r.fz).all() and np.isnan(r.sigma).all()


def test_validity_status_invalidates_channels(rt_estimator, clean):
    st = ValidityStatus(int(StatusBits.STUCK), frozenset(), frozenset(), frozenset(), frozenset(),
                        frozenset({"damper_fr"}), frozenset({"damper_fr"}))
    r = rt_estimator.estimate(clean.rows(slice(0, 1)), st)
    assert r.mode[0] == EstimatorMode.DEGRADED
    assert r.stale_bits[0] & int(StatusBits.STUCK)
    rv = RowValidity(np.zeros(clean.n, np.int64), {"damper_fr": np.arange(clean.n) % 2 == 0})
    r = rt_estimator.estimate(clean, rv)
    assert (r.mode[::2] == EstimatorMode.DEGRADED).all()
    assert (r.mode[1::2] == EstimatorMode.PHYSICS_FALLBACK).all()  # recovers row by row


@pytest.mark.parametrize("path", ["reference", "physics graph"])
def test_batch_equals_single_rows(path, rt_estimator, rt_reference_estimator, clean):
    """One row at a time = the batch: to the bit on the numpy path; within float32 round-off where the
    single rows go through the physics-only graph (fused.FusedPhysics) and the batch through numpy."""
    est = rt_reference_estimator if path == "reference" else rt_estimator
    atol = 1e-9 if path == "reference" else 0.05
    rows0 = est.phys_graph_rows
    batch = est.estimate(clean)
    for i in range(clean.n):
        one = est.estimate(clean.rows(slice(i, i + 1)))
        np.testing.assert_allclose(one.fz[0], batch.fz[i], rtol=0, atol=atol)
        np.testing.assert_allclose(one.sigma[0], batch.sigma[i], rtol=0, atol=atol)
        assert one.mode[0] == batch.mode[i] and one.stale_bits[0] == batch.stale_bits[i]
    assert (est.phys_graph_rows - rows0 == clean.n) == (path == "physics graph")


# ---------------------------------------------------------------------------- live == offline
def test_live_assembly_equals_offline(rt_messages, rt_db):
    dec = FrameDecoder(rt_db)
    asm = WindowAssembler()
    rows = []
    for m in rt_messages:
        f = dec.decode(m)
        if f is not None and asm.update(f):
            rows.append(asm.window())
    arr = frames_to_arrays(rt_messages)
    off = windows_from_streams(decode_bulk(arr.t, arr.ids, arr.data, arr.dlc, flags=arr.flags, db=rt_db))
    assert len(rows) == off.n > 1000
    for name in ("t", "x_d", "v_d", "x_a", "steer_wheel", "accel", "gyro", "speed", "wheel_speed",
                 "upright_accel", "dpc_prev"):
        live = np.concatenate([getattr(r, name) for r in rows])
        np.testing.assert_allclose(live, getattr(off, name), rtol=0, atol=1e-12, err_msg=name)
