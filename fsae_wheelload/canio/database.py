"""Locate and load the CAN database (DBC).

The project DBC lives in ``dbc/`` at the repository root, next to the package.
We locate it relative to the package rather than copying it into the package,
so the editable install, the tests and the tools all read the one file.  A team
with its own database points ``FSAE_WHEELLOAD_DBC`` (or the ``path`` argument)
at it and remaps channels with :class:`~fsae_wheelload.canio.signals.ChannelMap`.
"""
from __future__ import annotations

import os
from pathlib import Path

import cantools
import cantools.database

__all__ = ["DBC_ENV_VAR", "CanIoError", "DatabaseError", "default_dbc_path", "load_database"]

DBC_ENV_VAR = "FSAE_WHEELLOAD_DBC"
_DBC_NAME = "fsae_wheelload.dbc"


class CanIoError(ValueError):
    """Base class of every error raised by :mod:`fsae_wheelload.canio`."""


class DatabaseError(CanIoError):
    """The CAN database could not be found or parsed."""


def default_dbc_path() -> Path:
    """Path of the DBC to use when none is given.

    Order: ``$FSAE_WHEELLOAD_DBC`` if set, else ``<repo>/dbc/fsae_wheelload.dbc``
    found next to the package (editable install / source checkout).
    """
    env = os.environ.get(DBC_ENV_VAR)
    if env:
        return Path(env).expanduser()
    pkg_root = Path(__file__).resolve().parent.parent  # .../fsae_wheelload
    candidates = [
        pkg_root.parent / "dbc" / _DBC_NAME,  # source checkout / editable install
        pkg_root / "dbc" / _DBC_NAME,  # in case a wheel ever ships it inside the package
    ]
    for cand in candidates:
        if cand.is_file():
            return cand
    raise DatabaseError(
        f"project DBC not found: looked for {', '.join(str(c) for c in candidates)}; "
        f"set {DBC_ENV_VAR}=/path/to/your.dbc or pass a path"
    )


def load_database(path: str | os.PathLike[str] | None = None, *, strict: bool = True) -> cantools.database.Database:
    """Load a DBC (default: the project DBC) as a cantools ``Database``.

    ``strict=True`` makes cantools reject overlapping or out-of-frame signals,
    which would otherwise silently decode garbage.
    """
    p = Path(path).expanduser() if path is not None else default_dbc_path()
    if not p.exists():
        raise DatabaseError(f"{p}: CAN database file not found")
    if not p.is_file():
        raise DatabaseError(f"{p}: CAN database path is not a regular file")
    try:
        db = cantools.database.load_file(str(p), strict=strict)
    except UnicodeDecodeError as exc:
        raise DatabaseError(f"{p}: not a text DBC file ({exc})") from exc
    except Exception as exc:  # cantools raises several unrelated types on bad input
        raise DatabaseError(f"{p}: cannot parse CAN database: {type(exc).__name__}: {exc}") from exc
    if not isinstance(db, cantools.database.can.Database):
        raise DatabaseError(f"{p}: not a CAN database (got {type(db).__name__})")
    if not db.messages:
        raise DatabaseError(f"{p}: CAN database defines no messages")
    return db
