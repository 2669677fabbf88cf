"""Exit codes and the user-facing error classes shared by every command line of the project.

One code per class of failure (README "Exit codes" is the same table; a test keeps them equal):

====  ==========  ==================================================================
code  name        meaning
====  ==========  ==================================================================
0     OK          the command did what it was asked
1     FAILURE     it ran but failed at run time (no estimate produced, a validation or
                  dataset check that fails, an unexpected internal error: that one
                  prints a traceback, please report it)
2     USAGE       bad command line: unknown option, a value out of its range
                  (argparse's own code; the message shows the usage)
3     CONFIG      a file or path the user named cannot be used: vehicle file, lookup
                  table, channel map, CAN database, model, log, training data, an
                  output path (one line naming the file, the key and what was expected)
4     PARTIAL     a batch over many inputs (a season replay) finished, but some of the
                  inputs failed: their rows say why, the others' results are written
====  ==========  ==================================================================
"""

from __future__ import annotations

import os
from enum import IntEnum
from pathlib import Path

__all__ = ["ConfigError", "ExitCode", "OutputPathError", "check_output_path"]


class ExitCode(IntEnum):
    OK = 0
    FAILURE = 1
    USAGE = 2
    CONFIG = 3
    PARTIAL = 4


class ConfigError(ValueError):
    """A file, path or setting the user gave cannot be used; printed as one line, exit 3."""


class OutputPathError(ConfigError):
    """An output path that cannot be written (a directory, or under a file)."""


def check_output_path(path: str | os.PathLike[str], what: str = "--out") -> Path:
    """Refuse, before any work, an output path that is a directory or lies under a file.

    Missing parent folders are fine (they are created when writing). Returns the path.
    """
    p = Path(path)
    if p.is_dir():
        raise OutputPathError(f"{what} {p}: is a directory; expected a file name")
    for parent in p.parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputPathError(f"{what} {p}: {parent} is a file, not a folder")
            if not os.access(parent, os.W_OK):
                raise OutputPathError(f"{what} {p}: folder {parent} is not writable")
            break
    return p
