"""python -m tools.train --data data/sim --vehicle models/fs_car/vehicle.toml --out models/fs_car/damper_b_pinn.onnx

Reads every segment of the vehicle through the runtime's decoder, trains the Damper-B-PINN
(negative ELBO, early stopping on the validation split), exports it to ONNX and writes the
model card beside it.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from fsae_wheelload import metrics
from fsae_wheelload import sensor_set as S
from fsae_wheelload.cli.common import fraction, guard, positive_int
from fsae_wheelload.features import ModelInputs
from fsae_wheelload.fused import file_sha256, fused_path
from fsae_wheelload.history import DEFAULT_LAGS
from fsae_wheelload.onnx_model import OnnxBackend, lut_hash
from fsae_wheelload.physics.equilibrium import LinkageModel
from fsae_wheelload.physics.lut import lut_for
from fsae_wheelload.physics.vehicle import load_vehicle

from . import data as D
from .export import export_onnx
from .physics_graph import BANK_SAMPLES, export_fused
from .train import TrainConfig, default_config, fit

PROG = "python -m tools.train"


# Below this many labelled train segments tools.train warns about the linear blend target (docs/model.md).
LINEAR_TARGET_MIN_SEGMENTS = 20


def _sigma_map_text(n, cal: dict) -> str:
    """The sigma-level check and map (sigma -> factor at its knots), for the model card."""
    from tools.train.train import SIGMA_MAP_BAND
    levels = cal.get("sigma_levels") or []
    if not levels:
        return "no sigma-level check (too few val rows)"
    lo, hi = SIGMA_MAP_BAND
    seen = ", ".join(f"{s:.1f} N: {c:.3f}" for s, c in levels)
    head = (f"then the coverage per sigma level (val rows in {len(levels)} equal-count bins of sigma, all corners; "
            f"bin median: coverage): {seen}")
    if not n.sig_map_x:
        return head + f", all in [{lo}, {hi}]: no sigma-level map"
    pts = ", ".join(f"{math.exp(x / 2):.1f} N x {math.exp((y - x) / 2):.3f}" for x, y in zip(n.sig_map_x, n.sig_map_y))
    return (head + f"; a level outside [{lo}, {hi}] gets the factor that makes it 95 % (1 inside), sigma' = sigma x "
            f"factor interpolated in ln sigma between the bins' medians, the end factors beyond them, sigma' never "
            f"falling as sigma rises: {pts}")


def _target_fade(n) -> str:
    if math.isinf(n.env_d2):
        return ("never faded to physics-only (d2 infinite: a one-vehicle model runs on its own car only, so far "
                "outside means harder driving, not a new car)")
    return f"faded to physics-only by w2 = clip((d - {n.env_d1}) / ({n.env_d2} - {n.env_d1}), 0, 1)"


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0],
                                epilog="Training data layout, manifest keys and split rules: docs/training_data.md")
    p.add_argument("--data", default="data/sim",
                   help="folder of segments: manifest.json + CAN log (the simulator's), or plain CAN logs "
                        "(optionally under train/ val/ test/)")
    p.add_argument("--train", action="append", metavar="GLOB",
                   help="logs (glob on the path relative to --data, repeatable) of the train split")
    p.add_argument("--val", action="append", metavar="GLOB", help="logs of the validation split")
    p.add_argument("--test", action="append", metavar="GLOB", help="logs of the test split")
    p.add_argument("--split", action="append", metavar="FILE=SPLIT",
                   help="one log's split (train, val or test); repeatable")
    p.add_argument("--vehicle", default="models/fs_car/vehicle.toml")
    p.add_argument("--lut", default=None, help="lookup table (default: beside vehicle.toml)")
    p.add_argument("--out", default="models/fs_car/damper_b_pinn.onnx")
    p.add_argument("--card", default=None, help="model card path (default: model_card.md beside --out)")
    p.add_argument("--labelled-fraction", type=fraction, default=None)
    p.add_argument("--epochs", type=float, default=None, help="passes over the training rows (default: step budget)")
    p.add_argument("--max-steps", type=positive_int, default=TrainConfig.max_steps,
                   help="safety cap on optimisation steps (training stops on val convergence first)")
    p.add_argument("--max-minutes", type=float, default=None,
                   help="optional wall-clock cut-off (off by default: it makes the model depend on the machine)")
    p.add_argument("--physics-weight", type=float, default=TrainConfig.physics_weight,
                   help="multiplier of the physics likelihood in the ELBO (0 = data only)")
    p.add_argument("--physics-sigma", default=TrainConfig.physics_sigma,
                   help="sigma_phy of the physics likelihood: 'learned' (never below the empirical-Bayes value), "
                        "'empirical' (RMS of physics - truth on labelled train rows) or a number in N")
    p.add_argument("--lags", default=",".join(str(x) for x in DEFAULT_LAGS),
                   help="history lags in Dampers samples, starting at 0 (e.g. 0,5,10,25,50)")
    p.add_argument("--channel-dropout", type=float, default=TrainConfig.channel_dropout,
                   help="per-row probability of dropping each optional channel group in training")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stride", type=positive_int, default=2, help="use every n-th 500 Hz window for training")
    p.add_argument("--threads", type=positive_int, default=2)
    p.add_argument("--hidden", default="64,64")
    p.add_argument("--noise-sigma", type=float, default=1.0)
    p.add_argument("--linear-skip", action=argparse.BooleanOptionalAction, default=None,
                   help="a linear path from the input to the residual beside the MLP, the blend target outside the "
                        "envelope (ModelConfig.linear_skip; default: on for a one-vehicle model, off with --all-vehicles: "
                        "train.ONE_VEHICLE, docs/model.md)")
    p.add_argument("--linear-target", action=argparse.BooleanOptionalAction, default=None,
                   help="outside the training envelope blend toward physics + a ridge on the physics residual "
                        "instead of physics-only (ModelConfig.linear_target; default: on for a one-vehicle model, "
                        "off with --all-vehicles, where it is an error: docs/model.md \"Linear blend target\")")
    p.add_argument("--mlp-bound", type=float, default=None,
                   help="soft bound B of the MLP's residual, B tanh(o / B), in residual-scale units (0 = off; "
                        "default: default_config's)")
    p.add_argument("--skip-fit", choices=("ridge", "ridge_tuned", "sgd"), default=TrainConfig.skip_fit,
                   help="how --linear-skip is fitted: ridge in closed form before the MLP, frozen (ridge) or "
                        "trained on from there (ridge_tuned), or from zero with the MLP (sgd)")
    p.add_argument("--n-samples", type=positive_int, default=32)
    p.add_argument("--all-vehicles", action="store_true", help="also train on segments of other vehicles")
    p.add_argument("--cache", default=None, help="decoded-segment cache (default: train_cache/ beside --out)")
    p.add_argument("--checkpoint", default=None, help="training checkpoint (default: <--out>.pt beside --out)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    try:
        a.hidden_sizes = tuple(int(h) for h in a.hidden.split(","))
    except ValueError:
        a.hidden_sizes = ()
    if not a.hidden_sizes or min(a.hidden_sizes) < 1:
        p.error(f"argument --hidden: expected comma-separated positive layer widths, got {a.hidden!r}")
    out = Path(a.out)
    a.cache = a.cache if a.cache is not None else str(out.parent / "train_cache")
    a.checkpoint = a.checkpoint if a.checkpoint is not None else str(out.with_suffix(".pt"))
    if a.linear_target and a.all_vehicles:
        p.error("--linear-target needs a model of one vehicle: a linear fit to several cars extrapolates "
                "badly on each (docs/model.md \"Linear blend target\"); drop --all-vehicles or --linear-target")
    return a


def load_splits(args, vehicle, lut) -> tuple[list, dict]:
    rules = D.SplitRules.from_args(args.train, args.val, args.test, args.split)
    segs = D.discover(args.data, rules)
    if not args.all_vehicles:
        segs = D.select(segs, vehicle.path.parent.name)
    if not segs:
        raise D.DataError(f"{args.data}: no segments of vehicle {vehicle.path.parent.name} "
                          "(manifest 'vehicle'; --all-vehicles trains on every vehicle)")
    by = {k: [s for s in segs if s.split == k] for k in D.SPLITS}
    for k in ("train", "val"):
        if not by[k]:
            raise D.DataError(f"{args.data}: no {k} segments ({', '.join(f'{n} {len(v)}' for n, v in by.items())}); "
                              "training needs train and val (early stopping)")
    loader = D.Loader(vehicle, lut, args.cache, sensor_set=S.from_vehicle(vehicle))
    for s in segs:
        loader.load(s)
    if not any(s.has_truth for s in by["train"]):
        raise D.DataError(f"{args.data}: no train segment has WheelForceTransducer frames (labels)")
    segs = D.apply_labelled_fraction(segs, args.labelled_fraction, args.seed)
    return segs, by


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    torch.set_num_threads(args.threads)
    t0 = time.time()
    vehicle = load_vehicle(args.vehicle)
    lut = lut_for(vehicle, args.lut)
    segs, by = load_splits(args, vehicle, lut)
    sset = S.from_vehicle(vehicle)
    lags = tuple(int(x) for x in args.lags.split(","))
    tr = D.stack(by["train"], stride=args.stride, lags=lags, sensor_set=sset, dropout=args.channel_dropout,
                 seed=args.seed)
    va = D.stack(by["val"], stride=args.stride * 2, lags=lags, sensor_set=sset, dropout=args.channel_dropout,
                 seed=args.seed + 1)
    print(f"data: {len(segs)} segments ({', '.join(f'{k} {len(v)}' for k, v in by.items())}); "
          f"train rows {len(tr['t'])} ({int(tr['labelled'].sum())} labelled), val rows {len(va['t'])} "
          f"[{time.time() - t0:.0f} s]", flush=True)
    hidden = args.hidden_sizes
    n_lab = sum(1 for s in segs if s.split == "train" and s.labelled and s.has_truth)
    extra = {k: v for k, v in (("mlp_bound", args.mlp_bound), ("linear_skip", args.linear_skip),
                               ("linear_target", args.linear_target)) if v is not None}
    cfg = default_config(one_vehicle=not args.all_vehicles, hidden=hidden, noise_sigma=args.noise_sigma, lags=lags,
                         **extra)
    if cfg.linear_target and n_lab < LINEAR_TARGET_MIN_SEGMENTS:
        print(f"warning: the linear blend target is fitted on {n_lab} labelled train segments (fewer than "
              f"{LINEAR_TARGET_MIN_SEGMENTS}): with 6 of them, one bench seed of three extrapolated to a 5.5 kN error "
              "on rough road (docs/model.md \"Why the issue-9 targets are missed\"); consider --no-linear-skip "
              "--no-linear-target --mlp-bound 0 (the linear part out of the model)",
              file=sys.stderr, flush=True)
    steps = args.max_steps if args.epochs is None else int(args.epochs * len(tr["t"]) / 512)
    tc = TrainConfig(max_steps=steps, max_minutes=args.max_minutes, seed=args.seed,
                     physics_weight=args.physics_weight, physics_sigma=args.physics_sigma,
                     channel_dropout=args.channel_dropout, skip_fit=args.skip_fit)
    net, hist = fit(cfg, tr, va, tc, progress=not args.no_progress, checkpoint=args.checkpoint)
    cal = hist.get("calibration") or {}
    if cal:
        print(f"calibrated on val: coverage {cal['val_coverage']:.3f}, RMSE {cal['val_rmse_blended']:.1f} N "
              f"as exported (physics-only {cal['val_rmse_physics']:.1f} N)", flush=True)
    if hist.get("skip"):
        k = hist["skip"]
        what = "linear blend target" if cfg.linear_target else "linear skip"
        print(f"{what} by ridge (lambda {k['lambda']:.0e}, {'frozen' if k['frozen'] else 'trained on'}): "
              f"val RMSE linkage + skip {k['val_rmse_skip']:.1f} N (linkage {k['val_rmse_linkage']:.1f} N)", flush=True)
    dhash = D.data_hash(segs)
    export_onnx(net, args.out, n_samples=args.n_samples, vehicle_hash=vehicle.file_hash, lut_hash=lut_hash(lut),
                training_data_hash=dhash, extra={"version": f"damper_b_pinn-{dhash}-s{args.seed}",
                                                 "vehicle": vehicle.name}, sensor_set=sset)
    size = Path(args.out).stat().st_size
    # The fused per-trigger graph (physics + this network + a constant noise bank), written beside it.
    try:
        fused = export_fused(args.out, LinkageModel(vehicle, lut), n_samples=min(BANK_SAMPLES, args.n_samples),
                             seed=args.seed)
        print(f"exported {fused} (fused per-trigger graph, network sha256 {file_sha256(args.out)})", flush=True)
    except ValueError as e:  # a network the physics graph cannot feed yet: the runtime keeps the reference path
        stale = fused_path(args.out)
        stale.unlink(missing_ok=True)  # never leave a fused file of an older network beside the new one
        print(f"fused per-trigger graph not written ({e}); the runtime uses the reference path", flush=True)
    print(f"exported {args.out} ({size / 1024:.0f} KiB), {hist['steps']} steps, {hist['stopped']}, "
          f"best val RMSE {hist['best_val_rmse']:.1f} N [{time.time() - t0:.0f} s]", flush=True)
    test = evaluate_test(args.out, vehicle, lut, by["test"], args.seed, lags=lags, sensor_set=sset)
    card = Path(args.card) if args.card else Path(args.out).with_name("model_card.md")
    write_card(card, args, vehicle, lut, segs, by, tr, cfg, tc, hist, test, dhash, size, time.time() - t0,
               net.norm, sset)
    print(f"wrote {card}; test RMSE {test.get('rmse', float('nan')):.1f} N "
          f"(physics {test.get('rmse_phys', float('nan')):.1f} N), coverage {test.get('coverage', float('nan')):.3f}")
    return 0


def evaluate_test(path, vehicle, lut, test_segs, seed, lags=DEFAULT_LAGS, sensor_set=None, upright=None) -> dict:
    """The exported model on the test segments through OnnxBackend (what the runtime runs),
    as the vehicle's logger sees them (`sensor_set`; `upright` forces that group on/off)."""
    segs = [s for s in test_segs if s.has_truth]
    if not segs:
        return {}
    be = OnnxBackend(path, vehicle, lut, seed=seed)
    d = D.stack(segs, labelled_only=False, lags=lags, sensor_set=sensor_set, upright=upright)
    ok = np.isfinite(d["fz_true"]).all(1)
    d = {k: v[ok] for k, v in d.items()}
    means, sigmas, envs = [], [], []
    for i in range(0, len(d["t"]), 8192):
        sl = slice(i, i + 8192)
        mi = ModelInputs(d["features"][sl], d["dpc_now"][sl], d["dpc_prev"][sl], d["fz_phys"][sl], d["valid"][sl],
                         d["mask"][sl], d["history"][sl])
        o = be.predict(mi)
        means.append(o.mean), sigmas.append(o.sigma), envs.append(o.envelope)
    m, s, y = np.concatenate(means), np.concatenate(sigmas), d["fz_true"]
    env = np.concatenate(envs)
    return {"rmse": float(np.sqrt(np.mean(metrics.rmse(m, y) ** 2))),
            "rmse_corner": metrics.rmse(m, y).tolist(),
            "max_error": float(np.mean(metrics.max_error_mean_over_segments(m, y, d["seg"]))),
            "rmse_phys": float(np.sqrt(np.mean(metrics.rmse(d["fz_phys"], y) ** 2))),
            "coverage": float(np.mean(metrics.coverage_95(m, s, y))),
            "mean_sigma": float(np.mean(metrics.mean_sigma(s, y))),
            "nll": float(np.mean(metrics.gaussian_nll(m, s, y))), "rows": len(y), "segments": len(segs),
            "envelope_fraction": float(np.mean(env)),
            "per_segment": [(segs[i].name, float(np.sqrt(np.mean((m[d["seg"] == i] - y[d["seg"] == i]) ** 2))),
                             float(np.sqrt(np.mean((d["fz_phys"][d["seg"] == i] - y[d["seg"] == i]) ** 2))),
                             float(np.max(y[d["seg"] == i])),
                             float(np.mean(np.abs(m - y)[d["seg"] == i] <= 1.959964 * s[d["seg"] == i])),
                             float(np.mean(env[d["seg"] == i])))
                            for i in range(len(segs)) if np.any(d["seg"] == i)]}


def _provenance(data: str) -> list[str]:
    """One card line naming the simulator preset that built `data` (from its index.json), if any."""
    idx = Path(data) / "index.json"
    try:
        m = json.loads(idx.read_text())
    except (OSError, ValueError):
        return []
    return [(f"* Dataset: `{idx}` says preset `{m.get('preset', '?')}`, seed {m.get('seed', '?')}, simulator code "
            f"{m.get('code_version', '?')}, {len(m.get('segments', []))} segments of all vehicles "
            f"(splits {m.get('splits', {})}); built by `python -m tools.sim dataset --preset "
            f"{m.get('preset', '?')} --out {data}`.")]


def write_card(card: Path, args, vehicle, lut, segs, by, tr, cfg, tc, hist, test, dhash, size, seconds,
               net_norm=None, sset=None) -> None:
    cmd = "python -m tools.train " + " ".join(sys.argv[1:]) if sys.argv[0].endswith(("tools/train", "__main__.py")) \
        else f"python -m tools.train --data {args.data} --vehicle {args.vehicle} --out {args.out}"
    styles = {}
    for s in segs:
        styles.setdefault(s.split, {}).setdefault(s.style, 0)
        styles[s.split][s.style] += 1
    f = lambda x: "n/a" if x is None else f"{x:.1f}"
    sk = hist.get("skip") or {}  # the ridge's fit (ridge_skip.fit_skip_ridge), when the model has a linear part
    ridge = ("the ridge solution on the first layer's input (normalised history window + mask) for the training "
             "residual, fitted in closed form")
    penalty = f"penalty {sk.get('lambda', float('nan')):.0e} chosen on val and train segments held out"
    extrapolates = "extrapolates as the linear dynamics it fits do and the MLP does not"
    lines = [
        "# Model card: Damper-B-PINN wheel-load estimator", "",
        (f"Generated by `{cmd}` in {seconds / 60:.1f} min on {platform.machine()} "
        f"({torch.get_num_threads()} torch threads). File `{args.out}`, {size / 1024:.0f} KiB, one ONNX file "
        "(opset 17), run by `fsae_wheelload.onnx_model.OnnxBackend` with onnxruntime only."), "",
        "## What it does", "",
        ("Per 500 Hz damper trigger it estimates the vertical load Fz of each wheel and its predictive sigma. "
        "Inputs are the runtime's `features.model_inputs` (sensor channels + the linkage physics: Fz, damper-axis "
        "force, geometry gain, wheel travel) at the history lags, the DPC state x_t and x_{t-1}, the physics Fz "
        "and the presence mask of the optional channel groups."), "",
        "## Sensor set (what the model was trained for)", "",
        f"* From `[logger]` of `{vehicle.path}` (`fsae_wheelload.sensor_set`), written into the ONNX metadata:",
        f"  required {', '.join(sset.required)};",
        f"  optional {', '.join(sset.optional) or '(none)'};",
        (f"  absent (blanked before the physics and the features, even where a log has them): "
         f"{', '.join(sorted(c for g in S.MASK_GROUPS for c in S.GROUPS[g] if c not in sset.channels)) or '(none)'}."),
        (f"* Channel dropout: each optional group is dropped on a random {tc.channel_dropout:.0%} of the training rows "
         "(presence-mask column 0, its features 0), so the model's 'absent' path is trained; the runtime takes it "
         "when an optional channel is missing or goes stale mid-run (the row stays MODEL), and never runs the model "
         "when a required channel is stale (PHYSICS_FALLBACK / DEGRADED with the channel's bit)."), "",
        "## Design (see docs/model.md for the full derivation)", "",
        (f"* History: the feature rows at lags {list(cfg.lags)} Dampers samples "
         f"({max(cfg.lags) * 2} ms at 500 Hz), flattened into the first layer (`fsae_wheelload.history`, the same "
         "ring live and lagged arrays offline)."),
        (f"* Main MLP {list(cfg.hidden)} (SiLU) over normalised features; FiLM (gamma, beta) from the DPC module "
        f"on every hidden layer; NS-Dropout (sigma = {cfg.noise_sigma}) after every hidden layer; mean-field "
        f"Gaussian (Bayesian) output layer with prior N(0, {cfg.prior_sigma}^2) and analytic KL."),
        ("* Output: Fz = Fz_linkage + s * r (residual on the linkage statics, s = per-corner std of the training "
        "residual) and an aleatoric log-variance. Residual rather than direct: the statics already explains "
        "most of the load variance and all of its geometry; the network only has to learn what a quasi-static "
        "model leaves out (unsprung inertia without upright accelerometers, tyre-force share errors, damper "
        "hysteresis/friction)."),
        *([(f"* Linear skip: r = x W_s + b_s + MLP, with W_s, b_s {ridge} before the MLP ({penalty}; "
             f"{'frozen' if tc.skip_fit == 'ridge' else 'trained on'}; val RMSE of linkage + skip alone "
             f"{sk.get('val_rmse_skip', float('nan')):.1f} N). The MLP learns what it leaves.")]
          if cfg.linear_skip and tc.skip_fit != "sgd" and not cfg.linear_target else []),
        *([(("* Linear part (skip and blend target): " if cfg.linear_skip else "* Linear blend target: ")
            + f"W_s, b_s, {ridge} ({penalty}; val RMSE of linkage + this linear part alone "
            f"{sk.get('val_rmse_skip', float('nan')):.1f} N). It is "
            + ("in the MLP's residual, frozen (r = x W_s + b_s + MLP): the MLP learns what it leaves, and outside "
               f"the training envelope the estimate is this linear part, which {extrapolates}. " if cfg.linear_skip
               else "not in the MLP's residual (the MLP is trained exactly as without it): it is only the estimate "
               f"outside the training envelope, where it {extrapolates}. ")
            + "It is clipped per corner to the residual range of the labelled training rows ("
            + ", ".join(f"{c} {lo:.0f}…{hi:.0f} N" for c, (lo, hi) in zip(("FL", "FR", "RL", "RR"), sk.get("bound_N", [])))
            + "), so a ridge fitted on few segments cannot extrapolate to kilonewtons.")]
          if cfg.linear_target else []),
        *([(f"* MLP bound: its residual is B tanh(o / B), B = {cfg.mlp_bound:g} s (chosen on val): rows unlike any "
            "in training cannot make it put out kN.")] if cfg.mlp_bound > 0 else []),
        ("* Physics residual at collocation points (all training rows, unlabelled segments included): "
        "(Fz_i - Fz_linkage_i)/sigma_link_i per corner and the whole-car vertical balance "
        "(sum Fz - (m a_z + downforce))/sigma_vert, Gaussian NLL x physics weight "
        f"{tc.physics_weight:g}, sigma_phy {tc.physics_sigma}"
        + (" (learned with the network, never below its empirical-Bayes start: where the prior is systematically wrong "
           "sigma_phy grows and its pull shrinks)" if tc.physics_sigma == "learned" else "")
        + f"; final sigma_link = {[round(x, 1) for x in (hist.get('sigma_link') or [])]} N, sigma_vert = "
        f"{f(hist.get('sigma_vert'))} N."),
        (f"* Prediction: {args.n_samples} MC samples (NS-Dropout noise + local-reparameterisation noise, drawn "
        "by the caller with a seeded numpy Generator and fed as graph inputs); sigma = sqrt(var of samples + "
        "mean aleatoric variance + sigma_data^2)."),
        (f"* Live path: `{fused_path(args.out).name}` is this network wrapped with the linkage "
         f"physics, the history (past rows from the runtime's ring) and the presence mask in one ONNX graph "
         f"(`tools.train.physics_graph`, parity-tested against the numpy reference), "
         f"with the MC noise as a constant bank of {min(BANK_SAMPLES, args.n_samples)} draws (numpy default_rng({args.seed})) fixed "
         "at export and shared by every row and trigger: the estimate is a deterministic function of the "
         "inputs (no MC jitter between triggers); its `network_sha256` ties it to this file, and the runtime "
         "keeps the reference path if they disagree.")
        if fused_path(args.out).is_file() else "* Live path: no fused per-trigger graph (the physics graph cannot feed "
        "this network yet): the reference path (features.model_inputs + OnnxBackend).", "",
        "## Training envelope and calibration", "",
        ("* Envelope (train rows only): per feature the [min, max] of the normalised training values; the distance "
         "d of a row is the largest excess beyond that range, in training standard deviations, over the history "
         "window and the features the row uses. The graph blends toward a target t with weight "
         f"w = clip((d - {net_norm.env_d0}) / ({net_norm.env_d1} - {net_norm.env_d0}), 0, 1): mean = (1 - w) model + "
         "w t, variance = the mixture's (physics band for t), sigma never below the model's and widened by "
         f"(1 + {net_norm.env_widen} w); StaleInputs bit 12 (ENVELOPE) is set where w > 0. "
         + (("t is the linear blend target (physics + the ridge above"
             + (", the same clipped linear part the MLP's residual carries" if cfg.linear_skip else "")
             + f"), {_target_fade(net_norm)}; the variance still uses the physics band.")
            if cfg.linear_target and cfg.residual else
            (f"t is the model's linear part (physics + the ridge skip), which extrapolates as the linear dynamics it "
             f"fits do, faded to physics-only by w2 = clip((d - {net_norm.env_d1}) / ({net_norm.env_d2} - "
             f"{net_norm.env_d1}), 0, 1) far outside (a car unlike the training cars)."
             if cfg.linear_skip and cfg.residual else "t is physics-only."))),
        ("* Sigma calibration: split conformal on the val split, per corner: the factor that makes "
         "|error| <= 1.96 sigma hold on 95 % of the labelled val rows, first for the physics band "
         f"(floor {net_norm.phys_floor:g} N + {net_norm.phys_rel:g} |Fz|, used in the blend), then for the model's "
         f"MC sigma. Factors: model {[round(x, 3) for x in net_norm.cal_model]}, physics "
         f"{[round(x, 3) for x in net_norm.cal_phys]}; "
         + _sigma_map_text(net_norm, hist.get("calibration") or {}) + "; val coverage after calibration "
         f"{(hist.get('calibration') or {}).get('val_coverage', float('nan')):.3f}, val rows outside the envelope "
         f"{(hist.get('calibration') or {}).get('val_envelope_fraction', float('nan')):.3f}."), "",
        "## Data", "",
        (f"* Source: `{args.data}` ({len(segs)} segments of vehicle `{vehicle.name}`"
        f"{'' if not args.all_vehicles else ', all vehicles'}), read with read_log -> decode_bulk -> "
        "windows_from_streams -> model_inputs."),
        *_provenance(args.data),
        "* Splits (from the manifests): " + "; ".join(f"{k}: {len(v)} segments {styles.get(k, {})}" for k, v in by.items()),
        (f"* Labelled-fraction option: {args.labelled_fraction if args.labelled_fraction is not None else 'all labelled'}; "
        f"training rows {len(tr['t'])} (stride {args.stride}), {int(tr['labelled'].sum())} labelled."),
        f"* Training-data hash `{dhash}` (segment names, splits, labels, log sha256).", "",
        "## Hyper-parameters", "",
        f"* Model: `{json.dumps(cfg.to_dict())}`",
        (f"* Training: `{json.dumps(tc.to_dict())}` (Adam, cosine LR, batch {tc.batch}, early stopping on the "
        "validation RMSE of the mean pass)"),
        (f"* Ran {hist['steps']} steps in {hist['seconds'] / 60:.1f} min, stopped by {hist['stopped']}; best "
        f"validation RMSE {f(hist['best_val_rmse'])} N."), "",
        ("## Held-out test metrics (test split, OnnxBackend, seed "
        f"{args.seed}, {args.n_samples} samples)"), "",
    ]
    if test:
        lines += [
            "| metric | value |", "|---|---|",
            f"| RMSE (all corners) | {f(test['rmse'])} N |",
            f"| RMSE per corner FL/FR/RL/RR | {' / '.join(f(x) for x in test['rmse_corner'])} N |",
            f"| MaxError (mean over segments of the max) | {f(test['max_error'])} N |",
            f"| physics-only RMSE, same rows | {f(test['rmse_phys'])} N |",
            f"| 95 % coverage | {test['coverage']:.3f} |",
            f"| mean sigma | {f(test['mean_sigma'])} N |",
            f"| Gaussian NLL | {test['nll']:.2f} nats |",
            f"| rows / segments | {test['rows']} / {test['segments']} |",
            f"| rows outside the training envelope (bit 12) | {test.get('envelope_fraction', float('nan')):.3f} |", "",
            "Per test segment (RMSE all corners; one hard segment can carry the whole figure):", "",
            ("| segment | model RMSE [N] | physics-only RMSE [N] | model / physics | 95 % coverage | outside envelope "
             "| peak true Fz [N] |"), "|---|---|---|---|---|---|---|",
            *(f"| {name} | {f(a)} | {f(b)} | {a / b:.2f}{' **worse than physics**' if a > b else ''} | {cv:.3f} "
              f"| {ev:.3f} | {pk:.0f} |" for name, a, b, pk, cv, ev in test.get("per_segment", [])), "",
            "Full comparison with the baselines: docs/results.md (`python -m tools.bench.accuracy`).",
        ]
    else:
        lines.append("(no labelled test segments)")
    lines += ["", "## Hashes", "",
              f"* vehicle file `{vehicle.path}`: `{vehicle.file_hash}`",
              f"* lookup table `{lut.path}`: lut_hash `{lut_hash(lut)}` (vehicle stamp {lut.vehicle_hash})",
              f"* training data: `{dhash}`", "",
              "The runtime refuses the model (ModelError) if the vehicle or table hash or the feature order differ.",
              "", "## Limits", "",
              ("* Trained on simulated data only; a real car needs transducer data for at least one test day "
              "(use --labelled-fraction with the season's ordinary logs as unlabelled collocation data)."),
              ("* Outside the training envelope the estimate leans on the physics (bit 12); the blend is only as good "
              "as the physics there, and the envelope is a per-feature box, not a density: a combination of "
              "in-range features never seen together is not flagged."), ""]
    card.write_text("\n".join(lines))


def cli(argv: list[str] | None = None) -> int:
    """`main` with the project's error handling: a user error is one line and exit 3 (README)."""
    return guard(PROG, main, argv)


if __name__ == "__main__":
    sys.exit(cli())
