"""The live fast path (one fused onnxruntime call per trigger) keeps the estimator's rule exactly.

Two estimators on the same frames through the live service: the fused one and the reference
path (``fused=False``) whose ONNX backend is fed the fused file's own constant noise bank, so
the two differ only by float32 round-off of the physics. Every trigger must give the same
mode and stale bits, Fz / sigma / physics Fz within 0.5 N + 1e-4 relative, under every
fault case of tests/test_faults.py (stale, NaN, stuck, out of range, combinations) and
back; the fast path must answer exactly the MODEL triggers.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnxruntime")

from test_faults import CASES, _mutate
from test_faults import _drop as _drop_msg

from fsae_wheelload.canio.validity import StatusBits
from fsae_wheelload.estimator import Estimator
from fsae_wheelload.fused import FusedGraph, fused_path
from fsae_wheelload.mode import EstimatorMode
from fsae_wheelload.onnx_model import ModelError, OnnxBackend
from fsae_wheelload.service import EstimatorService

REPO = Path(__file__).resolve().parent.parent
NETWORK = REPO / "models" / "fs_car" / "damper_b_pinn.onnx"
FUSED = fused_path(NETWORK)
pytestmark = pytest.mark.skipif(not FUSED.is_file(), reason="no shipped fused graph")


class _BankRng:
    """Stands in for OnnxBackend's Generator: hands out the fused file's constant bank."""

    def __init__(self, noise: np.ndarray, wnoise: np.ndarray, sigma: float):
        self.noise, self.wnoise, self.sigma = noise / np.float32(sigma), wnoise, sigma

    def standard_normal(self, shape, dtype=np.float32):
        src = self.noise if shape[2] == self.noise.shape[2] else self.wnoise
        assert src.shape[0] == shape[0]
        return np.broadcast_to(src, shape).astype(dtype)


@pytest.fixture(scope="module")
def pair(rt_estimator):
    v, lut = rt_estimator.vehicle, rt_estimator.lut
    try:
        backend = OnnxBackend(NETWORK, v, lut)
    except ModelError as e:
        pytest.skip(f"shipped network unusable here: {e}")
    fast = Estimator(v, lut, backend, rt_estimator.channel_map)
    reason = fast.fused_reason or ""
    assert fast.fused is not None or "not a readable" not in reason, reason  # a corrupt shipped file fails
    if fast.fused is None:  # out of date (network, vehicle, table, features): the runtime's reference path
        pytest.skip(f"shipped fused file not usable with this network/vehicle: {reason}")
    meta = fast.fused.meta
    from tools.train.physics_graph import noise_bank

    k = int(meta["n_samples"])
    be = OnnxBackend(NETWORK, v, lut, n_samples=k)
    noise, wnoise = noise_bank(k, be.noise_dim, be.wnoise_dim, be.noise_sigma, int(meta["noise_bank_seed"]))
    be.rng = _BankRng(noise, wnoise, be.noise_sigma)
    ref = Estimator(v, lut, be, rt_estimator.channel_map, fused=False)
    assert ref.fused is None
    return fast, ref


def _serve(est, db, messages):
    got = []
    svc = EstimatorService(est, db=db, on_estimate=lambda res, frames: got.append(res))
    for m in messages:
        svc.handle(m)
    assert svc.stats.handler_errors == 0
    return got


def _compare(fast_res, ref_res, atol: float = 0.5, rtol: float = 1e-4):
    """Same modes and stale bits on every trigger; Fz, sigma, physics Fz within atol + rtol |ref|."""
    assert len(fast_res) == len(ref_res) > 0
    for a, b in zip(fast_res, ref_res):
        assert a.mode.tolist() == b.mode.tolist()
        assert a.stale_bits.tolist() == b.stale_bits.tolist()
        for x, y in ((a.fz, b.fz), (a.sigma, b.sigma), (a.physics_fz, b.physics_fz)):
            np.testing.assert_array_equal(np.isfinite(x), np.isfinite(y))
            f = np.isfinite(y)
            assert (np.abs(x[f] - y[f]) <= atol + rtol * np.abs(y[f])).all(), (x, y, a.mode)
        assert a.fz.shape == (1, 4) and a.fz.dtype == np.float64 and a.t is not None


def _serve_both(pair, db, messages):
    """Serve the frames through the fused and the reference estimator, hold them equal, and check that
    the fast path answered exactly the MODEL triggers (at least one); -> the fused path's results."""
    fast, ref = pair
    before = fast.fused_rows
    a = _serve(fast, db, messages)
    _compare(a, _serve(ref, db, messages))
    n_model = sum(int(r.mode[0]) == int(EstimatorMode.MODEL) for r in a)
    assert fast.fused_rows - before == n_model > 0
    return a


FAST_CASES = ("damper out of range", "dampers NaN, accel stale")  # the rest: -m slow
FAULT_CASES = ["clean"] + [c if c in FAST_CASES else pytest.param(c, marks=pytest.mark.slow) for c in CASES]


def case_frames(case, rt_db, rt_messages):
    """2.3 s of the runtime frames, clean or with a test_faults case applied."""
    window = [m for m in rt_messages if 0.9 <= m.timestamp < 3.2]
    return window if case == "clean" else _mutate(rt_db, window, CASES[case][0])


@pytest.mark.parametrize("case", FAULT_CASES)
def test_fast_path_keeps_the_rule(case, pair, rt_db, rt_messages):
    a = _serve_both(pair, rt_db, case_frames(case, rt_db, rt_messages))
    if case != "clean":
        assert any(int(r.mode[0]) != int(EstimatorMode.MODEL) for r in a)


def _scale(msg, factor, *names):
    def fn(name, ch):
        if name == msg:
            ch = {**ch, **{k: ch[k] * factor for k in names}}
        return ch
    return fn


# Model-v2 paths: an optional group (wheel speeds) missing or flagged -> its presence-mask column 0, the
# row stays MODEL; inputs beyond the training envelope -> blended toward physics, ENVELOPE bit 12.
V2_CASES = {
    "wheel speeds stale": _drop_msg("WheelSpeeds"),
    "wheel speed NaN": lambda n, ch: {**ch, "wheel_speed_fr": math.nan} if n == "WheelSpeeds" else ch,
    "outside the envelope": _scale("ImuAccel", 3.0, "accel_x", "accel_y"),
}


@pytest.mark.parametrize("case", list(V2_CASES))
def test_fast_path_keeps_the_rule_model_v2(case, pair, rt_db, rt_messages):
    msgs = _mutate(rt_db, [m for m in rt_messages if 0.9 <= m.timestamp < 3.2], V2_CASES[case])
    a = _serve_both(pair, rt_db, msgs)
    env = [bool(int(r.stale_bits[0]) & int(StatusBits.ENVELOPE)) for r in a]
    if case == "outside the envelope":
        assert sum(env) > 10, sum(env)
        assert any(e for e, r in zip(env, a) if int(r.mode[0]) == int(EstimatorMode.MODEL))


def test_first_rows_of_a_run(pair, rt_db, rt_messages):
    """A run's first row (every lag is the row itself: edge padding) and the rows before the deepest
    lag take the fused graph too, with the reference path's answer; the ring counts every row."""
    fast, ref = pair
    msgs = [m for m in rt_messages if 0.9 <= m.timestamp < 1.1]
    svc = EstimatorService(fast, db=rt_db)
    for m in msgs:
        svc.handle(m)
    win = svc.assembler.window()
    st = svc.tracker.status(float(win.t[0]))
    fast.reset()
    ref.reset()
    n0 = fast.fused_rows
    for k in range(3):
        a, b = fast.estimate(win, st), ref.estimate(win, st)
        assert fast.fused_rows == n0 + k + 1 and fast.history.count == ref.history.count == k + 1
        _compare([a], [b])
        assert int(a.mode[0]) == int(EstimatorMode.MODEL)


def test_stale_fused_file_is_refused(tmp_path, rt_estimator):
    """A fused file made from another network (or anything unreadable) keeps the reference path."""
    import shutil

    v, lut = rt_estimator.vehicle, rt_estimator.lut
    net = tmp_path / "damper_b_pinn.onnx"
    shutil.copy(NETWORK, net)
    shutil.copy(FUSED, fused_path(net))
    FusedGraph(fused_path(net), v, lut, network_path=net)  # same bytes: accepted
    with open(net, "ab") as fh:  # a retrained network (different bytes), fused file not re-exported
        fh.write(b"\0")
    with pytest.raises(ModelError, match="stale"):
        FusedGraph(fused_path(net), v, lut, network_path=net)
    fused_path(net).write_bytes(b"not onnx")
    shutil.copy(NETWORK, net)
    est = Estimator(v, lut, OnnxBackend(net, v, lut), rt_estimator.channel_map)
    assert est.fused is None and "not a readable ONNX model" in est.fused_reason
    assert est.describe()["fused"] is None


def test_batch_path_keeps_the_rule(pair):
    """Replay-sized batches through the same graph (each row's history from the ring and the batch's
    own earlier rows, across chunk and batch boundaries): rule and numbers as the reference path."""
    from fsae_wheelload.canio.database import load_database
    from fsae_wheelload.canio.decode import decode_bulk
    from fsae_wheelload.canio.logs import read_log
    from fsae_wheelload.canio.validity import StatusBits
    from fsae_wheelload.estimator import RowValidity
    from fsae_wheelload.window import windows_from_streams

    fast, ref = pair
    a = read_log(REPO / "models" / "fs_car" / "demo" / "autocross_demo.blf")
    w = windows_from_streams(decode_bulk(a.t, a.ids, a.data, a.dlc, flags=a.flags, db=load_database()))
    w = w.rows(slice(0, 4000))
    rng = np.random.default_rng(0)
    n = w.n
    w.x_d[rng.random((n, 4)) < 0.01] = np.nan
    w.x_d[rng.random((n, 4)) < 0.01] = 0.2  # beyond the table
    w.accel[rng.random((n, 3)) < 0.005] = np.nan
    invalid = {"accel_y": rng.random(n) < 0.02, "damper_rl": rng.random(n) < 0.02, "rack": rng.random(n) < 0.01}
    val = RowValidity(np.where(invalid["accel_y"], int(StatusBits.IMU_ACCEL), 0), invalid)
    assert fast.history is not None
    for v in (None, val):
        errs0, batch0 = fast.fused_errors, fast.fused_batch_rows
        fast.reset()
        ref.reset()
        a_res = fast.estimate_batched(w, v, batch=1500)
        b_res = ref.estimate_batched(w, v, batch=1500)
        assert fast.fused_errors == errs0 and fast.fused_batch_rows - batch0 == w.n
        assert fast.history.count == ref.history.count == w.n
        np.testing.assert_array_equal(a_res.mode, b_res.mode)
        np.testing.assert_array_equal(a_res.stale_bits, b_res.stale_bits)
        assert len(set(a_res.mode.tolist())) >= 3
        assert (a_res.stale_bits & int(StatusBits.ENVELOPE)).any()
        for x, y in ((a_res.fz, b_res.fz), (a_res.sigma, b_res.sigma), (a_res.physics_fz, b_res.physics_fz)):
            np.testing.assert_array_equal(np.isfinite(x), np.isfinite(y))
            f = np.isfinite(y)
            assert (np.abs(x[f] - y[f]) <= 0.5 + 1e-4 * np.abs(y[f])).all(), np.abs(x[f] - y[f]).max()


def test_batch_threads_same_numbers(pair):
    """`FusedGraph.set_batch_threads(2)`: replay batches on their own 2-thread session, the same
    outputs bit for bit (the row path keeps its one-thread session)."""
    from fsae_wheelload.canio.database import load_database
    from fsae_wheelload.canio.decode import decode_bulk
    from fsae_wheelload.canio.logs import read_log
    from fsae_wheelload.window import windows_from_streams

    fast, _ = pair
    a = read_log(REPO / "models" / "fs_car" / "demo" / "autocross_demo.blf")
    w = windows_from_streams(decode_bulk(a.t, a.ids, a.data, a.dlc, flags=a.flags, db=load_database())).rows(
        slice(0, 3000))
    out = []
    try:
        for threads in (1, 2):
            fast.fused.set_batch_threads(threads)
            fast.reset()
            out.append(fast.estimate_batched(w, None, batch=1500))
    finally:
        fast.fused.set_batch_threads(1)
    for k in ("fz", "sigma", "mode", "stale_bits", "physics_fz"):
        assert np.array_equal(getattr(out[0], k), getattr(out[1], k), equal_nan=True), k
    with pytest.raises(ValueError, match="batch threads"):
        fast.fused.set_batch_threads(0)


def test_busy_buffers_take_the_reference_path(pair, rt_db, rt_messages):
    """A second thread never shares the one-trigger buffers: it gets the reference path's answer."""
    fast, _ = pair
    got = _serve(fast, rt_db, [m for m in rt_messages if 0.9 <= m.timestamp < 1.1])
    assert int(got[-1].mode[0]) == int(EstimatorMode.MODEL)
    svc = EstimatorService(fast, db=rt_db)
    for m in [m for m in rt_messages if 0.9 <= m.timestamp < 1.1]:
        svc.handle(m)
    win = svc.assembler.window()
    n0 = fast.fused_rows
    with fast.fused.lock:
        res = fast.estimate(win, svc.tracker.status(float(win.t[0])))
    assert fast.fused_rows == n0 and int(res.mode[0]) == int(EstimatorMode.MODEL)
    assert fast.estimate(win, svc.tracker.status(float(win.t[0]))).mode[0] == res.mode[0] and fast.fused_rows == n0 + 1
