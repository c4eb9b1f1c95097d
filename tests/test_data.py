"""WindowDataset, windows files, sampler order and DataLoader workers (fork and spawn) on a tiny analytic scene.

The toy scene (also used by the training, evaluation and inference tests) is a textured box room rendered
analytically: its depth, normals and planes are exact, so the samples can be checked against known values.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cnmnet.data import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    EpochSampler,
    WindowDataset,
    batches_per_epoch,
    make_loader,
    read_windows,
    scale_intrinsics_release,
)
from cnmprep.errors import DatasetError, InputError, ShardError
from cnmprep.formats.writer import ShardWriter
from cnmprep.geometry.camera import scale_intrinsics

# room planes n . X = d in the world frame (x right, y down, z forward); n points into the room
ROOM_PLANES = np.array([[1, 0, 0, -2.0], [-1, 0, 0, -2.0], [0, 1, 0, -1.2], [0, -1, 0, -1.5], [0, 0, -1, -4.5]])
BOX = (np.array([-0.6, 0.4, 2.2]), np.array([0.3, 1.5, 3.0]))  # an axis-aligned box standing on the floor


def _texture(points: np.ndarray) -> np.ndarray:
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    r = 0.5 + 0.25 * np.sin(9 * x + 4 * z) + 0.25 * np.sin(11 * y - 6 * z)
    g = 0.5 + 0.3 * np.sin(7 * y + 5 * x + 2 * z)
    b = 0.5 + 0.2 * np.sin(13 * z - 3 * x) + 0.2 * np.sign(np.sin(5 * x) * np.sin(5 * y) * np.sin(5 * z))
    return np.clip(np.stack([r, g, b], axis=-1) * 255, 0, 255).astype(np.uint8)


def render_toy_frame(cam_to_world: np.ndarray, K: np.ndarray, width: int, height: int) -> dict:
    """Colour, depth, normals (camera frame, facing the camera) and plane ids of the toy room."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    R, c = cam_to_world[:3, :3], cam_to_world[:3, 3]
    rays = rays_cam @ R.T
    best_t = np.full(u.shape, np.inf)
    best_n = np.zeros(u.shape + (3,))
    best_id = np.zeros(u.shape, dtype=np.int32)
    for pid, (nx, ny, nz, d) in enumerate(ROOM_PLANES, start=1):
        n = np.array([nx, ny, nz])
        denom = rays @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (d - c @ n) / denom
        hit = (t > 0) & (t < best_t)
        best_t, best_id = np.where(hit, t, best_t), np.where(hit, pid, best_id)
        best_n[hit] = n
    lo, hi = BOX
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - c) / rays, (hi - c) / rays
    t_near = np.minimum(t1, t2).max(axis=-1)
    t_far = np.maximum(t1, t2).min(axis=-1)
    hit = (t_near < t_far) & (t_near > 0) & (t_near < best_t)
    face_axis = np.argmax(np.minimum(t1, t2), axis=-1)
    for axis in range(3):
        sel = hit & (face_axis == axis)
        n = np.zeros(3)
        n[axis] = 1.0
        best_n[sel] = -np.sign(rays[sel][:, axis:axis + 1]) * n
        best_id[sel] = len(ROOM_PLANES) + 1 + axis
    best_t = np.where(hit, t_near, best_t)
    points = c + rays * best_t[..., None]
    normals_cam = best_n @ R  # world -> camera: R^T n
    return {"color": _texture(points), "depth": best_t.astype(np.float32),  # rays have z = 1 in the camera
            "normal": normals_cam.astype(np.float32), "plane": best_id}


def toy_pose(i: int, num_frames: int, scan_index: int) -> np.ndarray:
    a = (i / max(num_frames - 1, 1) - 0.5)
    pose = np.eye(4)
    yaw = 0.12 * a + 0.05 * scan_index
    pose[:3, :3] = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
    pose[:3, 3] = [0.8 * a + 0.2 * scan_index, 0.05 * np.sin(3 * a), 0.15 * a]
    return pose


def write_toy_dataset(root: Path, *, scans: int = 2, frames: int = 8, size: tuple[int, int] = (96, 64),
                      with_cnm: bool = True, invalid_pose_frames: tuple[int, ...] = (), val_scans: int = 1) -> Path:
    """Shards ``root/shards/toy_<k>.h5`` and ``root/windows.jsonl`` (interval 1, 2 sources, middle reference).

    The last ``val_scans`` scans are split "val", the others "train". Returns the windows file's path.
    """
    width, height = size
    K = np.array([[0.9 * width, 0, width / 2 - 0.5], [0, 0.9 * width, height / 2 - 0.5], [0, 0, 1.0]])
    lines = [json.dumps({"settings": {"interval": 1, "views": 3}})]
    for s in range(scans):
        scan = f"toy_{s}"
        path = root / "shards" / f"{scan}.h5"
        with ShardWriter(path, scan=scan, dataset="toy", width=width, height=height, with_cnm=with_cnm,
                         cnm_config={"source": "analytic"} if with_cnm else None) as writer:
            for i in range(frames):
                pose = toy_pose(i, frames, s)
                fr = render_toy_frame(pose, K, width, height)
                if i in invalid_pose_frames:
                    pose = np.full((4, 4), np.nan)
                extra = {}
                if with_cnm:
                    extra = {"normal": fr["normal"], "cnm": fr["normal"], "plane": fr["plane"],
                             "plane_params": np.zeros((int(fr["plane"].max()), 4))}
                writer.add_frame(frame_id=10 * i, depth=fr["depth"], K=K, cam_to_world=pose, color=fr["color"],
                                 **extra)
        split = "val" if s >= scans - val_scans else "train"
        for i in range(1, frames - 1):
            lines.append(json.dumps({"scan": scan, "shard": f"shards/{scan}.h5", "ref": 10 * i,
                                     "sources": [10 * (i + 1), 10 * (i - 1)], "split": split}))
    windows = root / "windows.jsonl"
    windows.write_text("\n".join(lines) + "\n")
    return windows


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    return write_toy_dataset(tmp_path_factory.mktemp("toy"))


def test_toy_renderer_depth_is_exact():
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    fr = render_toy_frame(np.eye(4), K, 64, 48)
    assert fr["depth"][0, 32] == pytest.approx(1.2 / 0.47, rel=1e-6)  # ceiling y = -1.2
    assert fr["plane"][0, 32] == 3
    assert fr["depth"][47, 60] == pytest.approx(1.5 / 0.47, rel=1e-6)  # floor y = 1.5
    np.testing.assert_allclose(fr["normal"][47, 60], [0, -1, 0])
    assert fr["depth"][38, 26] == pytest.approx(2.2)  # the box's front face
    np.testing.assert_allclose(fr["normal"][38, 26], [0, 0, -1])
    assert fr["depth"][24, 32] == pytest.approx(4.5)  # back wall
    n = fr["normal"].reshape(-1, 3)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)


def test_read_windows_skips_header_and_filters_split(toy):
    all_windows = read_windows(toy)
    assert len(all_windows) == 12
    w = all_windows[0]
    assert (w.scan, w.ref, w.sources, w.split, w.line) == ("toy_0", 10, (20, 0), "train", 2)
    assert w.shard == (toy.parent / "shards" / "toy_0.h5").resolve()
    assert [x.scan for x in read_windows(toy, split="val")] == ["toy_1"] * 6


@pytest.mark.parametrize("text, problem", [
    ('{"scan": "a", "shard": "a.h5", "ref": 1, "sources": [2, 0]}\nnot json\n', "line 2: not valid JSON"),
    ('{"scan": "a", "shard": "a.h5", "ref": 1}\n', "line 1: missing key(s) sources"),
    ('{"scan": "a", "shard": "a.h5", "ref": 1, "sources": "2"}\n', "line 1: 'sources' must be a list"),
    ('[1, 2]\n', "line 1: expected a JSON object"),
])
def test_read_windows_reports_bad_lines(tmp_path, text, problem):
    path = tmp_path / "w.jsonl"
    path.write_text(text)
    with pytest.raises(DatasetError, match=problem.replace("(", r"\(").replace(")", r"\)")) as info:
        read_windows(path)
    assert str(path) in str(info.value)


def test_sample_shapes_units_and_geometry(toy):
    ds = WindowDataset(toy, size=(64, 32), num_sources=2, full_res=True)
    assert len(ds) == 12 and ds.load_cnm
    s = ds[3]
    assert s["ref_image"].shape == (3, 32, 64) and s["ref_image"].dtype == torch.float32
    assert s["src_images"].shape == (2, 3, 32, 64)
    assert s["depth"].shape == (32, 64) and s["depth_valid"].all()
    assert s["cnm"].shape == (3, 32, 64) and s["cnm_valid"].all()
    assert s["depth_full"].shape == (64, 96) and s["cnm_full"].shape == (3, 64, 96)
    assert (s["scan"], s["ref_id"], s["index"]) == ("toy_0", 40, 3)
    shard = ds.shards[ds.windows[3].shard]
    K0 = shard.K[0]
    np.testing.assert_allclose(s["K"].numpy(), scale_intrinsics(K0, (96, 64), (64, 32)), rtol=1e-6)
    np.testing.assert_allclose(s["K_full"].numpy(), K0, rtol=1e-6)
    # relative pose takes reference-camera points into source 1 (frame ref + 10)
    expected = np.linalg.inv(shard.cam_to_world[5]) @ shard.cam_to_world[4]
    np.testing.assert_allclose(s["src_from_ref"][0].numpy(), expected, atol=1e-6)
    np.testing.assert_allclose(s["src_cam_to_world"][1].numpy(), shard.cam_to_world[3])
    # normalised colour: undo the ImageNet normalisation and compare with the resized shard image
    import cv2
    rgb = cv2.resize(shard.read(4)["color"], (64, 32), interpolation=cv2.INTER_LINEAR)
    back = s["ref_image"].numpy().transpose(1, 2, 0) * IMAGENET_STD + IMAGENET_MEAN
    np.testing.assert_allclose(back * 255, rgb, atol=1e-3)
    # depth at the network size is a nearest-neighbour sample of the full depth (no mixing)
    full = s["depth_full"].numpy()
    assert set(np.unique(s["depth"].numpy())) <= set(np.unique(full))
    # the GT normals face the camera: n . X < 0 for the back-projected points
    v, u = 10, 20
    Kn = s["K"].numpy()
    X = np.array([(u - Kn[0, 2]) / Kn[0, 0], (v - Kn[1, 2]) / Kn[1, 1], 1.0]) * s["depth"][v, u].item()
    assert float(s["cnm"][:, v, u].numpy() @ X) < 0


def test_release_intrinsics_scaling_and_depth_range(toy):
    ds = WindowDataset(toy, size=(64, 32), preprocessing="release", depth_range=(0.1, 3.0))
    s = ds[0]
    K0 = ds.shards[ds.windows[0].shard].K[0]
    sx, sy = 64 / 96, 32 / 64
    expected = np.array([[K0[0, 0] * sx, 0, K0[0, 2] * sx], [0, K0[1, 1] * sy, K0[1, 2] * sy], [0, 0, 1]])
    np.testing.assert_allclose(s["K"].numpy(), expected, rtol=1e-6)
    np.testing.assert_allclose(scale_intrinsics_release(K0, (96, 64), (64, 32)), expected)
    d = s["depth"].numpy()
    assert (d[s["depth_valid"].numpy()] < 3.0).all() and (~s["depth_valid"].numpy()).any()
    assert (d[~s["depth_valid"].numpy()] == 0).all()


def test_nearest_resize_picks_the_pixel_under_each_resized_pixel_centre():
    """A depth map holding its own column (row) index, resized 640 x 480 -> 256 x 192, holds the source
    coordinates of the resized pixel centres rounded to the nearest pixel, the convention K is scaled with and
    the images are resized with (cv2.INTER_NEAREST, floor(u' W / W'), sits ~0.3 network pixel up-left); the
    same as cnmprep.resize.resize_depth "nearest"; the release preprocessing keeps cv2's, as the public code."""
    import cv2

    from cnmnet.data import resize_nearest
    from cnmprep.resize import resize_depth, source_coordinates

    cols = np.tile(np.arange(640, dtype=np.float32), (480, 1))
    rows = np.tile(np.arange(480, dtype=np.float32)[:, None], (1, 640))
    got_cols, got_rows = resize_nearest(cols, (256, 192)), resize_nearest(rows, (256, 192))
    assert got_cols.shape == (192, 256)
    np.testing.assert_array_equal(got_cols[0], np.round(source_coordinates(256, 640)))
    np.testing.assert_array_equal(got_rows[:, 0], np.round(source_coordinates(192, 480)))
    np.testing.assert_array_equal(got_cols[0, :4], [1, 3, 6, 8])  # centres at 0.75, 3.25, 5.75, 8.25
    np.testing.assert_array_equal(resize_nearest(cols + 1, (256, 192)), resize_depth(cols + 1, (256, 192)))
    normals = np.stack([cols, rows, np.ones_like(cols)], axis=-1)  # a 3-channel map: the same pixels
    np.testing.assert_array_equal(resize_nearest(normals, (256, 192)), np.stack(
        [got_cols, got_rows, np.ones_like(got_cols)], axis=-1))
    release = resize_nearest(cols, (256, 192), "release")
    np.testing.assert_array_equal(release, cv2.resize(cols, (256, 192), interpolation=cv2.INTER_NEAREST))
    assert resize_nearest(cols, (640, 480)) is cols


def test_dataset_targets_use_the_pixel_centre_nearest_pixels(toy, tmp_path):
    """The dataset's depth, CNM and normals at the network size are the shard's pixels under the resized pixel
    centres (the convention of its K): a 640 x 480 shard whose depth is its column (row) index + 1 (cm) gives, at
    256 x 192, the rounded source coordinates; with preprocessing "release" cv2.INTER_NEAREST's pixels."""
    import cv2

    from cnmprep.resize import source_coordinates

    K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
    lines = []
    for scan, index in (("cols", np.tile(np.arange(640.0), (480, 1))),
                        ("rows", np.tile(np.arange(480.0)[:, None], (1, 640)))):
        with ShardWriter(tmp_path / f"{scan}.h5", scan=scan, dataset="toy", width=640, height=480) as writer:
            for i in range(3):
                pose = np.eye(4)
                pose[0, 3] = 0.1 * i
                writer.add_frame(frame_id=i, depth=((index + 1) / 100).astype(np.float32), K=K, cam_to_world=pose,
                                 color=np.zeros((480, 640, 3), np.uint8))
        lines.append(json.dumps({"scan": scan, "shard": f"{scan}.h5", "ref": 1, "sources": [2, 0]}))
    (tmp_path / "w.jsonl").write_text("\n".join(lines) + "\n")
    ds = WindowDataset(tmp_path / "w.jsonl", size=(256, 192))
    cols, rows = (np.round(ds[i]["depth"].numpy() * 100) - 1 for i in (0, 1))  # depth in cm: 0.01 .. 6.4 m
    np.testing.assert_array_equal(cols, np.tile(np.round(source_coordinates(256, 640)), (192, 1)))
    np.testing.assert_array_equal(rows, np.tile(np.round(source_coordinates(192, 480))[:, None], (1, 256)))
    release = WindowDataset(tmp_path / "w.jsonl", size=(256, 192), preprocessing="release")
    np.testing.assert_array_equal(np.round(release[0]["depth"].numpy() * 100) - 1, cv2.resize(
        np.tile(np.arange(640, dtype=np.float32), (480, 1)), (256, 192), interpolation=cv2.INTER_NEAREST))
    # normals and CNM: the same pixels as the depth
    r = np.floor(source_coordinates(32, 64) + 0.5).astype(int)  # halves up: [i - 0.5, i + 0.5) is pixel i
    c = np.floor(source_coordinates(64, 96) + 0.5).astype(int)
    for preprocessing in ("exact", "release"):
        ds = WindowDataset(toy, size=(64, 32), preprocessing=preprocessing)
        s = ds[2]
        full = ds.shards[ds.windows[2].shard].read(ds._positions[2][1], fields=["depth", "cnm", "normal"])
        for name in ("depth", "cnm", "normal"):
            if preprocessing == "exact":
                expected = full[name][r[:, None], c[None, :]]
            else:
                expected = cv2.resize(full[name], (64, 32), interpolation=cv2.INTER_NEAREST)
            got = s[name].numpy() if name == "depth" else s[name].numpy().transpose(1, 2, 0)
            np.testing.assert_array_equal(got, expected, err_msg=f"{preprocessing} {name}")


def test_color_jitter_is_deterministic_and_shared_across_views(toy):
    ds = WindowDataset(toy, size=(64, 32), augment="color_jitter", seed=3, load_cnm=False)
    a, b = ds[(2, 0)], ds[(2, 0)]
    assert torch.equal(a["ref_image"], b["ref_image"])
    c = ds[(2, 1)]
    assert not torch.equal(a["ref_image"], c["ref_image"])
    plain = WindowDataset(toy, size=(64, 32), load_cnm=False)[2]
    assert not torch.equal(a["ref_image"], plain["ref_image"])
    assert torch.equal(a["depth"], plain["depth"]) and torch.equal(a["K"], plain["K"])
    assert "cnm" not in a


def test_dataset_rejects_bad_windows(tmp_path):
    windows = write_toy_dataset(tmp_path, scans=1, frames=5, invalid_pose_frames=(2,), val_scans=0)
    with pytest.raises(DatasetError, match="line 2: frame 20 of toy_0 has an invalid pose"):
        WindowDataset(windows)
    good = [w for w in read_windows(windows) if 20 not in (w.ref, *w.sources)]
    assert good == []  # every window of this short scan touches frame 20
    with pytest.raises(DatasetError, match="3 sources, 4 requested|2 sources, 4 requested"):
        WindowDataset(windows, num_sources=4)
    missing = tmp_path / "missing.jsonl"
    missing.write_text('{"scan": "x", "shard": "nope.h5", "ref": 0, "sources": [1, 2]}\n')
    with pytest.raises(ShardError, match="shard file not found"):
        WindowDataset(missing)
    other = tmp_path / "frames.jsonl"
    other.write_text('{"scan": "toy_0", "shard": "shards/toy_0.h5", "ref": 10, "sources": [999, 0]}\n')
    with pytest.raises(DatasetError, match="frame 999 is not in"):
        WindowDataset(other)
    with pytest.raises(InputError, match="preprocessing"):
        WindowDataset(other, preprocessing="bgr")


def test_load_cnm_requires_cnm_shards(tmp_path):
    windows = write_toy_dataset(tmp_path, scans=1, frames=4, with_cnm=False, val_scans=0)
    assert not WindowDataset(windows).load_cnm
    with pytest.raises(ShardError, match="no CNM fields"):
        WindowDataset(windows, load_cnm=True)


def test_epoch_sampler_is_deterministic_shuffles_and_resumes():
    a = list(EpochSampler(10, seed=1, epoch=0))
    assert a == list(EpochSampler(10, seed=1, epoch=0))
    assert sorted(i for i, _ in a) == list(range(10)) and all(e == 0 for _, e in a)
    assert [i for i, _ in a] != list(range(10))
    assert a != list(EpochSampler(10, seed=1, epoch=1))
    assert list(EpochSampler(10, seed=1, epoch=0, start=4)) == a[4:]
    ranks = [[i for i, _ in EpochSampler(10, seed=1, rank=r, world_size=3)] for r in range(3)]
    assert all(len(r) == 4 for r in ranks)
    assert set(sum(ranks, [])) == set(range(10))
    assert batches_per_epoch(10, 4) == 2 and batches_per_epoch(10, 4, drop_last=False) == 3
    assert batches_per_epoch(10, 2, world_size=3) == 2


@pytest.mark.parametrize("shuffle", [True, False])
def test_epoch_sampler_gives_every_rank_its_share_with_more_ranks_than_windows(shuffle):
    """Padding wraps as often as needed: every rank gets ceil(n / w) windows, also when w > 2 n (it used to
    pad by one wrap only, leaving ranks empty), and every window is seen; the count is batches_per_epoch's."""
    for n in range(1, 6):
        for w in range(1, 13):
            ranks = [EpochSampler(n, seed=3, rank=r, world_size=w, shuffle=shuffle) for r in range(w)]
            orders = [[i for i, _ in s] for s in ranks]
            assert [len(o) for o in orders] == [-(-n // w)] * w, (n, w)
            assert [len(s) for s in ranks] == [-(-n // w)] * w
            assert set(sum(orders, [])) == set(range(n))
            assert batches_per_epoch(n, 1, world_size=w) == -(-n // w)


def _loader_keys(toy: Path, workers: int, context: str | None) -> list[tuple[str, int]]:
    ds = WindowDataset(toy, size=(64, 32), load_cnm=False)
    loader = make_loader(ds, batch_size=4, seed=7, num_workers=workers, multiprocessing_context=context)
    out = []
    for batch in loader:
        out.extend(zip(batch["scan"], batch["ref_id"].tolist()))
        assert batch["src_images"].shape == (4, 2, 3, 32, 64)
    return out


@pytest.mark.parametrize("context", ["fork", "spawn"])
def test_two_workers_give_the_same_batches(toy, context):
    expected = _loader_keys(toy, 0, None)
    assert len(expected) == 12
    assert _loader_keys(toy, 2, context) == expected


def test_resumed_loader_continues_the_epoch(toy):
    ds = WindowDataset(toy, size=(64, 32), load_cnm=False)
    full = [b["index"].tolist() for b in make_loader(ds, batch_size=2, seed=5, epoch=1)]
    rest = [b["index"].tolist() for b in make_loader(ds, batch_size=2, seed=5, epoch=1, start_batch=2)]
    assert rest == full[2:]


def test_depth_median_of_toy_scene(toy):
    ds = WindowDataset(toy, size=(64, 32), load_cnm=False)
    median = ds.depth_median()
    assert 1.0 < median < 4.5


def test_default_worker_start_method_is_safe(toy):
    from cnmnet.data import worker_context

    assert worker_context().get_start_method() in ("forkserver", "spawn")
    assert worker_context("fork").get_start_method() == "fork"
    assert _loader_keys(toy, 2, None) == _loader_keys(toy, 0, None)


@pytest.mark.real_data
def test_real_sevenscenes_windows(sevenscenes_seq, tmp_path):
    """Real 7-Scenes frames -> shard (cnmprep.convert) -> windows 160..189 -> samples at 256 x 192."""
    from cnmnet.evaluate import evaluate
    from cnmprep.convert import ConvertConfig, ScanTask, convert_scan
    from cnmprep.datasets.imageio import read_matrix_txt

    result = convert_scan(ScanTask(source=str(sevenscenes_seq), dataset="7scenes", scan="redkitchen_seq-01",
                                   out_dir=str(tmp_path / "shards"), config=ConvertConfig()))
    assert result["status"] == "ok"
    windows = tmp_path / "windows.jsonl"
    windows.write_text("".join(json.dumps({"scan": "redkitchen_seq-01", "shard": "shards/redkitchen_seq-01.h5",
                                           "ref": r, "sources": [r + 10, r - 10], "split": "test"}) + "\n"
                               for r in range(160, 190)))
    ds = WindowDataset(windows, size=(256, 192), full_res=True)
    assert len(ds) == 30 and not ds.load_cnm
    s = ds[5]
    K = scale_intrinsics(np.array([[585.0, 0, 320], [0, 585, 240], [0, 0, 1]]), (640, 480), (256, 192))
    np.testing.assert_allclose(s["K"].numpy(), K, rtol=1e-6)
    ref_pose = read_matrix_txt(sevenscenes_seq / "frame-000165.pose.txt")
    src_pose = read_matrix_txt(sevenscenes_seq / "frame-000175.pose.txt")
    np.testing.assert_allclose(s["src_from_ref"][0].numpy(), np.linalg.inv(src_pose) @ ref_pose, atol=1e-5)
    assert s["depth_full"].shape == (480, 640)
    valid = s["depth_full"][s["depth_full"] > 0]
    assert 0.8 < valid.float().mean().item() < 0.95 * 8 and valid.numel() > 0.8 * 480 * 640
    # the release's protocol on real ground truth: a constant 2 m prediction, 30 frames averaged
    result = evaluate(None, windows, baseline="constant-median", median=2.0, normals=False)
    assert result["frames"] == 30 and 0.05 < result["depth"]["abs_rel"] < 1.0


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.uint8, np.int32, bool])
@pytest.mark.parametrize("channels", [None, 3, 6])
def test_resize_nearest_takes_the_nearest_indices_pixels_for_any_dtype_and_channels(dtype, channels):
    """The fast path (OpenCV's remap at integer coordinates) and the other (two gathers) both give exactly the
    source pixels nearest_indices names."""
    from cnmnet.data import nearest_indices, resize_nearest

    shape = (48, 64) if channels is None else (48, 64, channels)
    values = (np.random.default_rng(3).random(shape) * 100).astype(dtype)
    rows, cols = nearest_indices((64, 48), (26, 19))
    out = resize_nearest(values, (26, 19))
    assert out.dtype == values.dtype and out.shape[:2] == (19, 26)
    np.testing.assert_array_equal(out, values[rows[:, None], cols[None, :]])
