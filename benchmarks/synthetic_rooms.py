"""Synthetic training data of many rooms, prepared by the pipeline's own jobs and cached between runs.

Each room is one ``cnmprep.synth`` sequence (its seed picks layout, textures, trajectory and noise) written in
the 7-Scenes layout, converted to a shard (:func:`cnmprep.convert.convert_scan`) and given its CNM
(:func:`cnmprep.cnm.build_cnm_shard`). Windows: 3 views, interval ``interval`` frames, middle reference
(sources ``[ref + interval, ref - interval]``). A room whose CNM shard was built with the same settings is
reused (``rooms.json`` in the data folder records each finished room's settings).
"""

from __future__ import annotations

import json
from pathlib import Path

from cnmprep.errors import InputError
from cnmprep.files import atomic_write_text

STAMP_NAME = "rooms.json"


def room_scan(seed: int) -> str:
    """Scan name of the room of ``seed`` (7-Scenes style ``<scene>_seq-<nn>``)."""
    return f"room{seed}_seq-01"


def prepare_rooms(root: str | Path, splits: dict[str, tuple[int, ...]], *, frames: int, size: tuple[int, int],
                  interval: int = 10) -> dict[str, Path]:
    """Rooms -> shards -> CNM shards -> one windows file per split; cached rooms are reused.

    Args:
        root: data folder (``raw/``, ``shards/``, ``cnm/``, ``<split>.jsonl``, ``rooms.json``).
        splits: split name -> room seeds (e.g. ``{"train": (100, 101), "val": (200,)}``); a seed may appear in
            one split only.
        frames: frames per room (> 2 * interval).
        size: (width, height) of the synthetic depth/colour images and of the shards, pixels.
        interval: frames between the reference and each source.
    Returns:
        split name -> windows file path (JSON Lines, shard paths relative to ``root``).
    """
    from cnmprep.cnm import CnmConfig, CnmTask, build_cnm_shard
    from cnmprep.convert import ConvertConfig, ScanTask, convert_scan
    from cnmprep.synth import SynthConfig, generate_sequence, write_layout

    if frames <= 2 * interval or interval < 1:
        raise InputError(f"prepare_rooms: need frames > 2 * interval >= 2, got frames {frames}, interval {interval}")
    seeds = [s for group in splits.values() for s in group]
    if len(seeds) != len(set(seeds)):
        raise InputError(f"prepare_rooms: a seed appears in more than one split: {splits}")
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    stamp_path = root / STAMP_NAME
    done: dict[str, dict] = json.loads(stamp_path.read_text()) if stamp_path.is_file() else {}
    files: dict[str, Path] = {}
    for split, split_seeds in splits.items():
        lines = []
        for seed in split_seeds:
            scan = room_scan(seed)
            settings = {"seed": seed, "frames": frames, "size": list(size)}
            if done.get(scan) != settings or not (root / "cnm" / f"{scan}.h5").is_file():
                for stale in (root / "shards" / f"{scan}.h5", root / "cnm" / f"{scan}.h5"):
                    stale.unlink(missing_ok=True)  # built with other settings, or torn by a kill
                seq = generate_sequence(SynthConfig(seed=seed, num_frames=frames, width=size[0], height=size[1]))
                scan_dir = write_layout(seq, root / "raw", layout="7scenes", scan_name=scan)
                for job, task in (
                        (convert_scan, ScanTask(source=str(scan_dir), dataset="7scenes", scan=scan,
                                                out_dir=str(root / "shards"), config=ConvertConfig())),
                        (build_cnm_shard, CnmTask(source=str(root / "shards" / f"{scan}.h5"), scan=scan,
                                                  out_dir=str(root / "cnm"), config=CnmConfig()))):
                    result = job(task)
                    if result["status"] != "ok":
                        raise RuntimeError(f"{job.__name__} failed on {scan}: {result}")
                done[scan] = settings
                atomic_write_text(stamp_path, json.dumps(done, indent=1))
            for ref in range(interval, frames - interval):
                lines.append(json.dumps({"scan": scan, "shard": f"cnm/{scan}.h5", "ref": ref,
                                         "sources": [ref + interval, ref - interval], "split": split}))
        files[split] = root / f"{split}.jsonl"
        atomic_write_text(files[split], "\n".join(lines) + "\n")
    return files
