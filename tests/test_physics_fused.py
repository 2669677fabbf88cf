"""The physics-only estimator's live fast path (models/fs_car/physics_fused.onnx) keeps the rule.

Two physics-only estimators on the same frames through the live service: one with the physics
graph (`fused.FusedPhysics`, what `build_estimator(..., physics_only=True)` and a logger without a
model run) and the numpy reference path (``fused=False``). Every trigger must give the same mode
and stale bits and Fz / sigma within float32 round-off of the physics, under the fault cases of
tests/test_faults.py; the fast path must answer exactly the clean PHYSICS_FALLBACK triggers.
"""

from __future__ import annotations

import shutil

import pytest

pytest.importorskip("onnxruntime")

from conftest import FS_CAR
from test_fused_live import FAULT_CASES, _compare, _serve, case_frames

from fsae_wheelload.estimator import Estimator, build_estimator
from fsae_wheelload.fused import FusedPhysics, physics_fused_path
from fsae_wheelload.mode import EstimatorMode
from fsae_wheelload.onnx_model import ModelError
from fsae_wheelload.physics.vehicle import load_vehicle

GRAPH = physics_fused_path(FS_CAR)
pytestmark = pytest.mark.skipif(not GRAPH.is_file(), reason="no shipped physics-only graph")


@pytest.fixture(scope="module")
def pair():
    fast = build_estimator(FS_CAR, physics_only=True)
    assert fast.phys_graph is not None, fast.phys_graph_reason  # shipped and up to date
    ref = Estimator(fast.vehicle, fast.lut, None, fast.channel_map, physics=fast.physics, fused=False,
                    model_unavailable_reason="physics only (reference path)")
    assert ref.phys_graph is None and ref.phys_graph_reason == "disabled"
    return fast, ref


def _serve_both(pair, db, messages):
    fast, ref = pair
    before = fast.phys_graph_rows
    a = _serve(fast, db, messages)
    _compare(a, _serve(ref, db, messages), atol=0.05, rtol=1e-5)
    n_fast = fast.phys_graph_rows - before
    n_phys = sum(int(r.mode[0]) == int(EstimatorMode.PHYSICS_FALLBACK) for r in a)
    assert 0 < n_fast <= n_phys
    return a, n_fast, n_phys


@pytest.mark.parametrize("case", FAULT_CASES)
def test_physics_fast_path_keeps_the_rule(case, pair, rt_db, rt_messages):
    a, n_fast, n_phys = _serve_both(pair, rt_db, case_frames(case, rt_db, rt_messages))
    if case == "clean":
        assert n_fast == n_phys == len(a)  # every clean trigger by the graph
    else:
        assert any(int(r.mode[0]) != int(EstimatorMode.PHYSICS_FALLBACK) for r in a) or n_fast < len(a)


def test_whole_demo_log_by_the_graph(pair, rt_db):
    """All 30 s of the shipped demo log (with its SNA and start-up rows): same answers, nearly all fast."""
    from fsae_wheelload.demo import DEMO_LOG, messages_from_log

    a, n_fast, _ = _serve_both(pair, rt_db, messages_from_log(DEMO_LOG))
    assert n_fast >= 0.99 * len(a)


def test_stale_or_foreign_physics_graph_is_refused(tmp_path, pair):
    """A physics graph made for another vehicle file, or unreadable, keeps the reference path."""
    fast, _ = pair
    car = tmp_path / "vehicle.toml"
    shutil.copy(FS_CAR, car)
    shutil.copy(FS_CAR.parent / "hardpoints_lut.npz", tmp_path / "hardpoints_lut.npz")
    shutil.copy(GRAPH, physics_fused_path(car))
    v = load_vehicle(car)
    FusedPhysics(physics_fused_path(car), v, fast.lut)  # same vehicle bytes: accepted
    car.write_text(car.read_text() + "\n# edited set-up\n")
    edited = load_vehicle(car)
    with pytest.raises(ModelError, match="vehicle hash"):
        FusedPhysics(physics_fused_path(car), edited, fast.lut)
    physics_fused_path(car).write_bytes(b"not onnx")
    est = Estimator(v, fast.lut, None, fast.channel_map, physics=fast.physics)
    assert est.phys_graph is None and "not a readable ONNX model" in est.phys_graph_reason
    assert est.describe()["physics_graph"] is None


def test_shipped_physics_graph_is_current(tmp_path):
    """The shipped file is what `python -m tools.train.physics_graph --physics-only` makes today."""
    pytest.importorskip("torch")
    from fsae_wheelload.physics.equilibrium import LinkageModel
    from fsae_wheelload.physics.lut import lut_for
    from tools.train.physics_graph import export_physics_only

    v = load_vehicle(FS_CAR)
    out = export_physics_only(LinkageModel(v, lut_for(v)), tmp_path / "physics_fused.onnx")
    assert out.read_bytes() == GRAPH.read_bytes(), (
        "models/fs_car/physics_fused.onnx is stale: python -m tools.train.physics_graph --physics-only "
        "--vehicle models/fs_car/vehicle.toml")
