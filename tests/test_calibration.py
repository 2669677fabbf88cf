"""Self-calibration at standstill (issue 9 item 4): offset recovery, no calibration while moving,
the drift alarm, live == offline, persistence, the DamperZeroOffsets frame."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fsae_wheelload.calibration import (
    CalRows,
    CalStatus,
    SelfCalConfig,
    SelfCalibration,
    apply_offsets,
    estimate_calibrated,
    solve_offsets,
)
from fsae_wheelload.canio.validity import StatusBits
from fsae_wheelload.physics.vehicle import G
from fsae_wheelload.window import CORNERS, DPC_DIM, SensorWindow

RATE = 500.0
ACTIVE = int(StatusBits.CAL_ACTIVE)
DRIFT = int(StatusBits.CAL_DRIFT)


@pytest.fixture(scope="module")
def static(rt_estimator):
    """Design static travel and loads of the FS car (what a parked car reads with zeroed pots)."""
    return rt_estimator.linkage.static_state()


def make_window(x_true: np.ndarray, offsets_mm=(0, 0, 0, 0), seconds: float = 6.0, speed: float = 0.0,
                accel=(0.0, 0.0, G), noise_mm: float = 0.02, t0: float = 100.0, seed: int = 0,
                fz_true: np.ndarray | None = None) -> SensorWindow:
    """Rows of a car at rest (or rolling at `speed`): pot readings = truth + offsets + noise."""
    rng = np.random.default_rng(seed)
    n = int(seconds * RATE)
    t = t0 + np.arange(n) / RATE
    x_d = np.broadcast_to(x_true, (n, 4)) + np.asarray(offsets_mm) * 1e-3 + rng.normal(0, noise_mm * 1e-3, (n, 4))
    acc = np.broadcast_to(np.asarray(accel, float), (n, 3)) + rng.normal(0, 0.02, (n, 3))
    fz = None if fz_true is None else np.broadcast_to(fz_true, (n, 4)).copy()
    return SensorWindow(t=t, x_d=x_d, v_d=rng.normal(0, 0.003, (n, 4)), x_a=np.zeros(n), steer_wheel=np.zeros(n),
                        accel=acc, gyro=rng.normal(0, 0.002, (n, 3)), speed=np.full(n, float(speed)),
                        wheel_speed=np.full((n, 4), speed / 0.23), upright_accel=np.full((n, 4), np.nan),
                        dpc_prev=np.zeros((n, DPC_DIM)), fz_true=fz)


def test_offset_recovery_within_5s(rt_estimator, static):
    xs, _ = static
    off = np.array([2.0, 0.0, 0.0, 0.0])
    cal = SelfCalibration(rt_estimator.linkage)
    win = make_window(xs, off, seconds=5.0)
    rows = cal.process(win)
    assert len(rows.events) == 1
    ev = rows.events[0]
    assert ev.status == CalStatus.ACTIVE
    assert ev.t - win.t[0] <= 5.0
    err = np.array(ev.offsets_m) * 1e3 - off
    assert np.abs(err).max() <= 0.2, err
    # applied from the solve on, with bit 14; nothing before it
    k = int(np.searchsorted(win.t, ev.t))
    assert np.allclose(rows.offsets[k:], ev.offsets_m) and not rows.offsets[:k].any()
    bits = rows.bits()
    assert (bits[k:] & ACTIVE).all() and not (bits[:k] & ACTIVE).any()


@pytest.mark.parametrize("off", [(1.0, -1.5, 0.5, 2.0), (2.0, 2.0, 2.0, 2.0), (2.0, -2.0, -2.0, 2.0)])
def test_every_mode_recovered(rt_estimator, static, off):
    """Heave, pitch, roll (balance) and warp (coplanarity) are all identified on a car as designed."""
    xs, _ = static
    cal = solve_offsets(rt_estimator.linkage, xs + np.array(off) * 1e-3, np.array([0.0, 0.0, G]), 0.0, 0.0,
                        SelfCalConfig())
    assert cal.status == CalStatus.ACTIVE
    assert np.abs(np.array(cal.offsets_m) * 1e3 - off).max() < 0.05
    assert all(0 < s < 1e-3 for s in cal.sigma_m)


def test_fz_error_removed(rt_estimator, static):
    xs, fz_static = static
    win = make_window(xs, (2.0, 0.0, 0.0, 0.0), seconds=8.0, fz_true=fz_static)
    win.v_d[:] = 0.0  # the damper-rate noise is not what this test is about
    cal = SelfCalibration(rt_estimator.linkage)
    res, rows = estimate_calibrated(rt_estimator, cal, win, None, batch=20_000)
    raw = rt_estimator.estimate(win)
    after = rows.active
    assert after.sum() > 2000
    rmse_raw = np.sqrt(np.mean((raw.physics_fz[after] - fz_static) ** 2))
    rmse_cal = np.sqrt(np.mean((res.physics_fz[after] - fz_static) ** 2))
    assert rmse_raw > 80.0  # 2 mm at FL: ~200 N there, ~140 N the other way at FR (the bar)
    assert rmse_cal < 10.0, (rmse_raw, rmse_cal)
    assert (res.stale_bits[after] & ACTIVE).all()


def test_no_calibration_while_moving(rt_estimator, static):
    xs, _ = static
    lm = rt_estimator.linkage
    cases = {
        "rolling": make_window(xs, (2, 0, 0, 0), speed=3.0),
        "accelerating": make_window(xs, (2, 0, 0, 0), accel=(2.0, 0.0, G)),
        "too short": make_window(xs, (2, 0, 0, 0), seconds=1.8),
    }
    bouncing = make_window(xs, (2, 0, 0, 0))
    bouncing.v_d[:] = 0.05 * np.sin(2 * np.pi * 2.0 * (bouncing.t - bouncing.t[0]))[:, None]
    cases["dampers moving"] = bouncing
    nan_speed = make_window(xs, (2, 0, 0, 0))
    nan_speed.speed[:] = np.nan
    cases["speed unknown"] = nan_speed
    for name, win in cases.items():
        cal = SelfCalibration(lm)
        rows = cal.process(win)
        assert not rows.events, name
        assert not rows.offsets.any() and not (rows.bits() & ACTIVE).any(), name


def test_creep_postpones_the_solve(rt_estimator, static):
    """A car still settling (damper friction after a stop) is not averaged until it has settled."""
    xs, _ = static
    win = make_window(xs, (2, 0, 0, 0), seconds=6.0)
    tt = win.t - win.t[0]
    win.x_d[:] += (0.4e-3 * np.exp(-tt / 0.7))[:, None]
    rows = SelfCalibration(rt_estimator.linkage).process(win)
    assert len(rows.events) == 1
    ev = rows.events[0]
    assert ev.t - win.t[0] > 2.5  # not at the first 2 s
    assert np.abs(np.array(ev.offsets_m) * 1e3 - [2, 0, 0, 0]).max() < 0.1


def test_one_solve_per_standstill(rt_estimator, static):
    xs, _ = static
    parts = [make_window(xs, (2, 0, 0, 0), seconds=4.0, t0=0.0, seed=1),
             make_window(xs, (2, 0, 0, 0), seconds=1.0, speed=4.0, t0=4.0, seed=2),
             make_window(xs, (1, 0, 0, 0), seconds=4.0, t0=5.0, seed=3)]
    cal = SelfCalibration(rt_estimator.linkage)
    events = []
    for w in parts:
        events += cal.process(w).events
    assert len(events) == 2 and cal.count == 2
    assert abs(events[1].offsets_m[0] * 1e3 - 1.0) < 0.1  # the second standstill re-calibrates


def test_rejected_keeps_earlier_offsets(rt_estimator, static):
    xs, _ = static
    cal = SelfCalibration(rt_estimator.linkage)
    cal.process(make_window(xs, (2, 0, 0, 0), seconds=4.0, t0=0.0))
    cal.process(make_window(xs, (0, 0, 0, 0), seconds=0.5, speed=4.0, t0=4.0))
    # car on stands: every wheel at full droop, nothing balances
    stands = make_window(np.array([-0.02, -0.02, -0.02, -0.02]), seconds=4.0, t0=4.5)
    rows = cal.process(stands)
    assert [e.status for e in rows.events] == [CalStatus.REJECTED] and rows.events[0].reason
    assert np.allclose(rows.offsets[-1] * 1e3, [2, 0, 0, 0], atol=0.1)
    assert (rows.bits()[-1] & ACTIVE) and rows.status[-1] == int(CalStatus.REJECTED)


def test_drift_alarm_sustained_not_noise(rt_estimator, static):
    """Sustained sum-Fz mismatch -> bit 13 after drift_sustain_s; white noise and a spike -> never."""
    xs, fz_static = static
    cfg = SelfCalConfig()
    lm = rt_estimator.linkage
    win = make_window(xs, seconds=10.0, speed=5.0)
    n = win.n
    rng = np.random.default_rng(4)
    base = np.broadcast_to(fz_static, (n, 4)) * (win.accel[:, 2:3] / G)
    cases = {"noise": base + rng.normal(0, 150.0, (n, 4)),
             "spike": base + np.where((np.arange(n) == 2000)[:, None], 5000.0, 0.0)}
    for name, fz in cases.items():
        cal = SelfCalibration(lm, cfg)
        rows = cal.process(win)
        cal.drift(win, fz, rows)
        assert not rows.drift.any(), name
    shifted = base + np.where((win.t - win.t[0] > 3.0)[:, None], 60.0, 0.0)  # +240 N on the car from t = 3 s
    cal = SelfCalibration(lm, cfg)
    rows = cal.process(win)
    cal.drift(win, shifted, rows)
    first = win.t[np.argmax(rows.drift)] - win.t[0]
    assert rows.drift.any() and 3.0 + cfg.drift_sustain_s <= first < 3.0 + cfg.drift_sustain_s + 2 * cfg.drift_tau_s
    assert rows.drift[-1] and (rows.bits()[-1] & DRIFT)


def test_live_equals_offline(rt_reference_estimator, static):
    xs, fz_static = static
    parts = [make_window(xs, (2, -1, 0.5, 0), seconds=3.0, t0=0.0, seed=5, fz_true=fz_static),
             make_window(xs, (2, -1, 0.5, 0), seconds=1.0, speed=4.0, t0=3.0, seed=6, fz_true=fz_static)]
    win = SensorWindow(**{k: None if getattr(parts[0], k) is None else np.concatenate([getattr(p, k) for p in parts])
                          for k in parts[0].__dataclass_fields__})
    off_cal = SelfCalibration(rt_reference_estimator.linkage)
    res_off, rows_off = estimate_calibrated(rt_reference_estimator, off_cal, win, None, batch=700)
    live_cal = SelfCalibration(rt_reference_estimator.linkage)
    fz, bits, offs = [], [], []
    for i in range(win.n):
        r, rows = estimate_calibrated(rt_reference_estimator, live_cal, win.rows(slice(i, i + 1)), None)
        fz.append(r.fz[0])
        bits.append(int(r.stale_bits[0]))
        offs.append(rows.offsets[0])
    assert rows_off.events and np.array_equal(np.array(offs), rows_off.offsets)
    assert np.array_equal(np.array(bits), res_off.stale_bits)
    np.testing.assert_allclose(np.array(fz), res_off.fz, rtol=0, atol=1e-6)


def test_state_file_round_trip(rt_estimator, static, tmp_path):
    xs, _ = static
    path = tmp_path / "selfcal.json"
    cal = SelfCalibration(rt_estimator.linkage, state_path=path)
    cal.process(make_window(xs, (1.5, 0, 0, -0.5), seconds=3.0))
    saved = json.loads(path.read_text())
    assert saved["status"] == "ACTIVE" and abs(saved["offsets_mm"][0] - 1.5) < 0.1
    again = SelfCalibration(rt_estimator.linkage, state_path=path)
    rows = again.process(make_window(xs, (1.5, 0, 0, -0.5), seconds=0.2, speed=5.0))
    assert rows.status[0] == int(CalStatus.LOADED) and (rows.bits() & ACTIVE).all()
    assert np.allclose(rows.offsets[0] * 1e3, [1.5, 0, 0, -0.5], atol=0.1)
    assert rows.events and rows.report[0]
    path.write_text(json.dumps({**saved, "vehicle": "another car"}))
    assert SelfCalibration(rt_estimator.linkage, state_path=path).current.status == CalStatus.NONE
    path.write_text("{not json")
    bad = SelfCalibration(rt_estimator.linkage, state_path=path)  # a broken file: uncalibrated, no crash
    assert bad.current.status == CalStatus.NONE


def test_apply_offsets_corrects_dpc_state(static):
    xs, _ = static
    win = make_window(xs, seconds=0.1)
    off = np.tile([1e-3, 0, 0, -1e-3], (win.n, 1))
    c = apply_offsets(win, off)
    assert np.allclose(c.x_d, win.x_d - off) and np.allclose(c.dpc_prev[:, 1:5], win.dpc_prev[:, 1:5] - off)
    assert apply_offsets(win, np.zeros_like(off)) is win


def test_offsets_frame_round_trip(rt_db):
    from fsae_wheelload.canio.encode import OutputEncoder

    enc = OutputEncoder(rt_db)
    m = enc.offsets([1.9e-3, -0.5e-3, float("nan"), 0.05], 0.34e-3, int(CalStatus.ACTIVE), 17)
    assert m.arbitration_id == 0x303 and m.dlc == 8
    d = rt_db.decode_message(m.arbitration_id, m.data, decode_choices=False)
    assert abs(d["OffsetFL"] - 1.9) < 0.006 and abs(d["OffsetFR"] + 0.5) < 0.006
    assert d["OffsetRL"] == pytest.approx(-20.48)  # SNA
    assert d["OffsetRR"] == pytest.approx(20.47)  # clipped
    assert d["CalStatus"] == 1 and d["CalCount"] == 1 and abs(d["OffsetSigmaMax"] - 0.34) < 0.006
    sig = rt_db.get_message_by_name("DamperZeroOffsets").get_signal_by_name("OffsetFL")
    assert sig.unit == "mm"


# ---------------------------------------------------------------------------- through the bus
def standstill_messages(db, xs, offsets_mm, seconds: float = 4.0, seed: int = 0):
    """Sensor frames of a parked FS car whose pots read `offsets_mm` too much (500 Hz dampers)."""
    from fsae_wheelload.canio.encode import encode_sensor_frame

    rng = np.random.default_rng(seed)
    out = []
    for k in range(int(seconds * RATE)):
        t = k / RATE
        if k % 2 == 0:
            out.append(encode_sensor_frame(db, "Steering", {"rack": 0.0, "steer_wheel": 0.0}, timestamp=t))
            out.append(encode_sensor_frame(db, "WheelSpeeds", {f"wheel_speed_{c}": 0.0 for c in CORNERS},
                                           timestamp=t))
        if k % 5 == 0:
            out.append(encode_sensor_frame(db, "VehicleSpeed", {"speed": abs(rng.normal(0, 0.03))}, timestamp=t))
        a = rng.normal(0, 0.02, 3) + [0, 0, G]
        out.append(encode_sensor_frame(db, "ImuAccel", dict(zip(("accel_x", "accel_y", "accel_z"), a)), timestamp=t))
        out.append(encode_sensor_frame(db, "ImuGyro", dict(zip(("roll_rate", "pitch_rate", "yaw_rate"),
                                                                 rng.normal(0, 0.002, 3))), timestamp=t))
        x = xs + np.asarray(offsets_mm) * 1e-3 + rng.normal(0, 2e-5, 4)
        out.append(encode_sensor_frame(db, "Dampers", {f"damper_{c}": v for c, v in zip(CORNERS, x)},
                                       timestamp=t))
    return out


def test_service_and_replay_calibrate_alike(rt_estimator, rt_db, static, tmp_path):
    """Live service (frame by frame) and replay of the same frames: same offsets, same bits, 0x303 on the bus."""
    from fsae_wheelload.demo import write_log
    from fsae_wheelload.replay import replay_logs, write_csv
    from fsae_wheelload.service import EstimatorService, ServiceConfig

    xs, _ = static
    off = [0.0, 0.0, 0.0, 2.0]
    msgs = standstill_messages(rt_db, xs, off, seconds=3.0)
    got_bits, got_off, sent = [], [], []

    def on_estimate(res, frames):
        got_bits.append(int(res.stale_bits[0]))
        got_off.append(svc.selfcal.last.offsets[0].copy())
        sent.extend(frames)

    svc = EstimatorService(rt_estimator, None, db=rt_db, config=ServiceConfig(gil_switch_interval_s=None),
                           on_estimate=on_estimate)
    for m in msgs:
        svc.handle(m)
    assert svc.stats.handler_errors == 0
    zero = [m for m in sent if m.arbitration_id == 0x303]
    assert len(zero) >= 1
    d = rt_db.decode_message(0x303, zero[0].data, decode_choices=False)
    assert d["CalStatus"] == int(CalStatus.ACTIVE)
    assert max(abs(d[f"Offset{c}"] - o) for c, o in zip(("FL", "FR", "RL", "RR"), off)) <= 0.2
    assert got_bits[-1] & ACTIVE and not got_bits[0] & ACTIVE

    log_path = write_log(msgs, tmp_path / "standstill.blf")
    r = replay_logs([log_path], rt_estimator)
    assert r.n == len(got_bits) and len(r.cal_events) == 1
    np.testing.assert_allclose(r.calibration.offsets, np.array(got_off), rtol=0, atol=1e-9)
    assert np.array_equal(r.estimate.stale_bits & (ACTIVE | DRIFT), np.array(got_bits) & (ACTIVE | DRIFT))
    csv = write_csv(r, tmp_path / "est.csv").read_text().splitlines()
    assert csv[0].endswith("cal_offset_fl_mm,cal_offset_fr_mm,cal_offset_rl_mm,cal_offset_rr_mm,cal_status")
    assert abs(float(csv[-1].split(",")[-2]) - 2.0) <= 0.2
    from fsae_wheelload.replay import metrics

    m = metrics(r)
    assert m["selfcal"]["events"][0]["status"] == "ACTIVE" and m["selfcal"]["cal_active_rows"] > 0
    off_r = replay_logs([log_path], rt_estimator, selfcal=SelfCalConfig(enabled=False))
    assert off_r.calibration is None and not (off_r.estimate.stale_bits & ACTIVE).any()


def test_drift_alarm_before_calibration_clears_at_the_solve(rt_estimator, static):
    """A 2 mm heave offset on a moving car: bit 13 after the sustain time; after a standstill
    calibration the filter restarts from the corrected loads and the bit clears at once."""
    xs, _ = static
    lm = rt_estimator.linkage
    moving = make_window(xs, (2, 2, 2, 2), seconds=6.0, speed=5.0, t0=0.0, seed=7)
    moving.v_d[:] = 0.0
    parked = make_window(xs, (2, 2, 2, 2), seconds=4.0, t0=6.0, seed=8)
    parked.v_d[:] = 0.0
    cal = SelfCalibration(lm)
    bits = []
    for w in (moving, parked):
        res, _ = estimate_calibrated(rt_estimator, cal, w, None, batch=20_000)
        bits.append(res.stale_bits)
    assert (bits[0][-100:] & DRIFT).all()
    k = int(np.argmax(bits[1] & ACTIVE))
    assert k > 0 and not (bits[1][k:] & DRIFT).any()


# ---------------------------------------------------------------------------- offline (arrays) == live (rows)
def _mixed_session(xs: np.ndarray, fz_static: np.ndarray) -> tuple[SensorWindow, np.ndarray]:
    """Parked with offsets, a drive with a sum-Fz mismatch (drift alarm), parked again still
    settling, on stands (rejected), a stretch without speed, glitches in every standstill input;
    and the physics Fz (N,4) the drift alarm sees."""
    parts = [make_window(xs, (2, -1, 0.5, 0), seconds=4.0, t0=0.0, seed=11),
             make_window(xs, (2, -1, 0.5, 0), seconds=7.0, speed=5.0, t0=4.0, seed=12),
             make_window(xs, (1, 0, 0, -1), seconds=5.0, t0=11.0, seed=13),
             make_window(np.full(4, -0.02), seconds=3.0, t0=16.0, seed=14),
             make_window(xs, (1, 0, 0, -1), seconds=3.0, t0=19.0, seed=15)]
    tt = parts[2].t - parts[2].t[0]
    parts[2].x_d[:] += (0.4e-3 * np.exp(-tt / 0.7))[:, None]
    parts[4].speed[200:900] = np.nan
    win = SensorWindow(**{k: None if getattr(parts[0], k) is None else np.concatenate([getattr(p, k) for p in parts])
                          for k in parts[0].__dataclass_fields__})
    cfg = SelfCalConfig()
    bad = np.array([300, 3000, 4500, 5600, 8050, 9600])  # early in each standstill, and while driving
    for j, (arr, col, val) in enumerate(((win.accel, 0, np.nan), (win.gyro, 2, np.inf), (win.wheel_speed, 1, np.nan),
                                         (win.v_d, 3, cfg.damper_rate_max_mps), (win.x_d, 0, np.nan))):
        arr[bad + 5 * j, col] = val
    win.speed[bad + 30] = cfg.speed_max_mps  # on the threshold: not still
    n = win.n
    fz = np.broadcast_to(fz_static, (n, 4)) * (win.accel[:, 2:3] / G)
    fz = fz + np.where(((win.t > 6.0) & (win.t < 11.0))[:, None], 80.0, 0.0)  # +320 N on the car while driving
    fz[np.arange(700, n, 2503)] = np.nan
    return win, fz


def _run_chunks(lm, win: SensorWindow, fz: np.ndarray, sizes) -> tuple:
    cal = SelfCalibration(lm)
    parts, i = [], 0
    for k in sizes:
        w = win.rows(slice(i, i + k))
        rows = cal.process(w)
        cal.drift(w, fz[i:i + k], rows)
        parts.append(rows)
        i += k
    assert i == win.n
    return CalRows.concat(parts), cal


@pytest.mark.parametrize("split", ["rows", "random chunks", "one row loop"])
def test_offline_arrays_equal_live_rows(rt_estimator, static, split, monkeypatch):
    """`process` / `drift` over a whole log (the vectorised paths) give every row's offsets, status,
    reports, drift residual and bits exactly as one row at a time (the live, plain-float paths)."""
    xs, fz_static = static
    lm = rt_estimator.linkage
    win, fz = _mixed_session(xs, fz_static)
    whole, cal_whole = _run_chunks(lm, win, fz, [win.n])
    if split == "rows":
        sizes = [1] * win.n
    elif split == "random chunks":
        rng = np.random.default_rng(3)
        sizes = []
        while sum(sizes) < win.n:
            sizes.append(int(min(rng.choice([1, 2, 17, 300, 2500]), win.n - sum(sizes))))
    else:  # the whole log through the per-row paths
        monkeypatch.setattr(SelfCalibration, "ROW_LOOP_MAX", win.n)
        sizes = [win.n]
    other, cal_other = _run_chunks(lm, win, fz, sizes)
    assert [e.status for e in whole.events] == [CalStatus.ACTIVE, CalStatus.ACTIVE, CalStatus.REJECTED]
    assert whole.drift.any() and whole.report.any() and np.isfinite(whole.drift_residual).any()
    for k in ("offsets", "sigma", "status", "count", "drift", "drift_residual", "report", "active"):
        a, b = getattr(whole, k), getattr(other, k)
        assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), k
    assert [e.as_dict() for e in whole.events] == [e.as_dict() for e in other.events]
    assert cal_whole.count == cal_other.count and cal_whole._exceed_since == cal_other._exceed_since


def test_still_rows_twin(rt_estimator, static):
    """The vectorised standstill test is the per-row one on every row (thresholds, NaN, inf)."""
    xs, fz_static = static
    win, _ = _mixed_session(xs, fz_static)
    cal = SelfCalibration(rt_estimator.linkage)
    vec = cal._still_rows(win)
    rows = [cal._still(*r) for r in zip(win.speed.tolist(), win.wheel_speed.tolist(), win.accel.tolist(),
                                        win.gyro.tolist(), win.v_d.tolist(), win.x_d.tolist())]
    assert vec.any() and not vec.all() and np.array_equal(vec, rows)


def test_static_figures_of_the_docs():
    """`python -m tools.bench.selfcal --static-figures` (docs/physics.md): a pot read 1 mm long raises its
    own corner and lowers the other wheel of its axle only (the bar), and the heave is the row's sum."""
    import re

    from tools.bench.selfcal import static_figures

    out = static_figures()
    rows = {m.group(1): [float(x) for x in m.group(2).split()]
            for m in re.finditer(r"pot (FL|FR|RL|RR):\s+(.+)", out)}
    assert set(rows) == {"FL", "FR", "RL", "RR"}
    for i, c in enumerate(("FL", "FR", "RL", "RR")):
        d = rows[c]
        mate = i ^ 1  # the other wheel of the axle
        assert d[i] > 50.0 and d[mate] < -20.0
        assert all(abs(d[j]) < 0.5 for j in range(4) if j not in (i, mate))
    heave = [float(x) for x in re.search(r"per 1 mm \[N\]: (.+)", out).group(1).split()]
    assert heave == pytest.approx([sum(rows[c]) for c in ("FL", "FR", "RL", "RR")], abs=0.11)
    sig = [float(x) for x in re.search(r"sigma of each offset \[mm\]: (.+)", out).group(1).split()]
    assert all(0.0 < s < 1.0 for s in sig) and "status ACTIVE" in out
