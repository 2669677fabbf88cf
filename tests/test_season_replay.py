"""A season of logs (`replay LOGS --out RESULTS/`): the same bytes on a LocalCluster as in process
and as `replay` on each log alone, a failing log isolated, folder / glob expansion, and the old
`--out FILE.csv` behaviour unchanged."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import FS_CAR, REPO

from fsae_wheelload.cli import main
from fsae_wheelload.errors import ExitCode
from fsae_wheelload.replay import INPUT_COLUMNS
from fsae_wheelload.season import SUMMARY_COLUMNS, expand_logs, log_ids

VEH = ["--vehicle", str(FS_CAR)]  # with the shipped model: the workers build their own session
OK_IDS = ["a__run1.blf", "b__notruth.blf", "b__run1.blf"]
BAD_IDS = ["c__bad.blf", "c__trunc.blf"]


@pytest.fixture(scope="module")
def season_logs(rt_log, rt_messages, rt_db, tmp_path_factory) -> Path:
    """logs/a/run1.blf (4 s), logs/b/run1.blf (its second half: same name, other folder),
    logs/b/notruth.blf (no transducer frames), logs/c/bad.blf (garbage), logs/c/trunc.blf (cut in the header)."""
    from fsae_wheelload.canio.logs import write_messages

    root = tmp_path_factory.mktemp("season") / "logs"
    (root / "a").mkdir(parents=True)
    (root / "a" / "run1.blf").write_bytes(rt_log.read_bytes())
    write_messages(rt_messages[len(rt_messages) // 2:], root / "b" / "run1.blf")
    wft = rt_db.get_message_by_name("WheelForceTransducer").frame_id
    write_messages([m for m in rt_messages[: len(rt_messages) // 2] if m.arbitration_id != wft],
                   root / "b" / "notruth.blf")
    (root / "c").mkdir()
    (root / "c" / "bad.blf").write_bytes(b"\x00garbage" * 100)
    (root / "c" / "trunc.blf").write_bytes(rt_log.read_bytes()[:100])
    return root


@pytest.fixture(scope="module")
def seasons(season_logs):
    """The same glob in process (--workers 0) and on a LocalCluster of 2 workers."""
    pytest.importorskip("distributed")
    out = season_logs.parent
    rcs = {}
    for name, workers in (("seq", "0"), ("dist", "2")):
        rcs[name] = main(["replay", str(season_logs / "**" / "*.blf"), *VEH, "--out", str(out / name),
                          "--workers", workers])
    return out, rcs


def _files(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()
            and p.name != "summary.json"}


def test_distributed_is_byte_identical_to_sequential(seasons):
    out, rcs = seasons
    assert rcs == {"seq": ExitCode.PARTIAL, "dist": ExitCode.PARTIAL}
    seq, dist = _files(out / "seq"), _files(out / "dist")
    assert sorted(seq) == sorted(dist)
    assert {f"logs/{i}/{f}" for i in OK_IDS for f in ("estimates.csv", "metrics.json")} <= set(seq)
    for k in seq:
        assert seq[k] == dist[k], k
    s_seq = json.loads((out / "seq" / "summary.json").read_text())
    s_dist = json.loads((out / "dist" / "summary.json").read_text())
    assert s_seq["pooled"] == s_dist["pooled"] == json.loads((out / "seq" / "pooled_metrics.json").read_text())
    assert s_seq["failed"] == s_dist["failed"] == BAD_IDS
    assert "in process" in s_seq["engine"] and "LocalCluster, 2 worker" in s_dist["engine"]


def test_each_log_is_the_replay_of_that_log_alone_and_pooled_is_replay_of_all(seasons, season_logs, tmp_path,
                                                                                   capsys):
    out, _ = seasons
    ok = [season_logs / i.replace("__", "/") for i in OK_IDS]
    for lid, log in zip(OK_IDS, ok):
        alone = tmp_path / f"{lid}.csv"
        assert main(["replay", str(log), *VEH, "--out", str(alone), "--json"]) == 0
        m = json.loads(capsys.readouterr().out)
        m.pop("wall_s")
        per = json.loads((out / "dist" / "logs" / lid / "metrics.json").read_text())
        row = per.pop("summary")
        assert per == m and row["status"] == "ok" and row["log_id"] == lid
        lines = (out / "dist" / "logs" / lid / "estimates.csv").read_text().splitlines()
        assert lines[0].split(",")[-3:] == list(INPUT_COLUMNS)
        n_base = len(lines[0].split(",")) - len(INPUT_COLUMNS)
        assert "\n".join(",".join(ln.split(",")[:n_base]) for ln in lines) + "\n" == alone.read_text()
    assert main(["replay", *map(str, ok), *VEH, "--out", str(tmp_path / "all.csv"), "--json"]) == 0
    pooled = json.loads(capsys.readouterr().out)
    pooled.pop("wall_s")
    assert json.loads((out / "dist" / "pooled_metrics.json").read_text()) == pooled
    assert pooled["segments"] == 3


def test_failing_logs_are_isolated_and_reported(seasons, season_logs):
    out, _ = seasons
    with open(out / "dist" / "summary.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == list(SUMMARY_COLUMNS)
    assert [r["log_id"] for r in rows] == sorted(OK_IDS + BAD_IDS)  # input (sorted glob) order
    by = {r["log_id"]: r for r in rows}
    for i in BAD_IDS:
        assert by[i]["status"] == "failed" and by[i]["error"] and by[i]["rmse_n"] == ""
        assert not (out / "dist" / "logs" / i).exists()
    assert "bad.blf" in by["c__bad.blf"]["error"] and "no CAN frames" in by["c__trunc.blf"]["error"]
    for i in OK_IDS:
        assert by[i]["status"] == "ok" and by[i]["error"] == "" and by[i]["car"] == "fs_car"
        assert len(by[i]["vehicle_sha256"]) == 64 and len(by[i]["model_sha256"]) == 64
        assert float(by[i]["frac_model"]) + float(by[i]["frac_physics_fallback"]) + float(
            by[i]["frac_degraded"]) + float(by[i]["frac_no_output"]) == pytest.approx(1.0, abs=1e-5)
        assert by[i]["date"].endswith("Z") and int(by[i]["frames"]) > 0
    assert by["a__run1.blf"]["coverage_95"] != "" and by["b__notruth.blf"]["coverage_95"] == ""
    assert by["b__notruth.blf"]["rmse_fl_n"] == "" and by["a__run1.blf"]["rmse_fl_n"] != ""
    assert float(by["a__run1.blf"]["minutes"]) == pytest.approx(4.0 / 60, abs=0.01)


def test_failing_log_named_on_stderr_and_all_failed_is_exit_1(season_logs, tmp_path, capsys):
    rc = main(["replay", str(season_logs / "c"), *VEH, "--physics-only", "--out", str(tmp_path / "r"),
               "--workers", "0"])
    assert rc == ExitCode.FAILURE
    err = capsys.readouterr().err
    assert "FAILED" in err and str(season_logs / "c" / "bad.blf") in err and "trunc.blf" in err
    rows = list(csv.DictReader((tmp_path / "r" / "summary.csv").read_text().splitlines()))
    assert [r["status"] for r in rows] == ["failed", "failed"]
    assert json.loads((tmp_path / "r" / "summary.json").read_text())["pooled"] is None


def test_physics_only_season_in_process(season_logs, tmp_path):
    rc = main(["replay", str(season_logs / "a" / "run1.blf"), *VEH, "--physics-only", "--out", str(tmp_path / "r"),
               "--workers", "0"])
    assert rc == ExitCode.OK
    (row,) = csv.DictReader((tmp_path / "r" / "summary.csv").read_text().splitlines())
    assert row["log_id"] == "run1.blf" and row["model_sha256"] == "" and row["backend"] == "physics"
    assert float(row["frac_physics_fallback"]) > 0.9


def test_glob_and_folder_expansion(season_logs, tmp_path):
    root = season_logs
    all_blf = sorted(str(p) for p in root.rglob("*.blf"))
    assert [str(p) for p in expand_logs([root])] == all_blf
    assert [str(p) for p in expand_logs([str(root / "**" / "*.blf")])] == all_blf
    assert [str(p) for p in expand_logs([str(root / "*" / "run1.blf")])] == [str(root / "a" / "run1.blf"),
                                                                           str(root / "b" / "run1.blf")]
    # explicit files keep their place, a path found twice is kept once
    b = root / "b" / "run1.blf"
    assert expand_logs([b, str(root / "a"), b]) == [b, root / "a" / "run1.blf"]
    assert log_ids([root / "a" / "run1.blf", root / "b" / "run1.blf"]) == ["a__run1.blf", "b__run1.blf"]
    assert log_ids([root / "a" / "run1.blf"]) == ["run1.blf"]
    # the results folder inside the logs folder is not read as logs
    res = root / "res"
    res.mkdir()
    (res / "x.csv").write_text("t\n")
    try:
        assert all("res" not in p.parts for p in expand_logs([root], exclude=res))
    finally:
        (res / "x.csv").unlink()
        res.rmdir()
    from fsae_wheelload.errors import ConfigError

    # an earlier run's results folder (it holds summary.csv) and text files are not logs to a folder
    # search; .csv / .log logs are taken when named
    old = root / "old_results"
    (old / "logs" / "x").mkdir(parents=True)
    (old / "summary.csv").write_text("log\n")
    (old / "logs" / "x" / "estimates.csv").write_text("t\n")
    (old / "logs" / "x" / "copy.blf").write_bytes(b"")
    (root / "notes.log").write_text("a text file\n")
    try:
        found = [str(p) for p in expand_logs([root])]
        assert found == all_blf
        assert expand_logs([root / "notes.log"]) == [root / "notes.log"]
    finally:
        import shutil

        shutil.rmtree(old)
        (root / "notes.log").unlink()
    # two logs that would share a results folder
    with pytest.raises(ConfigError, match="would both be written"):
        log_ids([root / "a" / "run1.blf", root / "a__run1.blf"])

    with pytest.raises(ConfigError, match="matches no file"):
        expand_logs([str(tmp_path / "**" / "*.blf")])
    with pytest.raises(ConfigError, match="no CAN logs"):
        expand_logs([tmp_path])


def test_out_csv_keeps_one_csv_for_all_logs(season_logs, tmp_path, capsys):
    """`--out x.csv` is the old single-CSV replay; a glob gives what the files named one by one give."""
    files = [season_logs / "a" / "run1.blf", season_logs / "b" / "run1.blf"]
    assert main(["replay", *map(str, files), *VEH, "--physics-only", "--out", str(tmp_path / "x.csv")]) == 0
    assert main(["replay", str(season_logs / "*" / "run1.blf"), *VEH, "--physics-only",
                 "--out", str(tmp_path / "g.csv")]) == 0
    assert (tmp_path / "x.csv").read_bytes() == (tmp_path / "g.csv").read_bytes()
    head = (tmp_path / "x.csv").read_text().splitlines()[0].split(",")
    assert head[:2] == ["t", "segment"] and "speed_mps" not in head
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.csv", "x.csv"]
    assert main(["replay", str(tmp_path / "nothing" / "*.blf"), *VEH, "--out", str(tmp_path / "n.csv")]) \
        == ExitCode.CONFIG
    assert "matches no file" in capsys.readouterr().err


def test_cli_import_does_not_import_dask():
    """The lean logger install has no dask: the CLI and single-file replay must not need it."""
    code = ("import sys, fsae_wheelload.cli, fsae_wheelload.cli.replay, fsae_wheelload.season, "
            "fsae_wheelload.engine; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed', 'torch')]; "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], check=False, cwd=REPO, capture_output=True, text=True,
                       env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stdout + r.stderr


def test_a_task_sends_back_totals_not_rows(season_logs, tmp_path):
    """The client pools a season from a few kB per log (a 100 h season must not need 100 h of rows)."""
    import pickle

    from fsae_wheelload.replay import ReplayTotals, metrics
    from fsae_wheelload.season import ReplayConfig, replay_one_log

    log = season_logs / "a" / "run1.blf"
    cfg = ReplayConfig(vehicle=str(FS_CAR))
    totals, row, _ = replay_one_log(str(log), "a/run1.blf", "a__run1.blf", str(tmp_path), cfg, {})
    assert isinstance(totals, ReplayTotals) and row["log_id"] == "a__run1.blf"
    assert len(pickle.dumps(totals)) < 8192
    r = cfg.replay(str(log))
    r.logs = ["a/run1.blf"]
    assert totals.metrics() == metrics(r) and totals.triggers == r.n > 1000
