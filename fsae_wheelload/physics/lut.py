"""Hard-point lookup table: the linkage closure precomputed on a grid, interpolated live.

The Newton closure costs milliseconds; the logger has a budget of microseconds. So the
pose is tabulated once per vehicle over (x_d, x_a) for the front corners and x_d for the
rear (stored with two identical x_a columns so all four corners batch through one gather),
stamped with the vehicle file's hash, and bilinearly interpolated at run time.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .kinematics import CornerKinematics, CornerPose
from .vehicle import CORNERS, Vehicle

LUT_VERSION = 1
POINT_FIELDS = ("s1", "s2", "s3", "t", "wheel_centre", "contact", "spin_axis", "attach", "pushrod_inner", "p1")
SCALAR_FIELDS = ("carrier_angle", "wheel_travel", "camber", "steer")


class LutError(ValueError):
    """Missing, corrupt or mismatched lookup table; the message names the file."""


def _field_slices() -> dict[str, slice]:
    out, i = {}, 0
    for f in POINT_FIELDS:
        out[f] = slice(i, i + 3)
        i += 3
    for f in SCALAR_FIELDS:
        out[f] = slice(i, i + 1)
        i += 1
    return out


FIELDS = _field_slices()
N_FIELDS = 3 * len(POINT_FIELDS) + len(SCALAR_FIELDS)


def pose_features(kin: CornerKinematics, pose: CornerPose) -> np.ndarray:
    """Flatten a pose into the table's field layout (N, N_FIELDS)."""
    side = kin.c.side
    cols = [getattr(pose, f) for f in POINT_FIELDS]
    cols += [kin.carrier_angle(pose)[:, None], kin.wheel_travel(pose)[:, None],
             kin.camber(pose, side)[:, None], kin.steer_angle(pose, side)[:, None]]
    return np.concatenate(cols, axis=1)


@dataclass(frozen=True)
class LookupTable:
    """table[c, i, j, f]: corner c (fl fr rl rr), x_d node i, x_a node j, field f."""

    table: np.ndarray
    xd_min: np.ndarray  # (4,)
    xd_max: np.ndarray
    xa_min: np.ndarray
    xa_max: np.ndarray
    vehicle_hash: str
    path: Path | None = None
    CHUNK = 2048

    def __post_init__(self) -> None:
        nd, na = self.table.shape[1], self.table.shape[2]
        object.__setattr__(self, "_flat", np.ascontiguousarray(self.table.reshape(-1, self.table.shape[3])))
        lo = np.stack([self.xd_min, self.xa_min], -1)  # (4, 2)
        object.__setattr__(self, "_lo", lo)
        object.__setattr__(self, "_scale", np.array([nd - 1, na - 1]) / (np.stack([self.xd_max, self.xa_max], -1) - lo))
        object.__setattr__(self, "_hi_idx", np.array([nd - 1.0, na - 1.0]))
        object.__setattr__(self, "_mid_idx", np.array([(nd - 1) / 2, (na - 1) / 2]))
        object.__setattr__(self, "_corner_offset", np.arange(self.table.shape[0]) * nd * na)
        object.__setattr__(self, "_nbr", np.array([0, na, 1, na + 1]))
        # A corner whose table does not change along x_a (the rear) ignores the rack.
        object.__setattr__(self, "_steered", ~np.all(self.table[:, :, :1] == self.table[:, :, -1:], axis=(1, 2, 3)))

    @property
    def shape(self) -> tuple[int, int]:
        return self.table.shape[1], self.table.shape[2]

    def interpolate(self, x_d: np.ndarray, x_a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bilinear lookup for x_d (N,4) and rack x_a (N,) -> (fields (N,4,F), in_range (N,4)).

        Out-of-table states are clamped to the edge and reported in `in_range`, never NaN:
        the caller decides what a state outside travel means (the live loop flags it).
        """
        x_d = np.asarray(x_d, dtype=float)
        x_a = np.asarray(x_a, dtype=float)
        if x_d.shape[0] > self.CHUNK:
            # The gather touches 16 table rows per sample: chunks keep it in cache (~3x faster).
            parts = [self.interpolate(x_d[i:i + self.CHUNK], x_a[i:i + self.CHUNK])
                     for i in range(0, x_d.shape[0], self.CHUNK)]
            return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
        # Fractional node coordinates of x_d and x_a together: (N, 4, 2), one op per step.
        f = np.empty(x_d.shape + (2,))
        f[..., 0] = x_d
        f[..., 1] = x_a[..., None]
        f -= self._lo
        f *= self._scale
        finite = np.isfinite(f)
        inside = finite & (f >= -1e-9) & (f <= self._hi_idx + 1e-9)
        in_range = inside[..., 0] & (inside[..., 1] | ~self._steered)  # rack is irrelevant at the rear
        f = np.where(finite, f, self._mid_idx)
        np.clip(f, 0.0, self._hi_idx, out=f)
        i = np.minimum(f.astype(np.intp), self._hi_idx.astype(np.intp) - 1)
        w = f - i
        wi, wj = w[..., 0], w[..., 1]
        # One gather of the 4 neighbours: flat index into (4*nd*na, F), neighbours on a new axis,
        # then the bilinear weights as one small matmul per corner.
        idx = (self._corner_offset + i[..., 0] * self.shape[1] + i[..., 1])[..., None] + self._nbr
        wts = np.stack([(1 - wi) * (1 - wj), wi * (1 - wj), (1 - wi) * wj, wi * wj], -1)
        v = np.matmul(wts[..., None, :], self._flat[idx])[..., 0, :]
        return v, in_range

    def field(self, values: np.ndarray, name: str) -> np.ndarray:
        """View one named field out of interpolated values (..., F)."""
        s = FIELDS[name]
        out = values[..., s]
        return out[..., 0] if name in SCALAR_FIELDS else out

    def check_vehicle(self, vehicle: Vehicle) -> None:
        if self.vehicle_hash != vehicle.file_hash:
            where = f"{self.path}: " if self.path else ""
            raise LutError(
                f"{where}lookup table was built for vehicle hash {self.vehicle_hash}, but "
                f"{vehicle.path} has hash {vehicle.file_hash}: rebuild it with "
                f"`fsae-wheelload lut build {vehicle.path} -o {self.path or 'LUT.npz'}`")

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as fh:
            np.savez_compressed(
                fh, table=self.table.astype(np.float64), xd_min=self.xd_min, xd_max=self.xd_max,
                xa_min=self.xa_min, xa_max=self.xa_max, vehicle_hash=np.array(self.vehicle_hash),
                version=np.array(LUT_VERSION), fields=np.array(POINT_FIELDS + SCALAR_FIELDS))
        return path


def build_lut(vehicle: Vehicle, n_xd: int = 61, n_xa: int = 41) -> LookupTable:
    """Solve the exact closure on the grid for all four corners."""
    rack = vehicle.rack_travel
    tables, lo, hi, alo, ahi = [], [], [], [], []
    for corner in vehicle.corners:
        kin = CornerKinematics(corner)
        xd = np.linspace(corner.travel_min, corner.travel_max, n_xd)
        xa = np.linspace(-rack, rack, n_xa) if corner.steered else np.array([-rack, rack])
        XD, XA = np.meshgrid(xd, xa, indexing="ij")
        pose = kin.solve(XD.ravel(), XA.ravel())
        tables.append(pose_features(kin, pose).reshape(len(xd), len(xa), N_FIELDS))
        lo.append(xd[0]), hi.append(xd[-1]), alo.append(-rack), ahi.append(rack)
    na = max(t.shape[1] for t in tables)
    # Rear tables (x_a-independent) are widened to the front's column count for one gather.
    tables = [t if t.shape[1] == na else np.repeat(t[:, :1], na, axis=1) for t in tables]
    return LookupTable(np.stack(tables), np.array(lo), np.array(hi), np.array(alo), np.array(ahi),
                       vehicle.file_hash)


def load_lut(path: str | Path, vehicle: Vehicle | None = None) -> LookupTable:
    """Load a table; with `vehicle`, refuse one built for another version of the file."""
    path = Path(path)
    if not path.is_file():
        raise LutError(f"{path}: lookup table not found (build it with `fsae-wheelload lut build`)")
    try:
        with np.load(path, allow_pickle=False) as z:
            version = int(z["version"])
            if version != LUT_VERSION:
                raise LutError(f"{path}: lookup table version {version}, expected {LUT_VERSION}: rebuild it")
            fields = tuple(str(f) for f in z["fields"])
            if fields != POINT_FIELDS + SCALAR_FIELDS:
                raise LutError(f"{path}: lookup table fields {fields} do not match this version: rebuild it")
            lut = LookupTable(z["table"], z["xd_min"], z["xd_max"], z["xa_min"], z["xa_max"],
                              str(z["vehicle_hash"]), path)
    except LutError:
        raise
    except Exception as e:  # noqa: BLE001 - zip/npz corruption surfaces as many exception types
        raise LutError(f"{path}: not a readable lookup table ({type(e).__name__}: {e})") from None
    if lut.table.ndim != 4 or lut.table.shape[0] != len(CORNERS) or lut.table.shape[3] != N_FIELDS:
        raise LutError(f"{path}: table shape {lut.table.shape}, expected (4, n_xd, n_xa, {N_FIELDS})")
    if vehicle is not None:
        lut.check_vehicle(vehicle)
    return lut


def default_lut_path(vehicle: Vehicle) -> Path:
    return vehicle.path.parent / "hardpoints_lut.npz"


def lut_for(vehicle: Vehicle, path: str | Path | None = None) -> LookupTable:
    """The vehicle's table from `path` (default: beside vehicle.toml), checked against its hash."""
    return load_lut(Path(path) if path is not None else default_lut_path(vehicle), vehicle)
