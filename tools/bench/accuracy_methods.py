"""The accuracy bench's methods: each one `run(FoldData, seed, Env) -> (mean, sigma, info)`.

Training-free: the basic whole-vehicle model, physics-only linkage, the race engineer's
math channel. Fitted in closed form: ridge on a causal window of the raw channels and
ridge on the physics residual (window length and lambda chosen on val). Learned with the
library's `tools.train.train.fit` (same budget for all, `accuracy_runs.Budget`): data-only
MLP, LSTM (here, same step/eval/patience rules), deterministic PINN, deep ensemble (a
combiner of deterministic-PINN runs with seeds s, s+100, ...), the Damper-B-PINN and its
ablations.
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch

from fsae_wheelload.features import ModelInputs
from fsae_wheelload.onnx_model import OnnxBackend, lut_hash
from tools.train import data as D
from tools.train.export import export_onnx
from tools.train.train import PHYSICS_FEATURES, TrainConfig, data_only_mask, default_config, fit, predict

from .accuracy_runs import Env, FoldData, has_upright, label_fraction, physics_band, raw_channels, run_one

BAND_FLOOR, BAND_REL = 40.0, 0.06  # PhysicsBackend's band, also given to the other training-free methods
RIDGE_WINDOWS = (0, 5, 10, 25, 50, 100)  # causal window lengths tried on val [samples at 500 Hz: 0..200 ms]
RIDGE_TAPS = 8  # at most this many lags per window, evenly spread over it
RIDGE_LAMBDAS = tuple(10.0 ** np.arange(-7, 1))  # ridge penalty relative to the standardised Gram diagonal


@dataclass(frozen=True)
class Method:
    key: str
    label: str
    group: str  # "training-free" | "fitted" | "learned" | "ours" | "ablation"
    run: Callable
    seeded: bool = True  # False: deterministic, one run serves every seed
    lovo: bool = False  # can run on a car it has no labels of
    deps: Callable | None = None  # (seed, env) -> [(method, seed)] to run first
    needs_train: bool = True  # False: a combiner of other runs, needs only the fold's test rows


def _band(m: np.ndarray) -> np.ndarray:
    return BAND_FLOOR + BAND_REL * np.abs(m)


def _per_vehicle(fd: FoldData, fn) -> np.ndarray:
    """fn(loader, test rows of one vehicle) over the fold's test vehicles, in row order."""
    out = []
    for i, v in enumerate(fd.vehicles):
        sel = fd.te_vehicle == i
        if sel.any():
            out.append(fn(fd.loaders[v], {k: a[sel] for k, a in fd.te.items()}))
    return np.concatenate(out)


def _timed(fn, n: int):
    t = time.perf_counter()
    out = fn()
    return out, 1e6 * (time.perf_counter() - t) / max(n, 1)


# ------------------------------------------------------------------ training-free
def run_basic(fd, seed, env):
    m, us = _timed(lambda: _per_vehicle(fd, lambda ld, d: ld.basic.fz(d["accel"], d["speed"])), len(fd.te["t"]))
    return m, _band(m), {"us_per_window": us, "note": "load transfer from the IMU, each car's own vehicle file; "
                         "sigma = physics band (40 N + 6 %)"}


def run_physics(fd, seed, env):
    m, s = physics_band(fd)
    return m, s, {"us_per_window": float("nan"), "note": "linkage statics, each car's own linkage and table; "
                  "sigma = each car's PhysicsBackend band (physics_band.json); cost: see bench_model"}


def math_channel(loader, d: dict) -> np.ndarray:
    """Race engineer's channel: spring+damper+bump force x constant motion ratio + ARB + m_u a_z.

    Ratios are the design-position slopes of the kinematics (dx_d/dz, dphi/dz); no statics.
    """
    m = loader.linkage
    lut = m.lut
    nd, na = lut.shape
    i0 = int(np.argmin(np.abs(np.linspace(lut.xd_min[0], lut.xd_max[0], nd))))
    tab = lut.table[:, :, na // 2]  # (4, nd, F)
    z = lut.field(tab, "wheel_travel")
    phi = lut.field(tab, "carrier_angle") * m.k.carrier_sign[:, None]
    xd = np.stack([np.linspace(lut.xd_min[c], lut.xd_max[c], nd) for c in range(4)])
    j = np.clip(i0, 1, nd - 2)
    dz = (z[:, j + 1] - z[:, j - 1]) / (xd[:, j + 1] - xd[:, j - 1])  # dz/dx_d
    dphi = (phi[:, j + 1] - phi[:, j - 1]) / (xd[:, j + 1] - xd[:, j - 1])
    mr = 1.0 / dz  # force ratio dx_d/dz
    f_axis = m.damper_axis_force(d["x_d"], d["v_d"])
    phic = d["x_d"] * dphi  # linearised carrier angle, compression +
    twist = phic - phic[:, [1, 0, 3, 2]]
    arb = m.arb * twist * dphi * mr  # bar force at the wheel
    return np.maximum(f_axis * mr + arb + m.m_u * np.nan_to_num(d["accel"][:, 2:3]), 0.0)


def run_math(fd, seed, env):
    m, us = _timed(lambda: _per_vehicle(fd, math_channel), len(fd.te["t"]))
    return m, _band(m), {"us_per_window": us, "note": "constant motion ratios, no statics; each car's own ratios"}


# ------------------------------------------------------------------ ridge (closed form, tuned on val)
def window_lags(length: int) -> np.ndarray:
    return np.unique(np.round(np.linspace(0, length, min(length, RIDGE_TAPS - 1) + 1)).astype(int))


def _design(seg, rows: np.ndarray, lags: np.ndarray, upright: bool, residual: bool, stats) -> np.ndarray:
    """[causal window of the standardised raw channels, (physics features), 1] at `rows`."""
    mu, sd, pmu, psd = stats
    a = seg.arrays
    x = (raw_channels(a, upright) - mu) / sd
    cols = [x[np.maximum(rows - lag, 0)] for lag in lags]
    if residual:  # the physics features at this row (Fz, damper-axis force, gains, wheel travel)
        cols.append((np.nan_to_num(_phys(a)[rows]) - pmu) / psd)
    return np.concatenate(cols + [np.ones((len(rows), 1))], 1)


def _phys(a: dict) -> np.ndarray:
    return a["features"][:, list(PHYSICS_FEATURES)]


def _rows(seg, stride: int) -> np.ndarray:
    return np.flatnonzero(seg.arrays["valid"].astype(bool))[::stride]


def _target(seg, rows, residual: bool) -> np.ndarray:
    y = seg.arrays["fz_true"][rows]
    return y - seg.arrays["fz_phys"][rows] if residual else y


class _Gram:
    """Accumulated [X 1]'[X 1], [X 1]'y, y'y over segments (no design matrix in memory)."""

    def __init__(self):
        self.g = self.b = self.yy = None
        self.n = 0

    def add(self, x: np.ndarray, y: np.ndarray) -> None:
        ok = np.isfinite(y).all(1)
        x, y = x[ok], y[ok]
        if self.g is None:
            self.g, self.b, self.yy = x.T @ x, x.T @ y, (y * y).sum(0)
        else:
            self.g += x.T @ x
            self.b += x.T @ y
            self.yy += (y * y).sum(0)
        self.n += len(y)


def ridge_tuned(train_segs, val_segs, test_segs, upright: bool, residual: bool, env: Env):
    """Ridge on a causal window of the raw channels (+ physics features and target Fz - Fz_phys
    when `residual`): window length and lambda by val RMSE; sigma = val residual sd per corner."""
    b = env.budget
    raw = np.concatenate([raw_channels(s.arrays, upright)[_rows(s, b.train_stride)] for s in train_segs])
    phys = np.nan_to_num(np.concatenate([_phys(s.arrays)[_rows(s, b.train_stride)] for s in train_segs]))
    stats = (raw.mean(0), raw.std(0) + 1e-9, phys.mean(0), phys.std(0) + 1e-9)
    del raw, phys
    best = None
    for length in RIDGE_WINDOWS:
        lags = window_lags(length)
        gt, gv = _Gram(), _Gram()
        for segs, g, st in ((train_segs, gt, b.train_stride), (val_segs, gv, b.val_stride)):
            for s in segs:
                r = _rows(s, st)
                g.add(_design(s, r, lags, upright, residual, stats), _target(s, r, residual))
        dsd = np.sqrt(np.maximum(np.diag(gt.g) / gt.n - (gt.g[-1] / gt.n) ** 2, 1e-12))
        dsd[-1] = 0.0  # intercept not penalised
        for lam in RIDGE_LAMBDAS:
            w = np.linalg.solve(gt.g + lam * gt.n * np.diag(dsd ** 2) + 1e-9 * np.eye(len(dsd)), gt.b)
            sse = np.einsum("pc,pq,qc->c", w, gv.g, w) - 2 * np.einsum("pc,pc->c", w, gv.b) + gv.yy
            e = float(np.sqrt(max(sse.sum(), 0.0) / (4 * max(gv.n, 1))))
            if best is None or e < best[0]:
                best = (e, length, lam, w, np.sqrt(np.maximum(sse, 0.0) / max(gv.n, 1)))
    e, length, lam, w, res_sd = best
    lags = window_lags(length)

    def pred():
        out = []
        for s in test_segs:
            r = _rows(s, 1)
            p = _design(s, r, lags, upright, residual, stats) @ w
            out.append(p + s.arrays["fz_phys"][r] if residual else p)
        return np.concatenate(out)
    n = sum(len(_rows(s, 1)) for s in test_segs)
    m, us = _timed(pred, n)
    return m, np.broadcast_to(res_sd, m.shape).copy(), {
        "window_ms": 2.0 * length, "lags": len(lags), "lambda": lam, "best_val_rmse": e, "us_per_window": us,
        "n_features": int(w.shape[0] - 1)}


def _by_vehicle(segs) -> dict:
    out: dict = {}
    for s in segs:
        out.setdefault(s.vehicle, []).append(s)
    return out


def run_ridge(fd, seed, env):
    """Raw channels carry no car identity: fitted per test vehicle on its own train/val."""
    tr, va = _by_vehicle(fd.by["train"]), _by_vehicle(fd.by["val"])
    te = _by_vehicle(fd.test_segs)
    ms, ss, notes, us = [], [], [], []
    for v in dict.fromkeys(s.vehicle for s in fd.test_segs):
        m, s, info = ridge_tuned(tr[v], va[v], te[v], has_upright(fd.fold), False, env)
        ms.append(m), ss.append(s), us.append(info["us_per_window"])
        notes.append(f"{info['window_ms']:.0f} ms/{info['lags']} lags, lambda {info['lambda']:.0e}")
    return np.concatenate(ms), np.concatenate(ss), {
        "us_per_window": float(np.mean(us)), "note": "window and lambda on val" + (
            "" if len(notes) == 1 else " per car") + ": " + "; ".join(notes)}


def run_ridge_res(fd, seed, env):
    """Physics Fz + a linear correction: one fit over the fold's train vehicles (the physics
    features carry the car), so it also runs leave-one-vehicle-out."""
    m, s, info = ridge_tuned(fd.by["train"], fd.by["val"], fd.test_segs, has_upright(fd.fold), True, env)
    return m, s, {**info, "note": f"window {info['window_ms']:.0f} ms/{info['lags']} lags + physics features, "
                  f"lambda {info['lambda']:.0e} on val"}


# ------------------------------------------------------------------ learned
def train_config(env: Env, seed: int, **kw) -> TrainConfig:
    """The bench budget as a TrainConfig (fields the library no longer has are left out)."""
    b = env.budget
    base = {"max_steps": b.max_steps, "eval_every": b.eval_every, "patience": b.patience, "batch": b.batch,
            "min_delta_rel": b.min_delta_rel, "max_minutes": math.inf, "seed": seed}
    if b.physics_weight is not None:  # --physics-weight; a method's own value (the data-only MLP's 0) stays
        base["physics_weight"] = b.physics_weight
    kw = {**base, **kw}
    fields = TrainConfig.__dataclass_fields__
    return TrainConfig(**{k: v for k, v in kw.items() if k in fields})


def _hist_info(h: dict, cap: int) -> dict:
    return {"steps": int(h["steps"]), "cap": cap, "stopped": h["stopped"],
            "best_val_rmse": float(h["best_val_rmse"]), "train_seconds": float(h.get("seconds", float("nan"))),
            "val_curve": [[int(a), round(float(b), 2)] for a, b in zip(h.get("step", []), h.get("val_rmse", []))]}


def _fit_predict(fd, seed, env, cfg, tc, tr=None, va=None, note=""):
    net, h = fit(cfg, fd.tr if tr is None else tr, fd.va if va is None else va, tc, progress=False)
    (m, s), us = _timed(lambda: predict(net, fd.te, tc.base, k=env.budget.mc_samples, seed=seed), len(fd.te["t"]))
    return m, s, {**_hist_info(h, tc.max_steps), "us_per_window": us,
                  "note": (note + "; " if note else "") + f"torch, {env.budget.mc_samples} MC samples"}


# The baselines are the paper's: no linear skip, no MLP bound and no linear blend target (options of ours).
PAPER_BASE = {"linear_skip": False, "mlp_bound": 0.0, "linear_target": False}


def ours_config(fd, **kw):
    """The Damper-B-PINN's configuration on this fold, as `python -m tools.train` builds it: the linear part
    (train.ONE_VEHICLE) on a one-vehicle fold only (a pooled or leave-one-vehicle-out model keeps physics-only
    as its target: a linear fit to several cars extrapolates badly on each and on a new one, docs/model.md)."""
    return replace(default_config(one_vehicle=fd.fold.kind == "car"), **kw)


def run_mlp(fd, seed, env):
    cfg = replace(default_config(), residual=False, dpc=False, bayes=False, dropout="none",
                  feature_mask=data_only_mask(), **PAPER_BASE)
    return _fit_predict(fd, seed, env, cfg, train_config(env, seed, physics_weight=0.0),
                        note="raw channels only, no physics loss")


def run_det(fd, seed, env):
    cfg = replace(default_config(), bayes=False, dropout="none", dpc=False, **PAPER_BASE)
    return _fit_predict(fd, seed, env, cfg, train_config(env, seed), note="physics loss, no Bayes/DPC/dropout")


def ensemble_seeds(seed: int, env: Env) -> list[int]:
    return [seed + 100 * k for k in range(env.budget.ensemble)]


def run_ensemble(fd, seed, env):
    outs = [run_one("det", s, fd.fold, env) for s in ensemble_seeds(seed, env)]
    mu = np.mean([o.mean for o in outs], 0)
    var = np.var([o.mean for o in outs], 0) + np.mean([o.sigma ** 2 for o in outs], 0)
    return mu, np.sqrt(var), {
        "steps": int(sum(o.info["steps"] for o in outs)), "cap": env.budget.max_steps * len(outs),
        "member_steps": [o.info["steps"] for o in outs], "stopped": "/".join(o.info["stopped"] for o in outs),
        "best_val_rmse": float("nan"), "us_per_window": float(sum(o.info["us_per_window"] for o in outs)),
        "note": f"{len(outs)} det. PINNs, seeds {'/'.join(map(str, ensemble_seeds(seed, env)))}"}


def run_ours(fd, seed, env):
    """The Damper-B-PINN; on a single-vehicle fold through the shipped path (ONNX + OnnxBackend)."""
    tc = train_config(env, seed)
    if fd.fold.kind != "car":
        return _fit_predict(fd, seed, env, ours_config(fd), tc,
                            note="pooled training, no single vehicle hash for OnnxBackend")
    net, h = fit(ours_config(fd), fd.tr, fd.va, tc, progress=False)
    loader = fd.loaders[fd.fold.vehicle]
    te = fd.te
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.onnx"
        export_onnx(net, path, n_samples=env.budget.mc_samples, vehicle_hash=loader.vehicle.file_hash,
                    lut_hash=lut_hash(loader.lut),
                    training_data_hash=D.data_hash(fd.by["train"] + fd.by["val"] + fd.test_segs))
        be = OnnxBackend(path, loader.vehicle, loader.lut, n_samples=env.budget.mc_samples, seed=seed)

        def run_be():
            ms, ss = [], []
            for i in range(0, len(te["t"]), 4096):
                sl = slice(i, i + 4096)
                o = be.predict(model_inputs_of(te, sl))
                ms.append(o.mean), ss.append(o.sigma)
            return np.concatenate(ms), np.concatenate(ss)
        (m, s), us = _timed(run_be, len(te["t"]))
    return m, s, {**_hist_info(h, tc.max_steps), "us_per_window": us,
                  "note": f"ONNX + onnxruntime, {env.budget.mc_samples} MC samples"}


def model_inputs_of(d: dict, sl: slice) -> ModelInputs:
    """ModelInputs of stacked rows (whichever optional fields - presence mask, history - this runtime has)."""
    names = [f.name for f in fields(ModelInputs)]
    return ModelInputs(**{k: d[k][sl] for k in names if k in d})


def _ablation(**cfg_kw):
    def run(fd, seed, env):
        return _fit_predict(fd, seed, env, ours_config(fd, **cfg_kw), train_config(env, seed))
    return run


def run_basic_phys(fd, seed, env):
    """Residual on and physics loss from the basic whole-vehicle model; no linkage feature at all."""
    cfg = ours_config(fd, feature_mask=data_only_mask())
    return _fit_predict(fd, seed, env, cfg, train_config(env, seed, base="basic"),
                        note="no linkage features; residual on / physics loss from the basic model")


LABELLED_FRACTION = 0.1


def run_frac(fd, seed, env):
    """10 % of the train segments labelled (rest: physics collocation only) and early stopping on a
    val split labelled at the same fraction (seeded by `seed`)."""
    b = env.budget
    trs = label_fraction(fd.by["train"], LABELLED_FRACTION, seed)
    vas = label_fraction(fd.by["val"], LABELLED_FRACTION, seed + 7919)
    tr, va = D.stack(trs, stride=b.train_stride), D.stack(vas, stride=b.val_stride)
    n_tr, n_va = sum(s.labelled for s in trs), sum(s.labelled for s in vas)
    return _fit_predict(fd, seed, env, ours_config(fd), train_config(env, seed), tr, va,
                        note=f"{n_tr}/{len(trs)} train and {n_va}/{len(vas)} val segments labelled")


# ------------------------------------------------------------------ LSTM (same budget rules as fit)
class LSTMNet(torch.nn.Module):
    def __init__(self, n_in, hidden, mu, sd, ymu, ysd):
        super().__init__()
        self.lstm = torch.nn.LSTM(n_in, hidden, batch_first=True)
        self.head = torch.nn.Linear(hidden, 8)
        for k, v in (("mu", mu), ("sd", sd), ("ymu", ymu), ("ysd", ysd)):
            self.register_buffer(k, torch.tensor(v, dtype=torch.float32))

    def forward(self, x):
        h, _ = self.lstm((x - self.mu) / self.sd)
        o = self.head(h[:, -1])
        return self.ymu + self.ysd * o[:, :4], torch.exp(torch.clamp(o[:, 4:], -8, 4)) * self.ysd


LSTM_T, LSTM_STEP, LSTM_HIDDEN, LSTM_LR = 16, 3, 32, 3e-3  # 16 steps x 6 ms = 90 ms of history


def seq_windows(segs, stride=1, upright=False):
    xs, ys = [], []
    for s in segs:
        a = s.arrays
        x = raw_channels(a, upright)
        rows = np.flatnonzero(a["valid"].astype(bool))[::stride]
        idx = rows[:, None] - LSTM_STEP * np.arange(LSTM_T - 1, -1, -1)[None, :]
        xs.append(x[np.maximum(idx, 0)].astype(np.float32))
        ys.append(a["fz_true"][rows] if s.labelled else np.full((len(rows), 4), np.nan))
    return np.concatenate(xs), np.concatenate(ys)


def train_lstm(tr_segs, va_segs, tc: TrainConfig, upright: bool = False, val_stride: int = 4,
               train_stride: int = 2):
    """`fit`'s budget rules: tc.max_steps steps of batch tc.batch, cosine LR over the cap, val every
    tc.eval_every steps, stop after tc.patience evaluations without a min_delta_rel improvement,
    best-val weights kept. No wall-clock limit."""
    torch.manual_seed(tc.seed)
    x, y = seq_windows(tr_segs, train_stride, upright)
    ok = np.isfinite(y).all(1)
    x, y = x[ok], y[ok]
    xv, yv = seq_windows(va_segs, val_stride, upright)
    okv = np.isfinite(yv).all(1)
    xv, yv = torch.tensor(xv[okv]), yv[okv]
    flat = x.reshape(-1, x.shape[-1])
    net = LSTMNet(x.shape[-1], LSTM_HIDDEN, flat.mean(0), flat.std(0) + 1e-6, y.mean(0), y.std(0) + 1e-6)
    opt = torch.optim.Adam(net.parameters(), lr=LSTM_LR)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * min(s / max(tc.max_steps, 1), 1.0))))
    X, Y = torch.tensor(x), torch.tensor(y, dtype=torch.float32)
    g = torch.Generator().manual_seed(tc.seed)
    best, ref, state, bad, stopped = np.inf, np.inf, None, 0, "max_steps"
    t0 = time.time()
    rel = getattr(tc, "min_delta_rel", 0.0)
    curve: tuple[list, list] = ([], [])
    for step in range(1, tc.max_steps + 1):
        net.train()
        idx = torch.randint(0, len(X), (tc.batch,), generator=g)
        m, s = net(X[idx])
        var = s ** 2 + tc.sigma_data ** 2
        loss = (0.5 * ((Y[idx] - m) ** 2 / var + torch.log(var))).mean()
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
        opt.step()
        sched.step()
        if step % tc.eval_every == 0 or step == tc.max_steps:
            net.eval()
            with torch.no_grad():
                mv = np.concatenate([net(xv[i:i + 8192])[0].numpy() for i in range(0, len(xv), 8192)])
            e = float(np.sqrt(np.mean((mv - yv) ** 2)))
            curve[0].append(step), curve[1].append(e)
            if e < best - 1e-3:
                best, state = e, {k: v.clone() for k, v in net.state_dict().items()}
            if e < ref * (1 - rel) - 1e-3:
                ref, bad = e, 0
            else:
                bad += 1
                if bad >= tc.patience:
                    stopped = "early_stop"
                    break
    net.load_state_dict(state)
    return net.eval(), {"best_val_rmse": best, "steps": step, "stopped": stopped, "seconds": time.time() - t0,
                        "step": curve[0], "val_rmse": curve[1]}


def lstm_predict(net, segs, sigma_data=5.0, upright=False):
    x, _ = seq_windows(segs, 1, upright)
    ms, ss = [], []
    with torch.no_grad():
        for i in range(0, len(x), 8192):
            m, s = net(torch.tensor(x[i:i + 8192]))
            ms.append(m.numpy()), ss.append(np.sqrt(s.numpy() ** 2 + sigma_data ** 2))
    return np.concatenate(ms).astype(float), np.concatenate(ss).astype(float)


def run_lstm(fd, seed, env):
    tc = train_config(env, seed)
    up = has_upright(fd.fold)
    net, h = train_lstm(fd.by["train"], fd.by["val"], tc, up, env.budget.val_stride, env.budget.train_stride)
    (m, s), us = _timed(lambda: lstm_predict(net, fd.test_segs, tc.sigma_data, up), len(fd.te["t"]))
    return m, s, {**_hist_info(h, tc.max_steps), "us_per_window": us,
                  "note": f"hidden {LSTM_HIDDEN}, {LSTM_T} steps x {2 * LSTM_STEP} ms, raw channels"}


METHODS: dict[str, Method] = {m.key: m for m in (
    Method("basic", "Basic whole-vehicle model", "training-free", run_basic, seeded=False, lovo=True,
           needs_train=False),
    Method("physics", "Physics-only linkage", "training-free", run_physics, seeded=False, lovo=True,
           needs_train=False),
    Method("math", "Math channel (spring+damper+ARB+m_u a)", "training-free", run_math, seeded=False,
           lovo=True, needs_train=False),
    Method("ridge", "Ridge, tuned causal window", "fitted", run_ridge, seeded=False),
    Method("ridge_res", "Ridge on the physics residual", "fitted", run_ridge_res, seeded=False, lovo=True),
    Method("mlp", "Data-only MLP", "learned", run_mlp),
    Method("lstm", "LSTM (16 steps x 6 ms)", "learned", run_lstm),
    Method("det", "Deterministic PINN", "learned", run_det, lovo=True),
    Method("ensemble", "Deep ensemble (det. PINNs)", "learned", run_ensemble,
           deps=lambda seed, env: [("det", s) for s in ensemble_seeds(seed, env)], needs_train=False),
    Method("ours", "**Damper-B-PINN**", "ours", run_ours, lovo=True),
    Method("no_bayes", "w/o Bayesian", "ablation", _ablation(bayes=False)),
    Method("no_dpc", "w/o DPC", "ablation", _ablation(dpc=False)),
    Method("std_dropout", "w/o NS-Dropout (standard dropout p=0.1)", "ablation", _ablation(dropout="standard")),
    Method("basic_phys", "Basic-model physics, no linkage features", "ablation", run_basic_phys),
    Method("frac10", "Damper-B-PINN, 10 % labelled (train and val)", "ablation", run_frac),
)}
