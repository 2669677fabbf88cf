"""Issue 11 "fail closed, clear errors": every user error is one line naming what to fix, with
the documented exit code (fsae_wheelload/errors.py: 2 usage, 3 config/file, 1 run-time)."""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import FS_CAR, REPO

from fsae_wheelload.cli import main
from fsae_wheelload.errors import ExitCode

MODEL = REPO / "models" / "fs_car" / "damper_b_pinn.onnx"
SEDAN = REPO / "models" / "sedan" / "vehicle.toml"
VEH = ["--vehicle", str(FS_CAR), "--physics-only"]


def _one_line_error(capsys, *needles: str) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.strip().count("\n") == 0, err
    for n in needles:
        assert n in err, (n, err)
    return err


# ------------------------------------------------------------------ explicit --model must be usable
def test_replay_corrupt_model_is_an_error_not_physics(rt_log, tmp_path, capsys):
    bad = tmp_path / "corrupt.onnx"
    bad.write_bytes(b"\x08\x07garbage" * 50)
    rc = main(["replay", str(rt_log), "--vehicle", str(FS_CAR), "--model", str(bad),
               "--out", str(tmp_path / "e.csv")])
    assert rc == ExitCode.CONFIG
    _one_line_error(capsys, "corrupt.onnx", "--model")
    assert not (tmp_path / "e.csv").exists()


@pytest.mark.skipif(not MODEL.is_file(), reason="no shipped model")
def test_replay_model_for_another_vehicle_is_an_error(rt_log, tmp_path, capsys):
    rc = main(["replay", str(rt_log), "--vehicle", str(SEDAN), "--model", str(MODEL),
               "--out", str(tmp_path / "e.csv")])
    assert rc == ExitCode.CONFIG
    _one_line_error(capsys, str(MODEL))


def test_replay_missing_model_is_an_error(rt_log, tmp_path, capsys):
    rc = main(["replay", str(rt_log), "--vehicle", str(FS_CAR), "--model", str(tmp_path / "nope.onnx"),
               "--out", str(tmp_path / "e.csv")])
    assert rc == ExitCode.CONFIG
    _one_line_error(capsys, "nope.onnx", "not found")


def test_run_still_falls_back_to_physics_on_a_bad_model(tmp_path):
    from fsae_wheelload.estimator import build_estimator

    bad = tmp_path / "corrupt.onnx"
    bad.write_bytes(b"garbage")
    est = build_estimator(FS_CAR, model_path=bad)  # what `run` builds: strict_model=False
    assert est.model is None and "corrupt.onnx" in est.model_unavailable_reason


# ------------------------------------------------------------------ --channels checked at start-up
def _channels(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "channels.toml"
    p.write_text(text)
    return p


def test_misspelt_required_signal_names_the_key(rt_log, tmp_path, capsys):
    ch = _channels(tmp_path, '[channels.damper_fl]\nsignal = "DamperFLx"\n')
    rc = main(["replay", str(rt_log), *VEH, "--channels", str(ch), "--out", str(tmp_path / "e.csv")])
    assert rc == ExitCode.CONFIG
    _one_line_error(capsys, str(ch), "channels.damper_fl.signal", "DamperFLx")


def test_misspelt_optional_signal_is_not_accepted_silently(rt_log, tmp_path, capsys):
    ch = _channels(tmp_path, '[channels.upright_accel_fl]\nsignal = "UprightAcelFL"\n')
    rc = main(["replay", str(rt_log), *VEH, "--channels", str(ch), "--out", str(tmp_path / "e.csv")])
    assert rc == ExitCode.CONFIG
    _one_line_error(capsys, "channels.upright_accel_fl.signal", "UprightAcelFL")
    ch = _channels(tmp_path, '[channels.speed]\nmessage = "VehSpeed"\n')
    rc = main(["replay", str(rt_log), *VEH, "--channels", str(ch), "--out", str(tmp_path / "e.csv")])
    assert rc == ExitCode.CONFIG
    _one_line_error(capsys, "channels.speed.message", "VehSpeed")


def test_run_checks_the_channel_map_before_opening_the_bus(tmp_path, capsys):
    ch = _channels(tmp_path, '[channels.rack]\nsignal = "RackPosition"\n')
    rc = main(["run", "--interface", "virtual", "--channel", "x", "--vehicle", str(FS_CAR), "--physics-only",
               "--channels", str(ch), "--duration", "0.1"])
    assert rc == ExitCode.CONFIG
    _one_line_error(capsys, "channels.rack.signal", "RackPosition")


def test_a_correct_channel_map_still_replays(rt_log, tmp_path):
    ch = _channels(tmp_path, '[channels.damper_fl]\nsignal = "DamperFL"\n[channels.upright_accel_fl]\n'
                             'signal = "UprightAccelFL"\n')
    assert main(["replay", str(rt_log), *VEH, "--channels", str(ch), "--out", str(tmp_path / "e.csv")]) == 0


# ------------------------------------------------------------------ output paths
def test_out_that_is_a_file_or_under_a_file(rt_log, tmp_path, capsys):
    # a folder as --out is a season's results folder (tests/test_season_replay.py); a file is not
    f = tmp_path / "file.txt"
    f.write_text("x")
    rc = main(["replay", str(rt_log), *VEH, "--out", str(f)])
    assert rc == ExitCode.CONFIG
    _one_line_error(capsys, "--out", "is a file")
    rc = main(["replay", str(rt_log), *VEH, "--out", str(f / "results")])
    assert rc == ExitCode.CONFIG
    _one_line_error(capsys, "--out", "file.txt is a file")
    rc = main(["replay", str(rt_log), *VEH, "--out", str(f / "sub" / "e.csv")])
    assert rc == ExitCode.CONFIG
    _one_line_error(capsys, "--out", "file.txt is a file")
    rc = main(["replay", str(rt_log), *VEH, "--out", str(tmp_path / "e.csv"), "--plot", str(f / "p.png")])
    assert rc == ExitCode.CONFIG
    _one_line_error(capsys, "--plot", "file.txt is a file")


def test_plot_without_suffix_names_the_real_file(rt_log, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    rc = main(["replay", str(rt_log), *VEH, "--out", str(tmp_path / "e.csv"), "--plot", str(tmp_path / "out" / "x")])
    assert rc == 0
    out = capsys.readouterr().out
    real = tmp_path / "out" / "x.png"
    assert real.is_file() and str(real) in out


# ------------------------------------------------------------------ option values
@pytest.mark.parametrize("opt", [["--deadline-ms", "-1"], ["--duration", "-1"], ["--rate", "0"],
                                 ["--deadline-ms", "nan"]])
def test_run_rejects_negative_values_as_usage_errors(opt, capsys):
    with pytest.raises(SystemExit) as ei:
        main(["run", "--interface", "virtual", "--vehicle", str(FS_CAR), *opt])
    assert ei.value.code == ExitCode.USAGE
    assert opt[0] in capsys.readouterr().err


# ------------------------------------------------------------------ the documented codes
def test_readme_exit_code_table_is_the_code():
    import re

    readme = (REPO / "README.md").read_text()
    sec = readme.split("## Exit codes", 1)[1].split("\n## ", 1)[0]
    codes = [int(c) for c in re.findall(r"^\| (\d) \|", sec, re.MULTILINE)]
    assert codes == sorted(int(c) for c in ExitCode)
    unit = (REPO / "deploy" / "fsae-wheelload.service").read_text()
    assert f"RestartPreventExitStatus={int(ExitCode.USAGE)} {int(ExitCode.CONFIG)}" in unit


def test_demo_with_no_estimates_is_a_runtime_failure(tmp_path, rt_messages, capsys):
    from fsae_wheelload.demo import write_log

    imu_only = write_log([m for m in rt_messages if m.arbitration_id == 258][:200], tmp_path / "imu.blf")
    assert main(["demo", "--log", str(imu_only), "--vehicle", str(FS_CAR), "--speed", "4", "--duration", "1",
                 "--no-plot", "--json"]) == ExitCode.FAILURE


def test_lut_build_out_that_is_a_directory(tmp_path, capsys):
    assert main(["lut", "build", str(FS_CAR), "-o", str(tmp_path), "--n-xd", "5", "--n-xa", "3"]) == ExitCode.CONFIG
    _one_line_error(capsys, "--out", "is a directory")
