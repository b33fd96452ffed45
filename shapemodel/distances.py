"""Surface-to-surface distances in mm, measured against triangles (not just vertices).

`MeshQuery` wraps one open3d ``RaycastingScene`` per mesh; it is the shared closest-point, distance
and ray-casting engine of `shapemodel.align`, `shapemodel.correspond` and `shapemodel.monge`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
import trimesh


def as_trimesh(mesh, name: str = "mesh") -> trimesh.Trimesh:
    """Return `mesh` as a triangle mesh or raise a one-line error naming the parameter."""
    if not isinstance(mesh, trimesh.Trimesh):
        raise TypeError(f"{name}: expected trimesh.Trimesh, got {type(mesh).__name__}")
    if len(mesh.faces) == 0:
        raise ValueError(f"{name}: mesh has no faces")
    return mesh


class MeshQuery:
    """Closest points, distances and first ray hits on the triangles of one mesh.

    open3d works in float32; the mesh is shifted to its own bounding-box centre (in float64) before
    it is handed over, so patient coordinates far from the origin keep sub-micrometre precision.
    """

    def __init__(self, mesh: trimesh.Trimesh):
        mesh = as_trimesh(mesh)
        self.offset = np.asarray(mesh.bounds, dtype=np.float64).mean(axis=0)
        self.face_normals = np.asarray(mesh.face_normals, dtype=np.float64)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor((np.asarray(mesh.vertices) - self.offset).astype(np.float32)),
            o3d.core.Tensor(np.asarray(mesh.faces).astype(np.uint32)))

    def _local(self, points) -> o3d.core.Tensor:
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return o3d.core.Tensor((points - self.offset).astype(np.float32))

    def distance(self, points) -> np.ndarray:
        """Unsigned distance (mm) from each point to the nearest triangle."""
        return self._scene.compute_distance(self._local(points)).numpy().astype(np.float64)

    def closest_points(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Closest surface point of each query point and the index of the triangle it lies on."""
        result = self._scene.compute_closest_points(self._local(points))
        closest = result["points"].numpy().astype(np.float64) + self.offset
        return closest, result["primitive_ids"].numpy().astype(np.int64)

    def cast_rays(self, origins, directions) -> tuple[np.ndarray, np.ndarray]:
        """First hit of each ray: (distance along the unit direction, triangle index or -1)."""
        origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3) - self.offset
        directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        directions = directions / np.linalg.norm(directions, axis=1, keepdims=True)
        rays = np.hstack([origins, directions]).astype(np.float32)
        result = self._scene.cast_rays(o3d.core.Tensor(rays))
        t_hit = result["t_hit"].numpy().astype(np.float64)
        faces = result["primitive_ids"].numpy().astype(np.int64)
        faces[~np.isfinite(t_hit)] = -1
        return t_hit, faces


def sample_surface(mesh: trimesh.Trimesh, n_points: int, seed: int = 0) -> np.ndarray:
    """Area-uniform random points on the mesh triangles (deterministic for a given seed)."""
    mesh = as_trimesh(mesh)
    rng = np.random.default_rng(seed)
    areas = np.asarray(mesh.area_faces, dtype=np.float64)
    faces = rng.choice(len(areas), size=int(n_points), p=areas / areas.sum())
    u, v = rng.random(n_points), rng.random(n_points)
    flip = u + v > 1.0
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    tri = np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces)[faces]]
    return tri[:, 0] + u[:, None] * (tri[:, 1] - tri[:, 0]) + v[:, None] * (tri[:, 2] - tri[:, 0])


@dataclass
class SurfaceDistances:
    """Symmetric surface distances between two meshes, in mm.

    ``mean`` and ``rms`` pool both directions (a->b samples and b->a samples);
    ``hausdorff`` is the larger of the two directed maxima.
    """

    hausdorff: float
    mean: float
    rms: float
    mean_a_to_b: float
    mean_b_to_a: float
    params: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"hausdorff_mm": self.hausdorff, "mean_mm": self.mean, "rms_mm": self.rms,
                "mean_a_to_b_mm": self.mean_a_to_b, "mean_b_to_a_mm": self.mean_b_to_a}


def surface_distances(mesh_a: trimesh.Trimesh, mesh_b: trimesh.Trimesh, n_samples: int = 20000,
                      seed: int = 0) -> SurfaceDistances:
    """Symmetric Hausdorff, mean and RMS closest-point distance between two surfaces.

    Each surface is represented by its vertices plus `n_samples` area-uniform points (so large
    triangles count by their area), and each point is measured against the other mesh's triangles.
    """
    mesh_a, mesh_b = as_trimesh(mesh_a, "mesh_a"), as_trimesh(mesh_b, "mesh_b")
    if n_samples < 0:
        raise ValueError(f"n_samples: must be >= 0, got {n_samples}")
    points_a = np.vstack([mesh_a.vertices, sample_surface(mesh_a, n_samples, seed)])
    points_b = np.vstack([mesh_b.vertices, sample_surface(mesh_b, n_samples, seed + 1)])
    d_ab = MeshQuery(mesh_b).distance(points_a)
    d_ba = MeshQuery(mesh_a).distance(points_b)
    pooled = np.concatenate([d_ab, d_ba])
    return SurfaceDistances(
        hausdorff=float(max(d_ab.max(), d_ba.max())), mean=float(pooled.mean()),
        rms=float(np.sqrt(np.mean(pooled ** 2))), mean_a_to_b=float(d_ab.mean()),
        mean_b_to_a=float(d_ba.mean()), params={"n_samples": int(n_samples), "seed": int(seed)})
