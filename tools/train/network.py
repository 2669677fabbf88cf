"""Damper-B-PINN in torch (paper Sec. III-C/D), written so the ONNX export is deterministic.

Every random draw is an explicit input tensor:
  * ``noise``  (K, B, H_total): NS-Dropout pre-sigmoid noise h ~ N(0, sigma_ns^2), one column
    per hidden unit (hidden layers concatenated in order).
  * ``wnoise`` (K, B, 2*4): standard normal noise of the Bayesian output layer (local
    reparameterisation: the pre-activation of a mean-field Gaussian layer is itself Gaussian,
    so one draw per output and row replaces a weight draw, with lower gradient variance).

K samples are broadcast on a leading axis: the first layer is computed once for the batch,
everything after the first NS-Dropout carries (K, B, .). One ``session.run`` gives all K.

NS-Dropout (Sec. III-C): H = 1/2 * sigmoid(h) + 1/2 in (1/2, 1), x' = H * x. The
deterministic "mean pass" feeds h = 0, i.e. H = 0.75 for every unit; because sigmoid(-h) =
1 - sigmoid(h), E[H] = 0.75 *exactly* for any sigma, so the h = 0 pass is the expectation
of the multiplier (no rescaling is applied in training or prediction: the network learns
with multipliers around 0.75 and the mean pass uses exactly that mean).

DPC / FiLM (Sec. III-D): dx = x_t - x_{t-1}; D = MLP_D([dx, x_t]); g = sigmoid(MLP_g(x_t));
[gamma, beta] = Linear(g * D), one (gamma, beta) per hidden layer, applied as
gamma * F + beta to the layer's pre-activation F. The Linear is initialised at zero and
gamma is written as 1 + Linear_gamma(.), so an untrained DPC is the identity modulation.

Bayesian part: the output layer's weights and biases are mean-field Gaussian,
q(w) = prod N(mu, softplus(rho)^2), prior p(w) = prod N(0, prior_sigma^2); the KL is analytic
(`BayesLinear.kl`).

Output: per corner a residual r and an aleatoric log-variance, both in units of the
per-corner residual scale s: Fz = fz_phys + s * r (the linkage statics carries the bulk of
the load and its geometry; the network learns what the quasi-static model leaves out:
unsprung inertia, tyre-force share errors, damper hysteresis). With the linear skip (an option, off
by default: docs/model.md "Ridge skip and MLP bound (tried, not shipped)"; fitted by ridge before the
MLP: `ridge_skip`), r = x W_s + b_s + B tanh(o / B).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
from torch import nn
from torch.nn import functional as F

from fsae_wheelload.history import DEFAULT_LAGS

N_CORNERS = 4


@dataclass
class ModelConfig:
    n_features: int
    dpc_dim: int
    lags: tuple[int, ...] = DEFAULT_LAGS  # history lags in samples (fsae_wheelload.history)
    group_features: tuple[tuple[int, ...], ...] = ()  # feature columns of each presence-mask group
    hidden: tuple[int, ...] = (64, 64)
    dpc_hidden: int = 32
    dropout: str = "ns"  # "ns" (NS-Dropout) | "standard" (MC dropout) | "none"
    noise_sigma: float = 1.0  # sigma of h for NS-Dropout
    dropout_p: float = 0.1  # for "standard"
    dpc: bool = True
    bayes: bool = True
    prior_sigma: float = 1.0
    init_rho: float = -6.0  # softplus(-6) ~ 2.5e-3: start near-deterministic
    residual: bool = True  # Fz = fz_phys + s * r, else Fz = s * r + offset
    aleatoric: bool = True
    logvar_min: float = -9.0
    logvar_max: float = 4.0
    feature_mask: tuple[bool, ...] | None = None  # None = all features used
    # A linear path from the (normalised) input to the residual mean, beside the MLP: r = MLP(x) + x W_s.
    # Extrapolates linearly where the SiLU trunk saturates (a ridge on the physics residual does well on
    # the aggressive segments); deterministic, so the MC spread stays the Bayesian layer's and NS-Dropout's.
    linear_skip: bool = False
    # Soft bound on the MLP's share of the residual, r_mlp = B tanh(o / B) (residual-scale units; 0 = off):
    # in the training range |o| stays well below B (docs/model.md), but on rows unlike any in training
    # the SiLU trunk can put out tens of s, i.e. kN; the bound keeps that error finite (chosen on val).
    mlp_bound: float = 0.0
    # The ridge on the physics residual as the blend target only, not in the MLP's residual: the MLP is the
    # default model's (same weights), and outside the envelope the estimate blends toward the linear part
    # instead of physics-only (it extrapolates as the linear dynamics it fits do). Needs a model trained on
    # one vehicle: a linear fit to other cars extrapolates badly on a new one (docs/model.md).
    # With linear_skip as well, the same (clipped) linear part is in the MLP's residual *and* the target:
    # the MLP learns what the ridge leaves, and outside the envelope the estimate is the ridge's.
    linear_target: bool = False

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Normalisation:
    """Affine maps baked into the graph (all float lists, JSON-able for metadata)."""

    feat_mean: list[float]
    feat_std: list[float]
    dpc_mean: list[float]
    dpc_std: list[float]
    ddpc_std: list[float]  # scale of x_t - x_{t-1}
    res_scale: list[float]  # s per corner [N]
    out_offset: list[float] = field(default_factory=lambda: [0.0] * N_CORNERS)  # direct mode only
    sigma_data: float = 5.0  # N, transducer noise floor added to the aleatoric variance
    # Training envelope (train rows only, normalised units): per-feature range; outside it the estimate
    # blends toward physics: w = clip((d - env_d0) / (env_d1 - env_d0), 0, 1), d = max over the history
    # window and the present features of the distance beyond [env_lo, env_hi] in train stds.
    env_lo: list[float] = field(default_factory=list)
    env_hi: list[float] = field(default_factory=list)
    env_d0: float = 0.5
    env_d1: float = 3.0
    # With the linear skip the blend target is the linear part, Fz_linkage + s x W_s (it extrapolates as
    # the linear dynamics it fits do), itself faded to physics-only between env_d1 and env_d2 (a new car:
    # everything far outside): target = Fz_linkage + (1 - w2) s x W_s, w2 = clip((d - d1) / (d2 - d1), 0, 1).
    env_d2: float = 20.0
    # Calibration on val (conformal): sigma_model *= cal_model, physics band (floor + rel |Fz|) *= cal_phys;
    # at full blend sigma is widened by (1 + env_widen).
    cal_model: list[float] = field(default_factory=lambda: [1.0] * N_CORNERS)
    cal_phys: list[float] = field(default_factory=lambda: [1.0] * N_CORNERS)
    # Sigma-level map (val, after cal_model): ln sigma_model^2 -> the piecewise-linear curve through the knots
    # (sig_map_x, sig_map_y), slope 1 beyond the end knots (a constant factor there); [] = identity. A per-corner
    # factor alone left small sigmas too narrow and large ones too wide (docs/model.md "Sigma-level map").
    sig_map_x: list[float] = field(default_factory=list)
    sig_map_y: list[float] = field(default_factory=list)
    phys_floor: float = 40.0
    phys_rel: float = 0.06
    env_widen: float = 1.0

    def to_dict(self) -> dict:
        return asdict(self)


def sigma_map_hinges(x: list[float], y: list[float]) -> tuple[float, list[float], list[float]]:
    """The sigma-level map as hinges: h(v) = v + a + sum_j k_j relu(v - x_j) (v = ln sigma^2), the curve
    through (x_j, y_j) with slope 1 below x_0 and above the last knot. Returns (a, x, k)."""
    if not x:
        return 0.0, [], []
    slopes = [1.0] + [(y[j + 1] - y[j]) / (x[j + 1] - x[j]) for j in range(len(x) - 1)] + [1.0]
    return float(y[0] - x[0]), list(x), [slopes[j + 1] - slopes[j] for j in range(len(x))]


def apply_sigma_map(var: torch.Tensor, norm: Normalisation) -> torch.Tensor:
    """sigma^2 through the sigma-level map (identity when the map is empty)."""
    a, x, k = sigma_map_hinges(norm.sig_map_x, norm.sig_map_y)
    if not x:
        return var
    v = torch.log(torch.clamp(var, min=1e-30))
    hinge = torch.relu(v.unsqueeze(-1) - torch.tensor(x, dtype=var.dtype)) @ torch.tensor(k, dtype=var.dtype)
    return torch.exp(v + a + hinge)


def ns_multiplier(h: torch.Tensor) -> torch.Tensor:
    """NS-Dropout multiplier H = sigmoid(h)/2 + 1/2, in (1/2, 1)."""
    return 0.5 * torch.sigmoid(h) + 0.5


class BayesLinear(nn.Module):
    """Mean-field Gaussian linear layer, local reparameterisation, analytic KL to N(0, s_p^2)."""

    def __init__(self, n_in: int, n_out: int, prior_sigma: float = 1.0, init_rho: float = -6.0):
        super().__init__()
        self.w_mu = nn.Parameter(torch.empty(n_in, n_out))
        nn.init.kaiming_uniform_(self.w_mu.T, a=math.sqrt(5))
        self.w_mu.data *= 0.1
        self.b_mu = nn.Parameter(torch.zeros(n_out))
        self.w_rho = nn.Parameter(torch.full((n_in, n_out), init_rho))
        self.b_rho = nn.Parameter(torch.full((n_out,), init_rho))
        self.prior_sigma = prior_sigma

    def sigmas(self) -> tuple[torch.Tensor, torch.Tensor]:
        return F.softplus(self.w_rho), F.softplus(self.b_rho)

    def forward(self, x: torch.Tensor, eps: torch.Tensor | None) -> torch.Tensor:
        mean = x @ self.w_mu + self.b_mu
        if eps is None:
            return mean
        sw, sb = self.sigmas()
        var = (x * x) @ (sw * sw) + sb * sb
        return mean + torch.sqrt(var + 1e-12) * eps

    def kl(self) -> torch.Tensor:
        """KL(q || p) = sum log(s_p/s_q) + (s_q^2 + mu^2) / (2 s_p^2) - 1/2."""
        sp = self.prior_sigma
        out = torch.zeros(())
        for mu, s in ((self.w_mu, self.sigmas()[0]), (self.b_mu, self.sigmas()[1])):
            out = out + (math.log(sp) - torch.log(s) + (s * s + mu * mu) / (2 * sp * sp) - 0.5).sum()
        return out


class DPC(nn.Module):
    """Damper-characteristic physics conditioning: FiLM parameters from x_t, x_{t-1}."""

    def __init__(self, dim: int, hidden: int, film_sizes: tuple[int, ...]):
        super().__init__()
        self.mlp_d = nn.Sequential(nn.Linear(2 * dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden))
        self.mlp_g = nn.Sequential(nn.Linear(dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden))
        self.film = nn.Linear(hidden, 2 * sum(film_sizes))
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)
        self.sizes = film_sizes

    def forward(self, x_t: torch.Tensor, dx: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        d = self.mlp_d(torch.cat([dx, x_t], -1))
        g = torch.sigmoid(self.mlp_g(x_t))
        gb = self.film(g * d)
        out, i = [], 0
        for n in self.sizes:
            gamma = 1.0 + gb[..., i:i + n]
            beta = gb[..., i + n:i + 2 * n]
            out.append((gamma, beta))
            i += 2 * n
        return out


class DamperBPINN(nn.Module):
    """Main network + DPC + Bayesian output; normalisation inside (raw SI inputs)."""

    def __init__(self, cfg: ModelConfig, norm: Normalisation):
        super().__init__()
        self.cfg = cfg
        self.norm = norm
        f = lambda v: torch.tensor(v, dtype=torch.float32)
        mask = torch.ones(cfg.n_features) if cfg.feature_mask is None else f([float(m) for m in cfg.feature_mask])
        self.register_buffer("feat_mean", f(norm.feat_mean))
        self.register_buffer("feat_istd", mask / f(norm.feat_std))  # masked features read as 0
        self.register_buffer("feat_used", mask)
        g = len(cfg.group_features)
        onehot = torch.zeros(max(g, 1), cfg.n_features)
        for j, cols in enumerate(cfg.group_features):
            onehot[j, list(cols)] = 1.0
        self.register_buffer("group_onehot", onehot[:g] if g else onehot[:0])
        self.register_buffer("keep_base", 1.0 - onehot[:g].sum(0) if g else torch.ones(cfg.n_features))
        nf = cfg.n_features
        self.register_buffer("env_lo", f(norm.env_lo) if norm.env_lo else torch.full((nf,), -1e6))
        self.register_buffer("env_hi", f(norm.env_hi) if norm.env_hi else torch.full((nf,), 1e6))
        self.register_buffer("cal_model", f(norm.cal_model))
        self.register_buffer("cal_phys", f(norm.cal_phys))
        self.register_buffer("dpc_mean", f(norm.dpc_mean))
        self.register_buffer("dpc_istd", 1.0 / f(norm.dpc_std))
        self.register_buffer("ddpc_istd", 1.0 / f(norm.ddpc_std))
        self.register_buffer("res_scale", f(norm.res_scale))
        self.register_buffer("out_offset", f(norm.out_offset))
        self.register_buffer("var_floor", torch.tensor(float(norm.sigma_data) ** 2))
        layers, n_in = [], cfg.n_features * len(cfg.lags) + g
        for h in cfg.hidden:
            layers.append(nn.Linear(n_in, h))
            n_in = h
        self.hidden = nn.ModuleList(layers)
        n_out = 2 * N_CORNERS if cfg.aleatoric else N_CORNERS
        self.n_out = n_out
        if cfg.bayes:
            self.out = BayesLinear(n_in, n_out, cfg.prior_sigma, cfg.init_rho)
        else:
            self.out = nn.Linear(n_in, n_out)
            self.out.weight.data *= 0.1
            nn.init.zeros_(self.out.bias)
        self.dpc = DPC(cfg.dpc_dim, cfg.dpc_hidden, tuple(cfg.hidden)) if cfg.dpc else None
        if cfg.linear_skip or cfg.linear_target:
            self.skip = nn.Linear(cfg.n_features * len(cfg.lags) + g, N_CORNERS)
            nn.init.zeros_(self.skip.weight)
            nn.init.zeros_(self.skip.bias)
        else:
            self.skip = None
        if cfg.linear_target:
            # the blend target's linear part is clipped to the residual range seen in training, per corner
            # (residual-scale units; set by ridge_skip.fit_skip_ridge): a ridge fitted on few segments
            # must not extrapolate to kilonewtons where the MLP is blended out (docs/model.md)
            self.register_buffer("lin_lo", torch.full((N_CORNERS,), -1e6))
            self.register_buffer("lin_hi", torch.full((N_CORNERS,), 1e6))

    @property
    def n_noise(self) -> int:
        return int(sum(self.cfg.hidden))

    def _mult(self, z: torch.Tensor, n: int) -> torch.Tensor | None:
        if self.cfg.dropout == "ns":
            return ns_multiplier(z)
        if self.cfg.dropout == "standard":
            # Inverted MC dropout driven by the same standard-normal input: keep where z > z_p.
            # (the "noise" input is then N(0,1), and the mean pass uses the keep-all mask 1.)
            p = self.cfg.dropout_p
            zp = math.sqrt(2.0) * torch.erfinv(torch.tensor(2 * p - 1.0))
            return (z > zp).to(z.dtype) / (1 - p)
        return None

    def keep(self, mask: torch.Tensor) -> torch.Tensor:
        """(B, F): 1 for features the row may use, 0 for the features of an absent optional group."""
        if self.group_onehot.shape[0] == 0:
            return self.keep_base.expand(mask.shape[0], -1)
        return self.keep_base + mask @ self.group_onehot

    def normalised(self, history: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(z (B, L, F) normalised history with absent groups at 0, keep (B, F))."""
        keep = self.keep(mask)
        return (history - self.feat_mean) * self.feat_istd * keep.unsqueeze(1), keep

    def envelope(self, history: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(d, w), each (B,): distance beyond the training range (train stds, max over the history
        window and the features the row uses) and the blend weight toward the blend target."""
        z, keep = self.normalised(history, mask)
        ex = F.relu(z - self.env_hi) + F.relu(self.env_lo - z)
        d = (ex * (keep * self.feat_used).unsqueeze(1)).amax(dim=(1, 2))
        n = self.norm
        w = torch.clamp((d - n.env_d0) / max(n.env_d1 - n.env_d0, 1e-6), 0.0, 1.0)
        return d, w

    def linear_weight(self, d: torch.Tensor) -> torch.Tensor:
        """w2 (B,): how far the blend target has faded from the linear part to physics-only."""
        n = self.norm
        return torch.clamp((d - n.env_d1) / max(n.env_d2 - n.env_d1, 1e-6), 0.0, 1.0)

    def blends_to_linear(self) -> bool:
        """The blend target is Fz_linkage + the linear skip (residual model with a skip), else physics."""
        return self.skip is not None and self.cfg.residual

    def linear_residual(self, history: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """(B, 4) the linear skip's residual x W_s + b_s (residual-scale units); as a blend target
        (linear_target) clipped to the training residual range [lin_lo, lin_hi]."""
        z, _ = self.normalised(history, mask)
        r = self.skip(torch.cat([z.reshape(z.shape[0], -1), mask], -1))
        if self.cfg.linear_target:
            r = torch.maximum(torch.minimum(r, self.lin_hi), self.lin_lo)
        return r

    def forward(self, history: torch.Tensor, dpc_now: torch.Tensor, dpc_prev: torch.Tensor, mask: torch.Tensor,
                noise: torch.Tensor | None = None, wnoise: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (r, logvar), each (K, B, 4) (K = 1 without noise), in residual-scale units.

        history: (B, L, F) raw feature rows at cfg.lags (row 0 = now); mask: (B, G) presence of the
        optional groups (1 = present; 0 = the trained 'absent' path, their features read 0).
        noise: (K, B, H_total) pre-sigmoid NS-Dropout noise (None = mean pass);
        wnoise: (K, B, n_out) Bayesian-layer noise (None = mean weights).
        """
        z, _ = self.normalised(history, mask)
        x = torch.cat([z.reshape(z.shape[0], -1), mask], -1)
        films = None
        if self.dpc is not None:
            xt = (dpc_now - self.dpc_mean) * self.dpc_istd
            dx = (dpc_now - dpc_prev) * self.ddpc_istd
            films = self.dpc(xt, dx)
        h = x.unsqueeze(0)
        j = 0
        for i, lin in enumerate(self.hidden):
            n = lin.out_features
            a = lin(h)
            if films is not None:
                gamma, beta = films[i]
                a = gamma * a + beta
            a = F.silu(a)
            if noise is not None and self.cfg.dropout != "none":
                a = a * self._mult(noise[..., j:j + n], n)
            elif self.cfg.dropout == "ns":
                a = a * 0.75  # mean pass: h = 0 -> H = E[H] = 0.75
            h = a
            j += n
        if self.cfg.bayes:
            o = self.out(h, wnoise)
        else:
            o = self.out(h)
        r = o[..., :N_CORNERS]
        if self.cfg.mlp_bound > 0:
            b = self.cfg.mlp_bound
            r = b * torch.tanh(r / b)
        if self.skip is not None and self.cfg.linear_skip:
            r_lin = self.skip(x)
            if self.cfg.linear_target:  # both: the same clipped linear part in the residual and as the target
                r_lin = torch.maximum(torch.minimum(r_lin, self.lin_hi), self.lin_lo)
            r = r + r_lin
        if self.cfg.aleatoric:
            logvar = self.cfg.logvar_min + (self.cfg.logvar_max - self.cfg.logvar_min) * torch.sigmoid(
                o[..., N_CORNERS:] + 0.8)  # init: logvar ~ 0, var ~ s^2
        else:
            logvar = torch.full_like(r, self.cfg.logvar_min)
        return r, logvar

    def fz(self, r: torch.Tensor, fz_phys: torch.Tensor) -> torch.Tensor:
        base = fz_phys if self.cfg.residual else self.out_offset
        return base + self.res_scale * r

    def kl(self) -> torch.Tensor:
        return self.out.kl() if self.cfg.bayes else torch.zeros(())

    def aleatoric_var(self, logvar: torch.Tensor) -> torch.Tensor:
        """Aleatoric variance in N^2: exp(logvar) s^2 + sigma_data^2."""
        return torch.exp(logvar) * self.res_scale ** 2 + self.var_floor


class PredictiveHead(nn.Module):
    """The exported graph: K MC samples on the batch axis -> mean, sigma, samples (N), envelope.

    sigma_model = map(cal_model * sqrt(var of samples (epistemic) + mean aleatoric variance)), map = the
    sigma-level map (`apply_sigma_map`, identity until calibrated); outside the
    training envelope (blend weight w > 0) the estimate is the mixture of the model and a target t:
    mean = (1 - w) mean_model + w t, var = (1 - w) sigma_model^2 + w sigma_phys^2
    + w (1 - w) (mean_model - t)^2, sigma = max(sqrt(var), sigma_model) (1 + env_widen w), sigma_phys =
    cal_phys (phys_floor + phys_rel |fz_phys|). t = fz_phys, or with the linear skip its linear part
    fz_phys + (1 - w2) s x W_s, faded to physics-only by w2 (`DamperBPINN.linear_weight`) far outside.
    `envelope=False` gives the raw model (training)."""

    def __init__(self, net: DamperBPINN, envelope: bool = True):
        super().__init__()
        self.net = net
        self.use_envelope = envelope

    def forward(self, history, dpc_now, dpc_prev, fz_phys, mask, noise, wnoise):
        net = self.net
        r, logvar = net(history, dpc_now, dpc_prev, mask, noise, wnoise if net.cfg.bayes else None)
        samples = net.fz(r, fz_phys.unsqueeze(0))  # (K, B, 4)
        mean = samples.mean(0)
        epi = ((samples - mean.unsqueeze(0)) ** 2).mean(0)
        ale = net.aleatoric_var(logvar).mean(0)
        if net.norm.sig_map_x:
            sig = torch.sqrt(apply_sigma_map((epi + ale) * net.cal_model ** 2, net.norm))
        else:
            sig = torch.sqrt(epi + ale) * net.cal_model
        d, w = net.envelope(history, mask)
        if not self.use_envelope:
            w = torch.zeros_like(w)
        n = net.norm
        wc = w.unsqueeze(-1)
        sp = net.cal_phys * (n.phys_floor + n.phys_rel * torch.abs(fz_phys))
        target = fz_phys
        if net.blends_to_linear():
            w2 = net.linear_weight(d).unsqueeze(-1)
            target = fz_phys + (1 - w2) * net.res_scale * net.linear_residual(history, mask)
        mean_b = (1 - wc) * mean + wc * target
        var = (1 - wc) * sig * sig + wc * sp * sp + wc * (1 - wc) * (mean - target) ** 2
        sigma = torch.maximum(torch.sqrt(var), sig) * (1 + n.env_widen * wc)  # never narrower than the model
        samples_b = (1 - wc.unsqueeze(0)) * samples + wc.unsqueeze(0) * target.unsqueeze(0)
        return mean_b, sigma, samples_b, d, w
