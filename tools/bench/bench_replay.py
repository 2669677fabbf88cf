"""Replay throughput by stage, on this machine: the log reader alone (vectorised and python-can's),
the bulk decode, the physics replay and the model replay (each with both readers: the
python-can rows are the pipeline before the vectorised reader), and a naive per-frame loop.

    python -m tools.bench.bench_replay [--frames 1000000] [--log out/bench/replay_1M.blf]
        [--model-frames 200000] [--no-model] [--naive-frames 20000] [--repeat 2] [--threads 1]

Stages: read_log (``reader="auto"``: canio/blf.py's numpy reader; ``"python-can"``: one
``can.Message`` per frame) -> decode_bulk (vectorised per ID) -> windows_from_streams ->
Estimator in 20k-row batches. "replay" is `replay_logs` end to end (no CSV; the CSV write is
timed on its own). The model replay runs on the first ``--model-frames`` frames (a log of its
own) because it is ~20x slower. Naive: ``for msg in can.LogReader(f): db.decode_message(...)``
with a 1-row estimate per Dampers frame, on the first ``--naive-frames`` frames. Each figure is
the best of ``--repeat`` runs; frames/s is frames of the log per wall second, /cpu-s per second
of this process's CPU time (the fairer figure on a box shared with other work). ``--mf4-frames``:
both readers also on an .mf4 of the log's first frames (asammdf vs python-can's MF4Reader).
The log is the shipped demo log (models/fs_car/demo/autocross_demo.blf, 30 s of the simulator's
FS car, ~3000 frames/s with the upright accelerometers and the transducer) looped to >= --frames.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import can
import numpy as np

READERS = ("auto", "python-can")


def machine() -> str:
    cpu = platform.processor() or "?"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{platform.platform()}; CPU {cpu}; {os.cpu_count()} cores; Python {platform.python_version()}"


def make_log(est, path: Path, frames: int, exact: bool = False) -> Path:
    """The shipped demo log repeated (each copy shifted by its whole seconds) to >= ``frames``
    frames (``exact``: its first ``frames`` frames). ``est`` is unused (kept for callers)."""
    from fsae_wheelload.canio.logs import read_log, write_frames
    from fsae_wheelload.demo import require_demo_log

    base = read_log(require_demo_log())
    t = base.t - base.t[0]
    span = float(np.ceil(t[-1] + 1e-3))
    reps = -(-frames // t.size)
    t = (t[None, :] + span * np.arange(reps)[:, None]).reshape(-1)
    k = frames if exact else t.size
    return write_frames(path, t[:k], np.tile(base.ids, reps)[:k], np.tile(base.data, (reps, 1))[:k])


def naive(est, db, path: Path, limit: int | None) -> tuple[int, int, float, float]:
    """Per-frame cantools decode + per-sample estimate; returns (frames, estimates, wall, log seconds)."""
    from fsae_wheelload.timebase import DamperRateFilter, SampleClock
    from fsae_wheelload.window import DPC_DIM, SensorWindow, dpc_state, trigger_timebase

    cm = est.channel_map
    by_sig = cm.by_signal()
    vals: dict[str, float] = {}
    tb = trigger_timebase(db)
    clock, rate = SampleClock(tb), DamperRateFilter(period_s=tb.period_s)
    prev = None
    n = n_est = 0
    t_first = t_last = None
    t0 = time.perf_counter()
    for msg in can.LogReader(str(path)):
        if limit is not None and n >= limit:
            break
        n += 1
        t_first = msg.timestamp if t_first is None else t_first
        t_last = msg.timestamp
        try:
            dbm = db.get_message_by_frame_id(msg.arbitration_id)
            dec = db.decode_message(msg.arbitration_id, msg.data, decode_choices=False)
        except Exception:  # noqa: BLE001, S112 - the naive loop skips what cantools cannot decode
            continue
        for sig, v in dec.items():
            spec = by_sig.get((dbm.name, sig))
            if spec is not None:
                vals[spec.name] = spec.to_si(float(v))
        if dbm.name == "Dampers":
            x = [vals.get(f"damper_{c}", np.nan) for c in ("fl", "fr", "rl", "rr")]
            run, _ = clock.step(msg.timestamp)
            v_d = np.array([rate.push(tuple(x), run)])
            xd = np.array([x])
            xa = np.array([vals.get("rack", np.nan)])
            acc = np.array([[vals.get(c, np.nan) for c in ("accel_x", "accel_y", "accel_z")]])
            st = dpc_state(xd, v_d, xa, acc)
            w = SensorWindow(t=np.array([msg.timestamp]), x_d=xd, v_d=v_d, x_a=xa,
                             steer_wheel=np.array([vals.get("steer_wheel", np.nan)]), accel=acc,
                             gyro=np.array([[vals.get(c, np.nan) for c in ("roll_rate", "pitch_rate", "yaw_rate")]]),
                             speed=np.array([vals.get("speed", np.nan)]), wheel_speed=np.zeros((1, 4)),
                             upright_accel=np.full((1, 4), np.nan),
                             dpc_prev=st if prev is None else prev)
            prev = st
            assert w.dpc_prev.shape[1] == DPC_DIM
            est.estimate(w)
            n_est += 1
    return n, n_est, time.perf_counter() - t0, (t_last - t_first)


CPU: dict[str, float] = {"last": math.nan}  # process CPU seconds of the latest `best` (its best run)


def best(fn, repeat: int) -> tuple[float, object]:
    """Best wall time of ``repeat`` calls, and the last result; the best CPU time (this process,
    all its threads) in ``CPU["last"]``: on a box shared with other work the wall time waits for
    the cores, the CPU time much less, so the stages compare better by it."""
    wall, cpu, out = float("inf"), float("inf"), None
    for _ in range(max(1, repeat)):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall = min(wall, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    CPU["last"] = cpu
    return wall, out


def replay_rate(paths, est, reader: str, repeat: int, **kwargs) -> tuple[float, object]:
    from fsae_wheelload.canio.logs import READER_ENV_VAR
    from fsae_wheelload.replay import replay_logs

    old = os.environ.get(READER_ENV_VAR)
    os.environ[READER_ENV_VAR] = reader  # replay_logs -> read_log takes the reader from here
    try:
        return best(lambda: replay_logs(paths, est, **kwargs), repeat)
    finally:
        if old is None:
            os.environ.pop(READER_ENV_VAR, None)
        else:
            os.environ[READER_ENV_VAR] = old


def row(label: str, frames: int, wall: float, log_s: float | None = None, cpu: float | None = None) -> str:
    """One stage: wall seconds and frames/s, then CPU seconds and frames per CPU second."""
    cpu = CPU["last"] if cpu is None else cpu
    rt = f", {log_s / wall:7.1f}x real time" if log_s else ""
    return (f"{label:<42}{frames:>9} frames {wall:8.3f} s {frames / wall:>13,.0f} frames/s | cpu {cpu:7.3f} s "
            f"{frames / cpu:>11,.0f} /cpu-s{rt}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1_000_000)
    ap.add_argument("--log", type=Path, default=Path("out/bench/replay_1M.blf"))
    ap.add_argument("--model-frames", type=int, default=200_000)
    ap.add_argument("--no-model", action="store_true", help="skip the model replay")
    ap.add_argument("--naive-frames", type=int, default=20_000, help="frames of the naive loop (0: skip)")
    ap.add_argument("--mf4-frames", type=int, default=100_000,
                    help="also time both readers on an .mf4 of the first N frames (0: skip)")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1,
                    help="also time the model replay with this many onnxruntime threads for its batches "
                         "(FusedGraph.set_batch_threads; the default replay uses 1)")
    a = ap.parse_args()
    from fsae_wheelload.calibration import SelfCalConfig
    from fsae_wheelload.canio.database import load_database
    from fsae_wheelload.canio.decode import decode_bulk
    from fsae_wheelload.canio.logs import read_log
    from fsae_wheelload.estimator import build_estimator
    from fsae_wheelload.replay import write_csv

    est = build_estimator("models/fs_car/vehicle.toml", physics_only=True)
    db = load_database()
    a.log.parent.mkdir(parents=True, exist_ok=True)
    model_log = a.log.with_name(a.log.stem + f"_first{a.model_frames}.blf")
    for path, n in ((a.log, a.frames), (model_log, a.model_frames)):
        if not path.is_file() and not (path is model_log and a.no_model):
            t0 = time.perf_counter()
            make_log(est, path, n, exact=path is model_log)
            print(f"generated {path} in {time.perf_counter() - t0:.1f} s")
    print(f"machine: {machine()}; load average {os.getloadavg()[0]:.2f} (before the runs)")
    print(f"log: {a.log} ({a.log.stat().st_size / 1e6:.1f} MB); best of {a.repeat}")
    arr = None
    for rd in READERS:
        wall, arr = best(lambda rd=rd: read_log(a.log, reader=rd), a.repeat)
        print(row(f"read_log ({rd})", arr.t.size, wall))
    if a.mf4_frames:
        from fsae_wheelload.canio.logs import arrays_to_messages, write_messages

        mf4 = a.log.with_name(a.log.stem + f"_first{a.mf4_frames}.mf4")
        if not mf4.is_file():
            write_messages(arrays_to_messages(arr._make(c[: a.mf4_frames] for c in arr)), mf4)
        for rd in READERS:
            wall, m = best(lambda rd=rd: read_log(mf4, reader=rd), a.repeat)
            print(row(f"read_log .mf4 ({rd})", m.t.size, wall))
    wall, _ = best(lambda: decode_bulk(arr.t, arr.ids, arr.data, arr.dlc, flags=arr.flags, db=db,
                                       channel_map=est.channel_map), a.repeat)
    print(row("decode_bulk", arr.t.size, wall))
    rates = {}
    for rd in READERS:
        wall, r = replay_rate([a.log], est, rd, a.repeat)
        rates[("physics", rd)] = r.frames / wall
        print(row(f"replay physics ({rd} reader)", r.frames, wall, float(r.t[-1] - r.t[0])))
    # the share of the damper self-calibration (on by default in replay)
    wall, r = replay_rate([a.log], est, "auto", a.repeat, selfcal=SelfCalConfig(enabled=False))
    print(row("replay physics (auto, --no-selfcal)", r.frames, wall, float(r.t[-1] - r.t[0])))
    with tempfile.TemporaryDirectory() as d:
        wall, _ = best(lambda: write_csv(r, Path(d) / "est.csv"), 1)
    print(row(f"  + CSV ({r.n} rows)", r.frames, wall))
    if not a.no_model:
        mest = build_estimator("models/fs_car/vehicle.toml")
        if mest.backend_name == "physics":
            print("model replay: no model loaded (models/fs_car/damper_b_pinn.onnx missing or unusable)")
        else:
            for rd in READERS:
                wall, r = replay_rate([model_log], mest, rd, a.repeat)
                rates[("model", rd)] = r.frames / wall
                print(row(f"replay {mest.backend_name} ({rd} reader)", r.frames, wall, float(r.t[-1] - r.t[0])))
            if a.threads > 1 and mest.fused is not None:
                mest.fused.set_batch_threads(a.threads)
                wall, r = replay_rate([model_log], mest, "auto", a.repeat)
                mest.fused.set_batch_threads(1)
                print(row(f"replay {mest.backend_name} (auto, {a.threads} ort threads)", r.frames, wall,
                          float(r.t[-1] - r.t[0])))
    for kind in ("physics", "model"):
        if (kind, "auto") in rates:
            print(f"{kind} replay: vectorised reader {rates[(kind, 'auto')] / rates[(kind, 'python-can')]:.2f}x "
                  f"the python-can reader")
    if a.naive_frames:
        c0 = time.process_time()
        n, _n_est, nwall, nlog = naive(est, db, a.log, a.naive_frames)
        print(row("naive per-frame loop (physics)", n, nwall, nlog, time.process_time() - c0)
              + f"; replay physics is {rates[('physics', 'auto')] / (n / nwall):.0f}x it")


if __name__ == "__main__":
    from fsae_wheelload.cli.common import guard  # user errors: one line, exit 3 (README)

    sys.exit(guard("python -m tools.bench.bench_replay", main))
