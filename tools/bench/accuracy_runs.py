"""The accuracy bench's independent trainings: one function, (method, seed, fold) -> RunResult.

Everything `python -m tools.bench.accuracy` learns goes through `run_one`, which is pure
given its arguments (data folder, vehicle files, budget): it loads what the fold needs,
trains or fits the method with the seed, predicts the fold's test rows and writes the
result to ``<runs>/<fold>/<method>-s<seed>.npz`` (+ ``.json``). A second call with the
same arguments reads that file instead of training, so a crashed or partial bench
resumes; `tools.bench.accuracy` hands the calls to the offline engine (dask) as `run_info`.

Folds (the training set, the test set and the sensor set):

* ``<car>@<sensors>``: train/val on that vehicle's own splits, test on its test split
  (fs_car is the mission's car; each passenger car's own model is the LOVO reference);
* ``passenger@<sensors>``: train/val pooled over the five passenger cars, test on their
  pooled test splits (each car's rows computed with its own vehicle file and table);
* ``lovo-<car>@<sensors>``: train/val pooled over the *other* five vehicles, test on
  <car> with its own vehicle file and lookup table only (a new car without transducers:
  no labels of it are seen, early stopping uses the other cars' val splits).

Sensor sets: ``no_upright`` (the default FS logger: the UprightAccel frames 0x106,
logical channels upright_accel_*, are treated as absent at load time) and ``upright``.
Nothing here looks at the test split except to predict it.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import json
import math
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from fsae_wheelload.backend import PhysicsBackend
from fsae_wheelload.features import ModelInputs
from fsae_wheelload.physics.lut import lut_for
from fsae_wheelload.physics.vehicle import load_vehicle
from fsae_wheelload.window import UPRIGHT_CHANNELS
from tools.train import data as D

VEHICLES = ("fs_car", "compact", "sedan", "sports_car", "suv", "van")
PASSENGER = VEHICLES[1:]
SENSOR_SETS = {"no_upright": UPRIGHT_CHANNELS, "upright": ()}  # name -> channels absent at load time
RAW = ("x_d", "v_d", "x_a", "accel", "gyro", "speed")  # raw logger channels (upright_accel added when fitted)
RUNS_VERSION = 1  # bump when a method's definition changes: old cached runs are then ignored


@dataclass(frozen=True)
class Fold:
    kind: str  # "car" | "passenger" | "lovo"
    vehicle: str  # the test vehicle ("car", "lovo"); "" for "passenger"
    sensors: str = "no_upright"

    @property
    def name(self) -> str:
        head = {"car": self.vehicle, "passenger": "passenger", "lovo": f"lovo-{self.vehicle}"}[self.kind]
        return f"{head}@{self.sensors}"

    @staticmethod
    def parse(name: str) -> Fold:
        head, sensors = name.split("@")
        if head == "passenger":
            return Fold("passenger", "", sensors)
        if head.startswith("lovo-"):
            return Fold("lovo", head[5:], sensors)
        return Fold("car", head, sensors)

    def train_vehicles(self, vehicles: tuple[str, ...] = VEHICLES) -> tuple[str, ...]:
        if self.kind == "car":
            return (self.vehicle,)
        if self.kind == "passenger":
            return tuple(v for v in vehicles if v in PASSENGER)
        return tuple(v for v in vehicles if v != self.vehicle)

    def test_vehicles(self, vehicles: tuple[str, ...] = VEHICLES) -> tuple[str, ...]:
        return tuple(v for v in vehicles if v in PASSENGER) if self.kind == "passenger" else (self.vehicle,)


@dataclass(frozen=True)
class Budget:
    """Optimisation budget, the same for every learned method (ensemble members included)."""

    max_steps: int = 20000  # the cap; the bench reports steps used against it
    eval_every: int = 250
    # "converged": the val RMSE has not improved by 1 % in `patience` evaluations (1000 steps). Measured on
    # the FS car: stopping there costs ~2 % of val RMSE against running 10k steps to a 0.1 N plateau,
    # and halves the run time (the full bench must fit ~40 min on 2 cores).
    patience: int = 4
    min_delta_rel: float = 0.01
    batch: int = 512
    train_stride: int = 2
    val_stride: int = 4
    test_segments: int = 0  # 0 = every test segment; --quick: the first few per vehicle
    ensemble: int = 5
    mc_samples: int = 32
    physics_weight: float | None = None  # the physics term's weight of every PINN method; None: TrainConfig's


@dataclass(frozen=True)
class Env:
    data: str = "data/sim"
    models: str = "models"
    cache: str = "data/cache"
    runs: str = "data/bench/runs"
    budget: Budget = Budget()
    vehicles: tuple[str, ...] = VEHICLES
    threads: int = 1


@dataclass
class RunResult:
    method: str
    seed: int
    fold: str
    mean: np.ndarray  # (N,4) test rows of the fold, in `FoldData.te` order
    sigma: np.ndarray  # (N,4)
    info: dict  # steps, cap, stopped, best_val_rmse, seconds, us_per_window, note, cached


# ------------------------------------------------------------------ data
_DISCOVERED: dict = {}  # data dir -> [Segment] (no arrays), per process
_SEGS: dict = {}  # (env paths, vehicle, sensors) -> (loader, [Segment]), arrays loaded on demand
_FOLDS: dict = {}
FLOAT32 = ("features", "dpc_now", "dpc_prev", "fz_basic", "f_vert", "accel", "gyro", "x_d", "v_d", "x_a",
           "upright_accel", "speed")  # inputs the networks read as float32 anyway: half the memory


def vehicle_segments(env: Env, vehicle: str, sensors: str, splits: tuple[str, ...] = ("train", "val", "test")):
    """(loader, segments of `vehicle`) with arrays loaded for `splits` (cached .npz, decoded once)."""
    key = (env.data, env.models, env.cache, vehicle, sensors)
    if key not in _SEGS:
        if env.data not in _DISCOVERED:
            _DISCOVERED[env.data] = D.discover(env.data)
        v = load_vehicle(Path(env.models) / vehicle / "vehicle.toml")
        loader = make_loader(v, env.cache, sensors)
        segs = [replace(s, manifest=dict(s.manifest), arrays={}) for s in D.select(_DISCOVERED[env.data], vehicle)]
        _SEGS[key] = (loader, segs)
    loader, segs = _SEGS[key]
    for s in segs:
        if s.split in splits and not s.arrays:
            loader.load(s)
            s.arrays = {k: (a.astype(np.float32) if k in FLOAT32 else a) for k, a in s.arrays.items()}
    return loader, [s for s in segs if s.split in splits]


def make_loader(vehicle, cache: str, sensors: str) -> D.Loader:
    """A Loader that treats the sensor set's absent channels as never logged."""
    params = inspect.signature(D.Loader).parameters
    if "drop" in params:
        return D.Loader(vehicle, lut_for(vehicle), cache, drop=SENSOR_SETS[sensors])
    if "sensor_set" in params:  # sensor sets as data (fsae_wheelload.sensor_set)
        from fsae_wheelload import sensor_set as S
        base = S.from_vehicle(vehicle)
        keep = lambda cs: tuple(c for c in cs if c not in UPRIGHT_CHANNELS)
        ss = replace(base, required=keep(base.required), optional=keep(base.optional)
                     + (() if sensors == "no_upright" else UPRIGHT_CHANNELS))
        return D.Loader(vehicle, lut_for(vehicle), cache, sensor_set=ss)
    raise TypeError("tools.train.data.Loader takes neither drop= nor sensor_set=: cannot choose a sensor set")


def _release(keep: set) -> None:
    """Drop the arrays of every (vehicle, sensors) not in `keep` (one fold's data at a time)."""
    for key, (_, segs) in _SEGS.items():
        if key[3:] not in keep:
            for s in segs:
                s.arrays = {}


def _cat(ds: list[dict], nsegs: list[int]) -> dict:
    out, off = {}, 0
    for d, n in zip(ds, nsegs):
        for k, v in d.items():
            out.setdefault(k, []).append(v + off if k == "seg" else v)
        off += n
    return {k: np.concatenate(v) for k, v in out.items()}


@dataclass
class FoldTest:
    """A fold's test rows: what the tables need (the bench's main process loads only these)."""

    fold: Fold
    loaders: dict
    test_segs: list
    te: dict
    te_vehicle: np.ndarray  # (N,) index into fold.test_vehicles() per test row
    vehicles: tuple[str, ...]  # fold.test_vehicles(), in te_vehicle's order


def fold_test(env: Env, fold: Fold) -> FoldTest:
    b = env.budget
    loaders, test_segs, tes, te_vehicle = {}, [], [], []
    vehicles = fold.test_vehicles(env.vehicles)
    for i, v in enumerate(vehicles):
        loaders[v], segs = vehicle_segments(env, v, fold.sensors, ("test",))
        ts = [s for s in segs if s.has_truth]
        if b.test_segments:
            ts = _spread(ts, b.test_segments)
        if not ts:
            continue
        t = D.stack(ts)
        tes.append(t)
        te_vehicle.append(np.full(len(t["t"]), i))
        test_segs.append(ts)
    if not tes:
        raise FileNotFoundError(f"{env.data}: fold {fold.name} has no labelled test segments")
    te = _cat(tes, [len(x) for x in test_segs])
    return FoldTest(fold, loaders, [s for x in test_segs for s in x], te, np.concatenate(te_vehicle), vehicles)


@dataclass
class FoldData(FoldTest):
    by: dict = None  # split -> [Segment] pooled over the fold's train vehicles (train, val)
    tr: dict = None
    va: dict = None


def fold_data(env: Env, fold: Fold) -> FoldData:
    """Stacked train/val/test rows of a fold (memoised per process, one fold at a time)."""
    key = (env, fold)
    if key in _FOLDS:
        return _FOLDS[key]
    _FOLDS.clear()
    need = {(v, fold.sensors) for v in fold.train_vehicles(env.vehicles) + fold.test_vehicles(env.vehicles)}
    _release(need)
    b = env.budget
    ft = fold_test(env, fold)
    by = {"train": [], "val": []}
    loaders = dict(ft.loaders)
    for v in fold.train_vehicles(env.vehicles):
        loaders[v], segs = vehicle_segments(env, v, fold.sensors, ("train", "val"))
        for k in by:
            by[k] += [s for s in segs if s.split == k]
    if not by["train"] or not by["val"]:
        raise FileNotFoundError(f"{env.data}: fold {fold.name} has no train or no val segments")
    fd = FoldData(fold, loaders, ft.test_segs, ft.te, ft.te_vehicle, ft.vehicles, by,
                  D.stack(by["train"], stride=b.train_stride), D.stack(by["val"], stride=b.val_stride))
    _FOLDS[key] = fd
    return fd


def _spread(segs: list, n: int) -> list:
    """n segments spread over styles (quick runs): alternate aggressive / smooth."""
    ag = [s for s in segs if s.style != "smooth"]
    sm = [s for s in segs if s.style == "smooth"]
    out = []
    while len(out) < min(n, len(segs)):
        for lst in (ag, sm):
            if lst and len(out) < n:
                out.append(lst.pop(0))
    return out


def has_upright(fold: Fold) -> bool:
    return not SENSOR_SETS[fold.sensors]


def raw_channels(d: dict, upright: bool) -> np.ndarray:
    """The logger's raw channels per row (+ the upright accelerometers where the sensor set has them)."""
    cols = [d[k] if d[k].ndim == 2 else d[k][:, None] for k in RAW]
    if upright:
        if "upright_accel" in d:
            cols.append(d["upright_accel"])
        else:  # only as model features
            from fsae_wheelload.features import FEATURE_NAMES
            idx = [i for i, n in enumerate(FEATURE_NAMES) if n.startswith("upright_accel")]
            cols.append(d["features"][:, idx])
    return np.nan_to_num(np.concatenate(cols, 1))


# ------------------------------------------------------------------ cache
def run_path(env: Env, method: str, seed: int, fold: Fold) -> Path:
    return Path(env.runs) / fold.name / f"{method}-s{seed}.npz"


CODE = ("tools/train/train.py", "tools/train/losses.py", "tools/train/network.py", "tools/train/data.py",
        "tools/train/ridge_skip.py", "tools/train/lean_head.py", "tools/train/export.py",
        "fsae_wheelload/features.py", "fsae_wheelload/window.py", "fsae_wheelload/onnx_model.py",
        "fsae_wheelload/timebase.py", "fsae_wheelload/backend.py", "fsae_wheelload/sensor_set.py",
        "fsae_wheelload/history.py",
        "tools/bench/accuracy_methods.py", "tools/bench/accuracy_runs.py",
        *(f"models/{v}/physics_band.json" for v in ("fs_car", "compact", "sedan", "sports_car", "suv", "van")))


@functools.lru_cache(maxsize=1)
def code_hash() -> str:
    """Hash of the code a run depends on: a changed model or feature makes old runs stale (read once
    per process, so a file edited during a bench does not relabel runs made by the old code)."""
    root = Path(__file__).resolve().parents[2]
    h = hashlib.sha256()
    for f in CODE:
        p = root / f
        h.update(p.read_bytes() if p.is_file() else b"-")
    return h.hexdigest()[:16]


def _fingerprint(env: Env, method: str) -> dict:
    fp = {"runs_version": RUNS_VERSION, "budget": asdict(env.budget), "data": env.data,
          "cache_version": D.CACHE_VERSION, "method": method, "code": code_hash(), "vehicles": list(env.vehicles)}
    return json.loads(json.dumps(fp, default=str))


def load_cached(env: Env, method: str, seed: int, fold: Fold) -> RunResult | None:
    p = run_path(env, method, seed, fold)
    j = p.with_suffix(".json")
    if not (p.is_file() and j.is_file()):
        return None
    info = json.loads(j.read_text())
    if info.get("fingerprint") != _fingerprint(env, method):
        return None
    with np.load(p) as z:
        return RunResult(method, seed, fold.name, z["mean"].astype(float), z["sigma"].astype(float),
                         {**info, "cached": True})


def save(env: Env, r: RunResult, fold: Fold) -> None:
    p = run_path(env, r.method, r.seed, fold)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.stem + f".tmp{os.getpid()}.npz")
    np.savez_compressed(tmp, mean=r.mean.astype(np.float32), sigma=r.sigma.astype(np.float32))
    tmp.replace(p)
    info = {**r.info, "fingerprint": _fingerprint(env, r.method)}
    p.with_suffix(".json").write_text(json.dumps(info, indent=1, default=float))


# ------------------------------------------------------------------ the one entry point
def run_one(method: str, seed: int, fold: Fold | str, env: Env = Env()) -> RunResult:
    """Train/fit `method` with `seed` on `fold`, predict its test rows; cached on disk."""
    fold = Fold.parse(fold) if isinstance(fold, str) else fold
    hit = load_cached(env, method, seed, fold)
    if hit is not None:
        return hit
    import torch
    torch.set_num_threads(env.threads)
    from . import accuracy_methods as M
    t0, c0 = time.time(), time.process_time()
    meth = M.METHODS[method]
    fd = fold_data(env, fold) if meth.needs_train else fold_test(env, fold)
    mean, sigma, info = meth.run(fd, seed, env)
    # cpu_seconds (this process, data loading included): what the run costs on an idle core
    info = {"seconds": time.time() - t0, "cpu_seconds": time.process_time() - c0, "cap": env.budget.max_steps,
            **info, "cached": False, "rows": len(fd.te["t"]), "started_unix": t0, "finished_unix": time.time()}
    r = RunResult(method, seed, fold.name, np.asarray(mean, float), np.asarray(sigma, float), info)
    save(env, r, fold)
    return r


def run_info(method: str, seed: int, fold: str, env: Env) -> dict:
    """`run_one` as an engine task (fsae_wheelload.engine): the run is cached on disk by the worker,
    only its info dict travels back (the arrays are read from the cache when the tables are made)."""
    return run_one(method, seed, fold, env).info


def physics_band(fd: FoldTest) -> tuple[np.ndarray, np.ndarray]:
    """Physics-only Fz and its band: each test vehicle's calibrated band (physics_band.json, fitted on
    val, one band per sensor set, picked per row by the presence mask) where the runtime has one (PhysicsBackend.for_vehicle), else PhysicsBackend's defaults."""
    ms, ss = [], []
    for i, v in enumerate(fd.vehicles):
        sel = fd.te_vehicle == i
        if not sel.any():
            continue
        be = (PhysicsBackend.for_vehicle(fd.loaders[v].vehicle.path) if hasattr(PhysicsBackend, "for_vehicle")
              else PhysicsBackend())
        te = {k: a[sel] for k, a in fd.te.items()}
        out = be.predict(ModelInputs(te["features"], te["dpc_now"], te["dpc_prev"], te["fz_phys"], te["valid"],
                                     te["mask"]))  # the mask picks the band with or without upright accelerometers
        ms.append(out.mean), ss.append(out.sigma)
    return np.concatenate(ms), np.concatenate(ss)


def label_fraction(segs: list, fraction: float, seed: int) -> list:
    """Copies of `segs` with only `fraction` of them labelled (seeded; at least one)."""
    lab = [i for i, s in enumerate(segs) if s.labelled]
    rng = np.random.default_rng(seed)
    keep = set(rng.choice(lab, size=max(1, round(fraction * len(lab))), replace=False).tolist()) if lab else set()
    return [replace(s, labelled=i in keep) for i, s in enumerate(segs)]


def us_per_window(seconds: float, n: int) -> float:
    return 1e6 * seconds / max(n, 1) if math.isfinite(seconds) else float("nan")
