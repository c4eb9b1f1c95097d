"""``build-cnm`` on real video: frame scope, scan scope and scan scope with keyframes, side by side.

Input: the 50 real 7-Scenes RedKitchen frames of ``../shared/data`` (consecutive frames 150-199 at 30 frames/s:
the camera moves about 5 mm and 1.4 deg a frame, as ScanNet's does), converted at native 640x480. Each variant
is the whole job (:func:`cnmprep.cnm.build_cnm_shard`) in-process on one core; measured: CPU seconds per frame
(and the ratio to frame scope), the planar coverage of the planes stored (``/stats/planar_coverage``: share of
the pixels with a local normal that carry a plane id), the scan planes, in how many frames the 5 dominant planes
(most pixels) carry their id, and the angle between the two largest of them that are within 20 deg of
perpendicular (walls and floor, or cabinet faces). There is no ground truth for these frames: the synthetic
measures are ``bench_scan_planes``.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks import one_core

REAL_SEVENSCENES = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "7scenes" / "redkitchen" / "seq-01"
VARIANTS = (("frame scope", {"plane_scope": "frame"}),
            ("scan scope (default)", {"plane_scope": "scan"}),
            ("scan scope, keyframes 2 cm / 2 deg", {"plane_scope": "scan", "keyframe_m": 0.02, "keyframe_deg": 2.0}),
            ("scan scope, keyframes 5 cm / 5 deg", {"plane_scope": "scan", "keyframe_m": 0.05, "keyframe_deg": 5.0}))


def measure(source: Path, out_dir: Path, **config) -> dict:
    """One build-cnm job on the converted shard ``source``: its CPU seconds per frame and plane figures."""
    from cnmprep.cnm import CnmConfig, CnmTask, build_cnm_shard
    from cnmprep.formats.reader import open_shard

    start = time.process_time()
    record = build_cnm_shard(CnmTask(source=str(source), scan=source.stem, out_dir=str(out_dir),
                                     config=CnmConfig(**config)))
    cpu = time.process_time() - start
    with open_shard(record["file"]) as shard:
        n = len(shard)
        labels = [shard.read(i, fields=["plane"])["plane"] for i in range(n)]
        coverage = float(np.mean(shard.stats["planar_coverage"]))
        planes = None if shard.planes is None else np.asarray(shard.planes)
    out = {"cpu_per_frame": cpu / n, "coverage": coverage, "frames": n,
           "all_pixels": float(np.mean([(p > 0).mean() for p in labels]))}
    if planes is not None:
        counts = sum(np.bincount(p.ravel(), minlength=len(planes) + 1) for p in labels)
        dominant = np.argsort(-counts[1:], kind="stable")[:5] + 1
        out["planes"] = record["scan_planes"]
        out["dominant_frames"] = [sum(int((p == k).any()) for p in labels) for k in dominant]
        normals = planes[dominant - 1, :3]
        pairs = [(a, b) for a in range(len(dominant)) for b in range(a + 1, len(dominant))]
        angles = [float(np.degrees(np.arccos(np.clip(abs(normals[a] @ normals[b]), 0, 1)))) for a, b in pairs]
        out["perpendicular_deg"] = next((x for x in angles if abs(x - 90) < 20), float("nan"))
    return out


def run(quick: bool = False) -> str:
    if not REAL_SEVENSCENES.is_dir():
        return ("## build-cnm on real video\n\nskipped: the real 7-Scenes frames (../shared/data/7scenes/redkitchen/"
                "seq-01) are not here")
    from cnmprep.convert import ConvertConfig, ScanTask, convert_scan

    with one_core(), tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        record = convert_scan(ScanTask(source=str(REAL_SEVENSCENES), dataset="7scenes", scan="redkitchen_seq-01",
                                       out_dir=str(tmp / "plain"), config=ConvertConfig()))
        if record.get("status") != "ok":
            raise RuntimeError(f"convert failed: {record}")
        source = Path(record["file"])
        variants = VARIANTS[:2] if quick else VARIANTS
        results = {name: measure(source, tmp / f"out{k}", **config) for k, (name, config) in enumerate(variants)}
    frame = results["frame scope"]["cpu_per_frame"]
    n = results["frame scope"]["frames"]
    rows = [f"## build-cnm on real video (7-Scenes RedKitchen, {n} consecutive frames at 640x480, 1 core)", "",
            "| variant | CPU s per frame | vs frame scope | planar coverage (stat) | planar share of all pixels "
            "| scan planes | frames in which the 5 dominant planes carry their id | perpendicular pair (deg) |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, r in results.items():
        scan = ("| - | - | - |" if "planes" not in r else
                f"| {r['planes']} | {'/'.join(map(str, r['dominant_frames']))} | {r['perpendicular_deg']:.2f} |")
        rows.append(f"| {name} | {r['cpu_per_frame']:.3f} | {r['cpu_per_frame'] / frame:.2f}x | {r['coverage']:.3f} "
                    f"| {r['all_pixels']:.3f} {scan}")
    return "\n".join(rows)


if __name__ == "__main__":
    import sys

    print(run(quick="--quick" in sys.argv))
