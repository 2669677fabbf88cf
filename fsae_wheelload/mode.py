"""The estimator's output mode: which rule answered a row (fsae_wheelload.estimator owns the rule;
the module doc there says when each applies). Sent as ``EstimatorStatus.Mode`` (the DBC's value
table); a leaf module so the CAN encoder and the estimator both import it without a cycle."""

from __future__ import annotations

from enum import IntEnum

__all__ = ["EstimatorMode"]


class EstimatorMode(IntEnum):
    """``EstimatorStatus.Mode`` value table."""

    MODEL = 0  # the learned model, all four corners
    PHYSICS_FALLBACK = 1  # linkage physics, all four corners
    DEGRADED = 2  # at least one corner from the basic whole-vehicle model (or missing)
    NO_OUTPUT = 3  # no corner could be estimated
