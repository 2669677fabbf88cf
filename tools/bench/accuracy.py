"""python -m tools.bench.accuracy: every method on the same held-out test segments.

Writes docs/results.md (the command beside every table) and docs/img/results_{aggressive,smooth}.png.

Fairness and honesty rules:
* every learned method gets the same budget (`accuracy_runs.Budget`: batch 512, cosine LR over
  the cap, val every `eval_every` steps, stop once the val RMSE has not improved by more than
  `min_delta_rel` for `patience` evaluations, best-val weights kept). The cap must not bind:
  the tables report steps used against it and flag any run that hit it. No wall-clock cut-off,
  so a loaded machine changes the run time, not the result;
* 3 seeds per learned method (mean ± sd over seeds); deterministic fits run once;
* nothing is tuned on the test split (ridge's window and lambda, all early stopping: val only);
* every independent training is one `accuracy_runs.run_one(method, seed, fold)` call, cached
  under --runs, so an interrupted bench resumes where it stopped; the calls run on the offline
  engine (fsae_wheelload.engine: a dask LocalCluster by default, `--workers`, `--scheduler`).

Columns: the FS car (trained on its own splits) and the five passenger cars (one model on
their pooled train splits; each car's rows computed with its own vehicle file and table),
each with and without the upright accelerometers; leave-one-vehicle-out next to each car's
own model.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TextIO

import numpy as np

from fsae_wheelload import metrics
from fsae_wheelload.engine import (
    EngineConfig,
    add_engine_args,
    add_jobs_alias,
    engine_config_from_args,
    map_tasks,
)
from tools.bench.machine import load_line, machine_line

from .accuracy_runs import (
    PASSENGER,
    VEHICLES,
    Budget,
    Env,
    Fold,
    FoldTest,
    RunResult,
    fold_test,
    load_cached,
    run_info,
)

SEEDS = (0, 1, 2)
SENSORS = ("no_upright", "upright")  # the default FS logger has no upright accelerometers
ABLATIONS = ("no_bayes", "no_dpc", "std_dropout", "basic_phys", "frac10")
MAIN = ("basic", "physics", "math", "ridge", "ridge_res", "mlp", "lstm", "det", "ensemble", "ours")
LOVO = ("physics", "ridge_res", "ours")  # methods that need no labels of the test car
QUICK = Budget(max_steps=300, eval_every=50, patience=3, train_stride=8, val_stride=16, test_segments=2, ensemble=2)
# CPU seconds per run on this machine (2-core Xeon, 1 torch thread, FS car, ~4500 steps to converge:
# Damper-B-PINN ~6 ms/step, det. PINN/MLP ~2.5-3 ms, LSTM ~15 ms; fold loading ~10 s), used for the
# estimate until cached runs give measured figures; pooled folds cost ~1.3x (more val rows).
COST_S = {"basic": 10, "physics": 10, "math": 10, "ridge": 8, "ridge_res": 8, "mlp": 20, "lstm": 75, "det": 20,
          "ensemble": 2, "ours": 40, "no_bayes": 35, "no_dpc": 30, "std_dropout": 40, "basic_phys": 40,
          "frac10": 35}


@dataclass(frozen=True)
class Task:
    method: str
    seed: int
    fold: str


PRIORITY = ("physics", "ours", "ridge", "ridge_res", "det", "ensemble", "basic", "math")  # block 0; then
LATE = ("lstm", "mlp")  # block 2 (after leave-one-vehicle-out): the costliest baselines per unit of information


def plan(methods: tuple[str, ...], seeds: tuple[int, ...], vehicles: tuple[str, ...],
         sensors: tuple[str, ...] = SENSORS, env: Env | None = None, own_models: bool = False,
         passenger_ablation_seeds: int = 1) -> list[Task]:
    """Every (method, seed, fold) the tables need, dependencies (ensemble members) first, in the
    order that makes a partial run most useful: every seed of the main comparison (blocks 0: physics,
    Damper-B-PINN, ridge, PINN baselines on the default sensor set; 1: leave-one-vehicle-out; 2: LSTM,
    MLP), then, seed by seed, 3: the ablations and 4: the other sensor sets."""
    from .accuracy_methods import METHODS
    folds = []
    if "fs_car" in vehicles:
        folds.append("fs_car")
    if any(v in PASSENGER for v in vehicles):
        folds.append("passenger")
    out: list[tuple[tuple, Task]] = []
    order = {m: i for i, m in enumerate(PRIORITY + LATE + ABLATIONS)}

    def add(m: str, fold: str, block: int, fold_rank: int):
        meth = METHODS[m]
        n = len(seeds) if meth.seeded else 1
        if m in ABLATIONS and fold.startswith("passenger"):
            n = min(n, passenger_ablation_seeds)  # run budget: the targets use the FS car's ablations
        for rank, s in enumerate(seeds[:n]):
            key = (int(block > 2), rank, block, fold_rank, order.get(m, 99))
            if meth.deps is not None:
                for dm, ds in meth.deps(s, env or _ENV):
                    out.append((key, Task(dm, ds, fold)))
            out.append((key, Task(m, s, fold)))
    for fi, f in enumerate(folds):
        for i, sens in enumerate(sensors):
            for m in methods:
                if m in ABLATIONS and sens != SENSORS[0]:
                    continue  # ablations: the default sensor set only (run budget)
                block = 4 if i else (3 if m in ABLATIONS else (2 if m in LATE else 0))
                add(m, f"{f}@{sens}", block, fi)
    if len(vehicles) > 1:
        for vi, v in enumerate(vehicles):
            for m in LOVO:
                if m in methods:
                    add(m, f"lovo-{v}@{SENSORS[0]}", 1, 2 * vi)
                    if own_models and v != "fs_car":
                        add(m, f"{v}@{SENSORS[0]}", 1, 2 * vi + 1)  # the car's own model (fs_car: the main fold)
    seen, uniq = set(), []
    for _, t in sorted(out, key=lambda kv: kv[0]):  # stable: dependencies stay before their user
        if t not in seen:
            seen.add(t)
            uniq.append(t)
    return uniq


_ENV = Env()  # set by main(); `plan` reads the ensemble size from it


def plan_deps(t: Task, env: Env) -> list[Task]:
    from .accuracy_methods import METHODS
    deps = METHODS[t.method].deps
    return [] if deps is None else [Task(m, s, t.fold) for m, s in deps(t.seed, env)]


def _work(task: Task, env: Env) -> tuple[Task, dict]:
    return task, run_info(task.method, task.seed, task.fold, env)


def estimate(tasks: list[Task], env: Env, jobs: int) -> tuple[float, list[Task]]:
    """(estimated wall seconds on idle cores, the tasks not yet cached): the CPU time of cached runs of the
    same method where known (one torch thread per job: CPU time ~ wall time on an idle core), else COST_S."""
    measured: dict[tuple, list[float]] = {}
    pending = []
    for t in tasks:
        hit = load_cached(env, t.method, t.seed, Fold.parse(t.fold))
        if hit is None:
            pending.append(t)
            continue
        c = float(hit.info.get("cpu_seconds", hit.info.get("seconds", 0.0)))
        for key in ((t.method, Fold.parse(t.fold).kind), (t.method,)):
            measured.setdefault(key, []).append(c)
    quick = env.budget.max_steps < 1000
    total = 0.0
    for t in pending:
        key = (t.method, Fold.parse(t.fold).kind)
        if key in measured or (t.method,) in measured:
            c = float(np.mean(measured.get(key) or measured[(t.method,)]))
        else:
            c = COST_S.get(t.method, 30) * (0.1 if quick else 1.0) * (1.0 if t.fold.startswith("fs_car") else 1.3)
        total += c
    return total / max(jobs, 1), pending


def execute(tasks: list[Task], env: Env, engine: EngineConfig, log,
            progress: TextIO | None = sys.stderr) -> list[tuple[Task, str]]:
    """Run what is not cached on the offline engine (fsae_wheelload.engine: a LocalCluster, a team's
    scheduler, or in process with workers=0), one task per (method, seed, fold); each run is cached
    by the worker that made it. A failing run is logged and listed, the others go on (resume later).

    Ensembles only combine cached members: they run here afterwards, in this process (seconds).
    A run's result depends only on its (method, seed, fold, env), never on the worker or the order."""
    _, pending = estimate(tasks, env, engine.n_workers())
    ens = [t for t in pending if t.method == "ensemble"]
    todo = [t for t in pending if t.method != "ensemble"]
    failed: list[tuple[Task, str]] = []
    finished = 0

    def report(i: int, o) -> None:  # each run's line as it finishes (numbered in finishing order)
        nonlocal finished
        finished += 1
        t = todo[i]
        if o.ok:
            log(_line(t, o.value, finished, len(todo)))
        else:
            log(f"  [{finished}/{len(todo)}] {t.fold} {t.method} s{t.seed}: FAILED {o.error.strip()}")

    outcomes = map_tasks(run_info, [(f"{t.fold} {t.method} s{t.seed}", (t.method, t.seed, t.fold, env), {})
                                    for t in todo], engine, label="accuracy", progress=progress,
                         on_done=report) if todo else []
    failed += [(t, o.error.strip().splitlines()[0]) for t, o in zip(todo, outcomes) if not o.ok]
    for t in ens:
        missing = [d for d in plan_deps(t, env) if load_cached(env, d.method, d.seed, Fold.parse(d.fold)) is None]
        if missing:  # run_one would train them here: they failed (or were not planned); report instead
            failed.append((t, "members missing: " + ", ".join(f"{d.method} s{d.seed}" for d in missing)))
            log(f"  {t.fold} {t.method} s{t.seed}: not combined, members missing")
            continue
        try:
            _, info = _work(t, env)
            log(_line(t, info, 0, 0))
        except Exception as e:  # noqa: BLE001 - one broken run must not lose the others
            failed.append((t, f"{type(e).__name__}: {e}"))
            log(f"  {t.fold} {t.method} s{t.seed}: FAILED {e}")
    return failed


def _line(t: Task, info: dict, i: int, n: int) -> str:
    st = f"{info.get('steps', '-')}/{info.get('cap', '-')} steps ({info.get('stopped', '-')})" if "steps" in info else ""
    return f"  [{i}/{n}] {t.fold} {t.method} s{t.seed}: {st} {info.get('seconds', 0):.0f} s"


# ------------------------------------------------------------------ scoring
def _score(mean, sigma, y, seg, sel) -> dict:
    sel = sel & np.isfinite(y).all(1)
    if mean is None or not sel.any():
        return {}
    m, yy = mean[sel], y[sel]
    out = {"rmse": float(np.sqrt(np.nanmean(metrics.rmse(m, yy) ** 2))),
           "maxerr": float(np.nanmean(metrics.max_error_mean_over_segments(m, yy, seg[sel])))}
    if sigma is not None:
        s = sigma[sel]
        out.update(cov=float(np.nanmean(metrics.coverage_95(m, s, yy))),
                   sigma=float(np.nanmean(metrics.mean_sigma(s, yy))),
                   nll=float(np.nanmean(metrics.gaussian_nll(m, s, yy))))
    return out


@dataclass
class Agg:
    """One (method, fold): per-seed results and scores."""

    runs: list[RunResult]
    ft: FoldTest

    def score(self, sel=None) -> list[dict]:
        y, seg = self.ft.te["fz_true"], self.ft.te["seg"]
        sel = np.ones(len(y), bool) if sel is None else sel
        return [_score(r.mean, r.sigma, y, seg, sel) for r in self.runs]

    def stat(self, key: str, sel=None) -> tuple[float, float, int]:
        v = [s[key] for s in self.score(sel) if key in s]
        if not v:
            return np.nan, np.nan, 0
        return float(np.mean(v)), float(np.std(v, ddof=1)) if len(v) > 1 else 0.0, len(v)


def fmt(stat: tuple[float, float, int], digits: int = 1) -> str:
    m, sd, n = stat
    if not np.isfinite(m):
        return "–"
    return f"{m:.{digits}f} ± {sd:.{digits}f}" if n > 1 else f"{m:.{digits}f}"


_STYLES: dict[int, dict[str, np.ndarray]] = {}


def styles(ft: FoldTest) -> dict[str, np.ndarray]:
    """Row masks per driving style (memoised per fold: the tables ask for them often)."""
    if id(ft) not in _STYLES:
        smooth = np.array([s.style == "smooth" for s in ft.test_segs], bool)[ft.te["seg"].astype(int)]
        _STYLES[id(ft)] = {"all": np.ones(len(smooth), bool), "smooth": smooth, "aggr.": ~smooth}
    return _STYLES[id(ft)]


# ------------------------------------------------------------------ main
def main(argv=None) -> int:
    global _ENV
    p = argparse.ArgumentParser(prog="python -m tools.bench.accuracy", description=__doc__.split("\n")[0])
    p.add_argument("--data", default="data/sim")
    p.add_argument("--models", default="models", help="folder with <vehicle>/vehicle.toml")
    p.add_argument("--out", default=None, help="results file (default docs/results.md; --quick: data/bench/quick/)")
    p.add_argument("--img", default=None)
    p.add_argument("--cache", default="data/cache", help="decoded-segment cache (tools.train.data.Loader)")
    p.add_argument("--runs", default=None, help="per-run results (default data/bench/runs, --quick data/bench/quick/runs)")
    p.add_argument("--quick", action="store_true", help="tiny budgets, 1 seed, 2 test segments per car")
    p.add_argument("--methods", default=None, help="comma list of method keys (default: all)")
    p.add_argument("--seeds", default=None, help="comma list of seeds (default 0,1,2; --quick 0)")
    p.add_argument("--vehicles", default=None, help=f"comma list of {','.join(VEHICLES)}")
    p.add_argument("--sensors", default=",".join(SENSORS), help="sensor sets (columns)")
    p.add_argument("--steps", type=int, default=None, help="step cap of every learned method")
    p.add_argument("--physics-weight", type=float, default=None,
                   help="weight of the physics term in every PINN method's loss (default: TrainConfig's; "
                        "docs/model.md tunes it on val with this)")
    p.add_argument("--threads", type=int, default=1, help="torch threads per job")
    p.add_argument("--estimate", action="store_true", help="print the plan and its estimated duration, run nothing")
    p.add_argument("--own-models", action="store_true",
                   help="also train each passenger car's own single-car model as the LOVO reference (default: the "
                        "pooled passenger model, which has seen the car)")
    p.add_argument("--passenger-ablation-seeds", type=int, default=1,
                   help="seeds of the ablations on the pooled passenger cars (default 1: run budget)")
    p.add_argument("--report", action="store_true",
                   help="write the tables from the runs cached so far, train nothing (e.g. while a bench runs)")
    add_engine_args(p)  # --scheduler / --workers / --worker-memory: one training per worker process at a time
    add_jobs_alias(p)
    args = p.parse_args(argv)
    try:
        engine = engine_config_from_args(args)
    except ValueError as e:
        p.error(str(e))
    args.engine = engine
    from .accuracy_methods import METHODS
    budget = QUICK if args.quick else Budget()
    if args.steps:
        budget = replace(budget, max_steps=args.steps)
    if args.physics_weight is not None:
        if not args.physics_weight >= 0:
            p.error(f"--physics-weight: expected a number >= 0, got {args.physics_weight}")
        budget = replace(budget, physics_weight=args.physics_weight)
    sub = "quick" if args.quick else ""
    out = Path(args.out or (f"data/bench/{sub}/results.md" if sub else "docs/results.md"))
    img = Path(args.img or (out.parent / "img" if sub else "docs/img"))
    runs = args.runs or (f"data/bench/{sub}/runs" if sub else "data/bench/runs")
    methods = tuple(args.methods.split(",")) if args.methods else tuple(METHODS)
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        p.error(f"--methods: unknown {unknown}; known: {','.join(METHODS)}")
    seeds = tuple(int(s) for s in args.seeds.split(",")) if args.seeds else ((0,) if args.quick else SEEDS)
    vehicles = tuple(args.vehicles.split(",")) if args.vehicles else VEHICLES
    if [v for v in vehicles if v not in VEHICLES]:
        p.error(f"--vehicles: one of {','.join(VEHICLES)}")
    sensors = tuple(args.sensors.split(","))
    env = Env(args.data, args.models, args.cache, runs, budget, vehicles, args.threads)
    _ENV = env
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    # the command that regenerates the file (a --report only writes tables from what that command cached)
    cmd = " ".join(["python -m tools.bench.accuracy",
                    *[a for a in (sys.argv[1:] if argv is None else argv) if a != "--report"]])
    t_start = time.time()

    def log(msg):
        print(f"{msg} [{time.time() - t_start:.0f} s]", flush=True)

    tasks = plan(methods, seeds, vehicles, sensors, env, args.own_models, args.passenger_ablation_seeds)
    est, pending = estimate(tasks, env, engine.n_workers())
    log(f"{machine_line()}; {load_line()}; plan: {len(tasks)} runs, {len(pending)} not cached under {runs}; "
        f"estimated {est / 60:.1f} min on {engine.describe()}, {args.threads} torch thread(s) per run")
    if args.estimate:
        return 0
    failed = [] if args.report else execute(tasks, env, engine, log)
    wall = time.time() - t_start
    log("all runs done; writing tables")
    write_results(env, args, cmd, tasks, out, img, wall, methods, seeds, sensors, est, failed)
    total = time.time() - t_start
    log(f"wrote {out} (whole bench {total / 60:.1f} min, {engine.describe()})"
        + (f"; {len(failed)} runs FAILED" if failed else ""))
    return 1 if failed else 0


# ------------------------------------------------------------------ tables
def collect(env: Env, tasks: list[Task]) -> dict[tuple[str, str], Agg]:
    fts: dict[str, FoldTest] = {}
    res: dict[tuple[str, str], Agg] = {}
    for t in tasks:
        r = load_cached(env, t.method, t.seed, Fold.parse(t.fold))
        if r is None:
            continue
        if t.fold not in fts:  # test rows only of folds with a result (a partial bench decodes nothing new)
            fts[t.fold] = fold_test(env, Fold.parse(t.fold))
        res.setdefault((t.method, t.fold), Agg([], fts[t.fold])).runs.append(r)
    return res


def write_results(env, args, cmd, tasks, out: Path, img: Path, wall: float, methods, seeds, sensors,
                  est: float = float("nan"), failed: list | None = None) -> None:
    res = collect(env, tasks)
    b = env.budget
    lines = [
        "# Wheel-load accuracy on held-out simulated segments", "",
        f"Command: `{cmd}`", "",
        (f"{machine_line()}; {args.engine.describe()}, {args.threads} torch thread(s) per run; "
         + ("tables written from the runs cached so far (`--report`); " if args.report else
            f"this invocation {wall / 60:.1f} min (estimated beforehand: {est / 60:.1f} min for the runs not yet "
            "cached, on idle cores); ")
         + f"the runs themselves span {_span(res) / 60:.1f} min of wall time (first start to last finish; "
         f"the machine was shared: load average {os.getloadavg()[0]:.1f} when the tables were written). Runs are "
         f"cached under `{env.runs}`: a rerun only trains what is missing. Generated by tools/bench/accuracy.py; "
         "do not edit by hand."), "",
        (f"Budget (every learned method, each ensemble member too): batch {b.batch}, a cap of {b.max_steps} "
         f"steps, val RMSE every {b.eval_every} steps, stop when it has not improved by more than "
         f"{100 * b.min_delta_rel:g} % for {b.patience} evaluations ({b.patience * b.eval_every} steps), best-val "
         "weights kept; the LR schedule is the training loop's own (tools.train.train.fit, TrainConfig "
         f"`{_tc_json(env)}`; the LSTM: cosine over the cap); "
         f"train rows every {b.train_stride}th window, val every {b.val_stride}th; seeds "
         f"{', '.join(map(str, seeds))} (mean ± sd over seeds; deterministic fits once). No wall-clock cut-off. "
         "Nothing is tuned on the test split. RMSE over all corners and samples [N]; MaxError = mean over "
         "segments of each segment's largest absolute error [N] (fsae_wheelload.metrics)."), "",
        ("Sensor sets: *no upright* = the default FS logger: the UprightAccel frames (0x106, upright_accel_*) are "
         "treated as absent when the logs are loaded (tools.train.data.Loader(drop=...)), so physics and every "
         "method run without them; *upright* = all channels. Each method is trained and tested on the sensor "
         "set of its column. Ablations run on the default set only (run budget)."), "",
    ]
    missing = [t for t in tasks if (t.method, t.fold) not in res or
               t.seed not in {r.seed for r in res[(t.method, t.fold)].runs}]
    if missing:
        lines += [f"**Incomplete: {len(missing)} of {len(tasks)} runs missing** (failed or not yet run; rerun the "
                  "command to resume): " + ", ".join(f"{t.fold} {t.method} s{t.seed}" for t in missing[:20])
                  + (" …" if len(missing) > 20 else ""), ""]
        for t, err in (failed or [])[:10]:
            lines.append(f"* failed: {t.fold} {t.method} s{t.seed}: {err[:200]}")
        lines.append("")
    cpu = sum(float(r.info.get("cpu_seconds", r.info.get("seconds", 0.0))) for a in res.values() for r in a.runs)
    n_runs = sum(len(a.runs) for a in res.values())
    lines += [(f"Run budget: {n_runs} runs, {cpu / 60:.0f} CPU-minutes in all (one torch thread per run, data "
               f"loading included), i.e. about {cpu / 120:.0f} min on 2 idle cores with `--workers 2`. To keep the full "
               "run near 40 min on 2 cores: train rows at stride "
               f"{b.train_stride} and val rows at stride {b.val_stride}, ablations on the default sensor set only "
               f"(on the pooled passenger cars with {args.passenger_ablation_seeds} seed(s); the targets use the FS "
               "car's), leave-one-vehicle-out with the methods that need no labels of the held-out car "
               "(physics-only, ridge on the physics residual, Damper-B-PINN) against the models that saw the car "
               + ("(each passenger car's own model: `--own-models`)" if args.own_models else
                  "(the pooled passenger model; `--own-models` adds single-car models)")
               + ", the ensemble built from deterministic-PINN runs (its first member is the deterministic-PINN "
               "row of the same seed)."), ""]
    lines += data_lines(res, env)
    for group, fold in (("FS car", "fs_car"), ("passenger cars (" + ", ".join(PASSENGER) + "; one pooled model)",
                                                  "passenger")):
        lines += accuracy_table(res, group, fold, methods, sensors, cmd)
    lines += per_car_table(res, methods, cmd)
    lines += uncertainty_table(res, methods, sensors, cmd)
    lines += group_coverage_table(res, cmd)
    lines += sigma_level_table(res, cmd)
    lines += budget_table(res, methods, cmd, b)
    for fold in ("fs_car", "passenger"):
        lines += per_segment_table(res, f"{fold}@{SENSORS[0]}", cmd)
    lines += lovo_table(res, env.vehicles, cmd)
    lines += targets_table(res, env.vehicles, cmd)
    lines += ["", "Plots: " + ", ".join(f"`{img}/results_{s}.png`" for s in ("aggressive", "smooth")) +
              " (FS-car test segments, no upright accelerometers: truth, Damper-B-PINN ±2σ (seed 0), physics-only).",
              "", FOREIGN_MARK, "## Speed", "", SPEED_MARK, "", "## Notes", "",
              "Why targets are missed, and what the numbers mean: end of docs/model.md.", ""]
    speed = _keep_speed(out)
    foreign = _foreign_sections(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines).replace(SPEED_MARK, speed).replace(FOREIGN_MARK + "\n", foreign))
    plots(res, img)


def _tc_json(env: Env) -> str:
    from .accuracy_methods import train_config
    return json.dumps({k: v for k, v in asdict(train_config(env, 0)).items() if k != "seed"}, default=str)


def _span(res) -> float:
    runs = [r for a in res.values() for r in a.runs if "finished_unix" in r.info]
    if not runs:
        return float("nan")
    return max(r.info["finished_unix"] for r in runs) - min(r.info["started_unix"] for r in runs)


def data_lines(res, env) -> list[str]:
    seen, out = set(), []
    for (m, f), a in res.items():
        if f in seen or "lovo" in f or not f.endswith(SENSORS[0]):
            continue
        seen.add(f)
        ft = a.ft
        n_sm = sum(s.style == "smooth" for s in ft.test_segs)
        out.append(f"* `{f}`: test {len(ft.test_segs)} segments ({n_sm} smooth, {len(ft.test_segs) - n_sm} "
                   f"aggressive) of {', '.join(ft.vehicles)}, {int(np.isfinite(ft.te['fz_true']).all(1).sum())} "
                   "windows at 500 Hz")
    return [f"Data: `{env.data}`.", "", *sorted(out), ""]


def _label(key: str) -> str:
    from .accuracy_methods import METHODS
    lab = METHODS[key].label
    return lab.replace("(det. PINNs)", f"({_ENV.budget.ensemble} det. PINNs)") if key == "ensemble" else lab


def _cmd(cmd: str) -> str:
    return f"Command: `{cmd}`"


def accuracy_table(res, group, fold, methods, sensors, cmd) -> list[str]:
    cols = [(s, st) for s in sensors for st in ("all", "smooth", "aggr.")]
    names = {"no_upright": "no upright", "upright": "upright"}
    head = "| Method | " + " | ".join(f"RMSE {st} ({names.get(s, s)})" for s, st in cols) + \
        f" | MaxErr all ({names[SENSORS[0]]}) | µs/window | note |"
    lines = [f"## Accuracy, {group}", "", _cmd(cmd), "", head, "|---" * (len(cols) + 4) + "|"]
    for m in methods:
        cells = []
        note = ""
        us = np.nan
        for s, st in cols:
            a = res.get((m, f"{fold}@{s}"))
            if a is None:
                cells.append("–")
                continue
            cells.append(fmt(a.stat("rmse", styles(a.ft)[st])))
        a0 = res.get((m, f"{fold}@{SENSORS[0]}"))
        mx = fmt(a0.stat("maxerr")) if a0 else "–"
        if a0:
            note = a0.runs[0].info.get("note", "")
            us = float(np.mean([r.info.get("us_per_window", np.nan) for r in a0.runs]))
        if all(c == "–" for c in cells):
            continue
        lines.append(f"| {_label(m)} | " + " | ".join(cells) + f" | {mx} | {'–' if not np.isfinite(us) else f'{us:.1f}'} "
                     f"| {note} |")
    return lines + ["", ("µs/window: offline batched prediction of the fold's whole test split, one thread "
                    "(Damper-B-PINN FS row: ONNX through OnnxBackend, 32 MC samples); live single-window latency: "
                    "the speed section."), ""]


def per_car_table(res, methods, cmd) -> list[str]:
    fold = f"passenger@{SENSORS[0]}"
    any_a = next((a for (m, f), a in res.items() if f == fold), None)
    if any_a is None:
        return []
    ft = any_a.ft
    lines = ["## Passenger cars per car (pooled model, no upright), RMSE all [N]", "", _cmd(cmd), "",
             "| Method | " + " | ".join(ft.vehicles) + " |", "|---" * (len(ft.vehicles) + 1) + "|"]
    for m in methods:
        a = res.get((m, fold))
        if a is None:
            continue
        lines.append(f"| {_label(m)} | " + " | ".join(fmt(a.stat("rmse", a.ft.te_vehicle == i))
                                                     for i in range(len(ft.vehicles))) + " |")
    return lines + [""]


def uncertainty_table(res, methods, sensors, cmd) -> list[str]:
    folds = [f"{f}@{s}" for f in ("fs_car", "passenger") for s in sensors]
    lines = ["## Uncertainty (95 % coverage / mean σ [N] / NLL [nats])", "", _cmd(cmd), "",
             "| Method | " + " | ".join(folds) + " |", "|---" * (len(folds) + 1) + "|"]
    for m in methods:
        cells = []
        for f in folds:
            a = res.get((m, f))
            cells.append("–" if a is None else
                         f"{fmt(a.stat('cov'), 3)} / {fmt(a.stat('sigma'))} / {fmt(a.stat('nll'), 2)}")
        if any(c != "–" for c in cells):
            lines.append(f"| {_label(m)} | " + " | ".join(cells) + " |")
    return lines + [""]


def group_cov(a: Agg) -> dict[str, tuple]:
    ft = a.ft
    st = styles(ft)
    out = {}
    for i, v in enumerate(ft.vehicles):
        for s in ("smooth", "aggr."):
            sel = (ft.te_vehicle == i) & st[s]
            if sel.any():
                out[f"{v} {s}"] = a.stat("cov", sel)
    return out


def group_coverage_table(res, cmd) -> list[str]:
    lines = ["## 95 % coverage per vehicle × style (no upright)", "", _cmd(cmd), "",
             "| Method | group | coverage | in [0.90, 0.98] |", "|---|---|---|---|"]
    for m in ("physics", "ours"):
        for fold in ("fs_car", "passenger"):
            a = res.get((m, f"{fold}@{SENSORS[0]}"))
            if a is None:
                continue
            for g, s in group_cov(a).items():
                ok = 0.90 <= s[0] <= 0.98
                lines.append(f"| {_label(m)} | {g} | {fmt(s, 3)} | {'yes' if ok else '**no**'} |")
    return lines + [""]


SIGMA_LEVELS = 5


def sigma_level_cov(a: Agg, sel: np.ndarray) -> list[tuple[tuple, float]]:
    """Per fifth of each run's own test sigma (all corners pooled): (coverage over seeds, seed 0's median sigma)."""
    y = a.ft.te["fz_true"]
    sel = sel & np.isfinite(y).all(1)
    per_run = []
    for r in a.runs:
        if r.sigma is None:
            return []
        s, e = r.sigma[sel].ravel(), np.abs(r.mean[sel] - y[sel]).ravel()
        parts = np.array_split(np.argsort(s, kind="stable"), SIGMA_LEVELS)
        per_run.append([(float(np.mean(e[p] <= 1.959964 * s[p])), float(np.median(s[p]))) for p in parts])
    out = []
    for j in range(SIGMA_LEVELS):
        v = [run[j][0] for run in per_run]
        out.append(((float(np.mean(v)), float(np.std(v, ddof=1)) if len(v) > 1 else 0.0, len(v)), per_run[0][j][1]))
    return out


def sigma_level_table(res, cmd) -> list[str]:
    """Is sigma right at every size, not just on average? (docs/model.md "Sigma-level map")."""
    lines = ["## 95 % coverage per sigma level (no upright)", "", _cmd(cmd), "",
             (f"Each run's test rows (all corners pooled) in {SIGMA_LEVELS} equal-count bins of its own σ, smallest "
              "first; coverage mean ± sd over seeds, in brackets seed 0's median σ of the bin [N]. A well-shaped σ "
              "covers ~0.95 in every bin; the overall figure can hide small σ too narrow and large σ too wide."), "",
             "| Method | fold | " + " | ".join(f"σ bin {j + 1}" for j in range(SIGMA_LEVELS)) + " |",
             "|---|---|" + "---|" * SIGMA_LEVELS]
    for m in ("physics", "det", "ensemble", "ours"):
        for fold in ("fs_car", "passenger"):
            a = res.get((m, f"{fold}@{SENSORS[0]}"))
            if a is None:
                continue
            cells = sigma_level_cov(a, np.ones(len(a.ft.te["fz_true"]), bool))
            if cells:
                lines.append(f"| {_label(m)} | {fold} | " + " | ".join(f"{fmt(c, 3)} ({med:.0f})" for c, med in cells)
                             + " |")
    return lines + [""]


def budget_table(res, methods, cmd, b) -> list[str]:
    lines = ["## Training budget: steps used against the cap", "", _cmd(cmd), "",
             (f"Cap {b.max_steps} steps per training. A run that stopped at the cap ('max_steps') has not converged "
             "by the rule above; the cap must then be raised."), "",
             "| Method | fold | steps per seed | stopped | best val RMSE [N] | seconds per seed |",
             "|---|---|---|---|---|---|"]
    hit = 0
    for (m, f), a in sorted(res.items(), key=lambda kv: (kv[0][1], list(methods).index(kv[0][0])
                                                         if kv[0][0] in methods else 99)):
        if m not in methods or "steps" not in a.runs[0].info:
            continue
        st = [r.info["steps"] for r in a.runs]
        why = [r.info.get("stopped", "?") for r in a.runs]
        hit += sum("max_steps" in w for w in why)
        val = "/".join(f"{r.info.get('best_val_rmse', np.nan):.1f}" for r in a.runs)
        sec = "/".join(f"{r.info.get('seconds', np.nan):.0f}" for r in a.runs)
        lines.append(f"| {_label(m)} | {f} | {'/'.join(map(str, st))} | {'/'.join(why)} | {val} | {sec} |")
    lines += ["", f"Runs stopped by the cap: **{hit}**" + (" (the cap binds: raise --steps)" if hit else
                                                           " (the cap does not bind)."), ""]
    return lines


PER_SEGMENT = ("physics", "ridge", "ridge_res", "det", "ensemble", "ours")


def per_segment_table(res, fold, cmd) -> list[str]:
    a_ours = res.get(("ours", fold))
    a_phys = res.get(("physics", fold))
    if a_ours is None or a_phys is None:
        return []
    ft = a_ours.ft
    rows = [m for m in PER_SEGMENT if (m, fold) in res]
    y, seg = ft.te["fz_true"], ft.te["seg"]
    lines = [f"## Per test segment, `{fold}`: RMSE all corners [N], mean over seeds", "", _cmd(cmd), "",
             "**worse** marks a segment where the Damper-B-PINN is worse than physics-only.", "",
             "| segment | peak Fz [N] | " + " | ".join(_label(m) for m in rows) + " | vs physics |",
             "|---|---|" + "---|" * len(rows) + "---|"]
    n_worse = 0
    for i, sg in enumerate(ft.test_segs):
        sel = seg == i
        if not sel.any():
            continue
        vals = {m: res[(m, fold)].stat("rmse", sel) for m in rows}
        worse = vals["ours"][0] > vals["physics"][0]
        n_worse += worse
        lines.append(f"| {sg.name} | {np.nanmax(y[sel]):.0f} | " + " | ".join(fmt(vals[m]) for m in rows) +
                     f" | {'**worse**' if worse else 'better'} |")
    return lines + ["", (f"Segments where the Damper-B-PINN is worse than physics-only: **{n_worse}** of "
                    f"{len(ft.test_segs)}."), ""]


def _ref(res, m: str, v: str) -> tuple[tuple, str]:
    """RMSE of `m` with vehicle v's labels seen: its own model where run (`--own-models`; for the FS car
    the main fold), else the pooled passenger model on v's rows."""
    own = res.get((m, f"{v}@{SENSORS[0]}"))
    if own is not None:
        return own.stat("rmse"), "own"
    pooled = res.get((m, f"passenger@{SENSORS[0]}"))
    if pooled is not None and v in pooled.ft.vehicles:
        return pooled.stat("rmse", pooled.ft.te_vehicle == pooled.ft.vehicles.index(v)), "pooled"
    return (np.nan, np.nan, 0), "–"


def lovo_rows(res, vehicles) -> list[dict]:
    out = []
    nan = (np.nan, np.nan, 0)
    for v in vehicles:
        lf = f"lovo-{v}@{SENSORS[0]}"
        lovo = res.get(("ours", lf))
        if lovo is None:
            continue
        own, kind = _ref(res, "ours", v)
        rr_own, _ = _ref(res, "ridge_res", v)
        row = {"vehicle": v, "lovo": lovo.stat("rmse"), "own": own, "ref": kind,
               "phys": res[("physics", lf)].stat("rmse") if ("physics", lf) in res else nan,
               "ridge_res": res[("ridge_res", lf)].stat("rmse") if ("ridge_res", lf) in res else nan,
               "ridge_res_own": rr_own, "cov": lovo.stat("cov")}
        row["ratio"] = row["lovo"][0] / row["own"][0] if np.isfinite(row["own"][0]) else np.nan
        out.append(row)
    return out


def lovo_table(res, vehicles, cmd) -> list[str]:
    rows = lovo_rows(res, vehicles)
    if not rows:
        return []
    lines = ["## New car, no transducers: leave-one-vehicle-out (no upright)", "", _cmd(cmd), "",
             ("Damper-B-PINN trained on the train splits of the other five vehicles (early stopping on their val "
              "splits) and tested on the held-out vehicle's test split, its features computed from its own vehicle "
              "file and lookup table only (no label of it seen). Reference (*with its labels*): the FS car's own "
              "model; for a passenger car the pooled passenger model (trained with that car's train split and the "
              "other passenger cars'), or its own single-car model where `--own-models` ran it. Ridge on the "
              "physics residual the same way. RMSE all [N]; target: LOVO ≤ 1.3 × the reference."), "",
             ("| held-out vehicle | physics-only | ridge-residual with labels | ridge-residual LOVO | "
             "Damper-B-PINN with labels (reference) | Damper-B-PINN LOVO | LOVO / reference | LOVO coverage | "
             "≤ 1.3 × |"), "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ok = r["ratio"] <= 1.3 if np.isfinite(r["ratio"]) else None
        lines.append(f"| {r['vehicle']} | {fmt(r['phys'])} | {fmt(r['ridge_res_own'])} | {fmt(r['ridge_res'])} | "
                     f"{fmt(r['own'])} ({r['ref']}) | {fmt(r['lovo'])} | {r['ratio']:.2f} | {fmt(r['cov'], 3)} | "
                     f"{'–' if ok is None else ('**met**' if ok else '**missed**')} |")
    return lines + [""]


def _rm(res, m, fold, sel_key="all"):
    a = res.get((m, fold))
    return (np.nan, np.nan, 0) if a is None else a.stat("rmse", styles(a.ft)[sel_key])


def targets_table(res, vehicles, cmd) -> list[str]:
    """Issue 9's targets, met or missed, with the numbers (no upright unless the row says so)."""
    yes = lambda b: "–" if b is None else ("**met**" if b else "**missed**")
    f0 = SENSORS[0]
    rows = []
    fs, pa = f"fs_car@{f0}", f"passenger@{f0}"
    o = _rm(res, "ours", fs)
    ph = _rm(res, "physics", fs)
    if np.isfinite(o[0]) and np.isfinite(ph[0]):
        rows.append(("FS RMSE ≤ 0.5 × physics-only", f"{o[0]:.1f} vs {0.5 * ph[0]:.1f} (ratio {o[0] / ph[0]:.2f})",
                     o[0] <= 0.5 * ph[0]))
    others = [m for m in MAIN if m not in ("ours",)]
    for fold in (fs, "fs_car@upright", pa, "passenger@upright"):
        for st in ("all", "smooth", "aggr."):
            oo = _rm(res, "ours", fold, st)
            cands = [(_rm(res, m, fold, st)[0], m) for m in others if np.isfinite(_rm(res, m, fold, st)[0])]
            if not cands or not np.isfinite(oo[0]) or not fold.startswith("fs_car"):
                continue
            bst, who = min(cands)
            rows.append((f"FS ≤ 0.85 × best other method, `{fold}` {st} (best: {_label(who).strip('*')} {bst:.1f})",
                         f"{oo[0]:.1f} vs {0.85 * bst:.1f} (ratio {oo[0] / bst:.2f})", oo[0] <= 0.85 * bst))
    o, ph = _rm(res, "ours", pa), _rm(res, "physics", pa)
    if np.isfinite(o[0]) and np.isfinite(ph[0]):
        rows.append(("Passenger RMSE ≤ 0.7 × physics-only", (f"{o[0]:.1f} vs {0.7 * ph[0]:.1f} "
                     f"(ratio {o[0] / ph[0]:.2f})"), o[0] <= 0.7 * ph[0]))
    for fold in (fs, pa):
        a, p_ = res.get(("ours", fold)), res.get(("physics", fold))
        if a is None or p_ is None:
            continue
        worse = [a.ft.test_segs[i].name for i in range(len(a.ft.test_segs))
                 if a.stat("rmse", a.ft.te["seg"] == i)[0] > p_.stat("rmse", a.ft.te["seg"] == i)[0]]
        rows.append((f"every held-out segment RMSE ≤ physics-only, `{fold}`",
                     f"{len(worse)} of {len(a.ft.test_segs)} worse" + (f" ({', '.join(worse[:4])}"
                                                                        f"{', …' if len(worse) > 4 else ''})" if worse else ""),
                     not worse))
    for fold in (fs, pa):
        a = res.get(("ours", fold))
        if a is None:
            continue
        c = a.stat("cov")
        rows.append((f"95 % coverage in [0.93, 0.97], `{fold}`", f"{c[0]:.3f}", 0.93 <= c[0] <= 0.97))
        g = group_cov(a)
        bad = [f"{k} {v[0]:.3f}" for k, v in g.items() if not 0.90 <= v[0] <= 0.98]
        rows.append((f"coverage in [0.90, 0.98] per vehicle × style, `{fold}`",
                     f"{len(g) - len(bad)} of {len(g)} groups" + (f" (outside: {', '.join(bad)})" if bad else ""),
                     not bad))
    for fold in (fs, "fs_car@upright", pa, "passenger@upright"):
        for st in ("all", "smooth", "aggr."):
            ph, mc = _rm(res, "physics", fold, st), _rm(res, "math", fold, st)
            if np.isfinite(ph[0]) and np.isfinite(mc[0]) and st == "all":
                rows.append((f"physics-only better than the math channel, `{fold}`", f"{ph[0]:.2f} vs {mc[0]:.2f}",
                             ph[0] < mc[0]))
        a = res.get(("physics", fold))
        if a is not None:
            c = a.stat("cov")
            rows.append((f"physics band coverage in [0.93, 0.99], `{fold}`", f"{c[0]:.3f}", 0.93 <= c[0] <= 0.99))
    fr, o = _rm(res, "frac10", fs), _rm(res, "ours", fs)
    if np.isfinite(fr[0]) and np.isfinite(o[0]):
        rows.append(("10 % labelled ≤ 1.2 × fully labelled (FS)", (f"{fr[0]:.1f} vs {1.2 * o[0]:.1f} "
                     f"(ratio {fr[0] / o[0]:.2f})"), fr[0] <= 1.2 * o[0]))
    for r in lovo_rows(res, vehicles):
        if np.isfinite(r["ratio"]):
            rows.append((f"leave-one-vehicle-out ≤ 1.3 × the model that saw the car ({r['ref']}), {r['vehicle']}",
                         f"{r['lovo'][0]:.1f} vs {1.3 * r['own'][0]:.1f} (ratio {r['ratio']:.2f})", r["ratio"] <= 1.3))
    rows.append(("upright accelerometers lost mid-run: never MODEL worse than the no-upright column",
                 "runtime behaviour, not measured by this bench (see the estimator tests)", None))
    rows.append(("self-calibration: 2 mm offset recovered to ≤ 0.2 mm within 5 s",
                 "not measured by this bench: see the self-calibration section (`python -m tools.bench.selfcal`)",
                 None))
    n_met = sum(1 for r in rows if r[2] is True)
    n_miss = sum(1 for r in rows if r[2] is False)
    return ["## Targets (issue 9)", "", _cmd(cmd), "", f"{n_met} met, {n_miss} missed.", "",
            "| Target | Value | |", "|---|---|---|", *(f"| {a} | {b} | {yes(c)} |" for a, b, c in rows), ""]


SPEED_MARK = "<!-- speed -->"
FOREIGN_MARK = "<!-- sections written by other tools -->"
OWN_SECTIONS = ("Accuracy", "Passenger cars per car", "Uncertainty", "95 % coverage", "Training budget",
                "Per test segment", "Per FS test segment", "New car", "Targets", "Speed", "Notes")


def _foreign_sections(out: Path) -> str:
    """Sections of the existing results file that this bench does not write (e.g. the
    self-calibration table of tools.bench.selfcal): kept verbatim, in their order."""
    src = out if out.is_file() else None
    if src is None:
        return ""
    parts = ("\n" + src.read_text()).split("\n## ")[1:]
    keep = [p for p in parts if not p.startswith(OWN_SECTIONS)]
    return "".join("## " + p.rstrip("\n") + "\n\n" for p in keep)


def _keep_speed(out: Path) -> str:
    """The speed section is written by hand from `python -m tools.bench.bench_model`; keep it across runs."""
    default = ("`python -m tools.bench.bench_model` (onnxruntime, one window, 32 MC samples, 1 thread); "
               "figures not yet recorded.")
    src = out if out.is_file() else Path("docs/results.md")
    if not src.is_file():
        return default
    t = src.read_text()
    if "## Speed\n" not in t:
        return default
    body = t.split("## Speed\n", 1)[1].split("\n## ", 1)[0].strip()
    return body or default


def plots(res, img: Path) -> None:
    a = res.get(("ours", f"fs_car@{SENSORS[0]}"))
    if a is None:
        return
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ft, ours = a.ft, a.runs[0]
    te = ft.te
    img.mkdir(parents=True, exist_ok=True)
    for style in ("aggressive", "smooth"):
        idx = [i for i, s in enumerate(ft.test_segs) if (s.style == "smooth") == (style == "smooth")]
        if not idx:
            continue
        i = idx[0]
        sel = te["seg"] == i
        t = te["t"][sel] - te["t"][sel][0]
        fig, axs = plt.subplots(2, 2, figsize=(11, 6), sharex=True)
        for c, ax in enumerate(axs.ravel()):
            m, s = ours.mean[sel, c], ours.sigma[sel, c]
            ax.fill_between(t, m - 2 * s, m + 2 * s, color="tab:red", alpha=0.25, lw=0, label="±2σ")
            ax.plot(t, te["fz_true"][sel, c], color="goldenrod", ls="--", lw=1.2, label="truth")
            ax.plot(t, te["fz_phys"][sel, c], color="tab:blue", lw=0.7, alpha=0.8, label="physics-only")
            ax.plot(t, m, color="tab:red", lw=0.8, label="Damper-B-PINN")
            ax.set_title(("FL", "FR", "RL", "RR")[c])
            ax.set_ylabel("Fz [N]")
        axs[1, 0].set_xlabel("t [s]"), axs[1, 1].set_xlabel("t [s]")
        axs[0, 0].legend(fontsize=7, loc="upper right")
        fig.suptitle(f"{style} segment {ft.test_segs[i].name} (test split, no upright accelerometers)")
        fig.tight_layout()
        fig.savefig(img / f"results_{style}.png", dpi=110)
        plt.close(fig)


if __name__ == "__main__":
    from fsae_wheelload.cli.common import guard  # user errors: one line, exit 3 (README)

    sys.exit(guard("python -m tools.bench.accuracy", main))
