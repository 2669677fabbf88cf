"""`fsae-wheelload replay`: estimate offline from CAN logs -> CSV, metrics, plot (the work: `replay`)."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from .common import (
    add_estimator_args,
    add_selfcal_args,
    build_estimator_from_args,
    positive_int,
    selfcal_config,
)


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("replay", help="estimate offline from CAN logs: CSV, metrics, plot",
                              description="estimate offline from CAN logs: CSV, metrics, plot")
    p.add_argument("logs", nargs="+", type=Path, help="CAN logs (.blf .asc .log .trc .csv .mf4)")
    add_estimator_args(p)
    p.add_argument("--out", type=Path, required=True, help="estimates CSV")
    p.add_argument("--plot", type=Path, help="PNG of truth, estimate and +-2 sigma per wheel")
    p.add_argument("--json", action="store_true", help="metrics as one JSON object on stdout")
    p.add_argument("--batch", type=positive_int, default=20_000, help="rows per estimator call")
    add_selfcal_args(p, "JSON file of `run --selfcal-state`: every log starts from these offsets (read only)")
    p.set_defaults(func=do_replay)


def do_replay(a: argparse.Namespace) -> int:
    from ..errors import check_output_path
    from ..plotting import plot_path
    from ..replay import format_table, metrics, replay_logs, write_csv

    check_output_path(a.out, "--out")
    if a.plot is not None:
        check_output_path(plot_path(a.plot), "--plot")
    est = build_estimator_from_args(a, strict_model=True)
    t0 = time.perf_counter()
    r = replay_logs(a.logs, est, batch=a.batch, selfcal=selfcal_config(a), selfcal_state=a.selfcal_state)
    out = write_csv(r, a.out)
    m = metrics(r)
    m["wall_s"] = round(time.perf_counter() - t0, 3)
    png = None
    if a.plot is not None:
        from ..plotting import plot_estimates

        png = plot_estimates(a.plot, r.t, r.estimate.fz, r.estimate.sigma, r.truth,
                             title=", ".join(p.name for p in a.logs))
    if a.json:
        print(json.dumps(m))
    else:
        print(format_table(m))
        print(f"wrote {out}" + (f" and {png}" if png else "") + f" ({m['wall_s']:.2f} s)")
    return 0
