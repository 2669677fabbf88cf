"""Suspension linkage closure: (x_d, x_a) -> every hard point, batched.

The corner is a set of RSSR chains (paper Sec. III-B, "solved by rotation-sphere-sphere-
rotation models"): the LCA and UCA turn about their inboard axes, the upright is the rigid
body carried by the two ball joints and turned about the s3-s1 axis by the tie rod, and on a
pushrod car the rocker turns about its pivot axis. Joint angles are the unknowns:

    q = [theta_lca, theta_uca, psi_upright, (phi_rocker)]

and link lengths are the residuals (|s1-s3|, |s2-t|, |pushrod|, damper length = L0 - x_d).
Rotations are exact (Rodrigues), so every rigid length is preserved by construction and
the closure residuals go to ~1e-12 m by Newton. Batched over N states in numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .vehicle import CornerGeometry


class TravelError(ValueError):
    """A requested state lies outside the corner's travel, or the linkage cannot close there."""


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def rotate_about_axis(p: np.ndarray, a: np.ndarray, n: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Rotate points p (N,3) about the axis through a with unit direction n by theta (N,)."""
    v = p - a
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    return a + v * c + np.cross(n, v) * s + n * (v @ n)[:, None] * (1 - c)


def _skew(k: np.ndarray) -> np.ndarray:
    z = np.zeros(k.shape[0])
    return np.stack([np.stack([z, -k[:, 2], k[:, 1]], -1),
                     np.stack([k[:, 2], z, -k[:, 0]], -1),
                     np.stack([-k[:, 1], k[:, 0], z], -1)], 1)


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking unit vector a (3,) to unit vectors b (N,3): (N,3,3)."""
    v = np.cross(a, b)
    c = b @ a
    k = _skew(v)
    return np.eye(3) + k + (k @ k) / (1.0 + c)[:, None, None]


def _axis_rotation(n: np.ndarray, theta: np.ndarray) -> np.ndarray:
    k = _skew(n)
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    return np.eye(3) + s * k + (1 - c) * (k @ k)


@dataclass(frozen=True)
class CornerPose:
    """Every point the statics and the simulator need, (N,3) in the vehicle frame [m]."""

    s1: np.ndarray
    s2: np.ndarray
    s3: np.ndarray
    t: np.ndarray
    wheel_centre: np.ndarray
    contact: np.ndarray  # geometric contact point: lowest point of the loaded-radius circle
    spin_axis: np.ndarray  # unit, pointing outboard
    attach: np.ndarray  # pushrod outer point, or damper lower point when direct-acting
    pushrod_inner: np.ndarray  # rocker end of the pushrod (= attach when direct-acting)
    p1: np.ndarray  # damper end on the rocker / wishbone / upright
    upright_rotation: np.ndarray  # (N,3,3) upright rotation from the design pose (about s3)
    q: np.ndarray  # joint angles (N, n)


class CornerKinematics:
    """Closure of one corner. Front: inputs (x_d, x_a); rear: x_d with the toe link fixed."""

    def __init__(self, corner: CornerGeometry):
        self.c = corner
        p = corner.points
        self.u1, self.u2, self.l1, self.l2 = p["u1"], p["u2"], p["l1"], p["l2"]
        self.n_uca = _unit(self.u2 - self.u1)
        self.n_lca = _unit(self.l2 - self.l1)
        self.s1_0, self.s2_0, self.s3_0, self.t_0 = p["s1"], p["s2"], p["s3"], p["t"]
        self.wc_0 = p["wheel_centre"]
        self.e13_0 = _unit(self.s1_0 - self.s3_0)
        self.L13 = float(np.linalg.norm(self.s1_0 - self.s3_0))
        self.Ltie = float(np.linalg.norm(self.s2_0 - self.t_0))
        self.p2 = corner.damper_chassis
        self.pushrod = corner.actuation == "pushrod"
        rk = corner.rocker
        if self.pushrod:
            assert rk is not None
            self.r_a = rk.pivot_a
            self.n_rocker = _unit(rk.pivot_b - rk.pivot_a)
            self.pi_0 = rk.pushrod_inner
            self.p1_0 = rk.damper_point
            self.Lpush = float(np.linalg.norm(corner.attach_point - self.pi_0))
        else:
            self.p1_0 = corner.attach_point
        self.attach_0 = corner.attach_point
        self.Ld0 = float(np.linalg.norm(self.p1_0 - self.p2))
        self.spin_0 = np.array([0.0, corner.side, 0.0])
        self.n_q = 4 if self.pushrod else 3

    # -- forward pose from joint angles -------------------------------------------------
    def pose(self, q: np.ndarray, x_a: np.ndarray) -> CornerPose:
        n = q.shape[0]
        th_l, th_u, psi = q[:, 0], q[:, 1], q[:, 2]
        s3 = rotate_about_axis(np.broadcast_to(self.s3_0, (n, 3)), self.l1, self.n_lca, th_l)
        s1 = rotate_about_axis(np.broadcast_to(self.s1_0, (n, 3)), self.u1, self.n_uca, th_u)
        e13 = _unit(s1 - s3)
        R = _axis_rotation(e13, psi) @ _align(self.e13_0, e13)

        def on_upright(p0: np.ndarray) -> np.ndarray:
            return s3 + np.einsum("nij,j->ni", R, p0 - self.s3_0)

        s2 = on_upright(self.s2_0)
        wc = on_upright(self.wc_0)
        spin = np.einsum("nij,j->ni", R, self.spin_0)
        down = np.array([0.0, 0.0, -1.0])
        d = _unit(down - (spin @ down)[:, None] * spin)
        contact = wc + self.c.loaded_radius * d
        t = np.broadcast_to(self.t_0, (n, 3)).copy()
        if self.c.steered:
            t[:, 1] += x_a
        body = self.c.attach
        if body == "lca":
            attach = rotate_about_axis(np.broadcast_to(self.attach_0, (n, 3)), self.l1, self.n_lca, th_l)
        elif body == "uca":
            attach = rotate_about_axis(np.broadcast_to(self.attach_0, (n, 3)), self.u1, self.n_uca, th_u)
        else:
            attach = on_upright(self.attach_0)
        if self.pushrod:
            phi = q[:, 3]
            pi = rotate_about_axis(np.broadcast_to(self.pi_0, (n, 3)), self.r_a, self.n_rocker, phi)
            p1 = rotate_about_axis(np.broadcast_to(self.p1_0, (n, 3)), self.r_a, self.n_rocker, phi)
        else:
            pi = attach
            p1 = attach
        return CornerPose(s1, s2, s3, t, wc, contact, spin, attach, pi, p1, R, q)

    def residual(self, q: np.ndarray, x_d: np.ndarray, x_a: np.ndarray) -> np.ndarray:
        ps = self.pose(q, x_a)
        r = [np.linalg.norm(ps.s1 - ps.s3, axis=-1) - self.L13,
             np.linalg.norm(ps.s2 - ps.t, axis=-1) - self.Ltie]
        if self.pushrod:
            r.append(np.linalg.norm(ps.pushrod_inner - ps.attach, axis=-1) - self.Lpush)
        r.append(np.linalg.norm(ps.p1 - self.p2, axis=-1) - (self.Ld0 - x_d))
        return np.stack(r, -1)

    # -- Newton closure -----------------------------------------------------------------
    def _newton(self, q: np.ndarray, x_d: np.ndarray, x_a: np.ndarray, iters: int = 30,
                tol: float = 1e-13) -> tuple[np.ndarray, np.ndarray]:
        h = 1e-7
        for _ in range(iters):
            r = self.residual(q, x_d, x_a)
            if np.max(np.abs(r)) < tol:
                break
            J = np.empty(q.shape + (self.n_q,))
            for j in range(self.n_q):
                dq = np.zeros(self.n_q)
                dq[j] = h
                J[:, :, j] = (self.residual(q + dq, x_d, x_a) - self.residual(q - dq, x_d, x_a)) / (2 * h)
            try:
                step = np.linalg.solve(J, r[..., None])[..., 0]
            except np.linalg.LinAlgError:
                # A singular closure (e.g. a damper point on its wishbone's hinge axis): no
                # answer at all rather than a numpy error; the caller reports it as TravelError.
                step = np.full_like(q, np.nan)
            step = np.clip(step, -0.2, 0.2)  # rad: keep Newton on the assembly branch
            q = q - step
        return q, self.residual(q, x_d, x_a)

    def solve(self, x_d: np.ndarray, x_a: np.ndarray | None = None, q0: np.ndarray | None = None,
              check_travel: bool = True) -> CornerPose:
        """Pose at damper travel x_d [m] (compression +) and rack travel x_a [m] (+ left)."""
        x_d = np.atleast_1d(np.asarray(x_d, dtype=float))
        x_a = np.zeros_like(x_d) if x_a is None else np.broadcast_to(np.asarray(x_a, float), x_d.shape).copy()
        if not self.c.steered:
            x_a = np.zeros_like(x_d)
        if check_travel:
            bad = ~np.isfinite(x_d) | (x_d < self.c.travel_min - 1e-12) | (x_d > self.c.travel_max + 1e-12)
            if np.any(bad):
                i = int(np.flatnonzero(bad)[0])
                raise TravelError(
                    f"corner {self.c.name}: damper travel x_d = {x_d[i] * 1e3:.3f} mm is outside "
                    f"[{self.c.travel_min * 1e3:.1f}, {self.c.travel_max * 1e3:.1f}] mm")
            if not np.all(np.isfinite(x_a)):
                raise TravelError(f"corner {self.c.name}: rack travel x_a is not finite")
        if q0 is None:
            # Continuation from the design pose keeps Newton on the assembled branch.
            q = np.zeros((x_d.size, self.n_q))
            for frac in (0.25, 0.5, 0.75, 1.0):
                q, r = self._newton(q, frac * x_d, frac * x_a)
        else:
            q, r = self._newton(np.array(q0, dtype=float), x_d, x_a)
        err = np.max(np.abs(r), axis=-1)
        if np.any(~(err < 1e-9)):
            i = int(np.flatnonzero(~(err < 1e-9))[0])
            raise TravelError(
                f"corner {self.c.name}: linkage does not close at x_d = {x_d[i] * 1e3:.3f} mm, "
                f"x_a = {x_a[i] * 1e3:.3f} mm (residual {err[i]:.2e} m): a link cannot reach")
        return self.pose(q, x_a)

    # -- derived quantities -------------------------------------------------------------
    @staticmethod
    def camber(pose: CornerPose, side: float) -> np.ndarray:
        """ISO camber [rad], positive when the top of the wheel leans outboard."""
        a = pose.spin_axis
        return np.arctan2(-a[:, 2], side * a[:, 1])

    @staticmethod
    def steer_angle(pose: CornerPose, side: float) -> np.ndarray:
        """Road-wheel angle about +z [rad], positive to the left."""
        a = pose.spin_axis
        return np.arctan2(-side * a[:, 0], side * a[:, 1])

    def wheel_travel(self, pose: CornerPose) -> np.ndarray:
        """Wheel-centre rise relative to the chassis from design [m] (bump +)."""
        return pose.wheel_centre[:, 2] - self.wc_0[2]

    def carrier_angle(self, pose: CornerPose) -> np.ndarray:
        """Rotation of the body the anti-roll bar acts on (rocker, or the damper's wishbone)."""
        if self.pushrod:
            return pose.q[:, 3]
        return pose.q[:, 1] if self.c.attach == "uca" else pose.q[:, 0]

    def upright_point(self, pose: CornerPose, p_world: np.ndarray, pose_to: CornerPose) -> np.ndarray:
        """Where a material point of the upright at `pose` sits in `pose_to` (virtual displacements)."""
        body = np.einsum("nji,nj->ni", pose.upright_rotation, p_world - pose.s3)
        return pose_to.s3 + np.einsum("nij,nj->ni", pose_to.upright_rotation, body)
