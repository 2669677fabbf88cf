"""Demo: a log on a virtual bus, the service answering in the same process; the CLI face."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from conftest import REPO

from fsae_wheelload.cli import main
from fsae_wheelload.demo import run_demo
from fsae_wheelload.onnx_model import read_metadata


def test_run_demo_collects_live_estimates(rt_estimator, rt_messages, tmp_path):
    import io

    buf = io.StringIO()
    png = tmp_path / "demo.png"
    # no deadline to speak of (30 s): this checks what the demo collects, not how fast a shared CI
    # machine is (at the demo's 50 ms a loaded 2-core runner shed all but ~190 of the 1000 triggers
    # once, and at 2 s it still could): every trigger is answered
    res, svc = run_demo(rt_estimator, rt_messages, speed=2.0, duration=2.0, plot=png, out=buf, refresh_s=0.1,
                        deadline_s=30.0)
    sent = sum(m.timestamp <= rt_messages[0].timestamp + 2.0 for m in rt_messages)
    n_trig = sum(m.timestamp <= rt_messages[0].timestamp + 2.0 and m.arbitration_id == 256 for m in rt_messages)
    assert svc.stats.dropped == 0 and svc.stats.estimates == svc.stats.triggers == n_trig
    assert len(res.t) > 200 and res.crc_errors == 0 and res.counter_errors == 0
    # every frame fed is accounted for: the demo waits for the service to work off its queue,
    # and every estimate the service sent reached the reader (the demo waits on those counts)
    assert svc.stats.frames_in == svc.stats.decoded + svc.stats.rejected == sent
    assert svc.stats.send_errors == 0 and len(res.t) == svc.stats.estimates
    assert res.truth and "FL" in buf.getvalue()
    fz = np.array(res.fz)
    assert np.isfinite(fz[10:]).all()
    assert png.stat().st_size > 10_000
    # the collected rows are tuples of floats, which the cyclic collector untracks: they do not
    # lengthen the full collections that stall every thread of the demo (docs/runtime.md)
    import gc

    gc.collect()
    assert not any(gc.is_tracked(r) for r in (res.fz[-1], res.sigma[-1], res.truth[-1]))


def test_a_send_only_virtual_bus_is_drained():
    """python-can's virtual bus queues every frame the other buses send for each bus on the
    channel; the demo's feeder never reads, so `_drain` empties it (unread, it held ~43 000 frames
    by the end of a demo, and each full collection walked them)."""
    import can

    from fsae_wheelload.demo import _drain

    a, b = (can.Bus(interface="virtual", channel="fsae-test-drain") for _ in range(2))
    try:
        for i in range(500):
            a.send(can.Message(arbitration_id=i, data=b"\x01"))
        assert b.recv(timeout=0) is not None
        _drain(b)
        assert b.recv(timeout=0) is None
    finally:
        a.shutdown()
        b.shutdown()


def _demo_json(args, capsys) -> tuple[dict, str]:
    assert main(["demo", "--speed", "2", "--duration", "2", "--json", *args]) == 0
    cap = capsys.readouterr()
    return json.loads(cap.out.strip().splitlines()[-1]), cap.err


def test_demo_cli_serves_the_shipped_model(tmp_path, capsys):
    """No --vehicle/--model: the shipped FS car with its shipped model, and the live answers are MODEL.
    No deadline to speak of: a loaded 2-core box shed most triggers at the demo's 50 ms (issue 11)."""
    d, err = _demo_json(["--plot", str(tmp_path / "d.png"), "--deadline-ms", "30000"], capsys)
    assert d["backend"] == "damper_b_pinn" and "backend: ONNX model damper_b_pinn" in err
    # every answer is MODEL once the model's history has filled (a loaded machine skips late triggers,
    # so count the warm-up in triggers, not in answers)
    warmup = max(json.loads(read_metadata(REPO / "models" / "fs_car" / "damper_b_pinn.onnx")["history_lags"])) + 2
    modes = d["service"]["mode_counts"]
    assert d["estimates_received"] > 0 and modes["MODEL"] > 0
    # A channel whose frames the feeder thread delivers late on a busy box is stale for a trigger or two, and
    # DEGRADED (or a held row) is the right answer then: seen as 1-4 such rows beyond the warm-up under load
    # (a fresh clone's first run, three jobs on 2 cores). More than 1 % of the triggers would be a fault.
    n = sum(modes.values())
    assert n - modes["MODEL"] <= warmup + max(3, n // 100), modes
    # the live answers come from the fused per-trigger graph (issue 10 item 1), the warm-up aside
    assert d["fused"] is not None and d["fused_rows"] >= modes["MODEL"], d
    assert d["plot"] == str(tmp_path / "d.png") and (tmp_path / "d.png").is_file()


def test_demo_cli_without_a_model_says_physics_only(tmp_path, capsys):
    """A vehicle directory without a model: the demo says so and no answer claims MODEL."""
    for f in ("vehicle.toml", "hardpoints_lut.npz", "physics_band.json"):
        shutil.copy(REPO / "models" / "fs_car" / f, tmp_path / f)
    d, err = _demo_json(["--vehicle", str(tmp_path / "vehicle.toml"), "--no-plot"], capsys)
    assert "backend: physics only" in err and d["backend"] != "damper_b_pinn"
    modes = d["service"]["mode_counts"]
    assert d["estimates_received"] > 0 and modes["MODEL"] == 0
    assert sum(modes.values()) - modes["PHYSICS_FALLBACK"] <= 2, modes  # DEGRADED only before the first data


def test_missing_demo_log_names_the_file_and_the_command_that_rebuilds_it(tmp_path, monkeypatch, capsys):
    """The runtime has no synthetic fallback: a missing shipped log is a config error (exit 3)."""
    import fsae_wheelload.demo as D
    from tools.sim.__main__ import main as sim_main

    gone = tmp_path / "autocross_demo.blf"
    monkeypatch.setattr(D, "DEMO_LOG", gone)
    assert main(["demo", "--no-plot", "--duration", "1"]) == 3
    err = capsys.readouterr().err
    assert str(gone) in err and D.DEMO_LOG_COMMAND in err
    with pytest.raises(SystemExit) as e:  # the command named exists
        sim_main(D.DEMO_LOG_COMMAND.split()[3:] + ["--help"])
    assert e.value.code == 0


def test_python_dash_m_cli_has_the_plugin_commands():
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-m", "fsae_wheelload.cli", "--help"], capture_output=True, text=True, check=False,
                       env=env, cwd=root, timeout=60)
    assert r.returncode == 0 and "demo" in r.stdout and "replay" in r.stdout, r.stdout + r.stderr
