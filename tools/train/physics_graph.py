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
    SENSOR_NAMES,
    file_sha256,
    fused_path,
)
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

    float64 in (what the runtime holds), float32 from the table lookup on (what the network runs in)."""

    def __init__(self, model: LinkageModel):
        super().__init__()
        m, lut, k, v = model, model.table, model.k, model.vehicle
        na = lut.shape[1]
        cols = [FIELDS[f].start for f in _GEO] + [m.n_geo + INFLUENCE_FIELDS.index(f) for f in _COEF]
        reg = self.register_buffer
        reg("table", _f32(lut._flat[:, cols].T))  # (10, 4*nd*na): fields first, one Gather each
        sel = np.zeros((N_SENSORS, 8))
        for c in range(4):
            sel[c, 2 * c] = sel[SENSOR_NAMES.index("x_a"), 2 * c + 1] = 1.0
        reg("sel", _f64(sel))
        reg("nbr_ij", _f32([[0, 0], [1, 0], [0, 1], [1, 1]]))
        # Node coordinates in float64, as the reference computes them: the in-range flags agree
        # to the bit at the table edges (float32 would move an edge by ~1e-6 of a cell).
        reg("lo", _f64(lut._lo))  # (4, 2)
        reg("scale", _f64(lut._scale))
        reg("hi", _f64(lut._hi_idx))  # (2,)
        reg("hi_tol", _f64(lut._hi_idx + 1e-9))
        reg("hi1", _f64(lut._hi_idx - 1.0))
        reg("zero64", torch.zeros((), dtype=torch.float64))
        reg("rear", torch.as_tensor(np.stack([np.zeros(4, bool), ~lut._steered], -1)))  # rack irrelevant there
        self.na = na
        reg("offset", torch.as_tensor(lut._corner_offset, dtype=torch.int64))
        reg("nbr", torch.as_tensor(lut._nbr, dtype=torch.int64))
        # Non-finite inputs -> what features.sensor_state substitutes (0; the IMU at rest).
        fill = np.zeros(N_SENSORS)
        fill[SENSOR_NAMES.index("accel_z")] = feat._REST_ACCEL[2]
        reg("fill", torch.as_tensor(fill, dtype=torch.float64))
        # AxisForceModel: hinge sums (damper), spring, bump stop.
        af = m.axis_force
        for name in ("bump_knot", "bump_dk", "reb_knot", "reb_dk", "preload", "rate", "gap", "bs_rate", "bs_rate3"):
            reg(name, _f32(getattr(af, name)))
        # ARB: arb_i = -k_i s_i (s_i phi_i - s_p(i) phi_p(i)) = sum_j phi_j M[j, i], p = L<->R partner.
        s, kk = k.carrier_sign, m.arb
        M = np.zeros((4, 4))
        for i, p in enumerate((1, 0, 3, 2)):
            M[i, i] += -kk[i] * s[i] * s[i]
            M[p, i] += kk[i] * s[i] * s[p]
        reg("arb_m", _f32(M))
        reg("m_u", _f32(m.m_u))
        # Axle forces (yaw_accel is never available live: the static axle split).
        mass = v.total_mass
        self.mass, self.drag = float(mass), float(m._drag)
        reg("fy_split", _f32(np.repeat(m._axle_split, 2)))  # (4,) b/L, b/L, a/L, a/L
        reg("brake_contact", torch.as_tensor(k.brakes_outboard.astype(bool)))
        reg("drive_contact", torch.as_tensor(~k.drive_inboard.astype(bool)))
        reg("pair", _f32(np.kron(np.eye(2), np.ones((2, 2)))))  # (4,4): per-wheel sum over its axle
        self.both_driven = bool(v.front.driven and v.rear.driven)
        bias = float(v.brake_bias_front)
        reg("brake_share", _f32([bias, bias, 1 - bias, 1 - bias]))
        df = 1.0 if v.front.driven else 0.0
        reg("drive_share", _f32([df, df, 1 - df, 1 - df]))
        reg("front", _f32([1.0, 1.0, 0.0, 0.0]))
        t = v.tyre
        self.inv_ky_load = 1.0 / (t.pky2 * t.fz0)
        self.ky_gain = 2.0 * t.pky1 * t.fz0
        self.alpha_peak = float(m.alpha_peak)
        self.mu0, self.mu1 = float(t.pdy1 - t.pdy2), float(t.pdy2 / t.fz0)
        self.c, self.e = float(t.pcy1), float(min(t.pey1, 1.0))
        self.b_gain = 2.0 * t.pky1 / (t.pky2 * t.pcy1)
        self.eps = forces._EPS
        self.passes = int(m.passes)
        # Feature / DPC vectors picked by name out of one pool (one Gather each).
        pool = list(SENSOR_NAMES) + [f"{q}_{c}" for q in ("fz_phys", "f_axis", "g_axis", "wheel_travel")
                                     for c in CORNERS]
        missing = [n for n in feat.FEATURE_NAMES + feat.DPC_NAMES if n not in pool]
        if missing:
            raise ValueError(f"physics graph cannot compute model input(s) {missing}: extend tools/train/physics_graph.py")
        reg("feat_idx", torch.as_tensor([pool.index(n) for n in feat.FEATURE_NAMES], dtype=torch.int64))
        reg("dpc_idx", torch.as_tensor([pool.index(n) for n in feat.DPC_NAMES], dtype=torch.int64))
        self.i_up = SENSOR_NAMES.index("upright_accel_fl")
        self.i_ws = SENSOR_NAMES.index("wheel_speed_fl")
        self.m_ws, self.m_up = MASK_GROUPS.index("wheel_speed"), MASK_GROUPS.index("upright_accel")
        fixed = {"x_d_fl": 0, "v_d_fl": 4, "x_a": 8, "accel_x": 9, "accel_y": 10, "accel_z": 11, "speed": 15}
        assert all(SENSOR_NAMES.index(n) == i for n, i in fixed.items()), "forward() slices SENSOR_NAMES by position"
        reg("zero", torch.zeros(()))
        reg("one", torch.ones(()))
        reg("den_min", torch.tensor(1e-3))

    def interpolate(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`LookupTable.interpolate` of the (finite, float64) sensor rows: (fields (10,B,4) float32, in_range (B,4))."""
        x = torch.reshape(s @ self.sel, (-1, 4, 2))  # [x_d, x_a] per corner (a 0/1 matrix: exact)
        f = (x - self.lo) * self.scale  # (B,4,2) fractional node coordinates, float64 like the reference
        inside = ((f >= -1e-9) & (f <= self.hi_tol)) | self.rear
        in_range = inside[..., 0] & inside[..., 1]
        f = torch.minimum(torch.maximum(f, self.zero64), self.hi)
        i = torch.minimum(torch.floor(f), self.hi1)
        w = (f - i).float()
        ii = i.to(torch.int64)
        idx = (self.offset + ii[..., 0] * self.na + ii[..., 1]).unsqueeze(-1) + self.nbr  # (B,4,4)
        # Bilinear weights of the neighbours (0,0) (1,0) (0,1) (1,1): prod over i, j of 1 - |w - corner|.
        wts = torch.prod(1.0 - torch.abs(w.unsqueeze(-2) - self.nbr_ij), -1)  # (B,4,4)
        v = (self.table[:, idx] * wts).sum(-1)  # (10, B, 4)
        return v, in_range

    def axis_force(self, x: torch.Tensor, vel: torch.Tensor) -> torch.Tensor:
        """`AxisForceModel.__call__`: spring + damper + bump stop (B,4)."""
        s = torch.abs(vel).unsqueeze(-1)
        fb = (torch.relu(s - self.bump_knot) * self.bump_dk).sum(-1)
        fr = (torch.relu(s - self.reb_knot) * self.reb_dk).sum(-1)
        damper = torch.where(vel >= 0.0, fb, -fr)
        d = torch.relu(x - self.gap)
        return torch.relu(self.preload + self.rate * x) + damper + d * (self.bs_rate + self.bs_rate3 * d * d)

    def shares(self, fz: torch.Tensor, fy_axle: torch.Tensor, fx_share: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """`LinkageModel.tyre_force_shares` with `forces.axle_lateral_weights`, per wheel (B,4).

        Axle sums as a product with the 4x4 same-axle matrix (each wheel sees its axle's sum);
        fx_share = Fx_tot * (this wheel's axle share), which does not depend on Fz unless
        both axles drive."""
        fz_ax = torch.clamp(fz, min=1.0)
        fz_axle = fz_ax @ self.pair
        u = fz_ax * self.inv_ky_load
        inv = 1.0 / (1.0 + u * u)
        ky = self.ky_gain * (u * inv)
        alpha = torch.clamp(fy_axle / torch.clamp(ky @ self.pair, min=1.0), -self.alpha_peak, self.alpha_peak)
        mu = torch.clamp(self.mu0 + self.mu1 * fz_ax, min=self.eps)  # pdy1 + pdy2 (Fz/fz0 - 1)
        bx = (self.b_gain * inv / mu) * alpha
        q = mu * torch.sin(self.c * torch.atan(bx - self.e * (bx - torch.atan(bx))))  # = w / Fz
        wsum = (q * fz_ax) @ self.pair
        c_y = (fy_axle / torch.where(wsum == 0.0, self.one, wsum)) * q
        if self.both_driven:  # drive split by axle load: front share = Fz_front / Fz_total
            fr = (fz_axle * self.front).sum(-1, keepdim=True) / fz_axle.sum(-1, keepdim=True)
            fx_share = torch.where(fx_share[1], fx_share[0] * self.brake_share,
                                   fx_share[0] * (self.front * fr + (1 - self.front) * (1 - fr)))
        c_x = torch.clamp(fx_share / fz_axle, -3.0, 3.0)
        return c_x, torch.clamp(c_y, -3.0, 3.0)

    def forward(self, sensors: torch.Tensor, dpc_prev: torch.Tensor, mask: torch.Tensor, ring: torch.Tensor,
                lag_idx: torch.Tensor):
        """mask (B, G) float32: 1 where the sensor set has the optional group and the validity tracker
        does not flag it (`sensor_set.presence` less its finiteness test, which is done here);
        ring (P, F) float32: earlier feature rows of the run (live: the `History` ring itself);
        lag_idx (B, L) int64: row of [ring; this batch's features] at each of the model's lags
        (`History.lag_index`), so a batch's rows see the batch's own earlier rows."""
        fin = (sensors - sensors) == 0.0  # isfinite in two nodes
        s64 = torch.where(fin, sensors, self.fill)
        geo, in_range = self.interpolate(s64)
        s = s64.float()
        sensors = sensors.float()
        dpc_prev = dpc_prev.float()
        x_d, v_d = s[:, 0:4], s[:, 4:8]
        ax, ay, az = s[:, 9:10], s[:, 10:11], s[:, 11:12]
        speed = s[:, 15:16]
        up = self.i_up
        # An optional group (features.model_inputs) is present only with all four channels finite: then the
        # physics uses the upright z, else the chassis IMU's; an absent group's features read 0.
        allow = mask > 0.0
        up_on = fin[:, up:up + 4].all(1, keepdim=True) & allow[:, self.m_up:self.m_up + 1]
        ws = self.i_ws
        ws_on = fin[:, ws:ws + 4].all(1, keepdim=True) & allow[:, self.m_ws:self.m_ws + 1]
        presence = torch.cat([ws_on, up_on], 1).float() if (self.m_ws, self.m_up) == (0, 1) else None
        assert presence is not None, "MASK_GROUPS order changed: extend tools/train/physics_graph.py"
        az_u = torch.where(up_on, s[:, up:up + 4], az)  # upright z where fitted
        ca, wt, lfx, lfy, lfz, g_axis, g_torque, lxc, lxw, ly = (geo[i] for i in range(10))
        f_axis = self.axis_force(x_d, v_d)
        arb = ca @ self.arb_m
        num = self.m_u * (lfx * ax + lfy * ay + lfz * az_u) + g_axis * f_axis + g_torque * arb
        fz = torch.relu(num)
        fy_axle = (self.mass * ay) * self.fy_split
        fx_tot = self.mass * ax + self.drag * speed * speed
        braking = fx_tot < 0
        at_contact = (braking & self.brake_contact) | (~braking & self.drive_contact)  # (ORT: no bool Where)
        lx = torch.where(at_contact, lxc, lxw)
        fx_share = (fx_tot, braking) if self.both_driven else fx_tot * torch.where(
            braking, self.brake_share, self.drive_share)
        for _ in range(self.passes):
            c_x, c_y = self.shares(fz, fy_axle, fx_share)
            den = 1.0 + c_x * lx + c_y * ly
            fz = torch.relu(num / torch.where(torch.abs(den) < 1e-3, self.den_min, den))
        grp = torch.cat([torch.where(up_on, sensors[:, up:up + 4], self.zero),
                         torch.where(ws_on, sensors[:, ws:ws + 4], self.zero)], 1)
        sens = torch.cat([sensors[:, :up], grp, sensors[:, up + 8:]], 1) if up + 4 == ws else None
        assert sens is not None, "upright_accel and wheel_speed must be adjacent in SENSOR_NAMES"
        pool = torch.cat([sens, fz, f_axis, g_axis, wt], 1)  # raw sensors: NaN stays NaN in the features
        feats = torch.index_select(pool, 1, self.feat_idx)
        dpc_now = torch.index_select(pool, 1, self.dpc_idx)
        # ModelInputs.valid: every feature and x_{t-1} finite (0 * x is 0 exactly unless x is inf/NaN)
        # and every corner inside the table.
        finite = ((feats * 0.0).sum(1) + (dpc_prev * 0.0).sum(1)) == 0.0
        valid = finite & in_range.all(1)
        # The model's history (fsae_wheelload.history): the rows at the lags; a row whose history
        # holds a non-finite value is not a model row (Estimator.estimate, OnnxBackend.predict).
        comb = torch.cat([ring, feats], 0)
        hist = torch.index_select(comb, 0, torch.reshape(lag_idx, (-1,)))
        hist = torch.reshape(hist, (lag_idx.shape[0], lag_idx.shape[1], feats.shape[1]))
        valid = valid & ((hist * 0.0).sum((1, 2)) == 0.0)
        # What OnnxBackend.predict feeds the network: invalid rows zeroed, NaN -> 0.
        hist_in = torch.where(valid.unsqueeze(1).unsqueeze(2), hist, self.zero)
        dpc_now_in = torch.where((dpc_now - dpc_now) == 0.0, dpc_now, self.zero)
        dpc_prev_in = torch.where((dpc_prev - dpc_prev) == 0.0, dpc_prev, self.zero)
        return hist_in, dpc_now_in, dpc_prev_in, fz, in_range, valid, feats, f_axis, presence


def export_physics(model: LinkageModel, lags: tuple[int, ...] = (0, 5, 10, 25, 50)) -> onnx.ModelProto:
    """The physics graph alone as an ONNX model (PHYSICS_GRAPH_INPUTS -> PHYSICS_GRAPH_OUTPUTS), for a
    network with history ``lags`` (``lag_idx`` holds len(lags) columns)."""
    g = PhysicsGraph(model).eval()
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
    p.add_argument("--out", default=None, help="default: <model>_fused.onnx")
    p.add_argument("--samples", type=int, default=None, help=f"MC draws in the constant bank (default {BANK_SAMPLES})")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    vpath = Path(a.vehicle) if a.vehicle else Path(a.model).parent / "vehicle.toml"
    v = load_vehicle(vpath)
    out = export_fused(a.model, LinkageModel(v, lut_for(v)), a.out, n_samples=a.samples, seed=a.seed)
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} KiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
