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


class _Gram:
    """[x 1]'[x 1], [x 1]'r, r'r and the column sums over labelled finite rows, accumulated in
    chunks: a pooled fold's design matrix (10^6 rows x 362 columns) would not fit in memory."""

    def __init__(self):
        self.g = self.b = self.rr = self.sx = None
        self.n = 0

    def add(self, xa: np.ndarray, r: np.ndarray) -> None:
        if self.g is None:
            self.g, self.b, self.rr, self.sx = xa.T @ xa, xa.T @ r, (r * r).sum(0), xa.sum(0)
        else:
            self.g += xa.T @ xa
            self.b += xa.T @ r
            self.rr += (r * r).sum(0)
            self.sx += xa.sum(0)
        self.n += len(r)

    def sse(self, w: np.ndarray) -> np.ndarray:
        """Per-corner sum of squared residuals of r ~ [x 1] w over the accumulated rows."""
        return np.einsum("pc,pq,qc->c", w, self.g, w) - 2 * np.einsum("pc,pc->c", w, self.b) + self.rr


@torch.no_grad()
def _gram(net, t: dict, chunk: int = 32768) -> _Gram:
    """The Gram of x = [normalised history, mask] (the first layer's input) and the residual target
    r = (Fz_true - Fz_linkage) / s on the labelled rows of ``t`` (to_tensors)."""
    gm = _Gram()
    lab = t["labelled"]
    for i in range(0, len(lab), chunk):
        sl = slice(i, i + chunk)
        z, _ = net.normalised(t["history"][sl], t["mask"][sl])
        x = torch.cat([z.reshape(z.shape[0], -1), t["mask"][sl]], -1).double().numpy()
        r = ((t["fz_true"][sl] - t["fz_phys"][sl]) / net.res_scale).double().numpy()
        ok = lab[sl].numpy().astype(bool) & np.isfinite(x).all(1) & np.isfinite(r).all(1)
        if ok.any():
            gm.add(np.c_[x[ok], np.ones(int(ok.sum()))], r[ok])
    return gm


def fit_skip_ridge(net, t_train: dict, t_val: dict, freeze: bool = True) -> dict:
    """Set ``net.skip`` to the ridge solution (lambda by val RMSE in N); freeze it unless told not to.
    Returns the chosen lambda and the val RMSE of linkage + skip alone."""
    if net.skip is None:
        raise ValueError("fit_skip_ridge: the model has no linear skip (ModelConfig.linear_skip)")
    gt, gv = _gram(net, t_train), _gram(net, t_val)
    if gt.n == 0:
        raise ValueError("fit_skip_ridge: no labelled training rows")
    d = gt.g.shape[0] - 1
    n = gt.n
    mean = gt.sx[:d] / n
    var = np.maximum(np.diag(gt.g)[:d] / n - mean ** 2, 1e-12)
    pen = np.r_[var, 0.0]  # the intercept is not penalised
    s2 = net.res_scale.double().numpy() ** 2
    ref = gv if gv.n else gt
    best = None
    for lam in LAMBDAS:
        w = np.linalg.solve(gt.g + lam * n * np.diag(pen) + 1e-9 * np.eye(d + 1), gt.b)
        e = float(np.sqrt(max(float((ref.sse(w) * s2).sum()), 0.0) / (4 * ref.n)))
        if best is None or e < best[0]:
            best = (e, lam, w)
    e, lam, w = best
    with torch.no_grad():
        net.skip.weight.copy_(torch.as_tensor(w[:d].T, dtype=net.skip.weight.dtype))
        net.skip.bias.copy_(torch.as_tensor(w[d], dtype=net.skip.bias.dtype))
    net.skip.weight.requires_grad_(not freeze)
    net.skip.bias.requires_grad_(not freeze)
    rv_phys = float(np.sqrt((gv.rr * s2).sum() / (4 * gv.n))) if gv.n else float("nan")
    return {"lambda": lam, "val_rmse_skip": e, "val_rmse_linkage": rv_phys, "frozen": freeze, "rows": n}
