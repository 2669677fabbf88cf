"""Self-calibration of the damper potentiometer zeros at standstill, and the vertical-balance drift alarm.

Why: pots are re-zeroed after every set-up change and drift; on the FS car 1 mm of damper offset
is ~100 N of Fz at its own corner (and ~70 N the other way at the opposite one, through the bar).

What is measured at standstill (speed ~ 0, |a| ~ g, no rotation, dampers still for `hold_s`):
the mean pot readings x_m (4) and the IMU's specific force f (3). The unknowns are the four
offsets b, corrected travel x_c = x_m - b. The equations (docs/physics.md, "Self-calibration"):

* whole-car vertical balance  sum Fz(x_c) = m f_z + downforce                       (Eq. 24 summed)
* pitch and roll moments about the ground: sum Fz x_cp = m (f_z x_cg - f_x h) + ..,
  sum Fz y_cp = m (f_z y_cg - f_y h)  (as `LinkageModel.steady_state`; f_x, f_y: a slope)
* coplanarity of the four contact patches (rigid body on a flat floor; road under each patch
  = contact point + Fz / k_t): the *warp* height, the one mode the balance cannot see
* a prior b ~ N(0, offset_prior_mm^2) per corner.

The first three identify the heave, pitch and roll modes of b (to the knowledge of mass, CG and the
IMU bias); the warp mode (FL + RR - FR - RL) is invisible to every balance - a pot warp offset is
indistinguishable from a cross-weight error in the loads - and is identified only through the
kinematics (coplanarity), to the floor's flatness and the unknown corner weights acting through the
tyres (`warp_sigma_mm`). Each residual is divided by its sigma and the whole is solved by
Gauss-Newton (central-difference Jacobian through the estimator's own `LinkageModel.fz_details`):
a maximum a-posteriori estimate with its covariance. Unknown corner-weight (spring-perch) errors
alias into b in the heave/pitch/roll modes: b is then the *effective* offset that makes the
estimator's Fz balance, which is what the Fz needs (docs/physics.md says why).

The state machine is one pure function of the rows in order (`SelfCalibration.process`, plain
floats per row), used live (one row per trigger) and in replay (all rows of a log), so both
give the same offsets; the heavy solve runs once per detected standstill (~1 ms,
`python -m tools.bench.selfcal --static-figures`).

Drift alarm (StatusBits.CAL_DRIFT): r = sum Fz_physics - m f_z - downforce, low-passed
(time constant `drift_tau_s`); set while |r| > drift_k x sigma_r for longer than
`drift_sustain_s`, sigma_r = sqrt(drift_sigma_n^2 + (drift_cla_rel x downforce)^2).
"""

from __future__ import annotations

import functools
import itertools
import json
import logging
import math
import os
from dataclasses import asdict, dataclass, field, replace
from enum import IntEnum
from math import isfinite
from pathlib import Path
from typing import Any

import numpy as np

from .canio.validity import StatusBits
from .physics.equilibrium import LinkageModel, SensorState
from .physics.vehicle import G
from .window import SensorWindow

__all__ = ["CalRows", "CalStatus", "Calibration", "SelfCalConfig", "SelfCalibration", "apply_offsets",
           "estimate_calibrated", "offsets_frames", "solve_offsets"]

log = logging.getLogger(__name__)


class CalStatus(IntEnum):
    """``DamperZeroOffsets.CalStatus`` value table."""

    NONE = 0  # no offsets applied (never calibrated)
    ACTIVE = 1  # offsets from a standstill calibration of this run applied
    LOADED = 2  # offsets from the state file (an earlier run) applied
    REJECTED = 3  # the last attempt was rejected; earlier offsets (if any) still applied


@dataclass(frozen=True)
class SelfCalConfig:
    """Thresholds and the uncertainties the solve weighs (units in the names)."""

    enabled: bool = True
    # -- standstill detection (every condition on every row)
    speed_max_mps: float = 0.3  # vehicle speed (and wheel speed x radius, where logged)
    accel_tol_mps2: float = 0.4  # | |f| - g |
    slope_max_mps2: float = 1.0  # |f_x|, |f_y|: on a slope beyond ~6 deg (or accelerating) do not calibrate
    gyro_max_radps: float = 0.05
    damper_rate_max_mps: float = 0.03  # |v_d| per corner (the 5-sample slope: noisy)
    settle_s: float = 0.5  # first part of a standstill left out of the average
    hold_s: float = 2.0  # standstill time before the solve (average over [settle_s, hold_s])
    creep_max_mm: float = 0.05  # |trend| x window per corner above this: still settling, start over
    # -- the solve: prior and the sigmas of what the vehicle file does not know exactly
    offset_prior_mm: float = 5.0
    mass_sigma_kg: float = 2.0  # driver, fuel, ballast
    cg_x_sigma_mm: float = 5.0
    cg_y_sigma_mm: float = 4.0
    accel_bias_sigma_mps2: float = 0.03  # IMU bias
    warp_sigma_mm: float = 0.5  # contact-patch out-of-plane height: floor flatness, corner weights via tyres
    max_offset_mm: float = 10.0  # a solution beyond this is rejected (car on stands, leaning on it)
    max_chi2: float = 25.0  # weighted residual sum of squares above this: rejected (model does not fit)
    # -- drift alarm
    drift_tau_s: float = 1.0
    drift_sigma_n: float = 40.0  # static part of sigma_r: mass, IMU bias, tyre/unsprung dynamics after filtering
    drift_cla_rel: float = 0.15  # relative uncertainty of the downforce
    drift_k: float = 3.0
    drift_sustain_s: float = 2.0
    # -- reporting
    report_period_s: float = 1.0  # DamperZeroOffsets while offsets are applied (and at every solve)


@dataclass(frozen=True)
class Calibration:
    """One solve: offsets to subtract from the pot readings, their 1-sigma, and how it went."""

    offsets_m: tuple[float, float, float, float]
    sigma_m: tuple[float, float, float, float]
    status: CalStatus
    t: float  # trigger time of the solve (or of the load)
    chi2: float = 0.0
    iterations: int = 0
    samples: int = 0
    reason: str = ""

    @property
    def applied(self) -> bool:
        return self.status in (CalStatus.ACTIVE, CalStatus.LOADED)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["status"] = self.status.name
        d["offsets_mm"] = [round(x * 1e3, 4) for x in self.offsets_m]
        d["sigma_mm"] = [round(x * 1e3, 4) for x in self.sigma_m]
        del d["offsets_m"], d["sigma_m"]
        return d


_ZERO4 = (0.0, 0.0, 0.0, 0.0)
NO_CALIBRATION = Calibration(_ZERO4, _ZERO4, CalStatus.NONE, float("nan"))


# ---------------------------------------------------------------------------- the solve
# No BLAS / LAPACK in this module, as a precaution: a multithreaded BLAS (OpenBLAS) may wake its
# worker threads for a call, next to a live loop on a small logger. The systems here are 4 x 4.
def _det3(m: list[list[float]]) -> float:
    return (m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]))


def _warp_direction(cp_xy: np.ndarray) -> np.ndarray:
    """Unit vector n (4,) orthogonal to every plane z = a + b x + c y through the contact points:
    n . z is the out-of-plane (warp) height of the four points [m]; (1,-1,-1,1)/2 on a rectangle.
    n is the generalised cross product of the rows 1, x, y (signed 3 x 3 minors)."""
    rows = [[1.0] * 4, [float(v) for v in cp_xy[:, 0]], [float(v) for v in cp_xy[:, 1]]]
    n = np.array([(-1) ** i * _det3([[r[j] for j in range(4) if j != i] for r in rows]) for i in range(4)])
    n = n / math.sqrt(float((n * n).sum()))
    return n * np.sign(n[0])


def _spd_solve(a: list[list[float]], b: list[list[float]]) -> list[list[float]]:
    """A X = B for a small symmetric positive definite A (Cholesky, plain floats); ValueError if not SPD."""
    n = len(a)
    low = [[0.0] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            v = a[i][j] - sum(low[i][k] * low[j][k] for k in range(j))
            if i == j:
                if not v > 0.0:
                    raise ValueError("normal equations not positive definite")
                low[i][i] = math.sqrt(v)
            else:
                low[i][j] = v / low[j][j]
    out = []
    for col in zip(*b):
        y = [0.0] * n
        for i in range(n):
            y[i] = (col[i] - sum(low[i][k] * y[k] for k in range(i))) / low[i][i]
        x = [0.0] * n
        for i in reversed(range(n)):
            x[i] = (y[i] - sum(low[k][i] * x[k] for k in range(i + 1, n))) / low[i][i]
        out.append(x)
    return [list(r) for r in zip(*out)]


def _normal_equations(jac: np.ndarray, r: np.ndarray) -> tuple[list[list[float]], list[list[float]]]:
    """(J^T J, -J^T r) by elementwise sums (no BLAS)."""
    jtj = (jac[:, :, None] * jac[:, None, :]).sum(0)
    jtr = -(jac * r[:, None]).sum(0)
    return jtj.tolist(), [[float(v)] for v in jtr]


def solve_offsets(lm: LinkageModel, x_mean: np.ndarray, f_mean: np.ndarray, x_a: float, speed: float,
                  cfg: SelfCalConfig, t: float = float("nan"), samples: int = 0, iters: int = 8) -> Calibration:
    """MAP offsets b from one standstill average (module doc); never raises, REJECTED if it does not fit."""
    v = lm.vehicle
    m, h = v.total_mass, float(v.cg[2])
    kt = float(v.tyre.vertical_stiffness)
    q = 0.5 * v.aero.air_density * speed**2
    df = q * v.aero.cla
    fx, fy, fz_ = (float(f) for f in f_mean)
    mm = 1e-3
    sig = np.array([
        math.hypot(cfg.mass_sigma_kg * fz_, m * cfg.accel_bias_sigma_mps2),  # N
        math.hypot(m * fz_ * cfg.cg_x_sigma_mm * mm, m * cfg.accel_bias_sigma_mps2 * h),  # N m
        math.hypot(m * fz_ * cfg.cg_y_sigma_mm * mm, m * cfg.accel_bias_sigma_mps2 * h),  # N m
        cfg.warp_sigma_mm * mm,  # m
    ])
    prior = cfg.offset_prior_mm * mm
    lo, hi = lm.lut.xd_min, lm.lut.xd_max

    def residual(b: np.ndarray) -> np.ndarray:
        """Whitened residuals (K, 8) for offsets b (K, 4)."""
        k = b.shape[0]
        xc = np.clip(x_mean[None, :] - b, lo, hi)
        s = SensorState(xc, np.zeros_like(xc), np.full(k, x_a), np.tile([fx, fy, fz_], (k, 1)),
                        np.zeros(k), np.full(k, speed))
        geo, _ = lm.geometry(xc, s.x_a)
        fz = lm.fz_details(s, geo, clamp=False)["fz"]
        cp = lm.lut.field(geo, "contact")
        r0 = fz.sum(-1) - m * fz_ - df
        r1 = (fz * cp[..., 0]).sum(-1) - (m * fz_ * v.cg[0] + df * v.aero.cop_x - m * fx * h)
        r2 = (fz * cp[..., 1]).sum(-1) - (m * fz_ * v.cg[1] - m * fy * h)
        road = cp[..., 2] + fz / kt
        n = _warp_direction(cp[0, :, :2])
        r3 = (road * n).sum(-1)
        bal = np.stack([r0, r1, r2, r3], -1) / sig
        return np.concatenate([bal, b / prior], -1)

    b = np.zeros(4)
    hstep = 1e-5
    it = 0
    try:
        for it in range(1, iters + 1):
            pert = np.concatenate([b[None], b + hstep * np.eye(4), b - hstep * np.eye(4)])
            r_all = residual(pert)
            r = r_all[0]
            jac = (r_all[1:5] - r_all[5:9]).T / (2 * hstep)  # (8, 4)
            step = np.array(_spd_solve(*_normal_equations(jac, r)))[:, 0]
            b = b + np.clip(step, -0.005, 0.005)
            if np.max(np.abs(step)) < 1e-8:
                break
        r = residual(b[None])[0]
        jtj = _normal_equations(jac, r)[0]
        cov = np.array(_spd_solve(jtj, np.eye(4).tolist()))
        sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    except (ValueError, FloatingPointError, ZeroDivisionError) as e:
        return Calibration(_ZERO4, _ZERO4, CalStatus.REJECTED, t, math.nan, it, samples, f"solve failed: {e}")
    chi2 = float((r[:4] * r[:4]).sum())
    xc = x_mean - b
    reason = ""
    if not np.isfinite(b).all():
        reason = "non-finite solution"
    elif np.max(np.abs(b)) > cfg.max_offset_mm * mm:
        reason = f"offset {np.max(np.abs(b)) * 1e3:.1f} mm > max_offset_mm {cfg.max_offset_mm:g}"
    elif ((xc < lo) | (xc > hi)).any():
        reason = "corrected travel outside the lookup table"
    elif chi2 > cfg.max_chi2:
        reason = f"balance does not fit (chi2 {chi2:.1f} > {cfg.max_chi2:g})"
    status = CalStatus.REJECTED if reason else CalStatus.ACTIVE
    return Calibration(tuple(float(x) for x in b), tuple(float(x) for x in sd), status, t, chi2, it, samples,
                       reason)


# ---------------------------------------------------------------------------- per-row outputs
@dataclass
class CalRows:
    """What the calibration did at each row of a window (N rows)."""

    offsets: np.ndarray  # (N,4) m subtracted from x_d (0 where none applied)
    sigma: np.ndarray  # (N,4) m, 1-sigma of the applied offsets (NaN where none)
    status: np.ndarray  # (N,) CalStatus
    count: np.ndarray  # (N,) solves so far (accepted or not)
    drift: np.ndarray  # (N,) bool, CAL_DRIFT
    drift_residual: np.ndarray  # (N,) N, low-passed sum Fz - m f_z - downforce (NaN where not evaluated)
    report: np.ndarray  # (N,) bool: a DamperZeroOffsets frame is due after this row
    active: np.ndarray  # (N,) bool: offsets from a calibration applied (CAL_ACTIVE)
    events: list[Calibration] = field(default_factory=list)  # solves (and the load) in this window

    @property
    def n(self) -> int:
        return int(self.status.shape[0])

    def bits(self) -> np.ndarray:
        return self.active * int(StatusBits.CAL_ACTIVE) | self.drift * int(StatusBits.CAL_DRIFT)

    @staticmethod
    def concat(parts: list[CalRows]) -> CalRows:
        cat = np.concatenate
        names = ("offsets", "sigma", "status", "count", "drift", "drift_residual", "report", "active")
        return CalRows(*(cat([getattr(p, k) for p in parts]) for k in names),
                       events=[e for p in parts for e in p.events])


def apply_offsets(win: SensorWindow, offsets: np.ndarray) -> SensorWindow:
    """The window with x_d (and the DPC state's x_d, paper Sec. III-D) corrected by the row's offsets."""
    if not np.any(offsets):
        return win
    prev = win.dpc_prev.copy()
    prev[:, 1:5] -= offsets  # x_{t-1} = [x_a, x_d, xdot_d, a]: same correction as x_t
    return replace(win, x_d=win.x_d - offsets, dpc_prev=prev)


class SelfCalibration:
    """Standstill detector + one solve per standstill + drift alarm, over rows in time order.

    ``process`` (before the estimator) and ``drift`` (after it) keep their state between calls,
    so one row at a time (live) or a whole log at once (replay) give the same result.
    ``state_path``: offsets are loaded from it at start (status LOADED) and written after each
    accepted solve (opt-in persistence across restarts).
    """

    ROW_LOOP_MAX = 16  # windows up to this many rows (live: 1) take the plain-float per-row paths

    def __init__(self, linkage: LinkageModel, config: SelfCalConfig | None = None,
                 state_path: str | os.PathLike[str] | None = None) -> None:
        self.lm = linkage
        self.cfg = config if config is not None else SelfCalConfig()
        self.state_path = Path(state_path) if state_path is not None else None
        v = linkage.vehicle
        self._radius = max(c.loaded_radius for c in v.corners)
        self._m = float(v.total_mass)
        self._df_coef = 0.5 * v.aero.air_density * v.aero.cla
        self.initial = self._load() if self.state_path is not None else NO_CALIBRATION
        self.last: CalRows | None = None  # rows of the latest `estimate_calibrated` call
        self.reset()
        if self.cfg.enabled:  # the first solve in a process costs ~10x a later one: not on a live trigger
            x0 = np.clip(np.zeros(4), linkage.lut.xd_min, linkage.lut.xd_max)
            solve_offsets(linkage, x0, np.array([0.0, 0.0, G]), 0.0, 0.0, self.cfg, iters=1)

    # -- state -------------------------------------------------------------------
    def reset(self) -> None:
        """Back to the start of a run (a new log in replay): only the loaded offsets survive."""
        self.current = self.initial
        self.applied = self.initial if self.initial.applied else NO_CALIBRATION
        self.count = 0
        self.solves = 0
        self._still_since: float | None = None
        self._done = False  # solved during this standstill
        self._acc_t0: float | None = None
        self._acc: list[float] = [0.0] * 20
        self._ema: float | None = None
        self._ema_t = 0.0
        self._ema_t0 = 0.0
        self._drift_offsets = list(self.applied.offsets_m) if self.applied.applied else [0.0] * 4
        self._exceed_since: float | None = None
        self._next_report = -math.inf if self.applied.applied else math.inf
        self._pending_events: list[Calibration] = [self.initial] if self.initial.applied else []

    def _load(self) -> Calibration:
        p = self.state_path
        assert p is not None
        if not p.exists():
            return NO_CALIBRATION
        try:
            d = json.loads(p.read_text())
            name = self.lm.vehicle.name
            if d.get("vehicle", name) != name:
                raise ValueError(f"written for vehicle {d.get('vehicle')!r}, this is {name!r}")
            off = tuple(float(x) * 1e-3 for x in d["offsets_mm"])
            sd = tuple(float(x) * 1e-3 for x in d.get("sigma_mm", [0.0] * 4))
            if len(off) != 4 or len(sd) != 4 or not all(math.isfinite(x) for x in off + sd):
                raise ValueError("expected four finite offsets_mm and sigma_mm")
            if max(abs(x) for x in off) > self.cfg.max_offset_mm * 1e-3:
                raise ValueError(f"offset beyond max_offset_mm {self.cfg.max_offset_mm:g}")
        except (OSError, ValueError, KeyError, TypeError) as e:
            log.warning("%s: self-calibration state not used (key 'offsets_mm': %s); starting uncalibrated", p, e)
            return NO_CALIBRATION
        return Calibration(off, sd, CalStatus.LOADED, float(d.get("t", math.nan)), reason=f"loaded from {p}")

    def _save(self, cal: Calibration) -> None:
        if self.state_path is None:
            return
        try:
            tmp = self.state_path.with_suffix(self.state_path.suffix + ".tmp")
            self.state_path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps({"vehicle": self.lm.vehicle.name, **cal.as_dict()}, indent=1) + "\n")
            os.replace(tmp, self.state_path)
        except OSError as e:  # the live loop goes on; the offsets just do not survive a restart
            log.warning("%s: cannot write the self-calibration state: %s", self.state_path, e)

    # -- before the estimator --------------------------------------------------------
    def _still(self, sp: float, ws: list[float], f: list[float], w: list[float], vd: list[float],
               xd: list[float]) -> bool:
        c = self.cfg
        if not (isfinite(sp) and abs(sp) < c.speed_max_mps):  # NaN: cannot tell, not still
            return False
        wmax = c.speed_max_mps / self._radius
        for x in ws:
            if isfinite(x) and abs(x) >= wmax:
                return False
        fn = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
        if not (abs(fn - G) < c.accel_tol_mps2 and abs(f[0]) < c.slope_max_mps2 and abs(f[1]) < c.slope_max_mps2):
            return False
        for x in w:
            if not abs(x) < c.gyro_max_radps:
                return False
        for x in vd:
            if not abs(x) < c.damper_rate_max_mps:
                return False
        return all(isfinite(x) for x in xd)

    def _accumulate(self, t: float, xd: list[float], f: list[float], xa: float, sp: float) -> None:
        a = self._acc
        dt = t - self._acc_t0  # type: ignore[operator]
        a[0] += 1.0
        a[1] += dt
        a[2] += dt * dt
        for i in range(4):
            a[3 + i] += xd[i]
            a[7 + i] += dt * xd[i]
        for i in range(3):
            a[11 + i] += f[i]
        a[14] += xa if isfinite(xa) else 0.0
        a[15] += 1.0 if isfinite(xa) else 0.0
        a[16] += sp

    def _window_done(self, t: float) -> Calibration | None:
        """At the end of an averaging window: the solve, or None (still creeping: start over)."""
        a = self._acc
        n = a[0]
        mt = a[1] / n
        stt = a[2] - n * mt * mt
        xm = [a[3 + i] / n for i in range(4)]
        span = t - self._acc_t0  # type: ignore[operator]
        if stt > 0:
            creep = max(abs((a[7 + i] - n * mt * xm[i]) / stt) * span for i in range(4))
            if creep > self.cfg.creep_max_mm * 1e-3:
                return None
        f = np.array([a[11 + i] / n for i in range(3)])
        xa = a[14] / a[15] if a[15] > 0 else 0.0
        return solve_offsets(self.lm, np.array(xm), f, xa, a[16] / n, self.cfg, t=t, samples=int(n))

    def _still_rows(self, win: SensorWindow) -> np.ndarray:
        """`_still` at every row, bool (N,): the same comparisons elementwise (IEEE-identical: same
        operations in the same order, sqrt correctly rounded; tests/test_calibration.py checks it
        against `_still` on every row)."""
        c = self.cfg
        sp, f, ws = win.speed, win.accel, win.wheel_speed
        fn = np.sqrt(f[:, 0] * f[:, 0] + f[:, 1] * f[:, 1] + f[:, 2] * f[:, 2])
        ok = np.isfinite(sp) & (np.abs(sp) < c.speed_max_mps)
        ok &= ~(np.isfinite(ws) & (np.abs(ws) >= c.speed_max_mps / self._radius)).any(1)
        ok &= (np.abs(fn - G) < c.accel_tol_mps2) & (np.abs(f[:, 0]) < c.slope_max_mps2) \
            & (np.abs(f[:, 1]) < c.slope_max_mps2)
        ok &= (np.abs(win.gyro) < c.gyro_max_radps).all(1)
        ok &= (np.abs(win.v_d) < c.damper_rate_max_mps).all(1)
        ok &= np.isfinite(win.x_d).all(1)
        return ok

    def _fill(self, out: tuple[np.ndarray, ...], t: np.ndarray, monotonic: bool, a: int, b: int) -> None:
        """Rows [a, b) under the present state (no solve among them): offsets, status, reports."""
        if a >= b:
            return
        off, sd, status, count, report, active = out
        ap = self.applied
        if ap.applied:
            off[a:b] = ap.offsets_m
            sd[a:b] = ap.sigma_m
            active[a:b] = True
        status[a:b] = int(self.current.status)
        count[a:b] = self.count
        if self.current.status == CalStatus.NONE:
            return
        period, nxt = self.cfg.report_period_s, self._next_report
        if monotonic:  # the first row at or after the due time, by bisection (one per report period)
            q = a + int(np.searchsorted(t[a:b], nxt, "left"))
            while q < b:
                report[q] = True
                nxt = float(t[q]) + period
                q += 1 + int(np.searchsorted(t[q + 1:b], nxt, "left"))
        else:
            for q in range(a, b):
                tq = float(t[q])
                if tq >= nxt:
                    report[q] = True
                    nxt = tq + period
        self._next_report = nxt

    def _still_row(self, win: SensorWindow, i: int, events: list[Calibration]) -> None:
        """One standstill row while no solve is done yet: average it, and solve at the window's end."""
        c = self.cfg
        t = float(win.t[i])
        if not t - self._still_since >= c.settle_s:  # type: ignore[operator]
            return
        if self._acc_t0 is None:
            self._acc_t0 = t
            self._acc = [0.0] * 20
        self._accumulate(t, win.x_d[i].tolist(), win.accel[i].tolist(), float(win.x_a[i]), float(win.speed[i]))
        if not t - self._acc_t0 >= c.hold_s - c.settle_s:
            return
        cal = self._window_done(t)
        if cal is None:
            self._acc_t0 = None  # settling: a fresh window from the next row
            return
        self._done = True
        self.solves += 1
        self.count = (self.count + 1) & 0xF
        events.append(cal)
        self._next_report = -math.inf
        if cal.status == CalStatus.ACTIVE:
            self.applied = cal
            self.current = cal
            self._save(cal)
            log.info("self-calibration at t=%.2f: damper zero offsets %s mm (sigma %s mm)", t,
                     " ".join(f"{x * 1e3:+.3f}" for x in cal.offsets_m),
                     " ".join(f"{x * 1e3:.3f}" for x in cal.sigma_m))
        else:
            self.current = replace(cal, offsets_m=self.applied.offsets_m, sigma_m=self.applied.sigma_m) \
                if self.applied.applied else cal
            log.info("self-calibration rejected at t=%.2f: %s", t, cal.reason)

    def process(self, win: SensorWindow) -> CalRows:
        """Offsets to apply at each row (detect standstill, solve once per standstill).

        A live window (N <= `ROW_LOOP_MAX`) goes row by row in plain floats; a
        long one over runs of rows (`_process_runs`): a run of moving rows, or of standstill rows
        before the settle time or after the solve, changes no state, so it is filled at once; only
        the averaging rows of a standstill go one by one (`_still_row`, shared). Both give the same
        rows (tests/test_calibration.py, row by row vs whole logs vs random chunks)."""
        c = self.cfg
        n = win.n
        off = np.zeros((n, 4))
        sd = np.full((n, 4), np.nan)
        status = np.zeros(n, np.int64)
        count = np.zeros(n, np.int64)
        report = np.zeros(n, bool)
        active = np.zeros(n, bool)
        events, self._pending_events = self._pending_events, []
        if not c.enabled or n == 0:
            return CalRows(off, sd, status, count, np.zeros(n, bool), np.full(n, np.nan), report, np.zeros(n, bool),
                           events)
        if n > self.ROW_LOOP_MAX:
            self._process_runs(win, (off, sd, status, count, report, active), events)
            return CalRows(off, sd, status, count, np.zeros(n, bool), np.full(n, np.nan), report, active, events)
        # live: row by row in plain floats
        t_l, xd_l, vd_l = win.t.tolist(), win.x_d.tolist(), win.v_d.tolist()
        f_l, w_l, sp_l, ws_l = win.accel.tolist(), win.gyro.tolist(), win.speed.tolist(), win.wheel_speed.tolist()
        for i in range(n):
            t = t_l[i]
            if self._still(sp_l[i], ws_l[i], f_l[i], w_l[i], vd_l[i], xd_l[i]):
                if self._still_since is None:
                    self._still_since = t
                    self._acc_t0 = None
                if not self._done:
                    self._still_row(win, i, events)
            else:
                self._still_since = None
                self._done = False
                self._acc_t0 = None
            ap = self.applied
            if ap.applied:
                off[i] = ap.offsets_m
                sd[i] = ap.sigma_m
                active[i] = True
            status[i] = int(self.current.status)
            count[i] = self.count
            if self.current.status != CalStatus.NONE and t >= self._next_report:
                report[i] = True
                self._next_report = t + c.report_period_s
        return CalRows(off, sd, status, count, np.zeros(n, bool), np.full(n, np.nan), report, active, events)

    def _process_runs(self, win: SensorWindow, out: tuple[np.ndarray, ...], events: list[Calibration]) -> None:
        """The same rule over runs of rows (a whole log): see `process`."""
        c = self.cfg
        n = win.n
        t = win.t
        monotonic = bool((t[1:] >= t[:-1]).all())
        still = self._still_rows(win)
        cuts = [0, *(np.flatnonzero(still[1:] != still[:-1]) + 1).tolist(), n]
        for a, b in itertools.pairwise(cuts):
            if not still[a]:
                self._still_since = None
                self._done = False
                self._acc_t0 = None
                self._fill(out, t, monotonic, a, b)
                continue
            if self._still_since is None:
                self._still_since = float(t[a])
                self._acc_t0 = None
            k = a
            if not self._done:  # rows before the settle time change nothing
                settled = np.flatnonzero(t[a:b] - self._still_since >= c.settle_s)
                k = a + int(settled[0]) if settled.size else b
                self._fill(out, t, monotonic, a, k)
                while k < b and not self._done:
                    self._still_row(win, k, events)
                    self._fill(out, t, monotonic, k, k + 1)
                    k += 1
            self._fill(out, t, monotonic, k, b)

    # -- after the estimator ---------------------------------------------------------
    def drift(self, win: SensorWindow, fz: np.ndarray, rows: CalRows) -> None:
        """Fill ``rows.drift`` / ``rows.drift_residual`` from the (corrected) physics Fz (N,4).

        Per row in plain floats for a live window (N <= `ROW_LOOP_MAX`), else `_drift_bulk`
        (the same rule over arrays; tests/test_calibration.py checks them equal row for row)."""
        n = win.n
        if not self.cfg.enabled or n == 0:
            return
        if n <= self.ROW_LOOP_MAX:
            self._drift_rows(win, fz, rows)
        else:
            self._drift_bulk(win, fz, rows)

    def _drift_rows(self, win: SensorWindow, fz: np.ndarray, rows: CalRows) -> None:
        c = self.cfg
        m, dfc = self._m, self._df_coef
        t_l, fz_s = win.t.tolist(), fz.sum(1).tolist()
        az_l, sp_l = win.accel[:, 2].tolist(), win.speed.tolist()
        out_d, out_r = rows.drift, rows.drift_residual
        offs = rows.offsets.tolist()
        for i in range(win.n):
            t, s, az, sp = t_l[i], fz_s[i], az_l[i], sp_l[i]
            if offs[i] != self._drift_offsets:  # new offsets: the filtered residual of the old ones is moot
                self._drift_offsets = offs[i]
                self._ema = None
                self._exceed_since = None
            if isfinite(s) and isfinite(az) and isfinite(sp):  # no speed, no downforce: not evaluated (held)
                df = dfc * sp * sp
                sig = math.hypot(c.drift_sigma_n, c.drift_cla_rel * df)
                lim = 10.0 * sig  # one wild row (a start-up sample, a glitch) moves the filter by a bounded step
                r = min(max(s - m * az - df, -lim), lim)
                if self._ema is None:
                    self._ema = r
                    self._ema_t0 = t
                else:
                    dt = min(max(t - self._ema_t, 0.0), c.drift_tau_s)
                    self._ema += (1.0 - math.exp(-dt / c.drift_tau_s)) * (r - self._ema)
                self._ema_t = t
                warm = t - self._ema_t0 >= 2.0 * c.drift_tau_s
                if warm and abs(self._ema) > c.drift_k * sig:
                    if self._exceed_since is None:
                        self._exceed_since = t
                else:
                    self._exceed_since = None
                out_r[i] = self._ema
            out_d[i] = self._exceed_since is not None and t - self._exceed_since >= c.drift_sustain_s

    def _drift_bulk(self, win: SensorWindow, fz: np.ndarray, rows: CalRows) -> None:
        """`_drift_rows` over arrays: the same float operations in the same order; math.hypot and
        math.exp (not numpy's, whose last bit may differ) per value; only the low-pass recursion
        itself is a Python loop over plain floats."""
        c = self.cfg
        n = win.n
        tau = c.drift_tau_s
        t, s, az, sp = win.t, fz.sum(1), win.accel[:, 2], win.speed
        offs = rows.offsets
        idx = np.arange(n)
        # offsets changed at this row (vs the row before, the first vs the last row of the previous call)
        chg = np.empty(n, bool)
        chg[0] = bool((offs[0] != np.asarray(self._drift_offsets, float)).any())
        chg[1:] = (offs[1:] != offs[:-1]).any(1)
        valid = np.isfinite(s) & np.isfinite(az) & np.isfinite(sp)
        vi = np.flatnonzero(valid)
        tv, sv, azv, spv = t[vi], s[vi], az[vi], sp[vi]
        df = self._df_coef * spv * spv
        q = c.drift_cla_rel * df
        fresh = np.ones(q.size, bool)  # the held speed repeats over rows: one hypot per new value
        fresh[1:] = q[1:] != q[:-1]
        sig = np.fromiter(map(functools.partial(math.hypot, c.drift_sigma_n), q[fresh].tolist()), float,
                          int(fresh.sum()))[np.cumsum(fresh) - 1]
        lim = 10.0 * sig
        r = np.minimum(np.maximum(sv - self._m * azv - df, -lim), lim)
        dt = np.minimum(np.maximum(tv - np.concatenate([[self._ema_t], tv[:-1]]), 0.0), tau)
        alpha = 1.0 - np.fromiter(map(math.exp, (-dt / tau).tolist()), float, vi.size)
        # the filter restarts at the first valid row at or after an offsets change
        nchg = np.cumsum(chg)
        restart = np.diff(np.concatenate([[0], nchg[vi]])) > 0
        if self._ema is None and vi.size:
            restart[0] = True
        ema = np.empty(vi.size)
        t0 = np.empty(vi.size)
        starts = [*np.flatnonzero(restart).tolist(), vi.size]
        if starts[0] > 0:  # the filter of the previous call goes on
            starts.insert(0, 0)
        for a, b in itertools.pairwise(starts):
            if restart[a]:
                e, e_t0 = float(r[a]), float(tv[a])
            else:
                e, e_t0 = self._ema, self._ema_t0
                e += float(alpha[a]) * (float(r[a]) - e)  # type: ignore[operator]
            seg = [e]
            put = seg.append
            for al, rr in zip(alpha[a + 1:b].tolist(), r[a + 1:b].tolist()):
                e += al * (rr - e)
                put(e)
            ema[a:b] = seg
            t0[a:b] = e_t0
        ex = (tv - t0 >= 2.0 * tau) & (np.abs(ema) > c.drift_k * sig)
        # exceed_since after each row: cleared at an offsets change and at a valid row not exceeding;
        # else the time of the first exceeding row since the last clear (or the carried one)
        clear = chg.copy()
        clear[vi[~ex]] = True
        setrow = np.zeros(n, bool)
        setrow[vi[ex]] = True
        last_clear = np.maximum.accumulate(np.where(clear, idx, -1))
        next_set = np.minimum.accumulate(np.where(setrow, idx, n)[::-1])[::-1]
        first = np.append(next_set, n)[np.maximum(last_clear, 0)]
        since = np.where(first <= idx, t[np.minimum(first, n - 1)], np.nan)
        carried = self._exceed_since
        if carried is not None:
            since = np.where((last_clear < 0), carried, since)
        rows.drift[:] = t - since >= c.drift_sustain_s
        rows.drift_residual[vi] = ema
        # the state the next call goes on from
        if vi.size:
            self._ema, self._ema_t, self._ema_t0 = float(ema[-1]), float(tv[-1]), float(t0[-1])
        if chg.any():
            self._drift_offsets = offs[int(np.flatnonzero(chg)[-1])].tolist()
            if not vi.size or nchg[-1] > nchg[vi[-1]]:  # a change after the last evaluated row
                self._ema = None
        ls = float(since[-1])
        self._exceed_since = None if math.isnan(ls) else ls


def estimate_calibrated(estimator: Any, cal: SelfCalibration | None, win: SensorWindow, validity: Any = None,
                        batch: int | None = None, noise: Any = None) -> tuple[Any, CalRows | None]:
    """The one call site for live and replay: correct x_d, estimate, drift check, bits 13/14; with
    ``noise`` (a `pot_noise.PotNoiseWatch`) sigma widened where the pots are noisier than calibrated (bit 12).

    ``batch`` None: `Estimator.estimate` (live, one row); else `estimate_batched` (replay)."""
    if cal is None or not cal.cfg.enabled:
        res = estimator.estimate(win, validity) if batch is None else estimator.estimate_batched(win, validity, batch)
        if noise is not None:
            noise.widen(res, win)
        return res, None
    rows = cal.process(win)
    cwin = apply_offsets(win, rows.offsets) if rows.active.any() else win
    res = estimator.estimate(cwin, validity) if batch is None else estimator.estimate_batched(cwin, validity, batch)
    cal.drift(win, res.physics_fz, rows)
    res.stale_bits = res.stale_bits | rows.bits()
    if noise is not None:
        noise.widen(res, win)
    cal.last = rows
    return res, rows


def offsets_frames(encoder: Any, rows: CalRows | None, timestamp: float | None = None) -> list[Any]:
    """[DamperZeroOffsets] when the last row says one is due (`SelfCalConfig.report_period_s`), else []."""
    if rows is None or not rows.n or not rows.report[-1]:
        return []
    sd = rows.sigma[-1]
    m = encoder.offsets(np.where(rows.active[-1], rows.offsets[-1], np.nan),
                        float(np.max(sd)) if np.isfinite(sd).all() else math.nan,
                        int(rows.status[-1]), int(rows.count[-1]), timestamp)
    return [] if m is None else [m]
