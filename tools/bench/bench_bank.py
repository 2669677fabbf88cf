"""python -m tools.bench.bench_bank : does a constant noise bank of K draws keep the calibration?

The fused graph (tools.train.physics_graph) replaces the per-call noise draw of
`OnnxBackend` by a bank fixed at export. This scores, on the test split of the dataset
(rows with transducer truth where the model's inputs are valid), the fused graph with
banks of K = 32, 16, 8, 4 (seed 0) and of K = 32 with seeds 1, 2 (the spread a bank's
seed alone gives) against the reference backend (fresh draws, 32 samples): RMSE, 95 %
coverage, mean sigma, Gaussian NLL. The bank size shipped is chosen from this table.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from fsae_wheelload import metrics
from fsae_wheelload.canio.database import load_database
from fsae_wheelload.canio.decode import decode_bulk
from fsae_wheelload.canio.logs import read_log
from fsae_wheelload.features import model_inputs
from fsae_wheelload.fused import FusedGraph, sensor_rows
from fsae_wheelload.onnx_model import OnnxBackend
from fsae_wheelload.physics.equilibrium import LinkageModel
from fsae_wheelload.physics.lut import lut_for
from fsae_wheelload.physics.vehicle import load_vehicle
from fsae_wheelload.window import windows_from_streams
from tools.bench.machine import machine_line
from tools.train import data as D
from tools.train.physics_graph import export_fused


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.bench.bench_bank", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default="data/sim")
    p.add_argument("--model", default="models/fs_car/damper_b_pinn.onnx")
    p.add_argument("--vehicle", default="models/fs_car/vehicle.toml")
    a = p.parse_args(argv)
    v = load_vehicle(a.vehicle)
    lut = lut_for(v)
    lm = LinkageModel(v, lut)
    segs = [s for s in D.discover(a.data) if s.vehicle == v.name and s.split == "test"]
    tmp = Path(tempfile.mkdtemp())
    banks = {f"bank K={k} seed 0": (k, 0) for k in (32, 16, 8, 4)} | {f"bank K=32 seed {s}": (32, s) for s in (1, 2)}
    graphs = {name: FusedGraph(export_fused(a.model, lm, tmp / f"f{k}_{s}.onnx", n_samples=k, seed=s), v, lut)
              for name, (k, s) in banks.items()}
    ref = OnnxBackend(a.model, v, lut, n_samples=32, seed=0)
    db = load_database()
    out: dict[str, list] = {k: [] for k in list(graphs) + ["reference (fresh draws, K=32)"]}
    ys = []
    for s in segs:
        la = read_log(s.log)
        w = windows_from_streams(decode_bulk(la.t, la.ids, la.data, la.dlc, flags=la.flags, db=db))
        if w.fz_true is None:
            continue
        mi = model_inputs(lm, w)
        rows = np.isfinite(w.fz_true).all(1) & mi.valid
        x, prev = sensor_rows(w), w.dpc_prev
        for name, g in graphs.items():
            parts = [g.run(x[i:i + 4096], prev[i:i + 4096]) for i in range(0, w.n, 4096)]
            out[name].append((np.concatenate([q["fz_mean"] for q in parts])[rows],
                              np.concatenate([q["fz_sigma"] for q in parts])[rows]))
        o = ref.predict(mi)
        out["reference (fresh draws, K=32)"].append((o.mean[rows], o.sigma[rows]))
        ys.append(w.fz_true[rows])
    y = np.concatenate(ys)
    print(machine_line())
    print(f"{a.model}: {len(segs)} test segments of {a.data}, {len(y)} rows (truth, valid model inputs)")
    for name, parts in out.items():
        m = np.concatenate([q[0] for q in parts])
        sg = np.concatenate([q[1] for q in parts])
        print(f"{name:>32}: RMSE {np.sqrt(np.mean(metrics.rmse(m, y) ** 2)):6.2f} N  "
              f"coverage95 {np.mean(metrics.coverage_95(m, sg, y)):.4f}  mean sigma {np.mean(metrics.mean_sigma(sg, y)):6.2f} N  "
              f"NLL {np.mean(metrics.gaussian_nll(m, sg, y)):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
