"""One rate-limited logger for the service and the estimator (fsae_wheelload.ratelog)."""

from __future__ import annotations

import logging

from fsae_wheelload.ratelog import RateLimitedLog


def test_one_line_per_key_per_interval_with_the_suppressed_count(caplog):
    log = logging.getLogger("test.ratelog")
    r = RateLimitedLog(log, interval_s=3600.0)
    with caplog.at_level(logging.WARNING, logger="test.ratelog"):
        for _ in range(500):
            r("model", "model raised")
        r("bus", "bus error")
    assert [m.getMessage() for m in caplog.records] == ["model raised", "bus error"]
    r.interval = 0.0
    with caplog.at_level(logging.WARNING, logger="test.ratelog"):
        r("model", "model raised")
    assert caplog.records[-1].getMessage() == "model raised (499 more suppressed)"


def test_the_estimator_uses_it(rt_estimator):
    assert isinstance(rt_estimator._rlog, RateLimitedLog)
