"""Soak in fast-forward: simulated traffic straight into the listener callback (no sleeping),
memory growth bounded (tracemalloc), every frame accounted for (in = decoded + rejected).

The estimate runs at a fixed 10 Hz here (`ServiceConfig.rate_hz`) so an hour of frames
fits in minutes; the per-frame path, which sees every one of the ~9 M frames, is the one
under test for leaks. The hour is `slow`; five simulated minutes run in the default suite.
"""

from __future__ import annotations

import tracemalloc

import can
import pytest

from fsae_wheelload.service import EstimatorService, ServiceConfig


class CountingBus(can.BusABC):
    def __init__(self):
        self.n = 0
        self.channel_info = "count"
        super().__init__(channel="count")

    def _recv_internal(self, timeout):
        return None, False

    def send(self, msg, timeout=None):
        self.n += 1


def soak(est, db, messages, seconds: float, tick_hz: float = 10.0, warmup_s: float = 60.0):
    base = [can.Message(timestamp=m.timestamp, arbitration_id=m.arbitration_id, data=m.data, dlc=m.dlc)
            for m in messages]
    base += [can.Message(timestamp=base[-1].timestamp, arbitration_id=0x7AB, data=bytes(8))]  # 1 unknown per loop
    period = round(base[-1].timestamp - base[0].timestamp + 0.002, 3)
    orig = [m.timestamp for m in base]
    svc = EstimatorService(est, db=db, config=ServiceConfig(rate_hz=tick_hz))
    bus = CountingBus()
    svc.bus = bus
    on_msg = svc.listener.on_message_received
    next_tick, dt = 0.0, 1.0 / tick_hz
    sent = ticks = 0
    baseline = None
    loops = round(seconds / period)
    try:
        for k in range(loops):
            off = k * period
            if baseline is None and off >= warmup_s:
                tracemalloc.start()
                baseline = tracemalloc.get_traced_memory()[0]
            for m, t in zip(base, orig):
                m.timestamp = t + off
                on_msg(m)
                sent += 1
                if m.timestamp >= next_tick:
                    next_tick += dt
                    svc.tick()
                    ticks += 1
        growth = tracemalloc.get_traced_memory()[0] - baseline if baseline is not None else 0
    finally:
        tracemalloc.stop()
        bus.shutdown()
    return svc, sent, ticks, growth


def _check(svc, sent, ticks, growth, bound):
    st = svc.stats
    assert st.frames_in == sent == st.decoded + st.rejected
    c = svc.decoder.counters
    assert c.received == sent and c.consistent() and c.exception == 0
    assert st.rejected == c.unknown_id > 0
    assert st.handler_errors == 0 and st.send_errors == 0 and st.dropped == 0
    assert st.estimates == ticks and st.sent == 3 * ticks
    assert growth < bound, f"memory grew by {growth} bytes"


def test_soak_five_simulated_minutes(rt_estimator, rt_db, rt_messages):
    # untraced first half (fast), tracemalloc over the second half: growth over 150 simulated s
    svc, sent, ticks, growth = soak(rt_estimator, rt_db, rt_messages, 300.0, warmup_s=150.0)
    assert sent > 600_000
    _check(svc, sent, ticks, growth, 256 * 1024)


@pytest.mark.slow
def test_soak_one_simulated_hour(rt_estimator, rt_db, rt_messages):
    svc, sent, ticks, growth = soak(rt_estimator, rt_db, rt_messages, 3600.0)
    assert sent > 8_000_000
    _check(svc, sent, ticks, growth, 256 * 1024)
