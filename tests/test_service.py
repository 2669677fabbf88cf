"""Live service on python-can's virtual bus: loopback equality, counters/CRC, reconnect, signals."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import can
import numpy as np
import pytest
from conftest import FS_CAR, REPO, crc8_j1850

from fsae_wheelload.canio.decode import FrameDecoder
from fsae_wheelload.canio.encode import OutputEncoder
from fsae_wheelload.canio.validity import StatusBits, ValidityTracker
from fsae_wheelload.service import EstimatorService, ServiceConfig, make_bus_factory
from fsae_wheelload.window_assembler import WindowAssembler

OUT_IDS = {768, 769, 770}
CLI = [sys.executable, "-c", "import sys; from fsae_wheelload.cli import main; sys.exit(main())"]




def test_crc_reference():
    assert crc8_j1850(b"123456789") == 0x4B


def _start(svc: EstimatorService) -> threading.Thread:
    th = threading.Thread(target=svc.run, daemon=True)
    th.start()
    deadline = time.monotonic() + 10
    while svc.bus is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert svc.bus is not None
    return th


def _expected(est, db, messages):
    """The estimation core run directly on the same frames (fresh decoder/tracker/assembler)."""
    dec, trk, asm, enc = FrameDecoder(db), ValidityTracker(db), WindowAssembler(), OutputEncoder(db)
    out = []
    for m in messages:
        f = dec.decode(m)
        if f is None:
            continue
        trk.update(f)
        if asm.update(f):
            r = est.estimate(asm.window(), trk.status(f.timestamp))
            out.append((r, enc.encode(r.fz[0], r.sigma[0], int(r.mode[0]), int(r.stale_bits[0]), 0, 0)))
    return out


def test_virtual_loopback_equals_estimator(rt_estimator, rt_db, rt_messages):
    chan = f"loop-{os.getpid()}-{time.monotonic_ns()}"
    msgs = rt_messages[: 6000]
    # watchdog off: it would add status frames before the feeder starts (tested on its own below)
    svc = EstimatorService(rt_estimator, make_bus_factory("virtual", chan), db=rt_db,
                           config=ServiceConfig(watchdog_period_s=0))
    th = _start(svc)
    reader = can.Bus(interface="virtual", channel=chan)
    feeder = can.Bus(interface="virtual", channel=chan, preserve_timestamps=True)
    got: list[can.Message] = []
    try:
        for m in msgs:
            feeder.send(m)
        n_trig = sum(1 for m in msgs if m.arbitration_id == 256)
        deadline = time.monotonic() + 60
        while len(got) < 3 * n_trig and time.monotonic() < deadline:
            r = reader.recv(timeout=0.5)
            if r is not None and r.arbitration_id in OUT_IDS:
                got.append(r)
        # the frames after the last trigger are still being handled when its answer arrives:
        # stop only once the service has taken every frame sent (a condition, not a sleep)
        while svc.stats.frames_in < len(msgs) and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        svc.stop()
        th.join(10)
        reader.shutdown()
        feeder.shutdown()
    st = svc.stats
    assert st.frames_in == len(msgs) == st.decoded + st.rejected
    assert st.handler_errors == 0 and st.dropped == 0 and st.send_errors == 0
    exp = _expected(rt_estimator, rt_db, msgs)
    assert len(got) == 3 * len(exp) == 3 * st.estimates
    alive = None
    for i, (res, frames) in enumerate(exp):
        est_f, sig_f, stat_f = got[3 * i: 3 * i + 3]
        assert (est_f.arbitration_id, sig_f.arbitration_id, stat_f.arbitration_id) == (768, 769, 770)
        assert bytes(est_f.data) == bytes(frames[0].data)
        assert bytes(sig_f.data) == bytes(frames[1].data)
        d = bytes(stat_f.data)
        assert crc8_j1850(d[:7]) == d[7]
        s = rt_db.decode_message(770, d, decode_choices=False)
        assert s["Mode"] == int(res.mode[0])
        assert s["StaleInputs"] == int(res.stale_bits[0])
        assert s["DroppedFrames"] == 0
        if alive is not None:
            assert s["AliveCounter"] == (alive + 1) % 16
        alive = s["AliveCounter"]
    # decoded values: the estimate in N to the DBC resolution
    fz = np.array([[rt_db.decode_message(768, bytes(g.data), decode_choices=False)[f"FzEst{c}"] for c in ("FL", "FR", "RL", "RR")]
                   for g in got[0::3]], dtype=float)
    ref = np.concatenate([r.fz for r, _ in exp])
    ok = np.isfinite(ref).all(1)
    np.testing.assert_allclose(fz[ok], np.clip(ref[ok], 0, 32767), atol=0.25 + 1e-9)


class FlakyBus(can.BusABC):
    """A bus that fails on demand: recv raises once after ``fail_after`` frames; send may raise."""

    def __init__(self, frames, fail_after=None, send_fails=0, **kw):
        self.frames = list(frames)
        self.fail_after = fail_after
        self.send_fails = send_fails
        self.sent: list[can.Message] = []
        self.attempts = 0
        self.channel_info = "flaky"
        super().__init__(channel="flaky", **kw)

    def _recv_internal(self, timeout):
        if self.fail_after is not None and self.fail_after <= 0:
            self.fail_after = None
            raise can.CanOperationError("device went away")
        if not self.frames:
            time.sleep(min(timeout or 0.01, 0.01))
            return None, False
        if self.fail_after is not None:
            self.fail_after -= 1
        return self.frames.pop(0), False

    def send(self, msg, timeout=None):
        self.attempts += 1
        if self.send_fails > 0:
            self.send_fails -= 1
            raise can.CanOperationError("tx buffer full")
        self.sent.append(msg)

    def shutdown(self):
        super().shutdown()


def test_bus_goes_away_and_comes_back(rt_estimator, rt_db, rt_messages):
    msgs = rt_messages[:400]
    made: list[FlakyBus] = []

    def factory():
        if len(made) == 1 and not getattr(factory, "failed_once", False):
            factory.failed_once = True
            raise OSError("No such device")  # first reconnect attempt fails
        b = FlakyBus(msgs[:200] if not made else msgs[200:], fail_after=150 if not made else None)
        made.append(b)
        return b

    cfg = ServiceConfig(reconnect_min_s=0.01, reconnect_max_s=0.05, poll_s=0.01)
    svc = EstimatorService(rt_estimator, factory, db=rt_db, config=cfg)
    th = threading.Thread(target=svc.run, kwargs={"duration": 20}, daemon=True)
    th.start()
    deadline = time.monotonic() + 20
    while svc.stats.frames_in < 350 and time.monotonic() < deadline:
        time.sleep(0.02)
    svc.stop()
    th.join(10)
    assert not th.is_alive()
    st = svc.stats
    assert st.bus_errors >= 1 and st.connect_failures == 1
    assert st.reconnect_attempts == 2 and st.reconnects == 1  # one failed try, one that worked
    assert "reconnects 1 ok of 2 attempts" in svc.summary()
    assert st.frames_in >= 350 and st.frames_in == st.decoded + st.rejected
    assert len(made) == 2 and made[1].sent  # estimates flow again on the new bus


def test_send_errors_are_counted_and_flagged(rt_estimator, rt_db, rt_messages):
    bus = FlakyBus([], send_fails=6)
    svc = EstimatorService(rt_estimator, db=rt_db)
    svc.bus = bus
    for m in rt_messages[:300]:
        svc.handle(m)
    assert svc.stats.send_errors == 6 and svc.stats.handler_errors == 0
    status = [m for m in bus.sent if m.arbitration_id == 770]
    bits = [rt_db.decode_message(770, bytes(m.data), decode_choices=False)["StaleInputs"] for m in status]
    assert bits and all(b & int(StatusBits.BUS_ERROR) for b in bits[:3])
    bus.shutdown()


def test_fixed_rate_mode_ticks(rt_estimator, rt_db, rt_messages):
    bus = FlakyBus([])
    svc = EstimatorService(rt_estimator, db=rt_db, config=ServiceConfig(rate_hz=100))
    svc.bus = bus
    for m in rt_messages[:500]:
        svc.handle(m)
    assert svc.stats.estimates == 0  # no estimate on damper frames in fixed-rate mode
    svc.tick()
    svc.tick()
    assert svc.stats.estimates == 2 and len(bus.sent) == 6
    bus.shutdown()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_cli_run_stops_cleanly_on_signal(sig):
    chan = f"sig-{os.getpid()}-{sig}"
    p = subprocess.Popen(CLI + ["run", "--interface", "virtual",
                          "--channel", chan, "--vehicle", str(FS_CAR), "--physics-only", "--duration", "60"],
                         cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        buf = ""
        while "listening on" not in buf and time.monotonic() < deadline:
            line = p.stderr.readline()
            if not line:
                break
            buf += line
        assert "listening on" in buf, buf
        p.send_signal(sig)
        out, err = p.communicate(timeout=15)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    assert "frames in 0" in out and "stopped" in err


@pytest.mark.parametrize("freeze", [True, False])
def test_serving_freezes_what_is_loaded_out_of_the_collector(freeze, rt_estimator, rt_db):
    """A full collection walks every object of the process: in `make demo` one took 138 ms, stalled every thread
    and shed a trigger. run() puts what is loaded by then out of its sight (ServiceConfig.gc_freeze)."""
    import gc

    gc.unfreeze()
    chan = f"freeze-{os.getpid()}-{freeze}"
    svc = EstimatorService(rt_estimator, make_bus_factory("virtual", chan), db=rt_db,
                           config=ServiceConfig(stats_interval_s=0, gc_freeze=freeze))
    th = _start(svc)
    try:
        assert (gc.get_freeze_count() > 0) == freeze
    finally:
        svc.stop()
        th.join(timeout=5)
        gc.unfreeze()
