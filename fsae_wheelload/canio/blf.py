"""Vectorised BLF (Vector Binary Logging Format) reader and writer, numpy over whole files.

python-can's ``BLFReader`` builds one ``can.Message`` per frame (~2.5 us each), which was
the replay's bottleneck; its ``BLFWriter`` packs one struct per frame. This module does the
same container work on whole arrays and is tested bit-identical to python-can (same
timestamps as float64, ids, flags, dlc and payload on every test log; byte-identical files
from the writer). The file layout follows python-can's ``can/io/blf.py`` (itself after Toby
Lorenz' vector_blf):

* a ``LOGG`` file header (144 bytes as written; its own size field says how long) with the
  file size, the uncompressed size, the object count and the start/stop SYSTEMTIME;
* top-level ``LOBJ`` objects, each padded by ``object size % 4`` bytes; only LOG_CONTAINER
  (10) objects are read: a 16-byte container header (compression method, uncompressed size)
  then zlib-deflated (2) or stored (0) data;
* the containers' data is one stream of inner ``LOBJ`` objects (an object may continue in
  the next container); each has a 16-byte base header and a 16 (v1) or 24 (v2) byte header
  with the time-stamp flags (1: 10 us, else 1 ns) and the time stamp; ``CAN_MESSAGE`` (1),
  ``CAN_MESSAGE2`` (86), ``CAN_ERROR_EXT`` (73), ``CAN_FD_MESSAGE`` (100) and
  ``CAN_FD_MESSAGE_64`` (101) are CAN frames, other objects are skipped.

Anything this reader does not handle exactly as python-can does (an unknown header version
or compression method, a payload running past its object, a damaged object chain) raises
:class:`BlfFallback`; the caller then reads the file with python-can, so such files keep
python-can's behaviour (its warnings and errors) exactly.
"""

from __future__ import annotations

import datetime
import os
import struct
import zlib
from dataclasses import dataclass
from decimal import Decimal
from pathlib import Path

import numpy as np

__all__ = ["BlfFallback", "BlfHeader", "BlfRead", "read_blf", "read_blf_header", "write_blf"]

# bit flags, the same as logs.FLAG_* (kept here so this module imports nothing of the package)
_EXT, _RTR, _ERR, _FD = 1, 2, 4, 8

FILE_HEADER = struct.Struct("<4sLBBBBBBBBQQLL8H8H")  # LOGG .. time start, time stop (SYSTEMTIME)
FILE_HEADER_SIZE = 144
OBJ_BASE = struct.Struct("<4sHHLL")  # signature, header size, header version, object size, type
CONTAINER = struct.Struct("<H6xL4x")  # compression method, uncompressed size

CAN_MESSAGE, LOG_CONTAINER, CAN_ERROR_EXT, CAN_MESSAGE2 = 1, 10, 73, 86
CAN_FD_MESSAGE, CAN_FD_MESSAGE_64 = 100, 101
NO_COMPRESSION, ZLIB_DEFLATE = 0, 2
CAN_MSG_EXT = 0x80000000
TIME_ONE_NANS = 2
MAX_CONTAINER = 128 * 1024  # python-can's BLFWriter.max_container_size
APPLICATION_ID = 5  # python-can's BLFWriter.application_id
_PAYLOAD_SIZE = {CAN_MESSAGE: 16, CAN_MESSAGE2: 16, CAN_ERROR_EXT: 32, CAN_FD_MESSAGE: 84, CAN_FD_MESSAGE_64: 40}


class BlfFallback(Exception):
    """This file needs python-can's per-message reader (reason in the message)."""


@dataclass(frozen=True)
class BlfHeader:
    """The LOGG header's bookkeeping: what a finalised file claims to hold."""

    header_size: int
    file_size: int
    uncompressed_size: int
    object_count: int
    start_timestamp: float
    stop_timestamp: float

    @property
    def finalised(self) -> bool:
        """python-can writes a placeholder header (file size = header size, 0 objects) until ``stop()``."""
        return not (self.object_count == 0 and self.file_size <= self.header_size)


@dataclass
class BlfRead:
    """Frames of a BLF file as arrays (``data`` (n, 8), ``dlc`` = payload length) plus bookkeeping."""

    t: np.ndarray
    ids: np.ndarray
    data: np.ndarray
    dlc: np.ndarray
    flags: np.ndarray
    header: BlfHeader
    objects: int  # inner objects parsed, of every type (the header's object count counts these)
    complete: bool  # the last container ended on an object boundary (no cut object)


def _systemtime_to_timestamp(st: tuple[int, ...]) -> float:
    """As python-can's ``systemtime_to_timestamp`` (0 for an invalid / zero SYSTEMTIME)."""
    try:
        return datetime.datetime(st[0], st[1], st[3], st[4], st[5], st[6], st[7] * 1000,
                                 tzinfo=datetime.UTC).timestamp()
    except ValueError:
        return 0


def _timestamp_to_systemtime(ts: float | None) -> tuple[int, ...]:
    """As python-can's ``timestamp_to_systemtime``: not a Unix time (< 1990) -> all zero."""
    if ts is None or ts < 631152000:
        return (0,) * 8
    t = datetime.datetime.fromtimestamp(round(ts, 3), tz=datetime.UTC)
    return (t.year, t.month, t.isoweekday() % 7, t.day, t.hour, t.minute, t.second, t.microsecond // 1000)


def _parse_header(raw: bytes) -> BlfHeader:
    if len(raw) < FILE_HEADER.size:
        raise BlfFallback("file shorter than the BLF header")
    h = FILE_HEADER.unpack_from(raw)
    if h[0] != b"LOGG":
        raise BlfFallback("no LOGG signature")
    return BlfHeader(int(h[1]), int(h[10]), int(h[11]), int(h[12]),
                     _systemtime_to_timestamp(h[14:22]), _systemtime_to_timestamp(h[22:30]))


def read_blf_header(path: str | os.PathLike[str]) -> BlfHeader:
    """Only the LOGG header (cheap; for the completeness check of any reader)."""
    with open(path, "rb") as fh:
        return _parse_header(fh.read(FILE_HEADER.size))


try:  # ISA-L's inflate (installed with asammdf) is ~2x zlib's; the output of a whole stream is the same bytes
    from isal import isal_zlib as _fast_zlib
except ImportError:  # pragma: no cover - depends on the environment
    _fast_zlib = None


def _inflate_one(body: bytes, *, whole: bool) -> bytes:
    """``zlib.decompressobj().decompress(body)``, python-can's call (a cut stream gives what it can).

    A whole container may go through ISA-L (deflate output is unique); a cut one, or one
    ISA-L rejects, goes through zlib itself; zlib's error is python-can's to report."""
    if whole and _fast_zlib is not None:
        try:
            return _fast_zlib.decompressobj().decompress(body)
        except Exception:  # noqa: BLE001, S110 - zlib below decides, as python-can would
            pass
    try:
        return zlib.decompressobj().decompress(body)
    except zlib.error as exc:
        raise BlfFallback(f"zlib: {exc}") from exc


def _inflate(raw: bytes, pos: int) -> tuple[bytes, bool]:
    """All top-level containers' data as one stream, as python-can's reader walks them.

    Returns (stream, ok); ok is False when the file ends inside a top-level object (its
    partial zlib data still inflates as far as it goes, as ``zlib.decompressobj`` does there)."""
    parts: list[bytes] = []
    n = len(raw)
    ok = True
    while pos < n:
        if pos + OBJ_BASE.size > n:
            ok = False  # python-can: struct.error (a cut top-level object header)
            break
        sig, _hs, _hv, osize, otype = OBJ_BASE.unpack_from(raw, pos)
        if sig != b"LOBJ":
            raise BlfFallback("top-level object without LOBJ signature")
        body = raw[pos + OBJ_BASE.size: pos + osize]
        end = pos + osize + osize % 4
        if osize < OBJ_BASE.size:
            raise BlfFallback("top-level object smaller than its header")
        if pos + osize > n:
            ok = False
        if otype == LOG_CONTAINER:
            if len(body) < CONTAINER.size:
                ok = False  # python-can: struct.error (a cut container header)
                break
            method, _ = CONTAINER.unpack_from(body)
            if method == NO_COMPRESSION:
                parts.append(body[CONTAINER.size:])
            elif method == ZLIB_DEFLATE:
                parts.append(_inflate_one(body[CONTAINER.size:], whole=pos + osize <= n))
            else:
                raise BlfFallback(f"unknown compression method {method}")
        pos = end
    return b"".join(parts), ok


# one CAN_MESSAGE object with a v1 header: 48 bytes, no padding (what python-can and most loggers write)
_REC48 = np.dtype([("sig", "<u4"), ("hsize", "<u2"), ("hver", "<u2"), ("osize", "<u4"), ("otype", "<u4"),
                   ("tflags", "<u4"), ("client", "<u2"), ("over", "<u2"), ("ts", "<u8"),
                   ("channel", "<u2"), ("flags", "u1"), ("dlc", "u1"), ("id", "<u4"), ("data", "u1", (8,))])
_LOBJ = int.from_bytes(b"LOBJ", "little")


class _Pieces:
    """Frames in file order, as column pieces: numpy runs of 48-byte CAN messages and
    struct-unpacked single objects (flushed as one piece before the next run)."""

    def __init__(self) -> None:
        self.cols: list[tuple[np.ndarray, ...]] = []  # (tflags, raw ts, ids, flags, length, data)
        self.single: list[tuple[int, int, int, int, int, bytes]] = []
        self.objects = 0

    def run(self, rec: np.ndarray) -> None:
        self.flush()
        cid = rec["id"].astype(np.int64)
        rtr = (rec["flags"] & 0x80) != 0
        flags = np.where(cid & CAN_MSG_EXT, _EXT, 0) | np.where(rtr, _RTR, 0)
        length = np.where(rtr, 0, np.minimum(rec["dlc"], 8)).astype(np.int64)
        data = rec["data"].copy()
        short = length < 8
        if short.any():
            data[np.arange(8)[None, :] >= length[:, None]] = 0
        self.cols.append((rec["tflags"], rec["ts"], cid & 0x1FFFFFFF, flags, length, data))
        self.objects += rec.shape[0]

    def flush(self) -> None:
        if not self.single:
            return
        tf, ts, cid, fl, ln, dd = zip(*self.single)
        data = np.frombuffer(b"".join(d.ljust(8, b"\0") for d in dd), np.uint8).reshape(-1, 8)
        self.cols.append((np.array(tf, np.uint32), np.array(ts, np.uint64), np.array(cid, np.int64),
                          np.array(fl, np.int64), np.array(ln, np.int64), data))
        self.single = []


_CAN_MSG = struct.Struct("<HBBL8s")
_CAN_ERR = struct.Struct("<HHLBBBxLLH2x8s")
_CAN_FD = struct.Struct("<HBBLLBBB5x64s")
_CAN_FD64 = struct.Struct("<BBBBLLLLLLLHBBL")
_HEAD_TS = struct.Struct("<L4xQ")  # object flags (time unit) at +16, time stamp at +24 (v1 and v2)


def _single(out: _Pieces, stream: bytes, q: int, hsize: int, osize: int, otype: int, p: int) -> None:
    """One object, as ``BLFReader._parse_data`` reads it (data cut to the length python-can keeps)."""
    out.objects += 1
    if otype not in _PAYLOAD_SIZE:
        return
    tflags, ts = _HEAD_TS.unpack_from(stream, q + 16)
    if otype == CAN_MESSAGE or otype == CAN_MESSAGE2:
        _ch, fl, dlc, cid, d = _CAN_MSG.unpack_from(stream, p)
        rtr = bool(fl & 0x80)
        n = 0 if rtr else min(dlc, 8)
        flags = _RTR if rtr else 0
    elif otype == CAN_ERROR_EXT:
        m = _CAN_ERR.unpack_from(stream, p)
        cid, d = m[7], m[9]
        n = min(m[5], 8)
        flags = _ERR
    elif otype == CAN_FD_MESSAGE:
        _ch, fl, _dlc, cid, _fl, _bc, fdf, valid, d = _CAN_FD.unpack_from(stream, p)
        rtr = bool(fl & 0x80)
        n = 0 if rtr else min(valid, 64)
        flags = (_RTR if rtr else 0) | (_FD if fdf & 1 else 0)
    else:  # CAN_FD_MESSAGE_64; python-can zero-pads valid bytes beyond the data field (issue 1905)
        m = _CAN_FD64.unpack_from(stream, p)
        valid, cid, fdf, ext = m[2], m[4], m[6], m[13]
        fld = min(valid, (ext or osize) - hsize - _CAN_FD64.size)
        d = stream[p + _CAN_FD64.size: p + _CAN_FD64.size + fld].ljust(valid, b"\0")
        rtr = bool(fdf & 0x0010)
        n = 0 if rtr else len(d)
        flags = (_RTR if rtr else 0) | (_FD if fdf & 0x1000 else 0)
    flags |= _EXT if cid & CAN_MSG_EXT else 0
    out.single.append((tflags, ts, cid & 0x1FFFFFFF, flags, n, d[: min(n, 8)]))


def _walk(stream: bytes) -> tuple[_Pieces, bool]:
    """The inner object chain, python-can's walk: runs of 48-byte CAN_MESSAGE v1 objects (the
    common case) are found and read with numpy views; any other object is stepped over with
    struct, exactly as ``BLFReader._parse_data`` does. Returns (frames, complete)."""
    n = len(stream)
    u8 = np.frombuffer(stream, np.uint8)
    out = _Pieces()
    pos = 0
    block = 64
    complete = True
    while True:
        m = (n - pos) // 48
        if m > 0 and stream[pos:pos + 4] == b"LOBJ":
            k = min(m, block)
            rec = u8[pos:pos + 48 * k].view(_REC48)
            good = ((rec["sig"] == _LOBJ) & (rec["hver"] == 1) & (rec["osize"] == 48)
                    & ((rec["otype"] == CAN_MESSAGE) | (rec["otype"] == CAN_MESSAGE2)))
            run = k if good.all() else int(np.argmin(good))
            if run:
                out.run(rec[:run])
                pos += 48 * run
                block = min(block * 4, 1 << 16) if run == k else 64
                continue
            block = 64
        # one object the slow way (python-can's loop body)
        q = stream.find(b"LOBJ", pos, pos + 8)
        if q < 0:
            if pos + 8 > n:
                complete = not any(stream[pos:])  # only padding left (or nothing)
                break
            raise BlfFallback("could not find the next object")
        if q + OBJ_BASE.size > n:
            complete = False
            break
        _sig, hsize, hver, osize, otype = OBJ_BASE.unpack_from(stream, q)
        nxt = q + osize
        if nxt > n:
            complete = False
            break
        if osize < OBJ_BASE.size:
            raise BlfFallback("object smaller than its header")
        if hver == 1:
            p = q + 32
        elif hver == 2:
            p = q + 40
        else:
            raise BlfFallback(f"unknown object header version {hver}")
        if otype in _PAYLOAD_SIZE and p + _PAYLOAD_SIZE[otype] > nxt:
            raise BlfFallback(f"object type {otype} shorter than its payload")
        _single(out, stream, q, hsize, osize, otype, p)
        pos = nxt
    out.flush()
    return out, complete


def _timestamps(tflags: np.ndarray, raw: np.ndarray, start_ts: float) -> np.ndarray:
    """``float(Decimal(ts) * factor) + start``, python-can's formula, as float64 arrays.

    ``float(Decimal(n) * Decimal('1e-9'))`` is n / 10**9 correctly rounded, which IEEE division
    ``float(n) / 1e9`` also is while n is exact in a double (n < 2**53, 104 days in ns); larger
    stamps go through Decimal one by one."""
    ten_us = tflags == 1
    t = raw.astype(np.float64)
    if ten_us.any():
        t /= np.where(ten_us, 1e5, 1e9)
    else:
        t /= 1e9
    for i in np.flatnonzero(raw >= np.uint64(1 << 53)):
        f = Decimal("1e-5") if ten_us[i] else Decimal("1e-9")
        t[i] = float(Decimal(int(raw[i])) * f)
    t += start_ts
    return t


def read_blf(path: str | os.PathLike[str]) -> BlfRead:
    """Every CAN frame of a BLF file, as python-can's ``BLFReader`` yields them, as arrays.

    Raises :class:`BlfFallback` where python-can's reader must decide (see the module doc)."""
    raw = Path(path).read_bytes()
    hdr = _parse_header(raw)
    if hdr.header_size < FILE_HEADER.size:
        raise BlfFallback("header size field smaller than the header")
    stream, ok = _inflate(raw, hdr.header_size)
    del raw
    pieces, complete = _walk(stream)
    if pieces.cols:
        tflags, ts, ids, flags, length, data = (np.concatenate(c) if len(pieces.cols) > 1 else c[0]
                                                for c in zip(*pieces.cols))
    else:
        tflags, ts = np.zeros(0, np.uint32), np.zeros(0, np.uint64)
        ids = flags = length = np.zeros(0, np.int64)
        data = np.zeros((0, 8), np.uint8)
    t = _timestamps(tflags, ts, hdr.start_timestamp)
    return BlfRead(t, ids, data, length, flags, hdr, pieces.objects, complete and ok)


# --------------------------------------------------------------------------- writer
def write_blf(path: str | os.PathLike[str], t: np.ndarray, ids: np.ndarray, data: np.ndarray,
              dlc: np.ndarray | int = 8, *, extended: np.ndarray | bool = False,
              remote: np.ndarray | bool = False, channel: int = 1, compression_level: int = -1) -> Path:
    """Classic CAN data/remote frames -> a BLF file, byte-identical to python-can's ``BLFWriter``.

    ``t`` are absolute (Unix) seconds, float64; ``channel`` is the BLF channel (python-can
    writes a message's ``channel + 1``, or 1 without one); frames are received (rx).
    The objects are packed as ``BLFWriter.on_message_received`` / ``_add_object`` pack
    them, cut into 128 KiB containers as its ``_flush`` cuts them, and the header is written
    as its ``stop()`` writes it (tested: same bytes as the message-by-message path)."""
    p = Path(path)
    ts = np.asarray(t, dtype=np.float64).reshape(-1)
    n = ts.size
    rec = np.zeros(n, _REC48)
    start = stop = None
    if n:
        start = int(float(ts[0]) * 1000) / 1000  # _add_object: the start truncated to ms
        stop = float(ts[-1])
        rec["sig"] = _LOBJ
        rec["hsize"] = 32
        rec["hver"] = 1
        rec["osize"] = 48
        rec["otype"] = CAN_MESSAGE
        rec["tflags"] = TIME_ONE_NANS
        rec["ts"] = np.maximum(((ts - start) * 1e9).astype(np.int64), 0)  # max(int(.), 0)
        rec["channel"] = channel
        rec["flags"] = np.where(np.broadcast_to(remote, (n,)), 0x80, 0)
        rec["dlc"] = np.broadcast_to(np.asarray(dlc, np.int64), (n,))
        rec["id"] = (np.asarray(ids, np.int64).reshape(-1) & 0x1FFFFFFF) | np.where(
            np.broadcast_to(extended, (n,)), CAN_MSG_EXT, 0)
        d = np.asarray(data, np.uint8).reshape(n, -1)
        rec["data"][:, : min(8, d.shape[1])] = d[:, :8]
    stream = rec.tobytes()
    uncompressed = FILE_HEADER_SIZE
    with open(p, "wb") as fh:
        fh.write(bytes(FILE_HEADER_SIZE))
        for i in range(0, len(stream), MAX_CONTAINER):
            chunk = stream[i:i + MAX_CONTAINER]
            if compression_level:
                body, method = zlib.compress(chunk, compression_level), ZLIB_DEFLATE
            else:
                body, method = chunk, NO_COMPRESSION
            osize = OBJ_BASE.size + CONTAINER.size + len(body)
            fh.write(OBJ_BASE.pack(b"LOBJ", OBJ_BASE.size, 1, osize, LOG_CONTAINER))
            fh.write(CONTAINER.pack(method, len(chunk)))
            fh.write(body)
            fh.write(b"\x00" * (osize % 4))
            uncompressed += OBJ_BASE.size + CONTAINER.size + len(chunk)
        size = fh.tell()
        fh.seek(0)
        fh.write(FILE_HEADER.pack(b"LOGG", FILE_HEADER_SIZE, APPLICATION_ID, 0, 0, 0, 2, 6, 8, 1,
                                  size, uncompressed, n, 0,
                                  *_timestamp_to_systemtime(start), *_timestamp_to_systemtime(stop)))
    return p
