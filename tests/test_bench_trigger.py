"""`python -m tools.bench.bench_trigger --stages`: every stage of a fused trigger is timed (no figures asserted)."""

from __future__ import annotations

import pytest
from conftest import REPO


def test_stages_times_every_stage_of_a_fused_trigger(capsys, monkeypatch):
    pytest.importorskip("onnxruntime")
    from tools.bench import bench_trigger

    monkeypatch.chdir(REPO)
    assert bench_trigger.main(["--stages", "--frames", "3000"]) == 0
    out = capsys.readouterr().out
    for _, _, label in bench_trigger.STAGES:
        line = next((ln for ln in out.splitlines() if ln.strip().startswith(label.strip())), None)
        assert line is not None and "p50" in line, label
    assert "trigger frame, all of handle" in out
