"""Vehicle description: `models/<vehicle>/vehicle.toml` -> frozen dataclasses in SI.

The TOML speaks in the units its key names say (`_mm`, `_deg`, `_kg`, ...); everything
that leaves this module is SI (m, N, s, rad). Errors name the file, the key and what was
expected, because a race engineer editing hard points at the track has no debugger.
The schema is documented in docs/vehicle_toml.md.
"""

from __future__ import annotations

import hashlib
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

CORNERS = ("fl", "fr", "rl", "rr")
G = 9.80665

# Hard points every corner needs (paper Sec. III-B): wishbones, upright, steering/toe link.
LINKAGE_POINTS = ("u1", "u2", "l1", "l2", "s1", "s2", "s3", "t", "wheel_centre")
ATTACH_BODIES = ("lca", "uca", "upright")


class VehicleConfigError(ValueError):
    """A vehicle file is wrong; the message names file, key and the expected value."""


# Plausible range of every physical key, in the key's own unit (docs/vehicle_toml.md "Plausible
# ranges" is this table). Wide enough for a Formula Student car up to a van; narrow enough that a
# value in the wrong unit (N/m in an N/mm key, m in an mm key) is refused. Keys of the `axle` tables
# apply to [front], [rear] and [<axle>.right]; a vector key bounds each component.
PLAUSIBLE_RANGES: dict[str, tuple[float, float]] = {
    "mass.total_mass_kg": (50.0, 5000.0),
    "mass.cg_mm": (-6000.0, 6000.0),
    "mass.wheelbase_mm": (800.0, 5000.0),
    "mass.sprung_inertia_kgm2": (1.0, 20000.0),
    "aero.cla_m2": (0.0, 10.0),
    "aero.cda_m2": (0.0, 5.0),
    "aero.cop_x_mm": (-6000.0, 2000.0),
    "aero.cop_z_mm": (0.0, 3000.0),
    "aero.air_density_kg_m3": (0.5, 1.5),
    "aero.cla_pitch_sensitivity_per_deg": (-1.0, 1.0),
    "drivetrain.brake_bias_front": (0.0, 1.0),
    "steering.rack_mm_per_deg": (0.01, 2.0),
    "steering.rack_travel_mm": (1.0, 200.0),
    "tyre.fz0_n": (100.0, 20000.0),
    "tyre.pcx1": (0.5, 3.0),
    "tyre.pdx1": (0.1, 4.0),
    "tyre.pdx2": (-1.0, 1.0),
    "tyre.pkx1": (1.0, 100.0),
    "tyre.pex1": (-10.0, 1.0),
    "tyre.pcy1": (0.5, 3.0),
    "tyre.pdy1": (0.1, 4.0),
    "tyre.pdy2": (-1.0, 1.0),
    "tyre.pky1": (1.0, 100.0),
    "tyre.pky2": (0.1, 10.0),
    "tyre.pey1": (-10.0, 1.0),
    "tyre.rbx1": (0.0, 100.0),
    "tyre.rby1": (0.0, 100.0),
    "tyre.trail0_mm": (0.0, 100.0),
    "tyre.qbz1": (0.0, 50.0),
    "tyre.vertical_stiffness_n_per_mm": (20.0, 2000.0),
    "tyre.vertical_damping_n_s_per_m": (0.0, 20000.0),
    "tyre.rolling_resistance": (0.0, 0.1),
    "axle.tyre_loaded_radius_mm": (100.0, 700.0),
    "axle.hardpoints_mm": (-6000.0, 6000.0),
    "axle.actuation": (-6000.0, 6000.0),
    "axle.travel.damper_min_mm": (-300.0, 300.0),  # sign: the min < 0 < max check below
    "axle.travel.damper_max_mm": (-300.0, 300.0),
    "axle.spring.rate_n_per_mm": (1.0, 1000.0),
    "axle.spring.preload_n": (0.0, 50000.0),
    "axle.damper.bump_velocity_mm_s": (0.0, 20000.0),
    "axle.damper.bump_force_n": (0.0, 100000.0),
    "axle.damper.rebound_velocity_mm_s": (0.0, 20000.0),
    "axle.damper.rebound_force_n": (0.0, 100000.0),
    "axle.bumpstop.gap_mm": (0.0, 300.0),
    "axle.bumpstop.rate_n_per_mm": (0.0, 20000.0),
    "axle.bumpstop.rate3_n_per_mm3": (0.0, 1000.0),
    "axle.arb.rate_nm_per_deg": (0.0, 5000.0),
    "axle.unsprung.mass_kg": (1.0, 300.0),
    "axle.unsprung.inertia_kgm2": (0.001, 100.0),
}


def _schema_key(dotted: str) -> str:
    """'front.right.spring.rate_n_per_mm' -> 'axle.spring.rate_n_per_mm' (the PLAUSIBLE_RANGES key)."""
    parts = dotted.split(".")
    if parts[0] in ("front", "rear"):
        parts = ["axle"] + parts[2 if len(parts) > 1 and parts[1] == "right" else 1:]
    return ".".join(parts)


def _plausible(dotted: str) -> tuple[float, float] | None:
    k = _schema_key(dotted)
    if k in PLAUSIBLE_RANGES:
        return PLAUSIBLE_RANGES[k]
    table = k.rsplit(".", 1)[0]  # whole-table ranges: every point of hardpoints_mm / actuation
    return PLAUSIBLE_RANGES.get(table)


@dataclass(frozen=True)
class Rocker:
    """Bell-crank on the chassis: pushrod/pullrod in, damper (and ARB) out."""

    pivot_a: np.ndarray  # two points on the rocker's revolute axis [m]
    pivot_b: np.ndarray
    pushrod_inner: np.ndarray  # pushrod end on the rocker [m]
    damper_point: np.ndarray  # damper end on the rocker (= p1) [m]


@dataclass(frozen=True)
class CornerGeometry:
    """Hard points of one corner in the vehicle frame at design ride height [m]."""

    name: str
    points: dict[str, np.ndarray]  # u1 u2 l1 l2 s1 s2 s3 t wheel_centre
    damper_chassis: np.ndarray  # p2: damper end on the chassis
    actuation: str  # "pushrod" (via rocker) or "direct"
    attach: str  # body the pushrod (or direct damper) acts on: lca | uca | upright
    attach_point: np.ndarray  # pushrod outer point, or damper lower point p1 when direct
    rocker: Rocker | None
    loaded_radius: float
    steered: bool
    travel_min: float  # damper travel limits x_d [m], compression positive
    travel_max: float

    @property
    def side(self) -> float:
        return 1.0 if self.name[1] == "l" else -1.0


@dataclass(frozen=True)
class SpringDamper:
    """Force elements on the damper axis (compression positive)."""

    spring_rate: float  # N/m
    spring_preload: float  # N, spring force at x_d = 0
    bump_velocity: np.ndarray  # m/s, ascending, starts at 0
    bump_force: np.ndarray  # N, >= 0
    rebound_velocity: np.ndarray  # m/s (magnitudes), ascending, starts at 0
    rebound_force: np.ndarray  # N (magnitudes)
    bumpstop_gap: float  # x_d at first contact [m]
    bumpstop_rate: float  # N/m, linear part
    bumpstop_rate3: float  # N/m^3, progressive part
    arb_rate: float  # N*m/rad on the carrier body (rocker or wishbone), per rad of L-R difference


@dataclass(frozen=True)
class Axle:
    name: str  # front | rear
    left: CornerGeometry
    right: CornerGeometry
    springs: SpringDamper
    unsprung_mass: float  # kg per corner
    unsprung_inertia: np.ndarray  # kg m^2 (Ixx, Iyy, Izz) per corner
    driven: bool
    drive_inboard: bool  # driveshaft from a chassis-mounted diff/motor: torque not reacted by the upright
    brakes_outboard: bool  # caliper on the upright: brake torque reacted by the upright

    @property
    def track(self) -> float:
        return float(self.left.points["wheel_centre"][1] - self.right.points["wheel_centre"][1])


@dataclass(frozen=True)
class Tyre:
    """Magic Formula coefficients (Pacejka 2002 subset) and vertical properties."""

    fz0: float  # N, nominal load
    pcx1: float
    pdx1: float
    pdx2: float
    pkx1: float
    pex1: float
    pcy1: float
    pdy1: float
    pdy2: float
    pky1: float
    pky2: float
    pey1: float
    rbx1: float  # combined slip weighting
    rby1: float
    trail0: float  # m, pneumatic trail at zero slip and nominal load
    qbz1: float  # trail decay with slip angle
    vertical_stiffness: float  # N/m
    vertical_damping: float  # N s/m
    rolling_resistance: float  # -, Fx_rr = -c_rr * Fz


@dataclass(frozen=True)
class Aero:
    cla: float  # m^2, downforce coefficient * area
    cda: float  # m^2
    cop_x: float  # m, centre of pressure x in the vehicle frame
    cop_z: float  # m, drag line of action height
    air_density: float  # kg/m^3
    cla_pitch_sensitivity: float  # 1/rad, relative change of ClA per rad nose-down pitch (sim only)


@dataclass(frozen=True)
class Vehicle:
    name: str
    path: Path
    file_hash: str  # sha256 of the file bytes, stamps lookup tables and models
    total_mass: float  # kg incl. driver and unsprung
    cg: np.ndarray  # m, total CG in the vehicle frame
    sprung_inertia: np.ndarray  # kg m^2 (Ixx, Iyy, Izz) about the sprung CG
    front: Axle
    rear: Axle
    tyre: Tyre
    aero: Aero
    rack_per_steer: float  # m of rack per rad of steering wheel
    rack_travel: float  # m, rack travel each way from centre (lookup-table range)
    brake_bias_front: float  # share of braking force on the front axle
    kind: str  # "fs" | "passenger"
    extras: dict[str, Any] = field(default_factory=dict)  # optional tables for tools (sim, channels)

    @property
    def axles(self) -> tuple[Axle, Axle]:
        return (self.front, self.rear)

    @property
    def corners(self) -> tuple[CornerGeometry, ...]:
        return (self.front.left, self.front.right, self.rear.left, self.rear.right)

    @property
    def wheelbase(self) -> float:
        return float(self.front.left.points["wheel_centre"][0] - self.rear.left.points["wheel_centre"][0])

    @property
    def unsprung_masses(self) -> np.ndarray:
        return np.array([self.front.unsprung_mass] * 2 + [self.rear.unsprung_mass] * 2)

    @property
    def sprung_mass(self) -> float:
        return self.total_mass - float(self.unsprung_masses.sum())

    def axle_of(self, corner: str) -> Axle:
        return self.front if corner[0] == "f" else self.rear


# ----------------------------------------------------------------------------- parsing


class _Reader:
    """Typed access to a TOML table that reports file + dotted key on every error."""

    def __init__(self, path: Path, data: dict[str, Any], prefix: str = ""):
        self.path, self.data, self.prefix = path, data, prefix

    def key(self, k: str) -> str:
        return f"{self.prefix}{k}"

    def fail(self, k: str, expected: str, got: Any = None) -> VehicleConfigError:
        got_s = "" if got is None else f", got {got!r}"
        return VehicleConfigError(f"{self.path}: key '{self.key(k)}': expected {expected}{got_s}")

    def has(self, k: str) -> bool:
        return k in self.data

    def table(self, k: str, required: bool = True) -> _Reader | None:
        if k not in self.data:
            if required:
                raise self.fail(k, "a table [...]", "nothing (missing)")
            return None
        v = self.data[k]
        if not isinstance(v, dict):
            raise self.fail(k, "a table [...]", v)
        return _Reader(self.path, v, f"{self.prefix}{k}.")

    def _check_plausible(self, k: str, values: list[float], unit: str) -> None:
        """Every value inside PLAUSIBLE_RANGES for its key (a wrong unit is caught here)."""
        rng = _plausible(self.key(k))
        if rng is None:
            return
        lo, hi = rng
        bad = [x for x in values if not lo <= x <= hi]
        if bad:
            what = "a number" if len(values) == 1 else "values"
            got = values[0] if len(values) == 1 else values
            raise self.fail(k, f"{what} in the plausible range [{lo:g}, {hi:g}]{' ' + unit if unit else ''}"
                            " (a value in another unit?)", got)

    def number(self, k: str, default: float | None = None, lo: float | None = None,
               hi: float | None = None, unit: str = "") -> float:
        if k not in self.data:
            if default is None:
                raise self.fail(k, f"a number{' in ' + unit if unit else ''}", "nothing (missing)")
            return float(default)
        v = self.data[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.fail(k, f"a finite number{' in ' + unit if unit else ''}", v)
        if lo is not None and v < lo or hi is not None and v > hi:
            rng = f">= {lo}" if hi is None else f"<= {hi}" if lo is None else f"in [{lo}, {hi}]"
            raise self.fail(k, f"a number {rng}{' ' + unit if unit else ''}", v)
        self._check_plausible(k, [float(v)], unit)
        return float(v)

    def vector(self, k: str, n: int = 3, unit: str = "mm") -> np.ndarray:
        if k not in self.data:
            raise self.fail(k, f"{n} numbers in {unit}", "nothing (missing)")
        v = self.data[k]
        ok = isinstance(v, list) and len(v) == n and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)
        if not ok:
            raise self.fail(k, f"a list of {n} finite numbers in {unit}", v)
        self._check_plausible(k, [float(x) for x in v], unit)
        return np.array(v, dtype=float)

    def table_of(self, k: str, unit: str, min_len: int = 2) -> np.ndarray:
        if k not in self.data:
            raise self.fail(k, f"a list of numbers in {unit}", "nothing (missing)")
        v = self.data[k]
        ok = isinstance(v, list) and len(v) >= min_len and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)
        if not ok:
            raise self.fail(k, f"a list of at least {min_len} finite numbers in {unit}", v)
        self._check_plausible(k, [float(x) for x in v], unit)
        return np.array(v, dtype=float)

    def string(self, k: str, choices: tuple[str, ...], default: str | None = None) -> str:
        v = self.data.get(k, default)
        if v not in choices:
            raise self.fail(k, f"one of {', '.join(repr(c) for c in choices)}", v)
        return str(v)

    def boolean(self, k: str, default: bool | None = None) -> bool:
        v = self.data.get(k, default)
        if not isinstance(v, bool):
            raise self.fail(k, "true or false", v)
        return v


_MM = 1e-3


def _mirror(p: np.ndarray) -> np.ndarray:
    return p * np.array([1.0, -1.0, 1.0])


def _corner(r: _Reader, axle: str, side: str, steered: bool, left: CornerGeometry | None) -> CornerGeometry:
    name = axle[0] + side[0]
    hp = r.table("hardpoints_mm")
    act = r.table("actuation")
    if left is None:
        pts = {k: hp.vector(k) * _MM for k in LINKAGE_POINTS}
    else:
        pts = {k: _mirror(v) for k, v in left.points.items()}
    kind = act.string("type", ("pushrod", "direct"))
    attach = act.string("attach", ATTACH_BODIES)
    if left is None:
        chassis = act.vector("damper_chassis_mm") * _MM
        attach_pt = act.vector("pushrod_outer_mm" if kind == "pushrod" else "damper_lower_mm") * _MM
        rocker = None
        if kind == "pushrod":
            rocker = Rocker(act.vector("rocker_pivot_a_mm") * _MM, act.vector("rocker_pivot_b_mm") * _MM,
                            act.vector("pushrod_inner_mm") * _MM, act.vector("rocker_damper_mm") * _MM)
    else:
        chassis = _mirror(left.damper_chassis)
        attach_pt = _mirror(left.attach_point)
        rocker = None if left.rocker is None else Rocker(*(_mirror(getattr(left.rocker, f)) for f in (
            "pivot_a", "pivot_b", "pushrod_inner", "damper_point")))
    tr = r.table("travel")
    lo, hi = tr.number("damper_min_mm", unit="mm") * _MM, tr.number("damper_max_mm", unit="mm") * _MM
    if not lo < 0.0 < hi:
        raise tr.fail("damper_min_mm", "damper_min_mm < 0 < damper_max_mm (design position inside travel)",
                      (lo / _MM, hi / _MM))
    rad = r.number("tyre_loaded_radius_mm", lo=50, hi=1000, unit="mm") * _MM
    cg = CornerGeometry(name, pts, chassis, kind, attach, attach_pt, rocker, rad, steered, lo, hi)
    _check_geometry(r, cg)
    return cg


def _check_geometry(r: _Reader, c: CornerGeometry) -> None:
    """Reject geometry that cannot work: coincident pivots, collinear axes, degenerate links."""
    p = c.points
    tol = 1e-3  # 1 mm

    def far(a: str, b: str, pa: np.ndarray, pb: np.ndarray) -> None:
        if np.linalg.norm(pa - pb) < tol:
            raise r.fail(f"hardpoints_mm.{a}", f"a point at least 1 mm away from '{b}' (coincident pivots)",
                         np.round(pa / _MM, 3).tolist())

    far("u1", "u2", p["u1"], p["u2"])
    far("l1", "l2", p["l1"], p["l2"])
    far("s1", "s3", p["s1"], p["s3"])
    far("t", "s2", p["t"], p["s2"])
    for arm, a, b, s in (("UCA", "u1", "u2", "s1"), ("LCA", "l1", "l2", "s3")):
        axis = p[b] - p[a]
        lever = np.cross(axis / np.linalg.norm(axis), p[s] - p[a])
        if np.linalg.norm(lever) < 5e-3:
            raise r.fail(f"hardpoints_mm.{s}", f"the {arm} ball joint at least 5 mm off the {a}-{b} axis "
                         "(collinear pivot points)", np.round(p[s] / _MM, 3).tolist())
    # s2 must be off the s1-s3 (steering) axis, or the tie rod cannot hold the upright.
    ax = p["s1"] - p["s3"]
    if np.linalg.norm(np.cross(ax / np.linalg.norm(ax), p["s2"] - p["s3"])) < 5e-3:
        raise r.fail("hardpoints_mm.s2", "a point at least 5 mm off the s1-s3 axis (collinear)",
                     np.round(p["s2"] / _MM, 3).tolist())
    if c.rocker is not None:
        rk = c.rocker
        if np.linalg.norm(rk.pivot_b - rk.pivot_a) < tol:
            raise r.fail("actuation.rocker_pivot_b_mm", "a point at least 1 mm from rocker_pivot_a_mm",
                         np.round(rk.pivot_b / _MM, 3).tolist())
    if p["wheel_centre"][2] <= 0:
        raise r.fail("hardpoints_mm.wheel_centre", "a point above the ground (z > 0)",
                     np.round(p["wheel_centre"] / _MM, 3).tolist())


def _springs(r: _Reader) -> SpringDamper:
    s, d, b = r.table("spring"), r.table("damper"), r.table("bumpstop")
    arb = r.table("arb", required=False)
    bv, bf = d.table_of("bump_velocity_mm_s", "mm/s") * _MM, d.table_of("bump_force_n", "N")
    rv, rf = d.table_of("rebound_velocity_mm_s", "mm/s") * _MM, d.table_of("rebound_force_n", "N")
    for vk, fk, v, f in (("bump_velocity_mm_s", "bump_force_n", bv, bf),
                         ("rebound_velocity_mm_s", "rebound_force_n", rv, rf)):
        if len(v) != len(f):
            raise d.fail(fk, f"as many entries as '{vk}' ({len(v)})", len(f))
        if v[0] != 0.0 or np.any(np.diff(v) <= 0):
            raise d.fail(vk, "strictly ascending velocities starting at 0", list(v / _MM))
        if np.any(f < 0) or f[0] != 0.0:
            raise d.fail(fk, "force magnitudes >= 0 starting at 0 N", list(f))
    return SpringDamper(
        spring_rate=s.number("rate_n_per_mm", lo=0.1, unit="N/mm") / _MM,
        spring_preload=s.number("preload_n", lo=0, unit="N"),
        bump_velocity=bv, bump_force=bf, rebound_velocity=rv, rebound_force=rf,
        bumpstop_gap=b.number("gap_mm", lo=0, unit="mm") * _MM,
        bumpstop_rate=b.number("rate_n_per_mm", lo=0, unit="N/mm") / _MM,
        bumpstop_rate3=b.number("rate3_n_per_mm3", default=0.0, lo=0, unit="N/mm^3") / _MM**3,
        arb_rate=0.0 if arb is None else arb.number("rate_nm_per_deg", lo=0, unit="N*m/deg") * 180 / math.pi,
    )


def _axle(r: _Reader, name: str, drive: str) -> Axle:
    a = r.table(name)
    steered = a.boolean("steered", default=(name == "front"))
    left = _corner(a, name, "left", steered, None)
    rt = a.table("right", required=False)
    right = _corner(rt, name, "right", steered, None) if rt is not None else _corner(a, name, "right", steered, left)
    if left.points["wheel_centre"][1] <= 0:
        raise a.fail("hardpoints_mm.wheel_centre", "the left side (y > 0)", (left.points["wheel_centre"] / _MM).tolist())
    if right.points["wheel_centre"][1] >= 0:
        raise a.fail("right.hardpoints_mm.wheel_centre", "the right side (y < 0)",
                     (right.points["wheel_centre"] / _MM).tolist())
    us = a.table("unsprung")
    driven = drive == "awd" or (drive == "rwd") == (name == "rear")
    return Axle(
        name=name, left=left, right=right, springs=_springs(a),
        unsprung_mass=us.number("mass_kg", lo=0.5, hi=500, unit="kg"),
        unsprung_inertia=us.vector("inertia_kgm2", unit="kg m^2"),
        driven=driven,
        drive_inboard=a.boolean("drive_inboard", default=True),
        brakes_outboard=a.boolean("brakes_outboard", default=True),
    )


def _tyre(r: _Reader) -> Tyre:
    t = r.table("tyre")
    return Tyre(
        fz0=t.number("fz0_n", lo=10, unit="N"),
        pcx1=t.number("pcx1"), pdx1=t.number("pdx1"), pdx2=t.number("pdx2"), pkx1=t.number("pkx1"),
        pex1=t.number("pex1"), pcy1=t.number("pcy1"), pdy1=t.number("pdy1"), pdy2=t.number("pdy2"),
        pky1=t.number("pky1"), pky2=t.number("pky2"), pey1=t.number("pey1"),
        rbx1=t.number("rbx1", default=12.0), rby1=t.number("rby1", default=10.0),
        trail0=t.number("trail0_mm", default=20.0, unit="mm") * _MM, qbz1=t.number("qbz1", default=8.0),
        vertical_stiffness=t.number("vertical_stiffness_n_per_mm", lo=1, unit="N/mm") / _MM,
        vertical_damping=t.number("vertical_damping_n_s_per_m", lo=0, unit="N s/m"),
        rolling_resistance=t.number("rolling_resistance", default=0.012, lo=0, hi=0.1),
    )


_AXLE_KEYS = {"steered", "tyre_loaded_radius_mm", "brakes_outboard", "drive_inboard", "hardpoints_mm",
              "actuation", "travel", "spring", "damper", "bumpstop", "arb", "unsprung", "right"}
_SCHEMA: dict[str, set[str]] = {
    "": {"name", "kind", "mass", "aero", "drivetrain", "steering", "tyre", "front", "rear", "sim", "channels",
         "sensors", "logger"},
    "mass": {"total_mass_kg", "cg_mm", "wheelbase_mm", "sprung_inertia_kgm2"},
    "aero": {"cla_m2", "cda_m2", "cop_x_mm", "cop_z_mm", "air_density_kg_m3", "cla_pitch_sensitivity_per_deg"},
    "drivetrain": {"drive", "brake_bias_front"},
    "steering": {"rack_mm_per_deg", "rack_travel_mm"},
    "tyre": {"fz0_n", "pcx1", "pdx1", "pdx2", "pkx1", "pex1", "pcy1", "pdy1", "pdy2", "pky1", "pky2", "pey1",
             "rbx1", "rby1", "trail0_mm", "qbz1", "vertical_stiffness_n_per_mm", "vertical_damping_n_s_per_m",
             "rolling_resistance"},
    "axle": _AXLE_KEYS,
    "axle.right": _AXLE_KEYS - {"right", "steered", "brakes_outboard", "drive_inboard"},
    "axle.hardpoints_mm": set(LINKAGE_POINTS),
    "axle.actuation": {"type", "attach", "pushrod_outer_mm", "pushrod_inner_mm", "rocker_pivot_a_mm",
                       "rocker_pivot_b_mm", "rocker_damper_mm", "damper_chassis_mm", "damper_lower_mm"},
    "axle.travel": {"damper_min_mm", "damper_max_mm"},
    "axle.spring": {"rate_n_per_mm", "preload_n"},
    "axle.damper": {"bump_velocity_mm_s", "bump_force_n", "rebound_velocity_mm_s", "rebound_force_n"},
    "axle.bumpstop": {"gap_mm", "rate_n_per_mm", "rate3_n_per_mm3"},
    "axle.arb": {"rate_nm_per_deg"},
    "axle.unsprung": {"mass_kg", "inertia_kgm2"},
}


def _check_unknown_keys(path: Path, data: dict[str, Any]) -> None:
    """A misspelt key would silently take its default: refuse it and list what is allowed."""

    def walk(table: dict[str, Any], schema_key: str, dotted: str) -> None:
        allowed = _SCHEMA.get(schema_key)
        if allowed is None:
            return
        for k, v in table.items():
            if k not in allowed:
                raise VehicleConfigError(f"{path}: key '{dotted}{k}': unknown key; expected one of "
                                         f"{', '.join(sorted(allowed))}")
            if isinstance(v, dict):
                sub = "axle" if schema_key == "" and k in ("front", "rear") else (
                    f"{schema_key}.{k}" if schema_key else k)
                if schema_key == "axle.right":
                    sub = f"axle.{k}"
                walk(v, sub, f"{dotted}{k}.")

    walk(data, "", "")


def load_vehicle(path: str | Path) -> Vehicle:
    """Parse and validate a vehicle TOML file."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise VehicleConfigError(f"{path}: cannot read vehicle file ({e.strerror})") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise VehicleConfigError(f"{path}: not valid TOML ({e})") from None
    if not isinstance(data.get("name", ""), str):
        raise VehicleConfigError(f"{path}: key 'name': expected a string, got {data['name']!r}")
    _check_unknown_keys(path, data)
    r = _Reader(path, data)
    m = r.table("mass")
    drv = r.table("drivetrain")
    drive = drv.string("drive", ("rwd", "fwd", "awd"))
    front, rear = _axle(r, "front", drive), _axle(r, "rear", drive)
    aero_t = r.table("aero")
    aero = Aero(
        cla=aero_t.number("cla_m2", lo=0, unit="m^2"), cda=aero_t.number("cda_m2", lo=0, unit="m^2"),
        cop_x=aero_t.number("cop_x_mm", unit="mm") * _MM, cop_z=aero_t.number("cop_z_mm", default=300, unit="mm") * _MM,
        air_density=aero_t.number("air_density_kg_m3", default=1.2, lo=0.5, hi=1.5, unit="kg/m^3"),
        cla_pitch_sensitivity=aero_t.number("cla_pitch_sensitivity_per_deg", default=0.0) * 180 / math.pi,
    )
    st = r.table("steering")
    veh = Vehicle(
        name=r.data.get("name", path.parent.name),
        path=path,
        file_hash=hashlib.sha256(raw).hexdigest()[:16],
        total_mass=m.number("total_mass_kg", lo=50, hi=5000, unit="kg"),
        cg=m.vector("cg_mm") * _MM,
        sprung_inertia=m.vector("sprung_inertia_kgm2", unit="kg m^2"),
        front=front, rear=rear, tyre=_tyre(r), aero=aero,
        rack_per_steer=st.number("rack_mm_per_deg", lo=0.01, hi=10, unit="mm/deg") * _MM * 180 / math.pi,
        rack_travel=st.number("rack_travel_mm", default=30.0, lo=1, hi=200, unit="mm") * _MM,
        brake_bias_front=drv.number("brake_bias_front", lo=0, hi=1),
        kind=r.string("kind", ("fs", "passenger"), default="passenger"),
        extras={k: v for k, v in data.items() if k in ("sim", "channels", "sensors", "logger")},
    )
    _check_vehicle(r, veh)
    if "logger" in data:  # the sensor set (fsae_wheelload.sensor_set), validated here so a bad one fails at load
        from ..sensor_set import SensorSetError, parse

        try:
            parse(data["logger"], str(path))
        except SensorSetError as e:
            raise VehicleConfigError(str(e)) from None
    return veh


def _check_vehicle(r: _Reader, v: Vehicle) -> None:
    m = r.table("mass")
    wb_given = m.number("wheelbase_mm", unit="mm") * _MM
    if abs(wb_given - v.wheelbase) > 2e-3:
        raise m.fail("wheelbase_mm", f"the wheel-centre x distance {v.wheelbase / _MM:.1f} mm (within 2 mm)",
                     wb_given / _MM)
    if not (v.rear.left.points["wheel_centre"][0] < v.cg[0] < v.front.left.points["wheel_centre"][0]):
        raise m.fail("cg_mm", "a CG between the axles (x between rear and front wheel centres)", list(v.cg / _MM))
    if v.sprung_mass <= 0:
        raise m.fail("total_mass_kg", "more than the four unsprung masses", v.total_mass)
    if v.cg[2] <= 0:
        raise m.fail("cg_mm", "a CG above the ground (z > 0)", list(v.cg / _MM))
