"""How a shard stores colour: the encodings (JPEG or PNG bytes, raw arrays) and the bytes of one frame."""

from __future__ import annotations

from typing import cast

import numpy as np

from cnmprep.datasets.imageio import decode_jpeg, encode_jpeg, encode_png, jpeg_size, png_size
from cnmprep.errors import InputError

__all__ = ["COLOR_ENCODINGS", "ENCODED_COLOR", "LOSSLESS_DEFAULT", "WRITER_ENCODINGS", "encode_color"]

COLOR_ENCODINGS = ("jpeg", "png", "raw")
#: ``color_encoding="auto"`` of a writer: the first frame decides. Frames whose source colour is JPEG are
#: stored as JPEG (the source's bytes untouched when they come as ``color_jpeg``); frames of a lossless source
#: (PNG, raw) are stored losslessly with this encoding (chosen by measurement: README, "Colour storage").
LOSSLESS_DEFAULT = "png"
WRITER_ENCODINGS = (*COLOR_ENCODINGS, "auto")
ENCODED_COLOR = ("jpeg", "png")  # stored as one vlen uint8 blob per frame


def encode_color(encoding: str, width: int, height: int, *, color: np.ndarray | None, color_jpeg: bytes | None,
                 color_png: bytes | None, jpeg_quality: int) -> bytes | np.ndarray:
    """What a shard of colour encoding ``encoding`` ("jpeg", "png" or "raw") stores for one frame: JPEG or PNG
    bytes, or the (height, width, 3) uint8 RGB array. ``color_jpeg`` / ``color_png`` (the source's bytes) are
    stored untouched when the encoding matches; for another encoding, or without them, ``color`` ((H, W, 3)
    uint8 RGB, or the decoding of ``color_jpeg``) is encoded. Raises InputError naming the input whose size
    (from its header, or its shape) is not ``width`` x ``height``."""
    w, h = width, height
    data: bytes | np.ndarray
    if encoding == "jpeg":
        if color_jpeg is not None:
            size = jpeg_size(color_jpeg)
            if size != (w, h):
                raise InputError(f"color_jpeg: expected a {w}x{h} JPEG, got "
                                 + ("no JPEG header" if size is None else f"{size[0]}x{size[1]}"))
        data = color_jpeg if color_jpeg is not None else encode_jpeg(cast(np.ndarray, color), jpeg_quality)
    elif encoding == "png" and color_png is not None:
        size = png_size(color_png)
        if size != (w, h):
            raise InputError(f"color_png: expected a {w}x{h} PNG, got "
                             + ("no PNG header" if size is None else f"{size[0]}x{size[1]}"))
        data = color_png  # the source's PNG bytes, untouched
    elif encoding == "png":
        rgb = color if color is not None else decode_jpeg(cast(bytes, color_jpeg))
        if rgb.shape != (h, w, 3):
            raise InputError(f"color_jpeg: decodes to shape {rgb.shape}, expected {(h, w, 3)}")
        data = encode_png(np.ascontiguousarray(rgb))
    else:
        rgb = color if color is not None else decode_jpeg(cast(bytes, color_jpeg))
        if rgb.shape != (h, w, 3):
            raise InputError(f"color_jpeg: decodes to shape {rgb.shape}, expected {(h, w, 3)}")
        data = rgb
    return data
