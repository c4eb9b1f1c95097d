"""QA panels, colour mappings, metrics, flags, the report, resume, --ply and the real 7-Scenes sample."""

from __future__ import annotations

import json

import cv2
import numpy as np
import open3d as o3d
import pytest
from click.testing import CliRunner
from test_fusion import write_room_shard

from cnmprep.errors import InputError
from cnmprep.formats.reader import open_shard
from cnmprep.formats.writer import ShardWriter
from cnmprep.geometry.camera import intrinsics_matrix
from cnmprep.qa.colors import (
    INVALID_GREYS,
    invalid_pattern,
    nice_range,
    normals_to_rgb,
    overlay_planes,
    plane_palette,
    scalar_to_rgb,
)
from cnmprep.qa.panels import (
    LABEL_HEIGHT,
    angle_between_deg,
    contact_sheet,
    frame_metrics,
    frame_panel,
    frame_point_cloud,
)
from cnmprep.qa.report import QaConfig, build_report, flag_frames, frame_thumbnail, sample_positions


def test_normal_colour_mapping_literal_values():
    normals = np.array([[[0, 0, -1], [0, -1, 0], [1, 0, 0], [-1, 0, 0], [0, 0, 0]]], np.float32)
    rgb = normals_to_rgb(normals)
    assert rgb[0, :4].tolist() == [[128, 128, 255], [128, 255, 128], [0, 128, 128], [255, 128, 128]]
    assert rgb[0, 4].tolist() == [INVALID_GREYS[0]] * 3  # pixel (0, 4) is in the first (dark) checker square
    diag = np.array([[[0.6, 0.0, -0.8]]], np.float32)
    assert normals_to_rgb(diag)[0, 0].tolist() == [51, 128, 230]  # floor(127.5 * (0.4, 1, 1.8) + 0.5)
    with pytest.raises(InputError, match=r"\(H, W, 3\)"):
        normals_to_rgb(np.zeros((2, 2, 2), np.float32))


def test_invalid_pattern_is_a_checkerboard_no_normal_can_produce():
    pat = invalid_pattern(16, 16)
    assert pat[0, 0].tolist() == [48, 48, 48] and pat[0, 8].tolist() == [96, 96, 96]
    assert pat[8, 8].tolist() == [48, 48, 48]
    # Grey (g, g, g) from (1 - n)/2 needs n = (c, c, c) with |n| = 1: c = -1/sqrt(3) -> 201, never 48 or 96.
    sphere = np.random.default_rng(0).normal(size=(64, 64, 3)).astype(np.float32)
    sphere /= np.linalg.norm(sphere, axis=-1, keepdims=True)
    rgb = normals_to_rgb(sphere).reshape(-1, 3)
    assert not np.any(np.all(rgb == 48, axis=1) | np.all(rgb == 96, axis=1))


def test_scalar_mapping_ends_and_invalid():
    values = np.array([[0.5, 4.5, 2.5, 0.0]], np.float32)
    rgb = scalar_to_rgb(values, 0.5, 4.5, valid=values > 0)
    turbo = cv2.cvtColor(cv2.applyColorMap(np.array([[0, 255, 128]], np.uint8), cv2.COLORMAP_TURBO),
                         cv2.COLOR_BGR2RGB)[0]
    assert rgb[0, :3].tolist() == turbo.tolist()
    assert rgb[0, 3].tolist() == [48, 48, 48]
    with pytest.raises(InputError, match="vmax > vmin"):
        scalar_to_rgb(values, 1.0, 1.0)
    assert nice_range(np.array([0.0, 0.7, 1.2, 3.3])) == (0.5, 3.5)


def test_plane_overlay_and_palette():
    palette = plane_palette(3)
    assert palette[0].tolist() == [0, 0, 0] and len({tuple(c) for c in palette[1:]}) == 3
    color = np.full((4, 6, 3), 100, np.uint8)
    labels = np.zeros((4, 6), np.int32)
    labels[:, 3:] = 2
    out = overlay_planes(color, labels, alpha=0.5)
    assert out[0, 0].tolist() == [100, 100, 100]  # not planar: untouched
    assert out[0, 3].tolist() == [255, 255, 255]  # border between id 0 and id 2
    assert out[0, 5].tolist() == np.floor(0.5 * 100 + 0.5 * palette[2] + 0.5).astype(int).tolist()
    with pytest.raises(InputError, match="plane ids"):
        overlay_planes(color, labels - 5)


def test_angle_between_normals():
    a = np.array([[[0, 0, -1], [0, 0, -1], [0, 0, 0]]], np.float32)
    b = np.array([[[0, 0, -1], [0, -1, 0], [0, 0, -1]]], np.float32)
    ang = angle_between_deg(a, b)
    assert ang[0, 0] == pytest.approx(0.0, abs=1e-4) and ang[0, 1] == pytest.approx(90.0)
    assert np.isnan(ang[0, 2])


def analytic_frame(h=48, w=64):
    """A frame of one fronto-parallel wall at 2 m (plane 1, n = (0, 0, -1), d = -2) with a hole."""
    K = intrinsics_matrix(50, 50, (w - 1) / 2, (h - 1) / 2)
    depth = np.full((h, w), 2.0, np.float32)
    depth[:8, :8] = 0
    normal = np.zeros((h, w, 3), np.float32)
    normal[..., 2] = -1
    normal[:8, :8] = 0
    plane = np.ones((h, w), np.int32)
    plane[:, w // 2:] = 0
    cnm = normal.copy()
    tilt = np.array([0.0, np.sin(np.radians(10)), -np.cos(np.radians(10))], np.float32)
    cnm[:, w // 2:] = tilt
    return {"frame_id": 7, "color": np.full((h, w, 3), 90, np.uint8), "depth": depth, "K": K, "pose": np.eye(4),
            "pose_valid": True, "normal": normal, "cnm": cnm, "plane": plane,
            "plane_params": np.array([[0, 0, -1, -2.01]], np.float32)}


def test_frame_metrics_on_an_analytic_wall():
    m = frame_metrics(analytic_frame())
    assert m["valid_depth_fraction"] == pytest.approx(1 - 64 / (48 * 64))
    assert m["planar_coverage"] == pytest.approx(0.5) and m["num_planes"] == 1
    assert m["plane_residual_m"] == pytest.approx(0.01, abs=1e-5)  # |-2 - (-2.01)|
    # Half of the pixels with both normals have the 10 degree tilt, the other half agree exactly.
    assert m["cnm_local_angle_deg"] == pytest.approx(10 * (48 * 32) / (48 * 64 - 64), rel=1e-3)


def test_frame_panel_layout_and_content():
    fr = analytic_frame()
    panel = frame_panel(fr, tile_width=64, depth_range=(1.0, 3.0), angle_max_deg=20)
    # Title strip + tile label + 48 px tiles; 6 tiles of 64 px, 2 bars, 7 separators of 2 px.
    assert panel.shape == (2 * LABEL_HEIGHT + 48, 6 * 64 + 2 * 64 + 7 * 2, 3)
    top = 2 * LABEL_HEIGHT
    depth_tile = panel[top:, 66:130]
    assert depth_tile[0, 0].tolist() == [48, 48, 48]  # the hole shows the checkerboard
    assert depth_tile[20, 40].tolist() == scalar_to_rgb(np.array([[2.0]]), 1.0, 3.0)[0, 0].tolist()
    normal_tile = panel[top:, 198:262]
    assert normal_tile[20, 40].tolist() == [128, 128, 255]
    angle_tile = panel[top:, 396:460]
    angle = angle_between_deg(fr["cnm"], fr["normal"])[20:21, 50:51]
    assert angle[0, 0] == pytest.approx(10.0, abs=1e-3)
    assert angle_tile[20, 50].tolist() == scalar_to_rgb(angle, 0.0, 20.0)[0, 0].tolist()
    no_cnm = {k: fr[k] for k in ("frame_id", "color", "depth", "K", "pose", "pose_valid")}
    assert frame_panel(no_cnm, tile_width=64).shape == panel.shape


def test_sampling_and_flags():
    assert sample_positions(10, 3, None) == [0, 3, 6, 9]
    assert sample_positions(100, 1, 5) == [0, 25, 50, 74, 99]
    base = {"pose_valid": 1.0, "valid_depth_fraction": 0.9, "num_planes": 3.0}
    metrics = [dict(base, planar_coverage=c) for c in (0.6, 0.62, 0.58, 0.05)]
    metrics.append(dict(base, planar_coverage=0.0, num_planes=0.0))
    metrics.append(dict(base, planar_coverage=0.6, pose_valid=0.0, valid_depth_fraction=0.2))
    flags = flag_frames(metrics, QaConfig())
    assert flags[:3] == [[], [], []]
    assert flags[3] == ["planar coverage 5% vs median 59%"]
    assert flags[4] == ["no planes found"]
    assert flags[5] == ["invalid pose", "valid depth 20%"]


def test_contact_sheet_frames_flagged_cells_in_red():
    thumbs = [np.full((10, 20, 3), 200, np.uint8) for _ in range(3)]
    sheet = contact_sheet(thumbs, ["a", "b", "c"], [False, True, False], columns=2)
    assert sheet.shape == (2 * (10 + LABEL_HEIGHT + 8), 2 * 28, 3)
    assert sheet[1, 28 + 1].tolist() == [220, 30, 30] and sheet[1, 1].tolist() == [255, 255, 255]


def test_contact_sheet_cell_shows_the_planes_in_their_palette_colours():
    # two frames of a scan-scope shard seeing scan plane 3 at different places: the same colour in both cells
    color = np.zeros((48, 64, 3), np.uint8)
    cells = []
    for left in (0, 32):
        plane = np.zeros((48, 64), np.int32)
        plane[:, left:left + 32] = 3
        frame = {"color": color, "cnm": np.dstack([np.zeros((48, 64, 2)), -np.ones((48, 64))]).astype(np.float32),
                 "plane": plane}
        cells.append(frame_thumbnail(frame, 32))
    assert cells[0].shape == (24, 96, 3)  # colour | CNM | planes, 32 px each
    blended = (0.55 * plane_palette(3)[3] + 0.5).astype(int).tolist()
    assert cells[0][12, 64 + 8].tolist() == blended and cells[1][12, 64 + 24].tolist() == blended
    assert cells[0][12, 64 + 24].tolist() == [0, 0, 0] and cells[1][12, 64 + 8].tolist() == [0, 0, 0]
    without = frame_thumbnail({"color": color}, 32)  # a plain shard: colour and an empty CNM tile
    assert without.shape == (24, 64, 3)
    with pytest.raises(InputError, match="width"):
        frame_thumbnail({"color": color}, 4)


def test_point_cloud_in_world_frame_coloured_by_plane():
    fr = analytic_frame()
    fr["pose"] = np.eye(4)
    fr["pose"][:3, 3] = [1.0, 0.0, 0.0]
    pcd = frame_point_cloud(fr, "plane")
    pts = np.asarray(pcd.points)
    assert len(pts) == 48 * 64 - 64 and np.allclose(pts[:, 2], 2.0)
    assert pts[:, 0].mean() == pytest.approx(1.0, abs=0.05)
    colours = np.unique(np.round(np.asarray(pcd.colors) * 255).astype(int), axis=0).tolist()
    assert sorted(colours) == sorted([[160, 160, 160], plane_palette(1)[1].tolist()])
    by_cnm = frame_point_cloud(fr, "cnm")
    expected = normals_to_rgb(fr["cnm"])[fr["depth"] > 0]
    assert np.array_equal(np.round(np.asarray(by_cnm.colors) * 255).astype(np.uint8), expected)
    assert np.allclose(np.asarray(by_cnm.normals), fr["cnm"][fr["depth"] > 0])


def test_report_of_a_synthetic_scan_resumes_and_writes_ply(tmp_path):
    from cnmprep.cli.qa import command

    shards = tmp_path / "shards"
    write_room_shard(shards / "room.h5", num_frames=6, width=96, height=72, invalid_pose_at=(2,), with_cnm=True)
    write_room_shard(shards / "plain.h5", num_frames=3, width=96, height=72)
    out = tmp_path / "report"
    runner = CliRunner()
    args = [str(shards), "-o", str(out), "--every", "1", "--max-frames", "5", "--ply", "10,30", "--tile-width", "96"]
    res = runner.invoke(command, args)
    assert res.exit_code == 0, res.output
    rows = {r["scan"]: r for r in json.loads((out / "report.json").read_text())["scans"]}
    assert rows["room"]["sampled"] == 5 and rows["room"]["invalid_poses"] == 1
    assert rows["room"]["status"] == "ok" and rows["plain"]["has_cnm"] is False
    stats = json.loads((out / "room" / "stats.json").read_text())
    assert [f["frame_id"] for f in stats["frames"]] == [0, 10, 20, 40, 50]
    assert stats["frames"][2]["flags"] == ["invalid pose"]
    assert stats["config"]["max_frames"] == 5
    panel = cv2.imread(str(out / "room" / "frame_000020.png"))
    assert panel.shape[1] == 6 * 96 + 2 * 64 + 14
    assert (out / "room" / "histograms_all.png").is_file()
    assert "histograms_all.png" in (out / "room" / "index.html").read_text()
    assert not (out / "plain" / "histograms_all.png").exists()
    pcd = o3d.io.read_point_cloud(str(out / "room" / "points_000030.ply"))
    assert len(pcd.points) == 96 * 72 and pcd.has_colors()
    page = (out / "room" / "index.html").read_text()
    assert page.index("frame 20") < page.index('id="f0"')  # the flagged frame is listed first
    index = (out / "index.html").read_text()
    assert 'loading="lazy"' in index and "room/index.html" in index and "http:" not in index and "https:" not in index
    stamp = (out / "room" / "stats.json").stat().st_mtime_ns
    res = runner.invoke(command, args)
    assert res.exit_code == 0 and "room: skipped" in res.output
    assert (out / "room" / "stats.json").stat().st_mtime_ns == stamp
    res = runner.invoke(command, [*args, "--overwrite"])
    assert "room: ok" in res.output and (out / "room" / "stats.json").stat().st_mtime_ns != stamp
    res = runner.invoke(command, [str(shards / "room.h5"), "-o", str(out), "--ply", "11"])
    assert res.exit_code == 1 and "frame 11 is not in the shard" in res.output
    res = runner.invoke(command, [str(shards), "-o", str(out), "--ply", "a,b"])
    assert res.exit_code == 2


def test_report_records_a_broken_shard_and_fails(tmp_path):
    from cnmprep.cli.qa import command

    shards = tmp_path / "shards"
    write_room_shard(shards / "room.h5", num_frames=2, width=64, height=48, with_cnm=True)
    (shards / "broken.h5").write_bytes(b"not hdf5")
    res = CliRunner().invoke(command, [str(shards), "-o", str(tmp_path / "r")])
    assert res.exit_code == 1 and "broken.h5" in res.output
    assert "failed" in (tmp_path / "r" / "index.html").read_text()
    with pytest.raises(InputError, match="no shards"):
        build_report([tmp_path / "r" / "room"], tmp_path / "r2")


@pytest.mark.real_data
def test_report_of_real_sevenscenes_sample(sevenscenes_seq, tmp_path):
    from cnmprep.cnm import CnmTask, build_cnm_shard
    from cnmprep.convert import ConvertConfig

    task = CnmTask(source=str(sevenscenes_seq), scan="redkitchen_seq-01", out_dir=str(tmp_path / "cnm"),
                   convert_config=ConvertConfig(size=(320, 240), every=10), dataset="7scenes")
    build_cnm_shard(task)
    report = build_report([tmp_path / "cnm"], tmp_path / "qa", QaConfig(tile_width=160, ply_frames=(150,)))
    row = report["scans"][0]
    assert row["status"] == "ok" and row["sampled"] == 5 and row["invalid_poses"] == 0
    assert 0.8 < row["valid_depth"] < 0.95  # about 10 % of 7-Scenes depth is 0
    assert row["planes_per_frame"] >= 1
    with open_shard(tmp_path / "cnm" / "redkitchen_seq-01.h5") as shard:
        assert shard.has_cnm and len(shard) == 5
    assert (tmp_path / "qa" / "redkitchen_seq-01" / "points_000150.ply").is_file()


def test_shard_without_cnm_gets_colour_point_cloud(tmp_path):
    path = tmp_path / "s.h5"
    with ShardWriter(path, scan="s", dataset="synthetic", width=32, height=24) as w:
        w.add_frame(frame_id=0, depth=np.full((24, 32), 1.5, np.float32), K=intrinsics_matrix(30, 30, 15.5, 11.5),
                    cam_to_world=np.eye(4), color=np.full((24, 32, 3), 200, np.uint8))
    report = build_report([path], tmp_path / "qa", QaConfig(ply_frames=(0,), tile_width=32, thumb_width=32))
    assert report["scans"][0]["status"] == "ok"
    pcd = o3d.io.read_point_cloud(str(tmp_path / "qa" / "s" / "points_000000.ply"))
    assert len(pcd.points) == 24 * 32
