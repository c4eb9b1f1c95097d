"""Scan planes from a mesh (``build-cnm --mesh``): the segmentation of a synthetic room's exact mesh, its planes
rendered into every frame with the same ids and the exact plane equations, the CLI (auto-detected
``<scan>_vh_clean_2.ply``, a ``{scan}`` template, usage errors) and a corrupt mesh failing its scan only."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cnmprep.cnm import CnmConfig, CnmTask, build_cnm_shard, mesh_path
from cnmprep.errors import DatasetError, InputError
from cnmprep.formats.reader import open_shard
from cnmprep.geometry.planes import clean_labels
from cnmprep.geometry.planes.mesh import MeshPlaneConfig, segment_mesh
from cnmprep.geometry.planes.mesh_io import MESH_SUFFIX, load_mesh, write_mesh
from cnmprep.qa.plane_measures import write_sequence_shard
from cnmprep.synth import SynthConfig
from cnmprep.synth.layouts import write_layout
from cnmprep.synth.scene import Room
from cnmprep.synth.sequence import generate_sequence


def _gt_row(plane) -> np.ndarray:
    """A GT plane (n . X = offset) as a world row n . X + d = 0."""
    return np.array([*plane.normal, -plane.offset])


def _same_plane(row: np.ndarray, gt: np.ndarray, tol: float = 1e-9) -> bool:
    sign = 1.0 if row[:3] @ gt[:3] > 0 else -1.0
    return bool(np.all(np.abs(sign * row - gt) <= tol))


def test_room_mesh_segments_into_its_planes_exactly():
    room = Room(3)
    vertices, faces, face_plane = room.mesh()
    assert vertices.dtype == np.float64 and faces.shape[1] == 3 and len(face_plane) == len(faces)
    mesh = segment_mesh(vertices, faces)
    for plane in room.planes:  # every GT plane is one mesh plane, with its equation to 1e-9
        ids = np.unique(mesh.face_plane[face_plane == plane.id])
        assert len(ids) == 1 and ids[0] > 0, (plane.id, plane.kind, ids)
        assert _same_plane(mesh.table.planes[ids[0] - 1], _gt_row(plane))
    gt_ids = {int(np.unique(mesh.face_plane[face_plane == p.id])[0]) for p in room.planes}
    assert len(gt_ids) == len(room.planes)  # no two GT planes share a mesh plane
    # curved objects: the sphere caps are found curved; what is left planar of them are pillar facets (the mesh's
    # 96-gon pillar is flat facet by facet: slivers under 3 cm wide, which the frames' cleaning drops)
    curved = (face_plane == 0) & (mesh.face_plane > 0)
    assert curved.sum() <= 0.001 * (face_plane == 0).sum()
    kinds = {room.surfaces[s].kind for s in room.face_surface[curved]}
    assert kinds <= {"cylinder"}
    assert np.all(np.diff(mesh.table.area_m2) <= 0)  # numbered by decreasing area


def test_mesh_round_trip_and_faults(tmp_path):
    vertices = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=np.float64)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    path = write_mesh(tmp_path / "quad.ply", vertices, faces)
    v, f = load_mesh(path)
    np.testing.assert_array_equal(v, vertices)
    np.testing.assert_array_equal(f, faces)
    mesh = segment_mesh(v, f)
    np.testing.assert_allclose(mesh.table.planes, [[0, 0, 1, 0]], atol=1e-15)
    np.testing.assert_allclose(mesh.table.area_m2, [1.0])
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 9\n\x00\x01garbage")
    for name, problem in (("missing.ply", "not found"), ("bad.ply", "no triangles")):
        with pytest.raises(DatasetError, match=problem) as info:
            load_mesh(tmp_path / name)
        assert name in str(info.value)
    with pytest.raises(InputError, match="angle_deg"):
        MeshPlaneConfig(angle_deg=60)
    with pytest.raises(InputError, match="vertices / faces"):
        segment_mesh(vertices[:, :2].copy(), faces)
    with pytest.raises(InputError, match="mesh_planes"):  # a mesh without its settings (and the reverse)
        build_cnm_shard(CnmTask(source=str(tmp_path / "in.h5"), scan="x", out_dir=str(tmp_path / "o"), mesh=str(path)))
    with pytest.raises(InputError, match="plane_scope"):
        CnmConfig(plane_scope="frame", mesh_planes=MeshPlaneConfig())


def test_mesh_rendering_labels_sensor_holes_where_the_ray_hits_a_plane():
    from cnmprep.geometry.camera import intrinsics_matrix

    vertices = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=np.float64)  # the floor z = 0, 1 x 1 m
    mesh = segment_mesh(vertices, np.array([[0, 1, 2], [0, 2, 3]]))
    K = intrinsics_matrix(100.0, 100.0, 39.5, 29.5)
    pose = np.diag([1.0, -1.0, -1.0, 1.0])  # 2 m above the floor's centre, looking straight down (camera y = -world y)
    pose[:3, 3] = [0.5, 0.5, 2.0]
    depth = np.full((60, 80), 2.0, dtype=np.float32)  # every pixel's ray meets z = 0 at z depth 2
    inside = np.zeros((60, 80), dtype=bool)
    inside[5:55, 15:65] = True  # the quad spans 50 x 50 px
    depth[~inside] = 0.0  # the sensor sees only the quad
    depth[20:30, 30:40] = 0.0  # a hole in the quad
    depth[0:5, 0:5] = 0.0
    labels = mesh.label_frame(depth, K, pose)
    np.testing.assert_array_equal(labels[inside], 1)  # the hole's rays hit the quad: labelled
    np.testing.assert_array_equal(labels[~inside], 0)  # rays that miss the mesh: not
    plain = mesh.label_frame(depth, K, pose, holes=False)
    np.testing.assert_array_equal(plain[20:30, 30:40], 0)
    np.testing.assert_array_equal(plain[inside & (depth > 0)], 1)


def test_mesh_path_templates_take_checked_names(tmp_path):
    sens = tmp_path / "scene0001_00" / "scene0001_00.sens"
    assert mesh_path("auto", "scene0001_00", sens) == sens.parent / f"scene0001_00{MESH_SUFFIX}"
    assert mesh_path("auto", "s1", tmp_path) == tmp_path / f"s1{MESH_SUFFIX}"
    assert mesh_path("/m/{scan}/x.ply", "s1", sens) == Path("/m/s1/x.ply")
    with pytest.raises(DatasetError, match="not allowed"):
        mesh_path("/m/{scan}.ply", "../etc", sens)


@pytest.fixture(scope="module")
def mesh_room(tmp_path_factory):
    """A plain synthetic room (noisy depth, 320 x 240, a lost pose in frame 3) built with its exact mesh."""
    tmp = tmp_path_factory.mktemp("mesh_room")
    config = SynthConfig(seed=3, num_frames=8, width=320, height=240, step_scale=4.0, invalid_pose_frames=(3,))
    seq = generate_sequence(config)
    src = write_sequence_shard(seq, tmp / "in" / "room.h5")
    vertices, faces, _ = seq.room.mesh()
    mesh_file = write_mesh(tmp / f"room{MESH_SUFFIX}", vertices, faces)
    record = build_cnm_shard(CnmTask(source=str(src), scan="room", out_dir=str(tmp / "out"), mesh=str(mesh_file),
                                     config=CnmConfig(plane_scope="scan", mesh_planes=MeshPlaneConfig())))
    return seq, record


def test_mesh_planes_keep_their_ids_and_exact_equations_in_every_frame(mesh_room):
    seq, record = mesh_room
    assert record["plane_fallback_frames"] == 1 and record["invalid_poses"] == 1 and record["mesh"]
    with open_shard(record["file"]) as shard:
        assert shard.plane_scope == "scan" and shard.cnm_config["mesh_planes"] is not None
        planes = shard.planes
        num_mesh = record["scan_planes"]
        assert np.all(np.isfinite(planes[:num_mesh])) and np.all(np.isnan(planes[num_mesh:]))
        ids_of: dict[int, set[int]] = {}
        holes = [0, 0]
        for i in range(len(shard)):
            fr = shard.read(i, fields=["plane", "depth"])
            gt = seq.frames[i]
            evaluated = clean_labels(gt.plane_id, fr["depth"] > 0)
            assert shard.stats["plane_fallback"][i] == float(i == 3)
            for g in np.unique(evaluated[evaluated > 0]):
                on = evaluated == g
                pred, count = np.unique(fr["plane"][on], return_counts=True)
                best = int(pred[np.argmax(count)])
                if i == 3:  # the frame without a pose keeps its own planes, after the mesh's
                    assert best == 0 or best > num_mesh
                    continue
                iou = np.sum(on & (fr["plane"] == best)) / np.sum(on | (fr["plane"] == best))
                assert best > 0 and iou >= 0.85, (i, g, best, iou)
                hole = on & (fr["depth"] == 0)  # sensor holes: the mesh's rendering labels them too
                holes[0] += int(hole.sum())
                holes[1] += int((fr["plane"][hole] == best).sum())
                ids_of.setdefault(int(g), set()).add(best)
                assert _same_plane(planes[best - 1], _gt_row(seq.plane(int(g))))
            # curved pixels (spheres, pillar) are not planar
            curved = gt.curved_mask & (fr["depth"] > 0)
            if curved.any():
                assert (fr["plane"][curved] > 0).mean() <= 0.05
        assert len(ids_of) >= 6 and all(len(ids) == 1 for ids in ids_of.values())  # one id per GT plane, all frames
        assert holes[0] > 500 and holes[1] >= 0.98 * holes[0], holes
        for pid in {next(iter(ids)) for ids in ids_of.values()}:
            assert len(shard.plane_frames[pid - 1]) >= 1


def test_cli_mesh_auto_template_and_a_corrupt_mesh(tmp_path):
    from click.testing import CliRunner

    from cnmprep.cli.main import cli

    seq = generate_sequence(SynthConfig(seed=3, num_frames=3, width=160, height=120, step_scale=4.0))
    good = write_layout(seq, tmp_path / "raw", layout="scannet-sens", scan_name="scene0001_00")
    bad = write_layout(seq, tmp_path / "raw", layout="scannet-sens", scan_name="scene0002_00")
    assert (good.parent / f"scene0001_00{MESH_SUFFIX}").is_file()
    broken = bad.parent / f"scene0002_00{MESH_SUFFIX}"
    broken.write_bytes(broken.read_bytes()[:200])  # truncated
    run = CliRunner().invoke(cli, ["build-cnm", str(good), str(bad), "-o", str(tmp_path / "out"), "--workers", "1",
                                   "--dataset", "scannet", "--mesh", "auto"], catch_exceptions=False)
    assert run.exit_code == 1, run.output
    errors = [line for line in run.output.splitlines() if line.startswith("error scene0002_00")]
    assert len(errors) == 1 and str(broken) in errors[0]
    with open_shard(tmp_path / "out" / "scene0001_00.h5") as shard:
        assert shard.planes is not None and shard.cnm_config["mesh_planes"]["angle_deg"] == 10.0
    assert not (tmp_path / "out" / "scene0002_00.h5").exists()
    # a {scan} template; one file for two scans and --mesh in frame scope are usage errors
    template = str(tmp_path / "raw" / "{scan}" / ("{scan}" + MESH_SUFFIX))
    ok = CliRunner().invoke(cli, ["build-cnm", str(good), "-o", str(tmp_path / "out2"), "--workers", "1",
                                  "--dataset", "scannet", "--mesh", template], catch_exceptions=False)
    assert ok.exit_code == 0, ok.output
    one = CliRunner().invoke(cli, ["build-cnm", str(good), str(bad), "-o", str(tmp_path / "out3"), "--dataset",
                                   "scannet", "--mesh", str(broken)])
    assert one.exit_code == 2 and "{scan}" in one.output
    frame = CliRunner().invoke(cli, ["build-cnm", str(good), "-o", str(tmp_path / "out4"), "--dataset", "scannet",
                                     "--plane-scope", "frame", "--mesh", "auto"])
    assert frame.exit_code == 2 and "--plane-scope scan" in frame.output


def test_a_rerun_with_another_mesh_is_not_taken_for_finished_work(tmp_path):
    """The shard records its mesh (file name, sha256): the same mesh resumes, another mesh under the same
    name is a conflict (exit 1, the shard kept) until --overwrite recomputes."""
    import hashlib

    from click.testing import CliRunner

    from cnmprep.cli.main import cli
    from cnmprep.geometry.planes.mesh_io import load_mesh, write_mesh

    seq = generate_sequence(SynthConfig(seed=3, num_frames=3, width=160, height=120, step_scale=4.0))
    sens = write_layout(seq, tmp_path / "raw", layout="scannet-sens", scan_name="scene0001_00")
    mesh = sens.parent / f"scene0001_00{MESH_SUFFIX}"
    args = ["build-cnm", str(sens), "-o", str(tmp_path / "out"), "--workers", "1", "--dataset", "scannet",
            "--mesh", "auto"]
    first = CliRunner().invoke(cli, args, catch_exceptions=False)
    assert first.exit_code == 0, first.output
    shard_path = tmp_path / "out" / "scene0001_00.h5"
    with open_shard(shard_path) as shard:
        assert shard.cnm_config["mesh"] == {"file": mesh.name, "sha256": hashlib.sha256(mesh.read_bytes()).hexdigest()}
    again = CliRunner().invoke(cli, args, catch_exceptions=False)
    assert again.exit_code == 0 and "1 already complete" in again.output, again.output
    vertices, faces = load_mesh(mesh)
    write_mesh(mesh, vertices + np.array([0.0, 0.0, 0.05]), faces)  # the same name, another mesh
    before = shard_path.read_bytes()
    moved = CliRunner().invoke(cli, args, catch_exceptions=False)
    assert moved.exit_code == 1
    assert f"error scene0001_00: {shard_path}: planes made from mesh {mesh.name}" in moved.output
    assert shard_path.read_bytes() == before
    redo = CliRunner().invoke(cli, [*args, "--overwrite"], catch_exceptions=False)
    assert redo.exit_code == 0, redo.output
    with open_shard(shard_path) as shard:
        assert shard.cnm_config["mesh"]["sha256"] == hashlib.sha256(mesh.read_bytes()).hexdigest()


def test_mesh_writer_and_reader_refuse_absurd_input(tmp_path, monkeypatch):
    from cnmprep.geometry.planes import mesh_io

    vertices = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    with pytest.raises(InputError, match="finite coordinates"):
        mesh_io.write_mesh(tmp_path / "a.ply", np.array([[np.nan, 0, 0], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))
    with pytest.raises(InputError, match=r"vertex indices in \[0, 3\), got \[0, 3\]"):
        mesh_io.write_mesh(tmp_path / "a.ply", vertices, np.array([[0, 1, 3]]))
    assert list(tmp_path.iterdir()) == []  # nothing written, no temporary left
    path = mesh_io.write_mesh(tmp_path / "b.ply", vertices, np.array([[0, 1, 2]]))
    monkeypatch.setattr(mesh_io, "MAX_MESH_BYTES", path.stat().st_size - 1)
    with pytest.raises(DatasetError, match="above the limit"):
        mesh_io.load_mesh(path)


def test_mesh_reader_refuses_a_vertex_at_an_absurd_distance(tmp_path):
    from cnmprep.geometry.planes import mesh_io

    faces = np.array([[0, 1, 2]])
    near = mesh_io.write_mesh(tmp_path / "near.ply", np.array([[0.0, 0, 0], [9999.0, 0, 0], [0, 1, 0]]), faces)
    assert mesh_io.load_mesh(near)[0][1, 0] == 9999.0  # within 10 km: a (large) scan
    far = mesh_io.write_mesh(tmp_path / "far.ply", np.array([[0.0, 0, 0], [1e30, 0, 0], [0, 1, 0]]), faces)
    with pytest.raises(DatasetError, match=r"far\.ply.*vertex coordinate 1e\+30 m from the origin, beyond the limit"):
        mesh_io.load_mesh(far)
