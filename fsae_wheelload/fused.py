"""The fused per-trigger graph: raw sensor row(s) in, physics Fz and the model's mean/sigma out.

One onnxruntime call replaces `features.model_inputs` (hard-point table interpolation,
influence-coefficient statics, tyre-force shares) and `model.OnnxBackend.predict` (input
packing, noise draw, session.run). The graph is built offline by
`tools.train.physics_graph` - a torch transcription of the numpy physics, which stays the
reference (tests/test_physics_graph.py holds the two equal) - wrapped around the network
that `tools.train` exported, with the MC noise as a seeded constant bank (model card).

Graph inputs  : ``sensors`` (B, len(SENSOR_NAMES)) float64 raw SI, NaN where missing;
                ``dpc_prev`` (B, DPC_DIM) float64, the DPC state of the previous trigger;
                ``mask`` (B, len(MASK_GROUPS)) float32, 1 where the sensor set has the optional
                group and the validity tracker does not flag it (the graph adds the finiteness
                test of `sensor_set.presence`); ``ring`` (P, N_FEATURES) float32, earlier feature
                rows of the run (live: the `History` ring itself, bound by reference); ``lag_idx``
                (B, L) int64, the row of [ring; this batch's features] at each history lag
                (`History.lag_index_into`; a batch's rows see the batch's own earlier rows).
Graph outputs : ``fz_mean``, ``fz_sigma`` (B,4) the model (clamped >= 0, blended toward its target
                outside the training envelope, like OnnxBackend); ``fz_phys`` (B,4) the physics Fz
                (NaN inputs replaced as `features.sensor_state` does); ``in_range`` (B,4) bool;
                ``model_valid`` (B,) bool (every model input and past row finite and in the table:
                `ModelInputs.valid` and the history test of `Estimator.estimate`); ``features``
                (B, N_FEATURES) float32, this row's features (what the History ring keeps);
                ``presence`` (B, G) the effective mask; ``blend`` (B,) the weight toward the target
                (physics-only, or physics + the linear part; > 0: ENVELOPE bit).

The runtime never builds this graph (no torch on the logger); it only checks that the
file was made from the network it sits beside (``network_sha256``) and for the same
vehicle and table, and otherwise the estimator keeps its reference path.
"""

from __future__ import annotations

import hashlib
import json
import threading
from pathlib import Path

import numpy as np

from .window import CORNERS

FUSED_FORMAT_VERSION = 2  # 2: history (ring, lag_idx) + presence mask inputs, features/presence/blend outputs
SENSOR_NAMES: tuple[str, ...] = (
    tuple(f"x_d_{c}" for c in CORNERS) + tuple(f"v_d_{c}" for c in CORNERS) + ("x_a",)
    + ("accel_x", "accel_y", "accel_z", "roll_rate", "pitch_rate", "yaw_rate", "speed")
    + tuple(f"upright_accel_{c}" for c in CORNERS) + tuple(f"wheel_speed_{c}" for c in CORNERS)
)
N_SENSORS = len(SENSOR_NAMES)
FUSED_INPUTS = ("sensors", "dpc_prev", "mask", "ring", "lag_idx")
FUSED_OUTPUTS = ("fz_mean", "fz_sigma", "fz_phys", "in_range", "model_valid", "features", "presence", "blend")
# The physics-only graph (an estimator without a model): the same physics, cut to its Fz and in-range flags.
PHYSICS_FUSED_FILE = "physics_fused.onnx"
PHYSICS_FUSED_INPUTS = ("sensors", "mask")
PHYSICS_FUSED_OUTPUTS = ("fz_phys", "in_range")


def fused_path(model_path: str | Path) -> Path:
    """``damper_b_pinn.onnx`` -> ``damper_b_pinn_fused.onnx`` (written beside it by the export)."""
    p = Path(model_path)
    return p.with_name(p.stem + "_fused" + p.suffix)


def physics_fused_path(vehicle_path: str | Path) -> Path:
    """The physics-only graph of a vehicle: ``physics_fused.onnx`` beside its vehicle file."""
    return Path(vehicle_path).with_name(PHYSICS_FUSED_FILE)


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def sensor_rows(w) -> np.ndarray:
    """A `SensorWindow` as the graph's ``sensors`` input (N, N_SENSORS) float64 (batch path)."""
    return np.concatenate([w.x_d, w.v_d, w.x_a[:, None], w.accel, w.gyro, w.speed[:, None], w.upright_accel,
                           w.wheel_speed],
                          axis=1).astype(np.float64)


def _check_meta(p: Path, meta: dict, vehicle, lut, need: tuple[str, ...], remake: str) -> None:
    """The checks every fused file passes: its format, sensor layout, mask groups, vehicle and table."""
    from .onnx_model import ModelError, lut_hash
    from .sensor_set import MASK_GROUPS

    need = ("fused_format_version", "sensor_names", "vehicle_hash", "lut_hash", "mask_groups") + need
    missing = [k for k in need if k not in meta]
    if missing:
        raise ModelError(f"{p}: fused-graph metadata lacks {', '.join(missing)} (not a fused fsae-wheelload model?)")
    if meta["fused_format_version"] != str(FUSED_FORMAT_VERSION):
        raise ModelError(f"{p}: fused format {meta['fused_format_version']}, this runtime reads {FUSED_FORMAT_VERSION}"
                         f": re-export it (`{remake}`)")
    if tuple(json.loads(meta["sensor_names"])) != SENSOR_NAMES:
        raise ModelError(f"{p}: sensor layout differs from this runtime's: re-export it (`{remake}`)")
    if tuple(json.loads(meta["mask_groups"])) != MASK_GROUPS:
        raise ModelError(f"{p}: presence-mask groups differ from this runtime's {MASK_GROUPS}: re-export it")
    if meta["vehicle_hash"] != vehicle.file_hash:
        raise ModelError(f"{p}: made for vehicle hash {meta['vehicle_hash']}, {vehicle.path} has {vehicle.file_hash}"
                         f": re-export it (`{remake}`)")
    if meta["lut_hash"] != lut_hash(lut):
        raise ModelError(f"{p}: made with lookup-table hash {meta['lut_hash']}, the table has {lut_hash(lut)}"
                         f": re-export it (`{remake}`)")


class FusedPhysics:
    """The physics-only graph (`physics_fused.onnx`) for an estimator without a model: ``run_row``
    on preallocated buffers (``sensors`` (1, N_SENSORS) float64, ``mask`` (1, G) float32, written in
    place by the caller) -> ``out`` {fz_phys (1, 4) float32, in_range (1, 4) bool}. ``lock`` as
    `FusedGraph`. A file made for another vehicle, table or runtime raises `model.ModelError`."""

    def __init__(self, path: str | Path, vehicle, lut, threads: int = 1):
        import onnxruntime as ort

        from .onnx_model import ModelError, _session
        from .sensor_set import MASK_GROUPS

        self.path = p = Path(path)
        self.sess, meta = _session(p, threads)
        self.meta = meta = dict(meta)
        remake = f"python -m tools.train.physics_graph --physics-only --vehicle {vehicle.path}"
        _check_meta(p, meta, vehicle, lut, ("physics_only",), remake)
        inputs = tuple(i.name for i in self.sess.get_inputs())
        outputs = tuple(o.name for o in self.sess.get_outputs())
        if set(inputs) != set(PHYSICS_FUSED_INPUTS) or outputs != PHYSICS_FUSED_OUTPUTS:
            raise ModelError(f"{p}: graph inputs {list(inputs)} / outputs {list(outputs)}, this runtime feeds "
                             f"{list(PHYSICS_FUSED_INPUTS)} and reads {list(PHYSICS_FUSED_OUTPUTS)}")
        self.sensors = np.zeros((1, N_SENSORS))
        self.mask = np.zeros((1, len(MASK_GROUPS)), np.float32)
        self.out = {"fz_phys": np.zeros((1, 4), np.float32), "in_range": np.zeros((1, 4), bool)}
        b = self.sess.io_binding()
        for n in PHYSICS_FUSED_INPUTS:
            b.bind_cpu_input(n, getattr(self, n))
        for n, a in self.out.items():
            b.bind_ortvalue_output(n, ort.OrtValue.ortvalue_from_numpy(a))
        self._binding = b
        self.lock = threading.Lock()

    def run_row(self) -> dict[str, np.ndarray]:
        """One row from the bound buffers; the returned arrays are overwritten by the next call."""
        self.sess.run_with_iobinding(self._binding)
        return self.out

    def run(self, sensors: np.ndarray, mask: np.ndarray) -> dict[str, np.ndarray]:
        """Batch: (N, N_SENSORS) float64 and (N, G) float32 rows -> PHYSICS_FUSED_OUTPUTS."""
        out = self.sess.run(None, {"sensors": np.ascontiguousarray(sensors, np.float64),
                                   "mask": np.ascontiguousarray(mask, np.float32)})
        return dict(zip(PHYSICS_FUSED_OUTPUTS, out))


class FusedGraph:
    """The fused ONNX file run with onnxruntime: ``run`` for batches, ``run_row`` for one trigger.

    ``run_row`` reads the preallocated buffers ``sensors`` (1, N_SENSORS) float64, ``dpc_prev``
    (1, DPC_DIM) float64, ``mask`` (1, G) float32, ``lag_idx`` (1, L) int64 - the caller writes them
    in place - and the History ring given to `bind_ring` (by reference), and writes the outputs into preallocated arrays through an
    IOBinding: no feed dict, no allocation per trigger. ``lock`` guards those buffers: a caller
    that cannot take it at once uses its other path. Any mismatch with the runtime (format,
    sensor layout, feature order, mask groups, history lags, vehicle, table, the network file it
    was made from) raises `model.ModelError` naming the file.
    """

    def __init__(self, path: str | Path, vehicle, lut, network_path: str | Path | None = None, threads: int = 1):
        import onnxruntime as ort

        from .features import FEATURE_NAMES, N_FEATURES
        from .onnx_model import ModelError, _session
        from .sensor_set import MASK_GROUPS
        from .window import DPC_DIM

        self.path = p = Path(path)
        self.sess, meta = _session(p, threads)
        self.meta = meta = dict(meta)
        remake = f"python -m tools.train.physics_graph --model {network_path or '...'}"
        _check_meta(p, meta, vehicle, lut, ("feature_names", "n_samples", "history_lags"), remake)
        if tuple(json.loads(meta["feature_names"])) != FEATURE_NAMES:
            raise ModelError(f"{p}: feature names/order differ from this runtime: re-export it")
        if network_path is not None:
            h = file_sha256(network_path)
            if meta.get("network_sha256") != h:
                raise ModelError(f"{p}: made from a network with sha256 {meta.get('network_sha256')}, but "
                                 f"{network_path} has {h}: stale, re-export it "
                                 f"(`python -m tools.train.physics_graph --model {network_path}`)")
        inputs = {i.name for i in self.sess.get_inputs()}
        if inputs != set(FUSED_INPUTS):
            raise ModelError(f"{p}: graph inputs {sorted(inputs)}, this runtime feeds {', '.join(FUSED_INPUTS)}")
        outputs = tuple(o.name for o in self.sess.get_outputs())
        if outputs != FUSED_OUTPUTS:
            raise ModelError(f"{p}: graph outputs {outputs}, expected {FUSED_OUTPUTS}")
        try:
            self.lags = tuple(int(x) for x in json.loads(meta["history_lags"]))
        except (ValueError, TypeError) as e:
            raise ModelError(f"{p}: corrupt history_lags metadata ({e})") from None
        self.n_samples = int(meta["n_samples"])
        g = len(MASK_GROUPS)
        self.sensors = np.zeros((1, N_SENSORS))
        self.dpc_prev = np.zeros((1, DPC_DIM))
        self.mask = np.zeros((1, g), np.float32)
        self.lag_idx = np.zeros((1, len(self.lags)), np.int64)
        self.ring: np.ndarray | None = None  # bind_ring
        self.out = {n: np.zeros((1, 4), np.float32) for n in ("fz_mean", "fz_sigma", "fz_phys")}
        self.out["in_range"] = np.zeros((1, 4), bool)
        self.out["model_valid"] = np.zeros(1, bool)
        self.out["features"] = np.zeros((1, N_FEATURES), np.float32)
        self.out["presence"] = np.zeros((1, g), np.float32)
        self.out["blend"] = np.zeros(1, np.float32)
        b = self.sess.io_binding()
        for n in ("sensors", "dpc_prev", "mask", "lag_idx"):  # bound by reference: written in place
            b.bind_cpu_input(n, getattr(self, n))
        for n, a in self.out.items():
            b.bind_ortvalue_output(n, ort.OrtValue.ortvalue_from_numpy(a))
        self._binding = b
        self.lock = threading.Lock()  # the buffers are one trigger's: the estimator holds it around fill + run + read
        self._batch_sess = None  # `set_batch_threads`: a session of its own for `run` (batches) only

    def set_batch_threads(self, threads: int) -> None:
        """Run batches (`run`, the replay path) on ``threads`` onnxruntime intra-op threads, in a
        session of their own; `run_row` (live) keeps its one thread. 1 (the default): one session.
        Only worth it with idle cores; the outputs do not depend on it (tests/test_fused_live.py)."""
        from .onnx_model import _session

        threads = int(threads)
        if threads < 1:
            raise ValueError(f"batch threads: expected an integer >= 1, got {threads}")
        self._batch_sess = None if threads == 1 else _session(self.path, threads)[0]

    def bind_ring(self, ring: np.ndarray) -> None:
        """Bind the History ring (size, F) float32 as the ``ring`` input of `run_row`, by reference."""
        if ring.dtype != np.float32 or not ring.flags.c_contiguous:
            raise ValueError("the history ring must be C-contiguous float32")
        self._binding.bind_cpu_input("ring", ring)
        self.ring = ring

    def run(self, sensors: np.ndarray, dpc_prev: np.ndarray, mask: np.ndarray, ring: np.ndarray,
            lag_idx: np.ndarray) -> dict[str, np.ndarray]:
        """Batch: FUSED_OUTPUTS for (N, N_SENSORS), (N, DPC_DIM) float64, (N, G) float32 rows, the
        run's earlier rows (P, F) float32 and (N, L) int64 lag rows of [ring; these rows]."""
        sess = self._batch_sess if self._batch_sess is not None else self.sess
        out = sess.run(None, {"sensors": np.ascontiguousarray(sensors, np.float64),
                              "dpc_prev": np.ascontiguousarray(dpc_prev, np.float64),
                              "mask": np.ascontiguousarray(mask, np.float32),
                              "ring": np.ascontiguousarray(ring, np.float32),
                              "lag_idx": np.ascontiguousarray(lag_idx, np.int64)})
        return dict(zip(FUSED_OUTPUTS, out))

    def run_row(self) -> dict[str, np.ndarray]:
        """One row from the bound buffers; the returned arrays are overwritten by the next call."""
        self.sess.run_with_iobinding(self._binding)
        return self.out
