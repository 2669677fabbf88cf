"""Season replay throughput on the engine: in process, and on LocalClusters of 1 and 2 workers.

    python -m tools.bench.bench_season [--logs 4] [--frames-per-log 180000] [--workers 1 2]
        [--physics-only] [--dir out/bench/season]

A folder of ``--logs`` logs, each the shipped demo log looped to ``--frames-per-log`` frames
(`bench_replay.make_log`: 30 s of the simulator's FS car, ~3000 frames/s), replayed as a
season (`fsae_wheelload.season.replay_season`, with the model unless ``--physics-only``): per-log
CSV and metrics written, pooled metrics, the summary. Each configuration's wall time includes
starting and closing its LocalCluster; that start-up is also timed on its own, so the steady
rate (frames / (wall - start-up)) is printed beside the end-to-end one. Prints the ratio of
each configuration's rate to the in-process one, the largest peak RSS of a process that ran
a task (a worker), checks the pooled metrics are the same bytes everywhere, and the "on
paper" time of a 100-hour season per worker at the measured rate.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path


def _startup_s(workers: int) -> float:
    """Seconds to start and close a LocalCluster of ``workers`` (what each run pays once)."""
    from fsae_wheelload.engine import EngineConfig, client

    t0 = time.perf_counter()
    with client(EngineConfig(workers=workers)):
        pass
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=4, help="logs in the folder (tasks)")
    ap.add_argument("--frames-per-log", type=int, default=180_000, help="frames per log (the demo log looped)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="LocalCluster sizes to time")
    ap.add_argument("--physics-only", action="store_true", help="no model (default: the shipped model)")
    ap.add_argument("--dir", type=Path, default=Path("out/bench/season"), help="logs and results go here")
    a = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from fsae_wheelload.engine import EngineConfig
    from fsae_wheelload.estimator import build_estimator
    from fsae_wheelload.season import ReplayConfig, expand_logs, replay_season
    from tools.bench.bench_replay import make_log
    from tools.bench.machine import load_line, machine_line

    vehicle = os.path.abspath("models/fs_car/vehicle.toml")
    logs_dir = a.dir / "logs"
    logs_dir.mkdir(parents=True, exist_ok=True)
    for i in range(a.logs):
        p = logs_dir / f"run{i:02d}.blf"
        if not p.is_file() or p.stat().st_size == 0:
            make_log(None, p, a.frames_per_log, exact=True)
    logs = expand_logs([logs_dir])[: a.logs]
    est = build_estimator(vehicle, physics_only=a.physics_only, strict_model=True)
    model = getattr(est.model, "path", None)
    config = ReplayConfig(vehicle=vehicle, physics_only=a.physics_only)
    print(machine_line())
    print(f"{load_line()} (before the runs); OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}")
    print(f"{len(logs)} logs x {a.frames_per_log} frames ({a.frames_per_log / 3000 / 60:.1f} min each at the demo's "
          f"~3000 frames/s), backend {est.backend_name}")
    runs: list[tuple[str, int, float, float, object]] = []
    pooled_bytes = set()
    for workers in [0, *a.workers]:
        label = "in process (--workers 0)" if workers == 0 else f"LocalCluster {workers} worker(s)"
        start = 0.0 if workers == 0 else _startup_s(workers)
        out = a.dir / f"results_w{workers}"
        shutil.rmtree(out, ignore_errors=True)
        res = replay_season(logs, out, config, EngineConfig(workers=workers), car=est.vehicle.name,
                            model_path=model, progress=None)
        if res.failed:
            print(f"{label}: failed logs {res.failed}", file=sys.stderr)
            return 1
        frames = sum(int(r["frames"]) for r in res.rows)
        pooled_bytes.add((out / "pooled_metrics.json").read_bytes())
        runs.append((label, workers, res.wall_s, start, res))
        steady = max(res.wall_s - start, 1e-9)
        print(f"{label:<28} wall {res.wall_s:7.2f} s (cluster start+close {start:5.2f} s) "
              f"{frames / res.wall_s:>9,.0f} frames/s end to end, {frames / steady:>9,.0f} frames/s steady; "
              f"peak RSS {res.peak_rss_mib} MiB; tasks {sum(res.task_s):.2f} s in all")
    base = runs[0][2]
    for label, workers, wall, start, _ in runs[1:]:
        print(f"ratio {label} / in process: {base / wall:.2f}x end to end, "
              f"{base / max(wall - start, 1e-9):.2f}x steady")
    if len(runs) > 2:
        _, _, w1, s1, _ = runs[1]
        _, wn, wN, sN, _ = runs[-1]
        print(f"ratio {wn} workers / 1 worker: {w1 / wN:.2f}x end to end, "
              f"{(w1 - s1) / max(wN - sN, 1e-9):.2f}x steady")
    print(f"pooled_metrics.json identical in all runs: {'yes' if len(pooled_bytes) == 1 else 'NO'}")
    # per-worker rate: frames over the seconds the tasks ran on their workers (no start-up, no client)
    per_worker = {w: frames / sum(r.task_s) for _, w, _, _, r in runs}
    for w, rate in per_worker.items():
        print(f"per-task-process rate, {w} worker(s) (0: in process): {rate:,.0f} frames/s "
              f"(frames / sum of task seconds; < the in-process one where workers share cores)")
    season_frames = 100 * 3600 * 3000
    one = per_worker[runs[1][1]] if len(runs) > 1 else per_worker[0]
    print(f"on paper: a 100 h season at ~3000 frames/s = {season_frames / 1e9:.2f} G frames; at "
          f"{one:,.0f} frames/s per worker: {season_frames / one / 3600:.1f} worker-hours")
    print(json.dumps({"frames_per_run": frames, "runs": [
        {"label": lb, "workers": w, "wall_s": wall, "startup_s": round(st, 3), "peak_rss_mib": r.peak_rss_mib,
         "task_s_sum": round(sum(r.task_s), 3)}
        for lb, w, wall, st, r in runs]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
