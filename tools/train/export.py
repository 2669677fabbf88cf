"""Export a trained DamperBPINN to one self-contained ONNX file (opset 17) with metadata.

Graph inputs : features (B,F) raw SI, dpc_now (B,D), dpc_prev (B,D), fz_phys (B,4),
               noise (K,B,H) NS-Dropout pre-sigmoid noise h ~ N(0, noise_sigma^2),
               wnoise (K,B,O) standard-normal local-reparameterisation noise.
Graph outputs: fz_mean (B,4), fz_sigma (B,4), fz_samples (K,B,4) [N].
No Dropout / RandomNormal nodes: the randomness is the caller's (seeded numpy), so the
onnxruntime optimiser cannot delete it and the result is reproducible.
"""

from __future__ import annotations

import io
import json
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch

from fsae_wheelload import features as feat
from fsae_wheelload.model import MODEL_FORMAT_VERSION, NOISE_INPUT, WNOISE_INPUT

from .model import DamperBPINN, PredictiveHead

OPSET = 17


def export_onnx(net: DamperBPINN, path: str | Path, *, n_samples: int, vehicle_hash: str, lut_hash: str,
                training_data_hash: str, extra: dict | None = None) -> Path:
    path = Path(path)
    net = net.eval()
    head = PredictiveHead(net).eval()
    b, k = 3, 2
    args = (torch.zeros(b, net.cfg.n_features), torch.zeros(b, net.cfg.dpc_dim), torch.zeros(b, net.cfg.dpc_dim),
            torch.zeros(b, 4), torch.zeros(k, b, net.n_noise), torch.zeros(k, b, net.n_out))
    names = ["features", "dpc_now", "dpc_prev", "fz_phys", NOISE_INPUT, WNOISE_INPUT]
    axes = {"features": {0: "B"}, "dpc_now": {0: "B"}, "dpc_prev": {0: "B"}, "fz_phys": {0: "B"},
            NOISE_INPUT: {0: "K", 1: "B"}, WNOISE_INPUT: {0: "K", 1: "B"},
            "fz_mean": {0: "B"}, "fz_sigma": {0: "B"}, "fz_samples": {0: "K", 1: "B"}}
    buf = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # the TorchScript exporter: dynamic axes, one file
        torch.onnx.export(head, args, buf, input_names=names, output_names=["fz_mean", "fz_sigma", "fz_samples"],
                          dynamic_axes=axes, opset_version=OPSET, dynamo=False, do_constant_folding=True)
    model = onnx.load_from_string(buf.getvalue())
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
        "outputs": "fz_mean (B,4) N; fz_sigma (B,4) N = sqrt(epistemic var of samples + aleatoric); "
                   "fz_samples (K,B,4) N",
    }
    meta.update({k: str(v) for k, v in (extra or {}).items()})
    del model.metadata_props[:]
    for k, v in meta.items():
        p = model.metadata_props.add()
        p.key, p.value = k, v
    model.doc_string = "Damper-B-PINN wheel-load estimator (fsae-wheelload)"
    onnx.checker.check_model(model)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save_model(model, str(path), save_as_external_data=False)
    return path


def torch_predict(net: DamperBPINN, inputs: dict, noise: np.ndarray, wnoise: np.ndarray) -> tuple[np.ndarray, ...]:
    """Reference torch evaluation of the exported graph (for the parity test)."""
    head = PredictiveHead(net).eval()
    t = lambda a: torch.as_tensor(np.asarray(a, np.float32))
    with torch.no_grad():
        out = head(t(inputs["features"]), t(inputs["dpc_now"]), t(inputs["dpc_prev"]), t(inputs["fz_phys"]),
                   t(noise), t(wnoise))
    return tuple(o.numpy() for o in out)
