"""One home per idea (issue 11): the rate-limited logger, the estimator's output mode."""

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


def test_estimator_mode_is_the_estimators_not_the_encoders():
    """issue 11: the estimator owns its output mode; the CAN encoder only imports it."""
    from fsae_wheelload import canio
    from fsae_wheelload.canio import encode
    from fsae_wheelload.mode import EstimatorMode

    assert EstimatorMode.__module__ == "fsae_wheelload.mode"
    assert "EstimatorMode" not in encode.__all__ and not hasattr(canio, "EstimatorMode")
    assert [m.value for m in EstimatorMode] == [0, 1, 2, 3]


def test_every_status_bit_is_in_the_dbc_comment():
    """The DBC comment of StaleInputs names every StatusBits bit (none 'reserved' that is in use)."""
    from fsae_wheelload.canio.database import load_database
    from fsae_wheelload.canio.validity import StatusBits

    sig = load_database().get_message_by_name("EstimatorStatus").get_signal_by_name("StaleInputs")
    comment = sig.comment or ""
    for b in StatusBits:
        if b.value:
            bit = b.value.bit_length() - 1
            assert f"bit{bit} " in comment, (b.name, comment)
    assert "reserved" not in comment
