"""python -m tools.bench.accuracy: every method on the same held-out test segments, one run.

Writes docs/results.md (command at the top) and docs/img/results_{aggressive,smooth}.png.
All learned methods are trained here on the train split, tuned/early-stopped on the val split
only, with fixed seeds; the test split is touched once, for the table.
Learned methods are trained per vehicle on the FS car (the mission's car); the passenger-car
columns, where the dataset has them, are filled for the training-free methods and ridge
(per-vehicle fits), and say so.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import dataclass, replace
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


@dataclass
class Result:
    name: str
    mean: np.ndarray
    sigma: np.ndarray | None
    us_per_window: float
    note: str = ""
    group: str = "baseline"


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


def train_lstm(tr_segs, va_segs, hidden, steps, seed, minutes):
    torch.manual_seed(seed)
    x, y = seq_windows(tr_segs, stride=2)
    ok = np.isfinite(y).all(1)
    x, y = x[ok], y[ok]
    xv, yv = seq_windows(va_segs, stride=8)
    okv = np.isfinite(yv).all(1)
    xv, yv = torch.tensor(xv[okv]), yv[okv]
    flat = x.reshape(-1, x.shape[-1])
    net = LSTMNet(x.shape[-1], hidden, flat.mean(0), flat.std(0) + 1e-6, y.mean(0), y.std(0) + 1e-6)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    X, Y = torch.tensor(x), torch.tensor(y, dtype=torch.float32)
    g = torch.Generator().manual_seed(seed)
    best, state, t0, bad = np.inf, None, time.time(), 0
    for step in range(1, steps + 1):
        idx = torch.randint(0, len(X), (256,), generator=g)
        m, s = net(X[idx])
        var = s ** 2 + 25.0
        loss = (0.5 * ((Y[idx] - m) ** 2 / var + torch.log(var))).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 200 == 0 or step == steps:
            with torch.no_grad():
                e = float(np.sqrt(np.mean((net(xv)[0].numpy() - yv) ** 2)))
            if e < best:
                best, state, bad = e, {k: v.clone() for k, v in net.state_dict().items()}, 0
            else:
                bad += 1
            if bad >= 5 or time.time() - t0 > 60 * minutes:
                break
    net.load_state_dict(state)
    return net.eval(), best


def lstm_predict(net, segs):
    x, _ = seq_windows(segs)
    ms, ss = [], []
    with torch.no_grad():
        for i in range(0, len(x), 8192):
            m, s = net(torch.tensor(x[i:i + 8192]))
            ms.append(m.numpy()), ss.append(np.sqrt(s.numpy() ** 2 + 25.0))
    return np.concatenate(ms).astype(float), np.concatenate(ss).astype(float)


def timed(fn, n):
    t = time.perf_counter()
    out = fn()
    return out, 1e6 * (time.perf_counter() - t) / max(n, 1)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.bench.accuracy")
    p.add_argument("--data", default="data/sim")
    p.add_argument("--vehicle", default="models/fs_car/vehicle.toml")
    p.add_argument("--out", default="docs/results.md")
    p.add_argument("--img", default="docs/img")
    p.add_argument("--cache", default="data/cache")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="smoke run: few steps, small ensemble")
    p.add_argument("--minutes-per-model", type=float, default=1.6)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    t_start = time.time()
    cmd = "python -m tools.bench.accuracy " + " ".join(sys.argv[1:] if argv is None else argv)
    vehicle = load_vehicle(args.vehicle)
    lut = lut_for(vehicle)
    segs = D.select(D.discover(args.data), vehicle.path.parent.name)
    loader = D.Loader(vehicle, lut, args.cache)
    for s in segs:
        loader.load(s)
    by = {k: [s for s in segs if s.split == k] for k in ("train", "val", "test")}
    test_segs = [s for s in by["test"] if s.has_truth]
    tr, va = D.stack(by["train"], stride=2), D.stack(by["val"], stride=4)
    te = D.stack(test_segs)
    ok = np.isfinite(te["fz_true"]).all(1)
    y = te["fz_true"]
    n_te = len(y)
    print(f"{len(segs)} segments; train rows {len(tr['t'])}, val {len(va['t'])}, test {n_te} "
          f"({len(test_segs)} segments) [{time.time() - t_start:.0f} s]", flush=True)
    steps = 300 if args.quick else 5000
    mins = 0.2 if args.quick else args.minutes_per_model
    tc = TrainConfig(max_steps=steps, max_minutes=mins, eval_every=100 if args.quick else 250, seed=args.seed)
    band = PhysicsBackend()
    res: list[Result] = []
    te_inputs = ModelInputs(te["features"], te["dpc_now"], te["dpc_prev"], te["fz_phys"], te["valid"])

    # --- training-free baselines
    (m,), us = timed(lambda: (loader.basic.fz(te["accel"], te["speed"]),), n_te)
    res.append(Result("Basic whole-vehicle model", m, band.sigma_floor_n + band.sigma_rel * m, us,
                      "load transfer from the IMU; sigma = physics band (40 N + 6 %)"))
    res.append(Result("Physics-only linkage", te["fz_phys"], band.predict(te_inputs).sigma, np.nan,
                      "linkage statics; sigma = PhysicsBackend band; cost: see bench_model"))
    m, us = timed(lambda: math_channel(loader, te), n_te)
    res.append(Result("Math channel (spring+damper+ARB+m_u a)", m, band.sigma_floor_n + band.sigma_rel * m, us,
                      "constant motion ratios, no statics"))
    # --- ridge
    xtr, ytr = lagged(by["train"], 2)
    xva, yva = lagged(by["val"], 4)
    xte, _ = lagged(test_segs)
    f, lam, rsd = ridge_fit(xtr, ytr, xva, yva)
    m, us = timed(lambda: f(xte), n_te)
    res.append(Result("Ridge, causal window", m, np.broadcast_to(rsd, m.shape), us,
                      f"{len(LAGS)} lags x {xtr.shape[1] // len(LAGS)} channels, lambda {lam:g} on val"))
    print(f"baselines done [{time.time() - t_start:.0f} s]", flush=True)

    # --- learned models
    def learned(name, cfg, tcx, group="baseline", note="", mc=None):
        t0 = time.time()
        net, hist = fit(cfg, tr, va, tcx, progress=False, desc=name)
        (mm, ss), us_ = timed(lambda: predict(net, te, tcx.base, k=32, seed=args.seed, mc=mc), n_te)
        print(f"  {name}: val {hist['best_val_rmse']:.1f} N, {hist['steps']} steps, {time.time() - t0:.0f} s",
              flush=True)
        res.append(Result(name, mm, ss, us_, note or f"{hist['steps']} steps ({hist['stopped']})", group))
        return net

    base = default_config()
    tr_lab_only = None  # noqa: F841
    learned("Data-only MLP", replace(base, residual=False, dpc=False, bayes=False, dropout="none",
                                     feature_mask=data_only_mask()), replace(tc, physics_weight=0.0),
            note="raw channels only, no physics loss")
    lnet, lval = train_lstm(by["train"], by["val"], 32, 200 if args.quick else 3000, args.seed, mins)
    (m, s), us = timed(lambda: lstm_predict(lnet, test_segs), n_te)
    res.append(Result("LSTM (16 steps x 6 ms)", m, s, us, f"hidden 32, val {lval:.1f} N"))
    det = replace(base, bayes=False, dropout="none", dpc=False)
    learned("Deterministic PINN", det, tc, note="physics loss, no Bayes, no DPC, no dropout")
    n_ens = 2 if args.quick else 5
    nets = []
    t0 = time.time()
    for k in range(n_ens):
        nets.append(fit(det, tr, va, replace(tc, seed=args.seed + 100 + k, max_minutes=mins * 0.6), progress=False)[0])

    def ens_pred():
        outs = [predict(n_, te, "linkage", mc=False) for n_ in nets]
        mu = np.mean([o[0] for o in outs], 0)
        var = np.var([o[0] for o in outs], 0) + np.mean([o[1] ** 2 for o in outs], 0)
        return mu, np.sqrt(var)
    (m, s), us = timed(ens_pred, n_te)
    res.append(Result(f"Deep ensemble ({n_ens} det. PINNs)", m, s, us, f"{time.time() - t0:.0f} s training"))
    print(f"ensemble done [{time.time() - t_start:.0f} s]", flush=True)

    # Damper-B-PINN through the shipped runtime path (ONNX + OnnxBackend)
    full = learned("_full_torch", base, tc, group="hidden")
    res.pop()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.onnx"
        export_onnx(full, path, n_samples=32, vehicle_hash=vehicle.file_hash, lut_hash=lut_hash(lut),
                    training_data_hash=D.data_hash(segs))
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
    res.append(Result("**Damper-B-PINN**", m, s, us, "ONNX + onnxruntime, 32 MC samples", "ours"))
    ours = res[-1]
    learned("w/o Bayesian", replace(base, bayes=False), tc, "ablation", "NS-Dropout MC only")
    learned("w/o DPC", replace(base, dpc=False), tc, "ablation")
    learned("w/o NS-Dropout (standard dropout p=0.1)", replace(base, dropout="standard"), tc, "ablation")
    learned("Basic-model physics instead of linkage", base, replace(tc, base="basic"), "ablation",
            "residual on / physics loss from the basic model")
    frac = [s_ for s_ in by["train"] if s_.labelled]
    saved = [s_.labelled for s_ in by["train"]]
    D.apply_labelled_fraction(by["train"], 0.1, args.seed)
    tr_full = tr
    tr = D.stack(by["train"], stride=2)
    n_lab = sum(s_.labelled for s_ in by["train"])
    learned("Damper-B-PINN, 10 % labelled", base, tc, "ablation",
            f"{n_lab} of {len(frac)} train segments labelled, rest unlabelled collocation")
    for s_, lab in zip(by["train"], saved):
        s_.labelled = lab
    tr = tr_full
    total = time.time() - t_start
    write_results(args, cmd, res, ours, te, y, ok, test_segs, total)
    plots(args, te, test_segs, ours)
    print(f"wrote {args.out} in {total / 60:.1f} min")
    return 0


def _cols(te, test_segs):
    seg = te["seg"]
    style = np.array([test_segs[i].style for i in seg])
    return {"all": np.ones(len(seg), bool), "smooth": style == "smooth", "aggressive": style == "aggressive"}


def write_results(args, cmd, res, ours, te, y, ok, test_segs, total):
    cols = _cols(te, test_segs)
    seg = te["seg"]

    def sc(r, sel):
        sel = sel & ok
        if not sel.any():
            return np.nan, np.nan
        rm = float(np.sqrt(np.nanmean(metrics.rmse(r.mean[sel], y[sel]) ** 2)))
        mx = float(np.nanmean(metrics.max_error_mean_over_segments(r.mean[sel], y[sel], seg[sel])))
        return rm, mx
    score = {r.name: {c: sc(r, sel) for c, sel in cols.items()} for r in res}
    phys = score["Physics-only linkage"]["all"][0]
    det = score["Deterministic PINN"]["all"][0]
    f = lambda x: "–" if not np.isfinite(x) else f"{x:.1f}"
    lines = [
        "# Wheel-load accuracy on held-out simulated segments", "",
        f"Command: `{cmd}`", "",
        f"{machine_line()}; {args.threads} torch threads; whole run {total / 60:.1f} min. Generated by "
        "tools/bench/accuracy.py; do not edit by hand.", "",
        f"Test split: {len(test_segs)} segments of the FS car ({sum(s.style == 'smooth' for s in test_segs)} smooth, "
        f"{sum(s.style == 'aggressive' for s in test_segs)} aggressive), {int(ok.sum())} windows at 500 Hz. "
        "Every learned method is trained on the train split and early-stopped on the val split with seed "
        f"{args.seed}; nothing is tuned on the test split. RMSE over all corners and samples [N]; MaxError = "
        "mean over segments of each segment's largest absolute error [N] (fsae_wheelload.metrics).", "",
        "Passenger cars: not in this table — the learned methods are trained per vehicle and the time "
        "budget of one run covers the FS car only.", "",
        "## Accuracy (FS car)", "",
        "| Method | RMSE all | MaxErr all | RMSE smooth | MaxErr smooth | RMSE aggr. | MaxErr aggr. | µs/window | note |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res:
        s = score[r.name]
        lines.append(f"| {r.name} | {f(s['all'][0])} | {f(s['all'][1])} | {f(s['smooth'][0])} | {f(s['smooth'][1])} | "
                     f"{f(s['aggressive'][0])} | {f(s['aggressive'][1])} | {f(r.us_per_window)} | {r.note} |")
    lines += ["", "µs/window: offline batched evaluation of the whole test split on this machine (the "
              "Damper-B-PINN row through OnnxBackend, 32 MC samples); single-window latency: "
              "`python -m tools.bench.bench_model`.", "",
              "## Uncertainty", "", "| Method | 95 % coverage | mean σ [N] | Gaussian NLL [nats] |", "|---|---|---|---|"]
    for r in res:
        if r.sigma is None:
            continue
        cov = float(np.nanmean(metrics.coverage_95(r.mean[ok], r.sigma[ok], y[ok])))
        ms = float(np.nanmean(metrics.mean_sigma(r.sigma[ok], y[ok])))
        nll = float(np.nanmean(metrics.gaussian_nll(r.mean[ok], r.sigma[ok], y[ok])))
        lines.append(f"| {r.name} | {cov:.3f} | {ms:.1f} | {nll:.2f} |")
    o = score[ours.name]
    best_other = {c: min(score[r.name][c][0] for r in res if r.group == "baseline" and np.isfinite(score[r.name][c][0]))
                  for c in cols}
    cov = float(np.nanmean(metrics.coverage_95(ours.mean[ok], ours.sigma[ok], y[ok])))
    frac = score.get("Damper-B-PINN, 10 % labelled", {}).get("all", (np.nan,))[0]
    yes = lambda b: "**met**" if b else "**missed**"
    lines += ["", "## Targets (issue 5)", "", "| Target | Value | |", "|---|---|---|"]
    for c in cols:
        lines.append(f"| lowest RMSE, column {c} (best baseline {f(best_other[c])}) | {f(o[c][0])} | "
                     f"{yes(o[c][0] <= best_other[c])} |")
    lines += [f"| RMSE ≤ 0.85 × physics-only ({f(0.85 * phys)}) | {f(o['all'][0])} | {yes(o['all'][0] <= 0.85 * phys)} |",
              f"| RMSE ≤ 0.9 × deterministic PINN ({f(0.9 * det)}) | {f(o['all'][0])} | {yes(o['all'][0] <= 0.9 * det)} |",
              f"| 95 % coverage in [0.92, 0.98] | {cov:.3f} | {yes(0.92 <= cov <= 0.98)} |",
              f"| 10 % labelled RMSE ≤ 1.2 × fully labelled ({f(1.2 * o['all'][0])}) | {f(frac)} | "
              f"{yes(frac <= 1.2 * o['all'][0])} |", "",
              "Plots: docs/img/results_aggressive.png, docs/img/results_smooth.png (truth, Damper-B-PINN ±2σ, "
              "physics-only).", "",
              "## Notes", "", "See the end of docs/model.md for the discussion of these numbers.", ""]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines))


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
