"""Replay: CLI CSV / table / JSON / plot, segments, clear errors; metric definitions by hand."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import FS_CAR

from fsae_wheelload.cli import main
from fsae_wheelload.demo import write_log
from fsae_wheelload.metrics import (
    ErrorSums,
    coverage_95,
    gaussian_nll,
    max_error_mean_over_segments,
    mean_sigma,
    rmse,
)

VEH = ["--vehicle", str(FS_CAR), "--physics-only"]


def test_metrics_by_hand():
    est = np.array([[1.0, 0, 0, 0], [3.0, 0, 0, 0], [0.0, 0, 0, 0], [10.0, 0, 0, np.nan]])
    true = np.array([[0.0, 0, 0, 0], [0.0, 0, 0, 0], [0.0, 0, 0, 0], [0.0, 0, 0, 1.0]])
    np.testing.assert_allclose(rmse(est, true)[:3], [np.sqrt((1 + 9 + 0 + 100) / 4), 0, 0])
    assert rmse(est, true)[3] == 0.0  # NaN row ignored for that corner only
    seg = np.array([0, 0, 1, 1])
    np.testing.assert_allclose(max_error_mean_over_segments(est, true, seg)[0], (3 + 10) / 2)
    np.testing.assert_allclose(max_error_mean_over_segments(est, true)[0], 10)
    sig = np.ones_like(est)
    np.testing.assert_allclose(coverage_95(est, sig, true)[0], 0.5)  # |1|, |0| inside; 3, 10 outside
    np.testing.assert_allclose(mean_sigma(sig * 2)[0], 2.0)
    nll = gaussian_nll(np.zeros((1, 4)), np.ones((1, 4)), np.ones((1, 4)))
    np.testing.assert_allclose(nll, 0.5 * np.log(2 * np.pi) + 0.5)
    assert np.isnan(rmse(np.full((2, 4), np.nan), np.zeros((2, 4)))).all()


def test_error_sums_give_the_metric_functions_and_add_segment_by_segment():
    rng = np.random.default_rng(3)
    n = 3000
    true = rng.normal(1000, 200, (n, 4))
    est = true + rng.normal(0, 30, (n, 4))
    sig = np.abs(rng.normal(30, 5, (n, 4)))
    phys = true + rng.normal(0, 60, (n, 4))
    est[rng.random((n, 4)) < 0.01] = np.nan
    true[rng.random((n, 4)) < 0.02] = np.nan
    sig[:10, 1] = 0.0  # no NLL there
    true[2000:, 3] = np.nan  # the last segment has no usable row at RR
    seg = np.repeat([0, 1, 2], 1000)
    whole = ErrorSums.of(est, sig, true, phys, seg)
    f = whole.figures()
    ref = {"rmse_n": rmse(est, true), "max_error_n": max_error_mean_over_segments(est, true, seg),
           "coverage_95": coverage_95(est, sig, true), "mean_sigma_n": mean_sigma(sig, true),
           "nll": gaussian_nll(est, sig, true), "physics_rmse_n": rmse(phys, true)}
    for k, v in ref.items():
        np.testing.assert_allclose(f[k], v, rtol=1e-12, err_msg=k)
    parts = ErrorSums.zero()
    for i in range(3):  # a season: each log's sums on their own, added in log order
        rows = seg == i
        parts = parts + ErrorSums.of(est[rows], sig[rows], true[rows], phys[rows])
    assert parts.to_dict() == whole.to_dict()
    assert np.isnan(ErrorSums.zero().figures()["rmse_n"]).all()


def test_replay_cli_csv_table_plot(rt_log, tmp_path, capsys):
    out, png = tmp_path / "est.csv", tmp_path / "est.png"
    assert main(["replay", str(rt_log), *VEH, "--out", str(out), "--plot", str(png)]) == 0
    text = capsys.readouterr().out
    assert "RMSE" in text and "MaxError" in text and "FL" in text
    head = out.read_text().splitlines()[0].split(",")
    assert head[:2] == ["t", "segment"] and "fz_est_fl" in head and "fz_sigma_rr" in head and "mode" in head
    assert "fz_true_fl" in head
    data = np.genfromtxt(out, delimiter=",", names=True)
    assert data.shape[0] == 2000  # 4 s of Dampers at 500 Hz
    assert png.stat().st_size > 10_000


def test_replay_json_two_segments(rt_log, rt_messages, tmp_path, capsys):
    asc = write_log(rt_messages[: len(rt_messages) // 2], tmp_path / "half.asc")
    out = tmp_path / "e.csv"
    assert main(["replay", str(rt_log), str(asc), *VEH, "--out", str(out), "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    for c in ("fl", "fr", "rl", "rr"):
        assert m[c]["rmse_n"] > 0 and m[c]["max_error_n"] >= m[c]["rmse_n"]
    assert set(m["mode_counts"]) == {"MODEL", "PHYSICS_FALLBACK", "DEGRADED", "NO_OUTPUT"}
    assert m["frames"] == len(rt_messages) + len(rt_messages) // 2 and m["segments"] == 2
    d = np.genfromtxt(out, delimiter=",", names=True)
    est = np.stack([d[f"fz_est_{c}"] for c in ("fl", "fr", "rl", "rr")], -1)
    tru = np.stack([d[f"fz_true_{c}"] for c in ("fl", "fr", "rl", "rr")], -1)
    seg = d["segment"].astype(int)
    assert set(seg) == {0, 1}
    maxima = [np.nanmax(np.abs(est[seg == s, 0] - tru[seg == s, 0])) for s in (0, 1)]
    assert m["fl"]["max_error_n"] == pytest.approx(np.mean(maxima), abs=0.05)  # CSV rounds to 0.01 N


def test_replay_errors_name_the_file(tmp_path, rt_messages, capsys):
    out = str(tmp_path / "x.csv")
    missing = tmp_path / "nope.blf"
    assert main(["replay", str(missing), *VEH, "--out", out]) == 3
    assert str(missing) in capsys.readouterr().err
    empty = tmp_path / "empty.blf"
    empty.write_bytes(b"")
    assert main(["replay", str(empty), *VEH, "--out", out]) == 3
    assert "empty" in capsys.readouterr().err
    bad = tmp_path / "bad.blf"
    bad.write_bytes(b"\x00garbage" * 100)
    assert main(["replay", str(bad), *VEH, "--out", out]) == 3
    assert str(bad) in capsys.readouterr().err
    imu_only = write_log([m for m in rt_messages if m.arbitration_id == 258][:100], tmp_path / "imu.asc")
    assert main(["replay", str(imu_only), *VEH, "--out", out]) == 3
    err = capsys.readouterr().err
    assert "Dampers" in err and "Steering" in err and str(imu_only) in err


def test_replay_without_truth_has_no_metrics(rt_messages, tmp_path, capsys):
    log = write_log([m for m in rt_messages if m.arbitration_id != 512][:3000], tmp_path / "notruth.blf")
    out = tmp_path / "e.csv"
    assert main(["replay", str(log), *VEH, "--out", str(out), "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert "fl" not in m and sum(m["mode_counts"].values()) == m["triggers"] > 0
    assert "fz_true_fl" not in out.read_text().splitlines()[0]


def test_csv_text_is_savetxt_byte_for_byte():
    """write_csv's writer gives np.savetxt's bytes (NaN, -0, large, integer columns, block edges)."""
    import io

    from fsae_wheelload.replay import _csv_text

    rng = np.random.default_rng(0)
    arr = rng.normal(0, 2000, (9000, 6))
    arr[:, 1] = rng.integers(0, 1 << 16, 9000)
    arr[rng.random(arr.shape) < 0.05] = np.nan
    arr[:, 1] = np.nan_to_num(arr[:, 1])
    arr[::7, 2] = -0.0
    arr[::11, 3] = -0.004  # rounds to -0.00
    arr[::13, 4] = 1e300
    fmt = ["%.6f", "%d", "%.2f", "%.2f", "%.4f", "%.2f"]
    buf = io.StringIO()
    np.savetxt(buf, arr, fmt=fmt, delimiter=",", header="a,b,c,d,e,f", comments="")
    for block in (4096, 1, 8999, 10_000):
        assert _csv_text(arr, fmt, "a,b,c,d,e,f", rows_per_call=block) == buf.getvalue()
    assert _csv_text(arr[:0], fmt, "a,b,c,d,e,f") == "a,b,c,d,e,f\n"


def test_cli_batch_default_is_the_library_default():
    from fsae_wheelload.cli import build_parser
    from fsae_wheelload.replay import DEFAULT_BATCH

    args = build_parser().parse_args(["replay", "--vehicle", "v.toml", "--out", "x.csv", "a.blf"])
    assert args.batch == DEFAULT_BATCH
