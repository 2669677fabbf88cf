"""A real gap in the Dampers stream (the time base restarts the run: run_index 0, TIME_GAP) restarts
the model's history: no lag reaches across the missing samples, in a replay batch, one row at a time
(the live path), the fused graph and the reference path alike."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fsae_wheelload.canio.database import load_database
from fsae_wheelload.canio.decode import decode_bulk
from fsae_wheelload.canio.logs import read_log
from fsae_wheelload.estimator import Estimator, build_estimator
from fsae_wheelload.history import lagged, run_starts
from fsae_wheelload.mode import EstimatorMode

REPO = Path(__file__).resolve().parent.parent
DEMO = REPO / "models" / "fs_car" / "demo" / "autocross_demo.blf"
GAP = 1200  # the row after the gap


def test_lagged_restarts_at_a_run_start():
    rows = np.arange(20, dtype=np.float32)[:, None]
    run_index = np.r_[np.arange(8), np.arange(12)]  # a gap before row 8
    assert run_starts(run_index, 20).tolist() == [0] * 8 + [8] * 12
    off = lagged(rows, (0, 3, 6), run_index)
    assert off[7].ravel().tolist() == [7, 4, 1]
    assert off[8].ravel().tolist() == [8, 8, 8]  # the run's first row: every lag is the row itself
    assert off[13].ravel().tolist() == [13, 10, 8]
    np.testing.assert_array_equal(lagged(rows, (0, 3, 6)), lagged(rows, (0, 3, 6), np.arange(20)))


@pytest.fixture(scope="module")
def gapped_window():
    from fsae_wheelload.window import windows_from_streams

    a = read_log(DEMO)
    w = windows_from_streams(decode_bulk(a.t, a.ids, a.data, a.dlc, flags=a.flags, db=load_database()))
    w = w.rows(slice(0, 2000))
    w.run_index = w.run_index.copy()
    w.run_index[GAP:] = np.arange(w.n - GAP)  # the time base declared a gap before row GAP
    w.time_gap = np.zeros(w.n, bool)
    w.time_gap[GAP:] = True
    w.dpc_prev = w.dpc_prev.copy()
    return w


def _bank_backend(base):
    """The reference path with the fused file's constant noise bank (deterministic, as the graph)."""
    from test_fused_live import _BankRng

    from fsae_wheelload.fused import fused_path
    from fsae_wheelload.onnx_model import OnnxBackend
    from tools.train.physics_graph import noise_bank

    k = 16
    be = OnnxBackend(base.model.path, base.vehicle, base.lut, n_samples=k)
    fp = fused_path(base.model.path)
    seed = 0
    if fp.is_file():
        import onnxruntime as ort

        meta = ort.InferenceSession(str(fp), providers=["CPUExecutionProvider"]).get_modelmeta().custom_metadata_map
        k, seed = int(meta["n_samples"]), int(meta["noise_bank_seed"])
        be = OnnxBackend(base.model.path, base.vehicle, base.lut, n_samples=k)
    noise, wnoise = noise_bank(k, be.noise_dim, be.wnoise_dim, be.noise_sigma, seed)
    be.rng = _BankRng(noise, wnoise, be.noise_sigma)
    return be


@pytest.mark.parametrize("fused", [True, False], ids=["fused graph", "reference path"])
def test_history_restarts_at_a_gap(gapped_window, fused):
    base = build_estimator(REPO / "models" / "fs_car" / "vehicle.toml")
    if base.model is None:
        pytest.skip(f"no shipped model: {base.model_unavailable_reason}")
    def make() -> Estimator:
        e = Estimator(base.vehicle, base.lut, _bank_backend(base) if not fused else base.model,
                      base.channel_map, fused=None if fused else False)
        if fused and e.fused is None:
            pytest.skip(f"fused graph unusable: {e.fused_reason}")
        return e

    est = make()
    w = gapped_window
    whole = est.estimate(w)
    est.reset()
    after = est.estimate(w.rows(slice(GAP, w.n)))  # a fresh run from the row after the gap
    np.testing.assert_array_equal(whole.mode[GAP:], after.mode)
    np.testing.assert_allclose(whole.fz[GAP:], after.fz, rtol=0, atol=1e-9)
    np.testing.assert_allclose(whole.sigma[GAP:], after.sigma, rtol=0, atol=1e-9)
    assert (whole.mode[GAP:] == int(EstimatorMode.MODEL)).mean() > 0.9
    # the same rows one at a time (the live path) cross the gap the same way
    est.reset()
    rows = [est.estimate(w.rows(slice(i, i + 1))) for i in range(GAP - 60, GAP + 60)]
    ref = make().estimate(w.rows(slice(GAP - 60, w.n)))
    got = np.concatenate([r.fz for r in rows])
    assert (np.abs(got - ref.fz[:120]) <= 0.5 + 1e-4 * np.abs(ref.fz[:120])).all()


def test_shed_triggers_keep_the_history_in_samples(rt_db, rt_messages):
    """Overload: the live service sheds triggers; each still takes a history row, so after the
    overload the model's lags point at the right samples (history rows == Dampers samples)."""
    import time

    import can

    from fsae_wheelload.service import EstimatorService, ServiceConfig

    est = build_estimator(REPO / "models" / "fs_car" / "vehicle.toml")
    if est.history is None:
        pytest.skip("the shipped model has no history")
    svc = EstimatorService(est, db=rt_db, config=ServiceConfig(deadline_s=0.004))
    msgs = rt_messages[:1500]
    for i, m in enumerate(msgs):
        late = 0.050 if i % 3 == 0 and i >= 300 else 0.0  # every third frame late (shed if a trigger)
        svc.config.deadline_s = 0.004 if late else 10.0
        svc.handle(can.Message(timestamp=time.time() - late, arbitration_id=m.arbitration_id,
                               is_extended_id=False, dlc=m.dlc, data=m.data))
    st = svc.stats
    assert st.handler_errors == 0 and st.dropped >= 30 and st.estimates >= 150
    assert est.history.count == st.triggers  # one row per sample, estimated or shed
