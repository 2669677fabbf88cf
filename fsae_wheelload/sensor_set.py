"""Sensor sets as data: which logical channels a car's logger has, and what the model may use.

A vehicle file's ``[logger]`` table names the channels the logger carries::

    [logger]
    required = ["damper_fl", ..., "rack", "accel_x", ..., "roll_rate", ..., "speed"]
    optional = ["wheel_speed_fl", ..., "wheel_speed_rr"]

``required`` channels must be present for the learned model to run (a stale one sends the
row to PHYSICS_FALLBACK / DEGRADED with its StaleInputs bit); ``optional`` channels are used
when present and the model has a trained path without them (channel dropout in training,
an explicit presence mask input, one column per `MASK_GROUPS` group). A channel in neither
list is *absent*: `apply` blanks it (NaN) before any physics or feature sees it, so a model
trained without upright accelerometers never silently uses them, live or offline.
The same sets are written into the ONNX metadata (`to_meta`) so the runtime knows what a
model was trained for. A file without ``[logger]`` gets `DEFAULT` (the FS logger: no upright
accelerometers, no transducers).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from .canio.signals import ALL_CHANNELS
from .window import (
    ACCEL_CHANNELS,
    DAMPER_CHANNELS,
    GYRO_CHANNELS,
    UPRIGHT_CHANNELS,
    WHEEL_SPEED_CHANNELS,
    SensorWindow,
)

__all__ = ["DEFAULT", "GROUPS", "MASK_GROUPS", "MODEL_CORE", "SensorSet", "SensorSetError", "apply",
           "presence"]

#: Channel groups the model sees as a unit (all four corners or none).
GROUPS: dict[str, tuple[str, ...]] = {
    "dampers": DAMPER_CHANNELS, "rack": ("rack",), "accel": ACCEL_CHANNELS, "gyro": GYRO_CHANNELS,
    "speed": ("speed",), "steer_wheel": ("steer_wheel",), "wheel_speed": WHEEL_SPEED_CHANNELS,
    "upright_accel": UPRIGHT_CHANNELS,
}
#: Groups that may be optional; one presence-mask column each, in this order (graph input ``mask``).
MASK_GROUPS: tuple[str, ...] = ("wheel_speed", "upright_accel")
#: What the physics and the network cannot do without: always required.
MODEL_CORE: tuple[str, ...] = DAMPER_CHANNELS + ("rack",) + ACCEL_CHANNELS + GYRO_CHANNELS + ("speed",)
_INPUT_CHANNELS = tuple(c for c in ALL_CHANNELS if not c.startswith("fz_true"))
# SensorWindow attribute and column of every blankable channel.
_WINDOW_COLUMNS: dict[str, tuple[str, int | None]] = {
    "rack": ("x_a", None), "steer_wheel": ("steer_wheel", None), "speed": ("speed", None),
    **{c: ("accel", i) for i, c in enumerate(ACCEL_CHANNELS)},
    **{c: ("gyro", i) for i, c in enumerate(GYRO_CHANNELS)},
    **{c: ("wheel_speed", i) for i, c in enumerate(WHEEL_SPEED_CHANNELS)},
    **{c: ("upright_accel", i) for i, c in enumerate(UPRIGHT_CHANNELS)},
}


class SensorSetError(ValueError):
    """A ``[logger]`` table is wrong; the message names the file, the key and what was expected."""


@dataclass(frozen=True)
class SensorSet:
    required: tuple[str, ...]
    optional: tuple[str, ...] = ()
    source: str = "<default>"

    @property
    def channels(self) -> frozenset[str]:
        return frozenset(self.required) | frozenset(self.optional)

    def status(self, group: str) -> str:
        """'required' | 'optional' | 'absent' for a channel group of `GROUPS`."""
        chans = GROUPS[group]
        if all(c in self.required for c in chans):
            return "required"
        if all(c in self.optional for c in chans):
            return "optional"
        return "absent"

    def optional_groups(self) -> tuple[str, ...]:
        return tuple(g for g in MASK_GROUPS if self.status(g) == "optional")

    def to_meta(self) -> dict[str, str]:
        return {"sensor_required": json.dumps(list(self.required)), "sensor_optional": json.dumps(list(self.optional)),
                "mask_groups": json.dumps(list(MASK_GROUPS))}

    @classmethod
    def from_meta(cls, meta: dict[str, str], source: str) -> SensorSet:
        return parse({"required": json.loads(meta["sensor_required"]),
                      "optional": json.loads(meta["sensor_optional"])}, source)

    def restricted_to(self, other: SensorSet) -> SensorSet:
        """Channels both sets have; required if either requires it (the model on this logger)."""
        both = self.channels & other.channels
        req = tuple(c for c in _INPUT_CHANNELS if c in both and (c in self.required or c in other.required))
        opt = tuple(c for c in _INPUT_CHANNELS if c in both and c not in req)
        return replace(self, required=req, optional=opt, source=f"{self.source} & {other.source}")


def parse(table: Any, source: str) -> SensorSet:
    """Validate a ``[logger]`` table (a dict) -> SensorSet; errors name `source` and the key."""
    if not isinstance(table, dict):
        raise SensorSetError(f"{source}: key 'logger': expected a table with 'required' and 'optional', got {table!r}")
    unknown = set(table) - {"required", "optional"}
    if unknown:
        raise SensorSetError(f"{source}: key 'logger.{min(unknown)}': unknown key; expected required, optional")
    lists = {}
    for k in ("required", "optional"):
        v = table.get(k, [] if k == "optional" else None)
        if v is None:
            raise SensorSetError(f"{source}: key 'logger.required': missing; expected a list of channel names")
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise SensorSetError(f"{source}: key 'logger.{k}': expected a list of channel names, got {v!r}")
        bad = [x for x in v if x not in _INPUT_CHANNELS]
        if bad:
            raise SensorSetError(f"{source}: key 'logger.{k}': unknown channel {bad[0]!r}; expected names from "
                                 f"fsae_wheelload.canio.signals: {', '.join(_INPUT_CHANNELS)}")
        if len(set(v)) != len(v):
            raise SensorSetError(f"{source}: key 'logger.{k}': a channel is listed twice")
        lists[k] = v
    both = set(lists["required"]) & set(lists["optional"])
    if both:
        raise SensorSetError(f"{source}: key 'logger.optional': {min(both)!r} is also in 'logger.required'")
    missing = [c for c in MODEL_CORE if c not in lists["required"]]
    if missing:
        raise SensorSetError(f"{source}: key 'logger.required': lacks {missing[0]!r}; the estimator needs "
                             f"{', '.join(MODEL_CORE)}")
    s = SensorSet(tuple(c for c in _INPUT_CHANNELS if c in lists["required"]),
                  tuple(c for c in _INPUT_CHANNELS if c in lists["optional"]), source)
    for g in MASK_GROUPS:
        have = [c for c in GROUPS[g] if c in s.channels]
        if have and s.status(g) == "absent":
            raise SensorSetError(f"{source}: key 'logger': channels {list(GROUPS[g])} must be listed all together "
                                 f"in 'required' or all in 'optional' (got {have})")
    return s


#: The default FS logger: dampers, rack, IMU, speed; wheel speeds optional; no upright accelerometers.
DEFAULT = SensorSet(MODEL_CORE, WHEEL_SPEED_CHANNELS, "<default FS logger>")


def from_vehicle(vehicle) -> SensorSet:
    """The vehicle file's ``[logger]`` table (parsed at load_vehicle), else `DEFAULT`."""
    table = vehicle.extras.get("logger")
    return DEFAULT if table is None else parse(table, str(vehicle.path))


def apply(w: SensorWindow, s: SensorSet) -> SensorWindow:
    """`w` with every channel `s` does not have blanked (NaN); `w` itself if nothing to blank."""
    blank = [c for c in _WINDOW_COLUMNS if c not in s.channels]
    if not blank or w.n == 0:
        return w
    out = {}
    for c in blank:
        attr, col = _WINDOW_COLUMNS[c]
        arr = out.get(attr)
        if arr is None:
            arr = out[attr] = np.array(getattr(w, attr), dtype=float, copy=True)
        if col is None:
            arr[:] = np.nan
        else:
            arr[:, col] = np.nan
    return replace(w, **out) if out else w


def presence(w: SensorWindow, s: SensorSet, invalid: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """(N, len(MASK_GROUPS)) float32: 1 where the group is in `s` and every channel of it is
    finite and not flagged by the validity tracker, else 0 (the model's trained 'absent' path)."""
    out = np.zeros((w.n, len(MASK_GROUPS)), np.float32)
    for j, g in enumerate(MASK_GROUPS):
        if s.status(g) == "absent":
            continue
        ok = np.ones(w.n, bool)
        for c in GROUPS[g]:
            attr, col = _WINDOW_COLUMNS[c]
            v = getattr(w, attr)
            ok &= np.isfinite(v if col is None else v[:, col])
            if invalid is not None and c in invalid:
                ok &= ~np.asarray(invalid[c], bool)
        out[:, j] = ok
    return out
