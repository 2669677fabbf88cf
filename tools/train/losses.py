"""Negative ELBO of the Damper-B-PINN (paper Eq. for L(zeta), Sec. III-C), per training row.

    L = E_q[ -log p(O_data | w) - log p(O_phy | w) ] + KL(q || p) / N

* data term: Gaussian NLL of the transducer Fz on labelled rows, variance = aleatoric
  head (exp(logvar) s^2) + sigma_data^2;
* physics term at collocation points (every row, labelled or not, unlabelled segments
  included): Gaussian NLL of the physics residual vector with precision 1/sigma_phy^2:
    r_link_i = (Fz_i - Fz_linkage_i) / sigma_link_i    the network's departure from the
                                                       linkage statics of corner i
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
    sigma_link: list[float]  # N per corner
    sigma_vert: float  # N
    weight: float = 1.0  # multiplies the physics NLL (1 = the ELBO as written)


def gaussian_nll(err: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
    return 0.5 * (err * err / var + torch.log(var) + LOG2PI)


def elbo_terms(net, batch: dict, n_train: int, phys: PhysicsWeights | None,
               noise: torch.Tensor | None, wnoise: torch.Tensor | None, kl_weight: float = 1.0) -> dict:
    """Dict of scalar tensors: data, physics, kl, loss (the negative ELBO per row)."""
    r, logvar = net(batch["features"], batch["dpc_now"], batch["dpc_prev"], noise, wnoise)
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
    if phys is not None and phys.weight > 0:
        sl = torch.tensor(phys.sigma_link, dtype=fz.dtype)
        r_link = (fz - batch["fz_link"]) / sl
        r_vert = (fz.sum(-1) - batch["f_vert"]) / phys.sigma_vert
        out["physics"] = phys.weight * (0.5 * (r_link ** 2).sum(-1) + 0.5 * r_vert ** 2).mean()
    else:
        out["physics"] = torch.zeros(())
    out["kl"] = kl_weight * net.kl() / max(n_train, 1)
    out["loss"] = out["data"] + out["physics"] + out["kl"]
    out["fz"] = fz.detach()
    return out
