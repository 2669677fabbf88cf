"""CLI: python -m tools.sim {generate,dataset,report,validate,demo-log,plots} ... (see docs/simulator.md)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from fsae_wheelload.cli.common import (
    UsageError,
    fraction,
    guard,
    non_negative_float,
    positive_float,
)
from fsae_wheelload.engine import add_engine_args, add_jobs_alias, engine_config_from_args
from fsae_wheelload.errors import ConfigError

from .scenarios import EXTRA_SCENARIOS, SCENARIOS, STYLES
from .sensors import SensorConfig

PROG = "python -m tools.sim"


def _offsets_mm(text: str) -> tuple[float, ...]:
    """argparse type of --damper-offset-mm: four numbers FL,FR,RL,RR in mm (|x| <= 50) -> metres."""
    try:
        vals = tuple(float(x) * 1e-3 for x in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 4 or not all(abs(x) <= 0.05 for x in vals):
        raise argparse.ArgumentTypeError(f"{text!r}: expected four numbers FL,FR,RL,RR in mm (|x| <= 50)")
    return vals


def _rate(text: str) -> float:
    v = positive_float(text)
    if v < 1000:
        raise argparse.ArgumentTypeError(f"{text}: expected an internal rate >= 1000 Hz")
    return v


def _wft_noise(text: str) -> float:
    v = non_negative_float(text)
    if v > 1e4:
        raise argparse.ArgumentTypeError(f"{text}: expected 0..10000 N")
    return v


def main(argv: list[str] | None = None) -> int:
    """Parse (every option value is checked here, before anything is simulated), then run."""
    ap = argparse.ArgumentParser(prog=PROG, description="fsae-wheelload vehicle simulator")
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="simulate one segment: CAN log + truth.npz + manifest.json")
    g.add_argument("--vehicle", default="models/fs_car/vehicle.toml")
    g.add_argument("--scenario", default="skidpad", choices=SCENARIOS + EXTRA_SCENARIOS)
    g.add_argument("--style", default="aggressive", choices=STYLES)
    g.add_argument("--duration", type=positive_float, default=20.0)
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--out", required=True)
    g.add_argument("--format", default="blf", choices=("blf", "asc", "log"))
    g.add_argument("--clean", action="store_true", help="no sensor noise/bias/lag (DBC quantisation only)")
    g.add_argument("--no-wft", action="store_true", help="leave out the WheelForceTransducer frames (unlabelled)")
    g.add_argument("--rate", type=_rate, default=1000.0, help="internal rate [Hz] (>= 1000)")
    g.add_argument("--dropout-prob", type=fraction, default=0.0, help="per frame: chance a 5-frame dropout burst starts")
    g.add_argument("--stuck-prob", type=fraction, default=0.0, help="per channel: chance of one 0.5 s stuck value")
    g.add_argument("--wft-noise", type=_wft_noise, default=0.0, help="1-sigma noise on the transducer frames [N]")
    g.add_argument("--damper-offset-mm", type=_offsets_mm, default=None, metavar="FL,FR,RL,RR",
                   help="known damper pot zero offsets [mm] added to the readings (also with --clean)")
    g.add_argument("--symmetric", action="store_true",
                   help="no static load asymmetry (CG offset, spring-perch / corner-weight errors)")
    d = sub.add_parser("dataset", help="build a dataset: all vehicles x scenarios x styles, splits by segment")
    d.add_argument("--preset", default="default", choices=("default", "small"))
    d.add_argument("--out", default="data/sim")
    add_engine_args(d)  # --scheduler / --workers / --worker-memory: fsae_wheelload.engine (dask)
    add_jobs_alias(d)
    d.add_argument("--vehicles", default=None, help="comma-separated model names, e.g. fs_car")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--format", default="blf", choices=("blf", "asc", "log"))
    d.add_argument("--rate", type=_rate, default=1000.0)
    dm = sub.add_parser("demo-log", help="write models/fs_car/demo/autocross_demo.blf (+ manifest)")
    dm.add_argument("--out", default=None)
    sub.add_parser("validate", help="run the physical validations (FS car) and print the docs/simulator.md table")
    rp = sub.add_parser("report", help="check a built dataset: splits, bounds, loss-of-control segments")
    rp.add_argument("dir", nargs="?", default="data/sim")
    rp.add_argument("--json", action="store_true")
    pl = sub.add_parser("plots", help="one plot per scenario type -> docs/img/sim_<scenario>.png")
    pl.add_argument("--out", default="docs/img")
    pl.add_argument("--vehicle", default="models/fs_car/vehicle.toml")
    a = ap.parse_args(argv)
    return guard(f"{PROG} {a.cmd}", _run, a)


def _run(a: argparse.Namespace) -> int:
    from . import generate as gen

    if a.cmd == "generate":
        from fsae_wheelload.errors import check_output_path
        from fsae_wheelload.physics.vehicle import load_vehicle

        load_vehicle(a.vehicle)  # a bad vehicle file: one line before anything is simulated
        check_output_path(Path(a.out) / "manifest.json", "--out")
        seg = gen.Segment(a.vehicle, a.scenario, a.style, a.seed, a.duration)
        t0 = time.time()
        sim, tr = gen.simulate([seg], a.rate, asymmetry=not a.symmetric)
        offset = a.damper_offset_mm if a.damper_offset_mm is not None else (0.0,) * 4
        sensors = SensorConfig(clean=a.clean, dropout_prob=a.dropout_prob, stuck_prob=a.stuck_prob,
                               wft_noise=a.wft_noise, damper_offset=offset)
        man = gen.write_segment(Path(a.out), seg, sim, tr[0], a.format, sensors=sensors, include_wft=not a.no_wft)
        print(f"{a.out}: {man['frames']} frames, {a.duration:g} s, fz {man['stats']['fz_min']:.0f}.."
              f"{man['stats']['fz_max']:.0f} N ({time.time() - t0:.1f} s)")
    elif a.cmd == "dataset":
        veh = a.vehicles.split(",") if a.vehicles else None
        known = sorted(p.parent.name for p in (gen.REPO / "models").glob("*/vehicle.toml"))
        unknown = [v for v in veh or () if v not in known]
        if unknown:
            raise UsageError(f"--vehicles {a.vehicles}: unknown vehicle {unknown[0]!r}; expected names from "
                             f"{', '.join(known)}")
        if not gen.vehicle_files(veh):
            raise ConfigError(f"--vehicles {a.vehicles or '(all)'}: no vehicle file loads (see the lines above)")
        try:
            engine = engine_config_from_args(a)
        except ValueError as e:
            raise UsageError(str(e)) from None
        t0 = time.time()
        idx = gen.build_dataset(a.preset, Path(a.out), engine, veh, a.seed, a.format, a.rate)
        print(f"{a.out}: {len(idx['segments'])} segments {idx['splits']} in {time.time() - t0:.1f} s "
              f"({engine.describe()}; {gen.BUILD_INFO})")
    elif a.cmd == "demo-log":
        man = gen.demo_log(Path(a.out) if a.out else gen.DEMO_DIR)
        print(f"demo log: {man['frames']} frames, {man['duration_s']} s")
    elif a.cmd == "validate":
        from .validation import all_checks, format_table

        t0 = time.time()
        checks = all_checks()
        print(format_table(checks))
        print(f"\n{sum(c.ok for c in checks)} of {len(checks)} pass ({time.time() - t0:.0f} s)")
        return 0 if all(c.ok for c in checks) else 1
    elif a.cmd == "report":
        import json

        from .report import dataset_report, format_report

        rep = dataset_report(Path(a.dir))
        print(json.dumps(rep, indent=1) if a.json else format_report(rep))
        return 1 if rep["problems"] else 0
    elif a.cmd == "plots":
        from .plots import make_plots

        for p in make_plots(Path(a.out), a.vehicle):
            print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
