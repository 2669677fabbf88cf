"""The model's linear skip path fitted in closed form (ridge) before the MLP trains.

A jointly trained linear skip (`ModelConfig.linear_skip`, zero start) was no better on val than
none (docs/model.md). Ridge on the physics residual over a causal window is the best FS method
without upright accelerometers in docs/results.md, so the skip starts where that baseline ends:
the exact ridge solution on the network's own first-layer input x = [normalised history, mask]
for the residual target r = (Fz_true - Fz_linkage) / s, with the penalty chosen by leave-one-segment-out
over the train segments plus val (`fit_skip_ridge`). The MLP (with FiLM, NS-Dropout and the Bayesian
output) then learns what a linear map of the window leaves.
"""

from __future__ import annotations

import numpy as np
import torch

LAMBDAS = tuple(10.0 ** np.arange(-7, 1))  # penalty relative to each column's variance (as the bench's ridge)


class _Gram:
    """[x 1]'[x 1], [x 1]'r, r'r and the column sums over labelled finite rows, accumulated in
    chunks: a pooled fold's design matrix (10^6 rows x 362 columns) would not fit in memory."""

    def __init__(self):
        self.g = self.b = self.rr = self.sx = self.r_lo = self.r_hi = None
        self.n = 0

    def add(self, xa: np.ndarray, r: np.ndarray) -> None:
        if self.g is None:
            self.g, self.b, self.rr, self.sx = xa.T @ xa, xa.T @ r, (r * r).sum(0), xa.sum(0)
            self.r_lo, self.r_hi = r.min(0), r.max(0)
        else:
            self.g += xa.T @ xa
            self.b += xa.T @ r
            self.rr += (r * r).sum(0)
            self.sx += xa.sum(0)
            self.r_lo, self.r_hi = np.minimum(self.r_lo, r.min(0)), np.maximum(self.r_hi, r.max(0))
        self.n += len(r)

    def sse(self, w: np.ndarray) -> np.ndarray:
        """Per-corner sum of squared residuals of r ~ [x 1] w over the accumulated rows."""
        return np.einsum("pc,pq,qc->c", w, self.g, w) - 2 * np.einsum("pc,pc->c", w, self.b) + self.rr


@torch.no_grad()
def _gram(net, t: dict, chunk: int = 32768) -> tuple[_Gram, dict[int, _Gram]]:
    """The Gram of x = [normalised history, mask] (the first layer's input) and the residual target
    r = (Fz_true - Fz_linkage) / s on the labelled rows of ``t`` (to_tensors): in all, and per segment
    where ``t`` carries segment ids (``seg``) for the penalty's leave-one-segment-out choice."""
    gm, per = _Gram(), {}
    lab = t["labelled"]
    seg = t.get("seg")
    for i in range(0, len(lab), chunk):
        sl = slice(i, i + chunk)
        z, _ = net.normalised(t["history"][sl], t["mask"][sl])
        x = torch.cat([z.reshape(z.shape[0], -1), t["mask"][sl]], -1).double().numpy()
        r = ((t["fz_true"][sl] - t["fz_phys"][sl]) / net.res_scale).double().numpy()
        ok = lab[sl].numpy().astype(bool) & np.isfinite(x).all(1) & np.isfinite(r).all(1)
        if not ok.any():
            continue
        xa, ra = np.c_[x[ok], np.ones(int(ok.sum()))], r[ok]
        gm.add(xa, ra)
        if seg is not None:
            sg = seg[sl].numpy()[ok]
            for j in np.unique(sg):
                k = sg == j
                per.setdefault(int(j), _Gram()).add(xa[k], ra[k])
    return gm, per


def _solve(g: _Gram, lam: float, pen: np.ndarray) -> np.ndarray:
    return np.linalg.solve(g.g + lam * g.n * np.diag(pen) + 1e-9 * np.eye(len(pen)), g.b)


def _minus(a: _Gram, b: _Gram) -> _Gram:
    out = _Gram()
    out.g, out.b, out.rr, out.sx, out.n = a.g - b.g, a.b - b.b, a.rr - b.rr, a.sx - b.sx, a.n - b.n
    return out


def fit_skip_ridge(net, t_train: dict, t_val: dict, freeze: bool = True) -> dict:
    """Set ``net.skip`` to the ridge solution on the train rows; freeze it unless told not to.

    The penalty is the one with the least squared error, in N, summed over the val rows (fit on all of
    train) and, where ``t_train`` carries segment ids, over each labelled train segment held out in
    turn (fit on the others): with few labelled segments (a single val segment) a val-only choice
    is noise, and an under-penalised ridge extrapolates to kilonewtons (docs/model.md).
    Returns the chosen lambda and the val RMSE of linkage + skip alone."""
    if net.skip is None:
        raise ValueError("fit_skip_ridge: the model has no linear skip (ModelConfig.linear_skip)")
    (gt, per), (gv, _) = _gram(net, t_train), _gram(net, t_val)
    if gt.n == 0:
        raise ValueError("fit_skip_ridge: no labelled training rows")
    d = gt.g.shape[0] - 1
    n = gt.n
    mean = gt.sx[:d] / n
    var = np.maximum(np.diag(gt.g)[:d] / n - mean ** 2, 1e-12)
    pen = np.r_[var, 0.0]  # the intercept is not penalised
    s2 = net.res_scale.double().numpy() ** 2
    ref = gv if gv.n else gt
    folds = [(_minus(gt, gj), gj) for gj in per.values()] if len(per) > 1 else []
    best = None
    for lam in LAMBDAS:
        w = _solve(gt, lam, pen)
        e = float(np.sqrt(max(float((ref.sse(w) * s2).sum()), 0.0) / (4 * ref.n)))
        sse = (float((ref.sse(w) * s2).sum()) if gv.n or not folds else 0.0) + sum(
            float((gj.sse(_solve(rest, lam, pen)) * s2).sum()) for rest, gj in folds)
        if best is None or sse < best[0]:
            best = (sse, lam, w, e)
    _, lam, w, e = best
    with torch.no_grad():
        net.skip.weight.copy_(torch.as_tensor(w[:d].T, dtype=net.skip.weight.dtype))
        net.skip.bias.copy_(torch.as_tensor(w[d], dtype=net.skip.bias.dtype))
    net.skip.weight.requires_grad_(not freeze)
    net.skip.bias.requires_grad_(not freeze)
    if hasattr(net, "lin_lo"):  # a linear blend target: clipped to the training residual range
        with torch.no_grad():
            net.lin_lo.copy_(torch.as_tensor(gt.r_lo, dtype=net.lin_lo.dtype))
            net.lin_hi.copy_(torch.as_tensor(gt.r_hi, dtype=net.lin_hi.dtype))
    rv_phys = float(np.sqrt((gv.rr * s2).sum() / (4 * gv.n))) if gv.n else float("nan")
    out = {"lambda": lam, "val_rmse_skip": e, "val_rmse_linkage": rv_phys, "frozen": freeze, "rows": n,
           "lambda_folds": len(folds) + (1 if gv.n else 0)}
    if hasattr(net, "lin_lo"):
        s = net.res_scale.double().numpy()
        out["bound_N"] = [[float(a), float(b)] for a, b in zip(gt.r_lo * s, gt.r_hi * s)]
    return out
