"""Export a trained DamperBPINN to one self-contained ONNX file (opset 17) with metadata.

Graph inputs : history (B,L,F) raw SI feature rows at the metadata's history_lags (row 0 = now),
               dpc_now (B,D), dpc_prev (B,D), fz_phys (B,4), mask (B,G) presence of the optional
               channel groups (metadata mask_groups; 0 = the trained 'absent' path),
               noise (K,B,H) NS-Dropout pre-sigmoid noise h ~ N(0, noise_sigma^2),
               wnoise (K,B,O) standard-normal local-reparameterisation noise.
Graph outputs: fz_mean (B,4), fz_sigma (B,4), fz_samples (K,B,4) [N] (calibrated, blended toward
               physics outside the training envelope), envelope (B,) distance beyond the training
               range [train stds], blend (B,) weight of the physics in the output (> 0: ENVELOPE bit).
No Dropout / RandomNormal nodes: the randomness is the caller's (seeded numpy), so the
onnxruntime optimiser cannot delete it and the result is reproducible.
"""

from __future__ import annotations

import io
import json
import math
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch

from fsae_wheelload import features as feat
from fsae_wheelload.onnx_model import MODEL_FORMAT_VERSION, NOISE_INPUT, WNOISE_INPUT
from fsae_wheelload.sensor_set import DEFAULT, MASK_GROUPS, SensorSet

from .lean_head import LeanHead
from .network import DamperBPINN, PredictiveHead

OPSET = 17


OUTPUTS = ["fz_mean", "fz_sigma", "fz_samples", "envelope", "blend"]


def export_onnx(net: DamperBPINN, path: str | Path, *, n_samples: int, vehicle_hash: str, lut_hash: str,
                training_data_hash: str, extra: dict | None = None, sensor_set: SensorSet | None = None) -> Path:
    """Write the graph + metadata; same weights and arguments -> the same bytes (no clock in it)."""
    path = Path(path)
    net = net.eval()
    head = LeanHead(net).eval()  # PredictiveHead's maths in fewer nodes (tests/test_model.py: parity)
    b, k = 3, 2
    nl = len(net.cfg.lags)
    args = (torch.zeros(b, nl, net.cfg.n_features), torch.zeros(b, net.cfg.dpc_dim), torch.zeros(b, net.cfg.dpc_dim),
            torch.zeros(b, 4), torch.zeros(b, len(MASK_GROUPS)), torch.zeros(k, b, net.n_noise),
            torch.zeros(k, b, net.n_out))
    names = ["history", "dpc_now", "dpc_prev", "fz_phys", "mask", NOISE_INPUT, WNOISE_INPUT]
    axes = {"history": {0: "B"}, "dpc_now": {0: "B"}, "dpc_prev": {0: "B"}, "fz_phys": {0: "B"}, "mask": {0: "B"},
            NOISE_INPUT: {0: "K", 1: "B"}, WNOISE_INPUT: {0: "K", 1: "B"},
            "fz_mean": {0: "B"}, "fz_sigma": {0: "B"}, "fz_samples": {0: "K", 1: "B"}, "envelope": {0: "B"},
            "blend": {0: "B"}}
    buf = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter: dynamic axes, one file
        torch.onnx.export(head, args, buf, input_names=names, output_names=OUTPUTS,
                          dynamic_axes=axes, opset_version=OPSET, dynamo=False, do_constant_folding=True)
    model = onnx.load_from_string(buf.getvalue())
    n = net.norm
    meta = {
        "format_version": str(MODEL_FORMAT_VERSION),
        "feature_names": json.dumps(list(feat.FEATURE_NAMES)),
        "feature_units": json.dumps(list(feat.FEATURE_UNITS)),
        "dpc_names": json.dumps(list(feat.DPC_NAMES)),
        "normalisation": json.dumps(net.norm.to_dict()),
        "config": json.dumps(net.cfg.to_dict()),
        "n_samples": str(n_samples),
        "noise_sigma": str(net.cfg.noise_sigma if net.cfg.dropout == "ns" else 1.0),
        "noise_dim": str(net.n_noise),
        "wnoise_dim": str(net.n_out),
        "vehicle_hash": vehicle_hash,
        "lut_hash": lut_hash,
        "training_data_hash": training_data_hash,
        "history_lags": json.dumps([int(x) for x in net.cfg.lags]),
        **(sensor_set or DEFAULT).to_meta(),
        "envelope": json.dumps({
            "space": "normalised features (x - feat_mean) / feat_std, train rows only",
            "lo": n.env_lo, "hi": n.env_hi,
            "distance": "max over the history window and the row's present features of the excess beyond [lo, hi]",
            "blend": f"w = clip((d - {n.env_d0}) / ({n.env_d1} - {n.env_d0}), 0, 1); ENVELOPE bit where w > 0",
            "target": ("linear part: fz_phys + (1 - w2) s x W_s, w2 = clip((d - d1) / (d2 - d1), 0, 1)"
                       + (" (d2 null: never faded, w2 = 0)" if math.isinf(n.env_d2) else "")
                       + (", s x W_s clipped per corner to linear_bound_n" if net.cfg.linear_target else "")
                       if net.blends_to_linear() else "physics-only: fz_phys"),
            **({"linear_bound_n": [[float(a), float(b)] for a, b in zip(
                (net.lin_lo * net.res_scale).tolist(), (net.lin_hi * net.res_scale).tolist())]}
               if net.cfg.linear_target else {}),
            "d0": n.env_d0, "d1": n.env_d1, "d2": None if math.isinf(n.env_d2) else n.env_d2,
            "widen": n.env_widen}),
        "calibration": json.dumps({"cal_model": n.cal_model, "cal_phys": n.cal_phys, "phys_floor_n": n.phys_floor,
                                   "phys_rel": n.phys_rel, "sig_map_x": n.sig_map_x, "sig_map_y": n.sig_map_y,
                                   "method": "split conformal on the val split, per corner, then per sigma level "
                                             "(knots: ln sigma^2 -> ln sigma'^2, slope 1 beyond the end knots)"}),
        "outputs": "fz_mean (B,4) N; fz_sigma (B,4) N = calibrated sqrt(epistemic var of samples + aleatoric), "
                   "blended toward the envelope's target outside it; fz_samples (K,B,4) N; envelope (B,) train stds; "
                   "blend (B,) physics weight",
    }
    meta.update({k: str(v) for k, v in (extra or {}).items()})
    return save_model(model, path, meta, "Damper-B-PINN wheel-load estimator (fsae-wheelload)")


def save_model(model: onnx.ModelProto, path: str | Path, meta: dict[str, str], doc: str) -> Path:
    """Replace the model's metadata with ``meta``, check it and write one self-contained file: the
    single writer of the plain and the fused graph, so both carry their metadata the same way."""
    path = Path(path)
    del model.metadata_props[:]
    for k, v in meta.items():
        p = model.metadata_props.add()
        p.key, p.value = k, v
    model.doc_string = doc
    onnx.checker.check_model(model)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save_model(model, str(path), save_as_external_data=False)
    return path


def torch_predict(net: DamperBPINN, inputs: dict, noise: np.ndarray, wnoise: np.ndarray) -> tuple[np.ndarray, ...]:
    """Reference torch evaluation of the exported graph (for the parity test)."""
    head = PredictiveHead(net).eval()
    t = lambda a: torch.as_tensor(np.asarray(a, np.float32))
    with torch.no_grad():
        out = head(t(inputs["history"]), t(inputs["dpc_now"]), t(inputs["dpc_prev"]), t(inputs["fz_phys"]),
                   t(inputs["mask"]), t(noise), t(wnoise))
    return tuple(o.numpy() for o in out)
