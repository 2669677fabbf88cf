"""Segments -> files: simulate batches, write CAN log + truth.npz + manifest.json; datasets; demo log."""

from __future__ import annotations

import hashlib
import itertools
import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fsae_wheelload.engine import EngineConfig, map_tasks
from fsae_wheelload.physics.vehicle import load_vehicle

from .scenarios import SCENARIOS, STYLES, driver_inputs, pad_spec, programme, static_asymmetry
from .sensors import MESSAGES, T0_UNIX, SensorConfig, frames, save_npz, sensor_signals, write_json, write_log
from .vehicle_model import SimConfig, Simulator

REPO = Path(__file__).resolve().parents[2]
PRE_ROLL = 1.0
TRUTH_KEYS = ("x_d", "v_d", "x_a", "fz", "fx", "fy", "accel", "gyro", "speed", "wheel_speed", "upright_accel_z",
              "roll", "pitch", "heave", "pos", "vel", "slip_angle", "slip_ratio", "f_axis", "road", "steer",
              "drive_torque", "brake_torque", "in_range")

CORE_KEYS = ("x_d", "v_d", "x_a", "fz", "fx", "fy", "accel", "gyro", "speed", "wheel_speed", "upright_accel_z",
             "roll", "pitch", "slip_angle", "in_range")
_SIMS: dict[tuple, Simulator] = {}


@dataclass
class Segment:
    vehicle: str  # path to vehicle.toml (as given, relative to the repo root where possible)
    scenario: str
    style: str
    seed: int
    duration: float = 20.0
    name: str = ""
    split: str = "unassigned"
    static_asymmetry: dict | None = None  # set by `simulate` (mm), written to the manifest

    def key(self) -> str:
        return self.name or f"{Path(self.vehicle).parent.name}_{self.scenario}_{self.style}_s{self.seed}"


def code_version() -> str:
    try:
        r = subprocess.run(["git", "describe", "--always", "--tags"], cwd=REPO, capture_output=True, text=True, check=False,
                           timeout=5)
        if r.returncode == 0 and r.stdout.strip():
            return r.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    from importlib.metadata import version

    try:
        return version("fsae-wheelload")
    except Exception:  # noqa: BLE001
        return "unknown"


def _vpath(p: str) -> Path:
    q = Path(p)
    return q if q.is_absolute() or q.exists() else REPO / q


def simulator(vehicle_path: str, rate_hz: float = 1000.0) -> Simulator:
    key = (str(vehicle_path), rate_hz)
    if key not in _SIMS:
        _SIMS[key] = Simulator(load_vehicle(_vpath(vehicle_path)), SimConfig(rate_hz=rate_hz))
    return _SIMS[key]


def simulate(segments: list[Segment], rate_hz: float = 1000.0,
             pad: tuple[int, int, float] | None = None,
             asymmetry: bool = True) -> tuple[Simulator, list[dict[str, np.ndarray]]]:
    """Simulate segments of ONE vehicle (and one duration) as a batch; truth dict per segment.
    Each segment's static asymmetry (`scenarios.static_asymmetry`, off with asymmetry=False) is
    set on it as `static_asymmetry` for its manifest.

    A segment's result depends only on itself and the batch padding (`scenarios.pad_spec`):
    pass the pad spec of a larger group to get exactly that group's results for a subset.
    A segment that loses control (`lost_control`) is redrawn in place (`redraw`: new seed and
    name, same cell and split) and simulated again, so every returned truth is a drivable segment."""
    assert len({s.vehicle for s in segments}) == 1 and len({s.duration for s in segments}) == 1
    sim = simulator(segments[0].vehicle, rate_hz)
    dur = segments[0].duration
    truths: list[dict[str, np.ndarray] | None] = [None] * len(segments)
    todo = list(range(len(segments)))
    for attempt in range(MAX_REDRAWS + 1):
        batch = [segments[i] for i in todo]
        progs = [programme(sim, s.scenario, s.style, s.seed, dur, PRE_ROLL) for s in batch]
        # a redrawn segment's programme may need more road than the group's pad: the larger of both
        pad_b = pad if attempt == 0 or pad is None else tuple(max(a, b) for a, b in zip(pad, pad_spec(progs)))
        drv = driver_inputs(sim, progs, [s.seed for s in batch], [s.style for s in batch], dur, PRE_ROLL, pad_b)
        asym = static_asymmetry(sim, [s.seed for s in batch]) if asymmetry else None
        out = sim.run(drv, dur, pre_roll=PRE_ROLL, asymmetry=asym)
        lost = lost_control(out)
        for b, seg in enumerate(batch):
            seg.static_asymmetry = {
                "cg_offset_y_mm": 0.0 if asym is None else round(float(asym.cg_offset_y[b]) * 1e3, 3),
                "perch_offset_mm": [0.0] * 4 if asym is None else [round(float(x) * 1e3, 3) for x in asym.perch_offset[b]]}
            if not lost[b]:
                truths[todo[b]] = {k: out[k][:, b] for k in TRUTH_KEYS}
        todo = [i for b, i in enumerate(todo) if lost[b]]
        if not todo:
            break
        for i in todo:
            redraw(segments[i])
    if todo:
        raise RuntimeError(f"{', '.join(segments[i].key() for i in todo)}: lost control in {MAX_REDRAWS + 1} draws "
                           f"(|roll| or |pitch| > {LOST_CONTROL_RAD} rad or a non-finite state)")
    return sim, truths  # type: ignore[return-value]


LOST_CONTROL_RAD = 0.35  # 20 deg of body roll or pitch: the car rolled over or spun; no tyre-load data in that
MAX_REDRAWS = 3
REDRAW_SEED_STEP = 1_000_000_007


def lost_control(out: dict[str, np.ndarray]) -> np.ndarray:
    """(B,) True where a simulated segment left the car's operating envelope (rolled over, a non-finite state).

    Its data are not a wheel-load segment (a rollover has zero load on two wheels for the rest of
    the log, then the integrator blows up), so `simulate` redraws it with another seed."""
    rp = np.stack([out["roll"], out["pitch"]], -1)  # (T, B, 2)
    finite = np.isfinite(out["fz"]).all(axis=(0, 2)) & np.isfinite(rp).all(axis=(0, 2))
    return ~finite | (np.abs(np.nan_to_num(rp, nan=np.inf)).max(axis=(0, 2)) > LOST_CONTROL_RAD)


def redraw(seg: Segment) -> None:
    """The same scenario cell with another seed (deterministic), its name following it; the split is kept."""
    old = seg.seed
    seg.seed = old + REDRAW_SEED_STEP
    if seg.name:
        seg.name = seg.name[: seg.name.rfind(f"_{old}")] + f"_{seg.seed}"


def write_segment(out_dir: Path, seg: Segment, sim: Simulator, truth: dict[str, np.ndarray], fmt: str = "blf",
                  clean: bool = False, sensors: SensorConfig | None = None, include_wft: bool = True,
                  log_name: str | None = None, version: str | None = None, write_truth: bool = True) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rate = sim.cfg.rate_hz
    cfg = sensors or SensorConfig(clean=clean)
    biases: dict[str, float] = {}
    sig = sensor_signals(truth, rate, sim.rack_per_steer_signed, seg.seed, cfg, biases)
    t, ids, data = frames(sig, include_wft=include_wft)
    log = out_dir / (log_name or f"can.{fmt}")
    write_log(log, t, ids, data)
    n = truth["fz"].shape[0]
    arrays = {"t": (np.arange(n) / rate).astype(np.float64), "rate_hz": np.array(rate)}
    dec = max(1, round(rate / 100.0))  # diagnostics at 100 Hz, the truth at the internal rate
    arrays.update({k: v for k, v in truth.items() if k in CORE_KEYS})
    arrays["t_diag"] = arrays["t"][::dec]
    arrays.update({f"diag_{k}": v[::dec] for k, v in truth.items() if k not in CORE_KEYS})
    if write_truth:
        save_npz(out_dir / "truth.npz", arrays)
    counts = {m: int(sig[m][0].size) for m in MESSAGES if include_wft or m != "WheelForceTransducer"}
    fz = truth["fz"]
    man = {
        "segment": seg.key(),
        "vehicle": sim.v.name,
        "vehicle_file": str(seg.vehicle),
        "vehicle_hash": sim.v.file_hash,
        "vehicle_file_sha256": hashlib.sha256(_vpath(seg.vehicle).read_bytes()).hexdigest(),
        "scenario": seg.scenario,
        "style": seg.style,
        "seed": seg.seed,
        "duration_s": seg.duration,
        "internal_rate_hz": rate,
        "split": seg.split,
        "code_version": version or code_version(),
        "log": log.name,
        "log_format": log.suffix[1:],
        "t0_unix": T0_UNIX,
        "clean": bool(cfg.clean),
        "sensor_faults": {"dropout_prob": cfg.dropout_prob, "stuck_prob": cfg.stuck_prob, "wft_noise_n": cfg.wft_noise},
        "labelled": bool(include_wft),
        "frames": int(t.size),
        "message_counts": counts,
        "truth_samples": int(n),
        "static_asymmetry": seg.static_asymmetry,
        # every damper pot's constant zero offset (random bias + SensorConfig.damper_offset), mm
        "damper_bias_mm": [round(biases.get(f"damper_{c}", 0.0) * 1e3, 6) for c in ("fl", "fr", "rl", "rr")],
        "stats": {"fz_min": float(fz.min()), "fz_max": float(fz.max()), "speed_mean": float(truth["speed"].mean()),
                  "ay_max": float(np.abs(truth["accel"][:, 1]).max()), "lift_off_fraction": float((fz <= 0).mean())},
    }
    write_json(out_dir / "manifest.json", man)
    return man


# ----------------------------------------------------------------------------- datasets

def vehicle_files(filter_names: list[str] | None = None) -> list[str]:
    out = []
    for p in sorted((REPO / "models").glob("*/vehicle.toml")):
        if filter_names and p.parent.name not in filter_names:
            continue
        try:
            load_vehicle(p)
        except Exception as e:  # noqa: BLE001 - a colleague's file may be mid-edit: skip it, say so
            print(f"skipping {p}: {e}")
            continue
        out.append(str(p.relative_to(REPO)))
    return out


PRESETS = {
    # segments per vehicle x scenario x style (fs_car gets more: the shipped model trains on it)
    "default": {"per_style": 3, "per_style_fs": 4, "duration": 20.0, "scenarios": SCENARIOS},
    "small": {"per_style": 1, "per_style_fs": 1, "duration": 4.0, "scenarios": ("skidpad", "slalom", "rough_road")},
}


SPLIT_FRACTIONS = {"test": 0.15, "val": 0.15}  # the rest trains: 70 / 15 / 15 by segment


def assign_splits(segs: list[Segment], offset: int, seed: int) -> None:
    """70 / 15 / 15 by whole segment over one vehicle's segments, val and test held out in pairs.

    Validation chooses early stopping, windows, calibration and the envelope threshold, so it must
    see every kind of driving the test split holds: a scenario x style cell held out in test is held
    out in val too (stratified by cell). Each scenario's segments are ranked by a seeded
    permutation and paired within a style (ranks 0-1 one style, 2-3 the other, ...; the first
    style alternating between scenarios); the pairs are dealt out rank by rank over the
    scenarios (their order rotated by `offset`, so different vehicles hold out different scenarios
    when there are fewer slots than scenarios), the first of a pair to test and the second to val.
    With 8 segments per scenario (the FS car) every scenario has a test and a validation segment
    of the same style; with 6 (the passenger cars) the held-out scenarios rotate between the cars, and every
    held-out cell keeps a training segment.
    A pair whose split is full gives its place to the other one. Deterministic; the data never depend
    on the split."""
    scenarios = list(dict.fromkeys(s.scenario for s in segs))
    styles = list(dict.fromkeys(s.style for s in segs))
    pairs: list[tuple[tuple[int, int], list[int]]] = []  # ((pair rank, scenario slot), members)
    for si, sc in enumerate(scenarios):
        rng = np.random.default_rng([seed, offset, si])
        per_style = [[i for i, s in enumerate(segs) if s.scenario == sc and s.style == st] for st in styles]
        per_style = [[m[k] for k in rng.permutation(len(m))] for m in per_style]
        first = (si + offset) % len(styles)
        per_style = per_style[first:] + per_style[:first]
        chunks = [[m[k:k + 2] for k in range(0, len(m), 2)] for m in per_style]
        order = [c for group in itertools.zip_longest(*chunks) for c in group if c is not None]
        for r, c in enumerate(order):
            pairs.append(((r, (si - offset) % len(scenarios)), c))
    pairs.sort(key=lambda p: p[0])
    n_test = round(SPLIT_FRACTIONS["test"] * len(segs)) if len(segs) >= 2 else 0
    n_val = round(SPLIT_FRACTIONS["val"] * len(segs)) if len(segs) >= 3 else 0
    for s in segs:
        s.split = "train"
    held = {"test": 0, "val": 0}
    quota = {"test": n_test, "val": n_val}
    for _, members in pairs:
        for i, prefer in zip(members, (("test", "val"), ("val", "test"))):
            sp = next((sp for sp in prefer if held[sp] < quota[sp]), None)
            if sp is not None:
                segs[i].split = sp
                held[sp] += 1


def plan(preset: str, vehicles: list[str], seed: int = 0) -> list[Segment]:
    """All segments of a preset (vehicle x scenario x style x k seeds), splits 70 / 15 / 15 by
    segment within each vehicle (`assign_splits`); deterministic."""
    pr = PRESETS[preset]
    segs = []
    for vi, vp in enumerate(vehicles):
        fs = Path(vp).parent.name == "fs_car"
        k = pr["per_style_fs"] if fs else pr["per_style"]
        own = []
        for si, sc in enumerate(pr["scenarios"]):
            for sti, st in enumerate(STYLES):
                for j in range(k):
                    sd = seed * 1_000_003 + vi * 10007 + si * 101 + sti * 11 + j
                    own.append(Segment(vp, sc, st, sd, pr["duration"]))
        n_test = round(SPLIT_FRACTIONS["test"] * len(own))
        assign_splits(own, vi * max(1, n_test), seed)
        segs += own
    for s in segs:
        s.name = f"{Path(s.vehicle).parent.name}/{s.scenario}/{s.style}_{s.seed}"
    return segs


def _job(segs: list[Segment], out_root: str, fmt: str, rate: float, version: str,
         pad: tuple[int, int, float]) -> list[dict]:
    """One engine task: simulate a sub-batch with its group's pad spec, write its segments."""
    sim, truths = simulate(segs, rate, pad)
    return [write_segment(Path(out_root) / s.name, s, sim, tr, fmt, version=version) for s, tr in zip(segs, truths)]


TASK_FIXED_SEGMENTS = 14.0  # per-task fixed cost (per-step numpy overhead) in segment-equivalents


def _lpt_makespan(costs: list[float], jobs: int) -> float:
    load = [0.0] * max(1, jobs)
    for c in sorted(costs, reverse=True):
        load[load.index(min(load))] += c
    return max(load)


def balanced_tasks(segs: list[Segment], vfiles: list[str], batch: int, jobs: int,
                   rate: float = 1000.0) -> list[tuple[str, list[Segment], tuple[int, int, float]]]:
    """Engine tasks, longest first: (vehicle, segments, pad spec).

    Segments are padded in groups of `batch` per vehicle (this fixes every segment's road, so the
    data do not depend on `jobs`); a group is then split into sub-batches, simulated separately
    with the group's pad spec (identical results), as long as that shortens the longest-first
    schedule on `jobs` workers. Cost model: segments + TASK_FIXED_SEGMENTS per task."""
    groups = []
    for vp in vfiles:
        vs = [s for s in segs if s.vehicle == vp]
        for i in range(0, len(vs), batch):
            g = vs[i:i + batch]
            sim = simulator(vp, rate)
            pad = pad_spec([programme(sim, s.scenario, s.style, s.seed, s.duration, PRE_ROLL) for s in g])
            groups.append([vp, g, pad, 1])  # last: number of parts

    def parts(g):
        k, n = g[3], len(g[1])
        b = -(-n // k)
        return [g[1][i:i + b] for i in range(0, n, b)]

    def costs():
        return [len(p) + TASK_FIXED_SEGMENTS for g in groups for p in parts(g)]

    best = _lpt_makespan(costs(), jobs)
    while jobs > 1:
        g = max(groups, key=lambda g: len(g[1]) / g[3])
        if len(g[1]) // (g[3] + 1) < 4:
            break
        g[3] += 1
        span = _lpt_makespan(costs(), jobs)
        if span >= best:
            g[3] -= 1
            break
        best = span
    tasks = [(g[0], p, g[2]) for g in groups for p in parts(g)]
    tasks.sort(key=lambda t: -len(t[1]))
    return tasks


BUILD_INFO = "build_info.json"  # how this build ran (seconds, engine): kept out of index.json, whose bytes
# (like every segment file's) depend only on the preset, seed, vehicles, format, rate and code version


def build_dataset(preset: str, out: Path, engine: EngineConfig | None = None, vehicles: list[str] | None = None,
                  seed: int = 0, fmt: str = "blf", rate: float = 1000.0, batch: int = 40,
                  progress: bool = True) -> dict:
    """Simulate and write a preset's segments on the offline engine (`fsae_wheelload.engine`: a
    LocalCluster by default, ``EngineConfig(workers=0)`` in this process); returns the index.

    Same arguments -> the same bytes in every file (segment logs, truth, manifests, index.json)
    whatever the engine or its number of workers: the padding groups are fixed by `batch`, the
    split of a group into tasks does not change its data, and the index is sorted. The workers
    write the segment files themselves, so on a remote cluster `out` must be a path they share.
    A failing task is reported and the others go on; the build then raises, without an index."""
    engine = engine or EngineConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    vfiles = vehicle_files(vehicles)
    segs = plan(preset, vfiles, seed)
    version = code_version()
    tasks = [(f"{part[0].name}+{len(part) - 1}", (part, str(out), fmt, rate, version, pad), {})
             for _, part, pad in balanced_tasks(segs, vfiles, batch, engine.n_workers(), rate)]
    t0 = time.time()
    outcomes = map_tasks(_job, tasks, engine, label=f"dataset {preset}", progress=sys.stderr if progress else None)
    failed = [o for o in outcomes if not o.ok]
    if failed:
        raise RuntimeError(f"{out}: {len(failed)} of {len(outcomes)} dataset tasks failed (index.json not written); "
                           f"first: {failed[0].key}: {failed[0].error}")
    mans = sorted((m for o in outcomes for m in o.value), key=lambda m: m["segment"])
    index = {
        "preset": preset, "seed": seed, "code_version": version, "internal_rate_hz": rate,
        "splits": {sp: sum(m["split"] == sp for m in mans) for sp in ("train", "val", "test")},
        "segments": [{"path": m["segment"], "vehicle": m["vehicle"], "scenario": m["scenario"], "style": m["style"],
                      "seed": m["seed"], "split": m["split"], "log": f"{m['segment']}/{m['log']}",
                      "truth": f"{m['segment']}/truth.npz", "duration_s": m["duration_s"]} for m in mans],
    }
    (out / "index.json").write_text(json.dumps(index, indent=2) + "\n")
    info = {"build_seconds": round(time.time() - t0, 1), "engine": engine.describe(), "tasks": len(tasks),
            "task_seconds": [round(o.seconds, 2) for o in outcomes], "finished_unix": round(time.time(), 1)}
    (out / BUILD_INFO).write_text(json.dumps(info, indent=2) + "\n")
    return index


SMALL_SCENARIOS = ("autocross", "slalom", "braking_in_turn", "double_lane_change")


def small_dataset(out: Path, vehicle: str = "models/fs_car/vehicle.toml", n_segments: int = 6,
                  duration: float = 3.0, seed: int = 0, fmt: str = "blf") -> list[dict]:
    """A handful of short simulated segments of one vehicle, for tests and smoke runs of the
    training tools (the same files as `build_dataset`: CAN log + truth.npz + manifest.json).

    Splits: the last four segments val, val, test, test, the rest train; every third train
    segment has no transducer frames (unlabelled). Segments are named ``<vehicle>/seg<i>``.
    One batch: `simulate` needs one vehicle and one duration."""
    out = Path(out)
    if n_segments < 1:
        raise ValueError(f"small_dataset: n_segments must be >= 1, got {n_segments}")
    car = Path(vehicle).parent.name
    splits = (["train"] * max(0, n_segments - 4) + ["val", "val", "test", "test"])[-n_segments:]
    segs = [Segment(vehicle, SMALL_SCENARIOS[i % len(SMALL_SCENARIOS)], STYLES[i % len(STYLES)], seed + i, duration,
                    name=f"{car}/seg{i:03d}", split=sp) for i, sp in enumerate(splits)]
    sim, truths = simulate(segs)
    version = code_version()
    return [write_segment(out / s.name, s, sim, tr, fmt, include_wft=not (s.split == "train" and i % 3 == 2),
                          version=version) for i, (s, tr) in enumerate(zip(segs, truths))]


DEMO_DIR = REPO / "models" / "fs_car" / "demo"


def demo_log(out_dir: Path = DEMO_DIR, seed: int = 7, duration: float = 30.0) -> dict:
    seg = Segment("models/fs_car/vehicle.toml", "autocross", "aggressive", seed, duration, name="autocross_demo",
                  split="demo")
    sim, truths = simulate([seg])
    return write_segment(out_dir, seg, sim, truths[0], "blf", log_name="autocross_demo.blf", write_truth=False)
