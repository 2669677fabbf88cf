"""Logical channel map: the seam between a team's DBC and the estimator.

The estimator speaks SI units and fixed logical channel names (``damper_fl`` in
metres, compression positive; ``rack`` in metres, positive left; ...).  Each
:class:`ChannelSpec` says which DBC message/signal carries a channel and how to
convert the DBC physical value to SI::

    si = sign * (scale * dbc_value + offset)

so a team whose DBC reports dampers in mm with extension positive only writes
``scale = 0.001, sign = -1`` in a TOML file; no code changes.
"""
from __future__ import annotations

import math
import os
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any

from .database import CanIoError

__all__ = [
    "ALL_CHANNELS",
    "CORNERS",
    "DEFAULT_CHANNEL_MAP",
    "OPTIONAL_CHANNELS",
    "REQUIRED_CHANNELS",
    "ChannelMap",
    "ChannelMapError",
    "ChannelSpec",
]

CORNERS = ("fl", "fr", "rl", "rr")
_DBC_CORNERS = ("FL", "FR", "RL", "RR")

_MM = 1e-3
_DEG = math.pi / 180.0


class ChannelMapError(CanIoError):
    """The channel map is invalid or does not match the database."""


@dataclass(frozen=True)
class ChannelSpec:
    """One logical channel: where it lives in the DBC and how to reach SI.

    ``si = sign * (scale * dbc_value + offset)`` where ``dbc_value`` is the DBC
    physical value (after the DBC's own factor/offset).
    """

    name: str
    message: str
    signal: str
    scale: float = 1.0
    offset: float = 0.0
    sign: int = 1

    def to_si(self, dbc_value: float) -> float:
        """DBC physical value -> SI value."""
        return self.sign * (self.scale * dbc_value + self.offset)

    def from_si(self, si_value: float) -> float:
        """SI value -> DBC physical value (inverse of :meth:`to_si`; sign is +-1)."""
        return (si_value * self.sign - self.offset) / self.scale


def _corner(prefix: str, message: str, sig_prefix: str, scale: float = 1.0) -> list[ChannelSpec]:
    return [
        ChannelSpec(f"{prefix}_{c}", message, f"{sig_prefix}{C}", scale)
        for c, C in zip(CORNERS, _DBC_CORNERS)
    ]


_DEFAULT_SPECS: tuple[ChannelSpec, ...] = tuple(
    _corner("damper", "Dampers", "Damper", _MM)
    + [
        ChannelSpec("rack", "Steering", "RackPos", _MM),
        ChannelSpec("steer_wheel", "Steering", "SteerWheelAngle", _DEG),
        ChannelSpec("accel_x", "ImuAccel", "AccelX"),
        ChannelSpec("accel_y", "ImuAccel", "AccelY"),
        ChannelSpec("accel_z", "ImuAccel", "AccelZ"),
        ChannelSpec("roll_rate", "ImuGyro", "RollRate", _DEG),
        ChannelSpec("pitch_rate", "ImuGyro", "PitchRate", _DEG),
        ChannelSpec("yaw_rate", "ImuGyro", "YawRate", _DEG),
    ]
    + _corner("wheel_speed", "WheelSpeeds", "WheelSpeed")
    + [ChannelSpec("speed", "VehicleSpeed", "SpeedGps")]
    + _corner("upright_accel", "UprightAccel", "UprightAccel")
    + _corner("fz_true", "WheelForceTransducer", "Fz")
)

ALL_CHANNELS: tuple[str, ...] = tuple(s.name for s in _DEFAULT_SPECS)
OPTIONAL_CHANNELS: frozenset[str] = frozenset(
    ["steer_wheel", "speed"]
    + [f"upright_accel_{c}" for c in CORNERS]
    + [f"fz_true_{c}" for c in CORNERS]
)
REQUIRED_CHANNELS: frozenset[str] = frozenset(ALL_CHANNELS) - OPTIONAL_CHANNELS

_SPEC_KEYS = ("message", "signal", "scale", "offset", "sign")


@dataclass(frozen=True)
class ChannelMap:
    """Immutable set of :class:`ChannelSpec` keyed by logical channel name."""

    specs: Mapping[str, ChannelSpec] = field(default_factory=dict)
    source: str = "<default>"
    # channels the map's file set itself (the rest are defaults): a missing one is an error
    # even when the channel is optional, because the user said it exists
    overridden: frozenset[str] = frozenset()

    def __post_init__(self) -> None:
        # read-only view: a map shared by decoder, tracker and encoder must not change under them
        object.__setattr__(self, "specs", MappingProxyType(dict(self.specs)))

    # -- construction ---------------------------------------------------
    @classmethod
    def default(cls) -> ChannelMap:
        """The map for the project DBC ``dbc/fsae_wheelload.dbc``."""
        return cls({s.name: s for s in _DEFAULT_SPECS}, "<default>")

    @classmethod
    def from_specs(cls, specs: Iterable[ChannelSpec], source: str = "<specs>") -> ChannelMap:
        out: dict[str, ChannelSpec] = {}
        for s in specs:
            if s.name in out:
                raise ChannelMapError(f"{source}: channel {s.name!r} defined twice")
            out[s.name] = s
        return cls(out, source)

    @classmethod
    def from_toml(cls, path: str | os.PathLike[str]) -> ChannelMap:
        """Default map overridden by ``[channels.<name>]`` tables of a TOML file.

        Keys per table: ``message``, ``signal`` (strings), ``scale`` (finite,
        non-zero), ``offset`` (finite), ``sign`` (1 or -1).  Omitted keys keep the
        default.  A file without a ``[channels]`` table gives the default map.
        """
        p = Path(path)
        try:
            import tomllib  # type: ignore[import-not-found]
        except ModuleNotFoundError:  # Python 3.10
            try:
                import tomli as tomllib  # type: ignore[no-redef]
            except ModuleNotFoundError as exc:
                raise ChannelMapError(f"{p}: reading TOML needs Python >= 3.11 or the 'tomli' package") from exc
        try:
            with open(p, "rb") as fh:
                doc = tomllib.load(fh)
        except FileNotFoundError as exc:
            raise ChannelMapError(f"{p}: channel map file not found") from exc
        except OSError as exc:
            raise ChannelMapError(f"{p}: cannot read channel map: {exc}") from exc
        except tomllib.TOMLDecodeError as exc:
            raise ChannelMapError(f"{p}: invalid TOML: {exc}") from exc
        return cls.from_mapping(doc.get("channels", {}), source=str(p))

    @classmethod
    def from_mapping(cls, channels: Any, source: str = "<mapping>") -> ChannelMap:
        """Default map overridden by ``{name: {message, signal, scale, offset, sign}}``."""
        base = dict(cls.default().specs)
        if not isinstance(channels, Mapping):
            raise ChannelMapError(f"{source}: key 'channels': expected a table, got {type(channels).__name__}")
        for name, table in channels.items():
            key = f"channels.{name}"
            if name not in base:
                raise ChannelMapError(
                    f"{source}: key {key!r}: unknown channel; expected one of {', '.join(ALL_CHANNELS)}"
                )
            if not isinstance(table, Mapping):
                raise ChannelMapError(f"{source}: key {key!r}: expected a table, got {type(table).__name__}")
            unknown = sorted(set(table) - set(_SPEC_KEYS))
            if unknown:
                raise ChannelMapError(
                    f"{source}: key {key}.{unknown[0]!r}: unknown key; expected one of {', '.join(_SPEC_KEYS)}"
                )
            kw: dict[str, Any] = {}
            for k in ("message", "signal"):
                if k in table:
                    v = table[k]
                    if not isinstance(v, str) or not v.strip():
                        raise ChannelMapError(f"{source}: key '{key}.{k}': expected a non-empty string, got {v!r}")
                    kw[k] = v.strip()
            if "scale" in table:
                v = table["scale"]
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v == 0:
                    raise ChannelMapError(f"{source}: key '{key}.scale': expected a finite non-zero number, got {v!r}")
                kw["scale"] = float(v)
            if "offset" in table:
                v = table["offset"]
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise ChannelMapError(f"{source}: key '{key}.offset': expected a finite number, got {v!r}")
                kw["offset"] = float(v)
            if "sign" in table:
                v = table["sign"]
                if isinstance(v, bool) or v not in (1, -1):
                    raise ChannelMapError(f"{source}: key '{key}.sign': expected 1 or -1, got {v!r}")
                kw["sign"] = int(v)
            base[name] = replace(base[name], **kw)
        return cls(base, source, frozenset(channels))

    # -- queries --------------------------------------------------------
    def __getitem__(self, name: str) -> ChannelSpec:
        return self.specs[name]

    def __contains__(self, name: object) -> bool:
        return name in self.specs

    def __iter__(self) -> Iterator[ChannelSpec]:
        return iter(self.specs.values())

    def __len__(self) -> int:
        return len(self.specs)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.specs)

    @property
    def required(self) -> tuple[str, ...]:
        return tuple(n for n in self.specs if n in REQUIRED_CHANNELS)

    @property
    def optional(self) -> tuple[str, ...]:
        return tuple(n for n in self.specs if n not in REQUIRED_CHANNELS)

    def messages(self) -> tuple[str, ...]:
        """DBC message names used, in first-use order."""
        return tuple(dict.fromkeys(s.message for s in self))

    def by_message(self, message: str) -> tuple[ChannelSpec, ...]:
        return tuple(s for s in self if s.message == message)

    def by_signal(self) -> dict[tuple[str, str], ChannelSpec]:
        """``(message, signal) -> spec``; what decoders need."""
        return {(s.message, s.signal): s for s in self}

    def without(self, names: Iterable[str]) -> ChannelMap:
        drop = set(names)
        return ChannelMap({n: s for n, s in self.specs.items() if n not in drop}, self.source,
                          self.overridden - drop)

    # -- database check -------------------------------------------------
    def missing(self, db: Any) -> dict[str, str]:
        """``channel -> reason`` for every channel whose message/signal is not in ``db``."""
        out: dict[str, str] = {}
        for s in self:
            try:
                msg = db.get_message_by_name(s.message)
            except KeyError:
                out[s.name] = f"message {s.message!r} not in database"
                continue
            if s.signal not in {sig.name for sig in msg.signals}:
                out[s.name] = f"signal {s.signal!r} not in message {s.message!r}"
        return out

    def validate_against(self, db: Any, *, allow_missing_optional: bool = True) -> ChannelMap:
        """Check every channel exists in ``db``; return the usable map.

        Missing *optional* channels are dropped from the returned map (a car
        without upright accelerometers is a normal car) unless
        ``allow_missing_optional`` is False or the map's file named the channel
        itself (a misspelt optional signal must not silently cost accuracy).
        Missing *required* channels raise :class:`ChannelMapError` listing every
        missing channel and why; a channel the file set is named by its key
        (``channels.<name>.signal``).
        """
        missing = self.missing(db)
        fatal = {n: r for n, r in missing.items()
                 if n in REQUIRED_CHANNELS or n in self.overridden or not allow_missing_optional}
        if fatal:
            parts = []
            for n, r in fatal.items():
                if n in self.overridden:
                    k = "message" if r.startswith("message") else "signal"
                    parts.append(f"key 'channels.{n}.{k}': {r}")
                else:
                    parts.append(f"{n}: {r}")
            raise ChannelMapError(f"channel map {self.source} does not match the database: "
                                  + "; ".join(parts))
        return self.without(missing) if missing else self


DEFAULT_CHANNEL_MAP = ChannelMap.default()
