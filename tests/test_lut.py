"""Hard-point lookup table: accuracy off-grid, hash stamping, clear file errors."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from fsae_wheelload.physics.lut import LutError, build_lut, load_lut
from fsae_wheelload.physics.report import lut_accuracy
from fsae_wheelload.physics.vehicle import load_vehicle

MODELS = Path(__file__).resolve().parents[1] / "models"
FS_PATH = MODELS / "fs_car" / "vehicle.toml"


@pytest.fixture(scope="module")
def fs():
    return load_vehicle(FS_PATH)


@pytest.mark.parametrize("vehicle_file", sorted(MODELS.glob("*/vehicle.toml")), ids=lambda p: p.parent.name)
def test_every_shipped_table_matches_its_vehicle(vehicle_file):
    v = load_vehicle(vehicle_file)
    lut = load_lut(vehicle_file.parent / "hardpoints_lut.npz", v)
    assert lut.vehicle_hash == v.file_hash


def test_off_grid_accuracy_position_and_fz(fs):
    """Interpolated geometry vs the exact closure: < 0.05 mm, and the Fz it gives < 0.5 N at ~1 kN."""
    lut = load_lut(MODELS / "fs_car" / "hardpoints_lut.npz", fs)
    acc = lut_accuracy(fs, lut, n=600, seed=3)
    assert acc["position_error_max_mm"] < 0.05
    assert acc["fz_error_max_n"] < 0.5
    assert 500 < acc["fz_mean_n"] < 3000  # the states are loaded ~1 kN wheels


def test_save_load_round_trip_and_hash_mismatch(tmp_path, fs):
    lut = build_lut(fs, n_xd=11, n_xa=5)
    path = lut.save(tmp_path / "lut.npz")
    back = load_lut(path, fs)
    assert np.array_equal(back.table, lut.table)
    edited = tmp_path / "vehicle.toml"
    edited.write_text(FS_PATH.read_text().replace("total_mass_kg = 280.0", "total_mass_kg = 281.0"))
    other = load_vehicle(edited)
    with pytest.raises(LutError, match=r"lut\.npz: lookup table was built for vehicle hash .* rebuild it"):
        load_lut(path, other)


def test_missing_and_corrupt_tables_are_clear_errors(tmp_path, fs):
    with pytest.raises(LutError, match="not found"):
        load_lut(tmp_path / "nope.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file at all")
    with pytest.raises(LutError, match=r"bad\.npz: not a readable lookup table"):
        load_lut(bad)
    good = build_lut(fs, n_xd=5, n_xa=3).save(tmp_path / "t.npz")
    trunc = tmp_path / "trunc.npz"
    shutil.copy(good, trunc)
    trunc.write_bytes(good.read_bytes()[:200])
    with pytest.raises(LutError, match="trunc.npz"):
        load_lut(trunc)


def test_out_of_table_states_clamp_and_flag_never_nan(fs):
    lut = load_lut(MODELS / "fs_car" / "hardpoints_lut.npz", fs)
    x_d = np.array([[0.0, 0.1, -0.1, np.nan], [0.0, 0.0, 0.0, 0.0]])
    vals, ok = lut.interpolate(x_d, np.array([0.0, 0.5]))
    assert np.isfinite(vals).all()
    assert ok.tolist() == [[True, False, False, False], [False, False, True, True]]


def test_batched_lookup_equals_one_by_one(fs):
    lut = load_lut(MODELS / "fs_car" / "hardpoints_lut.npz", fs)
    rng = np.random.default_rng(0)
    x_d = rng.uniform(-0.03, 0.03, (50, 4))
    x_a = rng.uniform(-0.03, 0.03, 50)
    batch, _ = lut.interpolate(x_d, x_a)
    single = np.concatenate([lut.interpolate(x_d[i:i + 1], x_a[i:i + 1])[0] for i in range(50)])
    assert np.array_equal(batch, single)
