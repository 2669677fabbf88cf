"""Accuracy bench: the plan, the step budget (not a clock), tuned ridge, cached resumable runs,
and `--quick` end to end on a tiny simulated two-vehicle dataset."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from fsae_wheelload import features as feat
from tools.bench import accuracy as A
from tools.bench import accuracy_methods as M
from tools.bench import accuracy_runs as R
from tools.train import data as D
from tools.train.train import PHYSICS_FEATURES, default_config, fit


def _seg(name: str, split: str, n: int, seed: int, style: str = "smooth", lag: int = 0) -> D.Segment:
    rng = np.random.default_rng(seed)
    a = {"x_d": rng.normal(size=(n, 4)), "v_d": rng.normal(size=(n, 4)), "x_a": rng.normal(size=n),
         "accel": rng.normal(size=(n, 3)), "gyro": rng.normal(size=(n, 3)), "speed": rng.uniform(5, 20, n),
         "upright_accel": np.full((n, 4), np.nan), "valid": np.ones(n, bool),
         "features": rng.normal(size=(n, feat.N_FEATURES)), "fz_phys": np.full((n, 4), 700.0)}
    xl = a["x_d"][np.maximum(np.arange(n) - lag, 0)]
    a["fz_true"] = 700 + 50 * xl + rng.normal(0, 1, (n, 4))
    s = D.Segment(name, split, True, "car", style, log=None)  # type: ignore[arg-type]
    s.arrays, s.has_truth = a, True
    return s


def test_plan_covers_every_column_and_orders_dependencies():
    env = R.Env(budget=A.QUICK)
    tasks = A.plan(tuple(M.METHODS), (0, 1), R.VEHICLES, A.SENSORS, env)
    folds = {t.fold for t in tasks}
    assert {"fs_car@no_upright", "fs_car@upright", "passenger@no_upright", "passenger@upright"} <= folds
    assert {f"lovo-{v}@no_upright" for v in R.VEHICLES} <= folds and "compact@no_upright" not in folds
    assert "compact@no_upright" in {t.fold for t in A.plan(tuple(M.METHODS), (0,), R.VEHICLES, A.SENSORS, env, True)}
    assert {t.seed for t in tasks if t.method == "frac10" and t.fold == "passenger@no_upright"} == {0}
    # every method on the passenger cars, both seeds for a learned one, one run for a deterministic fit
    for m in M.METHODS:
        assert any(t.method == m and t.fold == "passenger@no_upright" for t in tasks), m
    assert {t.seed for t in tasks if t.method == "ours" and t.fold == "passenger@no_upright"} == {0, 1}
    assert [t.seed for t in tasks if t.method == "ridge" and t.fold == "fs_car@upright"] == [0]
    # ablations only on the default sensor set; an ensemble after all its members
    assert not any(t.method in A.ABLATIONS and t.fold.endswith("@upright") for t in tasks)
    idx = {t: i for i, t in enumerate(tasks)}
    for t in tasks:
        if t.method == "ensemble":
            for s in M.ensemble_seeds(t.seed, env):
                assert idx[A.Task("det", s, t.fold)] < idx[t]
    assert len(set(tasks)) == len(tasks)


class _HourPerRead:
    """A wall clock that moves an hour on every read: a run that read a time limit stops at once."""

    def __init__(self) -> None:
        self.t = 0.0

    def time(self) -> float:
        self.t += 3600.0
        return self.t

    perf_counter = time


def test_budget_is_steps_not_a_clock(monkeypatch):
    """The bench's runs are stopped by the step cap and the convergence rule, never by the clock:
    under a clock that races ahead they run exactly as many steps (the same rule in the library's
    `fit` and in the bench's LSTM); the library's own time limit does see that clock."""
    from tools.train import train as T

    clock = _HourPerRead()
    monkeypatch.setattr(T, "time", clock)
    monkeypatch.setattr(M, "time", clock)
    env = R.Env(budget=R.Budget(max_steps=30, eval_every=10, patience=100, batch=32, min_delta_rel=0.0))
    tc = M.train_config(env, 0)
    assert tc.max_steps == 30 and tc.batch == 32
    tr = [_seg("t0", "train", 400, 0), _seg("t1", "train", 400, 1)]
    va = [_seg("v0", "val", 200, 2)]
    _, h = M.train_lstm(tr, va, tc)
    assert h["steps"] == 30 and h["stopped"] == "max_steps" and np.isfinite(h["best_val_rmse"])
    # only the first evaluation can improve by 99 %: stop after `patience` more evaluations, far below the cap
    tc2 = M.train_config(replace(env, budget=replace(env.budget, max_steps=100, patience=2, min_delta_rel=0.99)), 0)
    _, h2 = M.train_lstm(tr, va, tc2)
    assert h2["stopped"] == "early_stop" and h2["steps"] == 30
    _, hf = fit(default_config(), _fit_arrays(tr), _fit_arrays(va), tc2, progress=False)
    assert hf["stopped"] == "early_stop" and hf["steps"] == 30
    _, hc = fit(default_config(), _fit_arrays(tr), _fit_arrays(va), tc, progress=False)
    assert hc["stopped"] == "max_steps" and hc["steps"] == 30
    # the control: a run that does set a time limit stops at its first evaluation under this clock
    _, ht = fit(default_config(), _fit_arrays(tr), _fit_arrays(va), replace(tc, max_minutes=30.0), progress=False)
    assert ht["stopped"] == "time_budget" and ht["steps"] == 10


def _fit_arrays(segs) -> dict:
    n = sum(len(s.arrays["valid"]) for s in segs)
    rng = np.random.default_rng(0)
    y = np.concatenate([s.arrays["fz_true"] for s in segs])
    from fsae_wheelload.window import DPC_DIM
    return {"features": rng.normal(size=(n, feat.N_FEATURES)), "dpc_now": rng.normal(size=(n, DPC_DIM)),
            "dpc_prev": rng.normal(size=(n, DPC_DIM)), "fz_phys": np.full((n, 4), 700.0),
            "fz_basic": np.full((n, 4), 700.0), "f_vert": np.full(n, 2800.0), "fz_true": y,
            "labelled": np.ones(n, bool)}


def test_ridge_window_is_tuned_on_val():
    """y depends on the damper travel 25 samples back (white noise: only an exact tap helps): the val-tuned
    window is the one with that tap (25 samples = 50 ms)."""
    env = R.Env(budget=R.Budget(train_stride=1, val_stride=1))
    tr = [_seg(f"t{i}", "train", 600, i, lag=25) for i in range(3)]
    va = [_seg("v", "val", 600, 10, lag=25)]
    te = [_seg("e", "test", 600, 11, lag=25)]
    m, s, info = M.ridge_tuned(tr, va, te, False, False, env)
    assert info["window_ms"] == 50.0
    err = np.sqrt(np.mean((m - te[0].arrays["fz_true"]) ** 2))
    assert err < 10.0 and s.shape == m.shape
    # residual ridge: the same relation on top of the physics
    mr, _, ir = M.ridge_tuned(tr, va, te, False, True, env)
    assert np.sqrt(np.mean((mr - te[0].arrays["fz_true"]) ** 2)) < 10.0 and ir["n_features"] > len(PHYSICS_FEATURES)


def test_label_fraction_copies_and_keeps_at_least_one():
    segs = [_seg(f"s{i}", "val", 10, i) for i in range(12)]
    out = R.label_fraction(segs, 0.1, 3)
    assert sum(s.labelled for s in out) == 1 and all(s.labelled for s in segs)
    assert R.label_fraction(segs, 0.1, 3)[0].labelled == out[0].labelled  # seeded


def test_drop_channels_removes_a_sensor_set():
    from fsae_wheelload.canio.decode import DecodedMessage
    t = np.arange(3.0)
    dec = {"UprightAccel": DecodedMessage(t, {c: t for c in R.UPRIGHT_CHANNELS}),
           "Dampers": DecodedMessage(t, {"damper_fl": t})}
    out = D.drop_channels(dec, R.SENSOR_SETS["no_upright"])
    assert "UprightAccel" not in out and "Dampers" in out and D.drop_channels(dec, ()) is dec


@pytest.fixture(scope="module")
def sim_two_cars(tmp_path_factory) -> Path:
    """Six 2 s simulated segments of each of two cars (`tools.sim.generate.small_dataset`)."""
    from tools.sim.generate import small_dataset
    root = tmp_path_factory.mktemp("sim")
    for car, seed in (("fs_car", 0), ("compact", 50)):
        small_dataset(root, f"models/{car}/vehicle.toml", n_segments=6, duration=2.0, seed=seed)
    return root


def test_run_one_is_cached_and_deterministic(sim_two_cars, tmp_path):
    env = R.Env(data=str(sim_two_cars), cache=str(tmp_path / "cache"), runs=str(tmp_path / "runs"),
                budget=replace(A.QUICK, max_steps=40), vehicles=("fs_car", "compact"))
    a = R.run_one("det", 0, "fs_car@no_upright", env)
    assert not a.info["cached"] and a.info["steps"] <= a.info["cap"] == 40
    assert a.info["stopped"] in ("max_steps", "early_stop") and a.mean.shape == (a.info["rows"], 4)
    b = R.run_one("det", 0, "fs_car@no_upright", env)
    assert b.info["cached"] and np.array_equal(a.mean.astype(np.float32), b.mean.astype(np.float32))
    R.run_path(env, "det", 0, R.Fold.parse("fs_car@no_upright")).unlink()
    c = R.run_one("det", 0, "fs_car@no_upright", env)
    assert not c.info["cached"] and np.allclose(a.mean, c.mean, atol=1e-3)
    lovo = R.run_one("physics", 0, "lovo-compact@no_upright", env)  # test car's own vehicle file only
    own = R.run_one("physics", 0, "compact@no_upright", env)
    assert np.array_equal(lovo.mean, own.mean)


def test_quick_bench_end_to_end_and_resume(sim_two_cars, tmp_path, capsys):
    args = ["--quick", "--data", str(sim_two_cars), "--vehicles", "fs_car,compact", "--workers", "0",
            "--cache", str(tmp_path / "cache"), "--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "r.md"),
            "--img", str(tmp_path / "img"), "--steps", "40", "--seeds", "0,1"]
    (tmp_path / "r.md").write_text("# old\n\n## Accuracy, FS car\n\nold table\n\n## Self-calibration (other tool)\n\n"
                                   "kept table\n\n## Speed\n\nhand-written speed\n\n## Notes\n\nold\n")
    assert A.main(args) == 0
    text = (tmp_path / "r.md").read_text()
    # sections other tools write into the results file survive a regeneration; the bench's own are replaced
    assert "## Self-calibration (other tool)\n\nkept table" in text and "hand-written speed" in text
    assert "old table" not in text
    for must in ("## Accuracy, FS car", "## Accuracy, passenger cars", "RMSE all (no upright)", "RMSE all (upright)",
                 "Ridge, tuned causal window", "Ridge on the physics residual", "leave-one-vehicle-out",
                 "## Targets (issue 9)", "steps used against the cap", "Command: `python -m tools.bench.accuracy --quick",
                 "Segments where the Damper-B-PINN is worse than physics-only", "machine:", " ± "):
        assert must in text, must
    assert "not run" not in text
    assert (tmp_path / "img" / "results_smooth.png").is_file()
    capsys.readouterr()
    assert A.main(args) == 0  # everything cached: resumes, trains nothing
    out = capsys.readouterr().out
    assert " 0 not cached" in out and "[1/" not in out


def test_sigma_level_table_finds_a_badly_shaped_sigma():
    """The report's per-sigma-level coverage: a sigma right on average but too narrow where small and too wide
    where large shows up bin by bin; a well-shaped one covers ~0.95 in every bin."""
    rng = np.random.default_rng(0)
    n = 20000
    sigma = np.exp(rng.uniform(np.log(10.0), np.log(300.0), (n, 4)))
    ft = R.FoldTest(R.Fold("car", "fs_car"), {}, [], {"fz_true": np.zeros((n, 4))}, np.zeros(n, int), ("fs_car",))
    shaped = rng.normal(size=(n, 4)) * sigma
    bad = rng.normal(size=(n, 4)) * sigma * 0.51 * (sigma / 55.0) ** -0.7
    runs = lambda err: [R.RunResult("ours", s, "fs_car@no_upright", err, sigma, {}) for s in (0, 1)]
    good = A.sigma_level_cov(A.Agg(runs(shaped), ft), np.ones(n, bool))
    wrong = A.sigma_level_cov(A.Agg(runs(bad), ft), np.ones(n, bool))
    assert len(good) == A.SIGMA_LEVELS and all(0.94 <= c[0][0] <= 0.96 for c in good)
    assert wrong[0][0][0] < 0.90 and wrong[-1][0][0] > 0.99
    assert [med for _, med in good] == sorted(med for _, med in good)  # smallest sigma first
    table = "\n".join(A.sigma_level_table({("ours", "fs_car@no_upright"): A.Agg(runs(bad), ft)}, "cmd"))
    assert "| **Damper-B-PINN** | fs_car |" in table and "σ bin 5" in table
