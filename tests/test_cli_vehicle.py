"""`fsae-wheelload vehicle check` and `lut build/check` as a user runs them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fsae_wheelload.cli import main
from fsae_wheelload.physics.vehicle import G

MODELS = Path(__file__).resolve().parents[1] / "models"
FS = MODELS / "fs_car" / "vehicle.toml"


def test_vehicle_check_json_has_mass_and_static_loads(capsys):
    assert main(["vehicle", "check", str(FS), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["total_mass_kg"] == 280.0
    assert set(rep["static_fz_n"]) == {"fl", "fr", "rl", "rr"}
    assert sum(rep["static_fz_n"].values()) == pytest.approx(280.0 * G, rel=1e-3)
    assert rep["lookup_table"]["position_error_max_mm"] < 0.05
    for c in ("fl", "rl"):
        assert 0.5 < rep["corners"][c]["motion_ratio"] < 1.5
        assert 0 < rep["corners"][c]["roll_centre_height_mm"] < 150


def test_vehicle_check_text_report(capsys):
    assert main(["vehicle", "check", str(FS)]) == 0
    out = capsys.readouterr().out
    assert "static Fz" in out and "roll centre" in out and "lookup table" in out


def test_lut_build_then_check_and_stale_table_is_refused(tmp_path, capsys):
    veh = tmp_path / "vehicle.toml"
    veh.write_text(FS.read_text())
    out = tmp_path / "lut.npz"
    assert main(["lut", "build", str(veh), "-o", str(out), "--n-xd", "21", "--n-xa", "11"]) == 0
    assert out.is_file()
    assert main(["lut", "check", str(veh), str(out), "--json"]) == 0
    acc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert acc["position_error_max_mm"] < 1.0
    veh.write_text(FS.read_text().replace("cla_m2 = 3.2", "cla_m2 = 3.3"))
    assert main(["lut", "check", str(veh), str(out)]) == 3
    err = capsys.readouterr().err
    assert "lut.npz" in err and "rebuild" in err


def test_bad_vehicle_file_is_one_line_error_exit_3(tmp_path, capsys):
    bad = tmp_path / "vehicle.toml"
    bad.write_text(FS.read_text().replace("u1 = [140.0, 265.0, 285.0]", "u1 = [140.0, 265.0]"))
    assert main(["vehicle", "check", str(bad)]) == 3
    err = capsys.readouterr().err
    assert "front.hardpoints_mm.u1" in err and "3 finite numbers" in err and "Traceback" not in err
