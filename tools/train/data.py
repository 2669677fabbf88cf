"""Segments of CAN logs -> training arrays, through the runtime's own path.

read_log -> decode_bulk -> windows_from_streams -> model_inputs(LinkageModel): the features a
model is trained on are bit-identical to what the live service computes. Per segment the
decoded arrays are cached under data/cache/, keyed by the log's bytes, the vehicle and lookup
table hashes and this module's CACHE_VERSION.

Besides the model inputs each row carries what the losses and the baselines need:
fz_true (NaN when unlabelled), fz_basic (whole-vehicle model) and f_vert (the whole-car
vertical balance sum_i Fz_i = m a_z + downforce, i.e. the sum of the basic model's loads,
which has that sum by construction).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fsae_wheelload.canio.decode import decode_bulk, read_log
from fsae_wheelload.features import model_inputs
from fsae_wheelload.model import lut_hash
from fsae_wheelload.physics.basic import BasicModel
from fsae_wheelload.physics.equilibrium import LinkageModel
from fsae_wheelload.physics.lut import LookupTable
from fsae_wheelload.physics.vehicle import Vehicle
from fsae_wheelload.window import windows_from_streams

CACHE_VERSION = 3  # 3: damper rate on the sensor time base (Savitzky-Golay, timebase.py)
ARRAYS = ("t", "features", "dpc_now", "dpc_prev", "fz_phys", "fz_basic", "f_vert", "fz_true", "valid",
          "accel", "gyro", "speed", "x_d", "v_d", "x_a", "upright_accel")


@dataclass
class Segment:
    name: str
    split: str  # train | val | test
    labelled: bool  # transducer truth usable for the data term
    vehicle: str
    style: str  # smooth | aggressive | ?
    log: Path
    manifest: dict = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    has_truth: bool = False  # the log contains truth (the bench evaluates on it regardless of `labelled`)

    @property
    def n(self) -> int:
        return int(self.arrays["t"].shape[0]) if self.arrays else 0


def _style(m: dict) -> str:
    for k in ("style", "driving", "driving_style", "kind", "scenario"):
        v = str(m.get(k, "")).lower()
        if "aggress" in v:
            return "aggressive"
        if "smooth" in v:
            return "smooth"
    return str(m.get("style", "unknown"))


def discover(data_dir: str | Path) -> list[Segment]:
    """Every segment under data_dir (a manifest.json beside a CAN log), sorted by name."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise FileNotFoundError(f"{data_dir}: dataset folder not found (make it with `make dataset`)")
    out = []
    for mf in sorted(data_dir.rglob("manifest.json")):
        m = json.loads(mf.read_text())
        log = m.get("log") or m.get("log_file") or m.get("file")
        logp = (mf.parent / log) if log else None
        if logp is None or not logp.is_file():
            cands = sorted(p for p in mf.parent.iterdir() if p.suffix.lower() in (".blf", ".asc", ".log", ".mf4"))
            if not cands:
                continue
            logp = cands[0]
        out.append(Segment(name=str(m.get("name", m.get("segment", mf.parent.name))), split=str(m.get("split", "train")),
                           labelled=bool(m.get("labelled", True)), vehicle=str(m.get("vehicle", "")),
                           style=_style(m), log=logp, manifest=m))
    if not out:
        raise FileNotFoundError(f"{data_dir}: no segments (manifest.json + CAN log) found")
    return out


def file_sha(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]


def drop_channels(decoded: dict, channels: tuple[str, ...]) -> dict:
    """The decoded log as a logger without `channels` would have recorded it (messages left
    empty are removed): a sensor set is chosen at load time, not by editing logs."""
    if not channels:
        return decoded
    out = {}
    for name, msg in decoded.items():
        kept = {k: v for k, v in msg.channels.items() if k not in channels}
        if kept:
            out[name] = msg._replace(channels=kept)
    return out


def compute_arrays(log: Path, linkage: LinkageModel, basic: BasicModel,
                   drop: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    la = read_log(log)
    dec = drop_channels(decode_bulk(la.t, la.ids, la.data, la.dlc, flags=la.flags), drop)
    w = windows_from_streams(dec)
    mi = model_inputs(linkage, w)
    fzb = basic.fz(w.accel, w.speed)
    truth = w.fz_true if w.fz_true is not None else np.full((w.n, 4), np.nan)
    return {"t": w.t, "features": mi.features, "dpc_now": mi.dpc_now, "dpc_prev": mi.dpc_prev, "fz_phys": mi.fz_phys,
                "fz_basic": fzb, "f_vert": fzb.sum(1), "fz_true": truth, "valid": mi.valid, "accel": w.accel, "gyro": w.gyro,
                "speed": w.speed, "x_d": w.x_d, "v_d": w.v_d, "x_a": w.x_a,
            "upright_accel": w.upright_accel}


class Loader:
    """Decodes segments once per (log bytes, vehicle, table, dropped channels), cached as .npz.

    ``drop``: logical channels (e.g. window.UPRIGHT_CHANNELS) treated as absent from every log.
    """

    def __init__(self, vehicle: Vehicle, lut: LookupTable, cache_dir: str | Path | None = "data/cache",
                 drop: tuple[str, ...] = ()):
        self.vehicle, self.lut = vehicle, lut
        self.drop = tuple(sorted(drop))
        self.linkage = LinkageModel(vehicle, lut)
        self._basic: BasicModel | None = None
        self.cache = Path(cache_dir) if cache_dir else None
        self.key = f"{vehicle.file_hash}-{lut_hash(lut)}-v{CACHE_VERSION}"
        if self.drop:
            self.key += "-no" + hashlib.sha256(",".join(self.drop).encode()).hexdigest()[:8]

    @property
    def basic(self) -> BasicModel:
        if self._basic is None:
            self._basic = BasicModel(self.vehicle, linkage=self.linkage)
        return self._basic

    def load(self, seg: Segment) -> Segment:
        sha = file_sha(seg.log)
        seg.manifest.setdefault("_log_sha", sha)
        path = self.cache / f"{seg.log.stem}-{sha}-{self.key}.npz" if self.cache else None
        if path is not None and path.is_file():
            with np.load(path) as z:
                arrays = {k: z[k] for k in ARRAYS}
        else:
            arrays = compute_arrays(seg.log, self.linkage, self.basic, self.drop)
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_suffix(".tmp.npz")
                np.savez(tmp, **arrays)
                tmp.replace(path)
        seg.has_truth = bool(np.isfinite(arrays["fz_true"]).any())
        seg.arrays = arrays
        return seg


def select(segments: list[Segment], vehicle_name: str | None) -> list[Segment]:
    """Segments of one vehicle (manifest `vehicle`, matched by name or by the toml's folder)."""
    if vehicle_name is None:
        return segments
    return [s for s in segments if s.vehicle in (vehicle_name, "") or Path(s.vehicle).parent.name == vehicle_name]


def apply_labelled_fraction(segments: list[Segment], fraction: float | None, seed: int) -> list[Segment]:
    """Keep only `fraction` of the labelled *train* segments labelled (seeded); val/test untouched."""
    if fraction is None or fraction >= 1.0:
        return segments
    train = [s for s in segments if s.split == "train" and s.labelled]
    rng = np.random.default_rng(seed)
    n_keep = max(1, round(fraction * len(train)))
    keep = set(rng.choice(len(train), size=n_keep, replace=False).tolist())
    for i, s in enumerate(train):
        s.labelled = i in keep
    return segments


def stack(segments: list[Segment], stride: int = 1, labelled_only: bool = False) -> dict[str, np.ndarray]:
    """Concatenate valid rows of segments; `seg` = segment index, `labelled` = usable truth."""
    parts: dict[str, list] = {k: [] for k in ARRAYS + ("seg", "labelled")}
    for i, s in enumerate(segments):
        a = s.arrays
        ok = a["valid"].astype(bool)
        rows = np.flatnonzero(ok)[::stride]
        lab = np.full(rows.shape, s.labelled) & np.isfinite(a["fz_true"][rows]).all(1)
        if labelled_only:
            rows, lab = rows[lab], lab[lab]
        for k in ARRAYS:
            parts[k].append(a[k][rows])
        parts["seg"].append(np.full(rows.shape, i))
        parts["labelled"].append(lab)
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in parts.items()}


def data_hash(segments: list[Segment]) -> str:
    h = hashlib.sha256()
    for s in sorted(segments, key=lambda s: s.name):
        h.update(f"{s.name}|{s.split}|{s.labelled}|{s.manifest.get('_log_sha', '')}\n".encode())
    return h.hexdigest()[:16]
