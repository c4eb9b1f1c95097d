"""Verifying a shard: every problem of its format, lengths, shapes, checksum and (deep) decoded values."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from cnmprep.errors import InputError, ShardError
from cnmprep.files import file_sha256
from cnmprep.formats.color import ENCODED_COLOR
from cnmprep.formats.reader import open_shard, shard_value_problems
from cnmprep.formats.record import plane_rows
from cnmprep.formats.schema import shard_translation_bound

__all__ = ["verify_shard"]


def verify_shard(path: str | Path, expected_sha256: str | None = None, deep: bool = True) -> list[str]:
    """Problems found in a shard ([] if none): format, completeness, consistent lengths and shapes,
    checksum against ``expected_sha256``, and (``deep``) that every colour image decodes and every
    normal is unit or zero."""
    path = Path(path)
    try:
        shard = open_shard(path, check_values=False)
    except ShardError as exc:
        return [str(exc)]
    problems: list[str] = [f"{path}: {p}" for p in shard_value_problems(shard, shard_translation_bound(shard.config))]
    n, h, w = len(shard), shard.height, shard.width
    with h5py.File(path, "r") as f:
        if int(f.attrs.get("num_frames", -1)) != n:
            problems.append(f"{path}: num_frames attribute {f.attrs.get('num_frames')} != {n} frames")
        expect = {"depth": (n, h, w), "K": (n, 3, 3), "cam_to_world": (n, 4, 4), "pose_valid": (n,),
                  "timestamp": (n,), "color": (n,) if shard.color_encoding in ENCODED_COLOR else (n, h, w, 3)}
        if shard.has_cnm and shard.format_version == 1:
            expect |= {"normal": (n, h, w, 3), "cnm": (n, h, w, 3), "plane": (n, h, w), "plane_params": (n,)}
        elif shard.has_cnm:
            expect |= {"normal": (n, h, w, 2), "plane": (n, h, w), "plane_params": (n,), "plane_normals": (n,)}
        for name, shape in expect.items():
            if name not in f:
                problems.append(f"{path}: dataset /{name} missing")
            elif f[name].shape != shape:
                problems.append(f"{path}: /{name} has shape {f[name].shape}, expected {shape}")
        for k, v in shard.stats.items():
            if v.shape != (n,):
                problems.append(f"{path}: /stats/{k} has shape {v.shape}, expected ({n},)")
        bad_valid = shard.pose_valid != np.all(np.isfinite(shard.cam_to_world), axis=(1, 2))
        if bad_valid.any():
            problems.append(f"{path}: pose_valid disagrees with the poses at {int(bad_valid.sum())} frames")
    if deep and not problems:
        for i in range(n):
            try:
                fr = shard.read(i)
            except Exception as exc:  # noqa: BLE001 - any failure to read is a verification problem
                problems.append(f"{path}: frame {i} unreadable: {exc}")
                break
            if fr["color"].shape != (h, w, 3):
                problems.append(f"{path}: frame {i} colour decodes to {fr['color'].shape}, expected {(h, w, 3)}")
                break
            if shard.planes is not None and int(fr["plane"].max(initial=0)) > len(shard.planes):
                problems.append(f"{path}: frame {i} has plane id {int(fr['plane'].max())}, the plane table has "
                                f"{len(shard.planes)} rows")
                break
            if shard.has_cnm:
                try:
                    # the parameters against the ids (the CNM's plane normals are checked below)
                    plane_rows(fr["plane"], fr["plane_params"], np.zeros((int(fr["plane"].max(initial=0)), 3)))
                except InputError as exc:
                    problems.append(f"{path}: frame {i}: {exc}")
                    break
                non_unit = [name for name in ("normal", "cnm")
                            if np.any(np.abs((norm := np.linalg.norm(fr[name], axis=-1))[norm > 1e-3] - 1) > 1e-2)]
                if non_unit:
                    problems.append(f"{path}: frame {i} /{non_unit[0]} has non-unit normals")
                    break
    shard.close()
    if expected_sha256 is not None and not problems:
        actual = file_sha256(path)
        if actual != expected_sha256:
            problems.append(f"{path}: sha256 {actual[:12]}... does not match the manifest's {expected_sha256[:12]}...")
    return problems

