"""The linkage physics as a torch graph, for one fused ONNX file per trigger (issue 10 item 1).

A transcription, op for op, of the numpy fast path that stays THE reference:
`LookupTable.interpolate` on `LinkageModel.table` (hard points + influence coefficients),
`LinkageModel.fz_details` (damper-axis force `forces.AxisForceModel`, ARB torque, unsprung
term, tyre-force shares with the Magic Formula weights `forces.axle_lateral_weights`
iterated `passes` times; paper Eq. 2-25 via the influence coefficients) and
`features.model_inputs` (feature and DPC vectors, validity). Every constant comes from the
`LinkageModel` object, so the graph follows the vehicle file and table; the parity tests
(tests/test_physics_graph.py) hold it to the numpy within float32 round-off.

`export_fused` wraps the network that `tools.train` exported (features in -> mean/sigma
out, whatever its insides) with this graph by ONNX composition, and turns its noise inputs
into a seeded constant bank of K draws shared by every row.

    python -m tools.train.physics_graph --model models/fs_car/damper_b_pinn.onnx  # -> *_fused.onnx
    python -m tools.train.physics_graph --physics-only --vehicle models/fs_car/vehicle.toml  # -> physics_fused.onnx

`export_physics_only` cuts the same graph down to the physics Fz and the table's in-range flags
(sensors and presence mask in): the per-trigger path of an estimator without a model
(`fsae_wheelload.fused.FusedPhysics`), so the physics-only fallback is not the slowest mode.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import compose, helper, numpy_helper
from torch import nn

from fsae_wheelload import features as feat
from fsae_wheelload.fused import (
    FUSED_FORMAT_VERSION,
    FUSED_OUTPUTS,
    N_SENSORS,
    PHYSICS_FUSED_INPUTS,
    PHYSICS_FUSED_OUTPUTS,
    SENSOR_NAMES,
    file_sha256,
    fused_path,
    physics_fused_path,
)
from fsae_wheelload.history import DEFAULT_LAGS
from fsae_wheelload.onnx_model import NOISE_INPUT, WNOISE_INPUT
from fsae_wheelload.physics import forces
from fsae_wheelload.physics.equilibrium import INFLUENCE_FIELDS, LinkageModel
from fsae_wheelload.physics.lut import FIELDS
from fsae_wheelload.sensor_set import MASK_GROUPS
from fsae_wheelload.window import CORNERS, DPC_DIM

from .export import save_model

OPSET = 17
# MC draws in the constant bank: `python -m tools.bench.bench_bank` on the shipped model's test split gives
# the same 95 % coverage (0.9533) and mean sigma (24.8 vs 24.7 N) at 16 as at 32 and as fresh draws (0.9531);
# 8 starts to drop (0.9524), 4 clearly (0.9479). Half the network's work per row for the same calibration.
BANK_SAMPLES = 16
# Table fields the statics and the features read (the rest of the 44 stay out of the constant).
_GEO = ("carrier_angle", "wheel_travel")
_COEF = ("l_fx", "l_fy", "l_fz", "g_axis", "g_torque", "l_x_contact", "l_x_centre", "l_y")
PHYSICS_GRAPH_INPUTS = ("sensors", "dpc_prev", "mask", "ring", "lag_idx")
PHYSICS_GRAPH_OUTPUTS = ("history", "dpc_now", "dpc_prev_clean", "fz_phys", "in_range", "model_valid",
                         "features", "f_axis", "presence")


def _f64(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a, np.float64), dtype=torch.float64)


def _f32(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a, np.float64), dtype=torch.float32)


class PhysicsGraph(nn.Module):
    """sensors (B, N_SENSORS), dpc_prev (B, DPC_DIM), float64 -> the model's inputs and the physics Fz.

    float64 in (what the runtime holds), float32 from the table lookup on (what the network runs in).

    Written for few onnxruntime nodes (each costs ~0.5 us at B=1, whatever its size): every
    per-corner quantity is a (B, 4) tensor for all four corners at once; everything linear in the
    sensors comes out of one Gemm (selections, axle splits, mass and drag factors, the hinge
    pre-activations of the damper tables), split once; constant combinations are folded here
    at export (m_u into the l_F fields, the brake/drive choice of l_x into two table fields,
    b_gain into the lateral force, the affine maps of the Fz passes into one Gemm)."""

    def __init__(self, model: LinkageModel, lags: tuple[int, ...] = (0,)):
        super().__init__()
        m, lut, k, v = model, model.table, model.k, model.vehicle
        nd, na = lut.shape
        reg = self.register_buffer
        iS = SENSOR_NAMES.index
        fixed = {"x_d_fl": 0, "v_d_fl": 4, "x_a": 8, "accel_x": 9, "accel_y": 10, "accel_z": 11, "speed": 15}
        assert all(iS(n) == i for n, i in fixed.items()), "PhysicsGraph reads SENSOR_NAMES by position"
        # -- the table: 10 fields, constant combinations folded in (float64 here, float32 in the graph)
        flat = lut._flat
        col = {f: FIELDS[f].start for f in _GEO}
        col.update({f: m.n_geo + INFLUENCE_FIELDS.index(f) for f in _COEF})
        corner_of_row = np.repeat(np.arange(4), nd * na)
        mu_row = np.asarray(m.m_u, np.float64)[corner_of_row]
        brake_c = k.brakes_outboard.astype(bool)[corner_of_row]
        drive_c = (~k.drive_inboard.astype(bool))[corner_of_row]
        lxc, lxw = flat[:, col["l_x_contact"]], flat[:, col["l_x_centre"]]
        fields = [flat[:, col["carrier_angle"]], flat[:, col["wheel_travel"]],
                  mu_row * flat[:, col["l_fx"]], mu_row * flat[:, col["l_fy"]], mu_row * flat[:, col["l_fz"]],
                  flat[:, col["g_axis"]], flat[:, col["g_torque"]],
                  np.where(brake_c, lxc, lxw), np.where(drive_c, lxc, lxw), flat[:, col["l_y"]]]
        self.n_fields = len(fields)
        reg("table", _f32(np.stack(fields)))  # (10, 4*nd*na): one Gather for all fields and neighbours
        # -- node coordinates (float64, as the reference: the in-range flags agree to the bit)
        sel = np.zeros((N_SENSORS, 8))
        for c in range(4):
            sel[c, 2 * c] = sel[iS("x_a"), 2 * c + 1] = 1.0
        reg("sel", _f64(sel))
        reg("lo8", _f64(lut._lo.reshape(-1)))
        reg("scale8", _f64(lut._scale.reshape(-1)))
        hi8 = np.tile(lut._hi_idx, 4)
        reg("hi8", _f64(hi8))
        reg("hi8m1", _f64(hi8 - 1.0))
        reg("tol_lo", torch.tensor(-1e-9, dtype=torch.float64))
        reg("tol_hi8", _f64(np.tile(lut._hi_idx + 1e-9, 4)))
        reg("zero64", torch.zeros((), dtype=torch.float64))
        # in-range: per corner sum of |outside| over x_d and (steered corners only) x_a; column 4: all corners.
        rng = np.zeros((8, 5))
        for c in range(4):
            rng[2 * c, c] = 1.0
            rng[2 * c + 1, c] = 1.0 if lut._steered[c] else 0.0
        rng[:, 4] = rng[:, :4].sum(1)
        reg("rng", _f64(rng))
        # flat row of each corner's 4 neighbours (0,0) (1,0) (0,1) (1,1): i @ idx_m + idx_b, exact in float64
        idx_m, idx_b = np.zeros((8, 16)), np.zeros(16)
        wa_m, wa_b, wb_m, wb_b = np.zeros((8, 16)), np.zeros(16), np.zeros((8, 16)), np.zeros(16)
        ssum = np.zeros((16, 4))
        for c in range(4):
            for n, (ni, nj) in enumerate(((0, 0), (1, 0), (0, 1), (1, 1))):
                j = 4 * c + n
                idx_m[2 * c, j], idx_m[2 * c + 1, j] = na, 1.0
                idx_b[j] = lut._corner_offset[c] + lut._nbr[n]
                # bilinear weight = (ni ? wi : 1 - wi) * (nj ? wj : 1 - wj), each factor affine in w
                wa_m[2 * c, j], wa_b[j] = 2 * ni - 1, 1 - ni
                wb_m[2 * c + 1, j], wb_b[j] = 2 * nj - 1, 1 - nj
                ssum[j, c] = 1.0
        assert np.array_equal(lut._nbr, [0, na, 1, na + 1]), "LookupTable neighbour order changed"
        reg("idx_m", _f64(idx_m))
        reg("idx_b", _f64(idx_b))
        reg("wa_m", _f32(wa_m))
        reg("wa_b", _f32(wa_b))
        reg("wb_m", _f32(wb_m))
        reg("wb_b", _f32(wb_b))
        reg("ssum", _f32(ssum))
        # Non-finite inputs -> what features.sensor_state substitutes (0; the IMU at rest).
        fill = np.zeros(N_SENSORS)
        fill[iS("accel_z")] = feat._REST_ACCEL[2]
        reg("fill", torch.as_tensor(fill, dtype=torch.float64))
        # Optional groups: count of each group's finite channels (a NaN would spread through a product).
        self.i_up, self.i_ws = iS("upright_accel_fl"), iS("wheel_speed_fl")
        self.m_ws, self.m_up = MASK_GROUPS.index("wheel_speed"), MASK_GROUPS.index("upright_accel")
        grp = np.zeros((N_SENSORS, len(MASK_GROUPS)))
        grp[self.i_up:self.i_up + 4, self.m_up] = 1.0
        grp[self.i_ws:self.i_ws + 4, self.m_ws] = 1.0
        reg("grp", _f32(grp))
        reg("grp_b", _f32(np.full(len(MASK_GROUPS), -3.0)))
        # -- everything linear in the (filled, float32) sensors: one Gemm, split once
        #    ax, ay at each wheel (4 each), az (1), upright z (4), Fy per axle at each wheel (4), b_gain * that (4),
        #    m a_x (1), speed (1), drag * speed (1), then the hinges of the axis force (AxisForceModel):
        #    bump +v - knot, rebound -v - knot, spring rate x + preload, bump stop x - gap.
        af = m.axis_force
        for name in ("bump_knot", "reb_knot"):
            if np.any(getattr(af, name) < 0):
                raise ValueError(f"{v.path}: a damper velocity table starts below 0 ({name}): "
                                 "tools/train/physics_graph.py assumes velocity magnitudes >= 0")
        t = v.tyre
        mass = float(v.total_mass)
        b_gain = 2.0 * t.pky1 / (t.pky2 * t.pcy1)
        fy_split = np.repeat(m._axle_split, 2)  # b/L b/L a/L a/L
        kb, kr = af.bump_knot.shape[1], af.reb_knot.shape[1]
        nh = 4 * (kb + kr + 2)
        self.split_sizes = [4, 4, 1, 4, 4, 4, 1, 1, 1, nh]
        q = np.zeros((N_SENSORS, sum(self.split_sizes)))
        qb = np.zeros(q.shape[1])
        q[iS("accel_x"), 0:4] = q[iS("accel_y"), 4:8] = q[iS("accel_z"), 8] = 1.0
        for c in range(4):
            q[self.i_up + c, 9 + c] = 1.0
        q[iS("accel_y"), 13:17] = mass * fy_split
        q[iS("accel_y"), 17:21] = b_gain * mass * fy_split
        q[iS("accel_x"), 21] = mass
        q[iS("speed"), 22] = 1.0
        q[iS("speed"), 23] = float(m._drag)
        h0 = 24
        w1, w3 = np.zeros((nh, 4)), np.zeros((nh, 4))
        for c in range(4):
            xc, vc = c, 4 + c
            for j in range(kb):
                r = h0 + c * kb + j
                q[vc, r], qb[r] = 1.0, -af.bump_knot[c, j]
                w1[r - h0, c] = af.bump_dk[c, j]
            for j in range(kr):
                r = h0 + 4 * kb + c * kr + j
                q[vc, r], qb[r] = -1.0, -af.reb_knot[c, j]
                w1[r - h0, c] = -af.reb_dk[c, j]
            r = h0 + 4 * (kb + kr) + c
            q[xc, r], qb[r] = af.rate[c], af.preload[c]
            w1[r - h0, c] = 1.0
            r = h0 + 4 * (kb + kr + 1) + c
            q[xc, r], qb[r] = 1.0, -af.gap[c]
            w1[r - h0, c], w3[r - h0, c] = af.bs_rate[c], af.bs_rate3[c]
        reg("lin_w", _f32(q))
        reg("lin_b", _f32(qb))
        reg("hinge_w", _f32(np.concatenate([w1, w3])))  # [R, R^3] @ hinge_w = spring + damper + bump stop
        # ARB: arb_i = -k_i s_i (s_i phi_i - s_p(i) phi_p(i)) = sum_j phi_j M[j, i], p = L<->R partner.
        s, kk = k.carrier_sign, m.arb
        M = np.zeros((4, 4))
        for i, p in enumerate((1, 0, 3, 2)):
            M[i, i] += -kk[i] * s[i] * s[i]
            M[p, i] += kk[i] * s[i] * s[p]
        reg("arb_m", _f32(M))
        # num = sum over [l_Fx m_u, l_Fy m_u, l_Fz m_u, g_axis, g_torque] * [a_x, a_y, a_z, F_axis, M_arb]
        reg("sum5", _f32(np.tile(np.eye(4), (5, 1))))
        # -- tyre shares (LinkageModel.tyre_force_shares, forces.axle_lateral_weights)
        pair = np.kron(np.eye(2), np.ones((2, 2)))  # (4,4): per-wheel sum over its axle
        reg("pair", _f32(pair))
        self.both_driven = bool(v.front.driven and v.rear.driven)
        bias = float(v.brake_bias_front)
        reg("brake_share", _f32([bias, bias, 1 - bias, 1 - bias]))
        df = 1.0 if v.front.driven else 0.0
        reg("drive_share", _f32([df, df, 1 - df, 1 - df]))
        reg("front", _f32([1.0, 1.0, 0.0, 0.0]))
        k1 = 1.0 / (t.pky2 * t.fz0)  # u = Fz / (pky2 fz0)
        mu0, mu1 = float(t.pdy1 - t.pdy2), float(t.pdy2 / t.fz0)  # mu = pdy1 + pdy2 (Fz/fz0 - 1)
        # [u, mu (unclamped), Fz per axle] = Fz @ aff_w + aff_b: one Gemm per pass
        reg("aff_w", _f32(np.concatenate([k1 * np.eye(4), mu1 * np.eye(4), pair], 1)))
        reg("aff_b", _f32(np.concatenate([np.zeros(4), np.full(4, mu0), np.zeros(4)])))
        reg("pair_ky", _f32(2.0 * t.pky1 * t.fz0 * pair))  # ky = 2 pky1 fz0 u / (1 + u^2), summed per axle
        ap = float(m.alpha_peak) * b_gain
        self.ap_lo, self.ap_hi = min(-ap, ap), max(-ap, ap)
        self.c, e = float(t.pcy1), float(min(t.pey1, 1.0))
        # bx - e (bx - atan bx) = [bx, atan bx] @ [(1 - e) I; e I]
        reg("mf_e", _f32(np.concatenate([(1.0 - e) * np.eye(4), e * np.eye(4)])))
        self.eps = forces._EPS
        self.passes = int(m.passes)
        # den = 1 + c_x l_x + c_y l_y = 1 + [c_x, c_y] * [l_x, l_y] @ lsum
        reg("lsum", _f32(np.concatenate([np.eye(4), np.eye(4)])))
        reg("one4", torch.ones(4))
        # -- the model's inputs: feature and DPC vectors picked by name out of one pool (one Gather)
        geo_names = ("carrier_angle", "wheel_travel", "l_fx_mu", "l_fy_mu", "l_fz_mu", "g_axis", "g_torque",
                     "l_x_braking", "l_x_driving", "l_y")  # the table fields above, in order
        pool = list(SENSOR_NAMES) + [f"{qn}_{c}" for qn in ("fz_phys", "f_axis") + geo_names for c in CORNERS]
        missing = [n for n in feat.FEATURE_NAMES + feat.DPC_NAMES if n not in pool]
        if missing:
            raise ValueError(f"physics graph cannot compute model input(s) {missing}: extend tools/train/physics_graph.py")
        names = list(feat.FEATURE_NAMES) + list(feat.DPC_NAMES)
        reg("pick", torch.as_tensor([pool.index(n) for n in names], dtype=torch.int64))
        self.n_feat = len(feat.FEATURE_NAMES)
        # an absent optional group's channels read 0: keep = presence @ keep_w + keep_b > 0.5
        keep_w, keep_b = np.zeros((len(MASK_GROUPS), len(names))), np.ones(len(names))
        for j, n in enumerate(names):
            for g, first in ((self.m_up, self.i_up), (self.m_ws, self.i_ws)):
                if n in SENSOR_NAMES[first:first + 4]:
                    keep_w[g, j], keep_b[j] = 1.0, 0.0
        reg("keep_w", _f32(keep_w))
        reg("keep_b", _f32(keep_b))
        self.lag0 = 0 in lags  # the history holds this row: its finiteness covers the features'
        reg("zero", torch.zeros(()))
        reg("one_half", torch.tensor(0.5))
        reg("den_min", torch.tensor(1e-3))

    def forward(self, sensors: torch.Tensor, dpc_prev: torch.Tensor, mask: torch.Tensor, ring: torch.Tensor,
                lag_idx: torch.Tensor):
        """mask (B, G) float32: 1 where the sensor set has the optional group and the validity tracker
        does not flag it (`sensor_set.presence` less its finiteness test, which is done here);
        ring (P, F) float32: earlier feature rows of the run (live: the `History` ring itself);
        lag_idx (B, L) int64: row of [ring; this batch's features] at each of the model's lags
        (`History.lag_index`), so a batch's rows see the batch's own earlier rows."""
        zs = sensors - sensors  # 0 where finite, NaN where not
        fin = zs == 0.0
        s64 = torch.where(fin, sensors, self.fill)
        # Optional groups (features.model_inputs): present with all four channels finite and allowed.
        n_fin = torch.addmm(self.grp_b, fin.float(), self.grp)  # finite channels of each group - 3
        pres_b = torch.minimum(n_fin, mask) > 0.0  # all 4 finite and the mask > 0
        presence = pres_b.float()
        up_on = pres_b[:, self.m_up:self.m_up + 1]
        # -- LookupTable.interpolate: node coordinates (float64), in-range, clamp, neighbours, weights
        f = (s64 @ self.sel - self.lo8) * self.scale8  # (B, 8): [x_d, x_a] per corner
        tol = torch.minimum(torch.maximum(f, self.tol_lo), self.tol_hi8)
        ok = (torch.abs(f - tol) @ self.rng) == 0.0  # (B, 5): corners inside, all inside
        in_range = ok[:, :4]
        zd = dpc_prev - dpc_prev
        fc = torch.minimum(torch.maximum(f, self.zero64), self.hi8)
        i = torch.minimum(torch.floor(fc), self.hi8m1)
        w = (fc - i).float()
        idx = torch.addmm(self.idx_b, i, self.idx_m).long()  # (B, 16)
        wts = torch.addmm(self.wa_b, w, self.wa_m) * torch.addmm(self.wb_b, w, self.wb_m)  # (B, 16)
        geo = (self.table[:, idx] * wts) @ self.ssum  # (10, B, 4)
        geo = torch.reshape(torch.transpose(geo, 0, 1), (-1, self.n_fields * 4))
        ca, _, coef, lx_b, lx_d, ly = torch.split(geo, [4, 4, 20, 4, 4, 4], 1)  # coef: l_F m_u, g_axis, g_torque
        # -- everything linear in the sensors, then the axis force (AxisForceModel: hinges)
        s = s64.float()
        ax4, ay4, az, up4, fy_axle, fy_b, fx_m, speed, speed_drag, hin = torch.split(
            torch.addmm(self.lin_b, s, self.lin_w), self.split_sizes, 1)
        r = torch.relu(hin)
        f_axis = torch.cat([r, torch.pow(r, 3.0)], 1) @ self.hinge_w
        # -- statics (influence coefficients), m_u folded into l_F
        az_u = torch.where(up_on, up4, az)  # upright z where fitted
        num = (coef * torch.cat([ax4, ay4, az_u, f_axis, ca @ self.arb_m], 1)) @ self.sum5
        fx_tot = fx_m + speed * speed_drag
        braking = fx_tot < 0
        lxy = torch.cat([torch.where(braking, lx_b, lx_d), ly], 1)
        fx_share = fx_tot * torch.where(braking, self.brake_share, self.drive_share)
        fz = num  # each pass clamps its Fz at 1 N, which covers the reference's max(Fz, 0) before it
        for _ in range(self.passes):
            fz = self.pass_(fz, num, fy_axle, fy_b, fx_tot, fx_share, braking, lxy)
        fz = torch.relu(fz)
        sensors32 = sensors.float()
        pool = torch.cat([sensors32, fz, f_axis, geo], 1)  # raw sensors: NaN stays NaN in the features
        keep = torch.addmm(self.keep_b, presence, self.keep_w) > self.one_half
        picked = torch.where(keep, torch.index_select(pool, 1, self.pick), self.zero)
        feats, dpc_now = torch.split(picked, [self.n_feat, len(feat.DPC_NAMES)], 1)
        # The model's history (fsae_wheelload.history): the rows at the lags.
        hist = torch.cat([ring, feats], 0)[lag_idx]  # (B, L, F)
        # ModelInputs.valid: every feature and x_{t-1} finite, every corner inside the table; a row whose
        # history holds a non-finite value is not a model row (Estimator.estimate, OnnxBackend.predict).
        bad = (hist * 0.0).sum((1, 2), keepdim=True)
        if not self.lag0:
            bad = bad + (feats * 0.0).sum(1, keepdim=True).unsqueeze(2)
        row_ok = ok[:, 4:5] & (zd.sum(1, keepdim=True) == 0.0)  # in the table, x_{t-1} finite
        valid3 = (bad == 0.0) & row_ok.unsqueeze(2)  # (B, 1, 1)
        valid = torch.reshape(valid3, (-1,))
        hist_in = torch.where(valid3, hist, self.zero)
        dpc_now_in = torch.where((dpc_now - dpc_now) == 0.0, dpc_now, self.zero)
        dpc_prev_in = torch.where(zd == 0.0, dpc_prev, self.zero64).float()
        return hist_in, dpc_now_in, dpc_prev_in, fz, in_range, valid, feats, f_axis, presence

    def pass_(self, fz, num, fy_axle, fy_b, fx_tot, fx_share, braking, lxy):
        """One pass of the tyre shares and the statics' denominator: `LinkageModel.tyre_force_shares`
        with `forces.axle_lateral_weights` (every axle sum a product with the 4x4 same-axle matrix),
        then num / den (the caller clamps: max(max(x, 0), 1) = max(x, 1))."""
        z = torch.clamp(fz, min=1.0)
        u, mu_raw, z_axle = torch.split(torch.addmm(self.aff_b, z, self.aff_w), 4, 1)
        inv = torch.reciprocal(1.0 + u * u)
        ky_axle = torch.clamp((u * inv) @ self.pair_ky, min=1.0)
        alpha_b = torch.clamp(fy_b / ky_axle, self.ap_lo, self.ap_hi)  # b_gain * slip angle
        mu = torch.clamp(mu_raw, min=self.eps)
        bx = (inv / mu) * alpha_b
        qz = mu * torch.sin(self.c * torch.atan(torch.cat([bx, torch.atan(bx)], 1) @ self.mf_e))  # = w / Fz
        wsum = (qz * z) @ self.pair
        c_y = (fy_axle / torch.where(wsum == 0.0, self.one4, wsum)) * qz
        if self.both_driven:  # drive split by axle load: front share = Fz_front / Fz_total
            fr = (z_axle * self.front).sum(-1, keepdim=True) / z_axle.sum(-1, keepdim=True)
            fx_share = torch.where(braking, fx_tot * self.brake_share,
                                   fx_tot * (self.front * fr + (1 - self.front) * (1 - fr)))
        c = torch.clamp(torch.cat([fx_share / z_axle, c_y], 1), -3.0, 3.0)
        den = torch.addmm(self.one4, c * lxy, self.lsum)
        return num / torch.where(torch.abs(den) < 1e-3, self.den_min, den)


def export_physics(model: LinkageModel, lags: tuple[int, ...] = DEFAULT_LAGS) -> onnx.ModelProto:
    """The physics graph alone as an ONNX model (PHYSICS_GRAPH_INPUTS -> PHYSICS_GRAPH_OUTPUTS), for a
    network with history ``lags`` (``lag_idx`` holds len(lags) columns)."""
    g = PhysicsGraph(model, lags).eval()
    b = 3
    args = (torch.zeros(b, N_SENSORS, dtype=torch.float64), torch.zeros(b, DPC_DIM, dtype=torch.float64),
            torch.ones(b, len(MASK_GROUPS)), torch.zeros(7, feat.N_FEATURES),
            torch.full((b, len(lags)), 7, dtype=torch.int64))
    axes = {n: {0: "B"} for n in PHYSICS_GRAPH_INPUTS + PHYSICS_GRAPH_OUTPUTS}
    axes["ring"] = {0: "P"}
    buf = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(g, args, buf, input_names=list(PHYSICS_GRAPH_INPUTS), output_names=list(PHYSICS_GRAPH_OUTPUTS),
                          dynamic_axes=axes, opset_version=OPSET, dynamo=False, do_constant_folding=True)
    return onnx.load_from_string(buf.getvalue())


def export_physics_only(model: LinkageModel, out: str | Path | None = None) -> Path:
    """The physics graph cut to PHYSICS_FUSED_INPUTS -> PHYSICS_FUSED_OUTPUTS (sensors, presence mask
    -> physics Fz, in-range), one file beside the vehicle file (default ``physics_fused.onnx``)."""
    from fsae_wheelload.onnx_model import lut_hash

    v = model.vehicle
    out = physics_fused_path(v.path) if out is None else Path(out)
    full = export_physics(model)
    full = onnx.shape_inference.infer_shapes(full)
    cut = onnx.utils.Extractor(full).extract_model(list(PHYSICS_FUSED_INPUTS), list(PHYSICS_FUSED_OUTPUTS))
    cut.ir_version = full.ir_version
    del cut.opset_import[:]
    cut.opset_import.extend(full.opset_import)
    meta = {
        "fused_format_version": str(FUSED_FORMAT_VERSION),
        "physics_only": "1",
        "sensor_names": json.dumps(list(SENSOR_NAMES)),
        "mask_groups": json.dumps(list(MASK_GROUPS)),
        "vehicle_hash": v.file_hash,
        "lut_hash": lut_hash(model.lut),
        "vehicle_file": Path(v.path).name,
        "fused_inputs": "sensors (B,S) float64 raw SI, NaN where missing; mask (B,G) float32 1 = the sensor set has "
                        "the group and the tracker does not flag it",
        "fused_outputs": "fz_phys (B,4) N, the linkage statics (NaN inputs replaced as features.sensor_state does); "
                         "in_range (B,4) every corner inside the hard-point table",
    }
    return save_model(cut, out, meta, "linkage physics alone, per-trigger graph of the physics-only estimator "
                                      "(fsae-wheelload)")


def noise_bank(n_samples: int, noise_dim: int, wnoise_dim: int, noise_sigma: float, seed: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """(noise (K,1,H) * sigma, wnoise (K,1,O)) float32, drawn like OnnxBackend draws per call."""
    rng = np.random.default_rng(seed)
    noise = rng.standard_normal((n_samples, 1, noise_dim), dtype=np.float32) * np.float32(noise_sigma)
    wnoise = rng.standard_normal((n_samples, 1, wnoise_dim), dtype=np.float32)
    return noise, wnoise


def export_fused(network_path: str | Path, model: LinkageModel, out: str | Path | None = None, *,
                 n_samples: int | None = None, seed: int = 0) -> Path:
    """Physics graph + the exported network (+ a constant noise bank) -> one ONNX file.

    The network file (model format 2: inputs history, dpc_now, dpc_prev, fz_phys, mask and the
    noise; outputs incl. fz_mean, fz_sigma, blend) is used as is: the physics graph feeds it the
    history (rows of ``ring`` and the batch at ``lag_idx``), the DPC states, the physics Fz and the
    effective presence mask; its noise inputs become the bank. Its metadata is copied, and
    ``network_sha256`` ties the fused file to it (the runtime ignores a stale fused file).
    """
    network_path = Path(network_path)
    out = fused_path(network_path) if out is None else Path(out)
    net = onnx.load(str(network_path))
    meta = {p.key: p.value for p in net.metadata_props}
    if "history_lags" not in meta:
        raise ValueError(f"{network_path}: no history_lags metadata (model format 2 needed; retrain the network)")
    lags = tuple(int(x) for x in json.loads(meta["history_lags"]))
    k = int(n_samples if n_samples is not None else BANK_SAMPLES)
    noise, wnoise = noise_bank(k, int(meta["noise_dim"]), int(meta.get("wnoise_dim", "0")),
                               float(meta["noise_sigma"]), seed)
    # Noise inputs -> constants (removed from the inputs: not overridable, no per-call feed).
    bank = {NOISE_INPUT: noise, WNOISE_INPUT: wnoise}
    keep = [i for i in net.graph.input if i.name not in bank]
    del net.graph.input[:]
    net.graph.input.extend(keep)
    for name, arr in bank.items():
        net.graph.initializer.append(numpy_helper.from_array(arr, name))
    phys = export_physics(model, lags)
    phys.ir_version = net.ir_version = min(phys.ir_version, net.ir_version)
    phys = compose.add_prefix(phys, "phys/", rename_inputs=False, rename_outputs=False)
    net = compose.add_prefix(net, "net/", rename_inputs=False, rename_outputs=False)
    io_map = [("history", "history"), ("dpc_now", "dpc_now"), ("dpc_prev_clean", "dpc_prev"),
              ("fz_phys", "fz_phys"), ("presence", "mask")]
    net_inputs = {i.name for i in net.graph.input}
    unfed = net_inputs - {b for _, b in io_map}
    if unfed:
        raise ValueError(f"{network_path}: network inputs {sorted(unfed)} are not produced by the physics graph")
    net_outputs = {o.name for o in net.graph.output}
    if not {"fz_mean", "fz_sigma", "blend"} <= net_outputs:
        raise ValueError(f"{network_path}: network outputs {sorted(net_outputs)} lack fz_mean, fz_sigma or blend")
    # The network's input names collide with the physics graph's (dpc_prev, mask): rename them first.
    net = compose.add_prefix(net, "net_in/", rename_nodes=False, rename_edges=False, rename_initializers=False,
                             rename_value_infos=False, rename_functions=False, rename_inputs=True,
                             rename_outputs=False)
    io_map = [(a, "net_in/" + b) for a, b in io_map]
    fused = compose.merge_models(phys, net, io_map=io_map,
                                 outputs=["fz_mean", "fz_sigma", "fz_phys", "in_range", "model_valid", "features",
                                          "presence", "blend"])
    # OnnxBackend clamps the mean at 0: the same, in the graph.
    g = fused.graph
    for node in g.node:
        for names in (node.input, node.output):
            for j, o in enumerate(names):
                if o == "fz_mean":
                    names[j] = "fz_mean_raw"
    g.node.append(helper.make_node("Relu", ["fz_mean_raw"], ["fz_mean"], name="clamp_mean"))
    outs = {o.name: o for o in g.output}
    assert set(outs) == set(FUSED_OUTPUTS), sorted(outs)
    ordered = [outs[n] for n in FUSED_OUTPUTS]
    del g.output[:]
    g.output.extend(ordered)
    meta.update({
        "fused_format_version": str(FUSED_FORMAT_VERSION),
        "sensor_names": json.dumps(list(SENSOR_NAMES)),
        "network_sha256": file_sha256(network_path),
        "network_file": network_path.name,
        "n_samples": str(k),
        "noise_bank_seed": str(seed),
        "noise": f"constant bank of {k} MC draws (numpy default_rng({seed})), shared by every row and trigger",
        "fused_inputs": "sensors (B,S) float64 raw SI, NaN where missing; dpc_prev (B,D) float64; mask (B,G) float32 "
                        "1 = the sensor set has the group and the tracker does not flag it; ring (P,F) float32 earlier "
                        "feature rows of the run; lag_idx (B,L) int64 row of [ring; this batch's features] at each "
                        "of history_lags",
        "fused_outputs": "fz_mean, fz_sigma (B,4) N (model, blended toward physics outside the envelope); fz_phys "
                         "(B,4) N; in_range (B,4); model_valid (B,) every input and history row finite, in the table; "
                         "features (B,F) float32 this row (push it to the history); presence (B,G) the effective "
                         "mask; blend (B,) weight toward physics (> 0: ENVELOPE bit)",
    })
    return save_model(fused, out, meta, "Damper-B-PINN + linkage physics, fused per-trigger graph (fsae-wheelload)")


def main(argv: list[str] | None = None) -> int:
    from fsae_wheelload.physics.lut import lut_for
    from fsae_wheelload.physics.vehicle import load_vehicle

    p = argparse.ArgumentParser(prog="python -m tools.train.physics_graph", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default="models/fs_car/damper_b_pinn.onnx", help="the exported network")
    p.add_argument("--vehicle", default=None, help="vehicle.toml (default: beside the model)")
    p.add_argument("--physics-only", action="store_true",
                   help="write the physics graph alone (the estimator without a model), beside --vehicle")
    p.add_argument("--out", default=None, help="default: <model>_fused.onnx, or physics_fused.onnx beside the vehicle")
    p.add_argument("--samples", type=int, default=None, help=f"MC draws in the constant bank (default {BANK_SAMPLES})")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    vpath = Path(a.vehicle) if a.vehicle else Path(a.model).parent / "vehicle.toml"
    v = load_vehicle(vpath)
    if a.physics_only:
        out = export_physics_only(LinkageModel(v, lut_for(v)), a.out)
        print(f"wrote {out} ({out.stat().st_size / 1024:.0f} KiB)")
        return 0
    out = export_fused(a.model, LinkageModel(v, lut_for(v)), a.out, n_samples=a.samples, seed=a.seed)
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} KiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
