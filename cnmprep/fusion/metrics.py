"""Distances between meshes and points: how close a fused surface is to the truth."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import open3d.core as o3c

from cnmprep.errors import InputError, check_array

__all__ = ["chamfer_distance", "point_to_mesh_distance", "sample_mesh_points"]


def sample_mesh_points(mesh: o3d.geometry.TriangleMesh, num_points: int, seed: int = 0) -> np.ndarray:
    """(num_points, 3) float64 points sampled uniformly by area on a mesh's triangles."""
    if num_points <= 0:
        raise InputError(f"num_points must be positive, got {num_points}")
    verts, tris = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    if len(tris) == 0:
        raise InputError("cannot sample points on a mesh without triangles")
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(tris), size=num_points, p=area / area.sum())
    r1, r2 = rng.random(num_points), rng.random(num_points)
    s = np.sqrt(r1)
    return ((1 - s)[:, None] * a[pick] + (s * (1 - r2))[:, None] * b[pick] + (s * r2)[:, None] * c[pick])


def point_to_mesh_distance(points: np.ndarray, mesh: o3d.geometry.TriangleMesh) -> np.ndarray:
    """(N,) float64 exact distances in metres from (N, 3) points to the nearest triangle of ``mesh``."""
    check_array("points", points, shape=(None, 3), dtype_kind="f")
    if len(mesh.triangles) == 0:
        raise InputError("cannot measure distances to a mesh without triangles")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    dist = scene.compute_distance(o3c.Tensor(np.asarray(points, dtype=np.float32)))
    return dist.numpy().astype(np.float64)


def chamfer_distance(mesh: o3d.geometry.TriangleMesh, reference_mesh: o3d.geometry.TriangleMesh,
                     reference_points: np.ndarray, num_samples: int = 200_000, seed: int = 0) -> dict[str, float]:
    """Two-sided surface distance of a fused mesh to the truth, in metres.

    ``accuracy``: mean distance of points sampled on ``mesh`` to ``reference_mesh`` (the true surfaces);
    ``completeness``: mean distance of ``reference_points`` (N, 3) (e.g. back-projected ground-truth
    depth, so only observed surfaces count) to ``mesh``; ``chamfer``: their mean.
    """
    check_array("reference_points", reference_points, shape=(None, 3), dtype_kind="f")
    acc = point_to_mesh_distance(sample_mesh_points(mesh, num_samples, seed), reference_mesh)
    comp = point_to_mesh_distance(np.asarray(reference_points, dtype=np.float64), mesh)
    return {"accuracy": float(acc.mean()), "completeness": float(comp.mean()),
            "chamfer": float(0.5 * (acc.mean() + comp.mean())),
            "accuracy_p95": float(np.percentile(acc, 95)), "completeness_p95": float(np.percentile(comp, 95))}
