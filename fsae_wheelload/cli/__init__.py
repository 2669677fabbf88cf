"""`fsae-wheelload` command line, one module per verb (cantools' ``subparsers/`` style).

Each verb module (`run`, `replay`, `demo`, `vehicle`, `lut`, `report`) has ``add_subparser(subparsers)``
that adds its parser and sets ``func`` to the function doing the verb; the work itself lives
in the library (service, replay, demo, physics.report, report), the verb only parses, calls and
prints. Every verb that prints figures has ``--json``. Exit codes: `fsae_wheelload.errors`
(0 ok, 1 run-time failure, 2 usage, 3 config / file error).
"""

from __future__ import annotations

import argparse

from .. import __version__
from . import demo, lut, replay, report, run, vehicle
from .common import guard

__all__ = ["VERBS", "build_parser", "main"]

VERBS = (run, replay, demo, vehicle, lut, report)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fsae-wheelload", description="Live per-wheel vertical load from CAN.")
    p.add_argument("--version", action="version", version=f"fsae-wheelload {__version__}")
    sub = p.add_subparsers(dest="cmd", required=True)
    for verb in VERBS:
        verb.add_subparser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return guard(f"fsae-wheelload {args.cmd}", args.func, args)
