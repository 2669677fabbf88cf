"""The pot-noise watch (fsae_wheelload/pot_noise.py): the estimate, live = offline, the widening and its bit."""

from __future__ import annotations

import json

import can
import numpy as np
import pytest

from fsae_wheelload.canio.validity import StatusBits
from fsae_wheelload.mode import EstimatorMode
from fsae_wheelload.pot_noise import (
    NOISE_FILE,
    PotNoiseBand,
    PotNoiseError,
    PotNoiseFilter,
    pot_noise_offline,
)
from fsae_wheelload.replay import replay_logs
from fsae_wheelload.service import EstimatorService

T = 0.002
DAMPERS = 0x100


def _signal(n: int, sigma: float, seed: int = 0) -> np.ndarray:
    """Four pots: a 1.5 Hz body motion of 10 mm, a 14 Hz wheel hop of 2 mm, white noise of sigma."""
    t = np.arange(n) * T
    rng = np.random.default_rng(seed)
    motion = 0.01 * np.sin(2 * np.pi * 1.5 * t)[:, None] + 0.002 * np.sin(2 * np.pi * 14 * t[:, None] + np.arange(4))
    return motion + rng.normal(0.0, sigma, (n, 4))


@pytest.mark.parametrize("sigma", [2e-5, 1.5e-4])
def test_the_estimate_finds_white_noise_under_the_car_s_motion(sigma):
    s = pot_noise_offline(_signal(5000, sigma), np.arange(5000))
    np.testing.assert_allclose(np.median(s[300:], 0), sigma, rtol=0.05)


def test_live_equals_offline_bit_for_bit_through_nan_and_run_restarts():
    x = _signal(3000, 3e-5, seed=1)
    x[100, 1] = np.nan
    x[200:210, 2] = np.nan
    x[2500:, 3] = np.nan
    run = np.arange(3000)
    run[1500:] -= 1500  # a real gap: the run restarts
    off = pot_noise_offline(x, run)
    f = PotNoiseFilter()
    live = np.array([f.push(tuple(r), int(i)) for r, i in zip(x, run)])
    np.testing.assert_array_equal(live, off)  # NaN where no d4 yet, equal elsewhere
    assert np.isnan(off[:124]).all() and np.isfinite(off[124, 0])  # the 5th block (0.25 s) completes at 124
    assert np.isnan(off[1500:1624]).all()  # the restart forgets the old run
    assert np.isnan(off[2700:, 3]).all()  # an SNA pot: no estimate once its last blocks are out


def test_band_file_errors_name_the_file_and_key(tmp_path):
    p = tmp_path / NOISE_FILE
    p.write_text(json.dumps({"reference_mm": [0.02, 0.02, 0.02]}))
    with pytest.raises(PotNoiseError, match=r"pot_noise.json: key 'reference_mm': expected 4 numbers"):
        PotNoiseBand.from_file(p)
    p.write_text(json.dumps({"reference_mm": [0.02] * 4, "k_model": -1}))
    with pytest.raises(PotNoiseError, match=r"key 'k_model': expected a number in \[0, 10\]"):
        PotNoiseBand.from_file(p)
    p.write_text(json.dumps({"reference_mm": [0.02] * 4, "k_physics": [1, 2, 3]}))
    with pytest.raises(PotNoiseError, match=r"key 'k_physics': expected a number in \[0, 10\] or 4 of them"):
        PotNoiseBand.from_file(p)
    p.write_text(json.dumps({"reference_mm": [0.02] * 4, "k_model": [0.8, 0.8, 0.5, 0.4], "k_physics": 2}))
    band = PotNoiseBand.from_file(p)
    assert band.k_model == (0.8, 0.8, 0.5, 0.4) and band.k_physics == 2.0 and band.switch_rate
    p.write_text("{")
    with pytest.raises(PotNoiseError, match="not a readable JSON"):
        PotNoiseBand.from_file(p)


def _noisy(msgs: list[can.Message], db, sigma_counts: float, from_s: float) -> list[can.Message]:
    """The log with white noise (in raw counts, 0.01 mm each) on the four pots after ``from_s``."""
    rng = np.random.default_rng(3)
    dampers = db.get_message_by_name("Dampers")
    t0 = msgs[0].timestamp
    out = []
    for m in msgs:
        if m.arbitration_id == dampers.frame_id and m.timestamp - t0 >= from_s:
            raw = np.frombuffer(bytes(m.data), "<i2").astype(np.int64)
            raw = np.clip(raw + np.round(rng.normal(0.0, sigma_counts, 4)).astype(np.int64), -32767, 32767)
            m = can.Message(timestamp=m.timestamp, arbitration_id=m.arbitration_id, is_extended_id=m.is_extended_id,
                            data=raw.astype("<i2").tobytes(), dlc=8)
        out.append(m)
    return out


@pytest.fixture(scope="module")
def noisy_log(rt_messages, rt_db, tmp_path_factory):
    from fsae_wheelload.canio.logs import write_messages

    msgs = _noisy(rt_messages, rt_db, 15.0, 2.0)  # 0.15 mm on the pots from t = 2 s
    return msgs, write_messages(msgs, tmp_path_factory.mktemp("noise") / "noisy.blf")


def test_noisy_pots_widen_sigma_and_set_the_envelope_bit(noisy_log, rt_log, rt_estimator, rt_db):
    """The shipped FS car has its pot_noise.json: quiet pots change nothing, noisy pots widen sigma (bit 12)."""
    assert PotNoiseBand.for_vehicle(rt_estimator.vehicle.path) is not None
    _, log = noisy_log
    quiet = replay_logs([rt_log], rt_estimator, db=rt_db)
    noisy = replay_logs([log], rt_estimator, db=rt_db)
    plain = replay_logs([log], rt_estimator, db=rt_db, pot_noise=False)
    t = quiet.t - quiet.t[0]
    env = int(StatusBits.ENVELOPE)
    assert not (quiet.estimate.stale_bits & env).any()
    before, after = t < 2.0, t > 2.6  # the 0.5 s window has filled with noisy samples
    assert not (noisy.estimate.stale_bits[before] & env).any()
    assert (noisy.estimate.stale_bits[after] & env).all()
    ok = after & np.isfinite(noisy.estimate.sigma).all(1)
    ratio = noisy.estimate.sigma[ok] / plain.estimate.sigma[ok]
    assert ratio.min() > 1.0 and np.median(ratio) > 1.1  # what the order-1 rate leaves of 0.15 mm, on a ~60 N band
    np.testing.assert_array_equal(noisy.estimate.fz[before], plain.estimate.fz[before])
    # on the noisy rows the rate switches to the straight-line fit: the estimate gets better, not only wider
    truth = quiet.truth
    def rmse(r):
        e = (r.estimate.fz - truth)[after]
        return float(np.sqrt(np.nanmean(e * e)))
    assert rmse(noisy) < 0.8 * rmse(plain), (rmse(noisy), rmse(plain))
    phys = noisy.estimate.mode[after] == int(EstimatorMode.PHYSICS_FALLBACK)
    assert phys.mean() > 0.9  # a physics-only estimator: the band of the fallback rows is what widened


def test_live_service_widens_like_the_replay(noisy_log, rt_reference_estimator, rt_db):
    msgs, log = noisy_log
    out = []
    svc = EstimatorService(rt_reference_estimator, db=rt_db, on_estimate=lambda r, f: out.append(r))
    assert svc.pot_noise is not None
    for m in msgs:
        svc.handle(m)
    live_sigma = np.concatenate([r.sigma for r in out])
    live_bits = np.concatenate([r.stale_bits for r in out])
    ref = replay_logs([log], rt_reference_estimator, db=rt_db).estimate
    n = live_sigma.shape[0]
    env = int(StatusBits.ENVELOPE)
    np.testing.assert_array_equal(live_bits & env, ref.stale_bits[:n] & env)
    ok = np.isfinite(ref.sigma[:n]).all(1) & np.isfinite(live_sigma).all(1)
    np.testing.assert_allclose(live_sigma[ok], ref.sigma[:n][ok], rtol=1e-9)
    live_fz = np.concatenate([r.fz for r in out])
    np.testing.assert_allclose(live_fz[ok], ref.fz[:n][ok], rtol=1e-9)  # the switched rate too


def test_the_rate_switches_only_where_the_band_says_so(noisy_log, rt_db):
    """A band with switch_rate false (the passenger cars: the switch did not pay on val) leaves the rate alone."""
    from fsae_wheelload.canio.decode import decode_bulk, read_log
    from fsae_wheelload.window import windows_from_streams

    _, log = noisy_log
    a = read_log(log)
    ref = (2e-5,) * 4

    def win(band):
        return windows_from_streams(decode_bulk(a.t, a.ids, a.data, a.dlc, flags=a.flags, db=rt_db), pot_noise=band)

    plain, off, on = win(None), win(PotNoiseBand(ref, switch_rate=False)), win(PotNoiseBand(ref))
    np.testing.assert_array_equal(off.v_d, plain.v_d)
    np.testing.assert_array_equal(off.pot_noise, plain.pot_noise)  # measured either way
    t = plain.t - plain.t[0]
    np.testing.assert_array_equal(on.v_d[t < 2.0], plain.v_d[t < 2.0])
    late = t > 2.6
    # the straight-line slope of noisy pots is far steadier than the quadratic's
    assert np.std(np.diff(on.v_d[late], axis=0)) < 0.5 * np.std(np.diff(plain.v_d[late], axis=0))


def test_a_broken_pot_noise_file_leaves_the_service_running(tmp_path, rt_db, rt_messages):
    """Live, a wrong pot_noise.json is a warning naming the file and key; the service runs without the watch."""
    import logging
    import shutil

    from fsae_wheelload.estimator import build_estimator

    car = tmp_path / "car"
    shutil.copytree("models/fs_car", car, ignore=shutil.ignore_patterns("demo", "*.onnx", "*.pt"))
    (car / NOISE_FILE).write_text(json.dumps({"reference_mm": "0.02"}))
    est = build_estimator(car / "vehicle.toml", physics_only=True)
    seen: list[str] = []
    handler = logging.Handler(logging.WARNING)
    handler.emit = lambda r: seen.append(r.getMessage())  # type: ignore[method-assign]
    # its own handler, level and enabled flag: an earlier test's dask cluster may have reconfigured logging
    # (dictConfig disables the loggers that existed then)
    svc_log = logging.getLogger("fsae_wheelload.service")
    level, disabled = svc_log.level, svc_log.disabled
    svc_log.addHandler(handler)
    svc_log.setLevel(logging.WARNING)
    svc_log.disabled = False
    try:
        svc = EstimatorService(est, db=rt_db)
    finally:
        svc_log.removeHandler(handler)
        svc_log.setLevel(level)
        svc_log.disabled = disabled
    assert svc.pot_noise is None and svc.assembler.pot_noise_band is None
    assert any("pot_noise.json: key 'reference_mm'" in m for m in seen), seen
    for m in rt_messages[:3000]:
        svc.handle(m)
    assert svc.stats.estimates > 0 and svc.stats.handler_errors == 0
    with pytest.raises(PotNoiseError, match="reference_mm"):  # offline it is an error naming the file
        replay_logs([], est, db=rt_db)
