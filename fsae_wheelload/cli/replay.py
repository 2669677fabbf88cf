"""`fsae-wheelload replay`: estimate offline from CAN logs -> CSV, metrics, plot (the work: `replay`).

``--out FILE.csv``: every log into one CSV, in this process. ``--out RESULTS/`` (a folder: an
existing one, or a name without ``.csv``): a season, one engine task per log (`season`, dask
only imported then). Logs may be files, folders or quoted globs (``'logs/**/*.blf'``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from ..engine import add_engine_args
from .common import (
    UsageError,
    add_estimator_args,
    add_selfcal_args,
    build_estimator_from_args,
    positive_int,
    selfcal_config,
)


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("replay", help="estimate offline from CAN logs: CSV, metrics, plot",
                              description="estimate offline from CAN logs: CSV, metrics, plot")
    p.add_argument("logs", nargs="+", help="CAN logs (.blf .asc .log .trc .csv .mf4), folders (searched "
                   "recursively) or quoted globs ('logs/**/*.blf')")
    add_estimator_args(p)
    p.add_argument("--out", type=Path, required=True,
                   help="estimates CSV (FILE.csv: all logs in one file), or a results folder (a season: "
                        "per-log CSV and metrics, summary.csv, pooled metrics; see docs/season.md)")
    p.add_argument("--plot", type=Path, help="PNG of truth, estimate and +-2 sigma per wheel")
    p.add_argument("--json", action="store_true", help="metrics as one JSON object on stdout")
    p.add_argument("--batch", type=positive_int, default=4096,  # replay.DEFAULT_BATCH (tests/test_replay.py)
                   help="rows per estimator call (default 4096)")
    add_selfcal_args(p, "JSON file of `run --selfcal-state`: every log starts from these offsets (read only)")
    add_engine_args(p)
    p.set_defaults(func=do_replay)


def is_results_dir(out: Path) -> bool:
    """``--out`` names a season's results folder: an existing folder, or no ``.csv`` suffix."""
    return out.is_dir() or out.suffix.lower() != ".csv"


def do_replay(a: argparse.Namespace) -> int:
    from ..errors import check_output_path
    from ..plotting import plot_path
    from ..replay import format_table, metrics, replay_logs, write_csv
    from ..season import expand_logs

    if is_results_dir(a.out):
        return do_season(a)
    a.logs = expand_logs(a.logs)
    check_output_path(a.out, "--out")
    if a.plot is not None:
        check_output_path(plot_path(a.plot), "--plot")
    est = build_estimator_from_args(a, strict_model=True)
    t0 = time.perf_counter()
    r = replay_logs(a.logs, est, batch=a.batch, selfcal=selfcal_config(a), selfcal_state=a.selfcal_state,
                    pot_noise=not a.no_pot_noise)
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


def do_season(a: argparse.Namespace) -> int:
    """A results folder: one engine task per log; exit 0 all ok, 4 (PARTIAL) some failed, 1 all failed."""
    import os
    import sys

    from ..engine import engine_config_from_args
    from ..errors import ExitCode, OutputPathError
    from ..season import ReplayConfig, expand_logs, replay_season

    if a.plot is not None:
        raise UsageError("--plot: one PNG for many logs is not drawn with a results folder as --out "
                         "(`fsae-wheelload report` plots each log)")
    if a.out.exists() and not a.out.is_dir():
        raise OutputPathError(f"--out {a.out}: is a file; expected a results folder (or FILE.csv)")
    for parent in a.out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputPathError(f"--out {a.out}: {parent} is a file, not a folder")
            break
    try:
        engine = engine_config_from_args(a)
    except ValueError as e:
        raise UsageError(str(e)) from None
    logs = expand_logs(a.logs, exclude=a.out)
    est = build_estimator_from_args(a, strict_model=True)  # checks the files here, before any task starts
    model_path, car = getattr(est.model, "path", None), est.vehicle.name
    ab = (lambda p: None if p is None else os.path.abspath(p))
    config = ReplayConfig(vehicle=ab(a.vehicle), model=ab(a.model), physics_only=a.physics_only, lut=ab(a.lut),
                          channels=ab(a.channels), batch=a.batch, selfcal=not a.no_selfcal,
                          selfcal_state=ab(a.selfcal_state), pot_noise=not a.no_pot_noise)
    del est
    print(f"replay: {len(logs)} log(s) on {engine.describe()} -> {a.out}", file=sys.stderr)
    res = replay_season(logs, a.out, config, engine, car=car, model_path=model_path)
    for log, err in res.errors.items():
        print(f"fsae-wheelload replay: FAILED {log}: {err}", file=sys.stderr)
    if a.json:
        print((a.out / "summary.json").read_text(), end="")
    else:
        if res.pooled is not None:
            from ..replay import format_table

            print(format_table(res.pooled))
        n_ok = len(res.rows) - len(res.failed)
        print(f"wrote {a.out}/ ({n_ok} of {len(res.rows)} log(s) ok, {res.wall_s:.2f} s)")
    if not res.failed:
        return int(ExitCode.OK)
    return int(ExitCode.PARTIAL if res.pooled is not None else ExitCode.FAILURE)

