"""Issue 9 item 6: `tools.train --data DIR` on a team's own logs: plain logs with transducer
frames, splits by file on the command line, by train/ val/ test/ folders or in a manifest whose
keys docs/training_data.md lists; a segment without a split is an error, never "train"."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest

from fsae_wheelload.canio.logs import arrays_to_messages, read_log, write_messages
from tools.train import data as D

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "models" / "fs_car" / "demo" / "autocross_demo.blf"
FS = REPO / "models" / "fs_car" / "vehicle.toml"


@pytest.fixture(scope="module")
def demo_messages():
    return arrays_to_messages(read_log(DEMO))


def _write(msgs, path: Path, start: float, seconds: float, wft: bool = True) -> Path:
    t0 = msgs[0].timestamp + start
    sel = [m for m in msgs if t0 <= m.timestamp < t0 + seconds and (wft or m.arbitration_id != 512)]
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_messages(sel, path)


@pytest.fixture
def plain_logs(tmp_path, demo_messages):
    """Five 1.5 s pieces of the shipped demo log, as a team would drop them in a folder."""
    d = tmp_path / "logs"
    for i, name in enumerate(["day1/run1.blf", "day1/run2.blf", "day1/run3.asc", "day2/run1.blf", "day2/run2.blf"]):
        _write(demo_messages, d / name, 2.0 + 3.0 * i, 1.5)
    return d


def test_plain_logs_without_a_split_are_an_error_not_train(plain_logs):
    with pytest.raises(D.DataError, match=r"run1\.blf.*no split.*--train"):
        D.discover(plain_logs)


def test_splits_by_glob_on_the_command_line(plain_logs):
    rules = D.SplitRules.from_args(train=["day1/*"], val=["day2/run1.blf"], test=[f"{plain_logs}/day2/run2*"])
    segs = D.discover(plain_logs, rules)
    got = {s.name: s.split for s in segs}
    assert got == {"day1/run1": "train", "day1/run2": "train", "day1/run3": "train", "day2/run1": "val",
                   "day2/run2": "test"}
    assert all(s.labelled and s.vehicle == "" for s in segs)


def test_split_file_rule_and_rule_errors(plain_logs):
    rules = D.SplitRules.from_args(train=["day1/*"], split=["day2/run1.blf=val", f"{plain_logs}/day2/run2.blf=test"])
    assert {s.name: s.split for s in D.discover(plain_logs, rules)}["day2/run2"] == "test"
    with pytest.raises(D.DataError, match="FILE=SPLIT"):
        D.SplitRules.from_args(split=["day2/run1.blf=training"])
    with pytest.raises(D.DataError, match="--val 'day3/\\*': matches no CAN log"):
        D.discover(plain_logs, D.SplitRules.from_args(train=["*"], val=["day3/*"]))
    with pytest.raises(D.DataError, match="more than one split"):
        D.discover(plain_logs, D.SplitRules.from_args(train=["*"], val=["day2/*"]))
    with pytest.raises(D.DataError, match="--split nope.blf: not a CAN log"):
        D.discover(plain_logs, D.SplitRules.from_args(train=["*"], split=["nope.blf=val"]))


def test_train_val_test_folders(tmp_path, demo_messages):
    d = tmp_path / "data"
    for i, name in enumerate(["train/a.blf", "train/sub/b.blf", "val/c.blf", "test/d.blf"]):
        _write(demo_messages, d / name, 1.0 + 2.0 * i, 1.0)
    assert {s.name: s.split for s in D.discover(d)} == {"train/a": "train", "train/sub/b": "train",
                                                        "val/c": "val", "test/d": "test"}


def test_loaded_plain_log_has_truth_from_transducer_frames(plain_logs, tmp_path, demo_messages):
    from fsae_wheelload.physics.lut import lut_for
    from fsae_wheelload.physics.vehicle import load_vehicle

    _write(demo_messages, plain_logs / "notruth" / "x.blf", 20.0, 1.0, wft=False)
    segs = D.discover(plain_logs, D.SplitRules.from_args(train=["day*"], val=["notruth/*"]))
    v = load_vehicle(FS)
    loader = D.Loader(v, lut_for(v), tmp_path / "cache")
    by = {s.name: loader.load(s) for s in segs}
    assert by["day1/run1"].has_truth and np.isfinite(by["day1/run1"].arrays["fz_true"]).any()
    assert not by["notruth/x"].has_truth


def _manifest(d: Path, msgs, **keys) -> Path:
    _write(msgs, d / "can.blf", 1.0, 1.0)
    (d / "manifest.json").write_text(json.dumps(keys))
    return d / "manifest.json"


def test_manifest_keys_validated_and_split_required(tmp_path, demo_messages):
    root = tmp_path / "m"
    _manifest(root / "a", demo_messages, split="train", labelled=True, vehicle="fs_car", style="smooth",
              segment="seg_a", log="can.blf", stats={"other": "keys are kept"})
    mf = _manifest(root / "b", demo_messages, split="unassigned")  # what `tools.sim generate` writes
    with pytest.raises(D.DataError, match=r"b/can\.blf: no split"):
        D.discover(root)
    segs = D.discover(root, D.SplitRules.from_args(val=["b/*"]))
    a = next(s for s in segs if s.name == "seg_a")
    assert (a.split, a.labelled, a.vehicle, a.style, a.manifest["stats"]) == ("train", True, "fs_car", "smooth",
                                                                             {"other": "keys are kept"})
    assert next(s for s in segs if s.name == "b").split == "val"
    mf.write_text(json.dumps({"split": "val", "labelled": "yes"}))
    with pytest.raises(D.DataError, match=r"b/manifest\.json: key 'labelled': expected true or false"):
        D.discover(root)
    mf.write_text(json.dumps({"split": "val", "log": "missing.blf"}))
    with pytest.raises(D.DataError, match="key 'log'"):
        D.discover(root)
    mf.write_text(json.dumps({"split": "val"}))
    _write(demo_messages, root / "b" / "second.blf", 3.0, 0.5)
    with pytest.raises(D.DataError, match="holds 2 CAN logs"):
        D.discover(root)
    mf.write_text("{not json")
    with pytest.raises(D.DataError, match="not a readable JSON manifest"):
        D.discover(root)


def test_missing_folder_is_a_data_error(tmp_path):
    with pytest.raises(D.DataError, match="nonexistent: training data folder not found"):
        D.discover(tmp_path / "nonexistent")
    (tmp_path / "empty").mkdir()
    with pytest.raises(D.DataError, match="no segments"):
        D.discover(tmp_path / "empty")


def test_doc_lists_every_manifest_key_the_code_reads():
    doc = (REPO / "docs" / "training_data.md").read_text()
    sec = doc.split("## Manifest keys", 1)[1].split("\n## ", 1)[0]
    rows = {m.group(1): (m.group(2), m.group(3)) for m in
            re.finditer(r"^\| `(\w+)` \| ([^|]+?) \| ([^|]+?) \|", sec, re.MULTILINE)}
    fields = {f.name: f for f in dataclasses.fields(D.Manifest)}
    assert set(rows) == set(fields) | {"name"}, rows.keys()
    for name, f in fields.items():
        typ, default = rows[name]
        assert f.type.split(" |")[0] in typ, (name, typ, f.type)
        want = "required" if f.default is dataclasses.MISSING else json.dumps(f.default)
        if name == "split":
            want = "required"
        assert want in default or (f.default is None and "none" in default.lower()), (name, default, want)


def test_train_cli_user_errors_are_one_line(tmp_path, capsys):
    pytest.importorskip("torch")
    from tools.train.__main__ import cli

    assert cli(["--data", str(tmp_path / "nonexistent"), "--vehicle", str(FS), "--out", str(tmp_path / "m.onnx")]) == 3
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("\n") == 1 and "nonexistent" in err
    with pytest.raises(SystemExit) as ei:
        cli(["--labelled-fraction", "1.5"])
    assert ei.value.code == 2


def test_train_on_plain_logs_cache_and_checkpoint_beside_the_model(plain_logs, tmp_path, monkeypatch):
    pytest.importorskip("torch")
    from fsae_wheelload.onnx_model import read_metadata
    from tools.train.__main__ import cli

    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    out = tmp_path / "model" / "m.onnx"
    rc = cli(["--data", str(plain_logs), "--vehicle", str(FS), "--out", str(out), "--train", "day1/*",
              "--val", "day2/run1.blf", "--test", "day2/run2.blf", "--max-steps", "20", "--hidden", "8,8",
              "--n-samples", "4", "--threads", "1", "--no-progress"])
    assert rc == 0
    assert read_metadata(out)["training_data_hash"]
    assert (out.parent / "train_cache").is_dir() and any((out.parent / "train_cache").iterdir())
    assert out.with_suffix(".pt").is_file()
    assert not any(cwd.iterdir()), list(cwd.iterdir())  # nothing in the working directory
    card = (out.parent / "model_card.md").read_text()
    assert "train: 3 segments" in card and "val: 1 segments" in card
