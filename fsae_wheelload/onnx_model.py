"""The learned backend: the Damper-B-PINN ONNX file run with onnxruntime alone (no torch).

The graph takes its randomness as inputs (NS-Dropout pre-sigmoid noise and the Bayesian
layer's local-reparameterisation noise), drawn here with a seeded numpy Generator: the
same seed gives the same estimate, a different seed a different MC draw. Metadata in the
file pins the input channels (names, order), the vehicle file and the lookup table it was
trained for; anything missing, corrupt or mismatched raises `ModelError` naming the file,
so `replay` stops at start-up and the live estimator falls back to physics with a reason.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from . import sensor_set as S
from .backend import BackendOutput, PhysicsBackend
from .features import DPC_NAMES, FEATURE_NAMES, ModelInputs
from .history import lagged
from .physics.lut import LookupTable
from .physics.vehicle import Vehicle

MODEL_FORMAT_VERSION = 2  # 2: history (B,L,F) + presence mask inputs, envelope/blend outputs, sensor set
NOISE_INPUT = "noise"
WNOISE_INPUT = "wnoise"
REQUIRED_META = ("format_version", "feature_names", "dpc_names", "n_samples", "noise_sigma", "noise_dim",
                 "vehicle_hash", "lut_hash", "history_lags", "sensor_required", "sensor_optional", "mask_groups")


class ModelError(ValueError):
    """Missing, corrupt or mismatched learned model; the message names the file."""


def lut_hash(lut: LookupTable) -> str:
    """Hash of what the table holds (vehicle stamp + the float64 table), not of its file's zip bytes."""
    h = hashlib.sha256(lut.vehicle_hash.encode())
    h.update(np.ascontiguousarray(lut.table, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def read_metadata(path: str | Path) -> dict[str, str]:
    """The model's metadata_props (onnxruntime only), ModelError if unreadable."""
    return dict(_session(Path(path), 1)[1])


def _session(path: Path, threads: int):
    import onnxruntime as ort

    if not path.is_file():
        raise ModelError(f"{path}: model file not found (train it with `python -m tools.train`)")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.log_severity_level = 3
    try:
        sess = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # noqa: BLE001 - onnxruntime raises its own exception types for a corrupt protobuf
        raise ModelError(f"{path}: not a readable ONNX model ({type(e).__name__}: {str(e)[:200]})") from None
    return sess, sess.get_modelmeta().custom_metadata_map


class OnnxBackend:
    """Backend protocol over the ONNX Damper-B-PINN: mean and sigma from n_samples MC draws."""

    name = "damper_b_pinn"

    def __init__(self, path: str | Path, vehicle: Vehicle, lut: LookupTable, n_samples: int = 32, seed: int = 0,
                 threads: int = 1):
        self.path = Path(path)
        self.sess, meta = _session(self.path, threads)
        self.meta = dict(meta)
        p = self.path
        missing = [k for k in REQUIRED_META if k not in meta]
        if missing:
            raise ModelError(f"{p}: model metadata lacks {', '.join(missing)} (not a fsae-wheelload model?)")
        if meta["format_version"] != str(MODEL_FORMAT_VERSION):
            raise ModelError(f"{p}: model format {meta['format_version']}, this runtime reads {MODEL_FORMAT_VERSION}")
        try:
            names = tuple(json.loads(meta["feature_names"]))
            dpc = tuple(json.loads(meta["dpc_names"]))
            self.noise_sigma = float(meta["noise_sigma"])
            self.noise_dim = int(meta["noise_dim"])
            self.wnoise_dim = int(meta.get("wnoise_dim", "0"))
            self.lags = tuple(int(x) for x in json.loads(meta["history_lags"]))
            groups = tuple(json.loads(meta["mask_groups"]))
            self.sensor_set = S.SensorSet.from_meta(meta, f"{p} metadata")
        except (ValueError, TypeError, KeyError) as e:
            raise ModelError(f"{p}: corrupt model metadata ({e})") from None
        if groups != S.MASK_GROUPS:
            raise ModelError(f"{p}: presence-mask groups {groups} differ from this runtime's {S.MASK_GROUPS}: retrain")
        logger = S.from_vehicle(vehicle)
        lacking = [c for c in self.sensor_set.required if c not in logger.channels]
        if lacking:
            raise ModelError(f"{p}: the model requires {', '.join(lacking)}, which the [logger] of {vehicle.path} "
                             "does not list: retrain it for this sensor set")
        if names != FEATURE_NAMES:
            diff = next((f"#{i}: model {a!r} vs runtime {b!r}" for i, (a, b) in enumerate(zip(names, FEATURE_NAMES))
                         if a != b), f"model has {len(names)} features, runtime {len(FEATURE_NAMES)}")
            raise ModelError(f"{p}: feature names/order differ from this runtime ({diff}): retrain the model")
        if dpc != DPC_NAMES:
            raise ModelError(f"{p}: DPC state channels {dpc} differ from this runtime's {DPC_NAMES}: retrain")
        if meta["vehicle_hash"] != vehicle.file_hash:
            raise ModelError(f"{p}: model was trained for vehicle hash {meta['vehicle_hash']}, but {vehicle.path} "
                             f"has hash {vehicle.file_hash}: retrain it (`python -m tools.train`)")
        lh = lut_hash(lut)
        if meta["lut_hash"] != lh:
            raise ModelError(f"{p}: model was trained with lookup-table hash {meta['lut_hash']}, but "
                             f"{lut.path or 'the table'} has hash {lh}: retrain it or rebuild the table")
        self.inputs = {i.name for i in self.sess.get_inputs()}
        need = {"history", "dpc_now", "dpc_prev", "fz_phys", "mask", NOISE_INPUT}
        if not need <= self.inputs:
            raise ModelError(f"{p}: graph inputs {sorted(self.inputs)} lack {sorted(need - self.inputs)}")
        self.n_samples = int(n_samples)
        self.rng = np.random.default_rng(seed)
        self._fallback = PhysicsBackend()

    def default_mask(self, n: int) -> np.ndarray:
        """Presence mask when the caller gives none: required groups present, optional ones absent."""
        row = [1.0 if self.sensor_set.status(g) == "required" else 0.0 for g in S.MASK_GROUPS]
        return np.tile(np.asarray(row, np.float32), (n, 1))

    def predict(self, inputs: ModelInputs) -> BackendOutput:
        """inputs.history (N, L, F) from `history.History` (the estimator's ring); without one the
        rows are taken as one contiguous run (`history.lagged`)."""
        n = inputs.features.shape[0]
        k = self.n_samples
        hist = inputs.history if inputs.history is not None else lagged(inputs.features, self.lags)
        valid = np.asarray(inputs.valid, bool) & np.isfinite(hist).all((1, 2))
        mask = inputs.mask if inputs.mask is not None else self.default_mask(n)
        feed = {
            "history": hist.astype(np.float32, copy=False) if valid.all()
            else np.where(valid[:, None, None], hist, 0.0).astype(np.float32),
            "dpc_now": np.nan_to_num(inputs.dpc_now).astype(np.float32),
            "dpc_prev": np.nan_to_num(inputs.dpc_prev).astype(np.float32),
            "fz_phys": np.nan_to_num(inputs.fz_phys).astype(np.float32),
            "mask": np.asarray(mask, np.float32),
            NOISE_INPUT: (self.rng.standard_normal((k, n, self.noise_dim), dtype=np.float32)
                          * np.float32(self.noise_sigma)),
        }
        if WNOISE_INPUT in self.inputs:
            feed[WNOISE_INPUT] = self.rng.standard_normal((k, n, self.wnoise_dim), dtype=np.float32)
        mean, sigma, blend = self.sess.run(["fz_mean", "fz_sigma", "blend"], feed)
        mean = mean.astype(np.float64)
        sigma = sigma.astype(np.float64)
        env = blend > 0
        if not valid.all():  # rows the network cannot see: the physics and its band
            fb = self._fallback.predict(inputs)
            mean = np.where(valid[:, None], mean, fb.mean)
            sigma = np.where(valid[:, None], sigma, fb.sigma)
            env = env & valid
        return BackendOutput(np.maximum(mean, 0.0), sigma, env)
