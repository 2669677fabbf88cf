"""Scaling of the offline work on the engine (fsae_wheelload.engine): 1 vs 2 LocalCluster workers.

    python -m tools.bench.bench_engine [--preset small] [--data data/sim] [--vehicles fs_car] \
        [--workers 1,2] [--cache data/offline-cache] [--skip-dataset] [--skip-accuracy]

Two commands, each timed as a whole (wall clock, cluster start included) in a fresh process and
into a fresh output folder, so nothing is cached between the timings:

* the dataset build, ``python -m tools.sim dataset --preset PRESET`` (every vehicle; the small
  preset is 36 segments of 4 s in 6 tasks); the builds are also compared file by file;
* the accuracy table, ``python -m tools.bench.accuracy --quick --vehicles VEHICLES --sensors
  no_upright`` on ``--data`` with a fresh ``--runs`` folder (every run trained). The decoded-segment
  cache (``--cache``, not the runs) is filled once beforehand, untimed, so the figure is the
  trainings, not the log decoding.

Prints the machine, the load average before, after and with each figure, the wall and CPU seconds
of each command (its workers included: CPU / wall is how many cores it got; on a shared box the
ratio is what that box gave, not what idle cores give) and the ratio t(1 worker) / t(N workers).
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tools.bench.machine import load_line, machine_line

REPO = Path(__file__).resolve().parents[2]


def _cpu_children() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)  # every reaped descendant: the workers too
    return ru.ru_utime + ru.ru_stime


def _timed(cmd: list[str]) -> tuple[float, float, str]:
    """(wall, CPU) seconds of one command in a fresh process, its workers included (its output is kept
    out of ours unless it fails). CPU / wall shows how much of the cores it got on a shared box."""
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               OMP_NUM_THREADS="1")
    c0, t0 = _cpu_children(), time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, check=False, env=env, cwd=REPO)
    wall, cpu = time.perf_counter() - t0, _cpu_children() - c0
    if r.returncode != 0:
        sys.stderr.write(r.stdout[-3000:] + r.stderr[-3000:])
        raise RuntimeError(f"{' '.join(cmd)}: exit {r.returncode}")
    return wall, cpu, load_line()  # the load as it ended


def _same_files(a: Path, b: Path, skip: tuple[str, ...]) -> bool:
    fa = {p.relative_to(a): p for p in a.rglob("*") if p.is_file() and p.name not in skip}
    fb = {p.relative_to(b): p for p in b.rglob("*") if p.is_file() and p.name not in skip}
    return fa.keys() == fb.keys() and all(fa[k].read_bytes() == fb[k].read_bytes() for k in fa)


def _report(what: str, walls: dict[int, tuple[float, float, str]]) -> None:
    base = walls[min(walls)][0]
    for w, (t, cpu, load) in walls.items():
        print(f"{what}: {w} worker(s) {t:6.1f} s wall, {cpu:6.1f} CPU-s ({cpu / t:.2f} cores used; {load} at its end)"
              + (f"; ratio t({min(walls)}) / t({w}) = {base / t:.2f}" if w != min(walls) else ""), flush=True)


def bench_dataset(preset: str, workers: list[int], tmp: Path) -> dict[int, tuple[float, float, str]]:
    from tools.sim.generate import BUILD_INFO

    walls = {}
    for w in workers:
        walls[w] = _timed([sys.executable, "-m", "tools.sim", "dataset", "--preset", preset,
                           "--out", str(tmp / f"ds_w{w}"), "--workers", str(w)])
    _report(f"dataset --preset {preset}", walls)
    same = all(_same_files(tmp / f"ds_w{workers[0]}", tmp / f"ds_w{w}", (BUILD_INFO,)) for w in workers[1:])
    print(f"dataset files identical across worker counts (all but {BUILD_INFO}): {'yes' if same else 'NO'}")
    return walls


def warm_cache(data: str, cache: str, vehicles: tuple[str, ...]) -> float:
    """Decode every segment the bench reads into the segment cache (untimed for the ratio)."""
    from tools.bench import accuracy as A
    from tools.bench import accuracy_runs as R

    t0 = time.perf_counter()
    env = R.Env(data=data, cache=cache, budget=A.QUICK, vehicles=vehicles)
    for v in vehicles:
        R.vehicle_segments(env, v, "no_upright")
    return time.perf_counter() - t0


def bench_accuracy(data: str, vehicles: str, cache: str, workers: list[int],
                   tmp: Path) -> dict[int, tuple[float, float, str]]:
    walls = {}
    for w in workers:
        walls[w] = _timed([sys.executable, "-m", "tools.bench.accuracy", "--quick", "--data", data,
                           "--vehicles", vehicles, "--sensors", "no_upright", "--cache", cache,
                           "--runs", str(tmp / f"runs_w{w}"), "--out", str(tmp / f"results_w{w}.md"),
                           "--img", str(tmp / f"img_w{w}"), "--workers", str(w)])
    n = len(list((tmp / f"runs_w{workers[0]}").rglob("*.npz")))
    _report(f"accuracy --quick --vehicles {vehicles} --sensors no_upright ({n} runs)", walls)
    return walls


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench.bench_engine", description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="small", choices=("small", "default"))
    ap.add_argument("--data", default="data/sim", help="dataset the accuracy bench reads (read only)")
    ap.add_argument("--vehicles", default="fs_car")
    ap.add_argument("--cache", default="data/offline-cache", help="decoded-segment cache (filled once, untimed)")
    ap.add_argument("--workers", default="1,2", help="LocalCluster sizes to compare")
    ap.add_argument("--skip-dataset", action="store_true")
    ap.add_argument("--skip-accuracy", action="store_true")
    a = ap.parse_args(argv)
    workers = [int(x) for x in a.workers.split(",")]
    if any(w < 1 for w in workers):
        ap.error("--workers: LocalCluster sizes of 1 or more")
    print(machine_line())
    print(f"before: {load_line()}", flush=True)
    with tempfile.TemporaryDirectory(prefix="bench_engine_") as d:
        tmp = Path(d)
        if not a.skip_dataset:
            bench_dataset(a.preset, workers, tmp)
        if not a.skip_accuracy:
            vehicles = tuple(a.vehicles.split(","))
            print(f"segment cache {a.cache} filled in {warm_cache(a.data, a.cache, vehicles):.0f} s (untimed)",
                  flush=True)
            bench_accuracy(a.data, a.vehicles, a.cache, workers, tmp)
    print(f"after: {load_line()}")
    return 0


if __name__ == "__main__":
    from fsae_wheelload.cli.common import guard  # user errors: one line, exit 3 (README)

    sys.exit(guard("python -m tools.bench.bench_engine", main))
