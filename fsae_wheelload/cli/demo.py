"""`fsae-wheelload demo`: a log on a virtual CAN bus, the live service answering (the work: `demo`)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from ..errors import ExitCode
from .common import positive_float


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("demo", help="live demo: a log on a virtual CAN bus, the service answering",
                              description="live demo: a log on a virtual CAN bus, the service answering")
    p.add_argument("--speed", type=positive_float, default=1.0, help="play N times faster than real time")
    p.add_argument("--log", type=Path, help="CAN log to play (default: the shipped FS-car demo log)")
    p.add_argument("--vehicle", type=Path, help="vehicle file (default: models/fs_car/vehicle.toml)")
    p.add_argument("--model", type=Path, help="ONNX model (default: damper_b_pinn.onnx beside the vehicle)")
    p.add_argument("--duration", type=positive_float, default=30.0, help="seconds of log to play (default 30)")
    p.add_argument("--plot", type=Path, default=Path("out/demo.png"), help="plot file (default out/demo.png)")
    p.add_argument("--no-plot", action="store_true")
    p.add_argument("--deadline-ms", type=positive_float, default=50.0,
                   help="a trigger older than this when its turn comes is shed (status only); default 50 ms: "
                        "feeder, service and reader share one process here")
    p.add_argument("--json", action="store_true",
                   help="no live table; the figures (estimates, RMSE, service counters) as one JSON object")
    p.set_defaults(func=do_demo)


def do_demo(a: argparse.Namespace) -> int:
    from ..demo import DEMO_VEHICLE, demo_messages, run_demo
    from ..errors import check_output_path
    from ..estimator import build_estimator
    from ..plotting import plot_path

    logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("fsae_wheelload.service").setLevel(logging.ERROR)  # the table shows drops
    say = (lambda s: print(s, file=sys.stderr)) if a.json else print
    plot = None if a.no_plot else check_output_path(plot_path(a.plot), "--plot")
    est = build_estimator(a.vehicle or DEMO_VEHICLE, model_path=a.model, strict_model=True)
    say(f"backend: ONNX model {est.backend_name}" if est.model is not None
        else f"backend: physics only ({est.model_unavailable_reason})")
    msgs, source = demo_messages(a.log)
    say(f"playing {source} at {a.speed:g}x real time on a python-can virtual bus")
    res, svc = run_demo(est, msgs, speed=a.speed, duration=a.duration, plot=plot, quiet=a.json,
                        deadline_s=a.deadline_ms / 1e3)
    summary = res.summary(svc)
    summary["backend"] = est.backend_name
    # how many answers the fused per-trigger graph gave (the rest: the reference path, by the rule)
    summary["fused_rows"] = est.fused_rows
    summary["fused"] = str(est.fused.path) if est.fused is not None else None
    summary["plot"] = str(plot) if plot is not None and res.t else None
    if a.json:
        print(json.dumps(summary))
    else:
        print(f"done: {len(res.t)} estimates received, {res.status_frames} status frames "
              f"(CRC errors {res.crc_errors}, alive-counter gaps {res.counter_errors}); service: {svc.summary()}")
        if est.model is not None:
            print(f"fused per-trigger graph: {est.fused_rows} of {svc.stats.estimates} estimates"
                  if est.fused is not None else f"fused per-trigger graph not used: {est.fused_reason}")
        if summary["rmse_n"] is not None:
            print("RMSE vs transducer [N]: " + "  ".join(
                f"{c.upper()} {'n/a' if v is None else format(v, '.0f')}" for c, v in summary["rmse_n"].items()))
        if summary["plot"]:
            print(f"wrote {summary['plot']}")
    return int(ExitCode.OK if svc.stats.estimates > 0 else ExitCode.FAILURE)
