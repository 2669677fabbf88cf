"""Negative ELBO of the Damper-B-PINN (paper Eq. for L(zeta), Sec. III-C), per training row.

    L = E_q[ -log p(O_data | w) - log p(O_phy | w) ] + KL(q || p) / N

* data term: Gaussian NLL of the transducer Fz on labelled rows, variance = aleatoric
  head (exp(logvar) s^2) + sigma_data^2;
* physics term at collocation points (every row, labelled or not, unlabelled segments
  included): Gaussian NLL of the physics residual vector with precision 1/sigma_phy^2:
    r_link_i = (Fz_i - Fz_prior_i) / sigma_link_i      the network's departure from the
                                                       physics prior of corner i (batch key
                                                       "fz_prior": the linkage statics, or the
                                                       basic model's Fz in that ablation)
    r_vert   = (sum_i Fz_i - F_vert) / sigma_vert      whole-car vertical balance:
                                                       F_vert = m a_z + downforce(v)
  (F_vert comes from `tools.train.data`, computed once in numpy per row.)
* KL: analytic, mean-field Gaussian output layer vs. its Gaussian prior, divided by the
  number of training rows N (the per-row ELBO).
The expectation over q is a one-sample Monte Carlo estimate (one draw of the NS-Dropout and
weight noise per row and step).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

LOG2PI = 1.8378770664093453


@dataclass
class PhysicsWeights:
    sigma_link: list[float]  # N per corner (initial value when learned)
    sigma_vert: float  # N
    weight: float = 1.0  # multiplies the physics NLL (1 = the ELBO as written)
    learned: bool = False  # sigma_phy are parameters of the likelihood, learned with the network


class PhysicsSigma(torch.nn.Module):
    """sigma_phy of the physics likelihood p(O_phy | w) = N(0, sigma_phy^2).

    Fixed ("empirical" or a number): the given value. Learned: sigma_phy = sigma_0 exp(softplus(theta)),
    theta a parameter of the likelihood trained with the network (Gaussian NLL incl. its log sigma term),
    sigma_0 the empirical-Bayes value (RMS of physics - truth on the labelled training rows). The floor
    sigma_0 is what makes it safe: a freely learned sigma_phy collapses (the untrained net sits on the
    physics, its departure is ~0, sigma_phy shrinks, the pull 1/sigma_phy^2 grows and holds the net
    there - measured: sigma_link -> 3-5 N, val RMSE stuck at the first evaluation). With the floor the
    prior is never tighter than the physics' own measured error, and where the network must depart
    further from a systematically wrong physics, theta grows and the pull weakens."""

    def __init__(self, pw: PhysicsWeights):
        super().__init__()
        self.register_buffer("log0_link", torch.log(torch.tensor(pw.sigma_link, dtype=torch.float32)))
        self.register_buffer("log0_vert", torch.log(torch.tensor(float(pw.sigma_vert))))
        self.learned = bool(pw.learned)
        self.theta_link = torch.nn.Parameter(torch.full((len(pw.sigma_link),), -4.0), requires_grad=self.learned)
        self.theta_vert = torch.nn.Parameter(torch.tensor(-4.0), requires_grad=self.learned)
        self.weight = float(pw.weight)

    @property
    def log_link(self) -> torch.Tensor:
        return self.log0_link + (torch.nn.functional.softplus(self.theta_link) if self.learned else 0.0)

    @property
    def log_vert(self) -> torch.Tensor:
        return self.log0_vert + (torch.nn.functional.softplus(self.theta_vert) if self.learned else 0.0)

    def values(self) -> tuple[list[float], float]:
        with torch.no_grad():
            return torch.exp(self.log_link).tolist(), float(torch.exp(self.log_vert))


def gaussian_nll(err: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
    return 0.5 * (err * err / var + torch.log(var) + LOG2PI)


def elbo_terms(net, batch: dict, n_train: int, phys: PhysicsWeights | PhysicsSigma | None,
               noise: torch.Tensor | None, wnoise: torch.Tensor | None, kl_weight: float = 1.0) -> dict:
    """Dict of scalar tensors: data, physics, kl, loss (the negative ELBO per row)."""
    r, logvar = net(batch["history"], batch["dpc_now"], batch["dpc_prev"], batch["mask"], noise, wnoise)
    r, logvar = r[0], logvar[0]
    fz = net.fz(r, batch["fz_phys"])
    lab = batch["labelled"]
    out = {}
    if lab.any():
        y = batch["fz_true"][lab]
        var = net.aleatoric_var(logvar[lab])
        # normalised units (divide by s^2) keep the scale O(1); NLL differs by a constant only
        s2 = net.res_scale ** 2
        # per-row ELBO: the data term is summed over the labelled rows and divided by all rows of the
        # batch (unlabelled rows contribute 0), like the physics term; fully labelled: a plain mean
        share = lab.float().mean()
        out["data"] = gaussian_nll(y - fz[lab], var).sub(0.5 * torch.log(s2)).mean() * 4 * share
    else:
        out["data"] = torch.zeros(())
    if isinstance(phys, PhysicsWeights):
        phys = PhysicsSigma(phys)
    if phys is not None and phys.weight > 0:
        # Gaussian NLL of the physics residuals (the log sigma term matters only when sigma is learned)
        r_link = (fz - batch["fz_prior"]) * torch.exp(-phys.log_link)
        r_vert = (fz.sum(-1) - batch["f_vert"]) * torch.exp(-phys.log_vert)
        out["physics"] = phys.weight * ((0.5 * r_link ** 2 + phys.log_link).sum(-1)
                                        + 0.5 * r_vert ** 2 + phys.log_vert).mean()
    else:
        out["physics"] = torch.zeros(())
    out["kl"] = kl_weight * net.kl() / max(n_train, 1)
    out["loss"] = out["data"] + out["physics"] + out["kl"]
    out["fz"] = fz.detach()
    return out
