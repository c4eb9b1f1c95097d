"""The QA report renders in headless Chromium: images load, no console errors, the table sorts.

Needs the Debian ``chromium`` package at /usr/bin/chromium (the CI script installs it); skips without it.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_fusion import write_room_shard

from cnmprep.qa.report import QaConfig, build_report

CHROMIUM = Path("/usr/bin/chromium")


def chromium(url: str, tmp: Path, *extra: str) -> subprocess.CompletedProcess:
    if not CHROMIUM.exists():
        pytest.skip(f"headless Chromium not found at {CHROMIUM} (apt-get install chromium)")
    profile = tmp / f"profile{len(list(tmp.glob('profile*')))}"
    cmd = [str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
           "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={profile}",
           "--enable-logging=stderr", "--v=0", "--virtual-time-budget=5000", *extra, url]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def body_data(dom: str) -> dict[str, str]:
    body = re.search(r"<body([^>]*)>", dom)
    assert body, "no <body> in the dumped DOM"
    return dict(re.findall(r'data-([a-z-]+)="([^"]*)"', body.group(1)))


def allow_script(page_html: str, js: str) -> str:
    """``page_html`` with one more allowed script (its hash added to the page's Content-Security-Policy)."""
    import base64
    import hashlib

    digest = "sha256-" + base64.b64encode(hashlib.sha256(js.encode()).digest()).decode()
    return page_html.replace("script-src '", f"script-src '{digest}' '", 1)


def console_messages(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if ":CONSOLE" in line]


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("qa_html")
    shards = tmp / "shards"
    write_room_shard(shards / "room_a.h5", num_frames=5, width=128, height=96, invalid_pose_at=(1,), with_cnm=True)
    write_room_shard(shards / "room_b.h5", num_frames=3, width=128, height=96, with_cnm=True)
    build_report([shards], tmp / "report", QaConfig(tile_width=128))
    return tmp / "report"


def assert_page_renders(page: Path, tmp: Path, expect_all_images: bool) -> None:
    res = chromium(page.as_uri(), tmp, "--window-size=1400,4000", "--dump-dom")
    assert res.returncode == 0, res.stderr[-2000:]
    data = body_data(res.stdout)
    assert int(data["images-total"]) >= 1 and data["images-broken"] == "0", data
    if expect_all_images:
        assert data["images-loaded"] == data["images-total"], data
    else:
        assert int(data["images-loaded"]) >= 1, data
    assert console_messages(res.stderr) == []


def assert_screenshot_not_blank(page: Path, tmp: Path) -> None:
    shot = tmp / f"{page.parent.name}_{page.stem}.png"
    res = chromium(page.as_uri(), tmp, "--window-size=1280,2000", f"--screenshot={shot}")
    assert res.returncode == 0 and shot.is_file(), res.stderr[-2000:]
    img = cv2.imread(str(shot))
    non_white = np.any(img < 235, axis=-1).mean()
    saturated = (cv2.cvtColor(img, cv2.COLOR_BGR2HSV)[..., 1] > 80).mean()  # the colour-mapped images
    assert non_white > 0.02 and saturated > 0.005, (non_white, saturated)


def test_index_and_scan_pages_render(report_dir, tmp_path):
    assert_page_renders(report_dir / "index.html", tmp_path, expect_all_images=False)
    assert_page_renders(report_dir / "room_a" / "index.html", tmp_path, expect_all_images=True)
    assert_screenshot_not_blank(report_dir / "index.html", tmp_path)
    assert_screenshot_not_blank(report_dir / "room_a" / "index.html", tmp_path)


def test_summary_table_sorts_on_click(report_dir, tmp_path):
    # A copy of the index with a probe that clicks the "frames" header twice and records the row order.
    js = """
      var th = document.querySelectorAll('table.sortable th')[2];
      function order() { return Array.prototype.map.call(document.querySelectorAll('tbody tr'),
                                  function (r) { return r.cells[0].textContent; }).join(','); }
      th.click(); document.body.dataset.ascending = order();
      th.click(); document.body.dataset.descending = order();
    """
    page = report_dir / "sort_probe.html"
    page.write_text(allow_script((report_dir / "index.html").read_text(), js)
                    .replace("</body>", f"<script>{js}</script></body>"))
    res = chromium(page.as_uri(), tmp_path, "--dump-dom")
    data = body_data(res.stdout)
    assert data["ascending"] == "room_b,room_a" and data["descending"] == "room_a,room_b"
    assert console_messages(res.stderr) == []


def test_console_errors_and_broken_images_are_detected(tmp_path):
    page = tmp_path / "bad.html"
    from cnmprep.qa.html import _page

    js = "undefinedFunction();"
    page.write_text(allow_script(_page("bad", f'<img src="missing.png" alt="x"><script>{js}</script>'), js))
    res = chromium(page.as_uri(), tmp_path, "--dump-dom")
    assert body_data(res.stdout)["images-broken"] == "1"
    assert any("undefinedFunction" in m for m in console_messages(res.stderr))


@pytest.mark.real_data
def test_real_sevenscenes_report_renders(sevenscenes_seq, tmp_path):
    if not CHROMIUM.exists():
        pytest.skip(f"headless Chromium not found at {CHROMIUM} (apt-get install chromium)")
    from cnmprep.cnm import CnmTask, build_cnm_shard
    from cnmprep.convert import ConvertConfig

    build_cnm_shard(CnmTask(source=str(sevenscenes_seq), scan="redkitchen_seq-01", out_dir=str(tmp_path / "cnm"),
                            convert_config=ConvertConfig(size=(320, 240), every=10), dataset="7scenes"))
    build_report([tmp_path / "cnm"], tmp_path / "qa", QaConfig(tile_width=160))
    assert_page_renders(tmp_path / "qa" / "index.html", tmp_path, expect_all_images=False)
    assert_page_renders(tmp_path / "qa" / "redkitchen_seq-01" / "index.html", tmp_path, expect_all_images=True)
    assert_screenshot_not_blank(tmp_path / "qa" / "redkitchen_seq-01" / "index.html", tmp_path)
    shutil.rmtree(tmp_path / "cnm")


def test_report_of_the_demos_synthetic_scan_renders(tmp_path):
    """The demo's scan (same generator, layout and commands as `make demo`, fewer and smaller frames)."""
    from click.testing import CliRunner

    from cnmprep.cli.main import cli

    if not CHROMIUM.exists():
        pytest.skip(f"headless Chromium not found at {CHROMIUM} (apt-get install chromium)")
    runner = CliRunner()
    raw, cnm = tmp_path / "raw", tmp_path / "cnm"
    synth = runner.invoke(cli, ["synth", "-o", str(raw), "--layout", "scannet-sens", "--frames", "4", "--size",
                                "160x120", "--color-size", "324x242", "--seed", "1", "--scan-name", "scene9000_00"])
    assert synth.exit_code == 0, synth.output
    built = runner.invoke(cli, ["build-cnm", str(raw), "-o", str(cnm), "--workers", "1"])
    assert built.exit_code == 0, built.output
    build_report([cnm], tmp_path / "report", QaConfig(tile_width=160))
    assert_page_renders(tmp_path / "report" / "index.html", tmp_path, expect_all_images=False)
    assert_page_renders(tmp_path / "report" / "scene9000_00" / "index.html", tmp_path, expect_all_images=True)
    assert_screenshot_not_blank(tmp_path / "report" / "scene9000_00" / "index.html", tmp_path)
