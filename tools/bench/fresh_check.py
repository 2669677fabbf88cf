"""FS models on fresh segments that no training saw, and the envelope thresholds on val / fresh / demo.

    python -m tools.bench.fresh_check --models models/fs_car/damper_b_pinn.pt [OTHER.pt ...]
        [--pot-noise-mm 0.02 0.15] [--envelope] [--compare [D0,D1,D2 ...]]
    python -m tools.bench.fresh_check --write-only --pot-noise-mm 0.02 0.15 0.3   # the segments alone

Fresh segments: the FS car, every scenario but standstill x both styles, 30 s each, seeds 95000 + 10 i + j
(the dataset uses 10000-19999 for the FS car), written once under --fresh (default data/fresh) per pot
noise level; 0.02 mm is the dataset's own damper-pot noise, larger values ask how a model trained on it
fares on a noisier logger. Each model is the checkpoint (.pt) beside an exported ONNX file (whose metadata gives the sigma
calibration), run by the torch reference of the exported graph (`tools.train.train.predict`, 32 MC samples, calibrated, blended).
--envelope sweeps the envelope's (d0, d1) on the first model over val, the fresh segments and the demo
log (docs/model.md "History, linear skip and MLP bound" holds the table). --compare scores every model on
val, the fresh segments, the aggressive fresh ones (`aggressive_segments`) and the demo
log, with its own envelope and with each D0,D1,D2 given (inf allowed): never the test split (docs/model.md
"A candidate for one-vehicle models" holds the table).
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

from tools.bench.machine import load_line, machine_line

VEHICLE = "models/fs_car/vehicle.toml"
SCENARIOS = ("skidpad", "acceleration", "autocross", "endurance", "slalom", "double_lane_change", "step_steer",
             "sine_with_dwell", "braking_in_turn", "rough_road")
STYLES = ("smooth", "aggressive")
ENVELOPES = ((0.5, 3.0), (0.25, 2.0), (0.0, 2.0), (0.0, 1.0))
# fresh aggressive FS segments (six rough road, endurance, autocross, double lane change, slalom), never in any split
AGGRESSIVE = tuple(("rough_road", 96000 + i) for i in range(6)) + tuple(
    (sc, 96100 + i) for i, sc in enumerate(("endurance", "autocross", "double_lane_change", "slalom")))


def fresh_segments(root: Path, pot_noise_mm: float) -> Path:
    """Write (once) the fresh FS segments with this damper-pot noise; returns their folder."""
    from tools.sim import generate as gen
    from tools.sim.sensors import SensorConfig, _default_noise

    out = root / f"pot_{pot_noise_mm:g}mm"
    for i, sc in enumerate(SCENARIOS):
        for j, st in enumerate(STYLES):
            d = out / f"{sc}_{st}"
            if (d / "manifest.json").is_file():
                continue
            seg = gen.Segment(VEHICLE, sc, st, 95000 + 10 * i + j, 30.0)
            sim, truth = gen.simulate([seg], 1000.0)
            ch = _default_noise()
            for c in ("fl", "fr", "rl", "rr"):
                ch[f"damper_{c}"] = replace(ch[f"damper_{c}"], noise=pot_noise_mm * 1e-3)
            gen.write_segment(d, seg, sim, truth[0], "blf", sensors=SensorConfig(channels=ch), include_wft=True)
    return out


def aggressive_segments(root: Path) -> Path:
    """Write (once) the fresh aggressive FS segments; returns their folder."""
    from tools.sim import generate as gen

    out = root / "aggr_ood"
    for sc, seed in AGGRESSIVE:
        d = out / f"{sc}_aggressive_{seed}"
        if (d / "manifest.json").is_file():
            continue
        seg = gen.Segment(VEHICLE, sc, "aggressive", seed, 30.0)
        sim, truth = gen.simulate([seg], 1000.0)
        gen.write_segment(d, seg, sim, truth[0], "blf", include_wft=True)
    return out


def offline_sets(loader, data: str, fresh: Path, pot_noise_mm: float = 0.02) -> dict[str, list]:
    """The FS segments a model is judged on outside the bench, loaded: the val split of ``data``, the fresh
    segments, the fresh aggressive ones and the demo log (never the test split)."""
    from tools.train import data as D

    def load(segs):
        for s in segs:
            loader.load(s)
        return segs

    def folder(path):
        return load(D.discover(path, D.SplitRules.from_args(test=["*"])))
    return {"val": load([s for s in D.select(D.discover(data), "fs_car") if s.split == "val"]),
            "fresh": folder(fresh_segments(fresh, pot_noise_mm)), "aggressive, fresh": folder(aggressive_segments(fresh)),
            "demo log": folder("models/fs_car/demo")}


def load_net(path: Path, d0: float | None = None, d1: float | None = None, d2: float | None = None,
             linear_target: bool | None = None):
    """The DamperBPINN of a training checkpoint with the sigma calibration of the ONNX file beside it
    (the checkpoint is saved at the best val step, before `calibrate`), optionally with other
    envelope thresholds, or with the linear blend target switched on or off (the same MLP weights; a
    switched-on target without one in the checkpoint starts at zero: fit it with `ridge_skip`)."""
    import json

    import torch

    from fsae_wheelload.onnx_model import read_metadata
    from tools.train.network import DamperBPINN, ModelConfig, Normalisation
    from tools.train.train import set_calibration

    ck = torch.load(path, weights_only=False)
    cfg = ModelConfig(**{k: (tuple(tuple(x) for x in v) if k == "group_features" else
                             tuple(v) if isinstance(v, list) else v) for k, v in ck["cfg"].items()})
    if linear_target is not None:
        cfg = replace(cfg, linear_target=linear_target)
    norm = Normalisation(**ck["norm"])
    if d0 is not None:
        norm.env_d0, norm.env_d1 = d0, d1
    if d2 is not None:
        norm.env_d2 = d2
    net = DamperBPINN(cfg, norm)
    state = {k: v for k, v in ck["state"].items() if net.skip is not None or not k.startswith("skip.")}
    net.load_state_dict(state, strict=linear_target is None)
    onnx = Path(path).with_suffix(".onnx")
    if not onnx.is_file():
        raise SystemExit(f"{path}: no {onnx.name} beside it, whose metadata holds the sigma calibration")
    cal = json.loads(read_metadata(onnx)["calibration"])
    set_calibration(net, cal["cal_model"], cal["cal_phys"], (cal.get("sig_map_x", []), cal.get("sig_map_y", [])))
    return net.eval()


def stacks(sets: dict[str, list], lags) -> dict[str, dict]:
    from fsae_wheelload import sensor_set as S
    from fsae_wheelload.physics.vehicle import load_vehicle
    from tools.train import data as D

    ss = S.from_vehicle(load_vehicle(VEHICLE))
    out = {}
    for name, segs in sets.items():
        d = D.stack([s for s in segs if s.has_truth], labelled_only=False, lags=lags, sensor_set=ss)
        ok = np.isfinite(d["fz_true"]).all(1)
        out[name] = {k: (v[ok] if isinstance(v, np.ndarray) and v.shape[:1] == ok.shape else v) for k, v in d.items()}
    return out


def scores(net, d: dict) -> tuple[float, float, float, int, int]:
    """(RMSE, physics RMSE, 95 % coverage, segments worse than physics, segments)."""
    from tools.train.train import predict

    m, s = predict(net, d, "linkage", k=32)
    y, p, seg = d["fz_true"], d["fz_phys"], d["seg"]
    rm = lambda a, k=slice(None): float(np.sqrt(np.mean((a[k] - y[k]) ** 2)))
    ids = np.unique(seg)
    worse = sum(rm(m, seg == i) > rm(p, seg == i) for i in ids)
    return rm(m), rm(p), float(np.mean(np.abs(m - y) <= 1.959964 * s)), int(worse), len(ids)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", nargs="+", type=Path, default=[Path("models/fs_car/damper_b_pinn.pt")],
                    help="training checkpoints (.pt, written beside the ONNX by tools.train)")
    ap.add_argument("--pot-noise-mm", nargs="+", type=float, default=[0.02])
    ap.add_argument("--fresh", type=Path, default=Path("data/fresh"))
    ap.add_argument("--data", default="data/sim", help="the dataset (val split, for --envelope)")
    ap.add_argument("--cache", default="data/train_cache", help="decoded-segment cache")
    ap.add_argument("--envelope", action="store_true", help="sweep (d0, d1) on the first model")
    ap.add_argument("--compare", nargs="*", metavar="D0,D1,D2", default=None, type=_thresholds,
                    help="score each model on val / fresh / aggressive fresh / demo with its own envelope and with "
                         "each D0,D1,D2 given (e.g. 0,1,inf)")
    ap.add_argument("--write-only", action="store_true",
                    help="only write the fresh segments (e.g. for `python -m tools.bench.fit_pot_noise --check`)")
    a = ap.parse_args(argv)
    if a.write_only:
        for noise in a.pot_noise_mm:
            print(fresh_segments(a.fresh, noise))
        return 0
    from fsae_wheelload import sensor_set as S
    from fsae_wheelload.physics.vehicle import load_vehicle
    from tools.train import data as D
    from tools.train.__main__ import lut_for

    for m in a.models:
        if not m.is_file():
            raise SystemExit(f"{m}: checkpoint not found (tools.train writes <model>.pt beside --out)")
    print(f"{machine_line()}; {load_line()}")
    veh = load_vehicle(VEHICLE)
    loader = D.Loader(veh, lut_for(veh, None), a.cache, sensor_set=S.from_vehicle(veh))
    lags = load_net(a.models[0]).cfg.lags

    def segs_of(path, split="test"):
        sg = D.discover(path, D.SplitRules.from_args(**{split: ["*"]}))
        for s in sg:
            loader.load(s)
        return sg
    print("| model | pot noise | RMSE | physics-only | coverage | segments worse than physics |")
    print("|---|---|---|---|---|---|")
    for noise in a.pot_noise_mm:
        fresh = segs_of(fresh_segments(a.fresh, noise))
        for m in a.models:
            net = load_net(m)  # each model with its own history lags
            r, p, c, w, n = scores(net, stacks({"fresh": fresh}, net.cfg.lags)["fresh"])
            print(f"| {m} | {noise:g} mm | {r:.1f} N | {p:.1f} N | {c:.3f} | {w} of {n} |", flush=True)
    if a.envelope:
        segs = [s for s in D.select(D.discover(a.data), "fs_car") if s.split == "val"]
        for s in segs:
            loader.load(s)
        sets = stacks({"val": segs, "fresh": segs_of(fresh_segments(a.fresh, a.pot_noise_mm[0])),
                       "demo": segs_of("models/fs_car/demo")}, lags)
        print("\n| d0, d1 | val | fresh | demo log |\n|---|---|---|---|")
        for d0, d1 in ENVELOPES:
            net = load_net(a.models[0], d0, d1)
            cells = [f"{scores(net, d)[0]:.1f} N" for d in sets.values()]
            print(f"| {d0:g}, {d1:g} | " + " | ".join(cells) + " |", flush=True)
    if a.compare is not None:
        compare(a, loader)
    return 0


def _thresholds(text: str) -> tuple[float, float, float]:
    """'D0,D1,D2' -> envelope thresholds (argparse type: a bad value is a usage error before any work)."""
    try:
        d0, d1, d2 = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected D0,D1,D2 (three numbers, inf allowed), e.g. 0,1,inf"
                                         ) from None
    if not 0 <= d0 < d1 <= d2:
        raise argparse.ArgumentTypeError(f"{text!r}: expected 0 <= D0 < D1 <= D2")
    return d0, d1, d2


def compare(a, loader) -> None:
    """RMSE (physics-only) / 95 % coverage / segments worse than physics per model and envelope, on
    data no split of the bench tests on."""
    envs = [None, *a.compare]
    raw = offline_sets(loader, a.data, a.fresh, a.pot_noise_mm[0])
    print("\n| model | d0, d1, d2 | " + " | ".join(raw) + " |\n|---|---|" + "---|" * len(raw))
    by_lags: dict = {}
    for m in a.models:
        for env in envs:
            net = load_net(m, *env) if env else load_net(m)
            lags = tuple(net.cfg.lags)
            if lags not in by_lags:
                by_lags[lags] = stacks(raw, lags)
            n = net.norm
            cells = []
            for d in by_lags[lags].values():
                r, p, c, w, k = scores(net, d)
                cells.append(f"{r:.1f} ({p:.1f}) / {c:.3f} / {w} of {k}")
            print(f"| {m} | {n.env_d0:g}, {n.env_d1:g}, {n.env_d2:g}{'' if env else ' (own)'} | "
                  + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
