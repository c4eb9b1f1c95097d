"""Triangle mesh files of scans (ScanNet's ``<scan>_vh_clean_2.ply``): reading with the checks a user's file needs,
and writing (the synthetic scenes' exact meshes)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import open3d

from cnmprep.errors import DatasetError, InputError, check_array
from cnmprep.limits import MAX_MESH_BYTES, MAX_MESH_COORDINATE_M

o3d: Any = open3d  # open3d's generated stubs reject its own documented calls (str paths)

MESH_SUFFIX = "_vh_clean_2.ply"
"""ScanNet's name of a scan's cleaned mesh: ``<scan>_vh_clean_2.ply`` beside ``<scan>.sens``."""


def load_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh (PLY, OBJ, ... as open3d reads them).

    Returns:
        ``vertices (V, 3) float64`` (metres, the scan's world frame) and ``faces (F, 3) int64`` vertex indices.
    Raises:
        DatasetError naming the file: missing, larger than :data:`~cnmprep.limits.MAX_MESH_BYTES`, unreadable,
        without triangles, non-finite vertices or vertices farther than
        :data:`~cnmprep.limits.MAX_MESH_COORDINATE_M` from the origin, or face indices out of range.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "mesh file not found")
    size = path.stat().st_size
    if size > MAX_MESH_BYTES:
        raise DatasetError(path, f"mesh file of {size / 2**30:.1f} GiB, above the limit of "
                                 f"{MAX_MESH_BYTES / 2**30:.0f} GiB")
    try:
        mesh = o3d.io.read_triangle_mesh(str(path))
    except Exception as exc:  # noqa: BLE001 - open3d raises plain RuntimeErrors on broken files
        raise DatasetError(path, f"cannot read the mesh ({exc})") from exc
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.triangles, dtype=np.int64)
    if len(faces) == 0 or len(vertices) < 3:
        raise DatasetError(path, "no triangles in the mesh (not a mesh file, or truncated / corrupt)")
    if not np.all(np.isfinite(vertices)):
        raise DatasetError(path, "non-finite vertex coordinates in the mesh")
    farthest = float(np.abs(vertices).max())
    if farthest > MAX_MESH_COORDINATE_M:
        raise DatasetError(path, f"vertex coordinate {farthest:.3g} m from the origin, beyond the limit of "
                                 f"{MAX_MESH_COORDINATE_M:g} m (corrupt, or not in metres)")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise DatasetError(path, f"face indices outside the {len(vertices)} vertices")
    return vertices, faces


def write_mesh(path: str | Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    """Write a triangle mesh as a binary PLY (vertices in double precision), atomically. Returns the path."""
    from cnmprep.files import atomic_replace, temporary_path

    check_array("vertices", vertices, ndim=2, dtype_kind="f")
    check_array("faces", faces, ndim=2, dtype_kind="iu")
    if vertices.shape[1] != 3 or faces.shape[1] != 3:
        raise InputError(f"vertices / faces: expected (V, 3) / (F, 3), got {vertices.shape} / {faces.shape}")
    if not np.all(np.isfinite(vertices)):
        raise InputError("vertices: expected finite coordinates, got NaN or infinite values")
    if len(faces) and (int(faces.min()) < 0 or int(faces.max()) >= len(vertices)):
        raise InputError(f"faces: expected vertex indices in [0, {len(vertices)}), got [{faces.min()}, {faces.max()}]")
    path = Path(path)
    tmp = temporary_path(path, suffix=".ply")
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
                                     o3d.utility.Vector3iVector(np.asarray(faces, np.int32)))
    try:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False, compressed=False,
                                          write_vertex_normals=False, write_vertex_colors=False,
                                          write_triangle_uvs=False):
            raise DatasetError(path, "open3d could not write the mesh")
        atomic_replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)  # after a failure (after the rename there is nothing left to remove)
    return path
