"""Bytes per frame of a CNM shard, per dataset in the file, against the plain converted shard of the same scan
and against the previous layout (format version 1), and the error of the decoded normals.

Scans: the real 7-Scenes RedKitchen frames of ``../shared/data`` (when present) and a synthetic 640x480 room
with Kinect-like noise (``cnmprep.synth``), each at native size and at 256x192. For each: ``convert`` (the plain
shard), then ``build-cnm`` on it (default settings) through the pipeline's own jobs. Measured per frame: the
stored (compressed) bytes of every HDF5 dataset (``get_storage_size``), the whole file, and the same frames'
fields in the version-1 layout (float16 ``normal`` and ``cnm``, int32 ``plane``, same compression), written
here side by side. Decoded error: the angle between the normals read back and the float32 normals computed
from the stored depth, over the valid pixels (local normals) and over all pixels (CNM).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import h5py
import numpy as np

REAL_SEVENSCENES = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "7scenes" / "redkitchen" / "seq-01"
_V1_COMPRESSION = {"compression": "gzip", "compression_opts": 1, "shuffle": True}


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a, b = a.astype(np.float64), b.astype(np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


def _storage(path: Path) -> dict[str, int]:
    out = {}
    with h5py.File(path, "r") as f:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                out[name] = obj.id.get_storage_size()
        f.visititems(visit)
    out["file"] = path.stat().st_size
    return out


def _measure(label: str, source: Path, dataset: str, size: tuple[int, int] | None, tmp: Path,
             max_frames: int, every: int, normal_gt: list[np.ndarray] | None = None) -> dict:
    from cnmprep.cnm import CnmConfig, CnmTask, build_cnm_shard, compute_frame_cnm
    from cnmprep.convert import ConvertConfig, ScanTask, convert_scan
    from cnmprep.formats.reader import open_shard
    from cnmprep.formats.schema import DEPTH_SCALE, cnm_from_planes, quantize_depth

    work = tmp / label.replace(" ", "_").replace("/", "_")
    scan = "scan"
    record = convert_scan(ScanTask(source=str(source), dataset=dataset, scan=scan, out_dir=str(work / "plain"),
                                   # JPEG colour, as ScanNet's (resampled) colour is stored, so the
                                   # figures compare the CNM fields; lossless colour: README, "Colour storage"
                                   config=ConvertConfig(size=size, every=every, color_encoding="jpeg")))
    if record["status"] != "ok":
        raise RuntimeError(f"convert failed: {record}")
    plain = work / "plain" / f"{scan}.h5"
    record = build_cnm_shard(CnmTask(source=str(plain), scan=scan, out_dir=str(work / "cnm"), config=CnmConfig()))
    if record["status"] != "ok":
        raise RuntimeError(f"build-cnm failed: {record}")
    cnm_path = work / "cnm" / f"{scan}.h5"
    n = record["frames"]
    with open_shard(cnm_path) as out:
        bits = out.normal_bits
    # the version-1 layout of the same fields, and the decoded error against float32 recomputation
    errors_normal, errors_cnm = [], []
    gt_errors: dict[str, list[np.ndarray]] = {"float32": [], "stored": []}  # against the synthetic GT normals
    v1_path = work / "v1.h5"
    with open_shard(plain) as src, open_shard(cnm_path) as out, h5py.File(v1_path, "w") as v1:
        h, w = src.height, src.width
        ds = {name: v1.create_dataset(name, (n, h, w, 3), dtype=np.float16, chunks=(1, h, w, 3), **_V1_COMPRESSION)
              for name in ("normal", "cnm")}
        ds["plane"] = v1.create_dataset("plane", (n, h, w), dtype=np.int32, chunks=(1, h, w), **_V1_COMPRESSION)
        for i in range(n):
            # the depth exactly as build-cnm computes from it (cnmprep.cnm.build_cnm_shard)
            depth = quantize_depth(src.read(i, fields=["depth"])["depth"]).astype(np.float32) * np.float32(DEPTH_SCALE)
            ref = compute_frame_cnm(depth, src.K[i], CnmConfig(), int(src.frame_ids[i]))
            ds["normal"][i] = ref["normal"].astype(np.float16)
            ds["cnm"][i] = ref["cnm"].astype(np.float16)
            ds["plane"][i] = ref["plane"]
            if i < max_frames:
                got = out.read(i, fields=["normal", "cnm", "plane"])
                valid = ref["valid"]
                errors_normal.append(_angle_deg(got["normal"][valid], ref["normal"][valid]))
                # the CNM as stored (the plane ids and each plane's float32 normal, in either plane scope) over
                # the float32 local normals: what the decoded CNM must equal but for the normals' quantisation
                with h5py.File(cnm_path, "r") as raw:
                    table = raw["plane_normals"][i].reshape(-1, 3)
                exact = cnm_from_planes(ref["normal"], got["plane"], table)
                defined = np.linalg.norm(exact, axis=-1) > 0
                errors_cnm.append(_angle_deg(got["cnm"][defined], exact[defined]))
                if normal_gt is not None:
                    gt = normal_gt[i]
                    both = valid & (np.linalg.norm(gt, axis=-1) > 0)
                    gt_errors["float32"].append(_angle_deg(ref["normal"][both], gt[both]))
                    gt_errors["stored"].append(_angle_deg(got["normal"][both], gt[both]))
    plain_sizes, cnm_sizes, v1_sizes = _storage(plain), _storage(cnm_path), _storage(v1_path)
    v1_fields = sum(v1_sizes[k] for k in ("normal", "cnm", "plane"))
    v1_total = cnm_sizes["file"] - sum(cnm_sizes.get(k, 0) for k in ("normal", "plane", "plane_normals")) + v1_fields
    e_n, e_c = np.concatenate(errors_normal), np.concatenate(errors_cnm)
    return {"label": label, "frames": n, "plain": plain_sizes["file"] / n, "cnm": cnm_sizes["file"] / n,
            "v1": v1_total / n, "per_dataset": {k: v / n for k, v in cnm_sizes.items() if k != "file"},
            "v1_per_dataset": {k: v1_sizes[k] / n for k in ("normal", "cnm", "plane")},
            "err_normal": (float(e_n.max()), float(e_n.mean())), "err_cnm": (float(e_c.max()), float(e_c.mean())),
            "bits": bits,
            "gt_error": {k: (float(np.mean(np.concatenate(v))), float(np.median(np.concatenate(v))))
                         for k, v in gt_errors.items() if v}}


def run(quick: bool = False) -> str:
    import torch

    from cnmprep.synth import SynthConfig, generate_sequence, write_layout

    torch.set_num_threads(1)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        seq = generate_sequence(SynthConfig(seed=2, num_frames=4 if quick else 10, step_scale=3.0))
        synth_dir = write_layout(seq, tmp / "raw", layout="7scenes", scan_name="room_seq-01")
        scans = [("synthetic room", synth_dir)]
        if REAL_SEVENSCENES.is_dir():
            scans.insert(0, ("real 7-Scenes RedKitchen", REAL_SEVENSCENES))
        for name, path in scans:
            for size in (None, (256, 192)):
                label = f"{name}, {'native 640x480' if size is None else '256x192'}"
                gt = [f.normal_gt for f in seq.frames] if path == synth_dir and size is None else None
                results.append(_measure(label, path, "7scenes", size, tmp, 3 if quick else 10, 5 if quick else 1,
                                        normal_gt=gt))
    kib = 1024.0
    lines = ["## CNM shard storage (bytes per frame, compressed, as stored)", "",
             "| scan | frames | plain shard | CNM shard, version 1 (float16 normal + cnm, int32 plane) | "
             "CNM shard now | now / plain | v1 / plain |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in results:
        lines.append(f"| {r['label']} | {r['frames']} | {r['plain'] / kib:.0f} KiB | {r['v1'] / kib:.0f} KiB | "
                     f"{r['cnm'] / kib:.0f} KiB | {r['cnm'] / r['plain']:.2f}x | {r['v1'] / r['plain']:.2f}x |")
    lines += ["", f"| scan | depth | colour JPEG + metadata | normal now (octahedral 2x{results[0]['bits']} bit) "
              "| plane ids now (scan scope: uint16) + tables | v1 normal | v1 cnm | v1 plane "
              "| decoded normal error max / mean (deg) | decoded CNM error max / mean |",
              "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- | --- |"]
    for r in results:
        d, v = r["per_dataset"], r["v1_per_dataset"]
        tables = d.get("plane", 0) + d.get("plane_params", 0) + d.get("plane_normals", 0)
        other = r["cnm"] - sum(d.values())  # vlen colour bytes live in the file's heap, not in a dataset chunk
        lines.append(f"| {r['label']} | {d['depth'] / kib:.0f} KiB | {other / kib:.0f} KiB | "
                     f"{d['normal'] / kib:.0f} KiB | {tables / kib:.1f} KiB | {v['normal'] / kib:.0f} KiB | "
                     f"{v['cnm'] / kib:.0f} KiB | {v['plane'] / kib:.1f} KiB | "
                     f"{r['err_normal'][0]:.3f} / {r['err_normal'][1]:.4f} | "
                     f"{r['err_cnm'][0]:.3f} / {r['err_cnm'][1]:.4f} |")
    lines += ["", "The CNM is not stored: it is derived on read from the plane ids and each plane's normal. "
              "Errors are against the float32 normals recomputed from the stored depth (CNM: the stored plane ids "
              "and plane normals over those float32 normals; shards in the default plane scope, scan)."]
    for r in results:
        if r["gt_error"]:
            f32, st = r["gt_error"]["float32"], r["gt_error"]["stored"]
            lines += ["", f"Quantisation against the normals' own error ({r['label']}, angle to the exact "
                      f"synthetic normals, mean / median): float32 {f32[0]:.3f} / {f32[1]:.3f} deg, "
                      f"stored {st[0]:.3f} / {st[1]:.3f} deg."]
    return "\n".join(lines)


if __name__ == "__main__":
    import sys

    print(run(quick="--quick" in sys.argv))
