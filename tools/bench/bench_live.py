"""Cross-process live latency: feeder, service and recorder in three processes over UDP multicast.

    python -m tools.bench.bench_live [--seconds 8] [--speeds 1 2] [--backends physics model] [--poll wait busy]

* **feeder**: plays the shipped demo log (models/fs_car/demo/autocross_demo.blf: Dampers 500 Hz
  plus its other sensor frames and the wheel-force transducer, ~3 000 frames/s) onto python-can's
  ``udp_multicast`` bus at ``--speeds`` x real time (1x: 500 Hz Dampers, 2x: 1 kHz), optionally
  with ``--background`` frames/s of unrelated IDs;
* **service**: ``python -m fsae_wheelload.cli run --interface udp_multicast`` in its own process,
  exactly as deployed (its default deadline and settings), physics-only or with the shipped model;
  ``--poll wait`` is the default receive loop (the thread sleeps in recv between frames),
  ``--poll busy`` adds ``--busy-poll`` (recv(0) in a loop: one core kept busy, its caches warm;
  the CPU column then counts the spinning too);
* **recorder**: receives everything (raw datagrams, kernel receive stamps, python-can's own
  unpacking), writes it to an .npz for this process to evaluate.

Latency = when the WheelLoadEstimate frame reached the recorder - when its Dampers frame
reached the recorder (both kernel SO_TIMESTAMPNS stamps on the recorder's socket: "on the bus"
to "on the bus"). The estimate is paired with its Dampers frame by the service's stamp of that
Dampers frame, which the output frames carry (the service stamps outputs with the trigger's
time). Shed = triggers answered by EstimatorStatus alone (the service skipped the estimate:
DroppedFrames); lost = Dampers frames with no answer at all (UDP drops at the service's socket).
CPU per trigger = the service process's CPU time (all threads, /proc/<pid>/task/*/schedstat)
over the measured window / the Dampers frames in it - everything the service does per trigger
(decode of every frame, python-can's socket and msgpack work, the estimate, the sends).
The first ``--warmup`` seconds of each run are not counted.

Multicast stays on this host: the IPv4 group 239.74.163.2 (python-can's IPv4 default; its
default is an IPv6 group) with TTL 0, so the kernel loops the datagrams back and puts none on
the wire; the benchmark prints the non-loopback interfaces' TX packet counts during each run
as the check. The service gets its port and TTL through python-can's ``CAN_CONFIG``
environment variable (no extra CLI flag).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tools.bench.machine import load_line, machine_line

GROUP = "239.74.163.2"
DEMO = "models/fs_car/demo/autocross_demo.blf"
VEHICLE = "models/fs_car/vehicle.toml"
DAMPERS, ESTIMATE, STATUS, END = 256, 768, 770, 0x7FE
PAIR_TOL_S = 200e-6  # service's stamp of a Dampers frame vs the recorder's (same datagram, same kernel)
REPO = Path(__file__).resolve().parents[2]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("", 0))
        return int(s.getsockname()[1])


def bus_config(port: int) -> dict:
    """python-can kwargs of every process: loopback-only multicast (TTL 0) on a private port."""
    return {"port": port, "hop_limit": 0}


# ------------------------------------------------------------------------------------- feeder
def feed(port: int, speed: float, seconds: float, background: float = 0.0, log: str = DEMO,
         start_s: float = 0.0, started: str | None = None) -> int:
    """Play ``seconds`` of wall time of the log at ``speed`` x real time; then the END frame. Returns frames sent.
    ``started``: a file written when the first frame goes out (the log is loaded by then)."""
    import can

    bus = can.Bus(interface="udp_multicast", channel=GROUP, **bus_config(port))
    msgs = []
    t_first = None
    for m in can.LogReader(str(REPO / log)):
        if t_first is None:
            t_first = m.timestamp
        rel = m.timestamp - t_first - start_s
        if rel < 0:
            continue
        if rel / speed >= seconds:
            break
        msgs.append((rel / speed, can.Message(arbitration_id=m.arbitration_id, is_extended_id=m.is_extended_id,
                                              dlc=m.dlc, data=bytes(m.data), is_fd=False)))
    if background > 0:  # unrelated IDs, evenly spread
        n = int(background * seconds)
        bg = [(i / background, can.Message(arbitration_id=0x400 + (i % 64), data=bytes(8), is_fd=False))
              for i in range(n)]
        msgs = sorted(msgs + bg, key=lambda x: x[0])
    sent = 0
    t0 = time.monotonic() + 0.05
    if started:
        Path(started).write_text("1")
    try:
        for due, m in msgs:
            d = t0 + due - time.monotonic()
            if d > 0:
                time.sleep(d)
            m.timestamp = time.time()
            try:
                bus.send(m)
                sent += 1
            except can.CanError:
                pass
        time.sleep(0.05)
        bus.send(can.Message(arbitration_id=END, data=bytes(8), is_fd=False))
    finally:
        bus.shutdown()
    return sent


# ------------------------------------------------------------------------------------- recorder
def record(port: int, out: str, linger_s: float = 1.0, max_s: float = 600.0) -> None:
    """Receive every datagram until ``linger_s`` after the END frame; save stamps per ID to ``out``."""
    import msgpack
    from can.interfaces.udp_multicast.bus import GeneralPurposeUdpMulticastBus

    cfg = bus_config(port)
    mc = GeneralPurposeUdpMulticastBus(GROUP, cfg["port"], cfg["hop_limit"])
    try:
        mc._socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)  # never the bottleneck
    except OSError:
        pass
    ready = Path(out + ".ready")
    ready.write_text("1")
    rows: list[tuple[float, float, int, bytes]] = []
    end_at = None
    t_stop = time.monotonic() + max_s
    try:
        while time.monotonic() < t_stop and (end_at is None or time.monotonic() < end_at):
            r = mc.recv(0.1)
            if r is None:
                continue
            data, _, t_recv = r
            d = msgpack.unpackb(data, raw=False)
            fid = int(d["arbitration_id"])
            if fid == END and end_at is None:
                end_at = time.monotonic() + linger_s
            rows.append((t_recv, float(d["timestamp"]), fid, bytes(d["data"]).ljust(8, b"\0")[:8]))
    finally:
        mc.shutdown()
    if rows:
        t_recv, t_msg, ids, data = zip(*rows, strict=True)
    else:
        t_recv, t_msg, ids, data = (), (), (), ()
    np.savez(out, t_recv=np.array(t_recv, float), t_msg=np.array(t_msg, float), ids=np.array(ids, np.int64),
             data=np.frombuffer(b"".join(data), np.uint8).reshape(-1, 8))


# ------------------------------------------------------------------------------------- service side
def _proc_cpu_s(pid: int) -> float:
    """CPU time of every thread of ``pid`` [s] (schedstat: ns; falls back to /proc/pid/stat ticks)."""
    total, ok = 0, False
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            try:
                with open(f"/proc/{pid}/task/{tid}/schedstat") as fh:
                    total += int(fh.read().split()[0])
                    ok = True
            except (OSError, ValueError, IndexError):
                pass
    except OSError:
        pass
    if ok:
        return total / 1e9
    with open(f"/proc/{pid}/stat") as fh:
        f = fh.read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def _tx_packets() -> int:
    """TX packets of every non-loopback interface (the multicast must not show up here)."""
    n = 0
    try:
        with open("/proc/net/dev") as fh:
            for line in fh.readlines()[2:]:
                name, rest = line.split(":", 1)
                if name.strip() != "lo":
                    n += int(rest.split()[9])
    except OSError:
        pass
    return n


def start_service(port: int, physics_only: bool, extra: list[str] | None = None,
                  stderr_path: str | None = None) -> subprocess.Popen:
    env = dict(os.environ)
    env["CAN_CONFIG"] = json.dumps(bus_config(port))
    env.setdefault("OMP_NUM_THREADS", "1")
    cmd = [sys.executable, "-m", "fsae_wheelload.cli", "run", "--interface", "udp_multicast", "--channel", GROUP,
           "--vehicle", str(REPO / VEHICLE)] + (["--physics-only"] if physics_only else []) + (extra or [])
    err = open(stderr_path, "w") if stderr_path else subprocess.DEVNULL  # noqa: SIM115 - closed by the child's exit
    return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=err, text=True)


def _wait_for(path: Path, proc: subprocess.Popen, what: str, timeout: float = 60.0, text: str | None = None) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and (text is None or text in path.read_text(errors="replace")):
            return
        if proc.poll() is not None:
            raise RuntimeError(f"{what} exited ({proc.returncode}) before it was ready")
        time.sleep(0.05)
    raise RuntimeError(f"{what} not ready after {timeout:.0f} s")


@dataclass
class LiveResult:
    speed: float
    backend: str
    damper_hz: float
    n_dampers: int  # in the measured window, as the recorder saw them
    n_answered: int  # ... answered by a status frame (estimated or skipped)
    n_estimated: int  # ... answered by a WheelLoadEstimate
    lat_us: np.ndarray  # Dampers -> its WheelLoadEstimate, per estimated trigger
    cpu_us_per_trigger: float
    watchdog_frames: int
    tx_packets: int  # on non-loopback interfaces during the run
    service_summary: str
    load_avg: float
    status_frames: list[bytes]  # every status frame in arrival order (for tests)
    poll: str = "wait"  # the service's receive loop: "wait" (default) or "busy" (--busy-poll)

    @property
    def shed(self) -> int:
        return self.n_answered - self.n_estimated

    @property
    def lost(self) -> int:
        return self.n_dampers - self.n_answered

    def line(self) -> str:
        lat = self.lat_us
        pct = (lambda q: f"{np.percentile(lat, q):8.0f}") if lat.size else (lambda q: "     nan")
        mx = f"{lat.max():8.0f}" if lat.size else "     nan"
        cpu = "(spins)" if self.poll == "busy" else "us/trigger"
        return (f"{self.damper_hz:6.0f} Hz  {self.backend:>14}  {self.poll:>4} poll  n={self.n_dampers:5d}  p50 {pct(50)} us  "
                f"p99 {pct(99)} us  max {mx} us  shed {self.shed:5d} ({100 * self.shed / max(self.n_dampers, 1):5.1f} %)"
                f"  lost {self.lost:4d}  CPU {self.cpu_us_per_trigger:6.0f} {cpu}  "
                f"load {self.load_avg:.2f}")


def _pair(keys: np.ndarray, ref: np.ndarray, tol: float) -> np.ndarray:
    """Index into sorted ``ref`` of the element nearest each key, -1 where none within ``tol``."""
    if ref.size == 0 or keys.size == 0:
        return np.full(keys.shape, -1)
    if ref.size == 1:
        near = np.zeros(keys.shape, int)
    else:
        j = np.clip(np.searchsorted(ref, keys), 1, ref.size - 1)
        near = np.where(np.abs(keys - ref[j - 1]) <= np.abs(keys - ref[j]), j - 1, j)
    return np.where(np.abs(keys - ref[near]) <= tol, near, -1)


def run_one(speed: float, physics_only: bool, seconds: float, warmup: float = 1.0, background: float = 0.0,
            service_args: list[str] | None = None, start_s: float = 0.0, workdir: str | None = None) -> LiveResult:
    port = free_udp_port()
    tmp = Path(workdir or tempfile.mkdtemp(prefix="bench_live_"))
    out = str(tmp / f"rec_{port}.npz")
    err = str(tmp / f"service_{port}.log")
    me = [sys.executable, "-m", "tools.bench.bench_live"]
    rec = subprocess.Popen(me + ["--role", "recorder", "--port", str(port), "--out", out], cwd=REPO)
    poll = "busy" if "--busy-poll" in (service_args or []) else "wait"
    svc = start_service(port, physics_only, service_args, err)
    procs = [rec, svc]
    try:
        _wait_for(Path(out + ".ready"), rec, "recorder")
        _wait_for(Path(err), svc, "service", text="listening on")
        time.sleep(0.3)
        backend = "physics" if physics_only else ("model" if "model backend:" in Path(err).read_text() else
                                                  "model-missing")
        tx0 = _tx_packets()
        started = out + ".feeding"
        feeder = subprocess.Popen(me + ["--role", "feeder", "--port", str(port), "--speed", str(speed),
                                        "--seconds", str(seconds), "--background", str(background),
                                        "--start", str(start_s), "--out", started], cwd=REPO)
        procs.append(feeder)
        _wait_for(Path(started), feeder, "feeder")
        time.sleep(warmup)
        t_win0, cpu0 = time.time(), _proc_cpu_s(svc.pid)
        if feeder.wait(seconds + 120) != 0:
            raise RuntimeError("feeder failed")
        t_win1, cpu1 = time.time(), _proc_cpu_s(svc.pid)
        load = os.getloadavg()[0]
        if rec.wait(60) != 0:
            raise RuntimeError("recorder failed")
        tx = _tx_packets() - tx0
        svc.send_signal(signal.SIGTERM)
        summary = svc.communicate(timeout=30)[0].strip().splitlines()
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(10)
    r = np.load(out)
    t_recv, t_msg, ids, data = r["t_recv"], r["t_msg"], r["ids"], r["data"]
    d_mask = ids == DAMPERS
    d_t = t_recv[d_mask]
    order = np.argsort(d_t)
    d_t = d_t[order]
    in_win = (d_t >= t_win0) & (d_t < t_win1 - 0.05)
    st_mask = ids == STATUS
    st_data = data[st_mask]
    watchdog = (st_data[:, 1] & 1).astype(bool)  # StaleInputs bit 0: no trigger behind it
    st_key = t_msg[st_mask][~watchdog]
    est_key, est_recv = t_msg[ids == ESTIMATE], t_recv[ids == ESTIMATE]
    ans = _pair(st_key, d_t, PAIR_TOL_S)
    est = _pair(est_key, d_t, PAIR_TOL_S)
    answered = np.zeros(d_t.size, bool)
    answered[ans[ans >= 0]] = True
    estimated = np.zeros(d_t.size, bool)
    estimated[est[est >= 0]] = True
    keep = (est >= 0) & in_win[np.maximum(est, 0)]
    lat = (est_recv[keep] - d_t[est[keep]]) * 1e6
    n = int(in_win.sum())
    return LiveResult(speed=speed, backend=backend, damper_hz=500.0 * speed, n_dampers=n,
                      n_answered=int((answered & in_win).sum()), n_estimated=int((estimated & in_win).sum()),
                      lat_us=lat, cpu_us_per_trigger=(cpu1 - cpu0) / max(n, 1) * 1e6,
                      watchdog_frames=int(watchdog.sum()), tx_packets=tx,
                      service_summary=summary[-1] if summary else "", load_avg=load,
                      status_frames=[bytes(b) for b in st_data], poll=poll)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=8.0, help="wall seconds of play per run")
    ap.add_argument("--speeds", type=float, nargs="+", default=[1.0, 2.0], help="x real time (1: 500 Hz Dampers)")
    ap.add_argument("--backends", nargs="+", default=["physics", "model"], choices=["physics", "model"])
    ap.add_argument("--poll", nargs="+", default=["wait", "busy"], choices=["wait", "busy"],
                    help="the service's receive loop: its default (wait) and/or --busy-poll (busy)")
    ap.add_argument("--background", type=float, default=0.0, help="extra unrelated frames/s")
    ap.add_argument("--warmup", type=float, default=1.0, help="seconds at the start of each run not counted")
    ap.add_argument("--service-arg", action="append", default=[], help="extra `fsae-wheelload run` argument")
    ap.add_argument("--role", choices=["main", "feeder", "recorder"], default="main", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--speed", type=float, default=1.0, help=argparse.SUPPRESS)
    ap.add_argument("--start", type=float, default=0.0, help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.role == "feeder":
        feed(a.port, a.speed, a.seconds, a.background, start_s=a.start, started=a.out)
        return
    if a.role == "recorder":
        record(a.port, a.out)
        return
    print(machine_line())
    print(f"{load_line()} at start; {a.seconds:g} s per run "
          f"({a.warmup:g} s warm-up not counted), background {a.background:g} frames/s, "
          f"udp_multicast {GROUP} TTL 0")
    args = [x for s in a.service_arg for x in re.split(r"\s+", s.strip()) if x]
    runs = [(b, s, p) for b in a.backends for s in a.speeds for p in a.poll]
    for backend, speed, poll in runs:
        extra = args + (["--busy-poll"] if poll == "busy" and "--busy-poll" not in args else [])
        r = run_one(speed, backend == "physics", a.seconds, a.warmup, a.background, extra)
        print(r.line(), flush=True)
        print(f"    service: {r.service_summary}", flush=True)
        print(f"    watchdog status frames {r.watchdog_frames}, non-loopback TX packets during the run "
              f"{r.tx_packets}", flush=True)


if __name__ == "__main__":
    from fsae_wheelload.cli.common import guard  # user errors: one line, exit 3 (README)

    sys.exit(guard("python -m tools.bench.bench_live", main))
