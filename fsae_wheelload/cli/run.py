"""`fsae-wheelload run`: the live estimator service on a CAN bus (the work: `service.EstimatorService`)."""

from __future__ import annotations

import argparse
import json
import logging
import sys

from .common import (
    UsageError,
    add_estimator_args,
    add_selfcal_args,
    build_estimator_from_args,
    positive_float,
    selfcal_config,
    setup_logging,
)

log = logging.getLogger("fsae_wheelload")


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("run", help="live estimator service on a CAN bus",
                              description="live estimator service on a CAN bus")
    p.add_argument("--interface", default="socketcan",
                   help="python-can interface (socketcan, pcan, virtual, udp_multicast, remote, ...); a remote "
                        "server must be bound to loopback: python -m can_remote -H 127.0.0.1 (its default is 0.0.0.0)")
    p.add_argument("--channel", default="can0",
                   help="interface channel (can0, PCAN_USBBUS1, ws://127.0.0.1:54701/ ...)")
    p.add_argument("--bitrate", type=int, help="bit rate, for interfaces that set it (not socketcan: use ip link)")
    add_estimator_args(p)
    p.add_argument("--rate", type=positive_float,
                   help="estimate at a fixed rate [Hz] instead of on every Dampers frame")
    p.add_argument("--duration", type=positive_float, help="stop after this many seconds")
    p.add_argument("--deadline-ms", type=positive_float, default=4.0,
                   help="skip (count dropped) triggers later than this")
    p.add_argument("--busy-poll", action="store_true",
                   help="poll the bus without sleeping (keeps one core busy and its caches warm: lower latency "
                        "on a core given to the service; docs/runtime.md)")
    add_selfcal_args(p, "JSON file: damper zero offsets loaded at start and saved after every standstill calibration")
    p.add_argument("--json", action="store_true", help="final service statistics as one JSON object on stdout")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging on stderr")
    p.set_defaults(func=do_run)


def do_run(a: argparse.Namespace) -> int:
    import signal

    import can

    from ..service import EstimatorService, ServiceConfig, make_bus_factory

    setup_logging(a.verbose)
    if a.interface not in can.VALID_INTERFACES:
        raise UsageError(f"--interface: unknown python-can interface {a.interface!r}; expected one of "
                         f"{', '.join(sorted(can.VALID_INTERFACES))}")
    est = build_estimator_from_args(a, strict_model=False)
    if est.model is None:  # the live row's path without a model (docs/runtime.md "Without a model")
        print(f"physics per-trigger graph: {est.phys_graph.path}" if est.phys_graph is not None else
              f"physics per-trigger graph not used ({est.phys_graph_reason}): the numpy reference path",
              file=sys.stderr)
    cfg = ServiceConfig(rate_hz=a.rate, deadline_s=a.deadline_ms / 1e3, busy_poll=a.busy_poll,
                        selfcal=selfcal_config(a), pot_noise=not a.no_pot_noise,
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
    print(json.dumps(svc.stats.as_dict()) if a.json else svc.summary())
    return 0
