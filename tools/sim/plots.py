"""One figure per scenario type (speed, lateral acceleration, damper travel, the four Fz)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import generate as gen
from .scenarios import SCENARIOS


def make_plots(out: Path, vehicle: str = "models/fs_car/vehicle.toml", duration: float = 20.0) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    segs = [gen.Segment(vehicle, sc, "aggressive", 100 + i, duration) for i, sc in enumerate(SCENARIOS)]
    sim, trs = gen.simulate(segs)
    paths = []
    for s, tr in zip(segs, trs):
        t = np.arange(tr["fz"].shape[0]) / sim.cfg.rate_hz
        fig, ax = plt.subplots(4, 1, figsize=(8, 8), sharex=True)
        ax[0].plot(t, tr["speed"], "k")
        ax[0].set_ylabel("speed [m/s]")
        ax[1].plot(t, tr["accel"][:, 1], "b")
        ax[1].set_ylabel("accel y [m/s²]")
        for i, c in enumerate(("FL", "FR", "RL", "RR")):
            ax[2].plot(t, tr["x_d"][:, i] * 1e3, label=c)
            ax[3].plot(t, tr["fz"][:, i], label=c)
        ax[2].set_ylabel("damper x_d [mm]")
        ax[3].set_ylabel("Fz [N]")
        ax[3].set_xlabel("t [s]")
        ax[3].legend(ncol=4, fontsize=8)
        fig.suptitle(f"{sim.v.name}: {s.scenario} (aggressive, seed {s.seed})")
        fig.tight_layout()
        p = out / f"sim_{s.scenario}.png"
        fig.savefig(p, dpi=80)
        plt.close(fig)
        paths.append(p)
    return paths
