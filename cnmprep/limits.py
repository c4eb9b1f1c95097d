"""Size limits of what the readers decode and the commands allocate, defined once (docs/reliability.md).

Each is checked before memory is allocated: image sizes from the file's header, ``--size`` when it is
parsed, a windows line from its length.
"""

from __future__ import annotations

__all__ = ["MAX_IMAGE_PIXELS", "MAX_IMAGE_SIDE", "MAX_MESH_BYTES", "MAX_MESH_COORDINATE_M", "MAX_SIZE_PIXELS",
           "MAX_SIZE_SIDE", "MAX_WINDOW_LINE_BYTES"]

MAX_IMAGE_SIDE = 16384
"""Largest width or height any reader decodes (pixels)."""
MAX_IMAGE_PIXELS = 50_000_000
"""Largest image (width x height) any reader decodes."""
MAX_SIZE_SIDE = 8192
"""Largest width or height ``--size`` (a shard's or the network's frame size) accepts (pixels)."""
MAX_SIZE_PIXELS = 8192 * 8192 // 2
"""Largest width x height ``--size`` accepts (33.5 M pixels: about 0.5 GB of colour, depth and normals per
frame)."""
MAX_WINDOW_LINE_BYTES = 1 << 20
"""Longest accepted line of a windows file (bytes); a window's line is about 150."""
MAX_MESH_BYTES = 1 << 31
"""Largest mesh file ``build-cnm --mesh`` reads (2 GiB; ScanNet's ``_vh_clean_2.ply`` are a few MB, its full
``_vh_clean.ply`` up to a few hundred)."""
MAX_MESH_COORDINATE_M = 1e4
"""Largest distance from the world origin of a mesh vertex ``build-cnm --mesh`` accepts (metres): a scan's mesh
spans metres to a few hundred; a vertex 10 km out is a corrupt or foreign file (it would also overflow the
voxel codes of the plane segmentation)."""
