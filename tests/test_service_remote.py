"""Cross-process: service, feeder and reader in separate processes over python-can-remote on 127.0.0.1."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import pytest
from conftest import FS_CAR, REPO, crc8_j1850, free_port

can_remote = pytest.importorskip("can_remote", reason="python-can-remote is not installed (dev extra)")
import itertools

import can

CLI = [sys.executable, "-c", "import sys; from fsae_wheelload.cli import main; sys.exit(main())"]
FEEDER = r"""
import sys, time, can
url, path, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
bus = can.Bus(interface="remote", channel=url)
t0 = time.monotonic(); first = None
for i, m in enumerate(can.LogReader(path)):
    if i >= n:
        break
    first = m.timestamp if first is None else first
    due = t0 + (m.timestamp - first) / 4.0  # 4x real time
    d = due - time.monotonic()
    if d > 0:
        time.sleep(d)
    bus.send(can.Message(arbitration_id=m.arbitration_id, is_extended_id=False, dlc=m.dlc, data=m.data))
time.sleep(0.5)
bus.shutdown()
"""


def _wait_port(port: int, proc: subprocess.Popen, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"can_remote server exited: {proc.stderr.read()}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.1)
    raise AssertionError("can_remote server did not start listening")




def test_service_over_can_remote(rt_log, rt_db):
    port = free_port()
    chan = f"remote-{os.getpid()}"
    url = f"ws://127.0.0.1:{port}/"
    procs: list[subprocess.Popen] = []
    reader = None
    try:
        server = subprocess.Popen([sys.executable, "-m", "can_remote", "-i", "virtual", "-c", chan,
                                   "-H", "127.0.0.1", "-p", str(port), "-v"], cwd=REPO,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        procs.append(server)
        _wait_port(port, server)
        svc = subprocess.Popen(CLI + ["run", "--interface", "remote", "--channel", url, "--vehicle", str(FS_CAR),
                                      "--physics-only", "--duration", "90", "--deadline-ms", "1e6"],
                               cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(svc)
        buf = ""
        deadline = time.monotonic() + 30
        while "listening on" not in buf and time.monotonic() < deadline:
            line = svc.stderr.readline()
            if not line:
                break
            buf += line
        assert "listening on" in buf, buf
        reader = can.Bus(interface="remote", channel=url)
        n_frames = 2500  # ~0.5 s of traffic, ~500 triggers
        feeder = subprocess.Popen([sys.executable, "-c", FEEDER, url, str(rt_log), str(n_frames)], cwd=REPO,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(feeder)
        status = []  # every EstimatorStatus: one per trigger + the watchdog's (bit 0) while no Dampers flow
        n_answer = 0
        sensor = 0
        n_trig = sum(1 for i, m in enumerate(can.LogReader(str(rt_log))) if i < n_frames and m.arbitration_id == 256)
        deadline = time.monotonic() + 75  # generous: a loaded CI box; no shedding (--deadline-ms 1e6)
        while time.monotonic() < deadline and not (n_answer >= n_trig and sensor >= n_frames):
            m = reader.recv(timeout=0.5)
            if m is None:
                continue
            if m.arbitration_id == 770:
                status.append(bytes(m.data))
                n_answer += not (m.data[1] & 1)  # StaleInputs bit 0 (start bit 8): a watchdog frame
            elif m.arbitration_id < 0x300:
                sensor += 1
        assert feeder.wait(30) == 0, feeder.stderr.read()
        assert sensor == n_frames  # the reader saw the same traffic as the service
        answers = [d for d in status if not d[1] & 1]
        assert len(answers) == n_trig  # one answer per Dampers frame, across three processes
        for d in status:
            assert crc8_j1850(d[:7]) == d[7]
        alive = [d[0] >> 4 for d in status]
        gaps = sum(1 for a, b in itertools.pairwise(alive) if b != (a + 1) % 16)
        assert gaps == 0
        last = rt_db.decode_message(770, answers[-1], decode_choices=False)
        assert last["Mode"] in (1, 2)
    finally:
        if reader is not None:
            reader.shutdown()
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()


def _wait_text(path, text: str, count: int, proc: subprocess.Popen, timeout: float) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        s = path.read_text(errors="replace")
        if s.count(text) >= count:
            return s
        if proc.poll() is not None:
            raise AssertionError(f"service exited early: {s}")
        time.sleep(0.1)
    raise AssertionError(f"{text!r} x{count} not seen: {path.read_text(errors='replace')}")


def test_clean_shutdown_after_reconnect_over_can_remote(tmp_path):
    """The server goes away and comes back; the service reconnects; SIGTERM. Before the fix the
    journal got 'RemoteBus was not properly shut down' + 'Exception ignored ... OSError 107' from
    BusABC.__del__ retrying the failed shutdown of the first connection."""
    port = free_port()
    chan = f"remote-rc-{os.getpid()}"
    url = f"ws://127.0.0.1:{port}/"
    server_cmd = [sys.executable, "-m", "can_remote", "-i", "virtual", "-c", chan, "-H", "127.0.0.1", "-p", str(port)]
    err = tmp_path / "service.err"
    procs: list[subprocess.Popen] = []
    try:
        server = subprocess.Popen(server_cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        procs.append(server)
        _wait_port(port, server)
        with open(err, "w") as fh:
            svc = subprocess.Popen(CLI + ["run", "--interface", "remote", "--channel", url, "--vehicle", str(FS_CAR),
                                          "--physics-only", "--duration", "90"],
                                   cwd=REPO, stdout=subprocess.PIPE, stderr=fh, text=True)
        procs.append(svc)
        _wait_text(err, "listening on", 1, svc, 40)
        server.terminate()
        server.wait(10)
        _wait_text(err, "reconnecting", 1, svc, 20)
        server = subprocess.Popen(server_cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        procs.append(server)
        _wait_port(port, server)
        _wait_text(err, "listening on", 2, svc, 30)
        svc.terminate()
        out = svc.communicate(timeout=20)[0]
        assert svc.returncode == 0
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
    log = err.read_text(errors="replace")
    assert "Exception ignored" not in log and "not properly shut down" not in log, log
    assert "Traceback" not in log, log
    assert "reconnects 1 ok of" in out, out
