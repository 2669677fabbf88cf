"""Output frames, alive counter, CRC, and sensor-frame encoders equal cantools."""
from __future__ import annotations

import itertools
import math
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fsae_wheelload.canio import (
    ChannelMap,
    FrameDecoder,
    OutputEncoder,
    crc8_sae_j1850,
    decode_bulk,
    encode_bulk,
    encode_sensor_frame,
    load_database,
)
from fsae_wheelload.mode import EstimatorMode

SENSOR_MESSAGES = ["Dampers", "Steering", "ImuAccel", "ImuGyro", "WheelSpeeds", "VehicleSpeed", "UprightAccel",
                   "WheelForceTransducer"]


@pytest.fixture(scope="module")
def db():
    return load_database()


def crc8_bitwise(data: bytes) -> int:
    """Independent CRC-8/SAE-J1850 straight from the definition (poly x^8+x^4+x^3+x^2+1)."""
    crc = 0xFF
    for byte in data:
        for i in range(7, -1, -1):
            bit = (byte >> i) & 1
            top = (crc >> 7) & 1
            crc = (crc << 1) & 0xFF
            if top ^ bit:
                crc ^= 0x1D
    return crc ^ 0xFF


def test_crc8_known_vector():
    assert crc8_sae_j1850(b"123456789") == 0x4B
    assert crc8_bitwise(b"123456789") == 0x4B
    assert crc8_sae_j1850(b"") == 0x00
    rng = np.random.default_rng(0)
    for _ in range(200):
        d = bytes(rng.integers(0, 256, rng.integers(0, 12), dtype=np.uint8))
        assert crc8_sae_j1850(d) == crc8_bitwise(d)


def test_alive_counter_wraps(db):
    enc = OutputEncoder(db)
    seen = [db.decode_message(0x302, enc.status(EstimatorMode.MODEL).data)["AliveCounter"] for _ in range(40)]
    assert seen[:17] == list(range(16)) + [0]
    assert all((b - a) % 16 == 1 for a, b in itertools.pairwise(seen))


def test_status_frame_decodes_and_crc_checks(db):
    enc = OutputEncoder(db)
    for mode in EstimatorMode:
        msg = enc.status(mode, stale_inputs=0b1000_1000_0001, inference_time_us=1234, dropped_frames=7,
                         timestamp=2.5)
        assert msg.arbitration_id == 0x302 and not msg.is_extended_id and msg.dlc == 8
        assert msg.timestamp == 2.5
        d = db.decode_message(0x302, msg.data, decode_choices=False)
        assert d["Mode"] == int(mode)
        assert d["StaleInputs"] == 0b1000_1000_0001
        assert d["InferenceTimeUs"] == 1234 and d["DroppedFrames"] == 7
        assert d["Crc8"] == crc8_bitwise(bytes(msg.data[:7])) == msg.data[7]
    # a flipped bit is caught
    data = bytearray(msg.data)
    data[3] ^= 0x10
    assert crc8_bitwise(bytes(data[:7])) != data[7]


def test_status_saturates(db):
    enc = OutputEncoder(db)
    d = db.decode_message(0x302, enc.status(7, 1 << 20 | 3, 10**9, -5).data, decode_choices=False)
    assert d["Mode"] == EstimatorMode.NO_OUTPUT
    assert d["StaleInputs"] == 3
    assert d["InferenceTimeUs"] == 65535 and d["DroppedFrames"] == 0
    d = db.decode_message(0x302, enc.status(float("nan"), float("nan"), float("nan"), None).data,
                          decode_choices=False)
    assert (d["Mode"], d["StaleInputs"], d["InferenceTimeUs"], d["DroppedFrames"]) == (3, 0xFFFF, 0xFFFF, 0xFFFF)


def test_estimate_and_sigma_equal_cantools(db):
    enc = OutputEncoder(db)
    rng = np.random.default_rng(1)
    for _ in range(300):
        fz = rng.uniform(-100, 33000, 4)
        sg = rng.uniform(-10, 7000, 4)
        m_est, m_sig, _ = enc.encode(fz, sg, EstimatorMode.MODEL)
        for msg, name, prefix, vals in ((m_est, "WheelLoadEstimate", "FzEst", fz), (m_sig, "WheelLoadSigma",
                                                                                     "FzSigma", sg)):
            m = db.get_message_by_name(name)
            clipped = {}
            for c, v in zip(("FL", "FR", "RL", "RR"), vals):
                s = m.get_signal_by_name(prefix + c)
                clipped[s.name] = min(max(float(v), s.minimum), s.maximum)
            assert bytes(msg.data) == m.encode(clipped, scaling=True, strict=True)


def test_nan_inf_garbage_never_raise(db):
    enc = OutputEncoder(db)
    dec = FrameDecoder(db)
    weird = [float("nan"), float("inf"), -float("inf"), None, "abc", 1e308, -1e308, 5e-324]
    for v in weird:
        for fz in ([v] * 4, v, [v], {"fl": v}, np.array([v] * 4, dtype=object), []):
            msgs = enc.encode(fz, fz, v, v, v, v, timestamp=v if isinstance(v, float) else None)
            assert len(msgs) == 3 and all(len(m.data) == 8 for m in msgs)
            for m in msgs:
                assert dec.decode(m) is not None
    assert enc.stats.nan > 0 and enc.stats.clipped > 0
    est = dec.decode(enc.estimate([float("nan"), float("inf"), -1.0, 1000.0]))
    assert math.isnan(est.channels["FzEstFL"])  # NaN -> SNA -> NaN
    assert est.channels["FzEstFR"] == 32767.0 and est.channels["FzEstRL"] == 0.0
    assert est.channels["FzEstRR"] == 1000.0


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=4, max_size=4),
       st.integers(-(2**40), 2**40), st.floats(allow_nan=True))
def test_output_fuzz(fz, ints, t):
    enc = _ENC
    for m in enc.encode(fz, fz, ints, ints, ints, ints, timestamp=t):
        assert len(m.data) == 8
        if m.arbitration_id == 0x302:
            assert m.data[7] == crc8_bitwise(bytes(m.data[:7]))


_ENC = OutputEncoder(load_database())


# ------------------------------------------------------------------ sensor frames
def _random_si(rng, cmap, db, message, n):
    """SI arrays spanning beyond the DBC range, with NaN/inf sprinkled in."""
    out = {}
    m = db.get_message_by_name(message)
    for spec in cmap.by_message(message):
        s = m.get_signal_by_name(spec.signal)
        a, b = spec.to_si(s.minimum), spec.to_si(s.maximum)
        lo, hi = min(a, b), max(a, b)
        span = hi - lo
        v = rng.uniform(lo - 0.1 * span, hi + 0.1 * span, n)
        v[rng.random(n) < 0.05] = np.nan
        v[rng.random(n) < 0.01] = np.inf
        v[rng.random(n) < 0.01] = -np.inf
        # exact half-quantum values exercise round-half-even
        k = rng.random(n) < 0.05
        v[k] = spec.to_si(np.round(rng.uniform(s.minimum, s.maximum, k.sum()) / s.scale) * s.scale + s.scale / 2)
        out[spec.name] = v
    return out


@pytest.mark.parametrize("message", SENSOR_MESSAGES)
def test_encode_bulk_equals_encode_sensor_frame(db, message):
    cmap = ChannelMap.default()
    rng = np.random.default_rng(zlib.crc32(message.encode()))
    n = 400
    si = _random_si(rng, cmap, db, message, n)
    bulk = encode_bulk(db, message, cmap, si)
    assert bulk.shape == (n, 8) and bulk.dtype == np.uint8
    for i in range(n):
        frame = encode_sensor_frame(db, message, {k: v[i] for k, v in si.items()}, cmap, timestamp=float(i))
        assert bytes(frame.data) == bytes(bulk[i]), (message, i, {k: v[i] for k, v in si.items()})


def test_sensor_round_trip_resolution(db):
    cmap = ChannelMap.default()
    dec = FrameDecoder(db, cmap)
    si = {"damper_fl": 0.012345, "damper_fr": -0.0501, "damper_rl": float("nan"), "damper_rr": 1.0}
    fr = dec.decode(encode_sensor_frame(db, "Dampers", si, cmap, timestamp=3.0))
    assert fr.timestamp == 3.0
    assert abs(fr.channels["damper_fl"] - 0.012345) <= 0.5e-5
    assert abs(fr.channels["damper_fr"] + 0.0501) <= 0.5e-5
    assert math.isnan(fr.channels["damper_rl"])
    assert fr.channels["damper_rr"] == pytest.approx(0.32767)  # clipped to DBC max
    # missing channel -> SNA
    fr = dec.decode(encode_sensor_frame(db, "Steering", {"rack": 0.01}, cmap))
    assert fr.channels["rack"] == pytest.approx(0.01) and math.isnan(fr.channels["steer_wheel"])
    fr = dec.decode(encode_sensor_frame(db, "ImuGyro", {"yaw_rate": math.radians(45.0)}, cmap))
    assert fr.channels["yaw_rate"] == pytest.approx(math.radians(45.0), abs=math.radians(0.005))


def test_encode_bulk_decode_bulk_round_trip(db):
    cmap = ChannelMap.default()
    n = 2000
    t = np.arange(n) * 0.002
    si = {f"damper_{c}": np.linspace(-0.05, 0.05, n) for c in ("fl", "fr", "rl", "rr")}
    data = encode_bulk(db, "Dampers", cmap, si)
    out = decode_bulk(t, np.full(n, 0x100), data, 8, db=db, channel_map=cmap)
    tt, ch = out["Dampers"]
    assert np.array_equal(tt, t)
    for k, v in si.items():
        assert np.max(np.abs(ch[k] - v)) <= 0.5e-5 + 1e-12


def test_encode_bulk_scalars_and_missing(db):
    cmap = ChannelMap.default()
    data = encode_bulk(db, "VehicleSpeed", cmap, {"speed": 12.34})
    assert data.shape == (1, 8)
    assert bytes(data[0]) == bytes(encode_sensor_frame(db, "VehicleSpeed", {"speed": 12.34}, cmap).data)
    data = encode_bulk(db, "WheelSpeeds", cmap, {"wheel_speed_fl": np.zeros(3)})
    assert data.shape == (3, 8) and all(bytes(r[2:]) == b"\xff" * 6 for r in data)  # missing -> SNA
