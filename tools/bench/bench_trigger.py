"""The service's own cost per frame and per trigger, without a bus or other threads.

    python -m tools.bench.bench_trigger [--frames N] [--fused-alt OTHER_FUSED.onnx]
    python -m tools.bench.bench_trigger --stages     # where a fused trigger's time goes, stage by stage

Feeds the shipped demo log's frames straight into `EstimatorService.handle` (what the
Notifier thread calls on a logger) and times each call: the latency floor of the live loop
on this CPU, free of the in-process virtual bus (which deep-copies every frame per
receiver) and of feeder/reader threads sharing the GIL (`bench_latency` measures that).

Four services in one run, taking turns in blocks of --block frames (so a load change on a
shared machine hits all of them alike and the ratios hold, while each works with its own
caches warm, as the one service on a logger does): physics-only by the numpy reference path
(fused=False) and by the physics-only graph (`fused.FusedPhysics`, models/fs_car/physics_fused.onnx);
the model by the reference path (`features.model_inputs` + `OnnxBackend`, fused=False); the
model by the fused per-trigger graph (`fsae_wheelload.fused`, one onnxruntime call). The fused rows line says how many
triggers the fast path answered (the rest went down the reference path by the rule).
--fused-alt adds a fourth service with another fused file for the same network (e.g. the
previous export, kept aside) in the same rotation, to compare two graphs under one load.
--stages times the fused service alone, each stage of a trigger wrapped with a timer (window,
tracker status, self-calibration, the estimate and the graph inside it, encode): the profile
behind the per-trigger figure, without cProfile's per-call overhead.
"""

from __future__ import annotations

import argparse
import sys
import time

import can
import numpy as np

from fsae_wheelload.estimator import Estimator, build_estimator
from fsae_wheelload.service import EstimatorService, ServiceConfig
from tools.bench.machine import load_line, machine_line

DEMO = "models/fs_car/demo/autocross_demo.blf"
VEHICLE = "models/fs_car/vehicle.toml"


def _stats(us: np.ndarray) -> str:
    return f"p50 {np.median(us):7.1f} us  p99 {np.percentile(us, 99):7.1f} us  max {us.max():8.1f} us"


def executed_nodes(path) -> str:
    """Node count (and the commonest op types) of the graph onnxruntime executes for ``path``
    (after its own optimisation, as the estimator's session runs it): at B=1 each node costs
    ~0.5 us whatever its size, so this is the figure the fused graph is built to keep low."""
    import collections
    import os
    import tempfile

    import onnx
    import onnxruntime as ort

    fd, tmp = tempfile.mkstemp(suffix=".onnx")
    os.close(fd)
    try:
        o = ort.SessionOptions()
        o.intra_op_num_threads, o.log_severity_level, o.optimized_model_filepath = 1, 3, tmp
        ort.InferenceSession(str(path), o, providers=["CPUExecutionProvider"])
        ops = collections.Counter(n.op_type for n in onnx.load(tmp).graph.node)
    finally:
        os.remove(tmp)
    top = ", ".join(f"{k} {v}" for k, v in ops.most_common(6))
    return f"{sum(ops.values())} nodes executed ({top}, ...)"


STAGES = (("assembler", "window", "window assembly"), ("tracker", "status", "validity status"),
          ("selfcal", "process", "self-calibration, before"), ("estimator", "estimate", "estimate (graph included)"),
          ("graph", "run_row", "  of it: onnxruntime run_row"), ("selfcal", "drift", "self-calibration, drift"),
          ("encoder", "encode", "encode (3 frames)"), ("svc", "_estimate_and_send", "estimate + encode + send"))


def stages(msgs: list, warm: int) -> str:
    """p50 / p99 of each stage of the fused service's triggers (STAGES), and of the whole trigger frame."""
    est = build_estimator(VEHICLE)
    if est.fused is None:
        raise SystemExit(f"fused graph unavailable: {est.fused_reason}")
    svc = EstimatorService(est, config=ServiceConfig(stats_interval_s=0))
    for m in msgs[:warm]:
        svc.handle(m)
    owners = {"assembler": svc.assembler, "tracker": svc.tracker, "selfcal": svc.selfcal, "estimator": est,
              "graph": est.fused, "encoder": svc.encoder, "svc": svc}
    times: dict[str, list[float]] = {label: [] for _, _, label in STAGES}
    pc = time.perf_counter

    def timed(fn, acc):
        def call(*a, **k):
            t0 = pc()
            try:
                return fn(*a, **k)
            finally:
                acc.append(pc() - t0)
        return call

    for owner, name, label in STAGES:
        obj = owners[owner]
        setattr(obj, name, timed(getattr(obj, name), times[label]))  # an instance attribute shadows the method
    trig_id = svc.db.get_message_by_name(svc.assembler.trigger).frame_id
    trig: list[float] = []
    for m in msgs[warm:]:
        t0 = pc()
        svc.handle(m)
        if m.arbitration_id == trig_id:
            trig.append(pc() - t0)
    lines = [f"{'trigger frame, all of handle':>32}  {_stats(np.array(trig) * 1e6)}"]
    lines += [f"{label:>32}  {_stats(np.array(v) * 1e6)}" for label, v in times.items() if v]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=30000)
    ap.add_argument("--block", type=int, default=1000, help="frames per service turn (the services alternate)")
    ap.add_argument("--fused-alt", default=None, help="another fused .onnx for the same network, timed alongside")
    ap.add_argument("--stages", action="store_true", help="time each stage of the fused service's triggers, and stop")
    a = ap.parse_args(argv)
    if a.stages:
        msgs = list(can.LogReader(DEMO))[: a.frames]
        print(f"{machine_line()}; {load_line()}")
        print(f"demo log {DEMO}: fused service alone, {len(msgs) - len(msgs) // 10} frames timed after "
              f"{len(msgs) // 10} warm-up frames; each stage wrapped with a timer (~0.3 us each)")
        print(stages(msgs, len(msgs) // 10))
        return 0
    fused = build_estimator(VEHICLE)
    if fused.model is None:
        raise SystemExit(f"no model: {fused.model_unavailable_reason}")
    ref = Estimator(fused.vehicle, fused.lut, fused.model, fused.channel_map, fused=False)
    phys = build_estimator(VEHICLE, physics_only=True)
    phys_ref = Estimator(phys.vehicle, phys.lut, None, phys.channel_map, physics=phys.physics, fused=False,
                         model_unavailable_reason="physics only (reference path)")
    runs = {"physics, reference path": phys_ref, "physics, graph": phys, "model, reference path": ref,
            "model, fused graph": fused}
    if phys.phys_graph is None:
        print(f"physics-only graph unavailable: {phys.phys_graph_reason}")
        del runs["physics, graph"]
    if fused.fused is None:
        print(f"fused graph unavailable: {fused.fused_reason}")
        del runs["model, fused graph"]
    alt = None
    if a.fused_alt:
        from fsae_wheelload.fused import FusedGraph

        graph = FusedGraph(a.fused_alt, fused.vehicle, fused.lut, network_path=fused.model.path)
        alt = Estimator(fused.vehicle, fused.lut, fused.model, fused.channel_map, fused=graph)
        runs["model, fused-alt"] = alt
    # Log timestamps are not wall-clock: no deadline applies, every trigger is estimated.
    svcs = {k: EstimatorService(e, config=ServiceConfig(stats_interval_s=0)) for k, e in runs.items()}
    msgs = list(can.LogReader(DEMO))[: a.frames]
    warm = len(msgs) // 10
    for m in msgs[:warm]:
        for s in svcs.values():
            s.handle(m)
    any_svc = next(iter(svcs.values()))
    trig_id = any_svc.db.get_message_by_name(any_svc.assembler.trigger).frame_id
    trig = {k: [] for k in svcs}
    other = {k: [] for k in svcs}
    rows0 = fused.fused_rows
    prow0 = phys.phys_graph_rows
    alt0 = alt.fused_rows if alt is not None else 0
    pc = time.perf_counter
    timed = msgs[warm:]
    for b in range(0, len(timed), a.block):
        block = timed[b:b + a.block]
        for k, s in svcs.items():  # each service works a block alone (its caches warm, as on a logger)
            tk, ok = trig[k], other[k]
            for m in block:
                t0 = pc()
                s.handle(m)
                (tk if m.arbitration_id == trig_id else ok).append(pc() - t0)
    print(f"{machine_line()}; {load_line()}")
    print(f"demo log {DEMO}: {len(msgs) - warm} frames timed after {warm} warm-up frames; "
          f"{len(trig[next(iter(trig))])} triggers; services alternate every {a.block} frames")
    base = {k: np.median(np.array(v)) for k, v in trig.items()}
    for k in svcs:
        us = np.array(trig[k]) * 1e6
        ref_k = "physics, reference path" if k.startswith("physics") else "model, reference path"
        ratio = f"  x{base[ref_k] / base[k]:.2f} vs {ref_k}" if k != ref_k else ""
        print(f"{k:>22}  trigger frame (decode + window + estimate + encode) n={len(us):6d} {_stats(us)}{ratio}")
    for k in svcs:
        print(f"{k:>22}  other frame   {_stats(np.array(other[k]) * 1e6)}")
    if phys.phys_graph is not None:
        print(f"physics-only graph {phys.phys_graph.path}: {phys.phys_graph_rows - prow0} of "
              f"{len(trig['physics, graph'])} triggers by the fast path; {executed_nodes(phys.phys_graph.path)}")
    if fused.fused is not None:
        n = len(trig["model, fused graph"])
        print(f"fused graph {fused.fused.path} ({fused.fused.n_samples} MC samples, constant bank): "
              f"{fused.fused_rows - rows0} of {n} triggers by the fast path; modes "
              f"{dict(svcs['model, fused graph'].stats.mode_counts)}; {executed_nodes(fused.fused.path)}")
    graphs = {k: e.fused for k, e in (("fused graph", fused), ("fused-alt", alt)) if e is not None and e.fused}
    if graphs:  # the graph alone on its last trigger's bound buffers, back to back (hot caches), alternating
        t = {k: [] for k in graphs}
        for _ in range(10):
            for k, g in graphs.items():
                for _ in range(200):
                    t0 = pc()
                    g.run_row()
                    t[k].append(pc() - t0)
        for k in graphs:
            print(f"{k:>22}  onnxruntime alone (run_row back to back) {_stats(np.array(t[k][200:]) * 1e6)}")
    if alt is not None:
        n = len(trig["model, fused-alt"])
        print(f"fused-alt {alt.fused.path} ({alt.fused.n_samples} MC samples): {alt.fused_rows - alt0} of {n} "
              f"triggers by the fast path; {executed_nodes(alt.fused.path)}")
    return 0


if __name__ == "__main__":
    from fsae_wheelload.cli.common import guard  # user errors: one line, exit 3 (README)

    sys.exit(guard("python -m tools.bench.bench_trigger", main))
