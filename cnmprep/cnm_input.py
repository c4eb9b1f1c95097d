"""The frames a ``build-cnm`` job reads: an input shard's (its depth chunks as stored, so that the output copies
their compressed bytes) or a raw scan's, converted on the way as ``cnmprep convert`` does."""

from __future__ import annotations

from typing import Any

from cnmprep.convert import ScanTask, open_reader, prepare_frames
from cnmprep.convert import expected_frames as convert_expected_frames
from cnmprep.formats.reader import open_shard
from cnmprep.formats.record import ShardFrame
from cnmprep.formats.schema import depth_to_metres

__all__ = ["expected_frames", "frames_of"]


def frames_of(task: Any) -> tuple[dict[str, Any], Any]:
    """(writer settings, iterator of the frames' ShardFrame records, without the CNM fields) of a
    :class:`~cnmprep.cnm.CnmTask`."""
    if task.convert_config is None:
        shard = open_shard(task.source)
        header = {"dataset": shard.dataset, "config": shard.config, "color_encoding": shard.color_encoding,
                  "width": shard.width, "height": shard.height}

        def frames():
            try:
                for i in range(len(shard)):
                    # depth as stored, so that the output copies its compressed bytes (the same depth)
                    stored = shard.depth_chunk(i)  # None: a layout whose chunks are not one frame's
                    fields = ([] if shard.color_encoding == "jpeg" else ["color"]) + ([] if stored else ["depth"])
                    fr = shard.read(i, fields=fields)
                    colour = ({"color_jpeg": shard.color_jpeg(i)} if shard.color_encoding == "jpeg"
                              else {"color": fr["color"], "color_png": shard.color_bytes(i)}
                              if shard.color_encoding == "png" else {"color": fr["color"]})  # bytes copied
                    depth = fr["depth"] if stored is None else depth_to_metres(stored.values, shard.depth_scale)
                    yield ShardFrame(frame_id=fr["frame_id"], depth=depth, K=fr["K"], cam_to_world=fr["pose"],
                                     timestamp=fr["timestamp"], stored_depth=stored, **colour)
            finally:
                shard.close()

        return header, frames()
    reader = open_reader(ScanTask(source=task.source, dataset=task.dataset, scan=task.scan, out_dir=task.out_dir,
                                  config=task.convert_config))
    header = {"dataset": task.dataset or reader.dataset, "config": task.convert_config.to_dict(),
              "color_encoding": task.convert_config.color_encoding}
    return header, prepare_frames(reader, task.convert_config)


def expected_frames(task: Any) -> int:
    """Frames ``build_cnm_shard(task)`` will write (the progress total): the input shard's, or the raw scan's
    every ``convert_config.every``-th (``task``: a :class:`~cnmprep.cnm.CnmTask`)."""
    if task.convert_config is None:
        with open_shard(task.source) as shard:
            return len(shard)
    return convert_expected_frames(ScanTask(source=task.source, dataset=task.dataset, scan=task.scan,
                                            out_dir=task.out_dir, config=task.convert_config))
