"""Shared fixtures of the runtime tests (estimator, service, replay, demo, faults, soak).

Names are prefixed ``rt_`` so they never shadow a module's own fixtures.
"""

from __future__ import annotations

import os
import socket
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
FS_CAR = REPO / "models" / "fs_car" / "vehicle.toml"


def pytest_configure(config):
    """The suite runs from any directory: tests name shipped files as `models/...` and import
    `tools` (not an installed package), both relative to the repository root."""
    os.chdir(REPO)
    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))


@pytest.fixture(scope="session")
def rt_db():
    from fsae_wheelload.canio.database import load_database

    return load_database()


@pytest.fixture(scope="session")
def rt_estimator():
    """Physics-only estimator of the FS car (the model, if any, is not loaded: deterministic)."""
    from fsae_wheelload.estimator import build_estimator

    return build_estimator(FS_CAR, physics_only=True)


@pytest.fixture(scope="session")
def rt_reference_estimator(rt_estimator):
    """rt_estimator without its per-trigger physics graph (fused=False): the numpy reference path for
    every row, so a live row and an offline batch agree bit for bit where a test holds the time base,
    the assembly or the self-calibration to that (the graph's own parity: tests/test_physics_fused.py)."""
    from fsae_wheelload.estimator import Estimator

    e = rt_estimator
    return Estimator(e.vehicle, e.lut, None, e.channel_map, physics=e.physics, fused=False,
                     model_unavailable_reason=e.model_unavailable_reason)


RT_SECONDS = 4.0


@pytest.fixture(scope="session")
def rt_messages():
    """The first 4 s of the shipped demo log (the simulator's FS car: sensors, upright
    accelerometers and the transducer truth), timestamps from 0."""
    from fsae_wheelload.demo import DEMO_LOG, messages_from_log

    msgs = messages_from_log(DEMO_LOG)
    t0 = msgs[0].timestamp
    out = []
    for m in msgs:
        if m.timestamp - t0 >= RT_SECONDS:
            break
        m.timestamp -= t0
        out.append(m)
    return out


@pytest.fixture(scope="session")
def rt_log(rt_messages, tmp_path_factory) -> Path:
    from fsae_wheelload.canio.logs import write_messages

    return write_messages(rt_messages, tmp_path_factory.mktemp("rt_logs") / "demo_4s.blf")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def crc8_j1850(data: bytes) -> int:
    """Independent bitwise CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF)."""
    crc = 0xFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF
