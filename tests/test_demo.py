"""Demo: a log on a virtual bus, the service answering in the same process; the CLI face."""

from __future__ import annotations

import numpy as np

from fsae_wheelload.cli import main
from fsae_wheelload.demo import run_demo


def test_run_demo_collects_live_estimates(rt_estimator, rt_messages, tmp_path):
    import io

    buf = io.StringIO()
    png = tmp_path / "demo.png"
    # a loose deadline: this checks what the demo collects, not how fast a shared CI machine is
    # (at the demo's 50 ms a loaded 2-core runner shed all but ~190 of the 1000 triggers once)
    res, svc = run_demo(rt_estimator, rt_messages, speed=2.0, duration=2.0, plot=png, out=buf, refresh_s=0.1,
                        deadline_s=2.0)
    sent = sum(m.timestamp <= rt_messages[0].timestamp + 2.0 for m in rt_messages)
    assert len(res.t) > 200 and res.crc_errors == 0 and res.counter_errors == 0
    # every frame fed is accounted for: the demo waits for the service to work off its queue
    assert svc.stats.frames_in == svc.stats.decoded + svc.stats.rejected == sent
    assert res.truth and "FL" in buf.getvalue()
    fz = np.array(res.fz)
    assert np.isfinite(fz[10:]).all()
    assert png.stat().st_size > 10_000


def test_demo_cli_no_arguments_style(tmp_path, capsys):
    assert main(["demo", "--speed", "2", "--duration", "2", "--plot", str(tmp_path / "d.png")]) == 0
    out = capsys.readouterr().out
    assert "estimates received" in out and ("physics only" in out or "ONNX model" in out)
    assert (tmp_path / "d.png").is_file()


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
