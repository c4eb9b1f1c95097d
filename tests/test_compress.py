"""Chunks written through libdeflate (cnmprep/formats/compress.py): HDF5 reads back exactly what was written, the
byte order of the shuffle is HDF5's, other filter pipelines go through h5py, corrupt chunks are errors naming the
file. Tests that need the ``deflate`` package skip without it."""

from __future__ import annotations

import tracemalloc
import zlib

import h5py
import numpy as np
import pytest

from cnmprep.errors import InputError, ShardError
from cnmprep.formats import compress
from cnmprep.formats.compress import shuffle_bytes, write_frame
from cnmprep.formats.reader import open_shard
from cnmprep.formats.writer import ShardWriter
from cnmprep.geometry.octahedral import decode_normals, encode_normals

needs_libdeflate = pytest.mark.skipif(not compress.FAST_DEFLATE, reason="the deflate package (libdeflate) is not "
                                      "installed: write_frame uses HDF5's filter, tested by the other tests")


def _frames(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Octahedral codes of a smooth field with noise and holes, plane ids, and random uint16 (worst case)."""
    yy, xx = np.mgrid[0:48, 0:64]
    normals = np.dstack([np.sin(xx / 9.0), np.cos(yy / 7.0), -np.ones_like(xx, float)]) + rng.normal(0, 0.01,
                                                                                                     (48, 64, 3))
    normals[rng.random((48, 64)) < 0.1] = 0
    return {"codes": encode_normals(normals, 10), "ids": ((xx // 16) + 4 * (yy // 12)).astype(np.uint16),
            "ids8": ((xx // 16) + 4 * (yy // 12)).astype(np.uint8),
            "noise": rng.integers(0, 1 << 16, (48, 64, 2)).astype(np.uint16)}


def test_shuffle_bytes_is_hdf5s_shuffle(tmp_path):
    value = np.arange(3 * 5 * 2, dtype=np.uint16).reshape(3, 5, 2) * 257 + 1
    assert shuffle_bytes(np.array([0x0102, 0x0304], np.uint16)).tolist() == [2, 4, 1, 3]  # low bytes, then high
    with h5py.File(tmp_path / "s.h5", "w") as f:
        ds = f.create_dataset("x", (1, 3, 5, 2), dtype=np.uint16, chunks=(1, 3, 5, 2), compression="gzip",
                              compression_opts=6, shuffle=True)
        ds[0] = value
        mask, chunk = ds.id.read_direct_chunk((0, 0, 0, 0))
    assert mask == 0
    np.testing.assert_array_equal(np.frombuffer(zlib.decompress(chunk), np.uint8), shuffle_bytes(value))


@needs_libdeflate
@pytest.mark.parametrize("name", ["codes", "ids", "ids8", "noise"])
def test_fast_chunks_read_back_exactly_and_as_small(tmp_path, name):
    value = _frames(np.random.default_rng(7))[name]
    sizes = {}
    with h5py.File(tmp_path / "c.h5", "w") as f:
        for fast in (True, False):
            ds = f.create_dataset(f"x{fast}", (2,) + value.shape, dtype=value.dtype, chunks=(1,) + value.shape,
                                  compression="gzip", compression_opts=6, shuffle=True)
            write_frame(ds, 1, value, fast=fast)
            write_frame(ds, 0, value[::-1].copy(), fast=fast)
            sizes[fast] = ds.id.get_storage_size()
    with h5py.File(tmp_path / "c.h5", "r") as f:
        for fast in (True, False):
            np.testing.assert_array_equal(f[f"x{fast}"][1], value)
            np.testing.assert_array_equal(f[f"x{fast}"][0], value[::-1])
        if name != "noise":  # (incompressible: both store the bytes as they are)
            assert f["xTrue"].id.read_direct_chunk((1,) + (0,) * value.ndim)[1] != \
                f["xFalse"].id.read_direct_chunk((1,) + (0,) * value.ndim)[1]  # written by libdeflate indeed
    assert sizes[True] <= 1.1 * sizes[False] + 64


def test_other_filters_and_bad_frames(tmp_path):
    value = _frames(np.random.default_rng(1))["codes"]
    with h5py.File(tmp_path / "o.h5", "w") as f:
        lzf = f.create_dataset("lzf", (1,) + value.shape, dtype=np.uint16, chunks=(1,) + value.shape,
                               compression="lzf")
        gzip_only = f.create_dataset("gz", (1,) + value.shape, dtype=np.uint16, chunks=(1,) + value.shape,
                                     compression="gzip", compression_opts=4)
        for ds in (lzf, gzip_only):
            write_frame(ds, 0, value, fast=True)  # not shuffle + gzip: through h5py
            np.testing.assert_array_equal(ds[0], value)
        halves = f.create_dataset("halves", (1,) + value.shape, dtype=np.uint16, chunks=(1, 24, 64, 2),
                                  compression="gzip", shuffle=True)
        with pytest.raises(InputError, match="/halves: expected one frame per chunk"):
            write_frame(halves, 0, value)
        with pytest.raises(InputError, match=r"/gz: expected a frame of shape \(48, 64, 2\), got \(48, 64\)"):
            write_frame(gzip_only, 0, value[..., 0])


@pytest.mark.parametrize("scope", ["frame", "scan"])
def test_corrupt_normal_or_plane_chunk_is_a_shard_error_naming_the_file(tmp_path, scope):
    frames = _frames(np.random.default_rng(3))
    normal = decode_normals(frames["codes"], 10)  # noisy normals and plane ids: chunks of some size to corrupt
    plane = (frames["noise"][..., 0] % 3).astype(np.uint8)
    path = tmp_path / f"{scope}.h5"
    with ShardWriter(path, scan=scope, dataset="synthetic", width=64, height=48, with_cnm=True, plane_scope=scope,
                     cnm_config={"t": 1}) as w:
        for i in range(2):
            w.add_frame(frame_id=i, depth=np.full((48, 64), 2.0), K=np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]]),
                        cam_to_world=np.eye(4), color=np.zeros((48, 64, 3), np.uint8), normal=normal,
                        plane=plane, plane_params=np.tile([0, 0, -1.0, -2.0], (3, 1)),
                        plane_normals=np.zeros((3, 3)))
        if scope == "scan":
            w.set_plane_table(np.tile([0, 0, 1.0, -2.0], (3, 1)), np.ones(3), [np.array([0, 1])] * 3)
    with open_shard(path) as shard:
        np.testing.assert_array_equal(shard.read(1)["plane"], plane)
    for name in ("normal", "plane"):
        broken = tmp_path / f"{scope}_{name}.h5"
        broken.write_bytes(path.read_bytes())
        with h5py.File(broken, "r") as f:
            info = f[name].id.get_chunk_info(1)
        with open(broken, "r+b") as fh:
            assert info.size > 60
            fh.seek(info.byte_offset + info.size // 3)
            fh.write(bytes(range(7, 7 + 20)))  # inside the chunk
        with open_shard(broken) as shard:
            shard.read(0)  # the other frame still reads
            with pytest.raises(ShardError, match=rf"{scope}_{name}\.h5: frame 1: cannot read"):
                shard.read(1, fields=[name])


@pytest.mark.parametrize("libdeflate", [True, False])
def test_inflate_frame_decodes_as_hdf5_does(tmp_path, monkeypatch, libdeflate):
    if libdeflate and not compress.FAST_DEFLATE:
        pytest.skip("the deflate package (libdeflate) is not installed")
    if not libdeflate:
        monkeypatch.setattr(compress, "_libdeflate", None)  # zlib's inflate
    frames = _frames(np.random.default_rng(5))
    with h5py.File(tmp_path / "i.h5", "w") as f:
        for name, value in frames.items():
            ds = f.create_dataset(name, (1,) + value.shape, dtype=value.dtype, chunks=(1,) + value.shape,
                                  compression="gzip", compression_opts=1, shuffle=True)
            ds[0] = value
            mask, data = ds.id.read_direct_chunk((0,) * ds.ndim)
            np.testing.assert_array_equal(compress.inflate_frame(ds, data, mask), value)
            with pytest.raises(ValueError, match=rf"/{name}: the compressed chunk does not inflate"):
                compress.inflate_frame(ds, data[:2] + b"\x00" * 8 + data[10:], mask)
            assert compress.inflate_frame(ds, data, 1) is None  # a filter skipped: read through HDF5
            bomb = zlib.compress(b"\0" * (32 << 20))  # 32 MiB in 32 KB: refused before it is inflated
            tracemalloc.start()
            with pytest.raises(ValueError, match=rf"/{name}: the c"):
                compress.inflate_frame(ds, bomb, mask)
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
            assert peak < 4 * value.nbytes + (1 << 20), peak
            with pytest.raises(ValueError, match=rf"/{name}: the compressed chunk does not inflate"):
                compress.inflate_frame(ds, data[:-6], mask)  # truncated
        lzf = f.create_dataset("lzf", (1, 4, 4), dtype=np.uint16, chunks=(1, 4, 4), compression="lzf")
        lzf[0] = 7
        assert compress.inflate_frame(lzf, lzf.id.read_direct_chunk((0, 0, 0))[1], 0) is None
