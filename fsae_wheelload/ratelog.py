"""Rate-limited logging: a fault repeating at 500 Hz must be said once in a while, not 500 times a
second (the journal of a logger is small). One implementation for the service and the estimator."""

from __future__ import annotations

import logging
import time

__all__ = ["RateLimitedLog"]


class RateLimitedLog:
    """At most one line per key per interval, with the number suppressed in between."""

    def __init__(self, logger: logging.Logger, interval_s: float) -> None:
        self.logger, self.interval = logger, interval_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def __call__(self, key: str, text: str, level: int = logging.WARNING) -> None:
        now = time.monotonic()
        last = self._last.get(key)
        if last is not None and now - last < self.interval:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        n = self._suppressed.pop(key, 0)
        self._last[key] = now
        self.logger.log(level, "%s%s", text, f" ({n} more suppressed)" if n else "")
