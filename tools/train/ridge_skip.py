"""The model's linear skip path fitted in closed form (ridge) before the MLP trains.

A jointly trained linear skip (`ModelConfig.linear_skip`, zero start) was no better on val than
none (docs/model.md). Ridge on the physics residual over a causal window is the best FS method
without upright accelerometers in docs/results.md, so the skip starts where that baseline ends:
the exact ridge solution on the network's own first-layer input x = [normalised history, mask]
for the residual target r = (Fz_true - Fz_linkage) / s, with the penalty chosen on val. The MLP
(with FiLM, NS-Dropout and the Bayesian output) then learns what a linear map of the window leaves.
"""

from __future__ import annotations

import numpy as np
import torch

LAMBDAS = tuple(10.0 ** np.arange(-7, 1))  # penalty relative to each column's variance (as the bench's ridge)


@torch.no_grad()
def _design(net, t: dict, chunk: int = 65536) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x (n, D) float64, r (n, 4) float64, ok (n,) bool) on the labelled rows of ``t`` (to_tensors)."""
    lab = t["labelled"].numpy().astype(bool)
    xs = []
    for i in range(0, len(lab), chunk):
        sl = slice(i, i + chunk)
        z, _ = net.normalised(t["history"][sl], t["mask"][sl])
        xs.append(torch.cat([z.reshape(z.shape[0], -1), t["mask"][sl]], -1).double().numpy())
    x = np.concatenate(xs)[lab]
    r = ((t["fz_true"] - t["fz_phys"]) / net.res_scale).double().numpy()[lab]
    ok = np.isfinite(x).all(1) & np.isfinite(r).all(1)
    return x[ok], r[ok], ok


def fit_skip_ridge(net, t_train: dict, t_val: dict, freeze: bool = True) -> dict:
    """Set ``net.skip`` to the ridge solution (lambda by val RMSE in N); freeze it unless told not to.
    Returns the chosen lambda and the val RMSE of linkage + skip alone."""
    if net.skip is None:
        raise ValueError("fit_skip_ridge: the model has no linear skip (ModelConfig.linear_skip)")
    x, r, _ = _design(net, t_train)
    xv, rv, _ = _design(net, t_val)
    if len(x) == 0:
        raise ValueError("fit_skip_ridge: no labelled training rows")
    n, d = x.shape
    xa = np.c_[x, np.ones(n)]
    g, b = xa.T @ xa, xa.T @ r
    var = np.maximum(x.var(0), 1e-12)
    pen = np.r_[var, 0.0]  # the intercept is not penalised
    s = net.res_scale.double().numpy()
    best = None
    for lam in LAMBDAS:
        w = np.linalg.solve(g + lam * n * np.diag(pen) + 1e-9 * np.eye(d + 1), b)
        if len(xv):
            e = float(np.sqrt(np.mean(((np.c_[xv, np.ones(len(xv))] @ w - rv) * s) ** 2)))
        else:
            e = float(np.sqrt(np.mean(((xa @ w - r) * s) ** 2)))
        if best is None or e < best[0]:
            best = (e, lam, w)
    e, lam, w = best
    with torch.no_grad():
        net.skip.weight.copy_(torch.as_tensor(w[:d].T, dtype=net.skip.weight.dtype))
        net.skip.bias.copy_(torch.as_tensor(w[d], dtype=net.skip.bias.dtype))
    net.skip.weight.requires_grad_(not freeze)
    net.skip.bias.requires_grad_(not freeze)
    rv_phys = float(np.sqrt(np.mean((rv * s) ** 2))) if len(xv) else float("nan")
    return {"lambda": lam, "val_rmse_skip": e, "val_rmse_linkage": rv_phys, "frozen": freeze, "rows": n}
