"""Force elements: spring, damper, bump stop (damper axis) and a Magic Formula tyre.

Everything is numpy, batched and SI. Inputs broadcast against each other (any shape:
(N,), (N, 4), ...); outputs are float arrays of the broadcast shape (0-d for scalars).
No Python loops over samples, so the statics and the simulator can call these per step
on whole logs.

Damper-axis sign convention (paper Sec. III-B, notes/physics.md): x_d is the change of
damper length from design, **compression positive** [m]; v = dx_d/dt, compression
positive [m/s]; a force is positive when it resists compression, i.e. pushes the two
damper ends apart. With these signs the damper-axis force is F_p in Eq. (2).

Tyre sign convention (documented once here, used everywhere):
  * slip ratio  kappa = (omega * r_eff - vx) / max(|vx|, v_min): driving (wheel faster
    than the road) is kappa > 0 and gives Fx > 0 (forward).
  * slip angle  alpha = delta - atan2(vy, max(|vx|, v_min)), with (vx, vy) the velocity
    of the wheel centre in the vehicle frame (x forward, y left) and delta the road-wheel
    steer angle (positive = toe to the left). **Positive alpha gives positive Fy (+y,
    left)**: the lateral force opposes the sideways sliding of the contact patch, with
    no extra minus sign anywhere. A left turn has alpha > 0 at all four wheels.
  * Mz = -t * Fy with t > 0 the pneumatic trail (the lateral force acts behind the
    contact centre), so Mz opposes alpha: a self-aligning moment.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from .vehicle import SpringDamper, Tyre

V_MIN = 0.5  # m/s, speed floor in the slip definitions (standstill has no slip)
V_RR = 0.5  # m/s, tanh width that makes rolling resistance vanish smoothly at standstill
_EPS = 1e-12


def _f(x: ArrayLike) -> np.ndarray:
    return np.asarray(x, dtype=float)


# ----------------------------------------------------------------------------- damper axis


def spring_force(sd: SpringDamper, x_d: ArrayLike) -> np.ndarray:
    """Coil spring force preload + rate * x_d [N], clamped at 0.

    A coil spring sits loose between its perches and cannot pull: in full droop, below
    x_d = -preload / rate, it unseats and the force is 0 rather than negative.
    """
    return np.maximum(0.0, sd.spring_preload + sd.spring_rate * _f(x_d))


def _spring_rate(sd: SpringDamper, x_d: np.ndarray) -> np.ndarray:
    return np.where(sd.spring_preload + sd.spring_rate * x_d > 0.0, sd.spring_rate, 0.0)


def _table(vel: np.ndarray, force: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Piecewise-linear table lookup at s >= 0 with the last segment extended; (f, df/ds).

    One code path for interpolation and extrapolation: the segment index is clipped to
    the last segment, whose slope then carries on beyond the table (a damper keeps
    producing force past the highest dyno point, it does not saturate).
    """
    idx = np.clip(np.searchsorted(vel, s, side="right") - 1, 0, len(vel) - 2)
    slope = (force[idx + 1] - force[idx]) / (vel[idx + 1] - vel[idx])
    return force[idx] + slope * (s - vel[idx]), slope


def _damper(sd: SpringDamper, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = np.abs(v)
    fb, kb = _table(sd.bump_velocity, sd.bump_force, s)
    fr, kr = _table(sd.rebound_velocity, sd.rebound_force, s)
    bump = v >= 0.0
    # Rebound: F(v) = -f_r(-v), so dF/dv = f_r'(-v): the slope keeps its sign.
    return np.where(bump, fb, -fr), np.where(bump, kb, kr)


def damper_force(sd: SpringDamper, v: ArrayLike) -> np.ndarray:
    """Damper force [N] from the dyno tables: bump table for v >= 0, minus rebound for v < 0.

    Both tables start at (0 m/s, 0 N), so the force is continuous through v = 0 and has
    the sign of v (it always resists the motion); beyond the last table point the last
    segment's slope is extrapolated linearly.
    """
    return _damper(sd, _f(v))[0]


def bumpstop_force(sd: SpringDamper, x_d: ArrayLike) -> np.ndarray:
    """Bump-stop force [N]: 0 below the gap, rate*d + rate3*d^3 with d = x_d - gap above.

    The cubic term models the progressive foam/rubber; the force and its rate are both
    continuous at first contact (the rate jumps from 0 to `rate`).
    """
    d = np.maximum(0.0, _f(x_d) - sd.bumpstop_gap)
    return sd.bumpstop_rate * d + sd.bumpstop_rate3 * d**3


def _bumpstop_rate(sd: SpringDamper, x_d: np.ndarray) -> np.ndarray:
    d = x_d - sd.bumpstop_gap
    return np.where(d > 0.0, sd.bumpstop_rate + 3.0 * sd.bumpstop_rate3 * d**2, 0.0)


def damper_axis_force(sd: SpringDamper, x_d: ArrayLike, v: ArrayLike,
                      arb_equivalent: ArrayLike = 0.0) -> np.ndarray:
    """Total force on the damper axis [N] = spring + damper + bump stop + ARB equivalent.

    This is F_p of the statics (paper Eq. 2). The anti-roll bar acts on the rocker, not
    on the damper, so the caller converts its drop-link force into the equivalent force
    on the damper axis (same rocker moment) and passes it in, compression positive.
    """
    x, vv = _f(x_d), _f(v)
    return spring_force(sd, x) + _damper(sd, vv)[0] + bumpstop_force(sd, x) + _f(arb_equivalent)


def damper_axis_force_derivs(sd: SpringDamper, x_d: ArrayLike,
                             v: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Analytic (dF/dx_d [N/m], dF/dv [N s/m]) of `damper_axis_force` without the ARB term.

    For the simulator's implicit steps (Jacobian) and for tests. At kinks (table points,
    spring unseating, bump-stop contact) the right-hand (larger x_d / v) derivative is
    returned; at v = 0 that is the first bump segment's slope.
    """
    x, vv = np.broadcast_arrays(_f(x_d), _f(v))
    dfdx = _spring_rate(sd, x) + _bumpstop_rate(sd, x)
    dfdv = _damper(sd, vv)[1]
    return dfdx, dfdv


# ----------------------------------------------------------------------------- tyre: slips


def slip_ratio(omega: ArrayLike, r_eff: ArrayLike, vx: ArrayLike, v_min: float = V_MIN) -> np.ndarray:
    """Longitudinal slip kappa = (omega * r_eff - vx) / max(|vx|, v_min) [-].

    omega is the wheel spin rate [rad/s] (positive rolling forward), r_eff the effective
    rolling radius [m], vx the wheel-centre speed along the wheel heading [m/s]. The
    v_min floor keeps kappa finite at standstill (a spinning wheel at rest gives a large
    but bounded slip instead of a division by zero).
    """
    vx = _f(vx)
    return (_f(omega) * _f(r_eff) - vx) / np.maximum(np.abs(vx), v_min)


def slip_angle(delta: ArrayLike, vx: ArrayLike, vy: ArrayLike, v_min: float = V_MIN) -> np.ndarray:
    """Slip angle alpha = delta - atan2(vy, max(|vx|, v_min)) [rad]; positive alpha -> Fy > 0.

    delta: road-wheel steer angle (positive to the left), vx, vy: wheel-centre velocity in
    the vehicle frame (x forward, y left). For vx >= v_min this is exactly
    delta - atan2(vy, vx). |vx| makes the sign still oppose sideways sliding when rolling
    backwards, and the v_min floor stops alpha jumping to +-90 deg at standstill.
    """
    return _f(delta) - np.arctan2(_f(vy), np.maximum(np.abs(_f(vx)), v_min))


# ----------------------------------------------------------------------------- tyre: MF


def _mf(b: np.ndarray, c: float, d: np.ndarray, e: float, x: np.ndarray) -> np.ndarray:
    bx = b * x
    return d * np.sin(c * np.arctan(bx - e * (bx - np.arctan(bx))))


def _lifted(fz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mask of lifted wheels Fz <= 0, a load safe to divide by); lifted rows are zeroed later.

    A NaN load is not 'lifted': it stays NaN so bad data cannot pass for a wheel in the air.
    """
    lifted = fz <= 0.0
    return lifted, np.where(lifted, 1.0, fz)


def _long_coeffs(t: Tyre, fz: np.ndarray) -> tuple[np.ndarray, float, np.ndarray, float]:
    dfz = (fz - t.fz0) / t.fz0
    mu = np.maximum(t.pdx1 + t.pdx2 * dfz, _EPS)  # friction cannot go negative at huge loads
    d = mu * fz
    c = t.pcx1
    b = t.pkx1 / (c * mu)  # = Kx / (C D) with Kx = pkx1 Fz: Fz cancels, no 0/0 at Fz -> 0
    return b, c, d, min(t.pex1, 1.0)


def _lat_coeffs(t: Tyre, fz: np.ndarray) -> tuple[np.ndarray, float, np.ndarray, float]:
    dfz = (fz - t.fz0) / t.fz0
    mu = np.maximum(t.pdy1 + t.pdy2 * dfz, _EPS)
    d = mu * fz
    c = t.pcy1
    # By = Ky / (C Dy) with Ky = pky1 fz0 sin(2 atan(u)) = 2 pky1 Fz / (pky2 (1 + u^2)),
    # u = Fz / (pky2 fz0): Fz cancels, so B stays finite and exact as Fz -> 0.
    u = fz / (t.pky2 * t.fz0)
    b = 2.0 * t.pky1 / (t.pky2 * (1.0 + u * u) * c * mu)
    return b, c, d, min(t.pey1, 1.0)


def magic_formula(tyre: Tyre, kappa: ArrayLike, alpha: ArrayLike,
                  fz: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tyre forces (Fx, Fy [N], Mz [N m]) from slip ratio, slip angle [rad] and load [N].

    Pacejka 2002 subset (fields of `Tyre`), with dfz = (Fz - fz0) / fz0:
      Fx0 = Dx sin(Cx atan(Bx k - Ex (Bx k - atan(Bx k)))), Cx = pcx1,
            Dx = (pdx1 + pdx2 dfz) Fz, Bx = Fz pkx1 / (Cx Dx), Ex = min(pex1, 1)
      Fy0 = same shape in alpha, Cy = pcy1, Dy = (pdy1 + pdy2 dfz) Fz,
            By = Ky / (Cy Dy), Ky = pky1 fz0 sin(2 atan(Fz / (pky2 fz0))), Ey = min(pey1, 1)
    Combined slip by a simplified cosine weighting (no shift/curvature terms, no load
    dependence: enough to cut the other force when one slip is large):
      Fx = cos(atan(rbx1 alpha)) Fx0,  Fy = cos(atan(rby1 kappa)) Fy0.
    Aligning moment with a simplified pneumatic trail (grows ~ contact-patch length
    sqrt(Fz), collapses as the patch slides):
      Mz = -t Fy,  t = trail0 sqrt(Fz / fz0) cos(atan(qbz1 alpha)).
    Signs: see the module docstring (alpha > 0 -> Fy > 0, kappa > 0 -> Fx > 0). Fz <= 0
    (wheel lifted) gives exactly zero forces, never NaN.
    """
    k, a, fz_in = np.broadcast_arrays(_f(kappa), _f(alpha), _f(fz))
    lifted, fzs = _lifted(fz_in)
    bx, cx, dx, ex = _long_coeffs(tyre, fzs)
    by, cy, dy, ey = _lat_coeffs(tyre, fzs)
    fx = np.cos(np.arctan(tyre.rbx1 * a)) * _mf(bx, cx, dx, ex, k)
    fy = np.cos(np.arctan(tyre.rby1 * k)) * _mf(by, cy, dy, ey, a)
    trail = tyre.trail0 * np.sqrt(fzs / tyre.fz0) * np.cos(np.arctan(tyre.qbz1 * a))
    mz = -trail * fy
    return (np.where(lifted, 0.0, fx), np.where(lifted, 0.0, fy), np.where(lifted, 0.0, mz))


def lateral_force(tyre: Tyre, alpha: np.ndarray, fz: np.ndarray) -> np.ndarray:
    """Pure-slip Fy0(alpha, Fz) [N] alone: the live estimator's split weights (no Fx, no Mz)."""
    lifted, fzs = _lifted(fz)
    by, cy, dy, ey = _lat_coeffs(tyre, fzs)
    return np.where(lifted, 0.0, _mf(by, cy, dy, ey, alpha))


def axle_lateral_weights(tyre: Tyre, fy_axle: np.ndarray, fz: np.ndarray, alpha_peak: float) -> np.ndarray:
    """Fy0(alpha_ref, Fz_i) for the two wheels of each axle, at the axle's reference slip.

    alpha_ref = Fy_axle / sum_i Ky(Fz_i), clipped to the peak slip: the linearised slip both
    wheels of an axle share. fy_axle (N,2), fz (N,2,2) > 0. The same formulas as
    `lateral_stiffness` and `lateral_force` (sin 2 atan u = 2u / (1 + u^2)), fused into a
    few numpy calls because the live loop evaluates this twice per trigger.
    """
    u = fz * (1.0 / (tyre.pky2 * tyre.fz0))
    inv = 1.0 / (1.0 + u * u)
    ky = (2.0 * tyre.pky1 * tyre.fz0) * (u * inv)
    alpha = np.minimum(np.maximum(fy_axle / np.maximum(ky.sum(-1), 1.0), -alpha_peak), alpha_peak)
    mu = np.maximum(tyre.pdy1 + tyre.pdy2 * (fz * (1.0 / tyre.fz0) - 1.0), _EPS)
    c, e = tyre.pcy1, min(tyre.pey1, 1.0)
    bx = ((2.0 * tyre.pky1 / (tyre.pky2 * c)) * inv / mu) * alpha[..., None]
    return mu * fz * np.sin(c * np.arctan(bx - e * (bx - np.arctan(bx))))


def lateral_stiffness(tyre: Tyre, fz: ArrayLike) -> np.ndarray:
    """Cornering stiffness Ky = dFy/dalpha at alpha = 0, kappa = 0 [N/rad]; 0 when lifted.

    Ky = pky1 fz0 sin(2 atan(Fz / (pky2 fz0))): rises with load and saturates, peaking
    at Fz = pky2 fz0 (that is why a heavily loaded axle loses grip balance).
    """
    fz = _f(fz)
    ky = tyre.pky1 * tyre.fz0 * np.sin(2.0 * np.arctan(fz / (tyre.pky2 * tyre.fz0)))
    return np.where(fz <= 0.0, 0.0, ky)


def longitudinal_stiffness(tyre: Tyre, fz: ArrayLike) -> np.ndarray:
    """Slip stiffness Kx = dFx/dkappa at kappa = 0, alpha = 0 [N per unit slip] = pkx1 Fz."""
    return tyre.pkx1 * np.maximum(_f(fz), 0.0)


def _peak(b: np.ndarray, c: float, d: np.ndarray, e: float) -> tuple[np.ndarray, np.ndarray]:
    """Slip at the MF peak and the peak force, batched.

    For C > 1 and E <= 1 the curve reaches exactly D where C atan(phi) = pi/2, i.e.
    phi(x) = x - E (x - atan x) = tan(pi / (2C)) with x = B * slip. phi is increasing
    (phi' = 1 - E + E/(1+x^2) > 0), convex for E < 0 and concave for E > 0, and the E = 0
    root x0 = tan(pi/(2C)) lies on the side from which Newton converges monotonically.
    Where no peak exists (C <= 1: monotone curve, or E = 1 with an unreachable target)
    the slip is inf and the force is the asymptote D sin(C * limit angle).
    """
    b, d = np.broadcast_arrays(b, d)
    if c <= 1.0:
        return np.full(b.shape, np.inf), d * np.sin(c * np.pi / 2.0)
    target = np.tan(np.pi / (2.0 * c))
    if e >= 1.0 and target >= np.pi / 2.0:
        return np.full(b.shape, np.inf), d * np.sin(c * np.arctan(np.pi / 2.0))
    x = target
    for _ in range(60):
        phi = x - e * (x - np.arctan(x))
        dphi = 1.0 - e + e / (1.0 + x * x)
        x = x - (phi - target) / dphi
    return np.full(b.shape, x) / np.maximum(b, _EPS), d.copy()


def peak_lateral(tyre: Tyre, fz: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """(alpha at peak Fy [rad], peak Fy [N]) of the pure-slip lateral curve at load fz.

    Solved exactly (Newton on the MF argument, see `_peak`), not the approximation
    tan(pi/(2C))/B that ignores E; the tests check it against a dense grid. Lifted wheels
    give (inf, 0).
    """
    fz_in = _f(fz)
    lifted, fzs = _lifted(fz_in)
    b, c, d, e = _lat_coeffs(tyre, fzs)
    a_pk, f_pk = _peak(b, c, d, e)
    return np.where(lifted, np.inf, a_pk), np.where(lifted, 0.0, f_pk)


def peak_longitudinal(tyre: Tyre, fz: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """(kappa at peak Fx [-], peak Fx [N]) of the pure-slip longitudinal curve; see peak_lateral."""
    fz_in = _f(fz)
    lifted, fzs = _lifted(fz_in)
    b, c, d, e = _long_coeffs(tyre, fzs)
    k_pk, f_pk = _peak(b, c, d, e)
    return np.where(lifted, np.inf, k_pk), np.where(lifted, 0.0, f_pk)


def rolling_resistance_force(tyre: Tyre, fz: ArrayLike, vx: ArrayLike) -> np.ndarray:
    """Rolling-resistance force along x [N] = -c_rr Fz tanh(vx / 0.5 m/s).

    Opposes the motion; the tanh replaces sign(vx) so the force fades to 0 at standstill
    instead of chattering in the simulator. Lifted wheels (Fz <= 0) give 0.
    """
    return -tyre.rolling_resistance * np.maximum(_f(fz), 0.0) * np.tanh(_f(vx) / V_RR)


# ----------------------------------------------------------------------------- four corners at once


class AxisForceModel:
    """`damper_axis_force` for the four corners at once (N,4), for the 1 kHz loop.

    Same curves as the per-axle functions above, rewritten so four different tables cost a
    fixed handful of numpy calls: a piecewise-linear table with the last slope extended is
    f(s) = k_0 s + sum_j (k_j - k_{j-1}) max(0, s - s_j) (a sum of hinges), evaluated on a
    padded (4, K) knot array. Tests hold it equal to `damper_axis_force`.
    """

    def __init__(self, corner_springs: list[SpringDamper]):
        def hinges(vel: np.ndarray, force: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            slope = np.diff(force) / np.diff(vel)
            return vel[:-1], np.diff(np.concatenate([[0.0], slope]))

        sets = [[hinges(sd.bump_velocity, sd.bump_force), hinges(sd.rebound_velocity, sd.rebound_force)]
                for sd in corner_springs]
        k = max(len(h[0]) for pair in sets for h in pair)

        def pad(i: int, part: int) -> np.ndarray:
            out = np.zeros((len(sets), k))
            for c, pair in enumerate(sets):
                vals = pair[i][part]
                out[c, :len(vals)] = vals
            return out

        self.bump_knot, self.bump_dk = pad(0, 0), pad(0, 1)
        self.reb_knot, self.reb_dk = pad(1, 0), pad(1, 1)
        self.preload = np.array([sd.spring_preload for sd in corner_springs])
        self.rate = np.array([sd.spring_rate for sd in corner_springs])
        self.gap = np.array([sd.bumpstop_gap for sd in corner_springs])
        self.bs_rate = np.array([sd.bumpstop_rate for sd in corner_springs])
        self.bs_rate3 = np.array([sd.bumpstop_rate3 for sd in corner_springs])

    def parts(self, x_d: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(spring, damper, bump stop) forces (N,4): the simulator lags the damper part alone."""
        s = np.abs(v)[..., None]
        fb = (np.maximum(s - self.bump_knot, 0.0) * self.bump_dk).sum(-1)
        fr = (np.maximum(s - self.reb_knot, 0.0) * self.reb_dk).sum(-1)
        damper = np.where(v >= 0.0, fb, -fr)
        d = np.maximum(x_d - self.gap, 0.0)
        return np.maximum(self.preload + self.rate * x_d, 0.0), damper, d * (self.bs_rate + self.bs_rate3 * d * d)

    def damper_slope(self, v: np.ndarray) -> np.ndarray:
        """dF_damper/dv (N,4) [N s/m] at v: the slope of the segment v lies on (what turns rate noise into force)."""
        s = np.abs(v)[..., None]
        kb = ((s >= self.bump_knot) * self.bump_dk).sum(-1)
        kr = ((s >= self.reb_knot) * self.reb_dk).sum(-1)
        return np.where(v >= 0.0, kb, kr)

    def __call__(self, x_d: np.ndarray, v: np.ndarray) -> np.ndarray:
        spring, damper, bumpstop = self.parts(x_d, v)
        return spring + damper + bumpstop
