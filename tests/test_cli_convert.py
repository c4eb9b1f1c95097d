"""`cnmprep convert`, `verify` and `info` through the CLI: summaries, exit codes, resume and --overwrite.

The scans here come from a small in-test reader (frames made from numbers); the dataset readers'
own layouts are exercised in tests/test_convert_faults.py."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

import cnmprep.convert as convert_module
from cnmprep.cli.main import cli
from cnmprep.datasets.base import Frame, ScanReader
from cnmprep.errors import DatasetError
from cnmprep.files import file_sha256
from cnmprep.formats.manifest import load_manifest
from cnmprep.formats.reader import open_shard
from cnmprep.formats.writer import ShardWriter
from cnmprep.geometry.camera import intrinsics_matrix

TESTS = Path(__file__).resolve().parent


class NumberedReader(ScanReader):
    """``frames`` frames of 32x24 made from numbers; ``fail_at`` raises a DatasetError at that frame;
    ``delay`` seconds per frame (to be killed mid-way)."""

    dataset = "fake"

    def __init__(self, path, frames=4, fail_at=None, delay=0.0, invalid=()):
        super().__init__(path)
        self.count, self.fail_at, self.delay, self.invalid = frames, fail_at, delay, set(invalid)

    @classmethod
    def detect(cls, path):
        return True

    @classmethod
    def discover(cls, root):
        return [root]

    @property
    def name(self):
        return self.path.name

    def __len__(self):
        return self.count

    def frames(self, every=1):
        K = intrinsics_matrix(29.0, 29.0, 15.5, 11.5)
        yy, xx = np.mgrid[0:24, 0:32]
        for i in range(0, self.count, every):
            if i == self.fail_at:
                raise DatasetError(self.path / f"frame-{i:06d}.depth.png", "PNG does not decode")
            time.sleep(self.delay)
            pose = np.full((4, 4), np.nan) if i in self.invalid else np.eye(4)
            yield Frame(frame_id=i, color=np.full((24, 32, 3), 10 * i % 256, np.uint8),
                        depth=(1000 + xx + 40 * yy + i).astype(np.float32) / np.float32(1000), K_color=K, K_depth=K,
                        cam_to_world=pose, timestamp=float(i), source=str(self.path / f"frame-{i:06d}"))


def install_fake_scans(readers: dict[str, ScanReader], setattr_fn=None) -> None:
    """Make convert's scan discovery return ``readers[src]`` (a source not listed matches no layout)."""

    def find(src, dataset, split_names):
        if str(src) in readers:
            return [readers[str(src)]]
        raise DatasetError(src, "matches no dataset layout")

    if setattr_fn is None:
        convert_module._find_scans = find
    else:
        setattr_fn(convert_module, "_find_scans", find)


@pytest.fixture
def sources(tmp_path, monkeypatch):
    """Two scan folders a (4 frames, one invalid pose) and b (3 frames), with their fake readers."""
    paths = {name: tmp_path / "src" / name for name in ("a", "b")}
    for p in paths.values():
        p.mkdir(parents=True)
    readers = {str(paths["a"]): NumberedReader(paths["a"], 4, invalid=(2,)),
               str(paths["b"]): NumberedReader(paths["b"], 3)}
    install_fake_scans(readers, monkeypatch.setattr)
    return paths, readers


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def _mtimes(out: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in out.glob("*.h5")}


def test_convert_writes_shards_manifest_and_summary(tmp_path, sources):
    paths, _ = sources
    out = tmp_path / "out"
    result = run("convert", paths["a"], paths["b"], "-o", out, "--size", "16x12", "--workers", "1")
    assert result.exit_code == 0, result.output
    assert "ok a: 4 frames in" in result.output and "ok b: 3 frames in" in result.output
    assert "summary: 2 written, 0 already complete, 0 failed; 7 frames written, 1 with invalid poses" in result.output
    manifest = load_manifest(out)
    assert set(manifest["shards"]) == {"a", "b"} and manifest["failures"] == {}
    entry = manifest["shards"]["a"]
    assert entry["frames"] == 4 and entry["invalid_poses"] == 1 and entry["source"] == str(paths["a"])
    assert entry["sha256"] == file_sha256(out / "a.h5") and entry["bytes"] == (out / "a.h5").stat().st_size
    assert entry["settings"] == {"size": [16, 12], "every": 1, "color_encoding": "auto", "jpeg_quality": 95,
                                 "depth_resize": "nearest", "intrinsics": None, "allow_missing": False,
                                 "max_translation": 1000.0, "small_color": "error"}
    with open_shard(out / "a.h5") as shard:
        assert (shard.width, shard.height) == (16, 12)
        np.testing.assert_array_equal(shard.K[0], [[14.5, 0, 7.5], [0, 14.5, 5.5], [0, 0, 1]])
    assert sorted(p.name for p in out.iterdir()) == ["a.h5", "b.h5", "manifest.json"]


def test_rerun_skips_complete_shards_and_overwrite_recomputes(tmp_path, sources):
    paths, _ = sources
    out = tmp_path / "out"
    assert run("convert", paths["a"], paths["b"], "-o", out, "--workers", "1").exit_code == 0
    before = _mtimes(out)
    result = run("convert", paths["a"], paths["b"], "-o", out, "--workers", "1")
    assert result.exit_code == 0, result.output
    assert "skip a: complete and verified" in result.output
    assert "summary: 0 written, 2 already complete, 0 failed" in result.output
    assert _mtimes(out) == before
    result = run("convert", paths["a"], paths["b"], "-o", out, "--workers", "1", "--overwrite")
    assert result.exit_code == 0 and "summary: 2 written" in result.output
    after = _mtimes(out)
    assert all(after[k] > before[k] for k in before)


def test_a_failing_scan_does_not_stop_the_others(tmp_path, sources):
    paths, readers = sources
    readers[str(paths["a"])].fail_at = 2
    out = tmp_path / "out"
    result = run("convert", paths["a"], paths["b"], "-o", out, "--workers", "1")
    assert result.exit_code == 1
    line = f"error a: {paths['a']}/frame-000002.depth.png: PNG does not decode"
    assert line in result.output.splitlines()
    assert "summary: 1 written, 0 already complete, 1 failed" in result.output
    assert sorted(p.name for p in out.iterdir()) == ["b.h5", "manifest.json"]
    manifest = load_manifest(out)
    assert set(manifest["shards"]) == {"b"} and "PNG does not decode" in manifest["failures"]["a"]
    readers[str(paths["a"])].fail_at = None  # fixed: the re-run converts a and clears the failure
    result = run("convert", paths["a"], paths["b"], "-o", out, "--workers", "1")
    assert result.exit_code == 0 and "summary: 1 written, 1 already complete, 0 failed" in result.output
    assert load_manifest(out)["failures"] == {}


def test_quiet_prints_errors_and_the_summary_only(tmp_path, sources):
    paths, readers = sources
    readers[str(paths["a"])].fail_at = 2
    out = tmp_path / "out"
    result = run("convert", paths["a"], paths["b"], "-o", out, "--workers", "1", "--quiet")
    assert result.exit_code == 1
    assert result.output.splitlines() == [
        f"error a: {paths['a']}/frame-000002.depth.png: PNG does not decode",
        f"FAILED a: {paths['a']}/frame-000002.depth.png: PNG does not decode",
        "summary: 1 written, 0 already complete, 1 failed; 3 frames written, 0 with invalid poses",
        f"shards in {out}"]


def test_frame_totals_of_the_progress_come_from_the_readers(sources, tmp_path):
    from cnmprep.convert import ConvertConfig, ScanTask, expected_frames

    paths, _ = sources
    task = ScanTask(source=str(paths["a"]), dataset="auto", scan="a", out_dir=str(tmp_path),
                    config=ConvertConfig(every=3))
    assert expected_frames(task) == 2  # frames 0 and 3 of 4


def test_an_unrecognised_source_is_reported_and_the_others_converted(tmp_path, sources):
    paths, _ = sources
    other = tmp_path / "src" / "unknown"
    other.mkdir()
    out = tmp_path / "out"
    result = run("convert", other, paths["b"], "-o", out, "--workers", "1")
    assert result.exit_code == 1
    assert f"error {other}: {other}: matches no dataset layout" in result.output.splitlines()
    assert "summary: 1 written, 0 already complete, 1 failed" in result.output
    assert load_manifest(out)["failures"] == {str(other): f"{other}: matches no dataset layout"}


def test_other_settings_never_clobber_finished_shards(tmp_path, sources):
    paths, _ = sources
    out = tmp_path / "out"
    assert run("convert", paths["a"], "-o", out, "--workers", "1").exit_code == 0
    before = _mtimes(out)
    result = run("convert", paths["a"], "-o", out, "--workers", "1", "--size", "16x12")
    assert result.exit_code == 1
    assert "already converted with settings" in result.output and "use --overwrite" in result.output
    assert _mtimes(out) == before
    assert run("convert", paths["a"], "-o", out, "--workers", "1", "--size", "16x12", "--overwrite").exit_code == 0
    assert open_shard(out / "a.h5").width == 16


def test_resume_after_a_simulated_kill(tmp_path, sources):
    """A kill leaves a writer's temporary file and, at worst, a shard that never got into the manifest or
    is incomplete: the re-run keeps what is complete and verified and redoes the rest."""
    paths, readers = sources
    c = tmp_path / "src" / "c"
    c.mkdir()
    readers[str(c)] = NumberedReader(c, 2)
    out = tmp_path / "out"
    assert run("convert", paths["a"], paths["b"], c, "-o", out, "--workers", "1").exit_code == 0
    manifest = load_manifest(out)
    del manifest["shards"]["b"]  # b was renamed into place but the driver died before recording it
    (out / "manifest.json").write_text(json.dumps(manifest))
    writer = ShardWriter(out / "c.tmp-src.h5", scan="c", dataset="fake", width=32, height=24)
    for f in readers[str(c)].frames():
        writer.add_frame(frame_id=f.frame_id, depth=f.depth, K=f.K_depth, cam_to_world=f.cam_to_world,
                         color=f.color)
    writer._h5.flush()
    os.replace(writer.tmp_path, out / "c.h5")  # an incomplete shard under the final name
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    leftover = out / f".b.h5.{os.uname().nodename}.{int(dead.stdout)}.tmp"
    leftover.write_bytes(b"\x89HDF half written")
    before = _mtimes(out)
    result = run("convert", paths["a"], paths["b"], c, "-o", out, "--workers", "1")
    assert result.exit_code == 0, result.output
    assert "skip a: complete and verified" in result.output
    assert "summary: 2 written, 1 already complete, 0 failed" in result.output
    after = _mtimes(out)
    assert after["a.h5"] == before["a.h5"] and after["b.h5"] > before["b.h5"] and after["c.h5"] > before["c.h5"]
    assert not leftover.exists()
    assert run("verify", out).exit_code == 0


_KILLED_RUN = """
import sys
sys.path.insert(0, {tests!r})
from test_cli_convert import NumberedReader, install_fake_scans
install_fake_scans({{{a!r}: NumberedReader({a!r}, 3), {b!r}: NumberedReader({b!r}, 400, delay=0.01)}})
from cnmprep.cli.main import cli
cli(["convert", {a!r}, {b!r}, "-o", {out!r}, "--workers", "1"])
"""


def test_resume_after_a_real_kill_mid_shard(tmp_path, sources):
    paths, _ = sources
    out = tmp_path / "out"
    code = _KILLED_RUN.format(tests=str(TESTS), a=str(paths["a"]), b=str(paths["b"]), out=str(out))
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            cwd=TESTS.parent)
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline:
            if "a" in load_manifest(out)["shards"] and list(out.glob(".b.h5.*.tmp")):
                break
            assert proc.poll() is None, proc.stderr.read().decode()
            time.sleep(0.05)
        else:
            pytest.fail("the run never got to writing the second shard")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert not (out / "b.h5").exists() and len(list(out.glob(".b.h5.*.tmp"))) == 1
    a_mtime = (out / "a.h5").stat().st_mtime_ns
    result = run("convert", paths["a"], paths["b"], "-o", out, "--workers", "1")  # b has 3 fast frames here
    assert result.exit_code == 0, result.output
    assert "skip a: complete and verified" in result.output and "ok b: 3 frames" in result.output
    assert (out / "a.h5").stat().st_mtime_ns == a_mtime
    assert sorted(p.name for p in out.iterdir()) == ["a.h5", "b.h5", "manifest.json"]


def test_usage_errors_exit_2(tmp_path, sources):
    paths, _ = sources
    assert run("convert", paths["a"], "-o", tmp_path / "o", "--size", "320by256").exit_code == 2
    assert run("convert", paths["a"], "-o", tmp_path / "o", "--dataset", "kitti").exit_code == 2
    assert run("convert", tmp_path / "nowhere", "-o", tmp_path / "o").exit_code == 2
    assert run("convert", "-o", tmp_path / "o").exit_code == 2
    assert not (tmp_path / "o").exists()


# --- verify and info --------------------------------------------------------------------------------------

@pytest.fixture
def converted(tmp_path, sources):
    paths, _ = sources
    out = tmp_path / "out"
    assert run("convert", paths["a"], paths["b"], "-o", out, "--workers", "1").exit_code == 0
    return out


def test_verify_passes_on_a_fresh_folder(converted):
    result = run("verify", converted)
    assert result.exit_code == 0, result.output
    assert result.output.splitlines()[-1] == f"verified {converted}: 2 shards ok, 0 problems, 0 warnings"
    assert run("verify", converted / "a.h5").exit_code == 0


def test_verify_reports_every_problem(converted):
    data = bytearray((converted / "a.h5").read_bytes())
    at = data.find(b"/src/a", 0) + len("/src/")
    assert at > len("/src/")
    data[at] = ord("x")  # one changed byte in the source attribute: still readable, other checksum
    (converted / "a.h5").write_bytes(bytes(data))
    (converted / "b.h5").rename(converted / "c.h5")
    (converted / ".a.h5.host.1.tmp").write_bytes(b"")
    result = run("verify", converted)
    assert result.exit_code == 1
    lines = result.output.splitlines()
    assert any(l.startswith(f"problem: {converted / 'a.h5'}: sha256") and "does not match the manifest" in l
               for l in lines)
    assert f"problem: {converted / 'b.h5'}: listed in the manifest but missing" in lines
    assert f"problem: {converted / 'c.h5'}: shard file not listed in the manifest" in lines
    assert any(l.startswith("warning:") and ".a.h5.host.1.tmp" in l for l in lines)
    assert lines[-1] == f"verified {converted}: 0 shards ok, 3 problems, 1 warnings"


def test_verify_without_manifest_and_with_a_broken_one(tmp_path, converted):
    empty = tmp_path / "empty"
    empty.mkdir()
    result = run("verify", empty)
    assert result.exit_code == 1 and "manifest not found" in result.output
    (converted / "manifest.json").write_text("{")
    result = run("verify", converted)
    assert result.exit_code == 1 and "manifest is not valid JSON" in result.output


def test_info_prints_the_summary(converted):
    result = run("info", converted / "a.h5")
    assert result.exit_code == 0, result.output
    out = result.output
    for expected in ["scan           a", "dataset        fake", "frames         4 (frame ids 0..3)",
                     "size           32x24 (native 32x24)", "colour         png", "invalid poses  1 of 4",
                     "intrinsics     fx 29.000 fy 29.000 cx 15.500 cy 11.500 (first frame)",
                     "CNM            none (run `cnmprep build-cnm` to add it)"]:
        assert expected in out.splitlines(), out
    assert '"every": 1' in out and '"size": null' in out
    folder = run("info", converted)
    assert folder.exit_code == 0 and folder.output.count("shard          ") == 2


def test_info_of_a_cnm_shard_and_of_garbage(tmp_path):
    path = tmp_path / "s.h5"
    z = np.zeros((4, 6, 3), np.float32)
    with ShardWriter(path, scan="s", dataset="synth", width=6, height=4, with_cnm=True,
                     cnm_config={"method": "grow"}) as writer:
        for i in range(2):
            writer.add_frame(frame_id=i, depth=np.ones((4, 6)), K=np.eye(3), cam_to_world=np.eye(4),
                             color=np.zeros((4, 6, 3), np.uint8), normal=z, cnm=z, plane=np.zeros((4, 6), int),
                             plane_params=np.zeros((0, 4)), stats={"planar_coverage": 0.5 + 0.25 * i})
    result = run("info", path)
    assert result.exit_code == 0
    assert 'CNM settings   {"method": "grow"}' in result.output
    assert "stat planar_coverage    mean 0.625  min 0.5  max 0.75" in result.output
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"nope")
    result = run("info", bad)
    assert result.exit_code == 1 and f"{bad}: cannot read shard" in result.output


# --- every raw layout of the synthetic scenes, end to end ---------------------------------------------------

@pytest.fixture(scope="module")
def synthetic_layouts(tmp_path_factory):
    """One 6-frame synthetic sequence (80x60 depth, 162x121 ScanNet colour, frame 2 with a lost pose)
    written in every raw layout; returns (sequence, {layout: scan path})."""
    from cnmprep.synth import SynthConfig, generate_sequence, write_layout

    seq = generate_sequence(SynthConfig(seed=3, num_frames=6, width=80, height=60, color_width=162,
                                        color_height=121, invalid_pose_frames=(2,)))
    root = tmp_path_factory.mktemp("layouts")
    names = {"scannet-sens": "scene0000_00", "scannet": "scene0001_00", "7scenes": "synthroom_seq-01",
             "sun3d": "synthroom_sun3d"}
    paths = {layout: write_layout(seq, root / layout, layout=layout, scan_name=names[layout]) for layout in names}
    return seq, paths


def _gray(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float64)[4:-4, 4:-4]


def depth_camera_view(seq, i: int) -> np.ndarray:
    """Noise-free colour of frame ``i`` seen by the depth camera, rendered at 4x and area-averaged (the
    band-limited image that resampling the colour camera should give; the frames' own colour is
    point-sampled and aliased on the fine texture)."""
    from cnmprep.geometry.camera import scale_intrinsics

    w, h = seq.config.width, seq.config.height
    big = seq.room.render(seq.frames[i].true_cam_to_world, scale_intrinsics(seq.K, (w, h), (4 * w, 4 * h)),
                          4 * w, 4 * h).color
    return cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)


def test_every_layout_converts_exactly(tmp_path, synthetic_layouts):
    from cnmprep.datasets import find_scans

    seq, paths = synthetic_layouts
    out = tmp_path / "out"
    result = run("convert", *paths.values(), "-o", out, "--workers", "1")
    assert result.exit_code == 0, result.output
    assert "summary: 4 written, 0 already complete, 0 failed; 24 frames written, 4 with invalid poses" in result.output
    for layout, path in paths.items():
        (reader,) = find_scans(path)
        with open_shard(out / f"{reader.name}.h5") as shard:
            assert len(shard) == 6 and (shard.width, shard.height) == (80, 60), layout
            assert shard.pose_valid.tolist() == [True, True, False, True, True, True], layout
            np.testing.assert_allclose(shard.K, np.broadcast_to(seq.K, (6, 3, 3)), rtol=0, atol=1e-6)
            for i, frame in enumerate(reader.frames()):
                got = shard[i]
                assert got["frame_id"] == frame.frame_id
                np.testing.assert_array_equal(got["depth"], frame.depth)  # lossless millimetres
                np.testing.assert_array_equal(got["pose"], frame.cam_to_world)  # NaN where lost
                if frame.pose_valid:
                    np.testing.assert_allclose(got["pose"], seq.frames[i].cam_to_world, atol=1e-6)
                if layout.startswith("scannet"):  # resampled from the 162x121 colour camera
                    view = depth_camera_view(seq, i)
                    assert np.abs(got["color"].astype(int) - view)[2:-2, 2:-2].mean() < 8, layout
                    (dx, dy), _ = cv2.phaseCorrelate(_gray(view), _gray(got["color"]))
                    assert abs(dx) < 0.2 and abs(dy) < 0.2, (layout, i, dx, dy)  # half a pixel off reads ~0.55
                else:  # the depth camera's own images: SUN3D's JPEG bytes untouched, 7-Scenes' PNG losslessly
                    np.testing.assert_array_equal(got["color"], frame.color)
                    assert shard.color_encoding == {"sun3d": "jpeg", "7scenes": "png"}[layout]
                    if layout == "sun3d":
                        assert shard.color_jpeg(i) == frame.color_jpeg
    assert run("verify", out).exit_code == 0


@pytest.mark.slow
def test_convert_on_a_local_dask_cluster(tmp_path):
    """The same run through dask worker processes (two workers): results, failure line and summary."""
    from test_convert_faults import write_sens_file, write_sevenscenes

    write_sevenscenes(tmp_path / "7scenes" / "chess" / "seq-01")
    bad = write_sevenscenes(tmp_path / "7scenes" / "fire" / "seq-01")
    (bad / "frame-000001.pose.txt").unlink()
    sens = write_sens_file(tmp_path / "scannet" / "scene0001_00.sens")
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "cnmprep.cli.main", "convert", str(tmp_path / "7scenes"), str(sens),
                           "-o", str(out), "--workers", "2"], capture_output=True, text=True, timeout=300,
                          cwd=TESTS.parent)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    lines = proc.stdout.splitlines()
    assert any(line.startswith(f"error fire_seq-01: {bad / 'frame-000001.pose.txt'}: pose file is missing for frame 1")
               for line in lines), lines
    assert "summary: 2 written, 0 already complete, 1 failed; 6 frames written, 0 with invalid poses" in lines
    assert sorted(p.name for p in out.iterdir()) == ["chess_seq-01.h5", "manifest.json", "scene0001_00.h5"]
    assert run("verify", out).exit_code == 0


def test_dataset_root_with_split_file_and_every(tmp_path):
    from test_convert_faults import write_sevenscenes

    root = tmp_path / "7scenes"
    for scene in ("chess", "fire", "heads"):
        write_sevenscenes(root / scene / "seq-01", n=5)
    split = tmp_path / "split.txt"
    split.write_text("# two of the three\nfire_seq-01\nheads_seq-01\n")
    out = tmp_path / "out"
    result = run("convert", root, "-o", out, "--split", split, "--every", "2", "--workers", "1")
    assert result.exit_code == 0, result.output
    assert "summary: 2 written, 0 already complete, 0 failed; 6 frames written, 0 with invalid poses" in result.output
    assert sorted(load_manifest(out)["shards"]) == ["fire_seq-01", "heads_seq-01"]
    with open_shard(out / "fire_seq-01.h5") as shard:
        assert shard.frame_ids.tolist() == [0, 2, 4] and shard.config["every"] == 2
    split.write_text("office_seq-01\n")
    result = run("convert", root, "-o", tmp_path / "none", "--split", split, "--workers", "1")
    assert result.exit_code == 1 and "none of its 3 scans is in the split" in result.output


def test_an_unreadable_manifest_stops_the_run_untouched(tmp_path, sources):
    paths, _ = sources
    out = tmp_path / "out"
    out.mkdir()
    (out / "manifest.json").write_text("{broken")
    result = run("convert", paths["a"], "-o", out, "--workers", "1")
    assert result.exit_code == 1
    assert f"Error: {out / 'manifest.json'}: manifest is not valid JSON" in result.output
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json"]


def test_raw_colour_and_edge_aware_depth_options(tmp_path, sources):
    paths, readers = sources
    out = tmp_path / "out"
    result = run("convert", paths["b"], "-o", out, "--workers", "1", "--color", "raw", "--size", "16x12",
                 "--depth-resize", "edge_aware", "--jpeg-quality", "80")
    assert result.exit_code == 0, result.output
    with open_shard(out / "b.h5") as shard:
        assert shard.color_encoding == "raw" and shard.config["depth_resize"] == "edge_aware"
        assert shard.config["jpeg_quality"] == 80
        np.testing.assert_array_equal(shard[2]["color"], np.full((12, 16, 3), 20, np.uint8))  # exact, raw
        # depth 1 + (x + 40 y) mm is a smooth ramp: edge-aware resizing interpolates (x, y) -> (2x+0.5, 2y+0.5)
        expected = 1000 + (2 * np.arange(16) + 0.5)[None, :] + 40 * (2 * np.arange(12) + 0.5)[:, None] + 2
        np.testing.assert_allclose(shard[2]["depth"] * 1000, expected, atol=0.501)  # then stored in whole mm
