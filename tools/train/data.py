"""Segments of CAN logs -> training arrays, through the runtime's own path.

read_log -> decode_bulk -> windows_from_streams -> model_inputs(LinkageModel): the features a
model is trained on are bit-identical to what the live service computes. Per segment the
decoded arrays are cached under data/cache/, keyed by the log's bytes, the vehicle and lookup
table hashes and this module's CACHE_VERSION.

Besides the model inputs each row carries what the losses and the baselines need:
fz_true (NaN when unlabelled), fz_basic (whole-vehicle model) and f_vert (the whole-car
vertical balance sum_i Fz_i = m a_z + downforce, i.e. the sum of the basic model's loads,
which has that sum by construction).

``valid`` is the runtime's trust, not only finiteness: a row where the validity rule the live
service and replay apply (`canio.validity.ValidityRule`: stale, SNA, out of range, stuck) flags a
core channel is not a valid row, and an optional group it flags is absent (presence 0), as live.
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
import os
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from fsae_wheelload import sensor_set as S
from fsae_wheelload.canio.database import load_database
from fsae_wheelload.canio.decode import decode_bulk, read_log
from fsae_wheelload.canio.validity import ValidityRule
from fsae_wheelload.errors import ConfigError
from fsae_wheelload.features import GROUP_FEATURES, group_presence, model_inputs
from fsae_wheelload.history import DEFAULT_LAGS, lag_rows, run_starts
from fsae_wheelload.onnx_model import lut_hash
from fsae_wheelload.physics.basic import BasicModel
from fsae_wheelload.physics.equilibrium import LinkageModel
from fsae_wheelload.physics.lut import LookupTable
from fsae_wheelload.physics.vehicle import Vehicle
from fsae_wheelload.window import windows_from_streams

CACHE_VERSION = 6  # 3: damper rate on the sensor time base (Savitzky-Golay, timebase.py); 4: 40 features
#                   (wheel speed, upright accel), presence, upright variants; 5: valid/presence from the
#                   runtime's validity rule (stale, SNA, out of range, stuck: canio.validity.ValidityRule);
#                   6: run_index (the time base's contiguous runs: no history lag reaches across a gap)
ARRAYS = ("t", "features", "dpc_now", "dpc_prev", "fz_phys", "fz_basic", "f_vert", "fz_true", "valid",
          "accel", "gyro", "speed", "x_d", "v_d", "x_a", "upright_accel", "presence", "run_index")
UPRIGHT = S.MASK_GROUPS.index("upright_accel")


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
    variants: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # "noup": without upright accels

    @property
    def n(self) -> int:
        return int(self.arrays["t"].shape[0]) if self.arrays else 0


SPLITS = ("train", "val", "test")
LOG_SUFFIXES = (".blf", ".asc", ".log", ".trc", ".csv", ".mf4")
MANIFEST = "manifest.json"


class DataError(ConfigError):
    """The training data cannot be used as given (folder, manifest, split rule); names the file."""


@dataclass(frozen=True)
class Manifest:
    """The keys of a segment's ``manifest.json`` that training reads (docs/training_data.md).

    Every other key (the simulator writes many: stats, seeds, sensor faults, ...) is kept in
    `Segment.manifest` for reports and ignored here.
    """

    split: str | None  # "train" | "val" | "test"; None: the command line must give it
    log: str | None = None  # the CAN log, relative to the manifest; None: the folder's only log
    segment: str | None = None  # segment name; None: folder path relative to the data folder
    labelled: bool = True  # may the transducer frames be used as labels (the data term)?
    vehicle: str = ""  # vehicle folder name (models/<vehicle>/); "" = any vehicle
    style: str = "unknown"  # driving style, for reports (smooth | aggressive | ...)

    @classmethod
    def from_dict(cls, d: object, path: Path) -> Manifest:
        if not isinstance(d, dict):
            raise DataError(f"{path}: expected a JSON object, got {type(d).__name__}")

        def get(key: str, types: tuple[type, ...], what: str, default=None):
            if key not in d or d[key] is None and default is None:
                return default
            v = d[key]
            if not isinstance(v, types) or (bool not in types and isinstance(v, bool)):
                raise DataError(f"{path}: key '{key}': expected {what}, got {v!r}")
            return v

        split = get("split", (str,), "one of " + ", ".join(repr(x) for x in SPLITS))
        if split is not None and split not in SPLITS:
            split = None  # e.g. "unassigned" (tools.sim generate) or "demo": the command line must say
        name = get("name", (str,), "a string") or get("segment", (str,), "a string")
        return cls(split=split, log=get("log", (str,), "a file name"), segment=name,
                   labelled=get("labelled", (bool,), "true or false", True),
                   vehicle=get("vehicle", (str,), "a string", ""), style=get("style", (str,), "a string", "unknown"))


@dataclass(frozen=True)
class SplitRules:
    """Splits given on the command line: ``--train/--val/--test GLOB`` and ``--split FILE=SPLIT``.

    Globs (fnmatch, ``*`` crosses folders) match a log's path relative to the data folder (or
    its full path, for an absolute pattern); a
    ``--split`` file is a path relative to the data folder (or absolute). These win over a
    manifest's split and over train/ val/ test/ folders.
    """

    globs: tuple[tuple[str, str], ...] = ()  # (split, pattern)
    files: tuple[tuple[str, str], ...] = ()  # (file, split)

    @classmethod
    def from_args(cls, train=(), val=(), test=(), split=()) -> SplitRules:
        globs = tuple((sp, g) for sp, gs in (("train", train), ("val", val), ("test", test)) for g in (gs or ()))
        files = []
        for item in split or ():
            f, sep, sp = str(item).rpartition("=")
            if not sep or not f or sp not in SPLITS:
                raise DataError(f"--split {item!r}: expected FILE=SPLIT with SPLIT one of {', '.join(SPLITS)}")
            files.append((f, sp))
        return cls(globs, tuple(files))

    def __bool__(self) -> bool:
        return bool(self.globs or self.files)

    def split_of(self, rel: str, path: Path, data_dir: Path) -> str | None:
        """The split the command line gives ``rel`` (a log's path relative to the data folder)."""
        hits = {sp for sp, g in self.globs if fnmatch.fnmatch(rel, g) or fnmatch.fnmatch(str(path), g)}
        for f, sp in self.files:
            fp = Path(f)
            if (fp if fp.is_absolute() else data_dir / fp).resolve() == path.resolve():
                hits.add(sp)
        if len(hits) > 1:
            raise DataError(f"{path}: given more than one split on the command line ({', '.join(sorted(hits))})")
        return hits.pop() if hits else None

    def check_all_used(self, rels: list[str], paths: list[Path], data_dir: Path) -> None:
        """A rule that matches no log is a typo: say so instead of training without it."""
        for sp, g in self.globs:
            if not any(fnmatch.fnmatch(r, g) or fnmatch.fnmatch(str(p), g) for r, p in zip(rels, paths)):
                raise DataError(f"--{sp} {g!r}: matches no CAN log under {data_dir}")
        resolved = {p.resolve() for p in paths}
        for f, _ in self.files:
            fp = Path(f)
            if (fp if fp.is_absolute() else data_dir / fp).resolve() not in resolved:
                raise DataError(f"--split {f}: not a CAN log under {data_dir}")


def _folder_split(rel: Path) -> str | None:
    """train/ val/ test/ folder layout: the first folder of the log's relative path."""
    return rel.parts[0] if len(rel.parts) > 1 and rel.parts[0] in SPLITS else None


def discover(data_dir: str | Path, rules: SplitRules | None = None) -> list[Segment]:
    """Every segment under ``data_dir``, sorted by log path; docs/training_data.md is the contract.

    A segment is a folder with a ``manifest.json`` beside its CAN log (the simulator's layout),
    or a plain CAN log anywhere else in the tree (a team's own logs; transducer frames give the
    labels). Its split comes from, in order: the command line (``rules``), the manifest's
    ``split``, a ``train/`` ``val/`` ``test/`` first folder. A segment without one is an error,
    never "train".
    """
    rules = rules or SplitRules()
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise DataError(f"{data_dir}: training data folder not found (make one with `make dataset`, or "
                        "point --data at a folder of CAN logs)")
    out: list[Segment] = []
    manifest_dirs = set()
    for mf in sorted(data_dir.rglob(MANIFEST)):
        manifest_dirs.add(mf.parent)
        try:
            raw = json.loads(mf.read_text())
        except (OSError, UnicodeDecodeError, ValueError) as e:
            raise DataError(f"{mf}: not a readable JSON manifest ({e})") from None
        m = Manifest.from_dict(raw, mf)
        if m.log is not None:
            logp = mf.parent / m.log
            if not logp.is_file():
                raise DataError(f"{mf}: key 'log': {logp} is not a file")
        else:
            cands = sorted(p for p in mf.parent.iterdir() if p.is_file() and p.suffix.lower() in LOG_SUFFIXES)
            if len(cands) != 1:
                raise DataError(f"{mf}: key 'log' missing and the folder holds {len(cands)} CAN logs; "
                                "name the log with \"log\"")
            logp = cands[0]
        out.append(Segment(name=m.segment or mf.parent.relative_to(data_dir).as_posix(), split=m.split or "",
                           labelled=m.labelled, vehicle=m.vehicle, style=m.style, log=logp, manifest=raw))
    for p in sorted(data_dir.rglob("*")):
        if p.suffix.lower() not in LOG_SUFFIXES or not p.is_file() or p.parent in manifest_dirs:
            continue
        rel = p.relative_to(data_dir)
        out.append(Segment(name=rel.with_suffix("").as_posix(), split=_folder_split(rel) or "", labelled=True,
                           vehicle="", style="unknown", log=p, manifest={"source": "plain log"}))
    if not out:
        raise DataError(f"{data_dir}: no segments: no CAN log ({' '.join(LOG_SUFFIXES)}) and no manifest.json")
    rels = [s.log.relative_to(data_dir).as_posix() for s in out]
    if rules:
        rules.check_all_used(rels, [s.log for s in out], data_dir)
        for s, rel in zip(out, rels):
            s.split = rules.split_of(rel, s.log, data_dir) or s.split
    missing = [s for s in out if s.split not in SPLITS]
    if missing:
        names = ", ".join(str(s.log) for s in missing[:3]) + (f" and {len(missing) - 3} more" if len(missing) > 3
                                                                 else "")
        raise DataError(f"{names}: no split; give --train/--val/--test GLOB or --split FILE=SPLIT, put the logs "
                        "under train/ val/ test/, or write \"split\" in a manifest.json (docs/training_data.md)")
    return sorted(out, key=lambda s: s.log.relative_to(data_dir).as_posix())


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


@lru_cache(maxsize=1)
def _validity_rule() -> ValidityRule:
    return ValidityRule(load_database())


def trusted_rows(decoded: dict, w) -> dict[str, np.ndarray]:
    """Channel -> (N,) True where the runtime's validity rule (`ValidityRule.rows`, the same
    function replay uses; live evaluates it per frame) does not trust the channel at the row's
    trigger: stale message, SNA, out of range, stuck."""
    return _validity_rule().rows(decoded, w.t, w.clock_lag).invalid


def untrusted_core(invalid: dict[str, np.ndarray], n: int) -> np.ndarray:
    """(N,) True where a channel the model cannot do without (`sensor_set.MODEL_CORE`) is
    untrusted: the runtime answers those rows with physics (or worse), so they are not valid rows."""
    bad = np.zeros(n, bool)
    for c in S.MODEL_CORE:
        if c in invalid:
            bad |= invalid[c]
    return bad


def compute_arrays(log: Path, linkage: LinkageModel, basic: BasicModel, drop: tuple[str, ...] = (),
                   upright: bool = True) -> dict[str, np.ndarray]:
    """One log's rows. The log holds every channel; `drop` removes channels as a logger without them
    would have recorded the log, `upright=False` is the same log seen by a logger without upright
    accelerometers (blanked before the physics: the sensor set applied at load time, never by
    regenerating data). `presence` = which optional groups the rows have."""
    la = read_log(log)
    dec = drop_channels(decode_bulk(la.t, la.ids, la.data, la.dlc, flags=la.flags), drop)
    w = windows_from_streams(dec)
    if not upright:
        w = S.apply(w, S.SensorSet(S.MODEL_CORE, S.GROUPS["wheel_speed"] + ("steer_wheel",), "no upright"))
    invalid = trusted_rows(dec, w)
    pres = group_presence(w)
    for j, g in enumerate(S.MASK_GROUPS):  # a group the runtime would not trust is absent, as live
        for c in S.GROUPS[g]:
            if c in invalid:
                pres[invalid[c], j] = 0.0
    mi = model_inputs(linkage, w, pres)
    fzb = basic.fz(w.accel, w.speed)
    truth = w.fz_true if w.fz_true is not None else np.full((w.n, 4), np.nan)
    return {"t": w.t, "features": mi.features, "dpc_now": mi.dpc_now, "dpc_prev": mi.dpc_prev, "fz_phys": mi.fz_phys,
                "fz_basic": fzb, "f_vert": fzb.sum(1), "fz_true": truth, "valid": mi.valid & ~untrusted_core(invalid, w.n), "accel": w.accel, "gyro": w.gyro,
                "speed": w.speed, "x_d": w.x_d, "v_d": w.v_d, "x_a": w.x_a, "upright_accel": w.upright_accel,
            "presence": pres, "run_index": w.run_index}


class Loader:
    """Decodes segments once per (log bytes, vehicle, table, dropped channels, upright variant), cached as .npz.

    ``drop``: logical channels (e.g. window.UPRIGHT_CHANNELS) treated as absent from every log.
    ``sensor_set`` (the train CLI passes the vehicle's ``[logger]``; None: every channel the log has)
    decides which variants a segment gets: ``seg.arrays`` is the logger's own view (upright
    accelerometers blanked unless the set has them); where they are optional,
    ``seg.variants["noup"]`` is the same log without them, for channel dropout in `stack`."""

    def __init__(self, vehicle: Vehicle, lut: LookupTable, cache_dir: str | Path | None = "data/cache",
                 drop: tuple[str, ...] = (), sensor_set: S.SensorSet | None = None):
        self.vehicle, self.lut = vehicle, lut
        self.drop = tuple(sorted(drop))
        self.sensor_set = sensor_set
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

    def _arrays(self, seg: Segment, sha: str, upright: bool) -> dict[str, np.ndarray]:
        tag = "up" if upright else "noup"
        path = self.cache / f"{seg.log.stem}-{sha}-{self.key}-{tag}.npz" if self.cache else None
        if path is not None and path.is_file():
            with np.load(path) as z:
                return {k: z[k] for k in ARRAYS}
        arrays = compute_arrays(seg.log, self.linkage, self.basic, self.drop, upright=upright)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")  # parallel loaders: one temp file each
            np.savez(tmp, **arrays)
            tmp.replace(path)
        return arrays

    def load(self, seg: Segment) -> Segment:
        sha = file_sha(seg.log)
        seg.manifest.setdefault("_log_sha", sha)
        st = "required" if self.sensor_set is None else self.sensor_set.status("upright_accel")
        seg.arrays = self._arrays(seg, sha, upright=st != "absent")
        seg.variants = {"noup": self._arrays(seg, sha, upright=False)} if st == "optional" else {}
        seg.has_truth = bool(np.isfinite(seg.arrays["fz_true"]).any())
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


def row_mask(presence: np.ndarray, sensor_set: S.SensorSet, dropout: float, rng: np.random.Generator | None
             ) -> np.ndarray:
    """The presence-mask input per row: absent groups 0, required groups as logged, optional groups
    as logged and then dropped with probability `dropout` (channel dropout: the absent path is trained)."""
    m = presence.astype(np.float32).copy()
    for j, g in enumerate(S.MASK_GROUPS):
        st = sensor_set.status(g)
        if st == "absent":
            m[:, j] = 0.0
        elif st == "optional" and dropout > 0 and rng is not None:
            m[:, j] *= (rng.random(m.shape[0]) >= dropout)
    return m


def stack(segments: list[Segment], stride: int = 1, labelled_only: bool = False, *,
          lags: tuple[int, ...] = DEFAULT_LAGS, sensor_set: S.SensorSet | None = None, dropout: float = 0.0,
          seed: int = 0, upright: bool | None = None) -> dict[str, np.ndarray]:
    """Concatenate valid rows of segments; `seg` = segment index, `labelled` = usable truth.

    Each row also gets ``history`` (n, L, F) float32, its feature rows at `lags` samples back within
    its segment (`fsae_wheelload.history.lagged`, as live; ``hist_ok`` False where the window reaches
    an invalid row: the runtime answers those with physics, `fit` skips them), and ``mask`` (n, G), the presence input
    (`row_mask`; `sensor_set` default: everything optional). `dropout` > 0 drops optional groups per
    row (seeded); a row without upright accelerometers takes the segment's "noup" variant, so its
    physics features are the ones a logger without them computes. `upright` forces the upright
    group on (True, where logged) or off (False) for evaluation columns."""
    sset = sensor_set if sensor_set is not None else S.SensorSet(S.MODEL_CORE, tuple(
        c for g in S.MASK_GROUPS for c in S.GROUPS[g]), "all optional")
    rng = np.random.default_rng(seed) if dropout > 0 else None
    keys = ARRAYS + ("seg", "labelled", "history", "mask", "hist_ok")
    parts: dict[str, list] = {k: [] for k in keys}
    lg = np.asarray(lags, np.intp)
    for i, s in enumerate(segments):
        a = s.arrays
        alt = s.variants.get("noup")
        ok = a["valid"].astype(bool)
        rows = np.flatnonzero(ok)[::stride]
        lidx = lag_rows(rows, lg, run_starts(a["run_index"], len(ok))[rows])  # as live: within the run
        lab = np.full(rows.shape, s.labelled) & np.isfinite(a["fz_true"][rows]).all(1)
        if labelled_only:
            rows, lab, lidx = rows[lab], lab[lab], lidx[lab]
        m = row_mask(a["presence"][rows], sset, dropout, rng)
        if upright is not None:
            m[:, UPRIGHT] = m[:, UPRIGHT] if upright else 0.0
        sel = {k: a[k][rows] for k in ARRAYS}
        hist = a["features"][lidx].astype(np.float32)  # == history.lagged(features, lags)[rows]
        no_up = m[:, UPRIGHT] == 0
        if alt is not None and no_up.any():
            for k in ARRAYS:
                sel[k] = np.where(no_up.reshape((-1,) + (1,) * (sel[k].ndim - 1)), alt[k][rows], sel[k])
            hist = np.where(no_up[:, None, None], alt["features"][lidx].astype(np.float32), hist)
        for j, cols in enumerate(GROUP_FEATURES):  # an absent group reads 0, as `model_inputs` writes it
            off = m[:, j] == 0
            if off.any():
                c = np.asarray(cols)
                sel["features"][np.ix_(off, c)] = 0.0
                hist[np.ix_(off, np.arange(len(lags)), c)] = 0.0
        for k in ARRAYS:
            parts[k].append(sel[k])
        parts["seg"].append(np.full(rows.shape, i))
        parts["labelled"].append(lab)
        parts["history"].append(hist)
        parts["mask"].append(m)
        parts["hist_ok"].append(ok[lidx].all(1))
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in parts.items()}


def data_hash(segments: list[Segment]) -> str:
    h = hashlib.sha256()
    for s in sorted(segments, key=lambda s: s.name):
        h.update(f"{s.name}|{s.split}|{s.labelled}|{s.manifest.get('_log_sha', '')}\n".encode())
    return h.hexdigest()[:16]
