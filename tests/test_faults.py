"""Fault injection through the live service: each input stale / NaN / stuck / out of range and back,
error frames, a flood of unknown frames, and a hypothesis fuzz of random frames."""

from __future__ import annotations

import math

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fsae_wheelload.backend import BackendOutput
from fsae_wheelload.canio.decode import FrameDecoder
from fsae_wheelload.canio.encode import encode_sensor_frame
from fsae_wheelload.canio.validity import StatusBits
from fsae_wheelload.estimator import Estimator
from fsae_wheelload.mode import EstimatorMode
from fsae_wheelload.service import EstimatorService

M = EstimatorMode
B = StatusBits
FAULT = (1.5, 2.5)  # fault active in [1.5, 2.5) s of the 4 s log


class CaptureBus(can.BusABC):
    def __init__(self):
        self.sent: list[can.Message] = []
        self.channel_info = "capture"
        super().__init__(channel="capture")

    def _recv_internal(self, timeout):
        return None, False

    def send(self, msg, timeout=None):
        self.sent.append(msg)


class OkModel:
    name = "fake-model"

    def predict(self, inputs):
        return BackendOutput(inputs.fz_phys + 1.0, np.full_like(inputs.fz_phys, 30.0))


@pytest.fixture(scope="module")
def model_estimator(rt_estimator):
    return Estimator(rt_estimator.vehicle, rt_estimator.lut, OkModel(), rt_estimator.channel_map)


def _serve(est, db, messages):
    svc = EstimatorService(est, db=db)
    bus = CaptureBus()
    svc.bus = bus
    for m in messages:
        svc.listener.on_message_received(m)
    st = svc.stats
    assert st.handler_errors == 0
    assert st.frames_in == st.decoded + st.rejected == len(messages)
    out = []
    for m in bus.sent:
        if m.arbitration_id == 770:
            s = db.decode_message(770, bytes(m.data), decode_choices=False)
            out.append((m.timestamp, s["Mode"], s["StaleInputs"]))
        elif m.arbitration_id == 768:
            last_est = db.decode_message(768, bytes(m.data), decode_choices=False)
            out_est = last_est
    bus.shutdown()
    return np.array(out), svc, (out_est if bus.sent else None)


def _phase(status, lo, hi):
    sel = (status[:, 0] >= lo) & (status[:, 0] < hi)
    assert sel.any()
    return status[sel, 1].astype(int), status[sel, 2].astype(int)


def _mutate(db, messages, fn):
    """Apply fn(name, channels dict) -> dict | None (None: drop) to frames inside the fault window."""
    dec = FrameDecoder(db)
    out = []
    for m in messages:
        if FAULT[0] <= m.timestamp < FAULT[1]:
            f = dec.decode(m)
            if f is not None:
                ch = fn(f.message, dict(f.channels))
                if ch is None:
                    continue
                if ch != f.channels:
                    m = encode_sensor_frame(db, f.message, ch, timestamp=m.timestamp)
        out.append(m)
    return out


def _drop(msg):
    return lambda name, ch: None if name == msg else ch


def _set(msg, **vals):
    def fn(name, ch):
        if name == msg:
            ch.update(vals)
        return ch
    return fn


CASES = {
    # name: (mutator, expected mode during, bits that must be set during)
    "gyro stale": (_drop("ImuGyro"), {M.PHYSICS_FALLBACK}, B.IMU_GYRO),
    "accel stale": (_drop("ImuAccel"), {M.PHYSICS_FALLBACK}, B.IMU_ACCEL),
    "speed stale": (_drop("VehicleSpeed"), {M.PHYSICS_FALLBACK}, B.VEHICLE_SPEED),
    "steering stale": (_drop("Steering"), {M.DEGRADED}, B.STEERING),
    "damper NaN": (_set("Dampers", damper_rl=math.nan), {M.DEGRADED}, B.NAN_INPUT),
    "gyro NaN": (_set("ImuGyro", yaw_rate=math.nan), {M.PHYSICS_FALLBACK}, B.NAN_INPUT),
    "damper out of range": (_set("Dampers", damper_fr=0.045), {M.DEGRADED}, B.OUT_OF_RANGE),
    "damper stuck": (_set("Dampers", damper_fl=0.00123), {M.DEGRADED}, B.STUCK),
    "all dampers NaN": (lambda n, ch: {**ch, **{k: math.nan for k in ch}} if n == "Dampers" else ch,
                        {M.DEGRADED}, B.NAN_INPUT),
    "dampers NaN, accel stale": (lambda n, ch: None if n == "ImuAccel" else
                                 ({k: math.nan for k in ch} if n == "Dampers" else ch),
                                 {M.NO_OUTPUT}, B.IMU_ACCEL | B.NAN_INPUT),
}


@pytest.mark.parametrize("case", list(CASES))
def test_fault_sets_bits_falls_back_and_recovers(case, model_estimator, rt_db, rt_messages):
    fn, modes, bits = CASES[case]
    window = [m for m in rt_messages if 0.9 <= m.timestamp < 3.2]  # keeps the suite fast
    status, _, _ = _serve(model_estimator, rt_db, _mutate(rt_db, window, fn))
    before_m, before_b = _phase(status, 1.0, FAULT[0])
    assert (before_m == M.MODEL).all() and (before_b == 0).all()
    settle = 0.6 if case == "damper stuck" else 0.05  # stuck needs stuck_after_s = 0.5 s
    dur_m, dur_b = _phase(status, FAULT[0] + settle, FAULT[1])
    assert set(dur_m.tolist()) <= {int(m) for m in modes}, (case, set(dur_m.tolist()))
    assert ((dur_b & int(bits)) == int(bits)).all(), (case, hex(int(dur_b[0])))
    # recovery without intervention (stuck: the value changes again at once)
    after_m, after_b = _phase(status, FAULT[1] + 0.1, 3.2)
    assert (after_m == M.MODEL).all(), (case, set(after_m.tolist()))
    assert (after_b == 0).all()


def test_no_output_sends_sna(rt_estimator, rt_db, rt_messages):
    fn = CASES["dampers NaN, accel stale"][0]
    msgs = [m for m in _mutate(rt_db, rt_messages, fn) if m.timestamp < 2.2]
    status, _, last = _serve(rt_estimator, rt_db, msgs)
    assert status[-1, 1] == M.NO_OUTPUT
    assert all(v == 65535 * 0.5 for v in last.values())  # raw 0xFFFF = SNA on every corner


def test_error_frames_set_bus_error_bit(rt_estimator, rt_db, rt_messages):
    msgs = []
    for m in rt_messages[:5000]:
        msgs.append(m)
        if 0.5 < m.timestamp < 0.6 and m.arbitration_id == 256:
            msgs.append(can.Message(timestamp=m.timestamp, is_error_frame=True, arbitration_id=0x20000004))
    status, svc, _ = _serve(rt_estimator, rt_db, msgs)
    _, b = _phase(status, 0.55, 0.9)
    assert (b & int(B.BUS_ERROR)).all()
    _, b = _phase(status, 1.2, 1.6)  # held bus_error_hold_s = 0.5 s, then clears
    assert not (b & int(B.BUS_ERROR)).any()
    assert svc.stats.bus_errors > 0 and svc.decoder.counters.error_frame > 0


def test_flood_of_unknown_and_odd_frames_changes_nothing(rt_estimator, rt_db, rt_messages):
    base = rt_messages[:3000]
    rng = np.random.default_rng(1)
    flood = []
    for m in base:
        flood.append(m)
        for _ in range(5):
            kind = rng.integers(0, 5)
            ts = m.timestamp
            if kind == 0:
                flood.append(can.Message(timestamp=ts, arbitration_id=int(rng.integers(0x400, 0x7FF)), data=bytes(8)))
            elif kind == 1:
                flood.append(can.Message(timestamp=ts, arbitration_id=256, dlc=3, data=b"\x01\x02\x03"))  # bad DLC
            elif kind == 2:
                flood.append(can.Message(timestamp=ts, arbitration_id=257, is_remote_frame=True, dlc=8))
            elif kind == 3:
                flood.append(can.Message(timestamp=ts, arbitration_id=258, is_fd=True, data=bytes(64)))
            else:
                flood.append(can.Message(timestamp=ts, arbitration_id=0x1ABCDEF, is_extended_id=True, data=bytes(8)))
    s0, _, _ = _serve(rt_estimator, rt_db, base)
    s1, svc1, _ = _serve(rt_estimator, rt_db, flood)
    np.testing.assert_array_equal(s0, s1)
    c = svc1.decoder.counters
    assert c.received == len(flood) and c.decoded == len(base)
    assert c.unknown_id + c.bad_dlc + c.remote_frame + c.fd_frame == len(flood) - len(base)


# ------------------------------------------------------------------------------ fuzz
_IDS = st.one_of(st.sampled_from([256, 257, 258, 259, 260, 261, 262, 512, 768, 769, 770]),
                 st.integers(0, 0x7FF))


@st.composite
def frames(draw):
    ext = draw(st.booleans()) if draw(st.integers(0, 9)) == 0 else False
    fid = draw(st.integers(0, 0x1FFFFFFF)) if ext else draw(_IDS)
    fd = draw(st.integers(0, 19)) == 0
    n = draw(st.sampled_from([0, 1, 2, 8, 12, 16, 24, 32, 48, 64])) if fd else draw(st.integers(0, 8))
    if draw(st.integers(0, 2)) == 0:
        n = 8  # mostly well-formed lengths so payloads reach the estimator
    data = draw(st.binary(min_size=n, max_size=n))
    flag = draw(st.integers(0, 29))
    ts = draw(st.floats(allow_nan=True, allow_infinity=True)) if flag == 0 else \
        draw(st.floats(0, 100))
    return can.Message(timestamp=ts, arbitration_id=fid, is_extended_id=ext, is_fd=fd, data=data,
                       dlc=draw(st.integers(0, 15)) if flag == 1 else n,
                       is_remote_frame=flag == 2, is_error_frame=flag == 3, check=False)


@pytest.fixture(scope="module")
def fuzz_service(rt_estimator, rt_db):
    svc = EstimatorService(rt_estimator, db=rt_db)
    svc.bus = CaptureBus()
    yield svc
    svc.bus.shutdown()


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                   HealthCheck.too_slow])
@given(st.lists(frames(), min_size=1, max_size=12))
def test_fuzz_random_frames_through_service(fuzz_service, batch):
    svc = fuzz_service
    before = svc.stats.frames_in
    for m in batch:
        svc.listener.on_message_received(m)
    svc.bus.sent.clear()
    st_ = svc.stats
    assert st_.frames_in - before == len(batch)
    assert st_.frames_in == st_.decoded + st_.rejected
    assert st_.handler_errors == 0  # nothing was even caught: no exception happened inside
    c = svc.decoder.counters
    assert c.consistent() and c.exception == 0


@settings(max_examples=3000, deadline=None)
@given(frames())
def test_fuzz_decoder_never_raises(rt_db, m):
    dec = FrameDecoder(rt_db)
    dec.decode(m)
    assert dec.counters.consistent() and dec.counters.received == 1
