"""Vectorised MF4 (ASAM MDF 4) CAN bus-logging reader on asammdf: one call per channel group.

python-can's ``MF4Reader`` asks asammdf for 1000 records at a time and builds one
``can.Message`` per record. This reader takes the same channel groups (bus events with a
CAN source holding ``CAN_DataFrame`` / ``CAN_ErrorFrame`` / ``CAN_RemoteFrame``), reads each
whole with ``MDF.get(name, group, raw=False)``, applies python-can's per-record rules as
array operations (the same defaults where a field is absent: extended id, no FD) and
merges the groups by time stably, as python-can's ``heapq.merge`` does for sorted groups
(tested identical). A group whose time stamps are not sorted needs python-can's merge:
:class:`Mf4Fallback`.
"""

from __future__ import annotations

import gc
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from .logs import FLAG_ERROR, FLAG_EXTENDED, FLAG_FD, FLAG_REMOTE, LogArrays, LogReadError

__all__ = ["Mf4Fallback", "check_mf4", "read_mf4"]

_KINDS = ("CAN_DataFrame", "CAN_ErrorFrame", "CAN_RemoteFrame")


class Mf4Fallback(Exception):
    """This file needs python-can's per-message reader."""


@contextmanager
def _quiet_asammdf_del() -> Iterator[None]:
    """asammdf's ``MDF4.__del__`` raises on an object whose ``__init__`` failed; Python then
    prints an "Exception ignored ..." traceback after our clear error. Swallow exactly that."""
    old = sys.unraisablehook

    def hook(u: Any) -> None:
        obj = getattr(u, "object", None)
        if getattr(obj, "__qualname__", "").startswith(("MDF4.__del__", "MDF3.__del__", "MDF.__del__")):
            return
        old(u)

    sys.unraisablehook = hook
    try:
        yield
        gc.collect()
    finally:
        sys.unraisablehook = old


def _open(p: Path) -> Any:
    """``asammdf.MDF(p)`` or :class:`LogReadError` naming the file (truncated / damaged MF4)."""
    try:
        from asammdf import MDF
    except ImportError as exc:  # pragma: no cover - asammdf is a dependency
        raise LogReadError(f"{p}: reading .mf4 needs the asammdf package ({exc})") from exc
    err: str | None = None
    with _quiet_asammdf_del():
        try:
            mdf = MDF(str(p))
        except Exception as exc:  # noqa: BLE001 - any failure of asammdf's parser is a bad file
            err = f"{type(exc).__name__}: {exc}"
    if err is not None:
        raise LogReadError(f"{p}: truncated or damaged MF4 file ({p.stat().st_size} bytes; asammdf cannot "
                           f"open it: {err})")
    return mdf


def check_mf4(path: str | os.PathLike[str]) -> None:
    """Raise :class:`LogReadError` naming the file when asammdf cannot open it."""
    _open(Path(path)).close()


def read_mf4(path: str | os.PathLike[str]) -> LogArrays:
    """Every CAN frame of an MF4 bus-logging file as python-can's ``MF4Reader`` yields them, as arrays."""
    p = Path(path)
    mdf = _open(p)
    try:
        from asammdf import Source
        from asammdf.blocks.v4_constants import FLAG_CG_BUS_EVENT

        start = mdf.header.start_time.timestamp()
        parts: list[tuple[np.ndarray, ...]] = []
        for gi, group in enumerate(mdf.groups):
            cg = group.channel_group
            if not cg.flags & FLAG_CG_BUS_EVENT or cg.cycles_nr == 0:
                continue
            src = cg.acq_source
            if src is None or not src.source_type & Source.SOURCE_BUS or src.bus_type != Source.BUS_TYPE_CAN:
                continue
            names = [c.name for c in group.channels]
            kind = next((k for k in _KINDS if k in names), None)
            if kind is None:
                continue
            sig = mdf.get(kind, gi, raw=False)
            parts.append(_frames(kind, sig, start))
    finally:
        mdf.close()
    for t, *_ in parts:
        if t.size > 1 and not bool(np.all(t[1:] >= t[:-1])):
            raise Mf4Fallback("a channel group's time stamps are not sorted")
    if not parts:
        e = np.zeros(0, np.int64)
        return LogArrays(np.zeros(0), e, np.zeros((0, 8), np.uint8), e, e)
    t, ids, data, dlc, flags = (np.concatenate(c) for c in zip(*parts))
    order = np.argsort(t, kind="stable")  # = heapq.merge of sorted groups, ties in group order
    return LogArrays(t[order], ids[order], data[order], dlc[order], flags[order])


def _frames(kind: str, sig: Any, start: float) -> tuple[np.ndarray, ...]:
    """One group's records -> (t, ids, data (n, 8), dlc, flags), python-can's per-record rules."""
    rec = sig.samples
    names = rec.dtype.names or ()
    n = int(rec.shape[0])
    t = np.asarray(sig.timestamps, dtype=np.float64) + start

    def col(field: str) -> np.ndarray | None:
        name = f"{kind}.{field}"
        return np.asarray(rec[name]) if name in names else None

    ide = col("IDE")
    ext = np.ones(n, bool) if ide is None else ide.astype(bool)  # can.Message's default: extended
    flags = np.where(ext, FLAG_EXTENDED, 0).astype(np.int64)
    edl = col("EDL")
    if edl is not None and kind != "CAN_RemoteFrame":
        flags |= np.where(edl.astype(bool), FLAG_FD, 0)
    ids = col("ID")
    ids = np.zeros(n, np.int64) if ids is None else ids.astype(np.int64) & 0x1FFFFFFF
    data = np.zeros((n, 8), np.uint8)
    dlc = np.zeros(n, np.int64)
    payload = col("DataBytes")
    length = col("DataLength")
    remote = np.zeros(n, bool)
    if kind == "CAN_RemoteFrame":
        remote[:] = True
    elif kind == "CAN_ErrorFrame":
        flags |= FLAG_ERROR
        rtr = col("RTR")
        if rtr is not None:
            remote = rtr.astype(bool)
    if kind != "CAN_RemoteFrame" and payload is not None and length is not None:
        payload = payload.reshape(n, -1)
        k = np.minimum(length.astype(np.int64), payload.shape[1])
        k = np.where(remote, 0, k)  # can.Message drops the data of a remote frame
        dlc = k
        w = min(8, payload.shape[1])
        data[:, :w] = np.where(np.arange(w) < k[:, None], payload[:, :w], 0)
    elif kind == "CAN_DataFrame":
        raise Mf4Fallback("CAN_DataFrame without DataBytes / DataLength")
    flags |= np.where(remote, FLAG_REMOTE, 0)
    return t, ids, data, dlc, flags
