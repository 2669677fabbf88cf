"""CAN frame -> SI channel values, live (per frame) and offline (bulk).

Two decoders over one precompiled layout per message:

* :class:`FrameDecoder` for the live service: one ``can.Message`` at a time,
  never raises, counts every reject so a noisy bus shows up in the status frame
  instead of crashing the estimator.  It extracts signals with
  ``int.from_bytes`` + shift/mask (a few microseconds), not cantools' generic
  path, because it runs for every frame at ~1-2 kHz.
* :func:`decode_bulk` for replay: numpy over whole logs, vectorised per message ID
  (the logs themselves are read by :mod:`.logs`; ``read_log`` is re-exported here).

Both are tested bit-identical to ``cantools`` ``decode_message(...,
decode_choices=False, scaling=True)`` followed by the channel map conversion
``si = sign * (scale * dbc_value + offset)``.  A raw value listed as ``SNA`` in
the DBC value table decodes to NaN.

Output keys: a signal mapped by the channel map appears under its logical
channel name (``damper_fl``); signals not in the map (e.g. the estimator's own
outputs) appear under their DBC signal name (``FzEstFL``) in DBC units.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any, NamedTuple

import can
import numpy as np

from .database import CanIoError
from .logs import (  # re-exported: log I/O lives in logs.py, these names stay importable from here
    FLAG_ERROR,
    FLAG_EXTENDED,
    FLAG_FD,
    FLAG_REMOTE,
    LogArrays,
    LogReadError,
    frames_to_arrays,
    read_log,
)
from .signals import DEFAULT_CHANNEL_MAP, ChannelMap

__all__ = [
    "FLAG_ERROR",
    "FLAG_EXTENDED",
    "FLAG_FD",
    "FLAG_REMOTE",
    "DecodeCounters",
    "DecodedFrame",
    "DecodedMessage",
    "FrameDecoder",
    "LogArrays",
    "LogReadError",
    "MessageLayout",
    "MissingMessagesError",
    "SignalLayout",
    "compile_database",
    "decode_bulk",
    "frames_to_arrays",
    "read_log",
    "require_messages",
]

_NAN = float("nan")


class MissingMessagesError(CanIoError):
    """A decoded log lacks messages the caller needs."""


# --------------------------------------------------------------------------
# precompiled layout
# --------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class SignalLayout:
    """Where one signal sits in its frame and how to scale it.

    ``shift`` is the position of the signal's LSB in the frame read as one
    integer: little-endian word for Intel signals, big-endian word of the
    ``length``-byte frame for Motorola signals.
    """

    name: str
    key: str
    shift: int
    bits: int
    mask: int
    big_endian: bool
    signed: bool
    scale: float
    offset: float
    sna: int | None
    minimum: float | None
    maximum: float | None
    mapped: bool
    ch_scale: float
    ch_offset: float
    ch_sign: int

    @property
    def raw_min(self) -> int:
        return -(1 << (self.bits - 1)) if self.signed else 0

    @property
    def raw_max(self) -> int:
        return (1 << (self.bits - 1)) - 1 if self.signed else (1 << self.bits) - 1


@dataclass(frozen=True, slots=True)
class MessageLayout:
    """All signals of one message; ``fast`` False means use cantools (mux, float, >8 bytes)."""

    name: str
    frame_id: int
    is_extended: bool
    length: int
    signals: tuple[SignalLayout, ...]
    fast: bool
    has_big_endian: bool


def _sna_raw(sig: Any) -> int | None:
    choices = getattr(sig, "choices", None) or {}
    for raw, text in choices.items():
        if str(text).strip().upper() == "SNA":
            return int(raw)
    return None


def _compile_message(msg: Any, channel_map: ChannelMap) -> MessageLayout:
    by_sig = {s.signal: s for s in channel_map.by_message(msg.name)}
    fast = (
        msg.length <= 8
        and not msg.is_multiplexed()
        and all(not s.is_float and 0 < s.length <= 63 for s in msg.signals)
        and not getattr(msg, "is_container", False)
    )
    sigs: list[SignalLayout] = []
    for s in msg.signals:
        spec = by_sig.get(s.name)
        if s.byte_order == "little_endian":
            shift = s.start
        else:  # Motorola: start = MSB in DBC sawtooth numbering
            pos_msb = (msg.length - 1 - s.start // 8) * 8 + (s.start % 8)
            shift = pos_msb - s.length + 1
        sigs.append(
            SignalLayout(
                name=s.name,
                key=spec.name if spec is not None else s.name,
                shift=shift,
                bits=s.length,
                mask=(1 << s.length) - 1,
                big_endian=s.byte_order != "little_endian",
                signed=bool(s.is_signed),
                scale=s.scale,
                offset=s.offset,
                sna=_sna_raw(s),
                minimum=s.minimum,
                maximum=s.maximum,
                mapped=spec is not None,
                ch_scale=spec.scale if spec is not None else 1.0,
                ch_offset=spec.offset if spec is not None else 0.0,
                ch_sign=spec.sign if spec is not None else 1,
            )
        )
    return MessageLayout(
        name=msg.name,
        frame_id=msg.frame_id,
        is_extended=bool(msg.is_extended_frame),
        length=msg.length,
        signals=tuple(sigs),
        fast=fast,
        has_big_endian=any(s.big_endian for s in sigs),
    )


def compile_database(db: Any, channel_map: ChannelMap | None = None) -> dict[tuple[int, bool], MessageLayout]:
    """``(frame_id, is_extended) -> MessageLayout`` for every message of ``db``."""
    cmap = channel_map if channel_map is not None else DEFAULT_CHANNEL_MAP
    return {(m.frame_id, bool(m.is_extended_frame)): _compile_message(m, cmap) for m in db.messages}


def _convert(sl: SignalLayout, raw: int) -> float:
    """Raw integer -> output value; same float operations as cantools + ChannelSpec.to_si."""
    if raw == sl.sna:
        return _NAN
    v = raw * sl.scale + sl.offset
    if sl.mapped:
        return float(sl.ch_sign * (sl.ch_scale * v + sl.ch_offset))
    return float(v)


# --------------------------------------------------------------------------
# per-frame decoder
# --------------------------------------------------------------------------
@dataclass
class DecodeCounters:
    """Frame accounting; invariant ``received == decoded + rejected``."""

    received: int = 0
    decoded: int = 0
    unknown_id: int = 0
    bad_dlc: int = 0
    error_frame: int = 0
    remote_frame: int = 0
    fd_frame: int = 0
    exception: int = 0

    @property
    def rejected(self) -> int:
        return (
            self.unknown_id + self.bad_dlc + self.error_frame + self.remote_frame + self.fd_frame + self.exception
        )

    def consistent(self) -> bool:
        return self.received == self.decoded + self.rejected

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @staticmethod
    def total(parts: Sequence[DecodeCounters]) -> DecodeCounters:
        """The counts of several logs decoded one after another (field by field sums)."""
        return DecodeCounters(**{f.name: sum(getattr(c, f.name) for c in parts) for f in fields(DecodeCounters)})


@dataclass(slots=True)
class DecodedFrame:
    """One decoded frame: ``channels`` in SI (NaN = SNA), ``raw`` integer values, same keys."""

    message: str
    frame_id: int
    timestamp: float
    channels: dict[str, float]
    raw: dict[str, int] = field(default_factory=dict)


class FrameDecoder:
    """Live per-frame decoder; :meth:`decode` never raises."""

    def __init__(self, db: Any, channel_map: ChannelMap | None = None) -> None:
        self.db = db
        self.channel_map = channel_map if channel_map is not None else DEFAULT_CHANNEL_MAP
        self.layouts = compile_database(db, self.channel_map)
        self.counters = DecodeCounters()
        # flat per-signal tuples: attribute lookups dominate a pure-Python decode loop
        self._plans: dict[tuple[int, bool], tuple] = {
            k: tuple(
                (
                    sl.key, sl.big_endian, sl.shift, sl.mask,
                    (1 << (sl.bits - 1)) if sl.signed else 0, 1 << sl.bits,
                    sl.sna, sl.scale, sl.offset, sl.mapped, sl.ch_scale, sl.ch_offset, sl.ch_sign,
                )
                for sl in lay.signals
            )
            for k, lay in self.layouts.items()
            if lay.fast
        }

    def decode(self, msg: can.Message) -> DecodedFrame | None:
        """Decode one frame, or count why not and return None."""
        c = self.counters
        c.received += 1
        try:
            if msg.is_error_frame:
                c.error_frame += 1
                return None
            if msg.is_remote_frame:
                c.remote_frame += 1
                return None
            if msg.is_fd:
                c.fd_frame += 1
                return None
            key = (msg.arbitration_id, bool(msg.is_extended_id))
            lay = self.layouts.get(key)
            if lay is None:
                c.unknown_id += 1
                return None
            data = msg.data
            n = len(data)
            if n != lay.length or msg.dlc != n:
                c.bad_dlc += 1
                return None
            if lay.fast:
                frame = self._decode_fast(lay, self._plans[key], data, msg.timestamp)
            else:
                frame = self._decode_slow(lay, data, msg)
        except Exception:  # noqa: BLE001 - a live decoder must not die on one bad frame
            c.exception += 1
            return None
        c.decoded += 1
        return frame

    @staticmethod
    def _decode_fast(lay: MessageLayout, plan: tuple, data: bytes | bytearray, ts: float) -> DecodedFrame:
        """Shift/mask extraction; same float operations as cantools + ``ChannelSpec.to_si``."""
        le = int.from_bytes(data, "little")
        be = int.from_bytes(data, "big") if lay.has_big_endian else 0
        channels: dict[str, float] = {}
        raws: dict[str, int] = {}
        for key, big, shift, mask, signbit, full, sna, scale, off, mapped, cs, co, sgn in plan:
            raw = ((be if big else le) >> shift) & mask
            if raw & signbit:
                raw -= full
            raws[key] = raw
            if raw == sna:
                channels[key] = _NAN
            elif mapped:
                channels[key] = float(sgn * (cs * (raw * scale + off) + co))
            else:
                channels[key] = float(raw * scale + off)
        return DecodedFrame(lay.name, lay.frame_id, float(ts), channels, raws)

    def _decode_slow(self, lay: MessageLayout, data: bytes | bytearray, msg: can.Message) -> DecodedFrame:
        m = self.db.get_message_by_frame_id(lay.frame_id)
        raw_vals = m.decode(bytes(data), decode_choices=False, scaling=False)
        by_name = {sl.name: sl for sl in lay.signals}
        channels: dict[str, float] = {}
        raws: dict[str, int] = {}
        for name, raw in raw_vals.items():
            sl = by_name[name]
            raws[sl.key] = raw
            if isinstance(raw, float):  # float signal: cantools scaling directly
                v = raw * sl.scale + sl.offset
                channels[sl.key] = float(sl.ch_sign * (sl.ch_scale * v + sl.ch_offset)) if sl.mapped else float(v)
            else:
                channels[sl.key] = _convert(sl, int(raw))
        return DecodedFrame(lay.name, lay.frame_id, float(msg.timestamp), channels, raws)


# --------------------------------------------------------------------------
# bulk decoder
# --------------------------------------------------------------------------
class DecodedMessage(NamedTuple):
    """Per-message bulk result: timestamps and ``{key: values}`` (SI, NaN = SNA)."""

    t: np.ndarray
    channels: dict[str, np.ndarray]


def _extract(words: np.ndarray, sl: SignalLayout, shift: int) -> np.ndarray:
    raw = ((words >> np.uint64(shift)) & np.uint64(sl.mask)).astype(np.int64)
    if sl.signed:
        raw = np.where(raw >= (1 << (sl.bits - 1)), raw - (1 << sl.bits), raw)
    return raw


def _convert_array(sl: SignalLayout, raw: np.ndarray) -> np.ndarray:
    v = raw.astype(np.float64) * sl.scale + sl.offset
    if sl.mapped:
        v = sl.ch_sign * (sl.ch_scale * v + sl.ch_offset)
    v = np.asarray(v, dtype=np.float64)
    if sl.sna is not None:
        v[raw == sl.sna] = np.nan
    return v


def decode_bulk(
    timestamps: np.ndarray,
    arbitration_ids: np.ndarray,
    data: np.ndarray,
    dlc: np.ndarray | int | None = None,
    *,
    flags: np.ndarray | None = None,
    db: Any = None,
    channel_map: ChannelMap | None = None,
    counters: DecodeCounters | None = None,
) -> dict[str, DecodedMessage]:
    """Vectorised decode of a whole log: ``{message: (t, {key: values})}``.

    ``data`` is ``(n, >=1)`` uint8 (bytes beyond 8 are ignored; FD frames are
    rejected via ``flags``); ``dlc`` the payload length per frame (default: 8);
    ``flags`` the ``FLAG_*`` bits from :func:`read_log` (default: all standard
    data frames).  Frames are rejected exactly as :class:`FrameDecoder` does and
    counted into ``counters`` if given.  Messages that never occur are absent.
    """
    if db is None:
        from .database import load_database

        db = load_database()
    cmap = channel_map if channel_map is not None else DEFAULT_CHANNEL_MAP
    layouts = compile_database(db, cmap)

    t = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    ids = np.asarray(arbitration_ids).astype(np.int64, copy=False).reshape(-1)
    n = ids.shape[0]
    d = np.asarray(data, dtype=np.uint8)
    if d.ndim != 2 or d.shape[0] != n or t.shape[0] != n:
        raise ValueError(
            f"decode_bulk: expected timestamps (n,), ids (n,), data (n, 8); got {t.shape}, {ids.shape}, {d.shape}"
        )
    if d.shape[1] < 8:
        d = np.concatenate([d, np.zeros((n, 8 - d.shape[1]), np.uint8)], axis=1)
    d = np.ascontiguousarray(d[:, :8])
    if dlc is None:
        dl = np.full(n, 8, np.int64)
    else:
        dl = np.broadcast_to(np.asarray(dlc, dtype=np.int64), (n,))
    fl = np.zeros(n, np.int64) if flags is None else np.asarray(flags, dtype=np.int64).reshape(-1)

    le_words = d.view("<u8").reshape(-1)
    be_words: np.ndarray | None = None

    is_err = (fl & FLAG_ERROR) != 0
    is_rtr = ~is_err & ((fl & FLAG_REMOTE) != 0)
    is_fd = ~is_err & ~is_rtr & ((fl & FLAG_FD) != 0)
    ok = ~(is_err | is_rtr | is_fd)
    ext = (fl & FLAG_EXTENDED) != 0

    out: dict[str, DecodedMessage] = {}
    known = np.zeros(n, bool)
    n_decoded = 0
    n_bad_dlc = 0
    for (fid, is_ext), lay in layouts.items():
        sel_id = ok & (ids == fid) & (ext == is_ext)
        if not sel_id.any():
            continue
        known |= sel_id
        sel = sel_id & (dl == lay.length)
        n_bad_dlc += int(sel_id.sum() - sel.sum())
        idx = np.flatnonzero(sel)
        if idx.size == 0:
            continue
        n_decoded += idx.size
        chans: dict[str, np.ndarray] = {}
        if lay.fast:
            lw = le_words[idx]
            bw = None
            if lay.has_big_endian:
                if be_words is None:
                    be_words = d.view(">u8").reshape(-1)
                bw = be_words[idx]
            for sl in lay.signals:
                if sl.big_endian:
                    raw = _extract(bw, sl, sl.shift + 8 * (8 - lay.length))  # type: ignore[arg-type]
                else:
                    raw = _extract(lw, sl, sl.shift)
                chans[sl.key] = _convert_array(sl, raw)
        else:  # multiplexed / float / long: per-frame through cantools
            dec = FrameDecoder(db, cmap)
            rows = []
            for i in idx:
                fr = dec._decode_slow(lay, bytes(d[i, : lay.length]), can.Message(timestamp=float(t[i])))
                rows.append(fr.channels)
            keys = dict.fromkeys(k for r in rows for k in r)
            for k in keys:
                chans[k] = np.array([r.get(k, _NAN) for r in rows], dtype=np.float64)
        out[lay.name] = DecodedMessage(t[idx], chans)

    if counters is not None:
        counters.received += n
        counters.error_frame += int(is_err.sum())
        counters.remote_frame += int(is_rtr.sum())
        counters.fd_frame += int(is_fd.sum())
        counters.unknown_id += int((ok & ~known).sum())
        counters.bad_dlc += n_bad_dlc
        counters.decoded += n_decoded
    return out


def require_messages(decoded: Mapping[str, Any], names: Iterable[str], *, source: str = "log") -> None:
    """Raise :class:`MissingMessagesError` naming every message of ``names`` not in ``decoded``."""
    missing = [n for n in names if n not in decoded or len(decoded[n][0]) == 0]
    if missing:
        present = ", ".join(sorted(decoded)) or "none"
        raise MissingMessagesError(
            f"{source}: required CAN message(s) missing: {', '.join(missing)} (present: {present})"
        )
