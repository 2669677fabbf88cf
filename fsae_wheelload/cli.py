"""`fsae-wheelload` command line: thin faces over the package (cantools-style).

Sub-commands register themselves in COMMANDS; each is (help, add_arguments, run) and
returns a process exit code (`errors.ExitCode`). Errors a user can fix (bad file,
mismatched table) print one clear line and exit 3, never a traceback; a bad option is
argparse's usage error, exit 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path

from . import __version__
from .errors import ConfigError, ExitCode

Command = tuple[str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]
COMMANDS: dict[str, Command] = {}


class UserError(ConfigError):
    """A problem with the user's input files or paths; printed as one line, exit code 3."""


class UsageError(Exception):
    """A bad option value found after parsing; printed as one line, exit code 2 (as argparse)."""


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0 (a bad value is a usage error, exit 2)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (v > 0 and v != float("inf")):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return v


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return v


# ----------------------------------------------------------------------------- lut


def _lut_args(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="lut_cmd", required=True)
    b = sub.add_parser("build", help="precompute the hard-point lookup table of a vehicle")
    b.add_argument("vehicle", type=Path, help="models/<vehicle>/vehicle.toml")
    b.add_argument("-o", "--out", type=Path, help="output .npz (default: beside the vehicle file)")
    b.add_argument("--n-xd", type=positive_int, default=61, help="grid nodes along damper travel")
    b.add_argument("--n-xa", type=positive_int, default=41, help="grid nodes along rack travel")
    c = sub.add_parser("check", help="accuracy of a table against the exact linkage closure")
    c.add_argument("vehicle", type=Path)
    c.add_argument("lut", type=Path, nargs="?")
    c.add_argument("--json", action="store_true")


def _lut_run(a: argparse.Namespace) -> int:
    import time

    from .physics.lut import build_lut, default_lut_path, load_lut
    from .physics.report import lut_accuracy
    from .physics.vehicle import load_vehicle

    v = load_vehicle(a.vehicle)
    if a.lut_cmd == "build":
        t0 = time.perf_counter()
        lut = build_lut(v, n_xd=a.n_xd, n_xa=a.n_xa)
        out = lut.save(a.out or default_lut_path(v))
        print(f"wrote {out}: grid {lut.shape[0]} x_d x {lut.shape[1]} x_a nodes per corner, "
              f"vehicle hash {v.file_hash}, {time.perf_counter() - t0:.2f} s")
        return 0
    lut = load_lut(a.lut or default_lut_path(v), v)
    acc = lut_accuracy(v, lut)
    if a.json:
        print(json.dumps(acc))
    else:
        print(f"{lut.path}: max position error {acc['position_error_max_mm']:.4f} mm, "
              f"max Fz error {acc['fz_error_max_n']:.3f} N at mean Fz {acc['fz_mean_n']:.0f} N")
    return 0


COMMANDS["lut"] = ("hard-point lookup table: build | check", _lut_args, _lut_run)


# ----------------------------------------------------------------------------- vehicle


def _vehicle_args(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="vehicle_cmd", required=True)
    c = sub.add_parser("check", help="validate a vehicle file and print its statics and geometry")
    c.add_argument("vehicle", type=Path)
    c.add_argument("--lut", type=Path, help="lookup table (default: hardpoints_lut.npz beside the file)")
    c.add_argument("--json", action="store_true", help="one JSON object on stdout")


def _vehicle_run(a: argparse.Namespace) -> int:
    from .physics.lut import default_lut_path, load_lut
    from .physics.report import format_report, vehicle_report
    from .physics.vehicle import load_vehicle

    v = load_vehicle(a.vehicle)
    lut_path = a.lut or default_lut_path(v)
    lut = load_lut(lut_path, v) if (a.lut or lut_path.is_file()) else None
    rep = vehicle_report(v, lut)
    print(json.dumps(rep, indent=None if a.json else 2) if a.json else format_report(rep))
    return 0


COMMANDS["vehicle"] = ("vehicle description: check", _vehicle_args, _vehicle_run)


# ----------------------------------------------------------------------------- entry


def _load_plugins() -> None:
    """Commands living in their own modules (live service, replay, demo) register on import."""
    import importlib

    for mod in ("fsae_wheelload.commands",):
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if e.name != mod:
                raise


def build_parser() -> argparse.ArgumentParser:
    _load_plugins()
    p = argparse.ArgumentParser(prog="fsae-wheelload", description="Live per-wheel vertical load from CAN.")
    p.add_argument("--version", action="version", version=f"fsae-wheelload {__version__}")
    sub = p.add_subparsers(dest="cmd", required=True)
    for name, (help_, add_args, _) in COMMANDS.items():
        add_args(sub.add_parser(name, help=help_, description=help_))
    return p


def main(argv: list[str] | None = None) -> int:
    from .canio.database import CanIoError
    from .model import ModelError
    from .physics.kinematics import TravelError
    from .physics.lut import LutError
    from .physics.vehicle import VehicleConfigError
    from .plotting import PlotError

    args = build_parser().parse_args(argv)
    try:
        return int(COMMANDS[args.cmd][2](args))
    except (ConfigError, VehicleConfigError, LutError, TravelError, CanIoError, ModelError, PlotError,
            OSError) as e:
        print(f"fsae-wheelload {args.cmd}: error: {e}", file=sys.stderr)
        return int(ExitCode.CONFIG)
    except UsageError as e:
        print(f"fsae-wheelload {args.cmd}: error: {e}", file=sys.stderr)
        return int(ExitCode.USAGE)


if __name__ == "__main__":
    # `python -m fsae_wheelload.cli`: this file runs as __main__, but the plugin commands (run, replay,
    # demo, ...) register in the imported package module's COMMANDS, so call that module's main
    from fsae_wheelload.cli import main as _package_main  # noqa: PLW0406 - on purpose, see above

    sys.exit(_package_main())
