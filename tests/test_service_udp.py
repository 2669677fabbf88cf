"""Cross-process over python-can's udp_multicast (loopback only, TTL 0): feeder, `fsae-wheelload run`
and recorder in three processes (tools/bench/bench_live's machinery), physics-only, no shedding."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from conftest import crc8_j1850

pytest.importorskip("msgpack", reason="msgpack is not installed (dev extra; python-can's udp_multicast needs it)")

from tools.bench.bench_live import run_one


@pytest.mark.parametrize("poll", ["wait", "busy"])
def test_service_over_udp_multicast(rt_db, tmp_path, poll):
    # half speed (250 Hz Dampers) and no deadline: this checks the plumbing, not a loaded CI box's speed;
    # "busy": the receive thread polls recv(0) without sleeping (--busy-poll) and must lose nothing either
    args = ["--deadline-ms", "1e6"] + (["--busy-poll"] if poll == "busy" else [])
    r = run_one(speed=0.5, physics_only=True, seconds=3.0, warmup=0.5, service_args=args, workdir=str(tmp_path))
    assert r.backend == "physics" and r.poll == poll
    assert r.n_dampers >= 500  # ~2.5 s counted at 250 Hz
    # every Dampers frame answered; UDP drops datagrams when a starved service's socket buffer fills
    # (seen at load average 12 on 2 cores): allow 10 %
    assert r.n_answered >= 0.9 * r.n_dampers, (r.n_answered, r.n_dampers)
    assert r.n_estimated == r.n_answered and r.shed == 0
    assert r.lat_us.size == r.n_estimated and np.isfinite(r.lat_us).all() and (r.lat_us > 0).all()
    for d in r.status_frames:
        assert crc8_j1850(d[:7]) == d[7]
    alive = [d[0] >> 4 for d in r.status_frames]
    gaps = sum(1 for a, b in itertools.pairwise(alive) if b != (a + 1) % 16)
    assert gaps <= 0.02 * len(alive)
    # before the feeder starts, the watchdog speaks: bit 0, Mode NO_OUTPUT
    wd = [rt_db.decode_message(770, d, decode_choices=False) for d in r.status_frames if d[1] & 1]
    assert wd and all(s["Mode"] == 3 for s in wd)
    # TTL 0: the multicast never reached a non-loopback interface (~4 500 frames were sent)
    assert r.tx_packets < 500
