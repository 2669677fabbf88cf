"""CAN log files in and out: the one place that reads and writes them.

Reading (:func:`read_log`) gives whole-log arrays (:class:`LogArrays`) for the bulk decoder.
Per format:

* ``.blf``: a numpy reader (:mod:`.blf`), tested bit-identical to python-can's
  ``BLFReader`` (timestamps as float64, ids, flags, dlc, payload); a file it cannot read
  exactly as python-can does falls back to python-can;
* ``.mf4``: asammdf's channel arrays, one call per CAN bus-logging channel group
  (:mod:`.mf4`), tested identical to python-can's ``MF4Reader``, same fallback;
* every other format python-can knows (``.asc .log .trc .csv ...``): ``can.LogReader``.

``reader="python-can"`` (or the environment variable ``FSAE_WHEELLOAD_LOG_READER=python-can``)
reads every format message by message with python-can, for comparison.

Incomplete files: a BLF whose header (written when the logger closes the file) promises
more bytes or objects than the file holds is *truncated*; one whose header was never
written (the logger stopped without closing the file) is *unfinalised*. Both are read up
to the last complete frame and, by default, reported with one WARNING line on the
``fsae_wheelload.canio.logs`` logger naming the file and how much is missing: the frames
that are there are worth replaying (a logger that lost power leaves exactly such a file),
but the user must know that the estimates end early. ``on_incomplete="error"`` raises
:class:`IncompleteLogError` instead, ``"ignore"`` reads silently. A truncated or damaged
``.mf4`` cannot be read at all (asammdf needs its block tree): :class:`LogReadError`
naming the file.

Writing: :func:`write_messages` writes ``can.Message`` lists through ``can.Logger`` (the
writer for the file's suffix); :func:`write_frames` writes arrays (the simulator's
datasets), ``.blf`` with the numpy writer (byte-identical to python-can's ``BLFWriter``,
3-5x faster), other formats through python-can's writers.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import can
import numpy as np

from .database import CanIoError

__all__ = [
    "FLAG_ERROR",
    "FLAG_EXTENDED",
    "FLAG_FD",
    "FLAG_REMOTE",
    "READERS",
    "IncompleteLogError",
    "LogArrays",
    "LogReadError",
    "arrays_to_messages",
    "frames_to_arrays",
    "read_log",
    "write_frames",
    "write_messages",
]

log = logging.getLogger(__name__)

# bit flags of read_log's ``flags`` array
FLAG_EXTENDED = 1
FLAG_REMOTE = 2
FLAG_ERROR = 4
FLAG_FD = 8

READERS = ("auto", "python-can")
READER_ENV_VAR = "FSAE_WHEELLOAD_LOG_READER"


class LogReadError(CanIoError):
    """A CAN log could not be read (missing, empty, corrupt or unsupported)."""


class IncompleteLogError(LogReadError):
    """A CAN log is truncated or was never finalised (``on_incomplete="error"``)."""


class LogArrays(NamedTuple):
    """Columns of a CAN log. ``data`` is ``(n, 8)`` uint8 (longer FD payloads truncated,
    shorter zero-padded), ``dlc`` the true payload length, ``flags`` ``FLAG_*`` bits."""

    t: np.ndarray
    ids: np.ndarray
    data: np.ndarray
    dlc: np.ndarray
    flags: np.ndarray


# --------------------------------------------------------------------------- reading
def read_log(path: str | os.PathLike[str], *, reader: str | None = None,
             on_incomplete: str = "warn") -> LogArrays:
    """Read any python-can log (.blf .asc .log .trc .csv .mf4 ...) into arrays.

    ``reader``: ``"auto"`` (vectorised BLF / MF4 readers, python-can for the rest; the
    default, or the environment variable ``FSAE_WHEELLOAD_LOG_READER``) or ``"python-can"``.
    ``on_incomplete``: ``"warn"`` / ``"error"`` / ``"ignore"`` for a truncated or unfinalised
    BLF (see the module doc). Raises :class:`LogReadError` naming the file for a missing,
    empty, corrupt or unsupported log.
    """
    p = Path(path)
    rd = reader if reader is not None else (os.environ.get(READER_ENV_VAR) or "auto")
    if rd not in READERS:
        raise ValueError(f"read_log: reader must be one of {READERS}, got {rd!r}"
                         + (f" (from ${READER_ENV_VAR})" if reader is None else ""))
    if on_incomplete not in ("warn", "error", "ignore"):
        raise ValueError(f"read_log: on_incomplete must be 'warn', 'error' or 'ignore', got {on_incomplete!r}")
    if not p.exists():
        raise LogReadError(f"{p}: CAN log file not found")
    if not p.is_file():
        raise LogReadError(f"{p}: CAN log path is not a regular file")
    size = p.stat().st_size
    if size == 0:
        raise LogReadError(f"{p}: CAN log file is empty")
    suffix = p.suffix.lower()
    if suffix == ".blf":
        arr = _read_blf(p, size, rd, on_incomplete)
    elif suffix == ".mf4":
        arr = _read_mf4(p, rd)
    else:
        arr = _read_python_can(p)
    if arr.t.shape[0] == 0:
        raise LogReadError(f"{p}: CAN log contains no CAN frames")
    return arr


def _read_blf(p: Path, size: int, reader: str, on_incomplete: str) -> LogArrays:
    from . import blf

    try:
        header: blf.BlfHeader | None = blf.read_blf_header(p)
    except blf.BlfFallback:
        header = None  # not a BLF: python-can's reader says so, naming the file
    known_short = header is not None and (not header.finalised or header.file_size > size)
    objects: int | None = None
    complete = True
    if reader == "auto" and header is not None:
        try:
            r = blf.read_blf(p)
        except blf.BlfFallback as exc:
            log.debug("%s: python-can's BLF reader (%s)", p, exc)
        else:
            arr = LogArrays(r.t, r.ids, r.data, r.dlc, r.flags)
            objects, complete = r.objects, r.complete
            _check_blf(p, size, header, objects, complete, arr, on_incomplete)
            return arr
    # python-can; a file known to be cut short may end in a partial object python-can raises on
    arr = _read_python_can(p, keep_partial=known_short)
    if header is not None:
        _check_blf(p, size, header, None, complete, arr, on_incomplete)
    return arr


def _check_blf(p: Path, size: int, header: Any, objects: int | None, complete: bool, arr: LogArrays,
               on_incomplete: str) -> None:
    """Compare the header's promises with the file; warn / raise / ignore (see the module doc)."""
    n = int(arr.t.shape[0])
    if not header.finalised:
        msg = (f"{p}: unfinalised BLF (the logger never completed its header: the file was not closed); "
               f"read {n} frames in {size} bytes, the end of the recording may be missing")
    elif header.file_size > size or (objects is not None and objects < header.object_count) or not complete:
        parts = []
        if header.file_size > size:
            miss = header.file_size - size
            parts.append(f"{miss} of {header.file_size} bytes missing ({100.0 * miss / header.file_size:.1f} %)")
        if objects is not None and objects < header.object_count:
            miss = header.object_count - objects
            parts.append(f"{miss} of {header.object_count} objects missing ({100.0 * miss / header.object_count:.1f} %)")
        if not parts:
            parts.append("the last object is cut")
        msg = f"{p}: truncated BLF: " + ", ".join(parts) + f"; read the {n} complete frames"
    else:
        return
    if on_incomplete == "error":
        raise IncompleteLogError(msg)
    if on_incomplete == "warn":
        log.warning("%s", msg)


def _read_mf4(p: Path, reader: str) -> LogArrays:
    from . import mf4

    if reader == "auto":
        try:
            return mf4.read_mf4(p)
        except mf4.Mf4Fallback as exc:
            log.debug("%s: python-can's MF4 reader (%s)", p, exc)
    else:
        mf4.check_mf4(p)  # a clear error for a truncated / damaged file, as on the fast path
    return _read_python_can(p)


def _read_python_can(p: Path, *, keep_partial: bool = False) -> LogArrays:
    """python-can's ``LogReader``, message by message; ``keep_partial``: an error after some
    frames returns those (a file known to be cut short) instead of raising."""
    ts: list[float] = []
    ids: list[int] = []
    dlcs: list[int] = []
    flags: list[int] = []
    payload = bytearray()
    zero8 = bytes(8)
    try:
        rd = can.LogReader(str(p))
    except ValueError as exc:
        raise LogReadError(f"{p}: unsupported CAN log format {p.suffix!r}: {exc}") from exc
    except Exception as exc:
        raise LogReadError(f"{p}: corrupt or unreadable CAN log: {type(exc).__name__}: {exc}") from exc
    try:
        with rd:
            for m in rd:
                raw = bytes(m.data[:8]) if m.data is not None else b""
                payload += raw + zero8[len(raw):]
                ts.append(m.timestamp)
                ids.append(m.arbitration_id)
                dlcs.append(len(m.data) if m.data is not None else 0)
                flags.append(
                    (FLAG_EXTENDED if m.is_extended_id else 0)
                    | (FLAG_REMOTE if m.is_remote_frame else 0)
                    | (FLAG_ERROR if m.is_error_frame else 0)
                    | (FLAG_FD if m.is_fd else 0)
                )
    except Exception as exc:
        if not (keep_partial and ts):
            raise LogReadError(
                f"{p}: corrupt or unreadable CAN log (after {len(ts)} frames): {type(exc).__name__}: {exc}"
            ) from exc
    return LogArrays(
        np.asarray(ts, dtype=np.float64),
        np.asarray(ids, dtype=np.int64),
        np.frombuffer(bytes(payload), dtype=np.uint8).reshape(-1, 8).copy(),
        np.asarray(dlcs, dtype=np.int64),
        np.asarray(flags, dtype=np.int64),
    )


def frames_to_arrays(messages: Sequence[can.Message]) -> LogArrays:
    """In-memory equivalent of :func:`read_log` (for tests and simulators)."""
    n = len(messages)
    data = np.zeros((n, 8), np.uint8)
    for i, m in enumerate(messages):
        b = bytes(m.data[:8])
        data[i, : len(b)] = np.frombuffer(b, np.uint8)
    return LogArrays(
        np.array([m.timestamp for m in messages], np.float64),
        np.array([m.arbitration_id for m in messages], np.int64),
        data,
        np.array([len(m.data) for m in messages], np.int64),
        np.array(
            [
                (FLAG_EXTENDED if m.is_extended_id else 0)
                | (FLAG_REMOTE if m.is_remote_frame else 0)
                | (FLAG_ERROR if m.is_error_frame else 0)
                | (FLAG_FD if m.is_fd else 0)
                for m in messages
            ],
            np.int64,
        ),
    )


def arrays_to_messages(arr: LogArrays) -> list[can.Message]:
    """``LogArrays`` -> ``can.Message`` list (the payload cut to its dlc, at most 8 bytes)."""
    f = arr.flags
    return [can.Message(timestamp=float(arr.t[i]), arbitration_id=int(arr.ids[i]),
                        is_extended_id=bool(f[i] & FLAG_EXTENDED), is_remote_frame=bool(f[i] & FLAG_REMOTE),
                        is_error_frame=bool(f[i] & FLAG_ERROR), dlc=int(arr.dlc[i]),
                        data=bytes(arr.data[i, : min(int(arr.dlc[i]), 8)]))
            for i in range(arr.t.shape[0])]


# --------------------------------------------------------------------------- writing
def write_messages(messages: Iterable[can.Message], path: str | os.PathLike[str], **writer_kwargs: Any) -> Path:
    """Write frames with python-can's writer for the file's suffix (``can.Logger``: .blf .asc .log .csv .mf4 ...)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with can.Logger(str(p), **writer_kwargs) as lg:
        for m in messages:
            lg.on_message_received(m)
    return p


def write_frames(path: str | os.PathLike[str], t: np.ndarray, ids: np.ndarray, data: np.ndarray, *,
                 channel: int = 0, fast: bool = True) -> Path:
    """Classic standard-id data frames (absolute Unix seconds ``t``, ``data`` (n, 8)) -> a log.

    ``.blf``: the numpy writer (byte-identical to ``can.BLFWriter``'s message path, which
    ``fast=False`` takes); ``.asc`` / ``.log`` and the rest: python-can's writer, one message per
    frame (``.log`` names the interface ``can0``). Deterministic bytes: the ``.asc`` ``date``
    line, which python-can takes from the wall clock, is set to the log's start."""
    from . import blf

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    suffix = p.suffix.lower()
    ts = np.asarray(t, dtype=np.float64).reshape(-1)
    d = np.asarray(data, dtype=np.uint8).reshape(ts.size, -1)
    if suffix == ".blf" and fast:
        return blf.write_blf(p, ts, ids, d, dlc=d.shape[1], channel=channel + 1)
    msgs = (can.Message(timestamp=float(tt), arbitration_id=int(a), is_extended_id=False, dlc=int(d.shape[1]),
                        data=bytes(row), channel=channel) for tt, a, row in zip(ts.tolist(), ids, d))
    kwargs: dict[str, Any] = {"channel": "can0"} if suffix == ".log" else {}
    write_messages(msgs, p, **kwargs)
    if suffix == ".asc":
        raw = p.read_text().splitlines(keepends=True)
        trig = next((ln for ln in raw if ln.startswith("Begin Triggerblock")), None)
        if raw and raw[0].startswith("date") and trig is not None:
            raw[0] = "date " + trig[len("Begin Triggerblock "):]
        p.write_text("".join(raw))
    return p
