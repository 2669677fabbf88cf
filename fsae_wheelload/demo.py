"""`fsae-wheelload demo`: a log played onto a virtual CAN bus, the live service answering.

Everything happens in one process on python-can's ``virtual`` interface: a feeder plays
the demo log at real time (``--speed`` faster), the `EstimatorService` listens on the same
channel exactly as it would on ``can0``, and a reader decodes the estimates it sends back
(plus the transducer truth in the log), prints a per-wheel table a few times a second and
plots truth vs estimate at the end.

The shipped log is ``models/fs_car/demo/autocross_demo.blf`` (from the simulator). Where
it is missing, `synthetic_messages` makes a short plausible one: a slalom with braking and
acceleration, whose damper travel is solved from the linkage statics so that the sensor
frames and the transducer loads are consistent (plus road noise on the truth).
"""

from __future__ import annotations

import os
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from .canio.database import load_database
from .canio.decode import FrameDecoder
from .canio.encode import encode_bulk
from .canio.logs import arrays_to_messages, read_log, write_messages
from .canio.signals import ChannelMap
from .estimator import Estimator
from .features import sensor_state
from .mode import EstimatorMode
from .physics.basic import BasicModel
from .physics.equilibrium import LinkageModel
from .physics.vehicle import G
from .service import EstimatorService, ServiceConfig, make_bus_factory
from .window import DPC_DIM, SensorWindow

__all__ = ["DemoResult", "demo_messages", "run_demo", "shipped_demo_log", "synthetic_messages", "write_log"]

REPO = Path(__file__).resolve().parent.parent
DEMO_LOG = REPO / "models" / "fs_car" / "demo" / "autocross_demo.blf"
DEMO_VEHICLE = REPO / "models" / "fs_car" / "vehicle.toml"

# message -> rate [Hz], phase offset [s] inside the period (distinct stamps, like a real bus)
_RATES = {"Dampers": (500, 0.0002), "ImuAccel": (500, 0.0004), "ImuGyro": (500, 0.0006),
          "Steering": (200, 0.0010), "WheelSpeeds": (200, 0.0020), "VehicleSpeed": (100, 0.0030),
          "WheelForceTransducer": (500, 0.0008)}


def shipped_demo_log() -> Path | None:
    return DEMO_LOG if DEMO_LOG.is_file() else None


def _manoeuvre(t: np.ndarray, seed: int) -> dict[str, np.ndarray]:
    """Slalom + braking/acceleration cycle; SI channel values on the time grid ``t`` (noise-free)."""
    speed = 13.0 + 4.0 * np.sin(2 * np.pi * t / 9.0) + 1.5 * np.sin(2 * np.pi * t / 3.7)
    ax = np.gradient(speed, t) if t.size > 1 else np.zeros_like(t)
    ay = 11.0 * np.sin(2 * np.pi * t / 4.5) * np.clip(speed / 13.0, 0, 1.5)
    az = G + 0.6 * np.sin(2 * np.pi * 2.1 * t)
    yaw = ay / np.maximum(speed, 1.0)
    return {"speed": speed, "accel_x": ax, "accel_y": ay, "accel_z": az, "yaw_rate": yaw,
            "roll_rate": 0.02 * np.gradient(ay, t) if t.size > 1 else 0 * t,
            "pitch_rate": -0.01 * np.gradient(ax, t) if t.size > 1 else 0 * t,
            # rack + (left) steers the wheels right on the FS car (arms behind the axle), so a
            # left turn (a_y > 0) is a negative rack; the steering-wheel angle is ISO (+ left)
            "rack": np.clip(-0.0016 * ay, -0.025, 0.025), "steer_wheel": np.clip(0.0016 * ay, -0.025, 0.025) / 0.0159}


def _solve_dampers(linkage: LinkageModel, target: np.ndarray, man: dict[str, np.ndarray], iters: int = 5
                   ) -> np.ndarray:
    """Damper travel (N,4) whose quasi-static physics Fz equals ``target`` (diagonal Newton)."""
    n = target.shape[0]
    accel = np.stack([man["accel_x"], man["accel_y"], man["accel_z"]], -1)
    x0, _ = linkage.static_state()
    x = np.tile(x0, (n, 1))
    lo, hi = linkage.lut.xd_min + 1e-4, linkage.lut.xd_max - 1e-4

    def fz(xd: np.ndarray) -> np.ndarray:
        w = _window(xd, np.zeros_like(xd), man, accel)
        return linkage.fz(sensor_state(w))

    h = 1e-4
    for _ in range(iters):
        f = fz(x)
        jac = np.empty((n, 4, 4))
        for i in range(4):  # full Jacobian: the anti-roll bar couples left and right
            xp = x.copy()
            xp[:, i] += h
            jac[:, :, i] = (fz(xp) - f) / h
        jac += np.eye(4) * 1.0  # keeps a lifted wheel's (zero) row solvable
        step = np.linalg.solve(jac, (f - target)[..., None])[..., 0]
        x = np.clip(x - np.clip(step, -0.005, 0.005), lo, hi)
    return x


def _window(x_d: np.ndarray, v_d: np.ndarray, man: dict[str, np.ndarray], accel: np.ndarray) -> SensorWindow:
    n = x_d.shape[0]
    return SensorWindow(
        t=np.zeros(n), x_d=x_d, v_d=v_d, x_a=man["rack"], steer_wheel=np.zeros(n), accel=accel,
        gyro=np.stack([man["roll_rate"], man["pitch_rate"], man["yaw_rate"]], -1), speed=man["speed"],
        wheel_speed=np.zeros((n, 4)), upright_accel=np.full((n, 4), np.nan), dpc_prev=np.zeros((n, DPC_DIM)))


def synthetic_messages(estimator: Estimator, duration: float = 30.0, *, seed: int = 0, t0: float = 0.0,
                       db: Any = None, transducer: bool = True) -> list[can.Message]:
    """A plausible FS-car log (sensor + transducer frames), sorted by timestamp."""
    db = db if db is not None else load_database()
    cmap: ChannelMap = estimator.channel_map
    rng = np.random.default_rng(seed + 1)
    lk = estimator.linkage
    basic = BasicModel(estimator.vehicle, estimator.lut, linkage=lk)
    # quasi-static solve on a 100 Hz grid, interpolated to the 500 Hz damper rate
    tc = np.arange(0.0, duration + 0.02, 0.01)
    man_c = _manoeuvre(tc, seed)
    accel_c = np.stack([man_c["accel_x"], man_c["accel_y"], man_c["accel_z"]], -1)
    xd_c = _solve_dampers(lk, basic.fz(accel_c, man_c["speed"]), man_c)
    out: list[tuple[float, int, bytes]] = []

    def grid(name: str) -> np.ndarray:
        rate, ph = _RATES[name]
        return np.arange(0.0, duration, 1.0 / rate) + ph

    def add(name: str, t: np.ndarray, values: dict[str, Any]) -> None:
        data = encode_bulk(db, name, cmap, values)
        fid = db.get_message_by_name(name).frame_id
        out.extend(zip((t + t0).tolist(), [fid] * len(t), [bytes(r) for r in data]))

    td = grid("Dampers")
    xd = np.stack([np.interp(td, tc, xd_c[:, i]) for i in range(4)], -1)
    # unsprung "road" bounce: 14 Hz-ish, shows in the dampers and in the truth
    ph = rng.uniform(0, 2 * np.pi, (3, 4))
    road = sum(a * np.sin(2 * np.pi * f * td[:, None] + ph[k])
               for k, (a, f) in enumerate(((0.0004, 2.3), (0.0002, 5.9), (0.00006, 12.7))))
    xd = np.clip(xd + road, lk.lut.xd_min + 1e-4, lk.lut.xd_max - 1e-4)
    vd = np.gradient(xd, td, axis=0)
    man_d = _manoeuvre(td, seed)
    accel_d = np.stack([man_d["accel_x"], man_d["accel_y"], man_d["accel_z"]], -1)
    truth = lk.fz(sensor_state(_window(xd, vd, man_d, accel_d)))
    truth = np.maximum(truth + 25.0 * rng.standard_normal(truth.shape), 0.0)
    add("Dampers", td, {f"damper_{c}": xd[:, i] + 2e-5 * rng.standard_normal(td.size)
                        for i, c in enumerate(("fl", "fr", "rl", "rr"))})
    for name, chans, noise in (("ImuAccel", ("accel_x", "accel_y", "accel_z"), 0.05),
                               ("ImuGyro", ("roll_rate", "pitch_rate", "yaw_rate"), 0.002),
                               ("Steering", ("rack", "steer_wheel"), 5e-5), ("VehicleSpeed", ("speed",), 0.02)):
        tt = grid(name)
        m = _manoeuvre(tt, seed)
        add(name, tt, {c: m[c] + noise * rng.standard_normal(tt.size) for c in chans})
    tw = grid("WheelSpeeds")
    sp = _manoeuvre(tw, seed)["speed"] / 0.2
    add("WheelSpeeds", tw, {f"wheel_speed_{c}": sp for c in ("fl", "fr", "rl", "rr")})
    if transducer:
        tf = grid("WheelForceTransducer")
        add("WheelForceTransducer", tf, {f"fz_true_{c}": np.interp(tf, td, truth[:, i])
                                         for i, c in enumerate(("fl", "fr", "rl", "rr"))})
    out.sort(key=lambda r: r[0])
    return [can.Message(timestamp=ts, arbitration_id=fid, is_extended_id=False, dlc=8, data=d)
            for ts, fid, d in out]


def write_log(messages: list[can.Message], path: str | os.PathLike[str]) -> Path:
    """Write frames with python-can's writer for the file's suffix (`canio.logs.write_messages`)."""
    return write_messages(messages, path)


def messages_from_log(path: str | os.PathLike[str]) -> list[can.Message]:
    """All frames of a log (read by `read_log`, so errors name the file)."""
    return arrays_to_messages(read_log(path))


def demo_messages(estimator: Estimator, log: str | os.PathLike[str] | None = None, duration: float | None = None
                  ) -> tuple[list[can.Message], str]:
    """(frames, where they came from): ``log``, else the shipped demo log, else a synthetic one
    (at most 120 s, written to a temporary BLF so it can be replayed too)."""
    import tempfile

    path = log if log is not None else shipped_demo_log()
    if path is not None:
        return messages_from_log(path), str(path)
    dur = min(duration or 30.0, 120.0)
    msgs = synthetic_messages(estimator, duration=dur)
    tmp = Path(tempfile.mkdtemp(prefix="fsae-demo-")) / "synthetic_demo.blf"
    write_log(msgs, tmp)
    return msgs, f"shipped demo log not found: a {dur:g} s synthetic FS-car log ({tmp})"


# ---------------------------------------------------------------------- reader side
@dataclass
class DemoResult:
    t: list[float] = field(default_factory=list)
    fz: list[list[float]] = field(default_factory=list)
    sigma: list[list[float]] = field(default_factory=list)
    mode: list[int] = field(default_factory=list)
    truth_t: list[float] = field(default_factory=list)
    truth: list[list[float]] = field(default_factory=list)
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


class _Reader(can.Listener):
    """Decodes what the service sends (and the transducer truth), as a dash logger would."""

    def __init__(self, db: Any) -> None:
        self.dec = FrameDecoder(db, ChannelMap.default())
        self.res = DemoResult()
        self._sigma: list[float] | None = None
        self._fz: list[float] | None = None
        self._alive: int | None = None
        self.lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        f = self.dec.decode(msg)
        if f is None:
            return
        ch = f.channels
        with self.lock:
            if f.message == "WheelLoadEstimate":
                self._fz = [ch[f"FzEst{c}"] for c in ("FL", "FR", "RL", "RR")]
            elif f.message == "WheelLoadSigma":
                self._sigma = [ch[f"FzSigma{c}"] for c in ("FL", "FR", "RL", "RR")]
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
                self.res.truth.append([ch[f"fz_true_{c}"] for c in ("fl", "fr", "rl", "rr")])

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
        for m in messages:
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
        # let the last answers arrive at the reader
        drain_until = time.monotonic() + 5.0
        while service.stats.frames_in < len(messages) and time.monotonic() < drain_until and th.is_alive():
            time.sleep(0.02)
        time.sleep(0.2)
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
