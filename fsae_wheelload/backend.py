"""The estimation backends' common face: model inputs in, Fz mean and sigma out.

Physics-only and the ONNX Damper-B-PINN both implement `Backend`; the estimator does
not know which it holds. Batched: N = 1 live, thousands offline.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from .features import ModelInputs


@dataclass(frozen=True)
class BackendOutput:
    mean: np.ndarray  # (N,4) Fz [N]
    sigma: np.ndarray  # (N,4) predictive standard deviation [N]
    envelope: np.ndarray | None = None  # (N,) bool: outside the model's training envelope (StatusBits.ENVELOPE)


class Backend(Protocol):
    name: str

    def predict(self, inputs: ModelInputs) -> BackendOutput: ...


BAND_FILE = "physics_band.json"  # beside the vehicle file (not in it: its hash stamps tables and models)


@dataclass
class PhysicsBackend:
    """The linkage physics alone; sigma = floor + rel * |Fz|, a plain engineering band.

    The band is calibrated on the val split for 95 % coverage (the sharpest floor/rel pair
    with val coverage 0.95, picked by Gaussian NLL): `python -m tools.bench.fit_physics_band
    [--write]` refits it and writes ``models/<vehicle>/physics_band.json``, which
    `for_vehicle` (and so `build_estimator`) reads. The defaults are the FS car's fit
    (damper rate of timebase.py; val, with and without upright accelerometers pooled).
    """

    sigma_floor_n: float = 51.29  # FS car, models/fs_car/physics_band.json (was 40 N + 6 %: coverage 0.98-0.99)
    sigma_rel: float = 0.0075
    name: str = "physics"

    def predict(self, inputs: ModelInputs) -> BackendOutput:
        fz = inputs.fz_phys
        return BackendOutput(fz, self.sigma_floor_n + self.sigma_rel * np.abs(fz))

    @classmethod
    def from_file(cls, path: str | Path) -> PhysicsBackend:
        """A band file (``{"sigma_floor_n": .., "sigma_rel": .., ...}``); errors name file and key."""
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except OSError as e:
            raise BandConfigError(f"{p}: cannot read physics band file ({e.strerror})") from None
        except ValueError as e:
            raise BandConfigError(f"{p}: not valid JSON ({e})") from None
        if not isinstance(data, dict):
            raise BandConfigError(f"{p}: expected a JSON object with sigma_floor_n and sigma_rel")
        vals = {}
        for key, lo, hi in (("sigma_floor_n", 0.0, 1e5), ("sigma_rel", 0.0, 1.0)):
            v = data.get(key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (lo <= v <= hi):  # NaN fails the range
                raise BandConfigError(f"{p}: key '{key}': expected a number in [{lo:g}, {hi:g}], got {v!r}")
            vals[key] = float(v)
        if vals["sigma_floor_n"] == 0.0 and vals["sigma_rel"] == 0.0:
            raise BandConfigError(f"{p}: keys 'sigma_floor_n', 'sigma_rel': both 0 gives a zero-width band")
        return cls(**vals)

    @classmethod
    def for_vehicle(cls, vehicle_path: str | Path) -> PhysicsBackend:
        """The vehicle's calibrated band (``physics_band.json`` beside its file), else the defaults."""
        p = Path(vehicle_path).parent / BAND_FILE
        return cls.from_file(p) if p.is_file() else cls()


class BandConfigError(ValueError):
    """A physics band file is unreadable or holds a wrong value."""
