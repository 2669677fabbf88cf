"""SI values -> CAN frames: estimator outputs and simulated sensor frames.

Output policy (so a bad number never takes the sender down):

* Any input that is not a finite number is handled, never raised on.
* NaN (or None / non-numeric) becomes the signal's ``SNA`` raw value where the
  DBC defines one (all Fz estimate/sigma signals do), otherwise physical 0
  (clipped into range).  ``OutputEncoder.stats.nan`` counts these.
* +-inf and out-of-range values are clipped to the DBC ``[min|max]`` (or to the
  raw range when the DBC gives none); ``stats.clipped`` counts these.
* Status integers saturate: ``InferenceTimeUs`` and ``DroppedFrames`` at 65535,
  ``StaleInputs`` keeps bits 0..15 (NaN -> 0xFFFF, "everything suspect"), an
  unknown ``Mode`` is sent as ``NO_OUTPUT``.

``EstimatorStatus`` carries a 4-bit ``AliveCounter`` (0..15, +1 per frame) and
``Crc8`` in byte 7: CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF, no
reflection) over bytes 0..6, so a receiver can detect a frozen or corrupted
estimator.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from ..mode import EstimatorMode
from .database import DatabaseError
from .decode import MessageLayout, SignalLayout, _compile_message, compile_database
from .signals import DEFAULT_CHANNEL_MAP, ChannelMap

__all__ = [
    "EncodeStats",
    "OutputEncoder",
    "crc8_sae_j1850",
    "encode_bulk",
    "encode_sensor_frame",
]


# ---------------------------------------------------------------- CRC-8/SAE-J1850
def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_TABLE = _crc8_table(0x1D)


def crc8_sae_j1850(data: bytes | bytearray | Sequence[int]) -> int:
    """CRC-8/SAE-J1850: poly 0x1D, init 0xFF, xorout 0xFF, not reflected (check 0x4B)."""
    crc = 0xFF
    tbl = _CRC8_TABLE
    for b in bytes(data):
        crc = tbl[crc ^ b]
    return crc ^ 0xFF


# ---------------------------------------------------------------- scalar quantisation
@dataclass
class EncodeStats:
    """How many values were replaced (NaN) or clipped since construction."""

    nan: int = 0
    clipped: int = 0


def _phys_range(sl: SignalLayout) -> tuple[float, float]:
    """Effective physical limits: DBC ``[min|max]`` or the raw range (minus SNA)."""
    lo_raw, hi_raw = sl.raw_min, sl.raw_max
    if sl.sna == lo_raw:
        lo_raw += 1
    elif sl.sna == hi_raw:
        hi_raw -= 1
    a = lo_raw * sl.scale + sl.offset
    b = hi_raw * sl.scale + sl.offset
    lo = sl.minimum if sl.minimum is not None else min(a, b)
    hi = sl.maximum if sl.maximum is not None else max(a, b)
    return lo, hi


def _to_float(x: Any) -> float:
    try:
        return float(x)
    except (TypeError, ValueError, OverflowError):
        return math.nan


def _quantise(sl: SignalLayout, v: float, lo: float, hi: float, stats: EncodeStats | None) -> int:
    """Physical value -> raw int: NaN -> SNA/0, clip, round half-even like cantools."""
    if math.isnan(v):
        if stats is not None:
            stats.nan += 1
        if sl.sna is not None:
            return sl.sna
        v = 0.0
    if v < lo:
        v = lo
        if stats is not None:
            stats.clipped += 1
    elif v > hi:
        v = hi
        if stats is not None:
            stats.clipped += 1
    raw = round((v - sl.offset) / sl.scale)
    return min(max(raw, sl.raw_min), sl.raw_max)


def _words(signals: Sequence[SignalLayout], raws: Sequence[int], le: int = 0, be: int = 0) -> tuple[int, int]:
    """OR each raw value into the frame read as one little-endian / big-endian word."""
    for sl, raw in zip(signals, raws):
        bits = (raw & sl.mask) << sl.shift
        if sl.big_endian:
            be |= bits
        else:
            le |= bits
    return le, be


def _frame_bytes(length: int, le: int, be: int) -> bytes:
    out = le.to_bytes(length, "little")
    if be:
        out = bytes(a | b for a, b in zip(out, be.to_bytes(length, "big")))
    return out


def _pack(lay: MessageLayout, raws: Sequence[int]) -> bytes:
    return _frame_bytes(lay.length, *_words(lay.signals, raws))


# ---------------------------------------------------------------- estimator outputs
_CORNERS = ("FL", "FR", "RL", "RR")


class OutputEncoder:
    """Builds ``WheelLoadEstimate``, ``WheelLoadSigma`` and ``EstimatorStatus`` frames.

    Uses a precompiled packer (tested equal to cantools ``encode_message``) since
    it runs three times per estimator step.  Never raises on values.
    """

    ESTIMATE = "WheelLoadEstimate"
    SIGMA = "WheelLoadSigma"
    STATUS = "EstimatorStatus"
    OFFSETS = "DamperZeroOffsets"

    def __init__(self, db: Any = None) -> None:
        if db is None:
            from .database import load_database

            db = load_database()
        self.db = db
        by_name = {lay.name: lay for lay in compile_database(db, ChannelMap({}, "<none>")).values()}
        need = {
            self.ESTIMATE: [f"FzEst{c}" for c in _CORNERS],
            self.SIGMA: [f"FzSigma{c}" for c in _CORNERS],
            self.STATUS: ["Mode", "AliveCounter", "StaleInputs", "InferenceTimeUs", "DroppedFrames", "Crc8"],
        }
        self._lay: dict[str, MessageLayout] = {}
        self._order: dict[str, list[int]] = {}
        for mname, snames in need.items():
            lay = by_name.get(mname)
            if lay is None:
                raise DatabaseError(f"output message {mname!r} not in CAN database")
            if not lay.fast:
                raise DatabaseError(f"output message {mname!r} must be a plain (non-multiplexed, integer) message")
            pos = {sl.name: i for i, sl in enumerate(lay.signals)}
            missing = [s for s in snames if s not in pos]
            if missing:
                raise DatabaseError(f"output message {mname!r} lacks signal(s) {', '.join(missing)}")
            self._lay[mname] = lay
            self._order[mname] = [pos[s] for s in snames]
        crc = self._lay[self.STATUS].signals[self._order[self.STATUS][5]]
        if not (crc.shift == 56 and crc.bits == 8 and not crc.big_endian and self._lay[self.STATUS].length == 8):
            raise DatabaseError("EstimatorStatus.Crc8 must be the 8 bits of byte 7 (start bit 56, Intel)")
        self._ranges = {m: [_phys_range(sl) for sl in lay.signals] for m, lay in self._lay.items()}
        # raw value of signals nobody sets (extra signals in a team DBC): SNA, else physical 0
        self._defaults = {
            m: [_quantise(sl, math.nan, *r, None) for sl, r in zip(lay.signals, self._ranges[m])]
            for m, lay in self._lay.items()
        }
        # Per corner message: the words of the signals nobody sets, packed once, and the four corner
        # signals with their ranges (the per-trigger path packs only those four).
        self._corner_plan: dict[str, tuple[MessageLayout, int, int, tuple, tuple]] = {}
        for m in (self.ESTIMATE, self.SIGMA):
            lay, order = self._lay[m], self._order[m]
            rest = [i for i in range(len(lay.signals)) if i not in order]
            le0, be0 = _words([lay.signals[i] for i in rest], [self._defaults[m][i] for i in rest])
            self._corner_plan[m] = (lay, le0, be0, tuple(lay.signals[i] for i in order),
                                    tuple((lay.signals[i], *self._ranges[m][i]) for i in order))
        self.alive_counter = 0  # value the next status frame carries
        self.stats = EncodeStats()
        # Optional: DamperZeroOffsets (self-calibration); a team DBC without it just never sends it.
        lay = by_name.get(self.OFFSETS)
        self._off_lay: MessageLayout | None = None
        if lay is not None and lay.fast:
            pos = {sl.name: i for i, sl in enumerate(lay.signals)}
            names = [f"Offset{c}" for c in _CORNERS] + ["CalStatus", "CalCount", "OffsetSigmaMax"]
            if all(n in pos for n in names):
                self._off_lay = lay
                self._off_order = [pos[n] for n in names]
                self._off_ranges = [_phys_range(sl) for sl in lay.signals]

    # -- helpers --------------------------------------------------------
    def _message(self, lay: MessageLayout, data: bytes, timestamp: float | None) -> can.Message:
        return can.Message(
            timestamp=_to_float(timestamp) if timestamp is not None else 0.0,
            arbitration_id=lay.frame_id,
            is_extended_id=lay.is_extended,
            dlc=lay.length,
            data=data,
        )

    def _corner_frame(self, mname: str, values: Any, timestamp: float | None) -> can.Message:
        lay, le, be, signals, plan = self._corner_plan[mname]
        # a float array of 4 (the estimator's row): its floats as they are; anything else through _four
        vals = values.tolist() if type(values) is np.ndarray and values.shape == (4,) and values.dtype.kind == "f" \
            else _four(values)
        st = self.stats
        le, be = _words(signals, [_quantise(sl, v, lo, hi, st) for v, (sl, lo, hi) in zip(vals, plan)], le, be)
        return self._message(lay, _frame_bytes(lay.length, le, be), timestamp)

    # -- public ---------------------------------------------------------
    def estimate(self, fz_n: Any, timestamp: float | None = None) -> can.Message:
        """``WheelLoadEstimate`` from 4 loads in N (FL, FR, RL, RR; sequence or ``{fl: ..}``)."""
        return self._corner_frame(self.ESTIMATE, fz_n, timestamp)

    def sigma(self, sigma_n: Any, timestamp: float | None = None) -> can.Message:
        """``WheelLoadSigma`` from 4 one-sigma values in N."""
        return self._corner_frame(self.SIGMA, sigma_n, timestamp)

    def status(
        self,
        mode: Any,
        stale_inputs: Any = 0,
        inference_time_us: Any = 0,
        dropped_frames: Any = 0,
        timestamp: float | None = None,
    ) -> can.Message:
        """``EstimatorStatus`` with the next alive counter and the CRC; advances the counter."""
        lay = self._lay[self.STATUS]
        o = self._order[self.STATUS]
        raws = [0] * len(lay.signals)
        m = _to_float(mode)
        raws[o[0]] = int(m) if m in (0.0, 1.0, 2.0, 3.0) else int(EstimatorMode.NO_OUTPUT)
        if raws[o[0]] != m:
            self.stats.clipped += 1
        raws[o[1]] = self.alive_counter & 0xF
        raws[o[2]] = self._sat_mask(stale_inputs)
        raws[o[3]] = self._sat(inference_time_us)
        raws[o[4]] = self._sat(dropped_frames)
        raws[o[5]] = 0
        data = bytearray(_pack(lay, raws))
        data[7] = crc8_sae_j1850(data[:7])
        self.alive_counter = (self.alive_counter + 1) & 0xF
        return self._message(lay, bytes(data), timestamp)

    def offsets(self, offsets_m: Any, sigma_max_m: Any, status: Any, count: Any = 0,
                timestamp: float | None = None) -> can.Message | None:
        """``DamperZeroOffsets`` from 4 offsets in m (NaN -> SNA), the largest 1-sigma in m, the
        CalStatus value and the attempt count (mod 16); None if the DBC has no such message."""
        lay = self._off_lay
        if lay is None:
            return None
        o, rng = self._off_order, self._off_ranges
        raws = [0] * len(lay.signals)
        for k, v in enumerate(_four(offsets_m)):
            raws[o[k]] = _quantise(lay.signals[o[k]], v * 1e3, *rng[o[k]], self.stats)
        st = _to_float(status)
        raws[o[4]] = int(st) if st in (0.0, 1.0, 2.0, 3.0) else 0
        c = _to_float(count)
        raws[o[5]] = int(c) & 0xF if math.isfinite(c) else 0
        raws[o[6]] = _quantise(lay.signals[o[6]], _to_float(sigma_max_m) * 1e3, *rng[o[6]], self.stats)
        return self._message(lay, _pack(lay, raws), timestamp)

    def encode(
        self,
        fz_n: Any,
        sigma_n: Any,
        mode: Any,
        stale_inputs: Any = 0,
        inference_time_us: Any = 0,
        dropped_frames: Any = 0,
        timestamp: float | None = None,
    ) -> list[can.Message]:
        """The three output frames of one estimator step, in send order."""
        return [
            self.estimate(fz_n, timestamp),
            self.sigma(sigma_n, timestamp),
            self.status(mode, stale_inputs, inference_time_us, dropped_frames, timestamp),
        ]

    def _sat(self, x: Any, hi: int = 0xFFFF) -> int:
        if isinstance(x, (int, np.integer)) and not isinstance(x, bool):
            v = int(x)
            if 0 <= v <= hi:
                return v
            self.stats.clipped += 1
            return 0 if v < 0 else hi
        f = _to_float(x)
        if math.isnan(f):
            self.stats.nan += 1
            return hi
        if f < 0:
            self.stats.clipped += 1
            return 0
        if f > hi:
            self.stats.clipped += 1
            return hi
        return int(f)

    def _sat_mask(self, x: Any) -> int:
        if isinstance(x, (int, np.integer)):
            return int(x) & 0xFFFF
        f = _to_float(x)
        if math.isnan(f) or f < 0 or f > 0xFFFF:
            self.stats.nan += 1
            return 0xFFFF
        return int(f) & 0xFFFF


def _four(values: Any) -> list[float]:
    """4 corner values from a sequence/array or a mapping keyed fl/fr/rl/rr; missing -> NaN."""
    try:
        if isinstance(values, Mapping):
            return [_to_float(values.get(k, values.get(k.upper(), math.nan))) for k in ("fl", "fr", "rl", "rr")]
        seq = list(values)
    except Exception:  # noqa: BLE001 - scalars, None, odd objects: no value
        return [math.nan] * 4
    seq = (seq + [math.nan] * 4)[:4]
    return [_to_float(v) for v in seq]


# ---------------------------------------------------------------- sensor frames
def _message_and_specs(db: Any, message_name: str, channel_map: ChannelMap | None) -> tuple[Any, dict]:
    try:
        msg = db.get_message_by_name(message_name)
    except KeyError:
        raise DatabaseError(f"message {message_name!r} not in CAN database") from None
    cmap = channel_map if channel_map is not None else DEFAULT_CHANNEL_MAP
    return msg, {s.signal: s for s in cmap.by_message(message_name)}


def encode_sensor_frame(
    db: Any,
    message_name: str,
    si_values: Mapping[str, float],
    channel_map: ChannelMap | None = None,
    *,
    timestamp: float = 0.0,
) -> can.Message:
    """One sensor frame from SI channel values, quantised by cantools ``encode`` (scaling).

    Keys are logical channel names (or DBC signal names for unmapped signals).
    Missing/NaN values become SNA (or 0); others are clipped to the DBC range.
    """
    msg, specs = _message_and_specs(db, message_name, channel_map)
    lay = _layout_of(msg, channel_map)
    values: dict[str, Any] = {}
    for s, sl in zip(msg.signals, lay.signals):
        spec = specs.get(s.name)
        si = _to_float(si_values.get(spec.name if spec is not None else s.name, math.nan))
        v = spec.from_si(si) if spec is not None else si
        lo, hi = _phys_range(sl)
        if math.isnan(v):
            if sl.sna is not None:
                values[s.name] = s.choices[sl.sna]
                continue
            v = 0.0
        values[s.name] = lo if v < lo else min(v, hi)
    data = msg.encode(values, scaling=True, strict=True)
    return can.Message(
        timestamp=float(timestamp),
        arbitration_id=msg.frame_id,
        is_extended_id=bool(msg.is_extended_frame),
        dlc=msg.length,
        data=data,
    )


def _layout_of(msg: Any, channel_map: ChannelMap | None) -> MessageLayout:
    return _compile_message(msg, channel_map if channel_map is not None else DEFAULT_CHANNEL_MAP)


def encode_bulk(
    db: Any,
    message_name: str,
    channel_map: ChannelMap | None,
    si_arrays: Mapping[str, Any],
) -> np.ndarray:
    """Vectorised :func:`encode_sensor_frame`: ``(n, 8)`` uint8, bit-identical to it.

    ``si_arrays`` maps channel (or unmapped DBC signal) names to length-n arrays
    or scalars; missing channels are SNA (or 0).
    """
    msg, specs = _message_and_specs(db, message_name, channel_map)
    lay = _layout_of(msg, channel_map)
    if not lay.fast:
        raise DatabaseError(f"encode_bulk: message {message_name!r} is multiplexed/float/long; use encode_sensor_frame")
    arrays = {k: np.asarray(v, dtype=np.float64) for k, v in si_arrays.items()}
    n = max((a.size for a in arrays.values() if a.ndim > 0), default=1)
    le = np.zeros(n, np.uint64)
    be = np.zeros(n, np.uint64)
    for s, sl in zip(msg.signals, lay.signals):
        spec = specs.get(s.name)
        key = spec.name if spec is not None else s.name
        si = np.broadcast_to(arrays.get(key, np.float64(np.nan)), (n,)).astype(np.float64)
        v = (si * spec.sign - spec.offset) / spec.scale if spec is not None else si
        lo, hi = _phys_range(sl)
        nan = np.isnan(v)
        v = np.where(nan, 0.0, v)
        v = np.clip(v, lo, hi)
        raw = np.rint((v - sl.offset) / sl.scale).astype(np.int64)
        raw = np.clip(raw, sl.raw_min, sl.raw_max)
        if sl.sna is not None:
            raw = np.where(nan, sl.sna, raw)
        bits = (raw.astype(np.uint64) & np.uint64(sl.mask)) << np.uint64(
            sl.shift + (8 * (8 - lay.length) if sl.big_endian else 0)
        )
        if sl.big_endian:
            be |= bits
        else:
            le |= bits
    out = le.astype("<u8").view(np.uint8).reshape(n, 8)
    if lay.has_big_endian:
        out = out | be.astype(">u8").view(np.uint8).reshape(n, 8)
    return np.ascontiguousarray(out)
