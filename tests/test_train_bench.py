"""Accuracy-bench plumbing: pooled passenger groups and the step budget of the LSTM baseline."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from tools.bench.accuracy import Group, pool, train_lstm
from tools.train import data as D
from tools.train.train import TrainConfig


def _seg(name: str, split: str, n: int, seed: int, style: str = "smooth") -> D.Segment:
    rng = np.random.default_rng(seed)
    a = {"x_d": rng.normal(size=(n, 4)), "v_d": rng.normal(size=(n, 4)), "x_a": rng.normal(size=n),
         "accel": rng.normal(size=(n, 3)), "gyro": rng.normal(size=(n, 3)), "speed": rng.uniform(5, 20, n),
         "valid": np.ones(n, bool)}
    a["fz_true"] = 700 + 50 * a["x_d"] + rng.normal(0, 5, (n, 4))
    s = D.Segment(name, split, True, "car", style, log=None)  # type: ignore[arg-type]
    s.arrays, s.has_truth = a, True
    return s


def _group(name: str, n_test: int, rows: int) -> Group:
    te = {"t": np.arange(rows * n_test, dtype=float), "seg": np.repeat(np.arange(n_test), rows)}
    tr = {"t": np.arange(rows, dtype=float), "seg": np.zeros(rows, int)}
    segs = [_seg(f"{name}{i}", "test", rows, i) for i in range(n_test)]
    return Group(name, None, {"train": [segs[0]], "val": [], "test": segs}, tr, dict(tr), te, segs)


def test_pool_offsets_segments_and_tags_cars():
    p = pool([_group("a", 2, 5), _group("b", 3, 4)])
    assert len(p.test_segs) == 5 and len(p.te["t"]) == 2 * 5 + 3 * 4
    assert p.te["seg"].max() == 4 and set(p.te["seg"][:10]) == {0, 1} and set(p.te["seg"][10:]) == {2, 3, 4}
    assert (p.car[:10] == 0).all() and (p.car[10:] == 1).all()
    assert [s.name for s in p.test_segs] == ["a0", "a1", "b0", "b1", "b2"]


def test_lstm_runs_the_step_budget_not_a_clock():
    tr = [_seg("t0", "train", 400, 0), _seg("t1", "train", 400, 1)]
    va = [_seg("v0", "val", 200, 2)]
    tc = TrainConfig(max_steps=30, eval_every=10, patience=100, batch=32, max_minutes=0.0)
    _, h = train_lstm(tr, va, 8, tc)
    assert h["steps"] == 30 and h["stopped"] == "max_steps" and np.isfinite(h["best_val_rmse"])
