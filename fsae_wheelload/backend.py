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
from .sensor_set import MASK_GROUPS


@dataclass(frozen=True)
class BackendOutput:
    mean: np.ndarray  # (N,4) Fz [N]
    sigma: np.ndarray  # (N,4) predictive standard deviation [N]
    envelope: np.ndarray | None = None  # (N,) bool: outside the model's training envelope (StatusBits.ENVELOPE)


class Backend(Protocol):
    name: str

    def predict(self, inputs: ModelInputs) -> BackendOutput: ...


BAND_FILE = "physics_band.json"  # beside the vehicle file (not in it: its hash stamps tables and models)


UPRIGHT_GROUP = MASK_GROUPS.index("upright_accel")  # presence-mask column of the upright accelerometers


@dataclass
class PhysicsBackend:
    """The linkage physics alone; sigma = floor + rel * |Fz|, a plain engineering band.

    Two bands, because the physics knows more with upright accelerometers (the wheel's own
    bounce m_u z_u'' is measured, not missing): ``sigma_floor_n``/``sigma_rel`` on rows without
    them (the default logger), ``upright_floor_n``/``upright_rel`` on rows where the presence
    mask has them (the no-upright band there too when those are None). Each is calibrated on
    the val split for 95 % coverage on its own rows (the sharpest floor/rel pair with val
    coverage 0.95, picked by Gaussian NLL): `python -m tools.bench.fit_physics_band [--write]`
    refits them and writes ``models/<vehicle>/physics_band.json``, which `for_vehicle` (and so
    `build_estimator`) reads. The defaults are the FS car's fit (damper rate of timebase.py).
    """

    sigma_floor_n: float = 45.13  # FS car without upright accelerometers, models/fs_car/physics_band.json
    sigma_rel: float = 0.02
    name: str = "physics"
    upright_floor_n: float | None = 44.81  # FS car with them
    upright_rel: float | None = 0.0125

    def pair(self, upright: bool) -> tuple[float, float]:
        """(floor, rel) of the band for a row with (True) or without the upright accelerometers."""
        if upright and self.upright_floor_n is not None and self.upright_rel is not None:
            return self.upright_floor_n, self.upright_rel
        return self.sigma_floor_n, self.sigma_rel

    def band(self, fz: np.ndarray, upright: np.ndarray | bool = False) -> np.ndarray:
        """sigma for physics Fz (N, 4); ``upright``: (N,) or scalar, the upright accelerometers were used."""
        floor, rel = self.pair(False)
        if np.any(upright) and self.pair(True) != (floor, rel):
            u = np.asarray(upright, bool)
            u = u[:, None] if u.ndim == 1 else u
            uf, ur = self.pair(True)
            floor, rel = np.where(u, uf, floor), np.where(u, ur, rel)
        return floor + rel * np.abs(fz)

    def predict(self, inputs: ModelInputs) -> BackendOutput:
        fz = inputs.fz_phys
        up = False if inputs.mask is None else inputs.mask[:, UPRIGHT_GROUP] > 0.5
        return BackendOutput(fz, self.band(fz, up))

    @classmethod
    def from_file(cls, path: str | Path) -> PhysicsBackend:
        """A band file (``{"sigma_floor_n": .., "sigma_rel": .., "with_upright_accel": {"sigma_floor_n": ..,
        "sigma_rel": ..}, ...}``, the last object optional); errors name file and key."""
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except OSError as e:
            raise BandConfigError(f"{p}: cannot read physics band file ({e.strerror})") from None
        except ValueError as e:
            raise BandConfigError(f"{p}: not valid JSON ({e})") from None
        if not isinstance(data, dict):
            raise BandConfigError(f"{p}: expected a JSON object with sigma_floor_n and sigma_rel")
        floor, rel = _band_pair(p, data, "")
        up = data.get(UPRIGHT_KEY)
        if up is None:
            return cls(floor, rel, upright_floor_n=None, upright_rel=None)
        if not isinstance(up, dict):
            raise BandConfigError(f"{p}: key '{UPRIGHT_KEY}': expected an object with sigma_floor_n and sigma_rel")
        uf, ur = _band_pair(p, up, f"{UPRIGHT_KEY}.")
        return cls(floor, rel, upright_floor_n=uf, upright_rel=ur)

    @classmethod
    def for_vehicle(cls, vehicle_path: str | Path) -> PhysicsBackend:
        """The vehicle's calibrated band (``physics_band.json`` beside its file), else the defaults."""
        p = Path(vehicle_path).parent / BAND_FILE
        return cls.from_file(p) if p.is_file() else cls()


UPRIGHT_KEY = "with_upright_accel"  # physics_band.json: the band on rows with upright accelerometers


def _band_pair(p: Path, data: dict, prefix: str) -> tuple[float, float]:
    vals = {}
    for key, lo, hi in (("sigma_floor_n", 0.0, 1e5), ("sigma_rel", 0.0, 1.0)):
        v = data.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (lo <= v <= hi):  # NaN fails the range
            raise BandConfigError(f"{p}: key '{prefix}{key}': expected a number in [{lo:g}, {hi:g}], got {v!r}")
        vals[key] = float(v)
    if vals["sigma_floor_n"] == 0.0 and vals["sigma_rel"] == 0.0:
        raise BandConfigError(f"{p}: keys '{prefix}sigma_floor_n', '{prefix}sigma_rel': both 0 gives a zero-width band")
    return vals["sigma_floor_n"], vals["sigma_rel"]


class BandConfigError(ValueError):
    """A physics band file is unreadable or holds a wrong value."""
