"""CLI faces of the runtime: `run` (live service), `replay` (logs offline), `demo`.

Registered into `cli.COMMANDS` on import (cli imports this module automatically).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import tempfile
import time
from pathlib import Path

from .cli import COMMANDS, UsageError, positive_float, positive_int
from .errors import check_output_path

log = logging.getLogger("fsae_wheelload")


def _setup_logging(verbose: bool = False) -> None:
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, stream=sys.stderr,
                            format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def _estimator_args(p: argparse.ArgumentParser, vehicle_required: bool = True) -> None:
    p.add_argument("--vehicle", type=Path, required=vehicle_required, help="models/<vehicle>/vehicle.toml")
    p.add_argument("--model", type=Path, help="ONNX model (default: damper_b_pinn.onnx beside the vehicle file)")
    p.add_argument("--physics-only", action="store_true", help="ignore any model; physics backend only")
    p.add_argument("--lut", type=Path, help="lookup table (default: hardpoints_lut.npz beside the vehicle file)")
    p.add_argument("--channels", type=Path, help="channel map TOML ([channels.<name>] tables)")


def _selfcal_args(p: argparse.ArgumentParser, state_help: str) -> None:
    p.add_argument("--no-selfcal", action="store_true", help="no damper-zero self-calibration at standstill")
    p.add_argument("--selfcal-state", type=Path, help=state_help)


def _selfcal_config(a: argparse.Namespace):
    from .calibration import SelfCalConfig

    return SelfCalConfig(enabled=not a.no_selfcal)


def _estimator(a: argparse.Namespace, *, strict_model: bool):
    """``strict_model``: an explicit --model that cannot be used is an error (replay scores
    it); the live service (`run`) falls back to physics with the reason instead."""
    from .estimator import build_estimator

    est = build_estimator(a.vehicle, lut_path=a.lut, model_path=a.model, channels_path=a.channels,
                          physics_only=a.physics_only, strict_model=strict_model)
    if est.model is None:
        print(f"model unavailable: {est.model_unavailable_reason} -> PHYSICS_FALLBACK (status bit 10)",
              file=sys.stderr)
    else:
        print(f"model backend: {est.backend_name}", file=sys.stderr)
    return est


# ----------------------------------------------------------------------------- run


def _run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--interface", default="socketcan", help="python-can interface (socketcan, pcan, virtual, remote, ...)")
    p.add_argument("--channel", default="can0", help="interface channel (can0, PCAN_USBBUS1, ws://127.0.0.1:54701/ ...)")
    p.add_argument("--bitrate", type=int, help="bit rate, for interfaces that set it (not socketcan: use ip link)")
    _estimator_args(p)
    p.add_argument("--rate", type=positive_float,
                   help="estimate at a fixed rate [Hz] instead of on every Dampers frame")
    p.add_argument("--duration", type=positive_float, help="stop after this many seconds")
    p.add_argument("--deadline-ms", type=positive_float, default=4.0,
                   help="skip (count dropped) triggers later than this")
    _selfcal_args(p, "JSON file: damper zero offsets loaded at start and saved after every standstill calibration")
    p.add_argument("-v", "--verbose", action="store_true")


def _run_run(a: argparse.Namespace) -> int:
    from .service import EstimatorService, ServiceConfig, make_bus_factory

    _setup_logging(a.verbose)
    import can

    if a.interface not in can.VALID_INTERFACES:
        raise UsageError(f"--interface: unknown python-can interface {a.interface!r}; expected one of "
                        f"{', '.join(sorted(can.VALID_INTERFACES))}")
    est = _estimator(a, strict_model=False)
    cfg = ServiceConfig(rate_hz=a.rate, deadline_s=a.deadline_ms / 1e3, selfcal=_selfcal_config(a),
                        selfcal_state_path=str(a.selfcal_state) if a.selfcal_state else None)
    svc = EstimatorService(est, make_bus_factory(a.interface, a.channel, a.bitrate), config=cfg)

    def _stop(signum, _frame):
        log.info("signal %d: stopping", signum)
        svc.stop()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    log.info("fsae-wheelload run: %s %s, backend %s, %s", a.interface, a.channel, est.backend_name,
             f"fixed rate {a.rate} Hz" if a.rate else "trigger on Dampers")
    svc.run(duration=a.duration)
    log.info("stopped: %s", svc.summary())
    print(json.dumps(svc.stats.as_dict()) if a.verbose else svc.summary())
    return 0


COMMANDS["run"] = ("live estimator service on a CAN bus", _run_args, _run_run)


# ----------------------------------------------------------------------------- replay


def _replay_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("logs", nargs="+", type=Path, help="CAN logs (.blf .asc .log .trc .csv .mf4)")
    _estimator_args(p)
    p.add_argument("--out", type=Path, required=True, help="estimates CSV")
    p.add_argument("--plot", type=Path, help="PNG of truth, estimate and +-2 sigma per wheel")
    p.add_argument("--json", action="store_true", help="metrics as one JSON object on stdout")
    p.add_argument("--batch", type=positive_int, default=20_000, help="rows per estimator call")
    _selfcal_args(p, "JSON file of `run --selfcal-state`: every log starts from these offsets (read only)")


def _replay_run(a: argparse.Namespace) -> int:
    from .replay import format_table, metrics, replay_logs, write_csv

    check_output_path(a.out, "--out")
    if a.plot is not None:
        from .plotting import plot_path

        check_output_path(plot_path(a.plot), "--plot")
    est = _estimator(a, strict_model=True)
    t0 = time.perf_counter()
    r = replay_logs(a.logs, est, batch=a.batch, selfcal=_selfcal_config(a), selfcal_state=a.selfcal_state)
    out = write_csv(r, a.out)
    m = metrics(r)
    m["wall_s"] = round(time.perf_counter() - t0, 3)
    png = None
    if a.plot is not None:
        from .plotting import plot_estimates

        png = plot_estimates(a.plot, r.t, r.estimate.fz, r.estimate.sigma, r.truth,
                             title=", ".join(p.name for p in a.logs))
    if a.json:
        print(json.dumps(m))
    else:
        print(format_table(m))
        print(f"wrote {out}" + (f" and {png}" if png else "") + f" ({m['wall_s']:.2f} s)")
    return 0


COMMANDS["replay"] = ("estimate offline from CAN logs: CSV, metrics, plot", _replay_args, _replay_run)


# ----------------------------------------------------------------------------- demo


def _demo_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--speed", type=positive_float, default=1.0, help="play N times faster than real time")
    p.add_argument("--log", type=Path, help="CAN log to play (default: the shipped FS-car demo log)")
    p.add_argument("--vehicle", type=Path, help="vehicle file (default: models/fs_car/vehicle.toml)")
    p.add_argument("--model", type=Path, help="ONNX model (default: damper_b_pinn.onnx beside the vehicle)")
    p.add_argument("--duration", type=positive_float, default=30.0, help="seconds of log to play (default 30)")
    p.add_argument("--plot", type=Path, default=Path("out/demo.png"), help="plot file (default out/demo.png)")
    p.add_argument("--no-plot", action="store_true")


def _demo_run(a: argparse.Namespace) -> int:
    from .demo import (
        DEMO_VEHICLE,
        messages_from_log,
        run_demo,
        shipped_demo_log,
        synthetic_messages,
        write_log,
    )
    from .estimator import build_estimator

    logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("fsae_wheelload.service").setLevel(logging.ERROR)  # the table shows drops
    vehicle = a.vehicle or DEMO_VEHICLE
    from .plotting import plot_path

    plot = None if a.no_plot else check_output_path(plot_path(a.plot), "--plot")
    est = build_estimator(vehicle, model_path=a.model, strict_model=True)
    if est.model is not None:
        print(f"backend: ONNX model {est.backend_name}")
    else:
        print(f"backend: physics only ({est.model_unavailable_reason})")
    log_path = a.log or shipped_demo_log()
    if log_path is not None:
        msgs = messages_from_log(log_path)
        print(f"playing {log_path} at {a.speed:g}x real time on a python-can virtual bus")
    else:
        dur = min(a.duration or 30.0, 120.0)
        msgs = synthetic_messages(est, duration=dur)
        tmp = Path(tempfile.mkdtemp(prefix="fsae-demo-")) / "synthetic_demo.blf"
        write_log(msgs, tmp)
        print(f"shipped demo log not found: generated a {dur:g} s synthetic FS-car log ({tmp}); "
              f"playing it at {a.speed:g}x real time on a python-can virtual bus")
    res, svc = run_demo(est, msgs, speed=a.speed, duration=a.duration, plot=plot)
    s = svc.stats
    print(f"done: {len(res.t)} estimates received, {res.status_frames} status frames "
          f"(CRC errors {res.crc_errors}, alive-counter gaps {res.counter_errors}); service: {svc.summary()}")
    if res.truth and res.fz:
        import numpy as np

        from .metrics import rmse

        t = np.array(res.t)
        tt, tv = np.array(res.truth_t), np.array(res.truth)
        truth = np.stack([np.interp(t, tt, tv[:, i]) for i in range(4)], -1)
        e = rmse(np.array(res.fz), truth)
        print("RMSE vs transducer [N]: " + "  ".join(f"{c} {v:.0f}" for c, v in zip(("FL", "FR", "RL", "RR"), e)))
    if plot is not None and res.t:
        print(f"wrote {plot}")
    return 0 if s.estimates > 0 else 1


COMMANDS["demo"] = ("live demo: a log on a virtual CAN bus, the service answering", _demo_args, _demo_run)
