"""Where the linear blend target beats physics-only, and its envelope thresholds, on FS data no training saw.

    python -m tools.bench.linear_target_check --model M.pt [--fresh data/fresh]

M: a model trained with the linear blend target only (`tools.train --no-linear-skip --mlp-bound 0`, the shipped
model of sessions 12-14); the shipped model has the linear part in its residual too since session 15.

docs/model.md "Linear blend target" holds the two tables this prints:
1. RMSE of physics-only, the linear part (physics + the ridge on the physics residual) and the MLP without
   the blend, by the row's distance d beyond the training range (train stds), on val, the 20 fresh segments of
   `tools.bench.fresh_check` and its 10 fresh aggressive segments (`fresh_check.aggressive_segments`, written
   once: six rough road, endurance, autocross, double lane change, slalom; seeds 96000+, never in any split),
   and the demo log;
2. the blended model (32 MC samples) with physics-only as the target (d0, d1 = 0.5, 3: the model before the
   linear target) and with the linear target at several (d0, d1, d2), and the aggressive segments one by one.
The network's weights are the checkpoint's throughout; only the target and the thresholds change. The linear
part is the checkpoint's own where it has one (a model trained with the target), else fitted here by ridge
on the train split (stride 2, penalty as `tools.train` chooses it). The test split is never read.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from tools.bench import fresh_check as FC
from tools.bench.machine import load_line, machine_line

VARIANTS = ((0.5, 3.0, 20.0), (0.0, 1.0, 20.0), (0.0, 1.0, 50.0), (0.0, 1.0, math.inf))
BINS = ((0.0, 0.0), (0.0, 1.0), (1.0, 3.0), (3.0, 10.0), (10.0, 30.0), (30.0, math.inf))
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, required=True,
                    help="training checkpoint (.pt) beside its exported ONNX (whose metadata holds the calibration)")
    ap.add_argument("--fresh", type=Path, default=Path("data/fresh"))
    ap.add_argument("--data", default="data/sim")
    ap.add_argument("--cache", default="data/train_cache", help="decoded-segment cache")
    a = ap.parse_args(argv)
    import torch

    from fsae_wheelload import sensor_set as S
    from fsae_wheelload.physics.vehicle import load_vehicle
    from tools.train import data as D
    from tools.train.__main__ import lut_for
    from tools.train.ridge_skip import fit_skip_ridge
    from tools.train.train import predict, to_tensors

    if not a.model.is_file():
        raise SystemExit(f"{a.model}: checkpoint not found (tools.train writes <model>.pt beside --out)")
    torch.set_num_threads(1)
    print(f"{machine_line()}; {load_line()}")
    ck = torch.load(a.model, weights_only=False)
    if ck["cfg"].get("linear_skip"):
        raise SystemExit(f"{a.model}: a linear-skip model (its MLP is trained on top of the linear part, as the "
                         "shipped one-vehicle model's is since session 15): this check compares targets under one "
                         "MLP, so it needs a model trained with `tools.train --no-linear-skip --mlp-bound 0` "
                         "(docs/model.md \"Linear blend target\"); `tools.bench.fresh_check --compare` scores any model")
    lags = tuple(ck["cfg"]["lags"])

    def make(target: bool, d0: float, d1: float, d2: float = 20.0):
        return FC.load_net(a.model, d0, d1, d2, linear_target=target)

    veh = load_vehicle(FC.VEHICLE)
    ss = S.from_vehicle(veh)
    loader = D.Loader(veh, lut_for(veh, None), a.cache, sensor_set=ss)
    raw = FC.offline_sets(loader, a.data, a.fresh)  # never the test split
    aggr = raw["aggressive, fresh"]
    sets = FC.stacks(raw, lags)
    lin = make(True, 0.0, 1.0, math.inf)
    if "skip.weight" in ck["state"]:
        print(f"linear part: the checkpoint's ({a.model})")
    else:
        train = [s for s in D.select(D.discover(a.data), "fs_car") if s.split == "train" and s.has_truth]
        for s in train:
            loader.load(s)
        tr = D.stack(train, stride=2, labelled_only=True, lags=lags, sensor_set=ss)
        info = fit_skip_ridge(lin, to_tensors(tr, "linkage", lags), to_tensors(sets["val"], "linkage", lags))
        print(f"linear part: ridge fitted here, lambda {info['lambda']:.0e}, val RMSE {info['val_rmse_skip']:.1f} N")
    w_lin = {k: v.clone() for k, v in lin.skip.state_dict().items()}
    base = make(False, 0.5, 3.0)

    print("\n| set | d | rows | physics-only | linear part | MLP (no blend) |\n|---|---|---|---|---|---|")
    for name, d in sets.items():
        y, p = d["fz_true"], d["fz_phys"]
        raw, _ = predict(base, d, "linkage", mc=False, envelope=False)
        t = to_tensors(d, "linkage", lags)
        with torch.no_grad():
            dist, _ = lin.envelope(t["history"], t["mask"])
            part = p + (lin.res_scale * lin.linear_residual(t["history"], t["mask"])).numpy()
        dist = dist.numpy()
        for lo, hi in BINS:
            k = dist <= 0 if hi == 0 else (dist > lo) & (dist <= hi)
            if k.any():
                r = lambda m, k=k, y=y: float(np.sqrt(np.mean((m[k] - y[k]) ** 2)))
                label = "inside" if hi == 0 else f"{lo:g}-{hi:g}"
                print(f"| {name} | {label} | {int(k.sum())} | {r(p):.1f} | {r(part):.1f} | {r(raw):.1f} |", flush=True)

    print("\nRMSE [N] / 95 % coverage / segments worse than physics-only (blended, 32 MC samples)")
    print("\n| target | d0, d1, d2 | " + " | ".join(sets) + " |\n|---|---|" + "---|" * len(sets))
    nets = {("physics-only", (0.5, 3.0, None)): base}
    for d0, d1, d2 in VARIANTS:
        n = make(True, d0, d1, d2)
        n.skip.load_state_dict(w_lin)
        nets[("linear", (d0, d1, d2))] = n
    for (target, (d0, d1, d2)), net in nets.items():
        cells = []
        for d in sets.values():
            r, _, c, worse, n_seg = FC.scores(net, d)
            cells.append(f"{r:.1f} / {c:.3f} / {worse} of {n_seg}")
        print(f"| {target} | {d0:g}, {d1:g}, {'-' if d2 is None else f'{d2:g}'} | " + " | ".join(cells) + " |",
              flush=True)
    d = sets["aggressive, fresh"]
    best = nets[("linear", VARIANTS[-1])]
    m0, _ = predict(base, d, "linkage", k=32)
    m1, _ = predict(best, d, "linkage", k=32)
    print("\n| aggressive fresh segment | physics-only | physics-only target | linear target 0, 1, inf |\n|---|---|---|---|")
    for i in np.unique(d["seg"]):
        k = d["seg"] == i
        r = lambda m, k=k: float(np.sqrt(np.mean((m[k] - d["fz_true"][k]) ** 2)))
        print(f"| {aggr[i].name} | {r(d['fz_phys']):.1f} | {r(m0):.1f} | {r(m1):.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
