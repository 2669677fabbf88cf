"""`fsae-wheelload report`: one self-contained HTML page from a season replay's results folder
(the work: `fsae_wheelload.report`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .common import positive_int


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("report", help="HTML report of a results folder (replay --out DIR)",
                              description="one self-contained HTML file (figures embedded, no server, no "
                                          "internet) from the results folder of `fsae-wheelload replay LOGS "
                                          "--out DIR`: season summary table, then per log Fz with +-2 sigma "
                                          "and truth, mode / status-bit timeline, coverage, error vs speed "
                                          "and lateral acceleration")
    p.add_argument("results", type=Path, help="results folder (summary.csv, logs/<log_id>/estimates.csv)")
    p.add_argument("-o", "--out", type=Path, help="HTML file to write (default RESULTS/report.html)")
    p.add_argument("--max-points", type=positive_int, default=5000,
                   help="samples per trace in the Fz figure (longer logs are decimated, and say so)")
    p.add_argument("--json", action="store_true", help="what was written, as one JSON object on stdout")
    p.set_defaults(func=do_report)


def do_report(a: argparse.Namespace) -> int:
    from ..errors import check_output_path
    from ..report import write_report

    if a.out is not None:
        check_output_path(a.out, "--out")
    r = write_report(a.results, a.out, max_points=a.max_points)
    if a.json:
        print(json.dumps(r.as_dict()))
    else:
        n_fig = sum(len(v) for v in r.figures.values())
        print(f"wrote {r.path} ({r.bytes / 1e6:.1f} MB): {r.logs} outing(s), {r.failed} failed, {n_fig} figures")
    return 0
