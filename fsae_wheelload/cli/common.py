"""What every verb (and the `tools/` command lines) share: option types, the estimator options,
and one error handler that turns a user's mistake into one line and the documented exit code.

Exit codes are `fsae_wheelload.errors.ExitCode`: 2 usage (argparse, or `UsageError`), 3 a file
or setting the user named cannot be used, 1 a run that produced nothing.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..errors import ConfigError, ExitCode

__all__ = ["UsageError", "UserError", "add_estimator_args", "build_estimator_from_args", "fraction",
           "guard", "non_negative_float", "positive_float", "positive_int", "setup_logging", "user_errors"]


class UsageError(Exception):
    """A bad option value found after parsing; printed as one line, exit code 2 (as argparse)."""


class UserError(ConfigError):
    """A problem with the user's input files or paths; printed as one line, exit code 3."""


def _number(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text}")
    return v


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0 (a bad value is a usage error, exit 2)."""
    v = _number(text)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return v


def non_negative_float(text: str) -> float:
    """argparse type: a finite number >= 0."""
    v = _number(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text}")
    return v


def fraction(text: str) -> float:
    """argparse type: a probability / fraction in [0, 1]."""
    v = _number(text)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a probability in [0, 1], got {text}")
    return v


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return v


def user_errors() -> tuple[type[BaseException], ...]:
    """Exception types that mean "the user gave something unusable" (exit 3, one line)."""
    from ..canio.database import CanIoError
    from ..onnx_model import ModelError
    from ..physics.kinematics import TravelError
    from ..physics.lut import LutError
    from ..physics.vehicle import VehicleConfigError
    from ..plotting import PlotError

    return (ConfigError, VehicleConfigError, LutError, TravelError, CanIoError, ModelError, PlotError, OSError)


def guard(prog: str, func: Callable[..., int | None], *args: Any, extra: tuple[type[BaseException], ...] = ()
          ) -> int:
    """Run ``func(*args)``; a user error becomes one line on stderr and its exit code.

    Anything else propagates with its traceback (exit 1): that is a bug to report.
    """
    try:
        rc = func(*args)
    except UsageError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return int(ExitCode.USAGE)
    except (*user_errors(), *extra) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return int(ExitCode.CONFIG)
    return int(ExitCode.OK if rc is None else rc)


def setup_logging(verbose: bool = False, level: int | None = None) -> None:
    if not logging.getLogger().handlers:
        logging.basicConfig(level=level if level is not None else logging.DEBUG if verbose else logging.INFO,
                            stream=sys.stderr, format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def add_estimator_args(p: argparse.ArgumentParser, vehicle_required: bool = True) -> None:
    p.add_argument("--vehicle", type=Path, required=vehicle_required, help="models/<vehicle>/vehicle.toml")
    p.add_argument("--model", type=Path, help="ONNX model (default: damper_b_pinn.onnx beside the vehicle file)")
    p.add_argument("--physics-only", action="store_true", help="ignore any model; physics backend only")
    p.add_argument("--lut", type=Path, help="lookup table (default: hardpoints_lut.npz beside the vehicle file)")
    p.add_argument("--channels", type=Path, help="channel map TOML ([channels.<name>] tables)")


def add_selfcal_args(p: argparse.ArgumentParser, state_help: str) -> None:
    p.add_argument("--no-selfcal", action="store_true", help="no damper-zero self-calibration at standstill")
    p.add_argument("--selfcal-state", type=Path, help=state_help)
    p.add_argument("--no-pot-noise", action="store_true",
                   help="do not widen sigma where the damper pots are noisier than calibrated (pot_noise.json)")


def selfcal_config(a: argparse.Namespace):
    from ..calibration import SelfCalConfig

    return SelfCalConfig(enabled=not a.no_selfcal)


def build_estimator_from_args(a: argparse.Namespace, *, strict_model: bool):
    """The estimator the options describe; says on stderr which backend runs.

    ``strict_model``: an explicit --model that cannot be used is an error (replay and demo
    score it); the live service (`run`) falls back to physics with the reason instead.
    """
    from ..estimator import build_estimator

    est = build_estimator(a.vehicle, lut_path=a.lut, model_path=a.model, channels_path=a.channels,
                          physics_only=a.physics_only, strict_model=strict_model)
    if est.model is None:
        print(f"model unavailable: {est.model_unavailable_reason} -> PHYSICS_FALLBACK (status bit 10)",
              file=sys.stderr)
    else:
        print(f"model backend: {est.backend_name}", file=sys.stderr)
    return est
