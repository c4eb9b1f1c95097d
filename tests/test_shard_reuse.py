"""What build-cnm reuses instead of recomputing: the input shard's compressed depth chunks (stored as they are)
and, in scan scope, the first pass's frames held in memory for the second pass. Both must leave the output
exactly as writing it the long way does."""

from __future__ import annotations

import hashlib
from pathlib import Path

import h5py
import numpy as np
import pytest

import cnmprep.formats.writer as writer_module
from cnmprep.cnm import CnmConfig, CnmTask, build_cnm_shard
from cnmprep.datasets.imageio import encode_jpeg
from cnmprep.errors import InputError, ShardError
from cnmprep.formats import compress
from cnmprep.formats.chunks import StoredChunk, chunk_layout
from cnmprep.formats.reader import open_shard
from cnmprep.formats.record import ShardFrame
from cnmprep.formats.schema import depth_to_metres
from cnmprep.formats.writer import ShardWriter
from cnmprep.synth import SynthConfig, generate_sequence

W, H = 160, 120


@pytest.fixture(scope="module")
def sequence():
    return generate_sequence(SynthConfig(seed=1, num_frames=4, width=W, height=H, color_width=W, color_height=H,
                                         clutter=True))


def _input_shard(path: Path, sequence, compression: dict | None = None) -> Path:
    """A converted shard of ``sequence`` (frame 2 without a pose); ``compression`` replaces the depth's filters."""
    with ShardWriter(path, scan=path.stem, dataset="synthetic", width=W, height=H, config={}) as wr:
        if compression is not None:  # another layout of /depth, as a shard of another writer could have
            del wr._h5["depth"]
            layout = {"dtype": np.uint16, "chunks": (1, H, W), **compression}
            wr._frame_datasets["depth"] = wr._h5.create_dataset("depth", (0, H, W), maxshape=(None, H, W), **layout)
        for k, f in enumerate(sequence.frames):
            pose = f.cam_to_world if k != 2 else np.full((4, 4), np.nan)
            wr.add_frame(frame_id=f.frame_id, depth=f.depth, K=sequence.K, cam_to_world=pose,
                         color_jpeg=encode_jpeg(f.color), timestamp=f.timestamp)
    return path


def _decoded_hash(path: str | Path) -> str:
    """sha256 of every decoded field, statistic and the plane table of a CNM shard."""
    h = hashlib.sha256()
    with open_shard(path) as s:
        for i in range(len(s)):
            frame = s.read(i)
            for key in ("depth", "normal", "cnm", "plane", "plane_params", "color"):
                h.update(np.ascontiguousarray(frame[key]).tobytes())
            h.update(repr(sorted(frame["stats"].items())).encode())
        for table in (s.planes, s.plane_area):
            if table is not None:
                h.update(table.tobytes())
        for ids in s.plane_frames or []:
            h.update(ids.tobytes())
    return h.hexdigest()


def _depth_chunks(path: Path) -> list[bytes]:
    with h5py.File(path, "r") as f:
        return [f["depth"].id.read_direct_chunk((i, 0, 0))[1] for i in range(f["depth"].shape[0])]


def test_build_cnm_stores_the_input_depth_chunks_as_they_are(tmp_path, sequence):
    src = _input_shard(tmp_path / "in" / "room.h5", sequence)
    record = build_cnm_shard(CnmTask(source=str(src), scan="room", out_dir=str(tmp_path / "out"),
                                     config=CnmConfig(plane_scope="frame")))
    assert _depth_chunks(Path(record["file"])) == _depth_chunks(src)
    with open_shard(src) as a, open_shard(record["file"]) as b:
        for i in range(len(a)):
            np.testing.assert_array_equal(a.read(i, fields=["depth"])["depth"], b.read(i, fields=["depth"])["depth"])


def test_another_depth_layout_is_compressed_again_to_the_same_output(tmp_path, sequence):
    """An input whose depth is stored otherwise (gzip 4, no shuffle) gives the same output shard, depth bytes too."""
    usual = _input_shard(tmp_path / "a" / "room.h5", sequence)
    other = _input_shard(tmp_path / "b" / "room.h5", sequence, {"compression": "gzip", "compression_opts": 4})
    assert _depth_chunks(other) != _depth_chunks(usual)
    outputs = [build_cnm_shard(CnmTask(source=str(src), scan="room", out_dir=str(tmp_path / f"out_{k}"),
                                       config=CnmConfig(plane_scope="frame")))["file"]
               for k, src in enumerate((usual, other))]
    assert _depth_chunks(Path(outputs[1])) == _depth_chunks(usual)
    assert _decoded_hash(outputs[0]) == _decoded_hash(outputs[1])


@pytest.mark.parametrize("layout", [{"chunks": (1, H // 2, W)}, {"chunks": (2, H, W)}, {"dtype": np.uint32}],
                         ids=["half-frame chunks", "two frames a chunk", "uint32"])
def test_depth_whose_chunks_are_not_one_frames_is_read_and_compressed_again(tmp_path, sequence, layout):
    """A valid input shard that stores depth in chunks other than one uint16 frame (it opens and verifies) builds,
    to the same output as the usual layout, both scopes."""
    from cnmprep.formats.verify import verify_shard

    usual = _input_shard(tmp_path / "a" / "room.h5", sequence)
    other = _input_shard(tmp_path / "b" / "room.h5", sequence, {"compression": "gzip", "shuffle": True, **layout})
    assert verify_shard(other) == []
    with open_shard(other) as shard:
        assert shard.depth_chunk(0) is None
    for scope in ("frame", "scan"):
        outputs = [build_cnm_shard(CnmTask(source=str(src), scan="room", out_dir=str(tmp_path / f"{scope}_{k}"),
                                           config=CnmConfig(plane_scope=scope)))["file"]
                   for k, src in enumerate((usual, other))]
        assert _decoded_hash(outputs[0]) == _decoded_hash(outputs[1])
        assert _depth_chunks(Path(outputs[1])) == _depth_chunks(usual)


def test_a_chunk_that_is_not_the_frames_depth_is_not_stored(tmp_path, sequence):
    """The writer stores a StoredChunk's bytes only when its values are the frame's depth as it stores it."""
    src = _input_shard(tmp_path / "in" / "room.h5", sequence)
    with open_shard(src) as shard:
        chunk = shard.depth_chunk(0)
        f = sequence.frames[1]
        depth = depth_to_metres(chunk.values)
        assert chunk.layout == chunk_layout(h5py.File(src, "r")["depth"])
        out = tmp_path / "out.h5"
        with ShardWriter(out, scan="out", dataset="synthetic", width=W, height=H) as wr:
            wr.add(ShardFrame(frame_id=0, depth=depth, K=sequence.K, cam_to_world=f.cam_to_world,
                              color_jpeg=encode_jpeg(f.color), stored_depth=chunk))  # the same depth: copied
            wr.add(ShardFrame(frame_id=1, depth=f.depth, K=sequence.K, cam_to_world=f.cam_to_world,
                              color_jpeg=encode_jpeg(f.color), stored_depth=chunk))  # another frame's: ignored
    assert _depth_chunks(out)[0] == _depth_chunks(src)[0]
    assert _depth_chunks(out)[1] == _depth_chunks(src)[1]  # compressed here, to what the input's writer made of it
    with open_shard(out) as b:
        np.testing.assert_array_equal(b.read(1, fields=["depth"])["depth"], depth_to_metres(
            open_shard(src).depth_chunk(1).values))


def test_stored_chunk_checks(tmp_path, sequence):
    f = sequence.frames[0]
    with pytest.raises(InputError, match="stored_depth: expected a StoredChunk or None, got bytes"):
        ShardFrame(frame_id=0, depth=f.depth, K=sequence.K, cam_to_world=f.cam_to_world,
                   color_jpeg=encode_jpeg(f.color), stored_depth=b"\x00")  # type: ignore[arg-type]
    small = StoredChunk(layout=(), filter_mask=0, data=b"", values=np.zeros((4, 5), np.uint16))
    with pytest.raises(InputError, match=r"stored_depth: expected shape \(H=120, W=160\), got \(4, 5\)"):
        ShardFrame(frame_id=0, depth=f.depth, K=sequence.K, cam_to_world=f.cam_to_world,
                   color_jpeg=encode_jpeg(f.color), stored_depth=small)
    with pytest.raises(InputError, match=r"StoredChunk: expected bytes and an \(H, W\) uint16 array"):
        StoredChunk(layout=(), filter_mask=0, data=b"", values=np.zeros((4, 5), np.float32))


def test_corrupt_depth_chunk_is_a_shard_error_naming_the_file(tmp_path, sequence):
    src = _input_shard(tmp_path / "in" / "room.h5", sequence)
    with h5py.File(src, "r") as f:
        info = f["depth"].id.get_chunk_info(1)
    with open(src, "r+b") as fh:  # the middle of frame 1's compressed depth overwritten
        fh.seek(info.byte_offset + info.size // 2)
        fh.write(b"\xff" * 64)
    with open_shard(src) as shard:
        shard.depth_chunk(0)  # the other frames still read
        with pytest.raises(ShardError, match=r"room\.h5: frame 1: cannot read the depth chunk"):
            shard.depth_chunk(1)
        with pytest.raises(InputError, match="frame position must be an int in"):
            shard.depth_chunk(4)
    with pytest.raises(ShardError, match=r"room\.h5"):
        build_cnm_shard(CnmTask(source=str(src), scan="room", out_dir=str(tmp_path / "out")))
    assert not (tmp_path / "out" / "room.h5").exists()


@pytest.mark.parametrize("budget", [0, 1, None])  # none in memory; the first frame only; all (the default)
def test_second_pass_memory_gives_the_same_shard(tmp_path, sequence, monkeypatch, budget):
    """Scan scope: frames held in memory for the second pass or read back from the file, the shard is the same
    (hashes of a build with every frame read back from the file, the former way)."""
    src = _input_shard(tmp_path / "in" / "room.h5", sequence)
    default = writer_module.SECOND_PASS_MEMORY
    monkeypatch.setattr(writer_module, "SECOND_PASS_MEMORY", 0)
    reference = _decoded_hash(build_cnm_shard(CnmTask(source=str(src), scan="room", out_dir=str(tmp_path / "ref")))
                              ["file"])
    # room for no frame; for one (its stored depth, codes, planes and a few hundred bytes of tables); the default
    room, expected = {0: (0, [False] * 4), 1: (H * W * (2 + 4 + 2) + 4096, [True, False, False, False]),
                      None: (default, [True] * 4)}[budget]
    monkeypatch.setattr(writer_module, "SECOND_PASS_MEMORY", room)
    held = []
    original = ShardWriter.read_back

    def spy(self, i):
        held.append(i in self._first.held)
        return original(self, i)

    monkeypatch.setattr(ShardWriter, "read_back", spy)
    record = build_cnm_shard(CnmTask(source=str(src), scan="room", out_dir=str(tmp_path / "new")))
    assert record["plane_fallback_frames"] == 1
    assert held == expected
    assert _decoded_hash(record["file"]) == reference
    assert sorted(p.name for p in (tmp_path / "new").iterdir()) == ["room.h5"]  # no scratch file left


def test_read_back_is_the_first_pass_also_after_a_rewrite(tmp_path):
    first, second = np.ones((8, 8), np.uint16), np.full((8, 8), 2, np.uint16)
    normal = np.dstack([np.zeros((8, 8, 2)), -np.ones((8, 8))])
    normal[0, 0] = 0  # one pixel without a normal
    for budget in (0, 1 << 20):
        with ShardWriter(tmp_path / f"s{budget}.h5", scan="s", dataset="synthetic", width=8, height=8,
                         with_cnm=True, plane_scope="scan", second_pass_memory=budget) as w:
            w.add_frame(frame_id=0, depth=np.full((8, 8), 1.5), K=np.array([[4.0, 0, 4], [0, 4, 4], [0, 0, 1]]),
                        cam_to_world=np.eye(4), color=np.zeros((8, 8, 3), np.uint8), normal=normal, plane=first,
                        plane_params=np.array([[0, 0, -1.0, -1.5]]), plane_normals=np.zeros((1, 3)))
            for rewrite in (False, True):
                back = w.read_back(0)
                assert back["plane"].dtype == np.int32 and back["plane"].max() == 1
                assert back["valid"].dtype == bool and back["valid"].sum() == 63 and not back["valid"][0, 0]
                np.testing.assert_array_equal(back["depth"], np.full((8, 8), 1.5, np.float32))
                np.testing.assert_array_equal(back["plane_params"], [[0, 0, -1.0, -1.5]])
                np.testing.assert_allclose(back["normal"][1:, 1:], np.broadcast_to([0, 0, -1.0], (7, 7, 3)))
                if not rewrite:
                    w.rewrite_planes(0, plane=second, plane_params=np.zeros((2, 4)),
                                     plane_normals=np.tile([0, 0, -1.0], (2, 1)), stats={})
            w.set_plane_table(np.array([[0, 0, 1.0, 0], [0, 0, 1.0, 1]]), np.ones(2), [np.array([0])] * 2)
        with open_shard(tmp_path / f"s{budget}.h5") as shard:
            assert shard.read(0, fields=["plane"])["plane"].max() == 2
    with pytest.raises(InputError, match="second_pass_memory: expected an integer >= 0"):
        ShardWriter(tmp_path / "x.h5", scan="x", dataset="synthetic", width=8, height=8, second_pass_memory=-1)


@pytest.mark.skipif(not compress.FAST_DEFLATE, reason="the deflate package (libdeflate) is not installed")
@pytest.mark.parametrize("scope", ["scan", "frame"])
def test_libdeflate_chunks_give_the_same_shard_as_hdf5s_filter(tmp_path, sequence, monkeypatch, scope):
    src = _input_shard(tmp_path / "in" / "room.h5", sequence)
    hashes, sizes = [], []
    for fast in (False, True):
        monkeypatch.setattr(compress, "FAST_DEFLATE", fast)
        record = build_cnm_shard(CnmTask(source=str(src), scan="room", out_dir=str(tmp_path / f"out{fast}"),
                                         config=CnmConfig(plane_scope=scope)))
        hashes.append(_decoded_hash(record["file"]))
        sizes.append(Path(record["file"]).stat().st_size)
    assert hashes[0] == hashes[1]
    assert abs(sizes[1] - sizes[0]) < 0.02 * sizes[0]  # the same size but for a few per cent


def test_a_writer_that_cannot_be_set_up_leaves_nothing(tmp_path, monkeypatch):
    """A failure while the new shard's layout is written (here the scan scope's scratch file, e.g. on a full disk)
    raises and leaves no temporary file behind."""
    def no_space(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(writer_module, "FirstPass", no_space)
    with pytest.raises(OSError, match="No space left"):
        ShardWriter(tmp_path / "room.h5", scan="room", dataset="synthetic", width=W, height=H, with_cnm=True,
                    plane_scope="scan")
    assert list(tmp_path.iterdir()) == []
