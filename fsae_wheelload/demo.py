"""`fsae-wheelload demo`: a log played onto a virtual CAN bus, the live service answering.

Everything happens in one process on python-can's ``virtual`` interface: a feeder plays
the demo log at real time (``--speed`` faster), the `EstimatorService` listens on the same
channel exactly as it would on ``can0``, and a reader decodes the estimates it sends back
(plus the transducer truth in the log), prints a per-wheel table a few times a second and
plots truth vs estimate at the end.

The shipped log is ``models/fs_car/demo/autocross_demo.blf``, written by the simulator
(``python -m tools.sim demo-log``); the runtime carries no test-data generator of its own.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from .canio.database import load_database
from .canio.decode import FrameDecoder
from .canio.logs import LogReadError, arrays_to_messages, read_log, write_messages
from .canio.signals import ChannelMap
from .estimator import Estimator
from .mode import EstimatorMode
from .service import EstimatorService, ServiceConfig, make_bus_factory

__all__ = ["DemoResult", "demo_messages", "messages_from_log", "require_demo_log", "run_demo", "shipped_demo_log", "write_log"]

REPO = Path(__file__).resolve().parent.parent
DEMO_LOG = REPO / "models" / "fs_car" / "demo" / "autocross_demo.blf"
DEMO_VEHICLE = REPO / "models" / "fs_car" / "vehicle.toml"
DEMO_LOG_COMMAND = "python -m tools.sim demo-log"  # tools/sim/generate.py demo_log


def shipped_demo_log() -> Path | None:
    return DEMO_LOG if DEMO_LOG.is_file() else None


def write_log(messages: list[can.Message], path: str | os.PathLike[str]) -> Path:
    """Write frames with python-can's writer for the file's suffix (`canio.logs.write_messages`)."""
    return write_messages(messages, path)


def messages_from_log(path: str | os.PathLike[str]) -> list[can.Message]:
    """All frames of a log (read by `read_log`, so errors name the file)."""
    return arrays_to_messages(read_log(path))


def require_demo_log() -> Path:
    """The shipped demo log; missing, an error naming the file and the command that rebuilds it."""
    path = shipped_demo_log()
    if path is None:
        raise LogReadError(f"demo log {DEMO_LOG}: not found; rebuild it with `{DEMO_LOG_COMMAND}` "
                           "(or play another log with --log PATH)")
    return path


def demo_messages(log: str | os.PathLike[str] | None = None) -> tuple[list[can.Message], str]:
    """(frames, where they came from): ``log``, else the shipped demo log (`require_demo_log`)."""
    path = log if log is not None else require_demo_log()
    return messages_from_log(path), str(path)


# ---------------------------------------------------------------------- reader side
@dataclass
class DemoResult:
    t: list[float] = field(default_factory=list)
    # per-estimate rows as tuples of floats: the cyclic collector untracks those, so 15 000 of them
    # do not lengthen every full collection while the service runs (lists would stay tracked)
    fz: list[tuple[float, ...]] = field(default_factory=list)
    sigma: list[tuple[float, ...]] = field(default_factory=list)
    mode: list[int] = field(default_factory=list)
    truth_t: list[float] = field(default_factory=list)
    truth: list[tuple[float, ...]] = field(default_factory=list)
    status_frames: int = 0
    crc_errors: int = 0
    counter_errors: int = 0
    last_stale: int = 0

    def truth_at_estimates(self) -> np.ndarray | None:
        """(N,4) transducer Fz interpolated to the estimates' times, or None without truth."""
        if not self.truth or not self.t:
            return None
        t, tt, tv = np.array(self.t), np.array(self.truth_t), np.array(self.truth)
        return np.stack([np.interp(t, tt, tv[:, i]) for i in range(4)], -1)

    def rmse(self) -> np.ndarray | None:
        """Per-corner RMSE of the received estimates vs the transducer [N] (None without truth)."""
        from .metrics import rmse

        truth = self.truth_at_estimates()
        return None if truth is None else rmse(np.array(self.fz), truth)

    def summary(self, service: EstimatorService | None = None) -> dict[str, Any]:
        """The demo's figures as one JSON-able dict (what `demo --json` prints)."""
        e = self.rmse()
        out: dict[str, Any] = {
            "estimates_received": len(self.t), "status_frames": self.status_frames,
            "crc_errors": self.crc_errors, "counter_errors": self.counter_errors,
            "rmse_n": None if e is None else {c: (None if not np.isfinite(v) else round(float(v), 2))
                                              for c, v in zip(("fl", "fr", "rl", "rr"), e)},
        }
        if service is not None:
            out["service"] = service.stats.as_dict()
        return out


_OUTPUT_MESSAGES = ("WheelLoadEstimate", "WheelLoadSigma", "EstimatorStatus")


class _Reader(can.Listener):
    """Decodes what the service sends (and the transducer truth), as a dash logger would."""

    def __init__(self, db: Any) -> None:
        self.dec = FrameDecoder(db, ChannelMap.default())
        self.res = DemoResult()
        self._sigma: tuple[float, ...] | None = None
        self._fz: tuple[float, ...] | None = None
        self._alive: int | None = None
        self.output_frames = 0  # the service's frames received (estimate, sigma, status)
        self.lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        f = self.dec.decode(msg)
        if f is None:
            return
        ch = f.channels
        with self.lock:
            if f.message in _OUTPUT_MESSAGES:
                self.output_frames += 1
            if f.message == "WheelLoadEstimate":
                self._fz = tuple(ch[f"FzEst{c}"] for c in ("FL", "FR", "RL", "RR"))
            elif f.message == "WheelLoadSigma":
                self._sigma = tuple(ch[f"FzSigma{c}"] for c in ("FL", "FR", "RL", "RR"))
            elif f.message == "EstimatorStatus":
                from .canio.encode import crc8_sae_j1850
                r = self.res
                r.status_frames += 1
                if crc8_sae_j1850(bytes(msg.data[:7])) != msg.data[7]:
                    r.crc_errors += 1
                alive = int(f.raw["AliveCounter"])
                if self._alive is not None and alive != (self._alive + 1) & 0xF:
                    r.counter_errors += 1
                self._alive = alive
                r.last_stale = int(f.raw["StaleInputs"])
                if self._fz is not None and self._sigma is not None:
                    r.t.append(f.timestamp)
                    r.fz.append(self._fz)
                    r.sigma.append(self._sigma)
                    r.mode.append(int(f.raw["Mode"]))
                self._fz = self._sigma = None
            elif f.message == "WheelForceTransducer":
                self.res.truth_t.append(f.timestamp)
                self.res.truth.append(tuple(ch[f"fz_true_{c}"] for c in ("fl", "fr", "rl", "rr")))

    def on_error(self, exc: Exception) -> None:  # keep the Notifier alive
        pass


def _table(r: DemoResult, elapsed: float, total: float, service: EstimatorService) -> str:
    with_truth = bool(r.truth)
    lines = [(f"t = {elapsed:5.1f} / {total:4.1f} s   estimates {len(r.t):6d}   "
             f"mode {EstimatorMode(r.mode[-1]).name if r.mode else '-':<16} stale bits {r.last_stale:#06x}")]
    lines.append(f"{'wheel':<6}{'Fz [N]':>9}{'sigma [N]':>11}" + (f"{'truth [N]':>11}" if with_truth else ""))
    for i, c in enumerate(("FL", "FR", "RL", "RR")):
        fz = r.fz[-1][i] if r.fz else float("nan")
        sg = r.sigma[-1][i] if r.sigma else float("nan")
        row = f"{c:<6}{fz:9.0f}{sg:11.0f}"
        if with_truth:
            row += f"{r.truth[-1][i]:11.0f}"
        lines.append(row)
    s = service.stats
    lines.append(f"frames in {s.frames_in}  rejected {s.rejected}  dropped {s.dropped}  "
                 f"inference {s.inference_us_last} us")
    return "\n".join(lines)


def _wait_while_moving(count: Callable[[], int], target: int | Callable[[], int], alive: Callable[[], bool],
                       stall_s: float = 5.0) -> bool:
    """Sleep until ``count() >= target``; give up when the count has not moved for ``stall_s`` or
    ``alive()`` is false. True when the target was reached."""
    goal = target if callable(target) else (lambda: target)
    last, moved = count(), time.monotonic()
    while count() < goal():
        if not alive() or time.monotonic() - moved > stall_s:
            return False
        time.sleep(0.02)
        now = count()
        if now != last:
            last, moved = now, time.monotonic()
    return True


def _drain(bus: can.BusABC) -> None:
    """Discard what a send-only bus has received: python-can's virtual bus queues every frame the
    others send (the service's 3 per trigger) for each bus on the channel, read or not. Unread, the
    feeder's queue held ~43 000 frames by the end of the demo, and full collections walked them all
    (52-83 ms: shed triggers, docs/runtime.md)."""
    while bus.recv(timeout=0) is not None:
        pass


def run_demo(estimator: Estimator, messages: list[can.Message], *, speed: float = 1.0, duration: float | None = None,
             plot: Path | None = None, out=sys.stdout, refresh_s: float = 0.25, channel: str | None = None,
             quiet: bool = False, deadline_s: float = 0.05) -> tuple[DemoResult, EstimatorService]:
    """Play ``messages`` onto a virtual bus, serve them live, collect and show the answers.

    ``deadline_s`` is looser than the service default (4 ms): feeder, service and reader
    share one interpreter (one GIL) here, which a logger running only the service does not.
    """
    db = load_database()
    chan = channel or f"fsae-demo-{os.getpid()}-{time.monotonic_ns()}"
    if duration is not None and messages:
        t_end = messages[0].timestamp + duration
        messages = [m for m in messages if m.timestamp <= t_end]
    # rx queues unbounded (python-can default): a slow reader must not block the feeder
    # preserve_timestamps: each output frame carries its trigger's (Dampers frame's) time, so the
    # truth comparison below is not smeared by the service's queueing delay
    service = EstimatorService(estimator, make_bus_factory("virtual", chan, preserve_timestamps=True), db=db,
                               config=ServiceConfig(stats_interval_s=0, deadline_s=deadline_s,
                                                    clock_max_rate=max(4.0, 2.0 * speed)))  # log stamps at speed
    reader_bus = can.Bus(interface="virtual", channel=chan)
    reader = _Reader(db)
    notifier = can.Notifier(reader_bus, [reader], timeout=0.1)
    feeder = can.Bus(interface="virtual", channel=chan)
    # three busy threads share the GIL here (feeder, service, reader): hand it over more often
    # than the default 5 ms so a trigger does not wait a whole switch interval
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    th = threading.Thread(target=service.run, name="estimator-service", daemon=True)
    th.start()
    while service.bus is None and th.is_alive():
        time.sleep(0.01)
    tty = hasattr(out, "isatty") and out.isatty()
    total = (messages[-1].timestamp - messages[0].timestamp) / speed if messages else 0.0
    start = time.monotonic()
    t_first = messages[0].timestamp if messages else 0.0
    next_print = start
    shown_lines = 0
    try:
        for k, m in enumerate(messages):
            if not k % 64:
                _drain(feeder)
            due = start + (m.timestamp - t_first) / speed
            now = time.monotonic()
            if due - now > 0.0005:
                time.sleep(due - now)
            feeder.send(can.Message(arbitration_id=m.arbitration_id, is_extended_id=m.is_extended_id,
                                    is_remote_frame=m.is_remote_frame, is_error_frame=m.is_error_frame,
                                    dlc=m.dlc, data=m.data))
            if not quiet and time.monotonic() >= next_print:
                next_print += refresh_s if tty else 2.0
                with reader.lock:
                    text = _table(reader.res, time.monotonic() - start, total, service)
                if tty and shown_lines:
                    out.write(f"\x1b[{shown_lines}F\x1b[J")
                out.write(text + "\n")
                out.flush()
                shown_lines = text.count("\n") + 1
        # let the service work off its queue (a loaded machine falls behind at speed > 1), then
        # let every answer it sent arrive at the reader: wait on the counts, not on a clock (a
        # give-up only when nothing moved for `stall_s`)
        _wait_while_moving(lambda: service.stats.frames_in, len(messages), th.is_alive)
        _wait_while_moving(lambda: reader.output_frames, lambda: service.stats.sent, th.is_alive)
    except KeyboardInterrupt:
        out.write("interrupted\n")
    finally:
        service.stop()
        th.join(timeout=5)
        sys.setswitchinterval(old_switch)
        notifier.stop()
        for b in (reader_bus, feeder):
            b.shutdown()
    res = reader.res
    if plot is not None and res.t:
        from .plotting import plot_estimates

        plot_estimates(plot, np.array(res.t), np.array(res.fz), np.array(res.sigma), res.truth_at_estimates(),
                       title=f"fsae-wheelload demo ({estimator.backend_name})")
    return res, service
