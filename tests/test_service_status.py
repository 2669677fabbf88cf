"""The status frame never goes silent, and the service's clock and bus lifecycle survive glitches.

* skipped (late) triggers still send EstimatorStatus, DroppedFrames counting them;
* in trigger mode the watchdog sends status with bit 0 at the nominal rate while Dampers is missing;
* one frame stamped +1 h does not latch the service clock ahead (``--rate`` mode kept NO_OUTPUT
  for an hour before), a consistent clock step is followed;
* closing a bus whose shutdown fails (python-can-remote after its server went away: OSError 107)
  leaves no "Exception ignored" at garbage collection;
* the health line counts reconnect attempts and successful reconnects separately
  (``tests/test_service.py::test_bus_goes_away_and_comes_back``).
"""

from __future__ import annotations

import errno
import gc
import itertools
import queue
import sys
import threading
import time

import can
import pytest
from conftest import crc8_j1850

from fsae_wheelload.canio.validity import StatusBits, ValidityConfig
from fsae_wheelload.mode import EstimatorMode
from fsae_wheelload.service import EstimatorService, ServiceConfig

DAMPERS, IMU_ACCEL, STATUS = 256, 258, 770


class QueueBus(can.BusABC):
    """Receives what a test puts in ``inbox``; records what the service sends with a monotonic stamp."""

    def __init__(self, **kw):
        self.inbox: queue.Queue[can.Message] = queue.Queue()
        self.sent: list[tuple[float, can.Message]] = []
        self.channel_info = "queue"
        super().__init__(channel="queue", **kw)

    def _recv_internal(self, timeout):
        try:
            return self.inbox.get(timeout=min(timeout or 0.01, 0.01)), False
        except queue.Empty:
            return None, False

    def send(self, msg, timeout=None):
        self.sent.append((time.monotonic(), msg))


def _status(db, msgs):
    out = []
    for m in msgs:
        if m.arbitration_id == STATUS:
            d = bytes(m.data)
            assert crc8_j1850(d[:7]) == d[7]
            out.append(db.decode_message(STATUS, d, decode_choices=False))
    return out


def _restamp(m: can.Message, ts: float) -> can.Message:
    return can.Message(timestamp=ts, arbitration_id=m.arbitration_id, is_extended_id=False, dlc=m.dlc, data=m.data)


def _alive_ok(status) -> bool:
    alive = [s["AliveCounter"] for s in status]
    return all(b == (a + 1) % 16 for a, b in itertools.pairwise(alive))


def test_skipped_triggers_still_send_status(rt_estimator, rt_db, rt_messages):
    """Overload: every Dampers frame of the second half is older than the deadline when handled."""
    svc = EstimatorService(rt_estimator, db=rt_db, config=ServiceConfig(deadline_s=0.004))
    bus = QueueBus()
    svc.bus = bus
    msgs = rt_messages[:3000]
    half = len(msgs) // 2
    for i, m in enumerate(msgs):
        # on the wall clock, as a live interface stamps them; the first half can never be late (a
        # preempted test process), the second half always is (50 ms > 4 ms)
        svc.config.deadline_s = 10.0 if i < half else 0.004
        late = 0.050 if i >= half else 0.0
        svc.handle(_restamp(m, time.time() - late))
    st = svc.stats
    n_trig = sum(1 for m in msgs if m.arbitration_id == DAMPERS)
    n_late = sum(1 for m in msgs[half:] if m.arbitration_id == DAMPERS)
    assert st.handler_errors == 0 and st.triggers == n_trig
    assert st.dropped == n_late and st.status_only == n_late and st.estimates == n_trig - n_late
    sent = [m for _, m in bus.sent]
    status = _status(rt_db, sent)
    assert len(status) == n_trig  # one status per trigger, estimated or not
    assert sum(1 for m in sent if m.arbitration_id == 768) == n_trig - n_late
    assert _alive_ok(status)
    dropped = [s["DroppedFrames"] for s in status]
    assert dropped[: n_trig - n_late] == [0] * (n_trig - n_late)
    assert dropped[n_trig - n_late:] == list(range(1, n_late + 1))  # each skip counted in its own frame
    skipped = status[n_trig - n_late:]
    assert all(s["InferenceTimeUs"] == 0 for s in skipped)
    assert all(s["Mode"] == status[n_trig - n_late - 1]["Mode"] for s in skipped)  # the latest estimate's mode
    assert not any(s["StaleInputs"] & int(StatusBits.DAMPERS) for s in status)
    bus.shutdown()


def test_watchdog_status_while_dampers_missing(rt_estimator, rt_db, rt_messages):
    """No traffic, then full traffic, then everything but Dampers: watchdog status with bit 0 whenever
    no trigger is handled, at the DBC's EstimatorStatus cycle (2 ms), and none while triggers flow."""
    bus = QueueBus()
    svc = EstimatorService(rt_estimator, lambda: bus, db=rt_db, config=ServiceConfig(stats_interval_s=0, poll_s=0.01))
    assert svc.watchdog_period_s == pytest.approx(0.002) and svc.watchdog_after_s == pytest.approx(0.010)
    th = threading.Thread(target=svc.run, kwargs={"duration": 30}, daemon=True)
    marks = {"a": time.monotonic()}
    th.start()

    def play(msgs, keep):
        """Frames at real time, stamped with the wall clock at hand-over (as a live interface does)."""
        t0, first = time.monotonic(), msgs[0].timestamp
        for m in msgs:
            d = t0 + (m.timestamp - first) - time.monotonic()
            if d > 0:
                time.sleep(d)
            if keep(m):
                bus.inbox.put(_restamp(m, time.time()))

    try:
        time.sleep(0.4)  # phase A: nothing on the bus
        marks["b"] = time.monotonic()
        play([m for m in rt_messages if 0.5 <= m.timestamp < 1.0], lambda m: True)  # phase B
        marks["c"] = time.monotonic()
        play([m for m in rt_messages if 1.0 <= m.timestamp < 1.5], lambda m: m.arbitration_id != DAMPERS)
        marks["end"] = time.monotonic()
    finally:
        svc.stop()
        th.join(10)
    assert not th.is_alive() and svc.stats.handler_errors == 0

    sent = [(t, m) for t, m in bus.sent if m.arbitration_id == STATUS]
    decoded = list(zip([t for t, _ in sent], _status(rt_db, [m for _, m in sent]), strict=True))

    def phase(lo, hi):
        return [(t, s) for t, s in decoded if lo <= t < hi]

    every = [s for _, s in phase(0, float("inf"))]
    assert _alive_ok(every)  # one counter across trigger, skipped and watchdog frames
    wd = [s for s in every if s["StaleInputs"] & int(StatusBits.DAMPERS)]
    assert len(wd) == svc.stats.watchdog_status
    assert all(s["Mode"] == int(EstimatorMode.NO_OUTPUT) and s["InferenceTimeUs"] == 0 for s in wd)
    for name, lo, hi in (("A", marks["a"], marks["b"]), ("C", marks["c"] + 0.02, marks["end"])):
        frames = [s for _, s in phase(lo, hi)]
        nominal = (hi - lo - 0.010) / 0.002
        # all watchdog frames; the rate within loose bounds (a loaded CI box), never a burst above it
        assert frames and all(s["StaleInputs"] & int(StatusBits.DAMPERS) for s in frames), name
        assert 0.2 * nominal <= len(frames) <= 1.1 * nominal + 3, (name, len(frames), nominal)
    a_bits = [s["StaleInputs"] for _, s in phase(marks["a"], marks["b"])]
    c_bits = [s["StaleInputs"] for _, s in phase(marks["c"] + 0.02, marks["end"])]
    assert all(b & int(StatusBits.IMU_ACCEL) for b in a_bits)  # nothing ever arrived: everything stale
    # only Dampers is missing (the in-process feeder thread may stall on a loaded box: most, not all)
    assert sum(not b & int(StatusBits.IMU_ACCEL) for b in c_bits) >= 0.5 * len(c_bits)
    b = [s for _, s in phase(marks["b"] + 0.02, marks["c"])]
    trig = [s for s in b if not s["StaleInputs"] & int(StatusBits.DAMPERS)]
    assert len(trig) >= 0.5 * len(b)  # triggers answer; the watchdog only fills stalls of >= 10 ms


def _rate_service(est, db, msgs):
    # stale after 2 s: a preempted test process (a loaded CI box) between feed and tick changes nothing
    svc = EstimatorService(est, db=db, config=ServiceConfig(rate_hz=100), validity_config=ValidityConfig(min_timeout_s=2.0))
    bus = QueueBus()
    svc.bus = bus
    for m in msgs:
        svc.handle(m)
    return svc, bus


def test_future_stamped_frame_does_not_latch_the_clock(rt_estimator, rt_db, rt_messages):
    msgs = [m for m in rt_messages if m.timestamp < 1.0]
    glitch = max(i for i, m in enumerate(msgs) if m.arbitration_id == IMU_ACCEL)  # the last ImuAccel frame ...
    bad = list(msgs)
    bad[glitch] = _restamp(msgs[glitch], msgs[glitch].timestamp + 3600.0)  # ... stamped +1 h
    ref, ref_bus = _rate_service(rt_estimator, rt_db, msgs)
    ref.tick()  # at once: the tick's time is the latest stamp + the monotonic time since
    svc, bus = _rate_service(rt_estimator, rt_db, bad)
    svc.tick()
    assert svc.stats.clock_glitches == 1 and svc.stats.clock_resyncs == 0 and svc.stats.handler_errors == 0
    assert abs(svc.now() - msgs[-1].timestamp) < 1.0  # the service clock stayed on the frames' clock
    s_ref, s = _status(rt_db, [m for _, m in ref_bus.sent])[-1], _status(rt_db, [m for _, m in bus.sent])[-1]
    assert s["Mode"] != int(EstimatorMode.NO_OUTPUT)
    assert (s["Mode"], s["StaleInputs"]) == (s_ref["Mode"], s_ref["StaleInputs"])
    # the glitch frame was re-stamped, so it does not keep ImuAccel "fresh" for an hour either
    t_end = msgs[-1].timestamp
    for m in rt_messages:
        if t_end < m.timestamp < t_end + 2.5 and m.arbitration_id != IMU_ACCEL:
            svc.handle(m)
    svc.tick()
    assert _status(rt_db, [m for _, m in bus.sent])[-1]["StaleInputs"] & int(StatusBits.IMU_ACCEL)


def test_future_stamped_trigger_and_a_real_clock_step(rt_estimator, rt_db, rt_messages):
    """Trigger mode: a Dampers frame +1 h is estimated at the service clock; a consistent step of the
    frames' clock (every frame +1 h from some point on) is followed after clock_resync_frames frames."""
    svc = EstimatorService(rt_estimator, db=rt_db)
    bus = QueueBus()
    svc.bus = bus
    msgs = [m for m in rt_messages if m.timestamp < 1.0]
    k = next(i for i, m in enumerate(msgs) if m.arbitration_id == DAMPERS and m.timestamp > 0.5)
    for i, m in enumerate(msgs):
        svc.handle(_restamp(m, m.timestamp + 3600.0) if i == k else m)
    st = svc.stats
    assert st.clock_glitches == 1 and st.estimates == st.triggers
    out = [m for _, m in bus.sent if m.arbitration_id == STATUS]
    assert all(m.timestamp < 2.0 for m in out)  # no output frame carries the glitch stamp
    assert all(s["Mode"] != int(EstimatorMode.NO_OUTPUT) for s in _status(rt_db, out))
    n = svc.config.clock_resync_frames
    for m in rt_messages:
        if 1.0 <= m.timestamp < 1.5:
            svc.handle(_restamp(m, m.timestamp + 3600.0))
    assert st.clock_resyncs == 1 and st.clock_glitches == 1 + n - 1
    assert svc.now() > 3600.0


class PeerGoneBus(can.BusABC):
    """Like python-can-remote's RemoteBus after its server went away: recv raises, and shutdown raises
    OSError 107 (ENOTCONN) *before* BusABC.shutdown marks the bus shut down, so BusABC.__del__ retries."""

    made = 0

    def __init__(self, frames, **kw):
        self.frames = list(frames)
        self.gone = False
        self.channel_info = "peer-gone"
        PeerGoneBus.made += 1
        super().__init__(channel="peer-gone", **kw)

    def _recv_internal(self, timeout):
        if self.frames:
            return self.frames.pop(0), False
        if PeerGoneBus.made == 1:  # the first connection dies once its frames are played
            self.gone = True
            raise can.CanOperationError("connection to server lost")
        time.sleep(0.005)
        return None, False

    def send(self, msg, timeout=None):
        if self.gone:
            raise can.CanOperationError("not connected")

    def shutdown(self):
        if self._is_shutdown:
            return
        if self.gone:
            raise OSError(errno.ENOTCONN, "Transport endpoint is not connected")
        super().shutdown()


def test_clean_shutdown_after_a_reconnect(rt_estimator, rt_db, rt_messages):
    PeerGoneBus.made = 0
    unraisable = []
    old_hook = sys.unraisablehook
    sys.unraisablehook = unraisable.append
    try:
        made: list[PeerGoneBus] = []

        def factory():
            b = PeerGoneBus(rt_messages[:200] if not made else rt_messages[200:400])
            made.append(b)
            return b

        cfg = ServiceConfig(reconnect_min_s=0.01, reconnect_max_s=0.05, poll_s=0.01, stats_interval_s=0)
        svc = EstimatorService(rt_estimator, factory, db=rt_db, config=cfg)
        th = threading.Thread(target=svc.run, kwargs={"duration": 20}, daemon=True)
        th.start()
        deadline = time.monotonic() + 20
        while svc.stats.frames_in < 400 and time.monotonic() < deadline:
            time.sleep(0.02)
        made[-1].gone = True  # the second connection's peer goes away too: the final close fails as well
        svc.stop()
        th.join(10)
        assert not th.is_alive()
        assert svc.stats.reconnects == 1 and svc.stats.reconnect_attempts == 1
        assert all(b._is_shutdown for b in made)
        made.clear()
        del svc, factory, th
        gc.collect()
    finally:
        sys.unraisablehook = old_hook
    assert not unraisable, [f"{u.exc_type.__name__}: {u.exc_value} in {u.object}" for u in unraisable]
