"""The estimation backends' common face: model inputs in, Fz mean and sigma out.

Physics-only and the ONNX Damper-B-PINN both implement `Backend`; the estimator does
not know which it holds. Batched: N = 1 live, thousands offline.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .features import ModelInputs


@dataclass(frozen=True)
class BackendOutput:
    mean: np.ndarray  # (N,4) Fz [N]
    sigma: np.ndarray  # (N,4) predictive standard deviation [N]


class Backend(Protocol):
    name: str

    def predict(self, inputs: ModelInputs) -> BackendOutput: ...


@dataclass
class PhysicsBackend:
    """The linkage physics alone; sigma = floor + rel * Fz, a plain engineering band.

    The defaults (40 N + 6 %) are the order of the physics-only error on the simulated
    FS car; `python -m tools.bench.accuracy` reports how well they cover.
    """

    sigma_floor_n: float = 40.0
    sigma_rel: float = 0.06
    name: str = "physics"

    def predict(self, inputs: ModelInputs) -> BackendOutput:
        fz = inputs.fz_phys
        return BackendOutput(fz, self.sigma_floor_n + self.sigma_rel * np.abs(fz))
