"""The service's frame accounting is the decoder's (one count of each frame, not two)."""

from __future__ import annotations

import can

from fsae_wheelload.service import EstimatorService, ServiceConfig


def test_frame_counts_are_the_decoders(rt_estimator, rt_messages):
    svc = EstimatorService(rt_estimator, bus_factory=None, config=ServiceConfig(watchdog_period_s=0))
    for m in rt_messages[:200]:
        svc.handle(m)
    svc.handle(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(8)))  # unknown id
    svc.handle(can.Message(arbitration_id=0x100, is_extended_id=False, data=bytes(3), dlc=3))  # Dampers, wrong DLC
    st, c = svc.stats, svc.decoder.counters
    assert st.decode is c
    assert (st.frames_in, st.decoded, st.rejected) == (c.received, c.decoded, c.rejected) == (202, 200, 2)
    assert st.reject_reasons == {"unknown_id": 1, "bad_dlc": 1}
    d = st.as_dict()
    assert d["frames_in"] == 202 and d["rejected"] == 2 and "decode" not in d
