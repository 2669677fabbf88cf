"""python -m tools.bench.accuracy: every method on the same held-out test segments, one run.

Writes docs/results.md (command at the top) and docs/img/results_{aggressive,smooth}.png.

Fairness rules:
* every learned method gets the same optimisation budget in *steps* (``--steps``, batch 512,
  same cosine LR schedule length, evaluation on the val split every ``eval_every`` steps,
  early stop after ``patience`` evaluations without improvement, best-val weights kept); no
  wall-clock cut-off, so a loaded machine changes the run time, not the result. A deep
  ensemble member gets the same budget as any other network (the ensemble costs K x);
* one seed (``--seed``) for every method, the same held-out test segments for every method;
* nothing is tuned on the test split (ridge's lambda and all early stopping use val only).

Columns: the FS car (the mission's car, trained per vehicle on its own train split) and the
five passenger cars (compact, sedan, sports_car, suv, van). On the passenger cars the
training-free methods run with each car's own vehicle file and lookup table, ridge is fitted
per car (its raw channels cannot tell cars apart), and one Damper-B-PINN and one deterministic
PINN are trained on the pooled passenger train splits: their inputs include each car's own
linkage physics (Fz, damper-axis force, geometry gain), so one network sees the car through
its physics features and learns a residual on it. The other learned methods are not run on
the passenger cars (the table says why).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from fsae_wheelload import metrics
from fsae_wheelload.backend import PhysicsBackend
from fsae_wheelload.features import ModelInputs
from fsae_wheelload.model import OnnxBackend, lut_hash
from fsae_wheelload.physics.lut import lut_for
from fsae_wheelload.physics.vehicle import load_vehicle
from tools.bench.machine import machine_line
from tools.train import data as D
from tools.train.export import export_onnx
from tools.train.train import TrainConfig, data_only_mask, default_config, fit, predict

RAW = ("x_d", "v_d", "x_a", "accel", "gyro", "speed")
LAGS = (0, 2, 5, 10, 20)  # ridge: causal window, windows back (500 Hz): 0..40 ms
PASSENGER = ("compact", "sedan", "sports_car", "suv", "van")
OURS = "**Damper-B-PINN**"
NOT_RUN_PASSENGER = "not run: run budget (pooled passenger training covers Damper-B-PINN and det. PINN only)"


@dataclass
class Result:
    name: str
    mean: np.ndarray  # FS test rows
    sigma: np.ndarray | None
    us_per_window: float
    note: str = ""
    group: str = "baseline"  # baseline | ours | ablation
    pmean: np.ndarray | None = None  # passenger test rows (all cars, pooled order)
    psigma: np.ndarray | None = None
    pnote: str = NOT_RUN_PASSENGER


@dataclass
class Group:
    """One vehicle's (or a pool's) data: loader, splits, stacked train/val/test rows."""

    name: str
    loader: D.Loader | None
    by: dict
    tr: dict
    va: dict
    te: dict
    test_segs: list
    car: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # per test row: index in PASSENGER


def load_group(data: str, vehicle_toml: str | Path, cache: str) -> Group:
    vehicle = load_vehicle(vehicle_toml)
    lut = lut_for(vehicle)
    segs = D.select(D.discover(data), vehicle.path.parent.name)
    loader = D.Loader(vehicle, lut, cache)
    for s in segs:
        loader.load(s)
    by = {k: [s for s in segs if s.split == k] for k in ("train", "val", "test")}
    test_segs = [s for s in by["test"] if s.has_truth]
    return Group(vehicle.path.parent.name, loader, by, D.stack(by["train"], stride=2), D.stack(by["val"], stride=4),
                 D.stack(test_segs), test_segs)


def pool(groups: list[Group]) -> Group:
    """Concatenate groups (segment indices offset so `seg` stays unique)."""
    def cat(ds, nsegs):
        out, off = {}, 0
        for d, n in zip(ds, nsegs):
            for k, v in d.items():
                out.setdefault(k, []).append(v + off if k == "seg" else v)
            off += n
        return {k: np.concatenate(v) for k, v in out.items()}
    by = {k: [s for g in groups for s in g.by[k]] for k in ("train", "val", "test")}
    te = cat([g.te for g in groups], [len(g.test_segs) for g in groups])
    car = np.concatenate([np.full(len(g.te["t"]), i) for i, g in enumerate(groups)])
    return Group("passenger", None, by, cat([g.tr for g in groups], [len(g.by["train"]) for g in groups]),
                 cat([g.va for g in groups], [len(g.by["val"]) for g in groups]), te,
                 [s for g in groups for s in g.test_segs], car)


def raw_channels(d: dict) -> np.ndarray:
    cols = [d[k] if d[k].ndim == 2 else d[k][:, None] for k in RAW]
    return np.nan_to_num(np.concatenate(cols, 1))


def lagged(segs, stride=1) -> tuple[np.ndarray, np.ndarray]:
    """Causal window of raw channels per row (rows as in D.stack(segs, stride))."""
    xs, ys = [], []
    for s in segs:
        a = s.arrays
        x = raw_channels(a)
        rows = np.flatnonzero(a["valid"].astype(bool))[::stride]
        cols = [x[np.maximum(rows - lag, 0)] for lag in LAGS]
        xs.append(np.concatenate(cols, 1))
        ys.append(a["fz_true"][rows])
    return np.concatenate(xs), np.concatenate(ys)


def ridge_fit(xtr, ytr, xva, yva, lams=(1e-3, 1e-2, 1e-1, 1, 10, 100)):
    ok = np.isfinite(ytr).all(1)
    xtr, ytr = xtr[ok], ytr[ok]
    mu, sd = xtr.mean(0), xtr.std(0) + 1e-9
    z = (xtr - mu) / sd
    zz = np.c_[z, np.ones(len(z))]
    best = None
    okv = np.isfinite(yva).all(1)
    zv = np.c_[(xva - mu) / sd, np.ones(len(xva))]
    for lam in lams:
        a = zz.T @ zz + lam * len(zz) * 1e-3 * np.diag(np.r_[np.ones(z.shape[1]), 0.0])
        w = np.linalg.solve(a, zz.T @ ytr)
        e = np.sqrt(np.mean((zv[okv] @ w - yva[okv]) ** 2))
        if best is None or e < best[0]:
            best = (e, lam, w)
    e, lam, w = best
    res_sd = np.sqrt(np.mean((zz @ w - ytr) ** 2, 0))
    return (lambda x: np.c_[(x - mu) / sd, np.ones(len(x))] @ w), lam, res_sd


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


def seq_windows(segs, T=16, step=3, stride=1):
    xs, ys = [], []
    for s in segs:
        a = s.arrays
        x = raw_channels(a)
        rows = np.flatnonzero(a["valid"].astype(bool))[::stride]
        idx = rows[:, None] - step * np.arange(T - 1, -1, -1)[None, :]
        xs.append(x[np.maximum(idx, 0)].astype(np.float32))
        ys.append(a["fz_true"][rows])
    return np.concatenate(xs), np.concatenate(ys)


def train_lstm(tr_segs, va_segs, hidden: int, tc: TrainConfig, lr: float = 3e-3):
    """Same budget rules as `fit`: tc.max_steps steps of batch tc.batch, cosine LR, val every
    tc.eval_every steps, stop after tc.patience evaluations without improvement, best weights."""
    torch.manual_seed(tc.seed)
    x, y = seq_windows(tr_segs, stride=2)
    ok = np.isfinite(y).all(1)
    x, y = x[ok], y[ok]
    xv, yv = seq_windows(va_segs, stride=4)
    okv = np.isfinite(yv).all(1)
    xv, yv = torch.tensor(xv[okv]), yv[okv]
    flat = x.reshape(-1, x.shape[-1])
    net = LSTMNet(x.shape[-1], hidden, flat.mean(0), flat.std(0) + 1e-6, y.mean(0), y.std(0) + 1e-6)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * min(s / max(tc.max_steps, 1), 1.0))))
    X, Y = torch.tensor(x), torch.tensor(y, dtype=torch.float32)
    g = torch.Generator().manual_seed(tc.seed)
    best, state, bad, stopped = np.inf, None, 0, "max_steps"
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
            if e < best - 1e-3:
                best, state, bad = e, {k: v.clone() for k, v in net.state_dict().items()}, 0
            else:
                bad += 1
                if bad >= tc.patience:
                    stopped = "early_stop"
                    break
    net.load_state_dict(state)
    return net.eval(), {"best_val_rmse": best, "steps": step, "stopped": stopped}


def lstm_predict(net, segs, sigma_data=5.0):
    x, _ = seq_windows(segs)
    ms, ss = [], []
    with torch.no_grad():
        for i in range(0, len(x), 8192):
            m, s = net(torch.tensor(x[i:i + 8192]))
            ms.append(m.numpy()), ss.append(np.sqrt(s.numpy() ** 2 + sigma_data ** 2))
    return np.concatenate(ms).astype(float), np.concatenate(ss).astype(float)


def timed(fn, n):
    t = time.perf_counter()
    out = fn()
    return out, 1e6 * (time.perf_counter() - t) / max(n, 1)


def _budget(hist: dict, seconds: float) -> str:
    return f"{hist['steps']} steps ({hist['stopped']}), val {hist['best_val_rmse']:.1f} N, {seconds:.0f} s"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.bench.accuracy")
    p.add_argument("--data", default="data/sim")
    p.add_argument("--vehicle", default="models/fs_car/vehicle.toml")
    p.add_argument("--models", default="models", help="folder with <car>/vehicle.toml of the passenger cars")
    p.add_argument("--out", default="docs/results.md")
    p.add_argument("--img", default="docs/img")
    p.add_argument("--cache", default="data/cache")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=4000, help="optimisation budget of every learned method")
    p.add_argument("--eval-every", type=int, default=250)
    p.add_argument("--patience", type=int, default=6)
    p.add_argument("--ensemble", type=int, default=5)
    p.add_argument("--no-passenger", action="store_true", help="FS car only")
    p.add_argument("--quick", action="store_true", help="smoke run: 300 steps, ensemble of 2")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    if args.quick:
        args.steps, args.eval_every, args.ensemble = 300, 100, 2
    torch.set_num_threads(args.threads)
    t_start = time.time()
    cmd = " ".join(["python -m tools.bench.accuracy", *(sys.argv[1:] if argv is None else argv)])
    log = lambda msg: print(f"{msg} [{time.time() - t_start:.0f} s]", flush=True)

    fs = load_group(args.data, args.vehicle, args.cache)
    loader, by, tr, va, te, test_segs = fs.loader, fs.by, fs.tr, fs.va, fs.te, fs.test_segs
    vehicle, lut = loader.vehicle, loader.lut
    n_te = len(te["t"])
    log(f"FS car: {sum(len(v) for v in by.values())} segments; train rows {len(tr['t'])}, val {len(va['t'])}, "
        f"test {n_te} ({len(test_segs)} segments)")
    cars: list[Group] = []
    if not args.no_passenger:
        for c in PASSENGER:
            toml = Path(args.models) / c / "vehicle.toml"
            try:
                g = load_group(args.data, toml, args.cache)
            except FileNotFoundError as e:
                log(f"{c}: skipped ({e})")
                continue
            if g.test_segs:
                cars.append(g)
        log(f"passenger cars: {', '.join(f'{g.name} {len(g.test_segs)} test' for g in cars) or 'none'}")
    pas = pool(cars) if cars else None

    tc = TrainConfig(max_steps=args.steps, max_minutes=float("inf"), eval_every=args.eval_every,
                     patience=args.patience, seed=args.seed)
    band = PhysicsBackend()
    res: list[Result] = []
    te_inputs = ModelInputs(te["features"], te["dpc_now"], te["dpc_prev"], te["fz_phys"], te["valid"])

    # --- training-free baselines (each car with its own vehicle file and table)
    def per_car(fn):
        return np.concatenate([fn(g) for g in cars]) if cars else None
    bandf = lambda m: band.sigma_floor_n + band.sigma_rel * np.abs(m)
    (m,), us = timed(lambda: (loader.basic.fz(te["accel"], te["speed"]),), n_te)
    pm = per_car(lambda g: g.loader.basic.fz(g.te["accel"], g.te["speed"]))
    res.append(Result("Basic whole-vehicle model", m, bandf(m), us,
                      "load transfer from the IMU; sigma = physics band (40 N + 6 %)",
                      pmean=pm, psigma=None if pm is None else bandf(pm), pnote="each car's own vehicle file"))
    res.append(Result("Physics-only linkage", te["fz_phys"], band.predict(te_inputs).sigma, np.nan,
                      "linkage statics; sigma = PhysicsBackend band; cost: see bench_model",
                      pmean=None if pas is None else pas.te["fz_phys"],
                      psigma=None if pas is None else bandf(pas.te["fz_phys"]), pnote="each car's own linkage and table"))
    m, us = timed(lambda: math_channel(loader, te), n_te)
    pm = per_car(lambda g: math_channel(g.loader, g.te))
    res.append(Result("Math channel (spring+damper+ARB+m_u a)", m, bandf(m), us, "constant motion ratios, no statics",
                      pmean=pm, psigma=None if pm is None else bandf(pm), pnote="each car's own motion ratios"))
    # --- ridge (per vehicle: raw channels, lambda chosen on that vehicle's val split)
    def ridge(g: Group):
        xtr, ytr = lagged(g.by["train"], 2)
        xva, yva = lagged(g.by["val"], 4)
        xte, _ = lagged(g.test_segs)
        f, lam, rsd = ridge_fit(xtr, ytr, xva, yva)
        m_, us_ = timed(lambda: f(xte), len(xte))
        return m_, np.broadcast_to(rsd, m_.shape), lam, us_, xtr.shape[1]
    m, s, lam, us, nx = ridge(fs)
    pr = [ridge(g) for g in cars]
    res.append(Result("Ridge, causal window", m, s, us,
                      f"{len(LAGS)} lags x {nx // len(LAGS)} channels, lambda {lam:g} on val",
                      pmean=np.concatenate([r[0] for r in pr]) if pr else None,
                      psigma=np.concatenate([r[1] for r in pr]) if pr else None,
                      pnote="fitted per car, lambda on each car's val: " + ", ".join(f"{r[2]:g}" for r in pr)))
    log("training-free baselines and ridge done")

    # --- learned models: same TrainConfig (steps, eval, patience, seed) for all
    def learned(name, cfg, tcx, group="baseline", note="", passenger=False):
        t0 = time.time()
        net, hist = fit(cfg, tr, va, tcx, progress=False, desc=name)
        dt = time.time() - t0
        (mm, ss), us_ = timed(lambda: predict(net, te, tcx.base, k=32, seed=args.seed), n_te)
        r = Result(name, mm, ss, us_, (note + "; " if note else "") + _budget(hist, dt), group)
        log(f"  {name}: {_budget(hist, dt)}")
        if passenger and pas is not None:
            t0 = time.time()
            pnet, ph = fit(cfg, pas.tr, pas.va, tcx, progress=False, desc=name + " (passenger)")
            dt = time.time() - t0
            r.pmean, r.psigma = predict(pnet, pas.te, tcx.base, k=32, seed=args.seed)
            r.pnote = f"one model on the pooled passenger train splits; {_budget(ph, dt)}"
            log(f"  {name} (passenger): {_budget(ph, dt)}")
        res.append(r)
        return net, r

    base = default_config()
    learned("Data-only MLP", replace(base, residual=False, dpc=False, bayes=False, dropout="none",
                                     feature_mask=data_only_mask()), replace(tc, physics_weight=0.0),
            note="raw channels only, no physics loss")
    t0 = time.time()
    lnet, lh = train_lstm(by["train"], by["val"], 32, tc)
    dt = time.time() - t0
    (m, s), us = timed(lambda: lstm_predict(lnet, test_segs), n_te)
    res.append(Result("LSTM (16 steps x 6 ms)", m, s, us, f"hidden 32; {_budget(lh, dt)}"))
    log(f"  LSTM: {_budget(lh, dt)}")
    det = replace(base, bayes=False, dropout="none", dpc=False)
    learned("Deterministic PINN", det, tc, note="physics loss, no Bayes, no DPC, no dropout", passenger=True)
    nets, t0, steps = [], time.time(), []
    for k in range(args.ensemble):
        n_, h_ = fit(det, tr, va, replace(tc, seed=args.seed + 100 + k), progress=False)
        nets.append(n_), steps.append(h_["steps"])
    dt = time.time() - t0

    def ens_pred():
        outs = [predict(n_, te, "linkage", mc=False) for n_ in nets]
        mu = np.mean([o[0] for o in outs], 0)
        var = np.var([o[0] for o in outs], 0) + np.mean([o[1] ** 2 for o in outs], 0)
        return mu, np.sqrt(var)
    (m, s), us = timed(ens_pred, n_te)
    res.append(Result(f"Deep ensemble ({args.ensemble} det. PINNs)", m, s, us,
                      f"seeds {args.seed + 100}..; steps {'/'.join(map(str, steps))}; {dt:.0f} s"))
    log(f"  ensemble: steps {steps}, {dt:.0f} s")

    # Damper-B-PINN: FS car through the shipped runtime path (ONNX + OnnxBackend)
    full, r = learned("_full_torch", base, tc, group="ours", passenger=True)
    res.pop()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.onnx"
        export_onnx(full, path, n_samples=32, vehicle_hash=vehicle.file_hash, lut_hash=lut_hash(lut),
                    training_data_hash=D.data_hash(by["train"] + by["val"] + by["test"]))
        be = OnnxBackend(path, vehicle, lut, seed=args.seed)

        def run_be():
            ms, ss = [], []
            for i in range(0, n_te, 4096):
                sl = slice(i, i + 4096)
                o = be.predict(ModelInputs(te["features"][sl], te["dpc_now"][sl], te["dpc_prev"][sl],
                                           te["fz_phys"][sl], te["valid"][sl]))
                ms.append(o.mean), ss.append(o.sigma)
            return np.concatenate(ms), np.concatenate(ss)
        (m, s), us = timed(run_be, n_te)
    ours = Result(OURS, m, s, us, "ONNX + onnxruntime, 32 MC samples; " + r.note, "ours", r.pmean, r.psigma,
                  r.pnote + "; torch, 32 MC samples (same graph as the export; a pooled model has no single "
                  "vehicle hash for OnnxBackend)")
    res.append(ours)
    learned("w/o Bayesian", replace(base, bayes=False), tc, "ablation", "NS-Dropout MC only")
    learned("w/o DPC", replace(base, dpc=False), tc, "ablation")
    learned("w/o NS-Dropout (standard dropout p=0.1)", replace(base, dropout="standard"), tc, "ablation")
    learned("Basic-model physics instead of linkage", base, replace(tc, base="basic"), "ablation",
            "residual on / physics loss from the basic model")
    n_train = sum(s_.labelled for s_ in by["train"])
    saved = [s_.labelled for s_ in by["train"]]
    D.apply_labelled_fraction(by["train"], 0.1, args.seed)
    tr_full, tr = tr, D.stack(by["train"], stride=2)
    n_lab = sum(s_.labelled for s_ in by["train"])
    learned("Damper-B-PINN, 10 % labelled", base, tc, "ablation",
            f"{n_lab} of {n_train} train segments labelled, rest unlabelled collocation")
    for s_, lab in zip(by["train"], saved):
        s_.labelled = lab
    tr = tr_full
    total = time.time() - t_start
    write_results(args, cmd, res, ours, fs, pas, cars, total)
    plots(args, te, test_segs, ours)
    print(f"wrote {args.out} in {total / 60:.1f} min")
    return 0


def _cols(g: Group, prefix: str) -> dict:
    seg = g.te["seg"]
    style = np.array([g.test_segs[i].style for i in seg])
    return {f"{prefix} all": np.ones(len(seg), bool), f"{prefix} smooth": style == "smooth",
            f"{prefix} aggr.": style == "aggressive"}


def _score(mean, y, seg, sel):
    sel = sel & np.isfinite(y).all(1)
    if mean is None or not sel.any():
        return np.nan, np.nan
    rm = float(np.sqrt(np.nanmean(metrics.rmse(mean[sel], y[sel]) ** 2)))
    mx = float(np.nanmean(metrics.max_error_mean_over_segments(mean[sel], y[sel], seg[sel])))
    return rm, mx


def _unc(mean, sigma, y):
    ok = np.isfinite(y).all(1)
    if mean is None or sigma is None or not ok.any():
        return np.nan, np.nan, np.nan
    return (float(np.nanmean(metrics.coverage_95(mean[ok], sigma[ok], y[ok]))),
            float(np.nanmean(metrics.mean_sigma(sigma[ok], y[ok]))),
            float(np.nanmean(metrics.gaussian_nll(mean[ok], sigma[ok], y[ok]))))


def write_results(args, cmd, res, ours, fs: Group, pas: Group | None, cars: list[Group], total):
    f = lambda x: "–" if not np.isfinite(x) else f"{x:.1f}"
    fc = _cols(fs, "FS")
    pc = _cols(pas, "pass.") if pas is not None else {}
    score = {}
    for r in res:
        sc = {c: _score(r.mean, fs.te["fz_true"], fs.te["seg"], sel) for c, sel in fc.items()}
        if pas is not None:
            sc.update({c: _score(r.pmean, pas.te["fz_true"], pas.te["seg"], sel) for c, sel in pc.items()})
        score[r.name] = sc
    ok = np.isfinite(fs.te["fz_true"]).all(1)
    n_smooth = lambda g: sum(s.style == "smooth" for s in g.test_segs)
    lines = [
        "# Wheel-load accuracy on held-out simulated segments", "",
        f"Command: `{cmd}`", "",
        (f"{machine_line()}; {args.threads} torch threads; whole run {total / 60:.1f} min. Generated by "
        "tools/bench/accuracy.py; do not edit by hand."), "",
        f"Data: `{args.data}`. FS-car test split: {len(fs.test_segs)} segments ({n_smooth(fs)} smooth, "
        f"{len(fs.test_segs) - n_smooth(fs)} aggressive), {int(ok.sum())} windows at 500 Hz."
        + ("" if pas is None else
           f" Passenger-car test splits: {len(pas.test_segs)} segments of {len(cars)} cars "
           f"({', '.join(g.name for g in cars)}; {n_smooth(pas)} smooth, {len(pas.test_segs) - n_smooth(pas)} "
           f"aggressive), {int(np.isfinite(pas.te['fz_true']).all(1).sum())} windows."), "",
        (f"Fair budget: every learned method (each ensemble member too) gets the same {args.steps} optimisation "
        f"steps of batch 512 (cosine LR over {args.steps} steps), is evaluated on the val split every "
        f"{args.eval_every} steps, keeps its best-val weights and stops after {args.patience} evaluations without "
        f"improvement; seed {args.seed} for all; no wall-clock cut-off. Nothing is tuned on the test split. "
        "RMSE over all corners and samples [N]; MaxError = mean over segments of each segment's largest absolute "
        "error [N] (fsae_wheelload.metrics)."), "",
        ("Passenger cars: training-free methods with each car's own vehicle file and table; ridge fitted per car; "
        "Damper-B-PINN and deterministic PINN trained once on the pooled passenger train splits (the inputs carry "
        "each car's own linkage physics, so one residual network serves all five); the other learned methods are "
        "not run there (run budget: each would be another full training, ablations and the ensemble 1–5 more)."), "",
        "## Accuracy, FS car", "",
        "| Method | RMSE all | MaxErr all | RMSE smooth | MaxErr smooth | RMSE aggr. | MaxErr aggr. | µs/window | note |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res:
        s = [score[r.name][c] for c in fc]
        lines.append(f"| {r.name} | " + " | ".join(f"{f(a)} | {f(b)}" for a, b in s)
                     + f" | {f(r.us_per_window)} | {r.note} |")
    lines += ["", ("µs/window: offline batched evaluation of the whole test split on this machine (the "
              "Damper-B-PINN row through OnnxBackend, 32 MC samples); single-window latency: "
              "`python -m tools.bench.bench_model` (speed section below)."), ""]
    lines += per_segment_table(res, fs, f)
    if pas is not None:
        lines += ["## Accuracy, passenger cars (" + ", ".join(g.name for g in cars) + ")", "",
                  "| Method | RMSE all | MaxErr all | RMSE smooth | MaxErr smooth | RMSE aggr. | MaxErr aggr. | note |",
                  "|---|---|---|---|---|---|---|---|"]
        for r in res:
            if r.pmean is None:
                lines.append(f"| {r.name} | not run | | | | | | {r.pnote} |")
                continue
            s = [score[r.name][c] for c in pc]
            lines.append(f"| {r.name} | " + " | ".join(f"{f(a)} | {f(b)}" for a, b in s) + f" | {r.pnote} |")
        ran = [r for r in res if r.pmean is not None]
        lines += ["", "Per car, RMSE all [N]:", "",
                  "| Method | " + " | ".join(g.name for g in cars) + " |", "|---|" + "---|" * len(cars)]
        for r in ran:
            vals = [_score(r.pmean, pas.te["fz_true"], pas.te["seg"], pas.car == i)[0] for i in range(len(cars))]
            lines.append(f"| {r.name} | " + " | ".join(f(v) for v in vals) + " |")
        lines.append("")
    lines += ["## Uncertainty", "",
              ("| Method | FS 95 % coverage | FS mean σ [N] | FS NLL [nats] | pass. 95 % coverage | pass. mean σ [N] | "
              "pass. NLL [nats] |"), "|---|---|---|---|---|---|---|"]
    unc = {}
    for r in res:
        a = _unc(r.mean, r.sigma, fs.te["fz_true"])
        b = _unc(r.pmean, r.psigma, pas.te["fz_true"]) if pas is not None else (np.nan,) * 3
        unc[r.name] = (a, b)
        g3 = lambda t: "not run | | " if not np.isfinite(t[0]) else f"{t[0]:.3f} | {t[1]:.1f} | {t[2]:.2f}"
        lines.append(f"| {r.name} | {g3(a)} | {g3(b)} |")
    # --- targets
    o = score[ours.name]
    yes = lambda b: "**met**" if b else "**missed**"
    lines += ["", "## Targets (issue 5)", "", "| Target | Value | |", "|---|---|---|"]
    for c in list(fc) + list(pc):
        cands = [(score[r.name][c][0], r.name) for r in res if r.group == "baseline" and np.isfinite(score[r.name][c][0])]
        if not cands or not np.isfinite(o[c][0]):
            continue
        b, who = min(cands)
        lines.append(f"| lowest RMSE, column {c} (best baseline: {who.strip('*')}, {f(b)}) | {f(o[c][0])} | "
                     f"{yes(o[c][0] <= b)} |")
    for tag, col in (("FS", "FS all"), ("passenger", "pass. all")):
        if col not in o or not np.isfinite(o[col][0]):
            continue
        phys = score["Physics-only linkage"][col][0]
        det = score["Deterministic PINN"][col][0]
        v = o[col][0]
        lines += [f"| {tag}: RMSE ≤ 0.85 × physics-only ({f(0.85 * phys)}) | {f(v)} | {yes(v <= 0.85 * phys)} |",
                  f"| {tag}: RMSE ≤ 0.9 × deterministic PINN ({f(0.9 * det)}) | {f(v)} | {yes(v <= 0.9 * det)} |"]
        cov = unc[ours.name][0 if tag == "FS" else 1][0]
        lines.append(f"| {tag}: 95 % coverage in [0.92, 0.98] | {cov:.3f} | {yes(0.92 <= cov <= 0.98)} |")
    frac = score.get("Damper-B-PINN, 10 % labelled", {}).get("FS all", (np.nan,))[0]
    lines += [(f"| FS: 10 % labelled RMSE ≤ 1.2 × fully labelled ({f(1.2 * o['FS all'][0])}) | {f(frac)} | "
              f"{yes(frac <= 1.2 * o['FS all'][0])} |"), "",
              ("Plots: docs/img/results_aggressive.png, docs/img/results_smooth.png (FS-car test segments: truth, "
              "Damper-B-PINN ±2σ, physics-only)."), "",
              "## Speed", "", SPEED_MARK, "", "## Notes", "",
              "Why targets are missed, and what the numbers mean: end of docs/model.md.", ""]
    out = Path(args.out)
    speed = _keep_speed(out)
    text = "\n".join(lines).replace(SPEED_MARK, speed)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)


PER_SEGMENT_METHODS = ("Physics-only linkage", "Ridge, causal window", "Deterministic PINN",
                       "Deep ensemble (5 det. PINNs)", "**Damper-B-PINN**", "w/o DPC")


def per_segment_table(res, fs: Group, f) -> list[str]:
    """FS-car RMSE per held-out segment: one hard segment can carry a whole column."""
    rows = [r for r in res if r.name in PER_SEGMENT_METHODS]
    y, seg = fs.te["fz_true"], fs.te["seg"]
    out = ["Per FS test segment, RMSE all corners [N] (peak true Fz and lift-off share from the segment's truth):", "",
           "| segment | peak Fz [N] | lift-off | " + " | ".join(r.name for r in rows) + " |",
           "|---|---|---|" + "---|" * len(rows)]
    for i, sg in enumerate(fs.test_segs):
        sel = seg == i
        if not sel.any():
            continue
        yi = y[sel]
        vals = [_score(r.mean, y, seg, sel)[0] for r in rows]
        lift = float(np.mean(yi <= 0.0))
        out.append(f"| {sg.name.split('/', 1)[-1]} | {np.nanmax(yi):.0f} | {100 * lift:.1f} % | "
                   + " | ".join(f(v) for v in vals) + " |")
    return out + [""]


SPEED_MARK = "<!-- speed -->"


def _keep_speed(out: Path) -> str:
    """The speed section is written by hand from `python -m tools.bench.bench_model`; keep it across runs."""
    default = ("`python -m tools.bench.bench_model` (onnxruntime, one window, 32 MC samples, 1 thread); "
               "figures not yet recorded.")
    if not out.is_file():
        return default
    t = out.read_text()
    if "## Speed\n" not in t:
        return default
    body = t.split("## Speed\n", 1)[1].split("\n## ", 1)[0].strip()
    return body or default


def plots(args, te, test_segs, ours):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    Path(args.img).mkdir(parents=True, exist_ok=True)
    for style in ("aggressive", "smooth"):
        idx = [i for i, s in enumerate(test_segs) if s.style == style]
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
        fig.suptitle(f"{style} segment {test_segs[i].name} (test split)")
        fig.tight_layout()
        fig.savefig(Path(args.img) / f"results_{style}.png", dpi=110)
        plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
