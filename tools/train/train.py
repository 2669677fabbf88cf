"""Training loop shared by `python -m tools.train` and the accuracy benchmark."""

from __future__ import annotations

import math
import random
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from fsae_wheelload import features as feat
from fsae_wheelload.history import DEFAULT_LAGS, lag_rows
from fsae_wheelload.window import DPC_DIM

from .losses import PhysicsSigma, PhysicsWeights, elbo_terms
from .network import DamperBPINN, ModelConfig, Normalisation, PredictiveHead
from .ridge_skip import fit_skip_ridge

# Envelope (d0, d1, d2) of a model with the linear blend target (ModelConfig.linear_target), chosen on
# val, fresh segments and the demo log (docs/model.md "Linear blend target"): the estimate leaves the MLP
# for the linear part as soon as a row leaves the training range, and the linear part never fades to
# physics-only (d2 infinite): such a model is trained on one car and runs on that car only (the ONNX
# metadata's vehicle hash), so "far outside" means harder driving, never a new car.
LINEAR_TARGET_ENVELOPE = (0.0, 1.0, math.inf)

PHYSICS_FEATURES = tuple(i for i, n in enumerate(feat.FEATURE_NAMES)
                         if n.startswith(("fz_phys", "f_axis", "g_axis", "wheel_travel")))


@dataclass
class TrainConfig:
    """Training loop settings. Stopping is by convergence on val: the LR halves after
    `lr_patience` evaluations without a val improvement, training stops after `patience`; the
    step cap is a safety net set far above where that happens, and there is no wall-clock cut-off
    unless `max_minutes` is given (it makes the result depend on the machine)."""

    batch: int = 512
    lr: float = 2e-3
    weight_decay: float = 0.0
    max_steps: int = 40000  # cap; convergence stops long before (the card says which stopped it)
    max_minutes: float | None = None
    eval_every: int = 250
    patience: int = 8  # evaluations without a val improvement (> min_delta_rel) -> stop
    min_delta_rel: float = 0.0  # an improvement smaller than this share of the val RMSE does not reset patience
    lr_patience: int = 3  # evaluations without val improvement -> LR / 2
    min_lr: float = 1e-4
    physics_weight: float = 0.01  # chosen on val (docs/model.md): 1 and 0.1 held the passenger cars near the physics
    physics_sigma: str = "learned"  # "learned" | "empirical" | a number in N (all corners and the sum)
    sigma_data: float = 5.0
    kl_weight: float = 1.0
    seed: int = 0
    base: str = "linkage"  # residual base & physics target: "linkage" | "basic"
    channel_dropout: float = 0.5  # per-row probability of dropping each optional channel group
    skip_fit: str = "ridge"  # with ModelConfig.linear_skip: "ridge" (closed form, frozen), "ridge_tuned", "sgd" (zero start)

    def to_dict(self) -> dict:
        return asdict(self)


def seed_everything(seed: int) -> None:
    """Seeds and deterministic kernels: same data + seed -> same weights -> same ONNX bytes."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)


def _std(x: np.ndarray, axis=0) -> np.ndarray:
    s = np.nanstd(x, axis=axis)
    return np.where(np.isfinite(s) & (s > 1e-9), s, 1.0)


def base_fz(d: dict, base: str) -> np.ndarray:
    return d["fz_phys"] if base == "linkage" else d["fz_basic"]


def _present(tr: dict) -> np.ndarray:
    """(n, F) bool: the feature is real on that row (its optional group, if any, is present)."""
    on = np.ones(tr["features"].shape, bool)
    for j, cols in enumerate(feat.GROUP_FEATURES):
        on[:, list(cols)] &= (_mask(tr)[:, j] > 0)[:, None]
    return on


def fit_normalisation(tr: dict, base: str, sigma_data: float) -> Normalisation:
    """Feature/DPC scaling, residual scale and the training envelope, all from train rows only."""
    lab = tr["labelled"]
    res = tr["fz_true"][lab] - base_fz(tr, base)[lab]
    scale = np.maximum(_std(res), 10.0) if lab.any() else np.full(4, 100.0)
    dd = tr["dpc_now"] - tr["dpc_prev"]
    x = np.where(_present(tr), tr["features"], np.nan)
    with warnings.catch_warnings():  # a group absent from every train row: all-NaN columns, mean 0, std 1
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nan_to_num(np.nanmean(x, 0))
        std = _std(x)
        z = (x - mean) / std
        lo, hi = np.nan_to_num(np.nanmin(z, 0), nan=0.0), np.nan_to_num(np.nanmax(z, 0), nan=0.0)
    return Normalisation(
        feat_mean=mean.tolist(), feat_std=std.tolist(),
        dpc_mean=np.nanmean(tr["dpc_now"], 0).tolist(), dpc_std=_std(tr["dpc_now"]).tolist(),
        ddpc_std=_std(dd).tolist(), res_scale=scale.tolist(),
        out_offset=(np.nanmean(tr["fz_true"][lab], 0) if lab.any() else np.zeros(4)).tolist(),
        sigma_data=sigma_data, env_lo=lo.tolist(), env_hi=hi.tolist())


def physics_weights(tr: dict, base: str, weight: float, sigma: str = "empirical") -> PhysicsWeights:
    """sigma_phy: the empirical-Bayes start (how far the physics is from the truth on the labelled
    training rows), learned from there (`sigma="learned"`), or a fixed number of newtons."""
    try:
        fixed = float(sigma)
    except ValueError:
        fixed = None
        if sigma not in ("learned", "empirical"):
            raise ValueError(f"physics sigma: expected 'learned', 'empirical' or a number in N, got {sigma!r}")
    if fixed is not None:
        if not fixed > 0:
            raise ValueError(f"physics sigma: expected a positive number of newtons, got {sigma!r}")
        return PhysicsWeights([fixed] * 4, fixed, weight, False)
    lab = tr["labelled"]
    if not lab.any():
        return PhysicsWeights([100.0] * 4, 200.0, weight, sigma == "learned")
    y = tr["fz_true"][lab]
    sl = np.sqrt(np.mean((y - base_fz(tr, base)[lab]) ** 2, 0))
    sv = float(np.sqrt(np.mean((y.sum(1) - tr["f_vert"][lab]) ** 2)))
    return PhysicsWeights(np.maximum(sl, 5.0).tolist(), max(sv, 5.0), weight, sigma == "learned")


def _history(d: dict, lags: tuple[int, ...]) -> np.ndarray:
    """(n, L, F) history of the rows: ``d["history"]`` (from `data.stack`), else the rows taken as
    consecutive samples within each ``seg`` (edge-padded at a segment's start), as `history.lagged`."""
    h = d.get("history")
    if h is not None:
        return h
    x = np.asarray(d["features"], np.float32)
    seg = np.asarray(d.get("seg", np.zeros(len(x), int)))
    start = np.r_[0, np.flatnonzero(np.diff(seg) != 0) + 1]
    first = np.repeat(start, np.diff(np.r_[start, len(x)]))
    return x[lag_rows(np.arange(len(x)), lags, first)]


def _usable(d: dict) -> dict:
    """The rows whose whole history window is valid (``hist_ok`` from `data.stack`; all if absent)."""
    ok = d.get("hist_ok")
    if ok is None or ok.all():
        return d
    n = len(ok)
    return {k: (v[ok] if isinstance(v, np.ndarray) and v.shape[:1] == (n,) else v) for k, v in d.items()}


def _mask(d: dict) -> np.ndarray:
    """Presence mask: ``d["mask"]``, else 1 where every feature of the group is finite and not all 0."""
    m = d.get("mask")
    if m is not None:
        return m
    f = np.asarray(d["features"])
    return np.stack([np.isfinite(f[:, list(c)]).all(1) & (f[:, list(c)] != 0).any(1) for c in feat.GROUP_FEATURES],
                    1).astype(np.float32)


def to_tensors(d: dict, base: str, lags: tuple[int, ...] = DEFAULT_LAGS) -> dict[str, torch.Tensor]:
    f = lambda a: torch.as_tensor(np.asarray(a, np.float32))
    return {"history": f(_history(d, lags)), "mask": f(_mask(d)), "dpc_now": f(d["dpc_now"]), "dpc_prev": f(d["dpc_prev"]),
            "fz_phys": f(base_fz(d, base)), "fz_prior": f(base_fz(d, base)), "f_vert": f(d["f_vert"]),
            "fz_true": f(np.nan_to_num(d["fz_true"])), "labelled": torch.as_tensor(d["labelled"].astype(bool)),
            **({"seg": torch.as_tensor(np.asarray(d["seg"], np.int64))} if "seg" in d else {})}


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
            mc: bool | None = None, envelope: bool = True, details: bool = False):
    """MC prediction (mean, sigma) in N, what the exported graph gives (calibrated, blended toward
    physics outside the envelope; `envelope=False`: the raw model); a deterministic net (no dropout,
    no Bayes) uses K = 1. `details=True` also returns (envelope distance, blend weight)."""
    net.eval()
    head = PredictiveHead(net, envelope=envelope)
    gen = torch.Generator().manual_seed(seed)
    stochastic = net.cfg.dropout != "none" or net.cfg.bayes
    if mc is None:
        mc = stochastic
    kk = k if mc else 1
    t = to_tensors(d, base, tuple(net.cfg.lags))
    n = t["history"].shape[0]
    bad = ~torch.isfinite(t["history"]).all(2).all(1)  # window reaches an invalid row: physics (as the runtime)
    if bad.any():
        t["history"] = torch.where(bad[:, None, None], torch.zeros(()), t["history"])
    means, sigmas, ds, ws = [], [], [], []
    for i in range(0, n, chunk):
        sl = slice(i, min(n, i + chunk))
        b = sl.stop - sl.start
        noise, wnoise = draw_noise(net, kk, b, gen) if mc else (None, None)
        if noise is None and net.cfg.dropout == "ns" and mc:
            noise = torch.zeros(kk, b, net.n_noise)
        if wnoise is None and mc:
            wnoise = torch.zeros(kk, b, net.n_out)
        m, s, _, dd, w = head(t["history"][sl], t["dpc_now"][sl], t["dpc_prev"][sl], t["fz_phys"][sl], t["mask"][sl],
                              noise, wnoise)
        means.append(m.numpy())
        sigmas.append(s.numpy())
        ds.append(dd.numpy())
        ws.append(w.numpy())
    out = np.concatenate(means).astype(float), np.concatenate(sigmas).astype(float)
    if bad.any():
        b = bad.numpy()
        fzp = np.asarray(base_fz(d, base), float)[b]
        nm = net.norm
        out[0][b] = fzp
        out[1][b] = np.asarray(nm.cal_phys) * (nm.phys_floor + nm.phys_rel * np.abs(fzp))
    if details:
        return out + (np.concatenate(ds).astype(float), np.concatenate(ws).astype(float))
    return out


def fit(cfg: ModelConfig, tr: dict, va: dict, tc: TrainConfig, *, progress: bool = True,
        checkpoint: str | Path | None = None, desc: str = "train", calibrate_on_val: bool = True
        ) -> tuple[DamperBPINN, dict]:
    """Minimise the negative ELBO; stop on convergence of the labelled validation RMSE (mean pass),
    keep the best-val weights, then calibrate sigma on val (`calibrate`). tr/va from `data.stack`."""
    seed_everything(tc.seed)
    tr, va = _usable(tr), _usable(va)
    norm = fit_normalisation(tr, tc.base, tc.sigma_data)
    if cfg.linear_target:
        norm.env_d0, norm.env_d1, norm.env_d2 = LINEAR_TARGET_ENVELOPE
    net = DamperBPINN(cfg, norm)
    phys = PhysicsSigma(physics_weights(tr, tc.base, tc.physics_weight, tc.physics_sigma)) \
        if tc.physics_weight > 0 else None
    t = to_tensors(tr, tc.base, tuple(cfg.lags))
    n = t["history"].shape[0]
    if t["history"].shape[1] != len(cfg.lags):
        raise ValueError(f"training rows carry {t['history'].shape[1]} history lags, the model {len(cfg.lags)}: "
                         "stack them with the model's lags")
    va_lab = {k: (v[va["labelled"]] if isinstance(v, np.ndarray) and v.shape[:1] == va["labelled"].shape else v)
              for k, v in va.items()}
    skip_info = None
    if net.skip is not None and (tc.skip_fit != "sgd" or cfg.linear_target):
        if tc.skip_fit not in ("ridge", "ridge_tuned") and not cfg.linear_target:
            raise ValueError(f"skip_fit: expected 'ridge', 'ridge_tuned' or 'sgd', got {tc.skip_fit!r}")
        # a linear target is never trained on (it is not in the loss): the ridge solution, frozen
        skip_info = fit_skip_ridge(net, t, to_tensors(va_lab, tc.base, tuple(cfg.lags)),
                                   freeze=tc.skip_fit == "ridge" or cfg.linear_target)
    params = [p for p in net.parameters() if p.requires_grad] + (
        [p for p in phys.parameters() if p.requires_grad] if phys else [])
    opt = torch.optim.Adam(params, lr=tc.lr, weight_decay=tc.weight_decay)
    gen = torch.Generator().manual_seed(tc.seed)
    best, ref, best_state, bad, since_lr = math.inf, math.inf, None, 0, 0
    hist: dict = {"step": [], "loss": [], "val_rmse": [], "data": [], "physics": [], "kl": [], "lr": []}
    t0 = time.time()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=tc.max_steps, desc=desc, leave=False, dynamic_ncols=True)
    run = {"loss": 0.0, "data": 0.0, "physics": 0.0, "kl": 0.0}
    stopped = "max_steps"
    step = 0
    for step in range(1, tc.max_steps + 1):
        net.train()
        idx = torch.randint(0, n, (min(tc.batch, n),), generator=gen)
        batch = {k: v[idx] for k, v in t.items()}
        noise, wnoise = draw_noise(net, 1, idx.shape[0], gen)
        out = elbo_terms(net, batch, n, phys, noise, wnoise, tc.kl_weight)
        opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        torch.nn.utils.clip_grad_norm_(params, 5.0)
        opt.step()
        for k, old in run.items():
            run[k] = 0.98 * old + 0.02 * float(out[k].detach()) if step > 1 else float(out[k].detach())
        if bar is not None:
            bar.update(1)
        if step % tc.eval_every == 0 or step == tc.max_steps:
            m, _ = predict(net, va_lab, tc.base, mc=False, envelope=False)
            v = float(np.sqrt(np.mean((m - va_lab["fz_true"]) ** 2))) if len(m) else run["loss"]
            for k in ("loss", "data", "physics", "kl"):
                hist[k].append(run[k])
            hist["step"].append(step)
            hist["val_rmse"].append(v)
            hist["lr"].append(opt.param_groups[0]["lr"])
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
                ref, bad, since_lr = v, 0, 0
            else:
                bad += 1
                since_lr += 1
                if bad >= tc.patience:
                    stopped = "early_stop"
                    break
                if since_lr >= tc.lr_patience:
                    since_lr = 0
                    for g in opt.param_groups:
                        g["lr"] = max(g["lr"] * 0.5, tc.min_lr)
            if tc.max_minutes is not None and (time.time() - t0) / 60 > tc.max_minutes:
                stopped = "time_budget"
                break
    if bar is not None:
        bar.close()
    if best_state is not None:
        net.load_state_dict(best_state)
    sl, sv = phys.values() if phys else (None, None)
    hist.update(best_val_rmse=best, steps=step, stopped=stopped, seconds=time.time() - t0,
                sigma_link=sl, sigma_vert=sv, physics_sigma=tc.physics_sigma, physics_weight=tc.physics_weight,
                skip=skip_info)
    net.eval()
    if calibrate_on_val and va_lab["labelled"].any():
        hist["calibration"] = calibrate(net, va_lab, tc.base, seed=tc.seed)
    return net, hist


def _conformal(err: np.ndarray, sigma: np.ndarray, level: float = 0.95) -> np.ndarray:
    """Per-corner factor c with P(|err| <= 1.96 c sigma) = level on these rows (split conformal)."""
    z = np.abs(err) / np.maximum(sigma, 1e-6)
    q = np.quantile(z, level, axis=0, method="higher")
    return q / 1.959964


def set_calibration(net: DamperBPINN, cal_model, cal_phys, sig_map=None) -> None:
    """The val calibration into the net: per-corner factors and the sigma-level map ((x, y) knots; None or
    empty: identity)."""
    net.norm.cal_model = [float(x) for x in cal_model]
    net.norm.cal_phys = [float(x) for x in cal_phys]
    x, y = sig_map or ([], [])
    net.norm.sig_map_x, net.norm.sig_map_y = [float(v) for v in x], [float(v) for v in y]
    net.cal_model.copy_(torch.tensor(net.norm.cal_model))
    net.cal_phys.copy_(torch.tensor(net.norm.cal_phys))


SIGMA_MAP_BINS = 5
SIGMA_MAP_MIN_PER_BIN = 500  # (row, corner) values per bin; fewer val rows: no map (the per-corner factor alone)
# A level is corrected only where its val coverage leaves the target band: on the FS car every level
# was inside it, and a full map fitted there did not carry to fresh segments (docs/model.md "Sigma-level map").
SIGMA_MAP_BAND = (0.93, 0.97)


def sigma_map_knots(err: np.ndarray, sigma: np.ndarray, bins: int = SIGMA_MAP_BINS,
                    level: float = 0.95) -> tuple[list[float], list[float]]:
    """Split conformal per sigma level: the rows (all corners pooled) in `bins` equal-count bins of the
    calibrated sigma; in a bin whose coverage at 1.96 sigma is outside SIGMA_MAP_BAND, the factor c_b with
    P(|err| <= 1.96 c_b sigma) = level (else 1). Knots at the bins' median ln sigma^2 -> ln (c_b sigma)^2,
    made non-decreasing so the mapped sigma rises with sigma. Returns ([], []) (no map) where every bin is
    inside the band, there are too few rows or the bins do not separate."""
    xs, ys = [], []
    for c, cov, q in sigma_levels(err, sigma, bins, level):
        xs.append(c)
        ys.append(c + 2.0 * math.log(max(1.0 if SIGMA_MAP_BAND[0] <= cov <= SIGMA_MAP_BAND[1] else q, 1e-3)))
    if not xs or np.any(np.diff(xs) <= 1e-9) or np.allclose(ys, xs, rtol=0.0, atol=0.0):
        return [], []
    return xs, np.maximum.accumulate(ys).tolist()


def sigma_levels(err: np.ndarray, sigma: np.ndarray, bins: int = SIGMA_MAP_BINS,
                 level: float = 0.95) -> list[tuple[float, float, float]]:
    """Per equal-count bin of sigma (all corners pooled): (median ln sigma^2, coverage at 1.96 sigma, the
    conformal factor for `level`); [] with fewer than SIGMA_MAP_MIN_PER_BIN values a bin."""
    ok = np.isfinite(err) & np.isfinite(sigma) & (sigma > 0)
    v, z = np.log(sigma[ok] ** 2), np.abs(err[ok]) / sigma[ok]
    if v.size < bins * SIGMA_MAP_MIN_PER_BIN:
        return []
    order = np.argsort(v, kind="stable")
    return [(float(np.median(v[p])), float(np.mean(z[p] <= 1.959964)),
             float(np.quantile(z[p], level, method="higher")) / 1.959964) for p in np.array_split(order, bins)]


def calibrate(net: DamperBPINN, va: dict, base: str, seed: int = 0, k: int = 32) -> dict:
    """Split-conformal sigma scale on the labelled val rows: first the physics band (floor + rel |Fz|, used
    where the estimate blends toward physics) per corner, then the model's MC sigma (inside the envelope) per
    corner, then per sigma level (`sigma_map_knots`). Returns the factors and the val coverage after."""
    set_calibration(net, [1.0] * 4, [1.0] * 4)
    y = va["fz_true"]
    fzp = base_fz(va, base)
    band = net.norm.phys_floor + net.norm.phys_rel * np.abs(fzp)
    cp = _conformal(y - fzp, band)
    m, s = predict(net, va, base, k=k, seed=seed, envelope=False)
    cm = _conformal(y - m, s)
    s = s * cm
    knots = sigma_map_knots(y - m, s)
    levels = [[round(math.exp(c / 2), 2), round(cov, 4)] for c, cov, _ in sigma_levels(y - m, s)]
    set_calibration(net, cm, cp, knots)
    m, s, _, w = predict(net, va, base, k=k, seed=seed, details=True)
    cov = float(np.mean(np.abs(y - m) <= 1.959964 * s))
    return {"cal_model": cm.tolist(), "cal_phys": cp.tolist(), "sig_map_x": knots[0], "sig_map_y": knots[1],
            "sigma_levels": levels,
            "val_coverage": cov,
            "val_rmse_blended": float(np.sqrt(np.mean((m - y) ** 2))),
            "val_rmse_physics": float(np.sqrt(np.mean((fzp - y) ** 2))),
            "val_envelope_fraction": float(np.mean(w > 0))}


# A model of one vehicle (it runs on that car only: the ONNX metadata's vehicle hash): the ridge on the
# physics residual over the history window is the blend target (clipped to the training residual range)
# and also in the MLP's residual, frozen, with the MLP bounded by B tanh(o / B), B = 2 (chosen on val,
# docs/model.md "Ridge skip in the residual of a one-vehicle model"). A pooled or leave-one-vehicle-out
# model has none of it: a linear fit to several cars extrapolates badly on each and on a new one.
ONE_VEHICLE = {"linear_target": True, "linear_skip": True, "mlp_bound": 2.0}


def default_config(one_vehicle: bool = False, **kw) -> ModelConfig:
    """The Damper-B-PINN's configuration for this runtime's features (history lags, mask groups);
    `one_vehicle` adds ONE_VEHICLE's parts where `kw` does not set them."""
    kw.setdefault("lags", DEFAULT_LAGS)
    if one_vehicle:
        for k, v in ONE_VEHICLE.items():
            kw.setdefault(k, v)
    return ModelConfig(n_features=feat.N_FEATURES, dpc_dim=DPC_DIM, group_features=feat.GROUP_FEATURES, **kw)


def data_only_mask() -> tuple[bool, ...]:
    return tuple(i not in PHYSICS_FEATURES for i in range(feat.N_FEATURES))
