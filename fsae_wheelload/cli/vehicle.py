"""`fsae-wheelload vehicle check`: validate a vehicle file, print its statics and geometry."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("vehicle", help="vehicle description: check", description="vehicle description: check")
    sub = p.add_subparsers(dest="vehicle_cmd", required=True)
    c = sub.add_parser("check", help="validate a vehicle file and print its statics and geometry")
    c.add_argument("vehicle", type=Path)
    c.add_argument("--lut", type=Path, help="lookup table (default: hardpoints_lut.npz beside the file)")
    c.add_argument("--json", action="store_true", help="one JSON object on stdout")
    c.set_defaults(func=do_check)


def do_check(a: argparse.Namespace) -> int:
    from ..physics.lut import default_lut_path, load_lut
    from ..physics.report import format_report, vehicle_report
    from ..physics.vehicle import load_vehicle

    v = load_vehicle(a.vehicle)
    lut_path = a.lut or default_lut_path(v)
    lut = load_lut(lut_path, v) if (a.lut or lut_path.is_file()) else None
    rep = vehicle_report(v, lut)
    print(json.dumps(rep) if a.json else format_report(rep))
    return 0
