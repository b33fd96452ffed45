"""The FE mesher's input: tooth surfaces in a model frame, from a stored record or the phantom.

A `ToothSurfaces` holds one tooth's watertight outer surface, its pulp surface (if any), an
enamel inside test and the cervical-line height, in a frame with +z occlusal. `record_surfaces`
reads them from a record (``tooth/<k>/outer``, ``tooth/<k>/enamel``, ``tooth/<k>/pulp``) and
rotates them into the tooth's long-axis frame; `phantom_surfaces` and `phantom_pair` take them
from `dentdb.phantom`. trimesh and open3d are imported on first use.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np


@dataclass
class ToothSurfaces:
    """One tooth in the model frame (mm): +z occlusal, crown above z = `cej_z`.

    outer: watertight outward surface; enamel_inside: points (n, 3) -> bool; pulp: watertight
    pulp surface or None; name: label used for region and set names.
    """

    outer: object  # trimesh.Trimesh
    enamel_inside: Callable[[np.ndarray], np.ndarray]
    pulp: object | None = None
    cej_z: float = 0.0
    name: str = "tooth1"
    source: dict = field(default_factory=dict)


def phantom_surfaces(tooth_type: str, params: dict | None = None, offset=(0.0, 0.0, 0.0), name: str = "tooth1",
                     voxel_mm: float = 0.25) -> ToothSurfaces:
    """Surfaces of a phantom tooth (`dentdb.phantom`), translated by `offset` (mm).

    `voxel_mm` is the marching-cubes step of the input surfaces (the pulp uses 2/3 of it); they
    are remeshed to the element size afterwards, so it only needs to resolve the shape.
    """
    from dentdb.phantom import tooth_mesh, tooth_signed_distance

    params = dict(params or {})
    off = np.asarray(offset, float)
    outer = tooth_mesh(tooth_type, params, "tooth", voxel_mm=voxel_mm)
    pulp = tooth_mesh(tooth_type, params, "pulp", voxel_mm=voxel_mm * 2 / 3)
    outer.apply_translation(off)
    pulp.apply_translation(off)

    def enamel_inside(p):
        return tooth_signed_distance(tooth_type, params, "enamel", np.asarray(p) - off, method="implicit") < 0

    return ToothSurfaces(outer, enamel_inside, pulp, cej_z=float(off[2]), name=name,
                         source={"phantom": tooth_type, "params": params, "offset_mm": off.tolist()})


def _frame_from_axis(axis) -> np.ndarray:
    """Rotation (3x3, det +1) whose third row is `axis`: maps LPS to a frame with z = axis."""
    z = np.asarray(axis, float) / np.linalg.norm(axis)
    helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.array([x, np.cross(z, x), z])


def record_surfaces(record, tooth: int = 1, frame: np.ndarray | None = None) -> tuple[ToothSurfaces, np.ndarray]:
    """Surfaces of tooth `tooth` of a stored record, in a tooth frame.

    The frame has z along the tooth's long axis (record.teeth[k]["long_axis"]) pointing to the
    enamel, and z = 0 at the cervical line (the lowest enamel vertex). Returns
    (surfaces, frame 4x4 mapping frame -> LPS). A given `frame` (4x4) is reused (two teeth).
    """
    names = record.mesh_names()
    need = [f"tooth/{tooth}/outer", f"tooth/{tooth}/enamel"]
    missing = [n for n in need if n not in names]
    if missing:
        raise ValueError(f"record {getattr(record, 'record_id', '')}: meshes {missing} not stored (have {names})")
    outer, enamel = record.mesh(need[0]), record.mesh(need[1])
    pulp = record.mesh(f"tooth/{tooth}/pulp") if f"tooth/{tooth}/pulp" in names else None
    if frame is None:
        info = next((t for t in record.teeth if int(t.get("index", -1)) == tooth), None)
        axis = np.asarray(info["long_axis"], float) if info and "long_axis" in info else \
            np.linalg.svd(outer.vertices - outer.vertices.mean(0))[2][0]
        if np.dot(enamel.vertices.mean(0) - outer.vertices.mean(0), axis) < 0:
            axis = -axis
        rot = _frame_from_axis(axis)
        local = (enamel.vertices - outer.vertices.mean(0)) @ rot.T
        origin = outer.vertices.mean(0) + rot[2] * local[:, 2].min()
        frame = np.eye(4)
        frame[:3, :3] = rot.T
        frame[:3, 3] = origin
    inv = np.linalg.inv(frame)

    def to_frame(m):
        m = m.copy()
        m.apply_transform(inv)
        if m.volume < 0:
            m.invert()
        return m

    outer_f, enamel_f = to_frame(outer), to_frame(enamel)
    for m, n in ((outer_f, need[0]), (enamel_f, need[1])):
        if not m.is_watertight:
            raise ValueError(f"record mesh {n} is not watertight; cannot build a solid model from it")
    inside = _inside_test(enamel_f)

    cej = float(enamel_f.vertices[:, 2].min())
    surf = ToothSurfaces(outer_f, inside, to_frame(pulp) if pulp is not None and pulp.is_watertight else None,
                         cej_z=cej, name=f"tooth{tooth}", source={"record_tooth": tooth})
    return surf, frame


def _inside_test(mesh) -> Callable[[np.ndarray], np.ndarray]:
    """Fast point-in-closed-mesh test (open3d ray casting)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))

    def inside(points):
        pts = o3d.core.Tensor(np.asarray(points, np.float32).reshape(-1, 3))
        return scene.compute_occupancy(pts).numpy() > 0.5

    return inside


def phantom_pair(tooth_type: str = "mandibular_premolar", neighbour_type: str = "mandibular_molar",
                 gap: float = 0.0, voxel_mm: float = 0.25) -> list[ToothSurfaces]:
    """Two phantom teeth side by side along +x (mesial of the first -> distal of the second),
    crowns `gap` mm apart at their closest points (0: touching); CEJ planes at z = 0.

    The shift along x starts from the x extents and is corrected by the closest distance of the
    two crown surfaces (a few steps; the distance changes by at most the change of shift).
    """
    import trimesh

    first = phantom_surfaces(tooth_type, voxel_mm=voxel_mm, name="tooth1")
    probe = phantom_surfaces(neighbour_type, voxel_mm=voxel_mm, name="tooth2")
    shift = first.outer.vertices[:, 0].max() - probe.outer.vertices[:, 0].min() + gap
    crown = first.outer.vertices[first.outer.vertices[:, 2] > first.cej_z]
    for _ in range(6):
        moved = probe.outer.copy()
        moved.apply_translation((shift, 0.0, 0.0))
        distance = float(trimesh.proximity.closest_point(moved, crown)[1].min())
        if abs(distance - gap) < 1e-3:
            break
        shift -= distance - gap
    second = phantom_surfaces(neighbour_type, voxel_mm=voxel_mm, offset=(shift, 0.0, 0.0), name="tooth2")
    return [first, second]
