"""`vehicle check`: the numbers a race engineer checks before trusting a vehicle file."""

from __future__ import annotations

import copy

import numpy as np

from .equilibrium import LinkageModel, SensorState, corner_system, influence_coefficients
from .geometry import corner_geometry_figures
from .kinematics import CornerKinematics
from .load_transfer import lateral_load_transfer, roll_centre_heights
from .lut import FIELDS, POINT_FIELDS, LookupTable, build_lut, pose_features
from .vehicle import CORNERS, G, Vehicle


def lut_accuracy(v: Vehicle, lut: LookupTable, n: int = 400, seed: int = 0) -> dict[str, float]:
    """Interpolated table vs the exact closure at random off-grid states."""
    rng = np.random.default_rng(seed)
    x_d = np.stack([rng.uniform(c.travel_min, c.travel_max, n) for c in v.corners], -1)
    x_a = rng.uniform(-v.rack_travel, v.rack_travel, n)
    model = LinkageModel(v, lut)
    vals, _ = model.geometry(x_d, x_a)
    exact = np.empty_like(vals[..., :model.n_geo])
    for i, c in enumerate(v.corners):
        kin = CornerKinematics(c)
        exact[:, i] = pose_features(kin, kin.solve(x_d[:, i], x_a))
    points = [FIELDS[f] for f in POINT_FIELDS if f != "spin_axis"]
    pos_err = max(float(np.abs(exact[..., sl] - vals[..., sl]).max()) for sl in points)
    coef = influence_coefficients(corner_system(model.k, lut, exact))
    s = SensorState(x_d, np.zeros_like(x_d), x_a, np.tile([0.0, 0.0, G], (n, 1)), np.zeros(n), np.zeros(n))
    fz_a = model.fz(s, vals)
    fz_b = model.fz(s, np.concatenate([exact, coef], -1))
    return {"position_error_max_mm": pos_err * 1e3, "fz_error_max_n": float(np.abs(fz_a - fz_b).max()),
            "fz_mean_n": float(fz_b.mean())}


def roll_figures(model: LinkageModel, geo: dict[str, dict[str, float]]) -> dict[str, float]:
    """Roll stiffness, roll gradient and front share of the lateral load transfer at 1 g."""
    h_rc = roll_centre_heights(geo)
    k_t = model.vehicle.tyre.vertical_stiffness
    susp = lateral_load_transfer(model, G, h_rc)
    full = lateral_load_transfer(model, G, h_rc, tyre_stiffness=k_t)
    per_deg = np.pi / 180
    return {"roll_stiffness_front_nm_per_deg": float(susp.roll_stiffness[0] * per_deg),
            "roll_stiffness_rear_nm_per_deg": float(susp.roll_stiffness[1] * per_deg),
            "roll_gradient_deg_per_g": float(np.rad2deg(full.roll_angle)),
            "lateral_transfer_front_share": full.front_share,
            "lateral_transfer_front_n_per_g": float(full.transfer[0]),
            "lateral_transfer_rear_n_per_g": float(full.transfer[1])}


def share_iteration_error(model: LinkageModel, accel_g: float = 1.5) -> float:
    """Largest |Fz| change [N] from the estimator's `passes` of the tyre-force-share iteration to a
    converged one (12 passes), at the static travel under accel_g of lateral, braking and combined
    acceleration: how far the fast path's fixed pass count is from the fixed point."""
    x0, _ = model.static_state()
    a = accel_g * G
    acc = np.array([[0.0, a, G], [-a, 0.0, G], [-a / 1.4, a / 1.4, G]])
    n = acc.shape[0]
    s = SensorState(np.tile(x0, (n, 1)), np.zeros((n, 4)), np.zeros(n), acc, np.zeros(n), np.full(n, 15.0))
    converged = copy.copy(model)
    converged.passes = 12
    return float(np.abs(model.fz(s) - converged.fz(s)).max())


def vehicle_report(v: Vehicle, lut: LookupTable | None = None, accuracy: bool = True) -> dict:
    table = lut if lut is not None else build_lut(v)
    model = LinkageModel(v, table)
    x_d, fz = model.static_state()
    geo = corner_geometry_figures(v)
    rep = {
        "vehicle": v.name, "file": str(v.path), "file_hash": v.file_hash, "kind": v.kind,
        "total_mass_kg": v.total_mass, "sprung_mass_kg": v.sprung_mass,
        "wheelbase_mm": v.wheelbase * 1e3, "track_front_mm": v.front.track * 1e3,
        "track_rear_mm": v.rear.track * 1e3, "cg_mm": [float(x) for x in v.cg * 1e3],
        "static_fz_n": {c: float(f) for c, f in zip(CORNERS, fz)},
        "static_fz_sum_over_mg": float(fz.sum() / (v.total_mass * G)),
        "front_weight_fraction": float(fz[:2].sum() / fz.sum()),
        "static_damper_travel_mm": {c: float(x * 1e3) for c, x in zip(CORNERS, x_d)},
        "corners": geo,
        "roll": roll_figures(model, geo),
        "share_iteration_passes": model.passes,
        "share_iteration_error_n_at_1_5g": share_iteration_error(model),
        "lookup_table": None if lut is None else {"path": str(lut.path), "shape": list(lut.table.shape)},
    }
    if lut is not None and accuracy:
        rep["lookup_table"].update(lut_accuracy(v, lut))
    return rep


def format_report(rep: dict) -> str:
    lines = [f"vehicle {rep['vehicle']} ({rep['kind']})  {rep['file']}  hash {rep['file_hash']}",
             (f"  mass {rep['total_mass_kg']:.1f} kg (sprung {rep['sprung_mass_kg']:.1f} kg), "
              f"wheelbase {rep['wheelbase_mm']:.0f} mm, tracks {rep['track_front_mm']:.0f} / "
              f"{rep['track_rear_mm']:.0f} mm, front weight {100 * rep['front_weight_fraction']:.1f} %"),
             "  corner   static Fz [N]  sag x_d [mm]  motion ratio  roll centre [mm]  anti [%]"]
    for c in CORNERS:
        g = rep["corners"][c]
        anti = g.get("anti_dive_pct", g.get("anti_squat_pct"))
        lines.append(f"  {c.upper():6} {rep['static_fz_n'][c]:14.1f} {rep['static_damper_travel_mm'][c]:13.2f}"
                     f" {g['motion_ratio']:13.3f} {g['roll_centre_height_mm']:17.1f} {anti:9.1f}")
    lines.append(f"  sum Fz / m g = {rep['static_fz_sum_over_mg']:.6f}")
    r = rep["roll"]
    lines.append(f"  roll stiffness {r['roll_stiffness_front_nm_per_deg']:.0f} / {r['roll_stiffness_rear_nm_per_deg']:.0f}"
                 f" N m/deg (suspension), roll gradient {r['roll_gradient_deg_per_g']:.2f} deg/g (tyres in series),"
                 f" lateral load transfer at 1 g {r['lateral_transfer_front_n_per_g']:.0f} / "
                 f"{r['lateral_transfer_rear_n_per_g']:.0f} N (front share {100 * r['lateral_transfer_front_share']:.1f} %)")
    lines.append(f"  tyre-force shares: {rep['share_iteration_passes']} passes are within "
                 f"{rep['share_iteration_error_n_at_1_5g']:.2f} N of converged at 1.5 g")
    lt = rep.get("lookup_table")
    if lt is None:
        lines.append("  lookup table: none found (build with `fsae-wheelload lut build`)")
    elif "position_error_max_mm" in lt:
        lines.append(f"  lookup table {lt['path']}: max position error {lt['position_error_max_mm']:.4f} mm, "
                     f"max Fz error {lt['fz_error_max_n']:.3f} N (mean Fz {lt['fz_mean_n']:.0f} N)")
    return "\n".join(lines)
