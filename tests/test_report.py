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
from conftest import FS_CAR

from fsae_wheelload.cli import main

DEMO = Path("models/fs_car/demo/autocross_demo.blf")
VEH = ["--vehicle", str(FS_CAR), "--physics-only", "--workers", "0"]


# ------------------------------------------------------------------------------------------ fixture


@pytest.fixture(scope="module")
def results(tmp_path_factory, rt_messages) -> Path:
    """The real `fsae-wheelload replay LOGS --out RESULTS/` over three outings: the 30 s demo log
    (transducers fitted), 4 s without transducers, and a log that fails (exit 4, PARTIAL)."""
    from fsae_wheelload.demo import write_log

    tmp = tmp_path_factory.mktemp("season")
    logs = tmp / "logs"
    (logs / "day1").mkdir(parents=True)
    (logs / "day2").mkdir()
    shutil.copy(DEMO, logs / "day1" / "autocross_demo.blf")
    write_log([m for m in rt_messages if m.arbitration_id != 512], logs / "day2" / "notruth.blf")
    (logs / "day2" / "broken.blf").write_bytes(b"\x00not a log" * 50)
    rc = main(["replay", str(logs / "**" / "*.blf"), *VEH, "--out", str(tmp / "results")])
    assert rc == 4  # PARTIAL: broken.blf failed, the others went on
    return tmp / "results"


EXPECTED = {"day1__autocross_demo.blf": ["fz", "timeline", "error"], "day2__broken.blf": [],
            "day2__notruth.blf": ["fz", "timeline"]}


def _expected(results: Path) -> dict[str, list[str]]:
    with (results / "summary.csv").open() as f:
        ids = [r["log_id"] for r in csv.DictReader(f)]
    assert sorted(ids) == sorted(EXPECTED)
    return {i: EXPECTED[i] for i in ids}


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
    expected = _expected(results)
    assert rep["figures"] == expected and rep["logs"] == 3 and rep["failed"] == 1
    page = _Page()
    text = out.read_text(encoding="utf-8")
    page.feed(text)
    page.close()
    assert text.startswith("<!DOCTYPE html>") and text.rstrip().endswith("</html>")
    assert len(page.imgs) == sum(len(v) for v in expected.values())
    assert [i["data-figure"] for i in page.imgs] == [f for v in expected.values() for f in v]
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
    assert len(page.failed_rows) == 1 and "broken.blf" in page.failed_rows[0]
    with (results / "summary.csv").open() as f:
        rows = list(csv.DictReader(f))
    failed = next(r for r in rows if r["status"] == "failed")
    assert failed["error"] and failed["error"] in page.failed_rows[0]
    for c in ("RMSE", "coverage", "fs_car", rows[0]["vehicle_sha256"], "autocross_demo.blf"):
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
    assert "1 in 15 " in page and figs["day1__autocross_demo.blf"] == ["fz", "timeline", "error"]
    page, _ = render_html(season, max_points=100_000)
    assert "15000 estimates, all plotted" in page


def test_report_without_optional_columns_or_summary_json(results, tmp_path):
    """An older or trimmed results folder: no summary.json, no speed / a_y columns, one log's
    estimates unreadable: the page still comes, and says what it cannot show."""
    from fsae_wheelload.report import write_report

    trimmed = tmp_path / "trimmed"
    shutil.copytree(results, trimmed)
    (trimmed / "summary.json").unlink()
    est = trimmed / "logs" / "day1__autocross_demo.blf" / "estimates.csv"
    lines = est.read_text().splitlines()
    head = lines[0].split(",")
    keep = [i for i, h in enumerate(head) if h not in ("speed_mps", "ax_mps2", "ay_mps2")]
    est.write_text("\n".join(",".join(ln.split(",")[i] for i in keep) for ln in lines) + "\n")
    (trimmed / "logs" / "day2__notruth.blf" / "estimates.csv").write_text("t,segment\n1,2,3\n")
    r = write_report(trimmed)
    assert r.figures["day1__autocross_demo.blf"] == ["fz", "timeline"]
    assert r.figures["day2__notruth.blf"] == []
    text = r.path.read_text()
    assert "no speed / lateral acceleration column" in text and "cannot read the estimates" in text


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


def test_report_modules_import_without_matplotlib():
    """matplotlib is the plot/season extra: importing the verb and the library must not pull it in
    (the logger's lean runtime has no matplotlib)."""
    import sys

    code = ("import sys, fsae_wheelload.cli, fsae_wheelload.cli.report, fsae_wheelload.report; "
            "assert 'matplotlib' not in sys.modules and 'torch' not in sys.modules")
    env = dict(os.environ, PYTHONPATH=os.getcwd() + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env,
                       check=False)
    assert r.returncode == 0, r.stderr
