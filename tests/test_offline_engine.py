"""The dataset build and the accuracy bench on the offline engine (fsae_wheelload.engine): the same
seed gives the same bytes / the same results whatever the number of workers (0: in process, 2: a
dask LocalCluster); a failing run is reported and the others go on; --jobs is a deprecated alias."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fsae_wheelload.engine import EngineConfig, add_engine_args, add_jobs_alias, engine_config_from_args

distributed = pytest.importorskip("distributed")


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_dataset_same_bytes_whatever_the_workers(tmp_path):
    """Two vehicles of the small preset (12 segments, two tasks): in process and on two workers."""
    from tools.sim import generate as gen

    builds = {}
    for w in (0, 2):
        out = tmp_path / f"w{w}"
        idx = gen.build_dataset("small", out, EngineConfig(workers=w), vehicles=["fs_car", "compact"], progress=False)
        info = json.loads((out / gen.BUILD_INFO).read_text())
        assert info["tasks"] == 2 and len(idx["segments"]) == 12
        builds[w] = _files(out)
        del builds[w][gen.BUILD_INFO]  # how the build ran (seconds, engine): the one file allowed to differ
    assert builds[0].keys() == builds[2].keys()
    assert {k for k in builds[0] if k.endswith("can.blf")} and {k for k in builds[0] if k.endswith("manifest.json")}
    differ = [k for k in builds[0] if builds[0][k] != builds[2][k]]
    assert not differ, differ
    assert "build_seconds" not in json.loads(builds[0]["index.json"])


def test_jobs_is_a_deprecated_alias_of_workers(capsys):
    p = argparse.ArgumentParser()
    add_engine_args(p)
    add_jobs_alias(p)
    assert engine_config_from_args(p.parse_args(["--jobs", "1"])).workers == 0  # the old pool ran in process
    assert engine_config_from_args(p.parse_args(["--jobs", "3"])).workers == 3
    assert "deprecated" in capsys.readouterr().err
    assert engine_config_from_args(p.parse_args([])).workers is None
    for bad in (["--jobs", "2", "--workers", "2"], ["--jobs", "0"], ["--workers", "-1"]):
        with pytest.raises(ValueError):
            engine_config_from_args(p.parse_args(bad))


# ------------------------------------------------------------------ accuracy bench
TIMING = {"seconds", "cpu_seconds", "train_seconds", "us_per_window", "started_unix", "finished_unix", "cached"}


@pytest.fixture(scope="module")
def tiny_sim(tmp_path_factory) -> Path:
    """Six 2 s segments of the FS car (`tools.sim.generate.small_dataset`)."""
    from tools.sim.generate import small_dataset
    root = tmp_path_factory.mktemp("sim")
    small_dataset(root, "models/fs_car/vehicle.toml", n_segments=6, duration=2.0, seed=0)
    return root


def _runs(root: Path) -> dict[str, object]:
    """Every cached run: its arrays and its info without the timing fields."""
    out: dict[str, object] = {}
    for p in sorted(root.rglob("*.npz")):
        with np.load(p) as z:
            out[str(p.relative_to(root))] = {k: z[k].tobytes() for k in z.files}
        info = json.loads(p.with_suffix(".json").read_text())
        out[str(p.with_suffix(".json").relative_to(root))] = {k: v for k, v in info.items() if k not in TIMING}
    return out


def test_accuracy_runs_same_results_whatever_the_workers(tiny_sim, tmp_path):
    pytest.importorskip("torch")
    from tools.bench import accuracy as A
    from tools.bench import accuracy_runs as R

    got = {}
    for w in (0, 2):
        env = R.Env(data=str(tiny_sim), cache=str(tmp_path / f"cache{w}"), runs=str(tmp_path / f"runs{w}"),
                    budget=replace(A.QUICK, max_steps=20, eval_every=10, ensemble=2), vehicles=("fs_car",))
        tasks = A.plan(("physics", "ridge", "det", "ensemble"), (0,), ("fs_car",), ("no_upright",), env)
        assert A.execute(tasks, env, EngineConfig(workers=w), print, progress=None) == []
        got[w] = _runs(tmp_path / f"runs{w}")
        # resume: everything cached, nothing retrained
        again = A.execute(tasks, env, EngineConfig(workers=w), print, progress=None)
        assert again == [] and _runs(tmp_path / f"runs{w}") == got[w]
    assert len(got[0]) == 2 * 5  # physics, ridge, det s0, det s100, ensemble s0: .npz + .json each
    assert got[0] == got[2]


def test_accuracy_failed_run_is_reported_and_the_others_go_on(tiny_sim, tmp_path):
    pytest.importorskip("torch")
    from tools.bench import accuracy as A
    from tools.bench import accuracy_runs as R

    env = R.Env(data=str(tiny_sim), cache=str(tmp_path / "cache"), runs=str(tmp_path / "runs"),
                budget=replace(A.QUICK, max_steps=20, eval_every=10), vehicles=("fs_car",))
    tasks = [A.Task("physics", 0, "fs_car@no_upright"), A.Task("ridge", 0, "nowhere@no_upright"),
             A.Task("ridge", 0, "fs_car@no_upright")]
    failed = A.execute(tasks, env, EngineConfig(workers=0), lambda m: None, progress=None)
    assert [t for t, _ in failed] == [tasks[1]] and "nowhere" in failed[0][1]
    assert R.load_cached(env, "physics", 0, R.Fold.parse(tasks[0].fold)) is not None
    assert R.load_cached(env, "ridge", 0, R.Fold.parse(tasks[2].fold)) is not None
