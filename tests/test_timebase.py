"""The trigger stream's time base (fsae_wheelload/timebase.py): live == offline bit for bit,
arrival stalls / bursts / jitter do not move the estimate, a 2x replay equals 1x, a real gap
sets StatusBits.TIME_GAP and restarts the history."""

from __future__ import annotations

import can
import numpy as np
import pytest
from conftest import FS_CAR

from fsae_wheelload.canio.validity import StatusBits
from fsae_wheelload.demo import messages_from_log, shipped_demo_log, write_log
from fsae_wheelload.replay import replay_logs
from fsae_wheelload.service import EstimatorService
from fsae_wheelload.timebase import (
    DamperRateFilter,
    SampleClock,
    TimeBaseConfig,
    damper_rate_offline,
    sample_clock,
    sg_derivative_weights,
    sg_rate_weights,
)

T = 0.002
GAP_BIT = int(StatusBits.TIME_GAP)
DEMO_S = 6.0  # seconds of the demo log fed live (6 stalls per case)


# ---------------------------------------------------------------------------- the pieces
@pytest.mark.parametrize("k,p", [(19, 2), (9, 1), (5, 3)])
def test_sg_weights_differentiate_polynomials(k, p):
    table = sg_rate_weights(k, p, T)
    assert table[1] == (0.0,) and len(table) == k + 1
    for n in range(2, k + 1):
        w = np.array(table[n])
        j = np.arange(-(n - 1), 1) * T
        assert abs(w.sum()) < 1e-6 / T  # a constant has no rate
        np.testing.assert_allclose(w @ (3.0 + 0.25 * j), 0.25, rtol=1e-9)  # a ramp: exact at any n
    w = np.array(table[k])
    j = np.arange(-(k - 1), 1) * T
    np.testing.assert_allclose(w @ (0.1 + 0.3 * j + 40.0 * j**2 * (p >= 2)), 0.3, rtol=1e-8)  # full window, order p


def _awkward_stamps(seed: int = 0) -> np.ndarray:
    """Stamps with everything: +-1 ms jitter, a 50 ms stall + burst, two real gaps (0.3 s,
    0.15 s), a stretch played at 2x, a clock step backwards, a slow sensor clock."""
    rng = np.random.default_rng(seed)
    t = 1717200000.0 + np.arange(6000) * T * (1 + 3e-4)
    t = t + rng.uniform(-1e-3, 1e-3, t.size)
    t[1000:1025] = t[1025] + np.arange(25) * 1e-6  # stall + burst
    t[2000:] += 0.3  # 150 samples missing
    t[3000:3500] = t[3000] + (t[3000:3500] - t[3000]) / 2  # 2x
    t[3500:] -= (t[3500] - t[3499]) - T / 2
    t[4000:] -= 0.5  # clock glitch backwards
    t[5000:] += 0.15
    return t


@pytest.mark.parametrize("chunk", [4096, 7])
def test_clock_live_equals_offline(chunk):
    stamps = _awkward_stamps()
    cfg = TimeBaseConfig(period_s=T)
    clk = SampleClock(cfg)
    live = [clk.step(float(s)) + (clk.lag_s,) for s in stamps]
    off = sample_clock(stamps, cfg, chunk=chunk)
    np.testing.assert_array_equal(off.run_index, [r[0] for r in live])
    np.testing.assert_array_equal(off.time_gap, [r[1] for r in live])
    np.testing.assert_array_equal(off.lag_s, [r[2] for r in live])
    starts = np.flatnonzero(off.run_index == 0)
    np.testing.assert_array_equal(starts, [0, 2000, 5000])  # the stall, 2x and the step back are no gaps
    assert off.time_gap[2000:2500].all() and not off.time_gap[2500:5000].any() and not off.time_gap[:2000].any()
    assert (off.lag_s >= 0).all() and off.lag_s.max() < cfg.gap_s + T


@pytest.mark.parametrize("k,p", [(15, 3), (9, 2)])
def test_sg_second_derivative_weights_differentiate_polynomials(k, p):
    table = sg_derivative_weights(k, p, T, 2)
    assert table[1] == (0.0,) and table[2] == (0.0, 0.0) and len(table) == k + 1
    for n in range(3, k + 1):
        w = np.array(table[n])
        j = np.arange(-(n - 1), 1) * T
        np.testing.assert_allclose(w @ (3.0 + 0.25 * j + 20.0 * j**2), 40.0, rtol=1e-7)  # a parabola: exact at any n
    w = np.array(table[k])
    j = np.arange(-(k - 1), 1) * T
    np.testing.assert_allclose(w @ (0.1 + 0.3 * j + 20.0 * j**2 + 500.0 * j**3 * (p >= 3)), 40.0, rtol=1e-6)
    assert sg_derivative_weights(k, p, T, 1) == sg_rate_weights(k, p, T)  # the rate is the same function


@pytest.mark.parametrize("deriv,k,p", [(1, 19, 2), (2, 15, 3)])
def test_rate_live_equals_offline_bit_for_bit(deriv, k, p):
    rng = np.random.default_rng(1)
    stamps = _awkward_stamps(1)
    x = np.cumsum(rng.normal(0, 2e-4, (stamps.size, 4)), 0) + rng.normal(0, 2e-5, (stamps.size, 4))
    x[rng.random(x.shape) < 0.003] = np.nan  # SNA values restart one corner's fit
    run = sample_clock(stamps).run_index
    f = DamperRateFilter(k, p, period_s=T, deriv=deriv)
    live = np.array([f.push(tuple(row), int(r)) for row, r in zip(x, run)])
    off = damper_rate_offline(x, run, k, p, period_s=T, deriv=deriv)
    assert np.isfinite(off).all()
    assert np.array_equal(live.view(np.int64), off.view(np.int64))


# ---------------------------------------------------------------------------- the live path
@pytest.fixture(scope="module")
def demo():
    log = shipped_demo_log()
    if log is None:
        pytest.skip("no shipped demo log")
    msgs = messages_from_log(log)
    t0 = msgs[0].timestamp
    return log, [m for m in msgs if m.timestamp - t0 < DEMO_S]


@pytest.fixture(scope="module")
def offline(demo, rt_reference_estimator, rt_db):
    return replay_logs([demo[0]], rt_reference_estimator, db=rt_db)


def _restamp(msgs, stamps):
    return [can.Message(timestamp=float(s), arbitration_id=m.arbitration_id, is_extended_id=m.is_extended_id,
                        dlc=m.dlc, data=m.data) for m, s in zip(msgs, stamps)]


def _stalled(stamps: np.ndarray, stall_ms: float) -> np.ndarray:
    """Every second's first ``stall_ms`` of frames arrive together at its end, 1 us apart."""
    t0 = stamps[0]
    rel = stamps - t0
    sec = np.floor(rel)
    a = np.where(rel - sec < stall_ms / 1e3, t0 + sec + stall_ms / 1e3, stamps)
    for i in range(1, a.size):
        if a[i] <= a[i - 1]:
            a[i] = a[i - 1] + 1e-6
    return a


def _live(est, db, msgs):
    out = []
    svc = EstimatorService(est, db=db, on_estimate=lambda r, f: out.append(r))
    for m in msgs:
        svc.handle(m)
    assert svc.stats.handler_errors == 0 and svc.stats.dropped == 0
    return svc, {k: np.concatenate([getattr(r, k) for r in out]) for k in ("fz", "sigma", "mode", "stale_bits")}


def _arrivals(kind: str, stamps: np.ndarray) -> np.ndarray:
    if kind == "log":
        return stamps
    if kind == "jitter":
        return stamps + np.random.default_rng(7).uniform(-1e-3, 1e-3, stamps.size)
    return _stalled(stamps, float(kind.removeprefix("stall")))


@pytest.mark.parametrize("kind", ["log", "stall5", "stall20", "stall50", "jitter"])
def test_arrival_stalls_and_jitter_do_not_move_the_estimate(kind, demo, offline, rt_reference_estimator, rt_db):
    _, msgs = demo
    stamps = np.array([m.timestamp for m in msgs])
    svc, live = _live(rt_reference_estimator, rt_db, _restamp(msgs, _arrivals(kind, stamps)))
    n = live["fz"].shape[0]
    assert abs(n - DEMO_S / T) <= 1
    ref = offline.estimate
    ok = np.isfinite(ref.fz[:n]).all(1)
    assert ok.sum() >= n - 1  # only the first trigger, before any IMU frame, has no estimate
    np.testing.assert_array_equal(np.isfinite(live["fz"]), np.isfinite(ref.fz[:n]))
    ratio = np.abs(live["fz"][ok] - ref.fz[:n][ok]) / live["sigma"][ok]
    print(f"{kind}: max |live - offline| / sigma = {ratio.max():.3g} over {ok.sum()} estimates")
    assert ratio.max() <= 1.0
    # physics-only, the rule is exact: the stalls are absorbed, nothing is declared a gap or stale
    np.testing.assert_array_equal(live["fz"][ok], ref.fz[:n][ok])
    np.testing.assert_array_equal(live["mode"], ref.mode[:n])
    np.testing.assert_array_equal(live["stale_bits"], ref.stale_bits[:n])
    assert svc.assembler.gaps == 0


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["stall50", "jitter"])
def test_arrival_stalls_with_the_model_stay_within_sigma(kind, demo, rt_db):
    """The shipped ONNX model (Monte-Carlo noise: live and offline draw differently)."""
    from fsae_wheelload.estimator import build_estimator

    est = build_estimator(FS_CAR)
    if est.model is None:
        pytest.skip(est.model_unavailable_reason or "no model")
    log, msgs = demo
    msgs = msgs[: len(msgs) // 2]
    stamps = np.array([m.timestamp for m in msgs])
    _, live = _live(est, rt_db, _restamp(msgs, _arrivals(kind, stamps)))
    ref = replay_logs([log], est, db=rt_db).estimate
    n = live["fz"].shape[0]
    ok = np.isfinite(ref.fz[:n]).all(1) & np.isfinite(live["fz"]).all(1)
    np.testing.assert_array_equal(live["mode"][ok], ref.mode[:n][ok])
    ratio = np.abs(live["fz"][ok] - ref.fz[:n][ok]) / live["sigma"][ok]
    print(f"model, {kind}: max |live - offline| / sigma = {ratio.max():.3g}")
    assert ratio.max() <= 1.0


def test_log_played_at_2x_equals_1x(demo, rt_reference_estimator, rt_db, tmp_path):
    _, msgs = demo
    stamps = np.array([m.timestamp for m in msgs])
    fast = _restamp(msgs, stamps[0] + (stamps - stamps[0]) / 2)
    _, one = _live(rt_reference_estimator, rt_db, msgs)
    svc, two = _live(rt_reference_estimator, rt_db, fast)
    for k in ("fz", "sigma", "mode", "stale_bits"):
        np.testing.assert_array_equal(two[k], one[k], err_msg=k)
    assert svc.assembler.gaps == 0
    off1 = replay_logs([write_log(msgs, tmp_path / "x1.blf")], rt_reference_estimator, db=rt_db).estimate
    off2 = replay_logs([write_log(fast, tmp_path / "x2.blf")], rt_reference_estimator, db=rt_db).estimate
    np.testing.assert_array_equal(off2.fz, off1.fz)
    np.testing.assert_array_equal(off2.fz, one["fz"])


def test_real_gap_sets_bit15_breaks_history_live_equals_offline(demo, rt_reference_estimator, rt_db, tmp_path):
    _, msgs = demo
    t0 = msgs[0].timestamp
    cut = [m for m in msgs if not (m.arbitration_id == 256 and 2.0 <= m.timestamp - t0 < 2.3)]  # 150 samples
    svc, live = _live(rt_reference_estimator, rt_db, cut)
    assert svc.assembler.gaps == 1
    off = replay_logs([write_log(cut, tmp_path / "gap.blf")], rt_reference_estimator, db=rt_db)
    np.testing.assert_array_equal(live["fz"], off.estimate.fz)
    np.testing.assert_array_equal(live["stale_bits"], off.estimate.stale_bits)
    tt = off.t - t0
    after = np.flatnonzero(tt >= 2.3)[0]
    bit = (live["stale_bits"] & GAP_BIT) != 0
    assert not bit[:after].any()
    assert bit[after: after + 500].all() and not bit[after + 500:].any()  # ~1 s of samples
    # history break: the first sample after the gap has no rate and x_{t-1} = x_t
    dec = _window_rows(cut, rt_db)
    assert (dec.run_index[after] == 0) and (dec.v_d[after] == 0).all()
    np.testing.assert_array_equal(dec.dpc_prev[after], np.concatenate(
        [dec.x_a[after:after + 1], dec.x_d[after], dec.v_d[after], dec.accel[after]]))
    assert (dec.run_index[after + 1: after + 20] == np.arange(1, 20)).all()


def _window_rows(msgs, db):
    from fsae_wheelload.canio.decode import decode_bulk, frames_to_arrays
    from fsae_wheelload.window import windows_from_streams

    arr = frames_to_arrays(msgs)
    return windows_from_streams(decode_bulk(arr.t, arr.ids, arr.data, arr.dlc, flags=arr.flags, db=db))


def test_real_gap_bit_with_the_model_fused_path(demo, rt_db):
    """The shipped model's one-call fused path reports bit 15 too (MODEL rows after a gap)."""
    from fsae_wheelload.estimator import build_estimator

    est = build_estimator(FS_CAR)
    if est.model is None:
        pytest.skip(est.model_unavailable_reason or "no model")
    _, msgs = demo
    t0 = msgs[0].timestamp
    cut = [m for m in msgs if m.timestamp - t0 < 2.6 and not (m.arbitration_id == 256 and 2.0 <= m.timestamp - t0 < 2.3)]
    svc, live = _live(est, rt_db, cut)
    assert svc.assembler.gaps == 1
    bit = (live["stale_bits"] & GAP_BIT) != 0
    n_before = sum(1 for m in cut if m.arbitration_id == 256 and m.timestamp - t0 < 2.0)
    assert not bit[:n_before].any() and bit[n_before:].all()
    assert (live["mode"][n_before + 5:] == 0).all()  # MODEL: the gap is flagged, not a fallback
    assert est.fused is None or est.fused_rows > 0


@pytest.mark.parametrize("step_s", [0.5, 5.0, -0.5, -3600.0])
def test_forward_wall_clock_step_is_not_a_gap(step_s, demo, offline, rt_reference_estimator, rt_db):
    """The frames arrive without a pause, but from mid-run their stamps are step_s later (the logger's clock
    was stepped: NTP, a GPS fix): the service resyncs its clock; the estimate is the offline replay's, with
    no gap bit and no stale bit (before session 14 a forward step read as a real gap: TIME_GAP for 1 s, the
    history restarted, PHYSICS_FALLBACK and up to 381 N off)."""
    _, msgs = demo
    t0 = msgs[0].timestamp
    stamps = np.array([m.timestamp for m in msgs])
    svc, live = _live(rt_reference_estimator, rt_db, _restamp(msgs, stamps + np.where(stamps - t0 > 3.0, step_s, 0.0)))
    assert svc.stats.clock_resyncs == 1  # the service saw the step (re-stamped the first frames, then followed)
    n = live["fz"].shape[0]
    ok = np.isfinite(offline.estimate.fz[:n]).all(1)
    assert svc.assembler.gaps == 0
    np.testing.assert_array_equal(live["stale_bits"], offline.estimate.stale_bits[:n])
    np.testing.assert_array_equal(live["mode"], offline.estimate.mode[:n])
    np.testing.assert_allclose(live["fz"][ok], offline.estimate.fz[:n][ok], atol=1e-6)
