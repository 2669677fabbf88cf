"""Issue 12 item 4, the season report: one self-contained HTML file from a results folder.

The unit test reads the page as a machine would (it parses, one <img> per expected figure, every
image a PNG data URI, nothing fetched from the network); the browser test looks at it as a person
would: headless Chromium renders it, every figure must have loaded and the screenshot must not be blank.
"""

from __future__ import annotations

import base64
import csv
import json
import os
import re
import shutil
import subprocess
import zlib
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from fsae_wheelload.cli import main

DEMO = Path("models/fs_car/demo/autocross_demo.blf")
CORNERS = ("fl", "fr", "rl", "rr")
SUMMARY_COLS = ["log", "log_id", "date", "car", "vehicle_sha256", "model_sha256", "backend", "minutes", "frames",
                "triggers", "rmse_fl_n", "rmse_fr_n", "rmse_rl_n", "rmse_rr_n", "rmse_n", "physics_rmse_n",
                "coverage_95", "frac_model", "frac_physics_fallback", "frac_degraded", "frac_no_output", "dropouts",
                "time_gaps", "decode_errors", "status", "error"]


# ------------------------------------------------------------------------------------------ fixture


def _replay_one(path: Path, estimator, out_dir: Path) -> dict:
    """One log as season replay writes it: estimates.csv (with speed and accelerations), metrics.json,
    and its summary row; the work is the library's (replay_arrays, write_csv, metrics)."""
    from fsae_wheelload.canio.decode import DecodeCounters, read_log
    from fsae_wheelload.replay import ReplayResult, metrics, replay_arrays, write_csv

    arr = read_log(path)
    counters = DecodeCounters()
    win, est = replay_arrays(arr, estimator, source=str(path), counters=counters)
    r = ReplayResult(win.t, np.zeros(win.n, np.int64), est, win.fz_true, int(arr.t.shape[0]), counters, [str(path)])
    if r.truth is not None and not np.isfinite(r.truth).any():
        r.truth = None
    csv_path = write_csv(r, out_dir / "estimates.csv")
    extra = np.stack([win.speed, win.accel[:, 0], win.accel[:, 1]], -1)
    lines = csv_path.read_text().splitlines()
    rows = [lines[0] + ",speed_mps,ax_mps2,ay_mps2"] + [f"{a},{b:.3f},{c:.3f},{d:.3f}" for a, (b, c, d)
                                                          in zip(lines[1:], extra, strict=True)]
    csv_path.write_text("\n".join(rows).replace("nan", "NaN") + "\n")
    m = metrics(r)
    (out_dir / "metrics.json").write_text(json.dumps(m))
    n = max(1, r.n)
    mc = m["mode_counts"]
    row = {"log": str(path), "log_id": out_dir.name, "date": "2024-06-01T10:00:00+00:00", "car": "fs_car",
           "vehicle_sha256": "3b49dae39da9d8f4dbe3e2af61cda7b6daf143fe698d72e131edd84ef5441d74",
           "model_sha256": "", "backend": m["backend"], "minutes": round(float(win.t[-1] - win.t[0]) / 60, 3),
           "frames": r.frames, "triggers": r.n, "dropouts": 0, "time_gaps": 0,
           "decode_errors": sum(v for k, v in m["decode"].items() if "error" in k and isinstance(v, int)),
           "status": "ok", "error": "",
           **{f"frac_{k.lower()}": round(v / n, 5) for k, v in mc.items()}}
    if r.truth is not None:
        for c in CORNERS:
            row[f"rmse_{c}_n"] = m[c]["rmse_n"]
        row["rmse_n"] = round(float(np.sqrt(np.nanmean((est.fz - r.truth) ** 2))), 3)
        row["physics_rmse_n"] = round(float(np.sqrt(np.nanmean((est.physics_fz - r.truth) ** 2))), 3)
        row["coverage_95"] = round(float(np.mean([m[c]["coverage_95"] for c in CORNERS])), 4)
    return row


def make_results(root: Path, estimator, notruth_log: Path) -> Path:
    """A results folder in the season-replay layout: the demo log (transducers), a log without
    transducers, and one failed log."""
    rows = [_replay_one(DEMO, estimator, root / "logs" / "autocross_demo"),
            _replay_one(notruth_log, estimator, root / "logs" / "notruth")]
    rows[1]["date"] = "2024-06-02T14:30:00+00:00"
    rows.append({"log": "logs/broken.blf", "log_id": "broken", "date": "2024-06-03T09:00:00+00:00", "car": "fs_car",
                 "status": "failed", "error": "LogReadError: logs/broken.blf: not a BLF file (bad magic)"})
    with (root / "summary.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, SUMMARY_COLS)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in SUMMARY_COLS})
    (root / "summary.json").write_text(json.dumps({"engine": "test fixture", "wall_s": 1.0, "logs": rows,
                                                   "pooled": {}, "failed": ["broken"]}))
    return root


@pytest.fixture(scope="module")
def results(tmp_path_factory, rt_estimator, rt_messages) -> Path:
    from fsae_wheelload.demo import write_log

    tmp = tmp_path_factory.mktemp("season_results")
    log = write_log([m for m in rt_messages if m.arbitration_id != 512], tmp / "notruth.blf")
    return make_results(tmp / "results", rt_estimator, log)


EXPECTED = {"autocross_demo": ["fz", "timeline", "error"], "notruth": ["fz", "timeline"], "broken": []}


# ------------------------------------------------------------------------------------------ HTML as data


class _Page(HTMLParser):
    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.imgs: list[dict[str, str]] = []
        self.links: list[str] = []
        self.scripts = 0
        self.failed_rows: list[str] = []
        self._in_failed = False
        self.text: list[str] = []

    def handle_starttag(self, tag, attrs):
        a = {k: v or "" for k, v in attrs}
        if tag == "img":
            self.imgs.append(a)
        if tag == "script":
            self.scripts += 1
        for k in ("src", "href"):
            if k in a:
                self.links.append(a[k])
        if tag == "tr" and "failed" in a.get("class", ""):
            self._in_failed = True
            self.failed_rows.append("")

    def handle_endtag(self, tag):
        if tag == "tr":
            self._in_failed = False

    def handle_data(self, data):
        self.text.append(data)
        if self._in_failed:
            self.failed_rows[-1] += data


def _is_png(raw: bytes) -> tuple[int, int]:
    """Width, height of a valid PNG (signature, IHDR CRC, IEND), else AssertionError."""
    assert raw[:8] == b"\x89PNG\r\n\x1a\n"
    assert raw[12:16] == b"IHDR" and zlib.crc32(raw[12:29]) == int.from_bytes(raw[29:33], "big")
    assert raw[-8:-4] == b"IEND"
    return int.from_bytes(raw[16:20], "big"), int.from_bytes(raw[20:24], "big")


def test_report_html_is_self_contained_with_every_figure(results, tmp_path, capsys):
    out = tmp_path / "report.html"
    assert main(["report", str(results), "-o", str(out), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["figures"] == EXPECTED and rep["logs"] == 3 and rep["failed"] == 1
    page = _Page()
    text = out.read_text(encoding="utf-8")
    page.feed(text)
    page.close()
    assert text.startswith("<!DOCTYPE html>") and text.rstrip().endswith("</html>")
    assert len(page.imgs) == sum(len(v) for v in EXPECTED.values())
    assert [i["data-figure"] for i in page.imgs] == [f for v in EXPECTED.values() for f in v]
    for img in page.imgs:
        src = img["src"]
        assert src.startswith("data:image/png;base64,")
        w, h = _is_png(base64.b64decode(src.split(",", 1)[1], validate=True))
        assert w >= 800 and h >= 150
        assert img.get("alt")
    assert not [u for u in page.links if re.match(r"\s*(https?:)?//", u, re.IGNORECASE)]
    assert not re.search(r"url\(\s*['\"]?(https?:)?//", text, re.IGNORECASE)  # nothing fetched from CSS either
    assert page.scripts == 0
    words = " ".join(page.text)
    assert "No transducers on this outing" in words
    assert len(page.failed_rows) == 1 and "not a BLF file" in page.failed_rows[0]
    for c in ("RMSE", "coverage", "fs_car", "2024-06-01T10:00:00+00:00", "3b49dae39d"):
        assert c in words


def test_report_default_path_and_no_summary_is_a_clear_error(results, tmp_path, capsys):
    assert main(["report", str(results)]) == 0
    assert (results / "report.html").stat().st_size > 50_000
    assert "3 outing(s), 1 failed, 5 figures" in capsys.readouterr().out
    assert main(["report", str(tmp_path)]) == 3
    err = capsys.readouterr().err
    assert "summary.csv" in err and str(tmp_path) in err
    assert main(["report", str(tmp_path / "nope")]) == 3


def test_report_decimates_long_logs_and_says_so(results, tmp_path):
    from fsae_wheelload.report import load_season, render_html

    season = load_season(results)
    page, figs = render_html(season, max_points=1000)
    assert "1 in 15 " in page and figs["autocross_demo"] == ["fz", "timeline", "error"]
    page, _ = render_html(season, max_points=100_000)
    assert "15000 estimates, all plotted" in page


def test_binned_rmse_by_hand():
    from fsae_wheelload.metrics import binned_rmse
    from fsae_wheelload.report import nice_edges

    x = np.array([0.5, 1.5, 1.5, 2.0, 7.0, np.nan])
    est = np.zeros((6, 4))
    true = np.array([[1.0] * 4, [3.0] * 4, [4.0] * 4, [2.0] * 4, [9.0] * 4, [5.0] * 4])
    true[2, 3] = np.nan
    r, n = binned_rmse(x, est, true, np.array([0.0, 1.0, 2.0]))
    np.testing.assert_allclose(r[:, 0], [1.0, np.sqrt((9 + 16 + 4) / 3)])
    np.testing.assert_allclose(r[1, 3], np.sqrt((9 + 4) / 2))
    assert n[:, 0].tolist() == [1, 3] and n[1, 3] == 2
    np.testing.assert_allclose(nice_edges(0, 23.4), np.arange(0, 25, 2))
    e = nice_edges(-14.1, 9.0, symmetric=True)
    assert e[0] == -e[-1] and e[-1] >= 14.1 and 10 <= len(e) - 1 <= 16


# ------------------------------------------------------------------------------------------ browser

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
_PROBE = ("<script>window.addEventListener('load',function(){var im=document.images,ok=0;"
          "for(var i=0;i<im.length;i++){if(im[i].complete&&im[i].naturalWidth>0)ok++;}"
          "document.body.setAttribute('data-figures-loaded',ok+'/'+im.length);});</script>")


def _chromium(args: list[str], profile: Path) -> subprocess.CompletedProcess:
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           "--disable-dev-shm-usage", "--hide-scrollbars", f"--user-data-dir={profile}", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=180, check=False)


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="headless Chromium not installed (Debian: apt-get install chromium)")
def test_report_renders_in_headless_chromium(results, tmp_path):
    from PIL import Image

    out = tmp_path / "report.html"
    assert main(["report", str(results), "-o", str(out)]) == 0
    n_fig = sum(len(v) for v in EXPECTED.values())
    # every figure decoded: the page as shipped plus a probe script (the report itself has no JavaScript)
    probe = tmp_path / "probe.html"
    probe.write_text(out.read_text(encoding="utf-8").replace("</body>", _PROBE + "</body>"), encoding="utf-8")
    r = _chromium(["--virtual-time-budget=10000", "--dump-dom", probe.resolve().as_uri()], tmp_path / "p1")
    assert r.returncode == 0, r.stderr[-2000:]
    m = re.search(r'data-figures-loaded="(\d+)/(\d+)"', r.stdout)
    assert m, "the load probe never ran: " + r.stdout[:300]
    assert (int(m.group(1)), int(m.group(2))) == (n_fig, n_fig)
    # the screenshot a person would see is not blank
    shot = Path(os.environ.get("FSAE_REPORT_SCREENSHOT", tmp_path / "shot.png"))
    r = _chromium([f"--screenshot={shot}", "--window-size=1400,4000", out.resolve().as_uri()], tmp_path / "p2")
    assert r.returncode == 0 and shot.exists(), r.stderr[-2000:]
    img = np.asarray(Image.open(shot).convert("RGB"), np.float64)
    assert img.shape[:2] == (4000, 1400)
    assert img.std() > 20
    colours = np.unique((img[::4, ::4] // 32).reshape(-1, 3), axis=0)
    assert len(colours) >= 12, f"only {len(colours)} colours in the screenshot"
    for y0 in (0, 1000, 2000):  # summary table, first figures, further down: not one empty band
        assert img[y0:y0 + 1000].std() > 10
