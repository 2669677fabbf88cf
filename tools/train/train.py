"""Training loop shared by `python -m tools.train` and the accuracy benchmark."""

from __future__ import annotations

import math
import random
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from fsae_wheelload import features as feat
from fsae_wheelload.window import DPC_DIM

from .losses import PhysicsWeights, elbo_terms
from .model import DamperBPINN, ModelConfig, Normalisation, PredictiveHead

PHYSICS_FEATURES = tuple(i for i, n in enumerate(feat.FEATURE_NAMES)
                         if n.startswith(("fz_phys", "f_axis", "g_axis", "wheel_travel")))


@dataclass
class TrainConfig:
    batch: int = 512
    lr: float = 2e-3
    weight_decay: float = 0.0
    max_steps: int = 6000
    max_minutes: float = 12.0
    eval_every: int = 250
    patience: int = 6  # evaluations without val improvement
    min_delta_rel: float = 0.0  # an improvement smaller than this share of the val RMSE does not reset patience
    physics_weight: float = 1.0
    sigma_data: float = 5.0
    kl_weight: float = 1.0
    seed: int = 0
    base: str = "linkage"  # residual base & physics target: "linkage" | "basic"

    def to_dict(self) -> dict:
        return asdict(self)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _std(x: np.ndarray, axis=0) -> np.ndarray:
    s = np.nanstd(x, axis=axis)
    return np.where(np.isfinite(s) & (s > 1e-9), s, 1.0)


def base_fz(d: dict, base: str) -> np.ndarray:
    return d["fz_phys"] if base == "linkage" else d["fz_basic"]


def fit_normalisation(tr: dict, base: str, sigma_data: float) -> Normalisation:
    lab = tr["labelled"]
    res = tr["fz_true"][lab] - base_fz(tr, base)[lab]
    scale = np.maximum(_std(res), 10.0) if lab.any() else np.full(4, 100.0)
    dd = tr["dpc_now"] - tr["dpc_prev"]
    return Normalisation(
        feat_mean=np.nanmean(tr["features"], 0).tolist(), feat_std=_std(tr["features"]).tolist(),
        dpc_mean=np.nanmean(tr["dpc_now"], 0).tolist(), dpc_std=_std(tr["dpc_now"]).tolist(),
        ddpc_std=_std(dd).tolist(), res_scale=scale.tolist(),
        out_offset=(np.nanmean(tr["fz_true"][lab], 0) if lab.any() else np.zeros(4)).tolist(),
        sigma_data=sigma_data)


def physics_weights(tr: dict, base: str, weight: float) -> PhysicsWeights:
    """sigma_phy from the labelled training rows: how far the physics is from the truth."""
    lab = tr["labelled"]
    if not lab.any():
        return PhysicsWeights([100.0] * 4, 200.0, weight)
    y = tr["fz_true"][lab]
    sl = np.sqrt(np.mean((y - base_fz(tr, base)[lab]) ** 2, 0))
    sv = float(np.sqrt(np.mean((y.sum(1) - tr["f_vert"][lab]) ** 2)))
    return PhysicsWeights(np.maximum(sl, 5.0).tolist(), max(sv, 5.0), weight)


def to_tensors(d: dict, base: str) -> dict[str, torch.Tensor]:
    f = lambda a: torch.as_tensor(np.asarray(a, np.float32))
    return {"features": f(d["features"]), "dpc_now": f(d["dpc_now"]), "dpc_prev": f(d["dpc_prev"]),
            "fz_phys": f(base_fz(d, base)), "fz_link": f(base_fz(d, base)), "f_vert": f(d["f_vert"]),
            "fz_true": f(np.nan_to_num(d["fz_true"])), "labelled": torch.as_tensor(d["labelled"].astype(bool))}


def draw_noise(net: DamperBPINN, k: int, b: int, gen: torch.Generator) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    noise = None
    if net.cfg.dropout != "none":
        noise = torch.randn(k, b, net.n_noise, generator=gen)
        if net.cfg.dropout == "ns":
            noise = noise * net.cfg.noise_sigma
    wnoise = torch.randn(k, b, net.n_out, generator=gen) if net.cfg.bayes else None
    return noise, wnoise


@torch.no_grad()
def predict(net: DamperBPINN, d: dict, base: str, k: int = 32, seed: int = 0, chunk: int = 4096,
            mc: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
    """MC prediction (mean, sigma) in N; a deterministic net (no dropout, no Bayes) uses K = 1."""
    net.eval()
    head = PredictiveHead(net)
    gen = torch.Generator().manual_seed(seed)
    stochastic = net.cfg.dropout != "none" or net.cfg.bayes
    if mc is None:
        mc = stochastic
    kk = k if mc else 1
    t = to_tensors(d, base)
    n = t["features"].shape[0]
    means, sigmas = [], []
    for i in range(0, n, chunk):
        sl = slice(i, min(n, i + chunk))
        b = sl.stop - sl.start
        noise, wnoise = draw_noise(net, kk, b, gen) if mc else (None, None)
        if noise is None and net.cfg.dropout == "ns" and mc:
            noise = torch.zeros(kk, b, net.n_noise)
        if not mc:
            r, lv = net(t["features"][sl], t["dpc_now"][sl], t["dpc_prev"][sl], None, None)
            fz = net.fz(r, t["fz_phys"][sl].unsqueeze(0))
            means.append(fz.mean(0).numpy())
            sigmas.append(torch.sqrt(net.aleatoric_var(lv).mean(0)).numpy())
            continue
        if wnoise is None:
            wnoise = torch.zeros(kk, b, net.n_out)
        m, s, _ = head(t["features"][sl], t["dpc_now"][sl], t["dpc_prev"][sl], t["fz_phys"][sl], noise, wnoise)
        means.append(m.numpy())
        sigmas.append(s.numpy())
    return np.concatenate(means).astype(float), np.concatenate(sigmas).astype(float)


def fit(cfg: ModelConfig, tr: dict, va: dict, tc: TrainConfig, *, progress: bool = True,
        checkpoint: str | Path | None = None, desc: str = "train") -> tuple[DamperBPINN, dict]:
    """Minimise the negative ELBO; early stopping on the labelled validation RMSE (mean pass)."""
    seed_everything(tc.seed)
    norm = fit_normalisation(tr, tc.base, tc.sigma_data)
    net = DamperBPINN(cfg, norm)
    phys = physics_weights(tr, tc.base, tc.physics_weight) if tc.physics_weight > 0 else None
    t = to_tensors(tr, tc.base)
    n = t["features"].shape[0]
    va_lab = {k: (v[va["labelled"]] if isinstance(v, np.ndarray) and v.shape[:1] == va["labelled"].shape else v)
              for k, v in va.items()}
    opt = torch.optim.Adam(net.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(s / max(tc.max_steps, 1), 1.0))))
    gen = torch.Generator().manual_seed(tc.seed)
    best, ref, best_state, bad = math.inf, math.inf, None, 0
    hist: dict = {"step": [], "loss": [], "val_rmse": [], "data": [], "physics": [], "kl": []}
    t0 = time.time()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=tc.max_steps, desc=desc, leave=False, dynamic_ncols=True)
    run = {"loss": 0.0, "data": 0.0, "physics": 0.0, "kl": 0.0}
    stopped = "max_steps"
    for step in range(1, tc.max_steps + 1):
        net.train()
        idx = torch.randint(0, n, (min(tc.batch, n),), generator=gen)
        batch = {k: v[idx] for k, v in t.items()}
        noise, wnoise = draw_noise(net, 1, idx.shape[0], gen)
        out = elbo_terms(net, batch, n, phys, noise, wnoise, tc.kl_weight)
        opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
        opt.step()
        sched.step()
        for k, old in run.items():
            run[k] = 0.98 * old + 0.02 * float(out[k].detach()) if step > 1 else float(out[k].detach())
        if bar is not None:
            bar.update(1)
        if step % tc.eval_every == 0 or step == tc.max_steps:
            m, _ = predict(net, va_lab, tc.base, mc=False)
            v = float(np.sqrt(np.mean((m - va_lab["fz_true"]) ** 2))) if len(m) else run["loss"]
            for k in ("loss", "data", "physics", "kl"):
                hist[k].append(run[k])
            hist["step"].append(step)
            hist["val_rmse"].append(v)
            if bar is not None:
                bar.set_postfix(loss=f"{run['loss']:.3f}", val_rmse=f"{v:.1f}")
            if v < best - 1e-3:  # best weights: any improvement
                best = v
                best_state = {k: x.detach().clone() for k, x in net.state_dict().items()}
                if checkpoint is not None:
                    Path(checkpoint).parent.mkdir(parents=True, exist_ok=True)
                    torch.save({"state": best_state, "cfg": cfg.to_dict(), "norm": norm.to_dict(),
                                "train": tc.to_dict(), "step": step}, checkpoint)
            if v < ref * (1.0 - tc.min_delta_rel) - 1e-3:  # convergence: only improvements > min_delta_rel count
                ref, bad = v, 0
            else:
                bad += 1
                if bad >= tc.patience:
                    stopped = "early_stop"
                    break
            if (time.time() - t0) / 60 > tc.max_minutes:
                stopped = "time_budget"
                break
    if bar is not None:
        bar.close()
    if best_state is not None:
        net.load_state_dict(best_state)
    hist.update(best_val_rmse=best, steps=step, stopped=stopped, seconds=time.time() - t0,
                sigma_link=phys.sigma_link if phys else None, sigma_vert=phys.sigma_vert if phys else None)
    return net.eval(), hist


def default_config(**kw) -> ModelConfig:
    return ModelConfig(n_features=feat.N_FEATURES, dpc_dim=DPC_DIM, **kw)


def data_only_mask() -> tuple[bool, ...]:
    return tuple(i not in PHYSICS_FEATURES for i in range(feat.N_FEATURES))
