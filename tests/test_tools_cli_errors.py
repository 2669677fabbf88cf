"""Issue 11: the tools/ command lines reject bad values before working and report user errors as
one line with the documented exit code (2 usage, 3 file/config), never a traceback."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from fsae_wheelload.errors import ExitCode

REPO = Path(__file__).resolve().parents[1]


def test_sim_generate_rejects_dropout_prob_before_simulating(tmp_path, monkeypatch, capsys):
    import tools.sim.__main__ as sim_main
    from tools.sim import generate

    def boom(*a, **k):
        raise AssertionError("simulated before checking the options")

    monkeypatch.setattr(generate, "simulate", boom)
    for opt in (["--dropout-prob", "5"], ["--stuck-prob", "-0.1"], ["--wft-noise", "-1"], ["--rate", "500"],
                ["--duration", "-2"], ["--damper-offset-mm", "1,2,3"]):
        with pytest.raises(SystemExit) as ei:
            sim_main.main(["generate", *opt, "--out", str(tmp_path / "x")])
        assert ei.value.code == ExitCode.USAGE
        assert opt[0] in capsys.readouterr().err


def test_sim_generate_bad_vehicle_is_one_line(tmp_path, monkeypatch, capsys):
    import tools.sim.__main__ as sim_main
    from tools.sim import generate

    monkeypatch.setattr(generate, "simulate", lambda *a, **k: (_ for _ in ()).throw(AssertionError("simulated")))
    rc = sim_main.main(["generate", "--vehicle", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "x")])
    assert rc == ExitCode.CONFIG
    err = capsys.readouterr().err
    assert "nope.toml" in err and "Traceback" not in err and err.count("\n") == 1


def test_sim_report_missing_dataset_is_one_line(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-m", "tools.sim", "report", str(tmp_path / "nope")], capture_output=True,
                       text=True, check=False, env=env, cwd=tmp_path, timeout=120)
    assert r.returncode == ExitCode.CONFIG, r.stderr
    assert "Traceback" not in r.stderr and "nope" in r.stderr


@pytest.mark.slow  # ~20 s of torch import in a subprocess; test_train_data covers the same in-process
def test_train_nonexistent_data_as_a_user_runs_it(tmp_path):
    pytest.importorskip("torch")
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-m", "tools.train", "--data", "/nonexistent", "--vehicle",
                        str(REPO / "models" / "fs_car" / "vehicle.toml"), "--out", str(tmp_path / "m.onnx")],
                       capture_output=True, text=True, check=False, env=env, cwd=tmp_path, timeout=300)
    assert r.returncode == ExitCode.CONFIG, r.stderr
    assert "Traceback" not in r.stderr and "/nonexistent" in r.stderr and r.stderr.count("\n") == 1


@pytest.mark.parametrize("mod,args", [("tools.bench.bench_lut", ["--vehicle", "/nonexistent.toml"])])
def test_bench_user_error_is_one_line(tmp_path, mod, args):
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-m", mod, *args], capture_output=True, text=True, check=False, env=env,
                       cwd=tmp_path, timeout=300)
    assert r.returncode == ExitCode.CONFIG, r.stderr
    assert "Traceback" not in r.stderr and "nonexistent" in r.stderr


def test_sim_dataset_unknown_vehicle_is_a_usage_error(tmp_path, monkeypatch, capsys):
    import tools.sim.__main__ as sim_main
    from tools.sim import generate

    monkeypatch.setattr(generate, "build_dataset", lambda *a, **k: (_ for _ in ()).throw(AssertionError("built")))
    rc = sim_main.main(["dataset", "--vehicles", "fs_car,nope", "--out", str(tmp_path / "ds")])
    assert rc == ExitCode.USAGE
    err = capsys.readouterr().err
    assert "'nope'" in err and "fs_car" in err and "Traceback" not in err
    assert not (tmp_path / "ds").exists()


def test_fresh_check_compare_rejects_bad_thresholds_before_working(capsys):
    from tools.bench import fresh_check

    for bad in ("0,1", "a,b,c", "1,0,5"):
        with pytest.raises(SystemExit) as ei:
            fresh_check.main(["--models", "nope.pt", "--compare", bad])
        assert ei.value.code == ExitCode.USAGE
        assert "--compare" in capsys.readouterr().err
    assert fresh_check._thresholds("0,1,inf") == (0.0, 1.0, float("inf"))
