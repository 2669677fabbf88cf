"""Demo: a log on a virtual bus, the service answering in the same process; the CLI face."""

from __future__ import annotations

import numpy as np

from fsae_wheelload.cli import main
from fsae_wheelload.demo import run_demo


def test_run_demo_collects_live_estimates(rt_estimator, rt_messages, tmp_path):
    import io

    buf = io.StringIO()
    png = tmp_path / "demo.png"
    res, svc = run_demo(rt_estimator, rt_messages, speed=2.0, duration=2.0, plot=png, out=buf, refresh_s=0.1)
    assert len(res.t) > 200 and res.crc_errors == 0 and res.counter_errors == 0
    assert svc.stats.frames_in == svc.stats.decoded + svc.stats.rejected > 4000
    assert res.truth and "FL" in buf.getvalue()
    fz = np.array(res.fz)
    assert np.isfinite(fz[10:]).all()
    assert png.stat().st_size > 10_000


def test_demo_cli_no_arguments_style(tmp_path, capsys):
    assert main(["demo", "--speed", "2", "--duration", "2", "--plot", str(tmp_path / "d.png")]) == 0
    out = capsys.readouterr().out
    assert "estimates received" in out and ("physics only" in out or "ONNX model" in out)
    assert (tmp_path / "d.png").is_file()
