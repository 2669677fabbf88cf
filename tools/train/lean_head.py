"""The exported predictive head in fewer onnxruntime nodes: `PredictiveHead`'s maths, constants folded.

At batch 1 each onnxruntime node costs ~0.3-0.5 us whatever its size (docs/runtime.md), so the
graph the logger runs is written for few nodes; `network.PredictiveHead` stays the reference
(training, `export.torch_predict`) and tests/test_model.py holds the two equal. What is folded,
all exactly (up to float32 rounding), at export:

* input normalisation into the first layer: z = (h - mu) istd keep, and
  [z_flat, mask] W0 + b0 = [h keep, mask] A0 + c0 with A0 = [istd W0_h; W0_m - onehot M],
  c0 = b0 - keep_base M, M = sum over lags of diag(mu istd) W0_h (keep = keep_base + mask onehot);
* the DPC's normalisation into its first layers (one Gemm on [x_t, x_{t-1}] for both MLPs, one
  block-diagonal Gemm for their second layers);
* FiLM's gamma = 1 + g into the FiLM bias, and each hidden layer's bias b into beta:
  gamma (h W + b) + beta = gamma (h W) + (beta + gamma b), linear in the FiLM output;
* the aleatoric log-variance offset (+0.8) into the output bias, s^2 and the conformal scale into
  the exponent: cal^2 (exp(lv) s^2 + sd^2) = exp(lv + ln(cal^2 s^2)) + cal^2 sd^2;
* the sigma-level map (``Normalisation.sig_map_x/y``) as hinges on ln sigma_m^2:
  v + a + relu(v - x) k (`network.sigma_map_hinges`);
* the envelope: relu(z - hi) + relu(lo - z) = relu(|z - mid| - half) for lo <= hi, in raw units
  (|h - c| istd - half), divided by (d1 - d0) so the blend weight is one Clip;
* the linear skip (``ModelConfig.linear_skip``) folded like the first layer, and the MLP bound's 1 / B
  into the output layer's residual columns: B tanh(o / B) = B tanh(o');
* the blend: mean - fz_phys = s mean(r) (residual model), and
  max(sqrt(var), sigma_m) = sqrt(sigma_m^2 + w relu(sp^2 - sigma_m^2 + (1 - w)(mean - t)^2)), with the
  target t - fz_phys = s (1 - w2) r_lin (0 without the linear skip); as a blend target
  (``ModelConfig.linear_target``) r_lin is clipped to the training residual range (Min, Max).
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from .network import N_CORNERS, DamperBPINN, sigma_map_hinges


def _c(x) -> torch.Tensor:
    return torch.as_tensor(x, dtype=torch.float64)


class LeanHead(nn.Module):
    """Same inputs and outputs as `PredictiveHead` (envelope on): (mean, sigma, samples, d, w)."""

    def __init__(self, net: DamperBPINN):
        super().__init__()
        net = net.eval()
        cfg, n = net.cfg, net.norm
        self.cfg = cfg
        reg = lambda name, t: self.register_buffer(name, t.detach().to(torch.float32).contiguous())
        d = lambda t: t.detach().double()
        nf, nl = cfg.n_features, len(cfg.lags)
        self.n_groups = g = len(cfg.group_features)
        mu, istd, used = d(net.feat_mean), d(net.feat_istd), d(net.feat_used)
        onehot, base = d(net.group_onehot), d(net.keep_base)
        # -- first layer (and the linear skip): normalisation and the keep mask's constant part folded in
        def fold(w: torch.Tensor, bias: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            """[z_flat, mask] w + bias = [h keep, mask] a + c, for w (L F + G, n)."""
            wz = w[: nl * nf].reshape(nl, nf, -1)
            m = (mu * istd)[:, None] * wz.sum(0)  # (F, n)
            parts = [(istd[None, :, None] * wz).reshape(nl * nf, -1)]
            if g:
                parts.append(w[nl * nf:] - onehot @ m)
            return torch.cat(parts, 0), bias - base @ m

        lin0 = net.hidden[0]
        a0, c0 = fold(d(lin0.weight).T, d(lin0.bias))
        reg("a0", a0)
        biases = [c0] + [d(lin.bias) for lin in net.hidden[1:]]
        self.skip = net.skip is not None
        self.linear_target = bool(cfg.linear_target)
        self.linear_skip = bool(cfg.linear_skip)
        if self.skip:
            a_s, c_s = fold(d(net.skip.weight).T, d(net.skip.bias))
            reg("skip_w", a_s)
            reg("skip_b", c_s)
        if self.linear_target:
            reg("lin_lo", d(net.lin_lo))
            reg("lin_hi", d(net.lin_hi))
        for i, lin in enumerate(net.hidden[1:], 1):
            reg(f"w{i}", d(lin.weight).T)
        if g:
            reg("onehot", onehot)
            reg("keep_base", base)
        self.sizes = [lin.out_features for lin in net.hidden]
        # -- DPC (paper Sec. IV: FiLM from x_t and x_t - x_{t-1})
        self.dpc = net.dpc is not None
        if self.dpc:
            dp = net.dpc
            dmu, distd, ddistd = d(net.dpc_mean), d(net.dpc_istd), d(net.ddpc_istd)
            nd = dmu.numel()
            wd0, bd0 = d(dp.mlp_d[0].weight).T, d(dp.mlp_d[0].bias)  # (2D, Hd): rows [dx; x_t]
            wg0, bg0 = d(dp.mlp_g[0].weight).T, d(dp.mlp_g[0].bias)  # (D, Hd)
            wa, wb = wd0[:nd], wd0[nd:]
            hd = bd0.numel()
            p = torch.zeros(2 * nd, 2 * hd, dtype=torch.float64)
            p[:nd, :hd] = ddistd[:, None] * wa + distd[:, None] * wb
            p[nd:, :hd] = -ddistd[:, None] * wa
            p[:nd, hd:] = distd[:, None] * wg0
            pb = torch.cat([bd0 - (dmu * distd) @ wb, bg0 - (dmu * distd) @ wg0])
            reg("dpc_w1", p)
            reg("dpc_b1", pb)
            q = torch.zeros(2 * hd, 2 * hd, dtype=torch.float64)
            q[:hd, :hd] = d(dp.mlp_d[2].weight).T
            q[hd:, hd:] = d(dp.mlp_g[2].weight).T
            reg("dpc_w2", q)
            reg("dpc_b2", torch.cat([d(dp.mlp_d[2].bias), d(dp.mlp_g[2].bias)]))
            self.hd = hd
            wf, bf = d(dp.film.weight).T.clone(), d(dp.film.bias).clone()  # (Hd, 2 sum H)
            i0 = 0
            for k, nk in enumerate(self.sizes):
                gs, bs = slice(i0, i0 + nk), slice(i0 + nk, i0 + 2 * nk)
                c = biases[k]
                wf[:, bs] = wf[:, bs] + wf[:, gs] * c  # beta' = beta + (1 + g) c
                bf[bs] = bf[bs] + c + bf[gs] * c
                bf[gs] = bf[gs] + 1.0  # gamma = 1 + g
                i0 += 2 * nk
            reg("film_w", wf)
            reg("film_b", bf)
            self.film_sizes = [x for nk in self.sizes for x in (nk, nk)]
        else:
            for k, c in enumerate(biases):
                reg(f"b{k}", c)
        # -- output layer; the log-variance offset (+0.8) in its bias
        self.bayes = cfg.bayes
        off = torch.zeros(net.n_out, dtype=torch.float64)
        if cfg.aleatoric:
            off[N_CORNERS:] = 0.8
        # the MLP bound B tanh(o / B): 1 / B folded into the residual columns (mean and variance)
        self.mlp_bound = float(cfg.mlp_bound)
        col = torch.ones(net.n_out, dtype=torch.float64)
        if self.mlp_bound > 0:
            col[:N_CORNERS] = 1.0 / self.mlp_bound
        if cfg.bayes:
            sw, sb = (d(x) for x in net.out.sigmas())
            reg("out_w", d(net.out.w_mu) * col)
            reg("out_b", (d(net.out.b_mu) + off) * col)
            reg("out_vw", sw * sw * col * col)
            reg("out_vb", sb * sb * col * col + 1e-12)
        else:
            reg("out_w", d(net.out.weight).T * col)
            reg("out_b", (d(net.out.bias) + off) * col)
        # -- MC statistics: sigma_m^2 = (cal s)^2 var(r) + mean(exp(lv' + ln(cal^2 s^2))) + cal^2 sd^2
        s, cal = d(net.res_scale), d(net.cal_model)
        self.aleatoric = cfg.aleatoric
        reg("res_scale", s)
        reg("var_r_scale", (cal * s) ** 2)
        lmin, lmax = float(cfg.logvar_min), float(cfg.logvar_max)
        self.lv_span = lmax - lmin
        reg("lv_off", lmin + torch.log(torch.clamp((cal * s) ** 2, min=1e-30)))
        floor2 = cal * cal * d(net.var_floor)
        if not cfg.aleatoric:
            floor2 = floor2 + cal * cal * math.exp(lmin) * s * s
        reg("ale_floor", floor2)
        a, x, k = sigma_map_hinges(n.sig_map_x, n.sig_map_y)
        self.sig_map = bool(x)
        if self.sig_map:  # sigma-level map on ln sigma_m^2: one Log, one hinge MatMul, one Exp
            self.sig_map_a = a
            reg("sig_map_x", _c(x))
            reg("sig_map_k", _c(k))
        self.residual = cfg.residual
        reg("out_offset", d(net.out_offset))
        # -- envelope, in raw units, scaled by 1 / (d1 - d0)
        lo, hi = _c(n.env_lo or [-1e6] * nf), _c(n.env_hi or [1e6] * nf)
        if bool((lo > hi).any()):
            raise ValueError("training envelope with lo > hi: retrain (the envelope is computed on train rows)")
        span = max(n.env_d1 - n.env_d0, 1e-6)
        self.env_span, self.env_d0 = span, float(n.env_d0) / span
        safe = torch.where(istd > 0, istd, torch.ones_like(istd))
        reg("env_c", torch.where(used > 0, mu + 0.5 * (lo + hi) / safe, torch.zeros_like(mu)))
        reg("env_a", torch.where(used > 0, istd, torch.zeros_like(istd)) / span)
        reg("env_b", torch.where(used > 0, 0.5 * (hi - lo), torch.zeros_like(lo)) / span)
        # -- physics band and widening at full blend
        cp = d(net.cal_phys)
        reg("sp_rel", cp * float(n.phys_rel))
        reg("sp_floor", cp * float(n.phys_floor))
        self.widen = float(n.env_widen)
        # blend target: the linear part, faded to physics by w2 = clip((d - d1) / (d2 - d1)) = clip(m k2 - c2)
        self.to_linear = net.blends_to_linear()
        span2 = max(float(n.env_d2) - float(n.env_d1), 1e-6)
        self.lin_k2, self.lin_c2 = span / span2, float(n.env_d1) / span2
        self.lin_fades = not math.isinf(float(n.env_d2))  # d2 infinite (LINEAR_TARGET_ENVELOPE): w2 = 0, no nodes
        self._mult = net._mult
        self.dropout = cfg.dropout

    def forward(self, history, dpc_now, dpc_prev, fz_phys, mask, noise, wnoise):
        b = history.shape[0]
        # envelope (the history's distance beyond the training range, absent groups left out)
        y = torch.abs(history - self.env_c) * self.env_a - self.env_b
        if self.n_groups:
            keep = torch.addmm(self.keep_base, mask, self.onehot).unsqueeze(1)  # (B, 1, F)
            y = y * keep
            hk = history * keep
        else:
            hk = history
        m = torch.amax(y, dim=(1, 2))
        dist = F.relu(m)  # the reference's d / (d1 - d0): its max includes the 0 of left-out features
        w = torch.clamp((m if self.env_d0 >= 0.0 else dist) - self.env_d0, 0.0, 1.0)
        dist = dist * self.env_span
        # first layer on the raw history (normalisation folded), then FiLM, SiLU, NS-Dropout
        x = torch.reshape(hk, (b, -1))
        if self.n_groups:
            x = torch.cat([x, mask], 1)
        a = x @ self.a0
        if self.dpc:
            u = F.silu(torch.addmm(self.dpc_b1, torch.cat([dpc_now, dpc_prev], 1), self.dpc_w1))
            dd, gg = torch.split(torch.addmm(self.dpc_b2, u, self.dpc_w2), [self.hd, self.hd], 1)
            films = torch.split(torch.addmm(self.film_b, torch.sigmoid(gg) * dd, self.film_w), self.film_sizes, 1)
        j = 0
        h = None
        for k, nk in enumerate(self.sizes):
            if k:
                a = h @ getattr(self, f"w{k}")
            a = films[2 * k] * a + films[2 * k + 1] if self.dpc else a + getattr(self, f"b{k}")
            a = F.silu(a)
            if noise is not None and self.dropout != "none":
                a = a * self._mult(noise[..., j:j + nk], nk)
            else:
                if noise is None and self.dropout == "ns":
                    a = a * 0.75  # the mean pass: h = 0 -> E[H] = 0.75, as DamperBPINN.forward
                if k == 0:
                    a = a.unsqueeze(0)
            h = a
            j += nk
        # output layer (local reparameterisation: mean + sqrt(var) eps)
        o = h @ self.out_w + self.out_b
        if self.bayes and wnoise is not None:
            o = o + torch.sqrt((h * h) @ self.out_vw + self.out_vb) * wnoise
        r = o[..., :N_CORNERS]
        if self.mlp_bound > 0:
            r = torch.tanh(r) * self.mlp_bound
        if self.skip:
            r_lin = torch.addmm(self.skip_b, x, self.skip_w)
            if self.linear_target:  # the blend target's linear part is clipped to the train range
                r_lin = torch.maximum(torch.minimum(r_lin, self.lin_hi), self.lin_lo)
            if self.linear_skip:  # in the MLP's residual as well
                r = r + r_lin
        m_r = r.mean(0)
        dr = r - m_r
        sig2 = (dr * dr).mean(0) * self.var_r_scale + self.ale_floor
        if self.aleatoric:
            lv = torch.sigmoid(o[..., N_CORNERS:]) * self.lv_span + self.lv_off
            sig2 = sig2 + torch.exp(lv).mean(0)
        if self.sig_map:
            v = torch.log(sig2)
            sig2 = torch.exp(v + torch.relu(v.unsqueeze(-1) - self.sig_map_x) @ self.sig_map_k + self.sig_map_a)
        # blend toward physics outside the envelope
        wc = w.unsqueeze(-1)
        omw = 1.0 - wc
        sm = self.res_scale * m_r
        if self.residual and self.to_linear:  # toward fz_phys + (1 - w2) s r_lin
            if self.lin_fades:
                w2 = torch.clamp(m * self.lin_k2 - self.lin_c2, 0.0, 1.0).unsqueeze(-1)
                tl = self.res_scale * ((1.0 - w2) * r_lin)
            else:
                tl = self.res_scale * r_lin
            diff = sm - tl
            wt = wc * tl
            mean_b = fz_phys + omw * sm + wt
            samples_b = fz_phys + omw * (self.res_scale * r) + wt
        elif self.residual:
            diff = sm
            mean_b = fz_phys + omw * sm
            samples_b = fz_phys + omw * (self.res_scale * r)
        else:
            diff = self.out_offset + sm - fz_phys
            mean_b = fz_phys + omw * diff
            samples_b = fz_phys + omw * (self.out_offset + self.res_scale * r - fz_phys)
        sp = torch.abs(fz_phys) * self.sp_rel + self.sp_floor
        extra = F.relu(sp * sp - sig2 + omw * diff * diff)
        sigma = torch.sqrt(sig2 + wc * extra) * (1.0 + self.widen * wc)
        return mean_b, sigma, samples_b, dist, w

