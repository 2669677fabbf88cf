"""`fsae-wheelload lut build | check`: the hard-point lookup table of a vehicle."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .common import positive_int


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("lut", help="hard-point lookup table: build | check",
                              description="hard-point lookup table: build | check")
    sub = p.add_subparsers(dest="lut_cmd", required=True)
    b = sub.add_parser("build", help="precompute the hard-point lookup table of a vehicle")
    b.add_argument("vehicle", type=Path, help="models/<vehicle>/vehicle.toml")
    b.add_argument("-o", "--out", type=Path, help="output .npz (default: beside the vehicle file)")
    b.add_argument("--n-xd", type=positive_int, default=61, help="grid nodes along damper travel")
    b.add_argument("--n-xa", type=positive_int, default=41, help="grid nodes along rack travel")
    b.add_argument("--json", action="store_true", help="one JSON object on stdout")
    b.set_defaults(func=do_build)
    c = sub.add_parser("check", help="accuracy of a table against the exact linkage closure")
    c.add_argument("vehicle", type=Path)
    c.add_argument("lut", type=Path, nargs="?")
    c.add_argument("--json", action="store_true", help="one JSON object on stdout")
    c.set_defaults(func=do_check)


def do_build(a: argparse.Namespace) -> int:
    import time

    from ..errors import check_output_path
    from ..physics.lut import build_lut, default_lut_path
    from ..physics.vehicle import load_vehicle

    v = load_vehicle(a.vehicle)
    out = check_output_path(a.out or default_lut_path(v), "--out")
    t0 = time.perf_counter()
    lut = build_lut(v, n_xd=a.n_xd, n_xa=a.n_xa)
    out = lut.save(out)
    rep = {"path": str(out), "n_xd": int(lut.shape[0]), "n_xa": int(lut.shape[1]), "vehicle_hash": v.file_hash,
           "seconds": round(time.perf_counter() - t0, 3)}
    if a.json:
        print(json.dumps(rep))
    else:
        print(f"wrote {out}: grid {rep['n_xd']} x_d x {rep['n_xa']} x_a nodes per corner, "
              f"vehicle hash {v.file_hash}, {rep['seconds']:.2f} s")
    return 0


def do_check(a: argparse.Namespace) -> int:
    from ..physics.lut import default_lut_path, load_lut
    from ..physics.report import lut_accuracy
    from ..physics.vehicle import load_vehicle

    v = load_vehicle(a.vehicle)
    lut = load_lut(a.lut or default_lut_path(v), v)
    acc = lut_accuracy(v, lut)
    if a.json:
        print(json.dumps(acc))
    else:
        print(f"{lut.path}: max position error {acc['position_error_max_mm']:.4f} mm, "
              f"max Fz error {acc['fz_error_max_n']:.3f} N at mean Fz {acc['fz_mean_n']:.0f} N")
    return 0
