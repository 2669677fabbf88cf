"""The estimation core: `SensorWindow` rows in, per-wheel Fz, sigma and a status out.

One implementation for live (N = 1 per trigger) and offline (N = tens of thousands per
batch): window -> `features.model_inputs` (linkage physics) -> backend (physics-only or
the ONNX Damper-B-PINN) -> the fallback rule below -> `EstimateResult`.

Fallback rule (per row; docs/runtime.md has the same table)
-----------------------------------------------------------
A channel is *usable* when its window value is finite, the validity tracker does not
list it as invalid (stale message, SNA, out of range, stuck) and, for damper travel and
rack, it lies inside the lookup table. A corner is *physics-ready* when its damper (and,
for a front corner, the rack) is usable.

==================  ===============================================================  ==========
condition            output                                                           mode
==================  ===============================================================  ==========
model backend        model mean and sigma, all four corners                           MODEL
loaded, did not
raise, finite
output, every
model input usable
and all 4 corners
physics-ready
all 4 corners        physics Fz, physics sigma (floor + rel * Fz)                     PHYSICS_
physics-ready, but                                                                     FALLBACK
no model / model
raised / model
inputs not usable
(IMU accel or gyro,
speed, NaN)
>= 1 corner not      that corner: basic whole-vehicle model (static load + load       DEGRADED
physics-ready, IMU   transfer from the accelerometer + aero), sigma x
accel usable         `degraded_sigma_factor`; the other corners: physics
>= 1 corner not      the physics-ready corners as above, the others NaN (SNA on       DEGRADED
physics-ready, IMU   the bus); if no corner is physics-ready: all NaN                 / NO_OUTPUT
accel unusable
==================  ===============================================================  ==========

Nothing is latched: every row is decided from its own inputs, so the estimate recovers
as soon as the inputs do. A model backend that raises is caught, counted
(`Estimator.model_errors`) and the rows fall back to physics; it never propagates.

`stale_bits` is the tracker's bitmask (if given) OR what the estimator saw itself:
NAN_INPUT for a non-finite input it needed, OUT_OF_RANGE for damper/rack travel outside
the lookup table, MODEL (bit 10) on rows where the model was unavailable (not loaded,
raised, or non-finite output), ENVELOPE (bit 12) on MODEL rows whose inputs (over the
model's history window) lie outside its training envelope: there the model's output is
already blended toward its target (physics-only, or physics + its linear part) and its
sigma widened (inside the graph).

Sensor set (`fsae_wheelload.sensor_set`): the estimator sees only the channels its sensor set
has (the model's, as trained, on this vehicle's ``[logger]``; physics-only: the logger's);
every other channel is blanked before the physics, so a model trained without upright
accelerometers never uses them. A channel group the model *requires* that is missing, stale
or invalid keeps the row off MODEL (PHYSICS_FALLBACK, with the tracker's bit); an *optional*
group that is missing or goes stale mid-run sets its presence-mask column to 0, which is the
model's trained 'absent' path, so the row stays MODEL.

History (`fsae_wheelload.history`): the estimator keeps the model's past feature rows; calls
must come in sample order within a run (live: one trigger per call; replay: consecutive
batches) and `reset()` starts a new run. A row whose history holds a non-finite input is
not a MODEL row (PHYSICS_FALLBACK) until the bad sample has left the window.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np

from . import sensor_set as S
from .backend import UPRIGHT_GROUP, Backend, BackendOutput, PhysicsBackend
from .canio.signals import ChannelMap
from .canio.validity import StatusBits, ValidityStatus
from .features import N_FEATURES, ModelInputs, model_inputs, physics_details
from .history import History
from .mode import EstimatorMode
from .physics.basic import BasicModel
from .physics.equilibrium import LinkageModel
from .physics.lut import LookupTable
from .physics.vehicle import Vehicle
from .ratelog import RateLimitedLog
from .window import ACCEL_CHANNELS, DAMPER_CHANNELS, GYRO_CHANNELS, SensorWindow

__all__ = ["EstimateResult", "Estimator", "RowValidity"]

log = logging.getLogger(__name__)

_MODE_MODEL = int(EstimatorMode.MODEL)
_MODE_PHYS = int(EstimatorMode.PHYSICS_FALLBACK)
_MODE_DEG = int(EstimatorMode.DEGRADED)
_MODE_NONE = int(EstimatorMode.NO_OUTPUT)
# Channels the rule's "usable" test reads: a tracker-invalid one sends the row down the reference path.
_RULE_CHANNELS = frozenset(DAMPER_CHANNELS + ("rack",) + ACCEL_CHANNELS + GYRO_CHANNELS + ("speed",))


@dataclass(frozen=True)
class RowValidity:
    """Per-row validity for offline batches: the replay's equivalent of `ValidityStatus`.

    ``bitmask`` (N,) StaleInputs bits; ``invalid`` maps a logical channel to an (N,) bool
    mask of rows where it must not be trusted (stale message, SNA, out of range, stuck).
    """

    bitmask: np.ndarray
    invalid: dict[str, np.ndarray] = field(default_factory=dict)

    def rows(self, sl: slice | np.ndarray) -> RowValidity:
        return RowValidity(self.bitmask[sl], {k: v[sl] for k, v in self.invalid.items()})


@dataclass
class EstimateResult:
    """Estimator output for N rows (corners FL, FR, RL, RR)."""

    fz: np.ndarray  # (N,4) N, NaN where no estimate
    sigma: np.ndarray  # (N,4) N, NaN where no estimate
    mode: np.ndarray  # (N,) int, EstimatorMode values
    stale_bits: np.ndarray  # (N,) int, StaleInputs bitmask
    physics_fz: np.ndarray  # (N,4) physics-only Fz (NaN where not physics-ready)
    backend_name: str
    t: np.ndarray | None = None  # (N,) trigger times

    @property
    def n(self) -> int:
        return int(self.mode.shape[0])

    @staticmethod
    def concat(parts: list[EstimateResult]) -> EstimateResult:
        if not parts:
            raise ValueError("EstimateResult.concat: nothing to concatenate")
        cat = np.concatenate
        t = cat([p.t for p in parts]) if all(p.t is not None for p in parts) else None
        return EstimateResult(cat([p.fz for p in parts]), cat([p.sigma for p in parts]),
                              cat([p.mode for p in parts]), cat([p.stale_bits for p in parts]),
                              cat([p.physics_fz for p in parts]), parts[0].backend_name, t)


def _invalid_masks(status: ValidityStatus | RowValidity | None, n: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(bitmask (N,), channel -> (N,) invalid) from a live status or offline row validity."""
    if status is None:
        return np.zeros(n, np.int64), {}
    if isinstance(status, RowValidity):
        return np.asarray(status.bitmask, np.int64).reshape(-1), status.invalid
    ones = np.ones(n, bool)
    return np.full(n, int(status.bitmask), np.int64), {ch: ones for ch in status.invalid_channels}


class Estimator:
    """Vehicle + lookup table + backend -> `estimate(window)`; see the module doc for the rule.

    ``backend=None`` (or a `PhysicsBackend`) is physics-only: rows are at best
    PHYSICS_FALLBACK with bit 10 (no model). ``channel_map`` is kept for callers that need
    to know which channels exist (the service builds its decoder from it).
    """

    def __init__(self, vehicle: Vehicle, lut: LookupTable, backend: Backend | None = None,
                 channel_map: ChannelMap | None = None, *, physics: PhysicsBackend | None = None,
                 degraded_sigma_factor: float = 3.0, model_unavailable_reason: str | None = None,
                 fused: Any = None, sensor_set: S.SensorSet | None = None) -> None:
        self.vehicle, self.lut = vehicle, lut
        self.channel_map = channel_map if channel_map is not None else ChannelMap.default()
        self.linkage = LinkageModel(vehicle, lut)
        self.basic = BasicModel(vehicle, lut, linkage=self.linkage)
        self.physics = physics if physics is not None else PhysicsBackend()
        self.model: Backend | None = None if isinstance(backend, PhysicsBackend) else backend
        self.degraded_sigma_factor = float(degraded_sigma_factor)
        self.model_unavailable_reason = model_unavailable_reason if self.model is None else None
        self.model_errors = 0  # model.predict raised
        self.model_bad_output = 0  # model returned a wrong shape / non-finite values
        self.last_model_error: str | None = None
        self.physics_errors = 0
        self._rlog = RateLimitedLog(log, 5.0)  # a model failing at 500 Hz must not flood the log
        # The fused per-trigger graph (fsae_wheelload.fused): None = look beside the model file,
        # False = never (the reference path for every row).
        self.fused, self.fused_reason = (None, "disabled") if fused is False else (
            (fused, None) if fused is not None else _find_fused(self.model, vehicle, lut))
        self.fused_rows = 0  # triggers answered by the fused fast path
        self.fused_batch_rows = 0  # batch rows (replay) run through the fused graph
        self.fused_errors = 0
        t = self.lut
        self._range = ([float(a) for a in t.xd_min], [float(b) for b in t.xd_max], float(t.xa_min[0]),
                       float(t.xa_max[0]))
        self._envelope: np.ndarray | None = None
        logger = sensor_set if sensor_set is not None else S.from_vehicle(vehicle)  # the logger's channels
        ms = getattr(self.model, "sensor_set", None)
        # What the estimator may look at: the model's set as trained, less what this logger lacks.
        self.sensor_set: S.SensorSet = logger if ms is None else S.SensorSet(
            ms.required, tuple(c for c in ms.optional if c in logger.channels), f"model on {logger.source}")
        lags = getattr(self.model, "lags", None)
        self.history: History | None = History(lags, N_FEATURES) if lags else None
        if self.fused is not None and (self.history is None or tuple(self.fused.lags) != tuple(self.history.lags)):
            self.fused, self.fused_reason = None, (f"{self.fused.path}: history lags {list(self.fused.lags)} differ "
                                                   f"from the model's {list(lags or ())}: re-export it")
        if self.fused is not None:
            self.fused.bind_ring(self.history.ring)
        # The fused row's presence-mask input: groups the sensor set has (optional or required), less the
        # ones the tracker flags (per trigger); required groups must be present for a MODEL row.
        self._mask_groups = [(j, frozenset(S.GROUPS[g])) for j, g in enumerate(S.MASK_GROUPS)
                             if self.sensor_set.status(g) != "absent"]
        self._mask_base = np.array([[0.0 if self.sensor_set.status(g) == "absent" else 1.0
                                     for g in S.MASK_GROUPS]], np.float32)
        self._required_groups = [j for j, g in enumerate(S.MASK_GROUPS) if self.sensor_set.status(g) == "required"]
        # Without a model: the physics-only graph beside the vehicle file (fsae_wheelload.fused.FusedPhysics) for
        # the live row, so the fallback is not the slowest mode; False (fused=False) = the reference path.
        self.phys_graph, self.phys_graph_reason = (None, "disabled") if fused is False else (
            (None, "a model is loaded") if self.model is not None else _find_physics_graph(vehicle, lut))
        lacking = [c for c in _RULE_CHANNELS if c not in self.sensor_set.channels]
        if self.phys_graph is not None and lacking:
            self.phys_graph, self.phys_graph_reason = None, f"the sensor set lacks {', '.join(sorted(lacking))}"
        self.phys_graph_rows = 0  # triggers answered by the physics-only graph
        self.phys_graph_errors = 0

    def reset(self) -> None:
        """Start a new contiguous run (a new log, a gap): the model's history restarts."""
        if self.history is not None:
            self.history.reset()

    @property
    def backend_name(self) -> str:
        return getattr(self.model, "name", "model") if self.model is not None else self.physics.name

    # ------------------------------------------------------------------ model call
    def _model_predict(self, inputs: ModelInputs, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(mean, sigma, ok) for `rows`; ok False where the model failed. Never raises."""
        m = int(rows.sum())
        mean = np.full((m, 4), np.nan)
        sig = np.full((m, 4), np.nan)
        ok = np.zeros(m, bool)
        if self.model is None or m == 0:
            return mean, sig, ok
        sub = inputs if m == inputs.features.shape[0] else inputs.rows(rows)
        try:
            out: BackendOutput = self.model.predict(sub)
            mu = np.asarray(out.mean, float).reshape(m, 4)
            sd = np.asarray(out.sigma, float).reshape(m, 4)
            self._envelope = (np.zeros(m, bool) if out.envelope is None
                              else np.asarray(out.envelope, bool).reshape(m))
        except Exception as e:  # noqa: BLE001 - a broken model must never take the estimator down
            self.model_errors += 1
            self.last_model_error = f"{type(e).__name__}: {e}"
            self._log_model(f"model backend {self.backend_name!r} raised ({self.last_model_error}); "
                            f"physics fallback (errors so far: {self.model_errors})")
            return mean, sig, ok
        ok = np.isfinite(mu).all(1) & np.isfinite(sd).all(1) & (sd >= 0).all(1)
        if not ok.all():
            self.model_bad_output += int((~ok).sum())
            self._log_model(f"model backend {self.backend_name!r} returned non-finite output on "
                            f"{int((~ok).sum())} row(s); physics fallback")
        return mu, sd, ok

    def _log_model(self, text: str) -> None:
        self._rlog("model", text)

    # ------------------------------------------------------------------ estimate
    def _estimate_fused_row(self, w: SensorWindow, status: ValidityStatus | None) -> EstimateResult | None:
        """The common live case in one onnxruntime call, or None for the reference path.

        Taken only where the rule's answer is MODEL without a doubt: no rule channel invalid in
        the tracker, every model input and past history row finite and inside the table (the
        graph's model_valid, then the rule's exact bounds on damper and rack travel), every group
        the model requires present, finite output with sigma >= 0. Then mode MODEL and stale bits
        = the tracker's bitmask (+ ENVELOPE where the graph blended toward its target), as `estimate`
        gives, and the row's features go to the history ring; anything else (NaN, stale, out of
        range, a failing graph) goes through the reference path unchanged, which pushes its own
        row. The graph reads the history ring in place (bound by reference) at this row's lag
        rows, the row itself included (a run's first row: every lag, edge padding as offline).
        """
        if status is not None and not status.invalid_channels.isdisjoint(_RULE_CHANNELS):
            return None
        f = self.fused
        if not f.lock.acquire(blocking=False):  # another thread holds the buffers: reference path
            return None
        try:
            return self._fused_row(f, w, status)
        finally:
            f.lock.release()

    def _fused_row(self, f: Any, w: SensorWindow, status: ValidityStatus | None) -> EstimateResult | None:
        h = self.history
        if f.ring is not h.ring:  # another estimator's ring was bound to this graph (a shared FusedGraph)
            f.bind_ring(h.ring)
        h.lag_index_into(f.lag_idx[0])
        b = self._fill_row(f.sensors, f.mask, w, status)
        f.dpc_prev[0] = w.dpc_prev[0]
        try:
            out = f.run_row()
        except Exception as e:  # noqa: BLE001 - the reference path decides (and logs the model's own failure)
            self.fused_errors += 1
            self._log_model(f"fused graph {f.path} raised ({type(e).__name__}: {e}); reference path")
            return None
        if not out["model_valid"][0]:
            return None
        lo, hi, alo, ahi = self._range
        x = b[0:4].tolist()
        xa = float(b[8])
        if not (lo[0] <= x[0] <= hi[0] and lo[1] <= x[1] <= hi[1] and lo[2] <= x[2] <= hi[2]
                and lo[3] <= x[3] <= hi[3] and alo <= xa <= ahi):
            return None
        mu = out["fz_mean"][0].tolist()
        sd = out["fz_sigma"][0].tolist()
        if not (math.isfinite(sum(mu) + sum(sd)) and min(sd) >= 0.0):
            return None
        for j in self._required_groups:
            if not out["presence"][0, j] > 0.0:
                return None
        h.append(out["features"][0])
        self.fused_rows += 1
        bits = 0 if status is None else int(status.bitmask)
        if out["blend"][0] > 0.0:
            bits |= int(StatusBits.ENVELOPE)
        if w.time_gap is not None and w.time_gap[0]:  # as `estimate`: the time base saw samples missing
            bits |= int(StatusBits.TIME_GAP)
        return EstimateResult(np.array([mu]), np.array([sd]), np.array([_MODE_MODEL]), np.array([bits]),
                              out["fz_phys"].astype(np.float64), self.backend_name, w.t)

    def _fill_row(self, sensors: np.ndarray, mask: np.ndarray, w: SensorWindow, status: ValidityStatus | None
                  ) -> np.ndarray:
        """Write one window row into a graph's ``sensors`` (fused.SENSOR_NAMES order) and ``mask`` buffers
        (`sensor_set.presence` less its finiteness test, which the graph does); returns the sensor row."""
        if status is None or not status.invalid_channels:
            mask[:] = self._mask_base
        else:  # a group the tracker flags is absent
            mask[:] = 0.0
            for j, chans in self._mask_groups:
                mask[0, j] = 0.0 if status.invalid_channels & chans else 1.0
        b = sensors[0]
        b[0:4] = w.x_d[0]
        b[4:8] = w.v_d[0]
        b[8] = w.x_a[0]
        b[9:12] = w.accel[0]
        b[12:15] = w.gyro[0]
        b[15] = w.speed[0]
        b[16:20] = w.upright_accel[0]
        b[20:24] = w.wheel_speed[0]
        return b

    def _estimate_physics_row(self, w: SensorWindow, status: ValidityStatus | None) -> EstimateResult | None:
        """An estimator without a model, one live row by the physics-only graph, or None for the reference path.

        Taken only where the rule's answer is PHYSICS_FALLBACK without a doubt: no rule channel invalid in
        the tracker, dampers and rack finite and inside the table, IMU accel and gyro finite, finite Fz.
        Then Fz = the graph's, sigma = the physics band, stale bits = the tracker's + MODEL (+ TIME_GAP),
        as the reference path gives."""
        if status is not None and not status.invalid_channels.isdisjoint(_RULE_CHANNELS):
            return None
        g = self.phys_graph
        if not g.lock.acquire(blocking=False):
            return None
        try:
            b = self._fill_row(g.sensors, g.mask, w, status)
            lo, hi, alo, ahi = self._range
            x = b[0:4].tolist()
            if not (lo[0] <= x[0] <= hi[0] and lo[1] <= x[1] <= hi[1] and lo[2] <= x[2] <= hi[2]
                    and lo[3] <= x[3] <= hi[3] and alo <= float(b[8]) <= ahi and math.isfinite(sum(b[9:15].tolist()))):
                return None
            try:
                out = g.run_row()
            except Exception as e:  # noqa: BLE001 - the reference path answers
                self.phys_graph_errors += 1
                self._log_model(f"physics graph {g.path} raised ({type(e).__name__}: {e}); reference path")
                return None
            fz = out["fz_phys"][0].tolist()
            if not (out["in_range"][0].all() and math.isfinite(sum(fz))):
                return None
        finally:
            g.lock.release()
        # the band of the graph's sensor set: upright accelerometers present and finite, or not
        floor, rel = self.physics.pair(g.mask[0, UPRIGHT_GROUP] > 0.5 and math.isfinite(sum(b[16:20].tolist())))
        bits = (0 if status is None else int(status.bitmask)) | int(StatusBits.MODEL)
        if w.time_gap is not None and w.time_gap[0]:
            bits |= int(StatusBits.TIME_GAP)
        self.phys_graph_rows += 1
        f = np.array([fz])
        return EstimateResult(f, np.array([[floor + rel * abs(v) for v in fz]]), np.array([_MODE_PHYS]),
                              np.array([bits]), f.copy(), self.backend_name, w.t)

    def _fused_batch(self, w: SensorWindow, mask: np.ndarray, chunk: int = 1024) -> dict[str, np.ndarray] | None:
        """FUSED_OUTPUTS for every row of ``w`` (chunks keep the K x rows activations in cache),
        or None if the graph raised (then the reference path answers). Each chunk sees the run's
        earlier rows (the history ring, then the earlier chunks' features); the batch's features
        are pushed to the history only when every chunk ran."""
        from .fused import sensor_rows

        h = self.history
        try:
            x = sensor_rows(w)
            p = np.asarray(w.dpc_prev, np.float64)
            tail = h.tail()
            t0 = h.count
            lags = h.lags
            parts = []
            for i in range(0, w.n, chunk):
                m = min(chunk, w.n - i)
                t = t0 + i + np.arange(m)
                base = t0 + i - tail.shape[0]  # run index of tail[0]
                idx = np.maximum(t[:, None] - lags[None, :], 0) - base
                q = self.fused.run(x[i:i + m], p[i:i + m], mask[i:i + m], tail, idx)
                parts.append(q)
                tail = np.concatenate([tail, q["features"]])[-h.depth:] if h.depth else tail[:0]
            out = {k: np.concatenate([q[k] for q in parts]) for k in parts[0]}
        except Exception as e:  # noqa: BLE001 - never fatal: the reference path is still there
            self.fused_errors += 1
            self._log_model(f"fused graph {self.fused.path} raised ({type(e).__name__}: {e}); reference path")
            return None
        h.push(out["features"])
        self.fused_batch_rows += w.n
        return out

    def estimate(self, window: SensorWindow, validity_status: ValidityStatus | RowValidity | None = None
                 ) -> EstimateResult:
        """Fz, sigma, mode and stale bits for every row of ``window`` (never raises on values).

        A row with ``run_index`` 0 starts a contiguous run (a log's start, or a real gap the time
        base declared, TIME_GAP): the model's history restarts there, so no lag reaches across
        missing samples - one rule for a live row, a replay batch and training (`history.lag_rows`)."""
        ri = window.run_index
        if ri is None or self.history is None:
            return self._estimate_run(window, validity_status)
        if window.n == 1:  # the live row (1 kHz): no array work
            self._new_run_at(window)
            return self._estimate_run(window, validity_status)
        starts = np.flatnonzero(ri == 0)
        if starts.size == 0:
            return self._estimate_run(window, validity_status)
        if starts.size == 1 and starts[0] == 0:
            self.history.reset()
            return self._estimate_run(window, validity_status)
        bounds = [0, *[int(i) for i in starts if i > 0], window.n]
        parts = []
        for a, b in pairwise(bounds):
            if ri[a] == 0:
                self.history.reset()
            rows = slice(a, b)
            st = validity_status.rows(rows) if isinstance(validity_status, RowValidity) else validity_status
            parts.append(self._estimate_run(window.rows(rows), st))
        return EstimateResult.concat(parts)

    def skip(self, window: SensorWindow) -> None:
        """A trigger whose estimate is shed (the live service is behind): its sample still takes a
        history row, the last one held, so the model's lags stay in samples (`History.hold`)."""
        if self.history is not None:
            self._new_run_at(window)
            self.history.hold()

    def _new_run_at(self, window: SensorWindow) -> None:
        """One row: if it starts a contiguous run (run_index 0), the history restarts."""
        if window.run_index is not None and window.run_index[0] == 0:
            self.history.reset()

    def _estimate_run(self, window: SensorWindow, validity_status: ValidityStatus | RowValidity | None
                      ) -> EstimateResult:
        """`estimate` of rows of one contiguous run (the history continues from the last call)."""
        n = window.n
        if n == 1 and not isinstance(validity_status, RowValidity):
            res = None
            if self.fused is not None and self.model is not None:
                res = self._estimate_fused_row(window, validity_status)
            elif self.phys_graph is not None and self.model is None:
                res = self._estimate_physics_row(window, validity_status)
            if res is not None:
                return res
        window = S.apply(window, self.sensor_set)
        bits, invalid = _invalid_masks(validity_status, n)
        bits = bits.copy()
        nan_bit = int(StatusBits.NAN_INPUT)
        rng_bit = int(StatusBits.OUT_OF_RANGE)

        def usable(names: tuple[str, ...], values: np.ndarray) -> np.ndarray:
            """Finite and not flagged by the validity tracker, per column of ``values``."""
            ok = np.isfinite(values)
            for i, name in enumerate(names):
                bad = invalid.get(name)
                if bad is not None:
                    ok[:, i] &= ~bad
            return ok

        lut = self.lut
        x_d = window.x_d
        x_a = window.x_a[:, None]
        damper_fin = np.isfinite(x_d)
        with np.errstate(invalid="ignore"):
            xd_in = (x_d >= lut.xd_min) & (x_d <= lut.xd_max)
            xa_in = ((x_a >= lut.xa_min[0]) & (x_a <= lut.xa_max[0]))[:, 0]
        damper_ok = usable(DAMPER_CHANNELS, x_d) & xd_in
        rack_fin = np.isfinite(window.x_a)
        rack_ok = usable(("rack",), x_a)[:, 0] & xa_in
        rng_bad = (damper_fin & ~xd_in).any(1) | (rack_fin & ~xa_in)
        accel_fin, gyro_fin = np.isfinite(window.accel), np.isfinite(window.gyro)
        accel_ok = usable(ACCEL_CHANNELS, window.accel).all(1)
        gyro_ok = usable(GYRO_CHANNELS, window.gyro).all(1)
        speed_ok = usable(("speed",), window.speed[:, None])[:, 0]
        nan_seen = ~(damper_fin.all(1) & rack_fin & accel_fin.all(1) & gyro_fin.all(1))
        corner_ok = damper_ok.copy()
        corner_ok[:, :2] &= rack_ok[:, None]
        all_ok = corner_ok.all(1)

        # physics (never sees NaN: features.sensor_state substitutes them)
        fused_out = None
        try:
            mask = S.presence(window, self.sensor_set, invalid)
            if n > 1 and self.fused is not None and self.model is not None:
                fused_out = self._fused_batch(window, mask)
            if fused_out is not None:  # the same graph in large batches: physics and model in one pass
                inputs = ModelInputs(np.empty((n, 0)), np.empty((n, 0)), window.dpc_prev,
                                     fused_out["fz_phys"].astype(np.float64), fused_out["model_valid"], mask)
            elif self.model is None and self.history is None:  # physics only: no feature rows needed
                fz_p = physics_details(self.linkage, window, mask)[0]["fz"]
                inputs = ModelInputs(np.empty((n, 0)), np.empty((n, 0)), window.dpc_prev, fz_p,
                                     np.ones(n, bool), mask)
            else:
                inputs = model_inputs(self.linkage, window, mask)
                if self.history is not None:
                    inputs = ModelInputs(inputs.features, inputs.dpc_now, inputs.dpc_prev, inputs.fz_phys,
                                         inputs.valid, mask, self.history.push(inputs.features))
            phys = self.physics.predict(inputs)
            phys_fz, phys_sig = np.asarray(phys.mean, float), np.asarray(phys.sigma, float)
        except Exception as e:  # noqa: BLE001 - treat as "no physics": basic model / NO_OUTPUT
            self.physics_errors += 1
            log.debug("physics failed: %s", e)
            inputs = None
            if self.history is not None and fused_out is None:  # keep the history in step with the samples
                self.history.push(np.full((n, N_FEATURES), np.nan))
            phys_fz = phys_sig = np.full((n, 4), np.nan)
            corner_ok = np.zeros((n, 4), bool)
            all_ok = np.zeros(n, bool)
        phys_fz = np.where(corner_ok, phys_fz, np.nan)
        phys_sig = np.where(corner_ok, phys_sig, np.nan)

        fz = phys_fz.copy()
        sigma = phys_sig.copy()
        mode = np.where(all_ok, _MODE_PHYS, _MODE_DEG).astype(np.int64)

        # model rows: physics-ready everywhere + every model input usable
        model_bit = np.zeros(n, bool)
        env_bit = np.zeros(n, bool)
        if self.model is None:
            model_bit[:] = True
        elif inputs is not None:
            want = all_ok & accel_ok & gyro_ok & speed_ok & inputs.valid
            for j, g in enumerate(S.MASK_GROUPS):  # a group the model requires must be there
                if self.sensor_set.status(g) == "required":
                    want &= inputs.mask[:, j] > 0
            if inputs.history is not None:
                want &= np.isfinite(inputs.history).all((1, 2))
            if want.any():
                self._envelope = None
                if fused_out is not None:
                    self._envelope = fused_out["blend"][want] > 0
                    mu = fused_out["fz_mean"][want].astype(np.float64)
                    sd = fused_out["fz_sigma"][want].astype(np.float64)
                    ok = np.isfinite(mu).all(1) & np.isfinite(sd).all(1) & (sd >= 0).all(1)
                    if not ok.all():
                        self.model_bad_output += int((~ok).sum())
                        self._log_model(f"fused graph returned non-finite output on {int((~ok).sum())} row(s); "
                                        "physics fallback")
                else:
                    mu, sd, ok = self._model_predict(inputs, want)
                idx = np.flatnonzero(want)
                good = idx[ok]
                fz[good] = mu[ok]
                sigma[good] = sd[ok]
                mode[good] = _MODE_MODEL
                model_bit[idx[~ok]] = True
                if self._envelope is not None:
                    env_bit[good] = self._envelope[ok]
        else:
            model_bit[:] = True

        # degraded corners: basic model where the accelerometer is usable
        need = ~corner_ok
        if need.any():
            basic = self.basic.fz(window.accel, window.speed)
            fill = need & accel_ok[:, None]
            fz = np.where(fill, basic, fz)
            bsig = self.degraded_sigma_factor * (self.physics.sigma_floor_n + self.physics.sigma_rel * basic)
            sigma = np.where(fill, bsig, sigma)
            none = ~np.isfinite(fz).any(1)
            mode[none] = _MODE_NONE

        bits |= np.where(nan_seen, nan_bit, 0) | np.where(rng_bad, rng_bit, 0)
        bits |= np.where(model_bit, int(StatusBits.MODEL), 0)
        bits |= np.where(env_bit, int(StatusBits.ENVELOPE), 0)
        if window.time_gap is not None:  # the trigger stream's own time base saw samples missing
            bits |= np.where(window.time_gap, int(StatusBits.TIME_GAP), 0)
        return EstimateResult(fz, sigma, mode, bits, phys_fz, self.backend_name, window.t)

    def estimate_batched(self, window: SensorWindow, validity: RowValidity | None = None,
                         batch: int = 20_000) -> EstimateResult:
        """`estimate` over a long window in slices of ``batch`` rows (bounded memory)."""
        parts = []
        for s in range(0, max(window.n, 1), batch):
            sl = slice(s, min(s + batch, window.n))
            parts.append(self.estimate(window.rows(sl), validity.rows(sl) if validity is not None else None))
        return EstimateResult.concat(parts)

    def describe(self) -> dict[str, Any]:
        return {"backend": self.backend_name, "model_errors": self.model_errors,
                "model_bad_output": self.model_bad_output, "last_model_error": self.last_model_error,
                "model_unavailable_reason": self.model_unavailable_reason,
                "fused": str(self.fused.path) if self.fused is not None else None, "fused_reason": self.fused_reason,
                "fused_rows": self.fused_rows, "fused_batch_rows": self.fused_batch_rows,
                "fused_errors": self.fused_errors,
                "physics_graph": str(self.phys_graph.path) if self.phys_graph is not None else None,
                "physics_graph_reason": self.phys_graph_reason, "physics_graph_rows": self.phys_graph_rows,
                "physics_graph_errors": self.phys_graph_errors}


def _find_fused(model: Backend | None, vehicle: Vehicle, lut: LookupTable) -> tuple[Any, str | None]:
    """(FusedGraph, None) for the fused file beside the model's network, or (None, why not).

    The file must have been made from that very network file (``network_sha256``), so a
    retrained network with a stale fused file keeps the reference path, with a warning."""
    path = getattr(model, "path", None)
    if model is None or path is None:
        return None, "no model file"
    try:
        from .fused import FusedGraph, fused_path
    except ImportError as e:
        return None, f"fused graph unavailable ({e})"
    fp = fused_path(path)
    if not fp.is_file():
        return None, f"{fp} not found (export it: python -m tools.train.physics_graph --model {path})"
    try:
        return FusedGraph(fp, vehicle, lut, network_path=path), None
    except Exception as e:  # noqa: BLE001 - ModelError or onnxruntime's own: never fatal, the reference path works
        log.warning("fused graph not used: %s", e)
        return None, str(e)


def _find_physics_graph(vehicle: Vehicle, lut: LookupTable) -> tuple[Any, str | None]:
    """(FusedPhysics, None) for ``physics_fused.onnx`` beside the vehicle file, or (None, why not)."""
    try:
        from .fused import FusedPhysics, physics_fused_path
    except ImportError as e:
        return None, f"physics graph unavailable ({e})"
    path = getattr(vehicle, "path", None)
    if path is None:
        return None, "no vehicle file"
    fp = physics_fused_path(path)
    if not fp.is_file():
        return None, f"{fp} not found (export it: python -m tools.train.physics_graph --physics-only --vehicle {path})"
    try:
        return FusedPhysics(fp, vehicle, lut), None
    except Exception as e:  # noqa: BLE001 - never fatal: the reference path works
        log.warning("physics graph not used: %s", e)
        return None, str(e)


# ---------------------------------------------------------------------- construction helpers
def default_model_path(vehicle: Vehicle) -> Path:
    """``models/<vehicle>/damper_b_pinn.onnx``: where a trained model for the vehicle lives."""
    return Path(vehicle.path).parent / "damper_b_pinn.onnx"


def load_model_backend(path: str | Path | None, vehicle: Vehicle, lut: LookupTable, *,
                       strict: bool = False) -> tuple[Backend | None, str | None]:
    """(backend, None) or (None, reason): a missing, corrupt or mismatched model is not fatal...

    ...unless ``strict`` and the model was named explicitly (``path`` given): then it raises
    `ModelError` naming the file, so offline scoring (replay, demo) never passes physics off
    as the model; only the live service falls back. ``path=None`` uses `default_model_path`
    if that file exists. The ONNX backend module is imported lazily so the physics-only
    estimator works without it.
    """
    explicit = path is not None
    p = Path(path) if explicit else default_model_path(vehicle)
    reason: str | None = None
    backend: Backend | None = None
    if not p.is_file():
        why = "not found" if not p.exists() else "not a regular file"
        reason = f"{p}: model file {why}" if explicit else f"no model ({p} {why}); physics only"
    else:
        try:
            from . import onnx_model as model_mod
        except ImportError as e:
            reason = f"{p}: ONNX backend unavailable ({e})"
        else:
            try:
                backend = model_mod.OnnxBackend(p, vehicle, lut)
            except Exception as e:  # noqa: BLE001 - ModelError or anything onnxruntime throws
                reason = str(e) if isinstance(e, model_mod.ModelError) else f"{p}: {type(e).__name__}: {e}"
    if backend is None and strict and explicit:
        from .onnx_model import ModelError

        raise ModelError(f"--model {reason}")
    return backend, reason


def build_estimator(vehicle_path: str | Path, *, lut_path: str | Path | None = None,
                    model_path: str | Path | None = None, channels_path: str | Path | None = None,
                    physics_only: bool = False, strict_model: bool = False, db: Any = None) -> Estimator:
    """Vehicle file (+ table, model, channel map) -> ready Estimator; config errors raise
    the loaders' own errors (VehicleConfigError, LutError, ChannelMapError) naming the file.

    ``strict_model``: an explicit ``model_path`` that cannot be used raises `ModelError`
    instead of falling back to physics (see `load_model_backend`). The channel map is
    checked against the CAN database (``db``, default the project DBC) here, at start-up:
    a channel it cannot find raises `ChannelMapError` naming the key."""
    from .physics.lut import lut_for
    from .physics.vehicle import load_vehicle

    vehicle = load_vehicle(vehicle_path)
    lut = lut_for(vehicle, lut_path)
    from .canio.database import load_database

    cmap = ChannelMap.from_toml(channels_path) if channels_path is not None else ChannelMap.default()
    cmap = cmap.validate_against(db if db is not None else load_database())
    if physics_only:
        backend, reason = None, "physics only (requested)"
    else:
        backend, reason = load_model_backend(model_path, vehicle, lut, strict=strict_model)
    return Estimator(vehicle, lut, backend, cmap, physics=PhysicsBackend.for_vehicle(vehicle.path),
                     model_unavailable_reason=reason)
