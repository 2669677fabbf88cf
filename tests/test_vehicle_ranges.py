"""Issue 11: every physical key of a vehicle file has a plausible range (a wrong unit fails
`vehicle check` naming file, key, value and range), the shipped files pass, the doc agrees."""

from __future__ import annotations

import copy
import re
import tomllib
from pathlib import Path

import pytest

from fsae_wheelload.cli import main
from fsae_wheelload.errors import ExitCode
from fsae_wheelload.physics.vehicle import _SCHEMA, PLAUSIBLE_RANGES, VehicleConfigError, load_vehicle

REPO = Path(__file__).resolve().parents[1]
FS = REPO / "models" / "fs_car" / "vehicle.toml"
SHIPPED = sorted((REPO / "models").glob("*/vehicle.toml"))


def test_spring_rate_in_n_per_m_fails_vehicle_check(tmp_path, capsys):
    bad = tmp_path / "vehicle.toml"
    text = FS.read_text()
    assert "rate_n_per_mm = 35.0" in text
    bad.write_text(text.replace("rate_n_per_mm = 35.0", "rate_n_per_mm = 35000.0", 1))
    assert main(["vehicle", "check", str(bad)]) == ExitCode.CONFIG
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("\n") == 1
    for needle in (str(bad), "front.spring.rate_n_per_mm", "35000", "[1, 1000] N/mm"):
        assert needle in err, (needle, err)


@pytest.mark.parametrize("path", SHIPPED, ids=[p.parent.name for p in SHIPPED])
def test_shipped_vehicles_are_inside_every_range(path):
    assert len(SHIPPED) >= 6
    load_vehicle(path)


def _numeric_leaves(d: dict, pre: str = ""):
    for k, v in d.items():
        if isinstance(v, dict):
            if k in ("sim", "channels", "sensors"):
                continue
            yield from _numeric_leaves(v, f"{pre}{k}.")
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            yield f"{pre}{k}", None
        elif isinstance(v, list) and v and all(isinstance(x, (int, float)) for x in v):
            yield f"{pre}{k}", 0


def _toml(d: dict, pre: str = "") -> str:
    """Minimal TOML writer for the vehicle schema (scalars, number lists, nested tables)."""
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v + '"'
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)
    lines = [f"{k} = {val(v)}" for k, v in d.items() if not isinstance(v, dict)]
    out = ([f"[{pre[:-1]}]"] if pre and lines else []) + lines
    for k, v in d.items():
        if isinstance(v, dict):
            out.append(_toml(v, f"{pre}{k}."))
    return "\n".join(out) + "\n"


def _set(data: dict, dotted: str, index: int | None, value: float) -> str:
    d = copy.deepcopy(data)
    *tables, key = dotted.split(".")
    t = d
    for k in tables:
        t = t[k]
    if index is None:
        t[key] = value
    else:
        t[key][index] = value
    return _toml(d)


@pytest.mark.parametrize("vehicle", ["fs_car", "sedan"])
def test_every_numeric_key_is_range_checked(tmp_path, vehicle):
    """Set each numeric key (or a vector's first component) far out of range: the error names it."""
    src = REPO / "models" / vehicle / "vehicle.toml"
    data = {k: v for k, v in tomllib.loads(src.read_text()).items() if k not in ("sim", "channels", "sensors")}
    leaves = list(_numeric_leaves(data))
    assert len(leaves) > 60
    p = tmp_path / "vehicle.toml"
    p.write_text(_toml(data))
    load_vehicle(p)  # the writer round-trips the file
    for dotted, index in leaves:
        for value in (1e9, -1e9):
            p.write_text(_set(data, dotted, index, value))
            with pytest.raises(VehicleConfigError) as ei:
                load_vehicle(p)
            assert f"key '{dotted}'" in str(ei.value), (dotted, value, str(ei.value))


def test_range_keys_exist_in_the_schema():
    for k in PLAUSIBLE_RANGES:
        table, key = k.rsplit(".", 1)
        assert key in _SCHEMA.get(table, set()) or table in _SCHEMA and key in _SCHEMA[table] \
            or (k in ("axle.hardpoints_mm", "axle.actuation") and key in _SCHEMA["axle"]), k
        lo, hi = PLAUSIBLE_RANGES[k]
        assert lo < hi


def test_doc_table_is_the_code_table():
    doc = (REPO / "docs" / "vehicle_toml.md").read_text()
    sec = doc.split("## Plausible ranges", 1)[1].split("\n## ", 1)[0]
    rows = re.findall(r"^\| `([^`]+)` \| (\S+) \| (\S+) \|$", sec, re.MULTILINE)
    got = {k.replace("<axle>.", "axle.").removesuffix(".*"): (float(lo), float(hi)) for k, lo, hi in rows}
    assert got == PLAUSIBLE_RANGES
