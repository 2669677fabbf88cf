"""Issue 11 "structure": one module per verb, each adding its own subparser; `--json` on every
verb that prints figures; the entry points (`fsae-wheelload`, `python -m fsae_wheelload.cli`)."""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
import tomllib

import pytest
from conftest import FS_CAR, REPO

from fsae_wheelload.cli import VERBS, build_parser, main


def test_one_module_per_verb_each_adds_its_subparser():
    names = {v.__name__.rsplit(".", 1)[1] for v in VERBS}
    assert names == {"run", "replay", "demo", "vehicle", "lut", "report"}
    sub = build_parser()._subparsers._group_actions[0]
    assert set(sub.choices) == names
    for v in VERBS:
        assert callable(v.add_subparser)
        assert sub.choices[v.__name__.rsplit(".", 1)[1]].get_default("func") is not None or v.__name__.endswith(
            ("vehicle", "lut"))  # verbs with sub-verbs set func on those
    assert not (REPO / "fsae_wheelload" / "commands.py").exists()


@pytest.mark.parametrize("verb", ["run", "replay", "demo", "vehicle", "lut", "report"])
def test_each_verb_module_imports_on_its_own(verb):
    """No import cycle: a verb module imports in a fresh interpreter without the others first."""
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", f"import fsae_wheelload.cli.{verb} as m; assert m.add_subparser"],
                       capture_output=True, text=True, check=False, env=env, cwd=REPO, timeout=60)
    assert r.returncode == 0, r.stderr


def test_entry_point_is_the_package_main():
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    mod, func = scripts["fsae-wheelload"].split(":")
    assert getattr(importlib.import_module(mod), func) is main


def test_python_dash_m_runs_a_verb(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-m", "fsae_wheelload.cli", "vehicle", "check", str(FS_CAR), "--json"],
                       capture_output=True, text=True, check=False, env=env, cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["total_mass_kg"] == 280.0


def test_run_json_is_its_own_flag_not_verbose(capsys):
    assert main(["run", "--interface", "virtual", "--channel", "fsae-json-test", "--vehicle", str(FS_CAR),
                 "--physics-only", "--duration", "0.3", "--json"]) == 0
    stats = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert "frames_in" in stats and "estimates" in stats


def test_lut_build_json(tmp_path, capsys):
    veh = tmp_path / "vehicle.toml"
    veh.write_text(FS_CAR.read_text())
    assert main(["lut", "build", str(veh), "-o", str(tmp_path / "t.npz"), "--n-xd", "9", "--n-xa", "5",
                 "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["n_xd"] == 9 and rep["n_xa"] == 5 and rep["path"] == str(tmp_path / "t.npz")


def test_demo_json_figures_come_from_the_library(rt_log, tmp_path, capsys):
    assert main(["demo", "--log", str(rt_log), "--speed", "4", "--duration", "2", "--no-plot", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["estimates_received"] > 0 and set(rep["rmse_n"]) == {"fl", "fr", "rl", "rr"}
    assert rep["service"]["estimates"] > 0


def test_demo_result_rmse_by_hand():
    import numpy as np

    from fsae_wheelload.demo import DemoResult

    r = DemoResult(t=[0.0, 1.0], fz=[[1.0, 0, 0, 0], [3.0, 0, 0, 0]], truth_t=[0.0, 2.0],
                   truth=[[0.0, 0, 0, 0], [2.0, 0, 0, 0]])
    np.testing.assert_allclose(r.truth_at_estimates()[:, 0], [0.0, 1.0])
    np.testing.assert_allclose(r.rmse(), [np.sqrt((1 + 4) / 2), 0, 0, 0])
    assert DemoResult().rmse() is None and DemoResult().summary()["rmse_n"] is None
