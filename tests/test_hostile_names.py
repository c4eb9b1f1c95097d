"""Hostile input, class 1: names are data. Scan names from file names, shard attributes, manifests and
windows files never become paths outside -o, or markup or script in the QA report."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest
from hostile_helpers import (
    HOSTILE_NAMES,
    assert_one_line_error,
    cnmnet_cli,
    cnmprep_cli,
    good_shard,
    run,
    set_attr,
)

from cnmprep.errors import DatasetError, InputError, ShardError
from cnmprep.formats.reader import open_shard
from cnmprep.formats.writer import ShardWriter
from cnmprep.names import check_scan_name, path_under, relative_link
from cnmprep.qa.html import index_html
from cnmprep.synth import SynthConfig, generate_sequence, write_layout

GOOD_NAMES = ("scene0707_00", "redkitchen_seq-01", "hotel_umd-maryland_hotel3", "rgbd_dataset_freiburg1_desk",
              "a.b+c")


@pytest.mark.parametrize("name", GOOD_NAMES)
def test_dataset_names_pass(name):
    assert check_scan_name(name, "src") == name


@pytest.mark.parametrize("name", HOSTILE_NAMES + ("a b", "x\\y", "C:x", "é", "a" * 129, "x\n"))
def test_hostile_names_are_refused_naming_the_source(name):
    with pytest.raises(DatasetError, match="^src: scan name"):
        check_scan_name(name, "src")


@pytest.mark.parametrize("part", ["..", "/etc/passwd", "a/../../b", "", ".", "a\\b"])
def test_path_under_refuses_to_leave_the_root(tmp_path, part):
    with pytest.raises(InputError, match="output"):
        path_under(tmp_path / "out", part)
    assert path_under(tmp_path / "out", "scan.h5") == tmp_path / "out" / "scan.h5"


def test_path_under_refuses_a_link_out_of_the_root(tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "esc").symlink_to(tmp_path)
    with pytest.raises(InputError, match="leaves the output folder"):
        path_under(tmp_path / "out", "esc", "x.png")


@pytest.mark.parametrize("link", ["javascript:alert(1)", "/etc/passwd", "../x/index.html", "a/../b", "x\" onload=\"",
                                  "data:text/html,x", "http://example.com/"])
def test_report_links_must_be_relative_paths_it_built(link):
    with pytest.raises(InputError, match="refusing to write the link"):
        relative_link(link)
    assert relative_link("scene0707_00/index.html") == "scene0707_00/index.html"


def test_index_page_refuses_a_javascript_link():
    row = {"scan": "x", "page": "javascript:alert(1)", "thumbnail": "x/contact_sheet.jpg", "status": "ok"}
    with pytest.raises(InputError):
        index_html([row])


@pytest.mark.parametrize("name", HOSTILE_NAMES[:4])
def test_the_writer_refuses_a_hostile_scan(tmp_path, name):
    with pytest.raises(DatasetError, match="scan name"):
        ShardWriter(tmp_path / "x.h5", scan=name, dataset="d", width=8, height=8)


@pytest.mark.parametrize("name", ["../../x", "/abs/path", "a/b", "javascript:alert(1)"])
def test_a_shard_whose_scan_attribute_is_a_path_is_refused_by_every_command(tmp_path, name):
    shards = tmp_path / "shards"
    good = good_shard(shards / "ok.h5")
    bad = good_shard(shards / "bad.h5")
    set_attr(bad, "scan", name)
    with pytest.raises(ShardError, match="attribute 'scan'"):
        open_shard(bad)
    out = tmp_path / "deep" / "qa"
    res = run(cnmprep_cli, ["qa", str(shards), "-o", str(out)])
    assert res.exit_code == 1 and "attribute 'scan'" in res.output and "Traceback" not in res.output
    assert (out / "ok" / "index.html").is_file()  # the other scan is still reported
    res = run(cnmprep_cli, ["build-cnm", str(bad), "-o", str(out.parent / "cnm"), "--workers", "1"])
    assert_one_line_error(res, str(bad), "attribute 'scan'")
    res = run(cnmprep_cli, ["info", str(bad)])
    assert res.exit_code == 1 and "attribute 'scan'" in res.output
    res = run(cnmprep_cli, ["verify", str(bad)])
    assert res.exit_code == 1 and "attribute 'scan'" in res.output
    written = {p.resolve() for p in tmp_path.rglob("*") if p.is_file()}
    assert all(tmp_path.resolve() in p.parents for p in written)
    assert not (tmp_path / "x").exists() and not Path("/abs/path").exists()
    assert good.is_file()


def test_a_sens_file_named_dots_gives_no_scan_named_dotdot(tmp_path):
    seq = generate_sequence(SynthConfig(seed=3, num_frames=2, width=32, height=24, color_width=32, color_height=24))
    sens = write_layout(seq, tmp_path / "raw", "scannet-sens")
    hostile = sens.with_name("...sens")
    sens.rename(hostile)
    out = tmp_path / "o" / "shards"
    res = run(cnmprep_cli, ["convert", str(hostile), "-o", str(out), "--workers", "1"])
    assert res.exit_code == 1, res.output
    assert "scan name '..' is not allowed" in res.output and "Traceback" not in res.output
    assert not list(tmp_path.glob("o/*.h5")) and not list(out.glob("*.h5"))
    # beside a good scan of the same root: the good one is converted, the bad one reported
    write_layout(seq, tmp_path / "raw", "scannet-sens", scan_name="scene0001_00")
    res = run(cnmprep_cli, ["convert", str(tmp_path / "raw"), "-o", str(out), "--workers", "1"])
    assert res.exit_code == 1 and "scan name '..' is not allowed" in res.output, res.output
    assert [p.name for p in out.glob("*.h5")] == ["scene0001_00.h5"]


def test_a_manifest_naming_a_file_outside_the_folder_is_refused(tmp_path):
    shards = tmp_path / "shards"
    res = run(cnmprep_cli, ["build-cnm", str(good_shard(tmp_path / "in" / "room.h5")), "-o", str(shards),
                            "--workers", "1"])
    assert res.exit_code == 0, res.output
    manifest = shards / "manifest.json"
    data = json.loads(manifest.read_text())
    data["shards"]["room"]["file"] = "../../etc/passwd"
    manifest.write_text(json.dumps(data))
    res = run(cnmprep_cli, ["verify", str(shards)])
    assert res.exit_code == 1 and "is not the shard room.h5 of this folder" in res.output
    data["shards"] = {"../evil": {"file": "../evil.h5"}}
    manifest.write_text(json.dumps(data))
    res = run(cnmprep_cli, ["verify", str(shards)])
    assert res.exit_code == 1 and "scan name '../evil' is not allowed" in res.output


@pytest.mark.parametrize("name", ["../../escaped", "/tmp/abs", "a/b", "javascript:x"])
def test_a_windows_scan_field_is_checked_before_any_preview_is_written(tmp_path, name):
    from cnmnet.data import read_windows
    from cnmnet.model import CNMNet, ModelConfig
    from cnmnet.official import save_checkpoint

    good_shard(tmp_path / "room.h5", frames=3)
    config = ModelConfig(width=0.125, num_planes=8)
    checkpoint = save_checkpoint(tmp_path / "m.pt", CNMNet(config), config)
    windows = tmp_path / "w.jsonl"
    windows.write_text(json.dumps({"scan": name, "shard": "room.h5", "ref": 10, "sources": [20, 0]}) + "\n")
    with pytest.raises(DatasetError, match="line 1: scan name"):
        read_windows(windows)
    res = run(cnmnet_cli, ["infer", "--checkpoint", str(checkpoint), "--windows", str(windows), "-o",
                           str(tmp_path / "p.h5"), "--previews", str(tmp_path / "prev"), "--size", "64x32"])
    assert_one_line_error(res, str(windows), "line 1: scan name")
    assert not (tmp_path.parent / "escaped").exists() and not (tmp_path / "prev").exists()
    windows.write_text(json.dumps({"scan": "room", "shard": "room.h5", "ref": 10, "sources": [20, 0]}) + "\n")
    res = run(cnmnet_cli, ["infer", "--checkpoint", str(checkpoint), "--windows", str(windows), "-o",
                           str(tmp_path / "p.h5"), "--previews", str(tmp_path / "prev"), "--size", "64x32"])
    assert res.exit_code == 0, res.output
    assert [p.name for p in (tmp_path / "prev").iterdir()] == ["room_000010.png"]


def test_build_cnm_into_a_folder_that_does_not_exist_yet(tmp_path):
    bad = good_shard(tmp_path / "in" / "room.h5")
    set_attr(bad, "scan", "../x")
    out = tmp_path / "not" / "yet"
    res = run(cnmprep_cli, ["build-cnm", str(bad), "-o", str(out), "--workers", "1"])
    assert_one_line_error(res, "attribute 'scan'")
    assert (out / "manifest.json").is_file() and "Traceback" not in res.output


CHROMIUM = Path("/usr/bin/chromium")


def test_no_script_runs_in_a_report_of_hostile_names(tmp_path):
    """Headless Chromium: a report whose every text field holds markup and whose page a hostile stats file
    tried to link to ``javascript:`` runs no script but its own (the page's CSP allows only its hash)."""
    if not CHROMIUM.exists() or shutil.which(str(CHROMIUM)) is None:
        pytest.skip(f"headless Chromium not found at {CHROMIUM} (apt-get install chromium)")
    payload = "<img src=x onerror=\"document.body.dataset.pwned='img'\"><script>document.body.dataset.pwned='tag'" \
              "</script>"
    rows = [{"scan": payload, "status": "failed", "error": payload},
            {"scan": "room", "status": "ok", "page": "room/index.html", "thumbnail": "room/contact_sheet.jpg",
             "dataset": payload, "frames": 1}]
    page = tmp_path / "index.html"
    page.write_text(index_html(rows))
    # the same page with a javascript: link and an inline handler smuggled in after it was written
    smuggled = tmp_path / "smuggled.html"
    smuggled.write_text(index_html(rows).replace(
        "</h1>", "</h1><a id=\"j\" href=\"javascript:void(document.body.dataset.pwned='link')\">x</a>"
                 "<div onclick=\"document.body.dataset.pwned='click'\" id=\"d\">y</div>"))
    # a page whose own script clicks both: it is allowed by the page's policy, the smuggled ones are not
    clicker = "document.getElementById('j').click(); document.getElementById('d').click();"
    probe = tmp_path / "probe.html"
    text = smuggled.read_text()
    import base64
    import hashlib
    digest = "sha256-" + base64.b64encode(hashlib.sha256(clicker.encode()).digest()).decode()
    probe.write_text(text.replace("script-src '", f"script-src '{digest}' '", 1)
                     .replace("</body>", f"<script>{clicker}</script></body>"))
    text_of_index = index_html(rows)
    assert "&lt;script&gt;document.body.dataset.pwned" in text_of_index  # the payload is there, as text
    assert "<script>document.body" not in text_of_index and "<img src=x" not in text_of_index
    for target in (page, smuggled, probe):
        res = subprocess.run([str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                              f"--user-data-dir={tmp_path / ('p' + target.stem)}", "--virtual-time-budget=3000",
                              "--dump-dom", target.as_uri()], capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stderr[-2000:]
        body = res.stdout[res.stdout.index("<body"):res.stdout.index(">", res.stdout.index("<body"))]
        assert "data-pwned" not in body, (target.name, body)
        assert "data-images-total" in body  # the page's own script did run
