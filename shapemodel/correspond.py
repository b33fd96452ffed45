"""Dense correspondence by landmark-guided thin-plate-spline warping and surface projection.

The reference mesh is warped onto the target by a thin-plate spline (scipy ``RBFInterpolator``,
kernel ``thin_plate_spline`` with its affine part) that takes the reference landmarks exactly onto
the target landmarks, and each warped vertex is then moved to the closest point of the target's
triangles. A few refinement rounds re-fit a smoothed spline through the projected vertices (the
landmarks still exact) and project again, so the warp itself absorbs the smooth part of the shape
difference and the final projection is short. Every corresponded shape keeps the reference's
triangulation and vertex order.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import trimesh
from scipy.interpolate import RBFInterpolator

from dentdb.execution import map_ordered

from .distances import MeshQuery, as_trimesh
from .landmarks import landmark_array, shared_names

#: Normal agreement (cosine) below which a closest point counts as the wrong side of a thin part.
WRONG_SIDE_COS = 0.0


def _landmark_pairs(reference_landmarks, target_landmarks):
    if isinstance(reference_landmarks, dict) and isinstance(target_landmarks, dict):
        names = shared_names(reference_landmarks, target_landmarks)
        return (landmark_array(reference_landmarks, names, "reference_landmarks"),
                landmark_array(target_landmarks, names, "target_landmarks"), names)
    ref = landmark_array(reference_landmarks, what="reference_landmarks")
    tgt = landmark_array(target_landmarks, what="target_landmarks")
    if ref.shape != tgt.shape:
        raise ValueError(f"target_landmarks: {len(tgt)} points do not pair with the "
                         f"{len(ref)} reference landmarks")
    return ref, tgt, [str(i) for i in range(len(ref))]


def thin_plate_spline(source_points, target_points, smoothing=0.0) -> RBFInterpolator:
    """Thin-plate spline (with affine part) mapping source control points onto target points.

    Raises a ValueError when the control points cannot determine the affine part (fewer than
    d + 1 points or all in one hyperplane).
    """
    source = np.asarray(source_points, dtype=np.float64)
    target = np.asarray(target_points, dtype=np.float64)
    dim = source.shape[1]
    if len(source) < dim + 1:
        raise ValueError(f"landmarks: a thin-plate spline in {dim}D needs at least {dim + 1} "
                         f"landmark pairs, got {len(source)}")
    centred = source - source.mean(axis=0)
    if np.linalg.matrix_rank(centred, tol=1e-6 * np.abs(centred).max()) < dim:
        raise ValueError(f"landmarks: the {len(source)} control points are degenerate (all on "
                         f"one {'line' if dim == 2 else 'plane'}); the spline is undetermined")
    return RBFInterpolator(source, target, kernel="thin_plate_spline", degree=1,
                           smoothing=smoothing)


def project_onto_surface(points, normals, target_query: MeshQuery, max_layers: int = 4):
    """Closest points on the target, with a ray-cast fallback where the closest point faces away.

    In thin parts (roots, cusps) the closest point of a warped vertex can lie on the far side; where
    the target face normal disagrees with the warped vertex normal, rays are cast both ways along
    the warped normal, passing through up to `max_layers` disagreeing surface layers, and the
    nearest hit on an agreeing face is used instead (if there is one).

    Returns
    -------
    (projected (N, 3), number of points that took the fallback)
    """
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    closest, faces = target_query.closest_points(points)
    agree = np.einsum("ij,ij->i", target_query.face_normals[faces], normals)
    wrong = np.flatnonzero(agree < WRONG_SIDE_COS)
    if len(wrong):
        best = np.full(len(wrong), np.inf)
        for sign in (1.0, -1.0):
            direction = sign * normals[wrong]
            travelled = np.zeros(len(wrong))
            active = np.ones(len(wrong), dtype=bool)
            for _ in range(max_layers):
                idx = np.flatnonzero(active)
                if not len(idx):
                    break
                origins = points[wrong[idx]] + (travelled[idx] + 1e-4)[:, None] * direction[idx]
                t_hit, hit_faces = target_query.cast_rays(origins, direction[idx])
                hit = hit_faces >= 0
                total = travelled[idx] + 1e-4 + np.where(hit, t_hit, 0.0)
                good = hit & (np.einsum("ij,ij->i", target_query.face_normals[np.maximum(hit_faces, 0)],
                                        normals[wrong[idx]]) > WRONG_SIDE_COS)
                better = good & (total < best[idx])
                chosen = idx[better]
                best[chosen] = total[better]
                closest[wrong[chosen]] = points[wrong[chosen]] + total[better, None] * direction[chosen]
                # keep going through disagreeing layers only
                active[idx[~hit | good]] = False
                travelled[idx] = total
    return closest, len(wrong)


def _control_subset(vertices: np.ndarray, n_controls: int, n_candidates: int = 4000) -> np.ndarray:
    """Farthest-point sample of vertex indices (even coverage for the refinement spline).

    The sample is drawn from a fixed pseudo-random subset of candidates, which keeps it
    deterministic and cheap on large meshes.
    """
    candidates = np.random.default_rng(0).permutation(len(vertices))[:n_candidates]
    points = vertices[candidates]
    n_controls = min(n_controls, len(points))
    chosen = np.empty(n_controls, dtype=np.int64)
    chosen[0] = 0
    distance = ((points - points[0]) ** 2).sum(axis=1)
    for k in range(1, n_controls):
        chosen[k] = int(np.argmax(distance))
        np.minimum(distance, ((points - points[chosen[k]]) ** 2).sum(axis=1), out=distance)
    return candidates[chosen]


def correspond(reference_mesh: trimesh.Trimesh, reference_landmarks, target_mesh: trimesh.Trimesh,
               target_landmarks, smoothing: float = 0.0, n_refine: int = 2,
               refine_controls: int = 400, refine_smoothing: float = 1.0) -> trimesh.Trimesh:
    """Move the reference mesh onto the target surface in landmark-guided correspondence.

    Parameters
    ----------
    reference_mesh, target_mesh : trimesh.Trimesh
        Surfaces in mm, already in a common frame (e.g. after `shapemodel.align.align_group`).
    reference_landmarks, target_landmarks : dict or (L, 3) array
        Dicts are paired by shared names; arrays by row. At least 4 non-coplanar pairs.
    smoothing : float
        Smoothing of the landmark spline (0: landmarks mapped exactly).
    n_refine : int
        Refinement rounds (0: warp + one projection).
    refine_controls : int
        Vertices (farthest-point sample) that steer each refinement spline, besides the landmarks.
    refine_smoothing : float
        Smoothing of the refinement spline at those vertices (landmarks keep `smoothing`).

    Returns
    -------
    trimesh.Trimesh
        The reference faces with new vertex positions on the target surface.
        ``metadata["correspondence"]`` holds the parameters (``params``), the landmark names used,
        the final projection distances' mean and max (mm) and the count of wrong-side fixes.
    """
    reference_mesh = as_trimesh(reference_mesh, "reference_mesh")
    target_mesh = as_trimesh(target_mesh, "target_mesh")
    ref_points, tgt_points, names = _landmark_pairs(reference_landmarks, target_landmarks)
    if n_refine < 0:
        raise ValueError(f"n_refine: must be >= 0, got {n_refine}")
    vertices = np.asarray(reference_mesh.vertices, dtype=np.float64)
    faces = np.asarray(reference_mesh.faces)
    target_query = MeshQuery(target_mesh)

    warped = thin_plate_spline(ref_points, tgt_points, smoothing)(vertices)
    controls = _control_subset(vertices, refine_controls) if n_refine else None
    for round_ in range(n_refine + 1):
        normals = np.asarray(trimesh.Trimesh(warped, faces, process=False).vertex_normals)
        projected, wrong_side = project_onto_surface(warped, normals, target_query)
        if round_ == n_refine:
            break
        spline = thin_plate_spline(
            np.vstack([ref_points, vertices[controls]]),
            np.vstack([tgt_points, projected[controls]]),
            np.concatenate([np.full(len(ref_points), smoothing),
                            np.full(len(controls), refine_smoothing)]))
        warped = spline(vertices)
    step = np.linalg.norm(projected - warped, axis=1)
    mesh = trimesh.Trimesh(projected, faces, process=False)
    mesh.metadata["correspondence"] = {
        "params": {"smoothing": float(smoothing), "n_refine": int(n_refine),
                   "refine_controls": int(refine_controls),
                   "refine_smoothing": float(refine_smoothing)},
        "landmarks": names, "projection_mean_mm": float(step.mean()),
        "projection_max_mm": float(step.max()), "wrong_side_fixes": int(wrong_side)}
    return mesh


def transfer_points(reference_mesh: trimesh.Trimesh, corresponded_mesh: trimesh.Trimesh,
                    points) -> np.ndarray:
    """Carry points on (or near) the reference surface to a corresponded mesh.

    Each point is written in barycentric coordinates of its closest reference triangle and
    rebuilt from the same triangle of the corresponded mesh (same faces, same vertex order).
    """
    if len(reference_mesh.faces) != len(corresponded_mesh.faces) or not np.array_equal(
            reference_mesh.faces, corresponded_mesh.faces):
        raise ValueError("corresponded_mesh: does not share the reference mesh's faces")
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    closest, triangle = MeshQuery(reference_mesh).closest_points(points)
    corners = np.asarray(reference_mesh.vertices)[reference_mesh.faces[triangle]]
    weights = trimesh.triangles.points_to_barycentric(corners, closest)
    moved = np.asarray(corresponded_mesh.vertices)[corresponded_mesh.faces[triangle]]
    return np.einsum("ij,ijk->ik", weights, moved)


@dataclass
class GroupCorrespondence:
    """Result of `correspond_group`: every shape as the reference triangulation.

    Attributes
    ----------
    vertices : (n, V, 3) ndarray
        Corresponded vertex positions, one row per input mesh (same order).
    faces : (F, 3) ndarray
        The reference triangulation shared by all shapes.
    landmarks : list of str
        Names of the landmarks that drove each warp (those shared by reference and all targets).
    projection_mean_mm, projection_max_mm : (n,) ndarray
        Length of the final projection step per shape.
    params : dict
    """

    vertices: np.ndarray
    faces: np.ndarray
    landmarks: list
    projection_mean_mm: np.ndarray
    projection_max_mm: np.ndarray
    params: dict = field(default_factory=dict)

    def mesh(self, i: int) -> trimesh.Trimesh:
        return trimesh.Trimesh(self.vertices[i], self.faces, process=False)


def correspond_group(reference_mesh: trimesh.Trimesh, reference_landmarks: dict, meshes,
                     landmarks, progress=None, execution=None, **kwargs) -> GroupCorrespondence:
    """`correspond` the reference onto every mesh of a group (landmarks: one dict per mesh).

    Only landmark names present on the reference and on every mesh are used, so all shapes are
    warped by the same set of anatomical points. `progress`, when given, is called as
    ``progress("correspond", done, total)`` after each mesh; `execution` (a
    ``dentdb.execution.Execution``) says where the members run, one task each; `kwargs` go to
    `correspond`.
    """
    meshes, landmarks = list(meshes), list(landmarks)
    if len(meshes) != len(landmarks):
        raise ValueError(f"landmarks: {len(landmarks)} landmark sets for {len(meshes)} meshes")
    names = shared_names(reference_landmarks, *landmarks)
    reference = {n: reference_landmarks[n] for n in names}
    report = (lambda done, total: progress("correspond", done, total)) if progress else None
    results = map_ordered(functools.partial(correspond, **kwargs),
                          [(reference_mesh, reference, mesh, {n: lm[n] for n in names})
                           for mesh, lm in zip(meshes, landmarks)], execution, report)
    info = [r.metadata["correspondence"] for r in results]
    params = dict(info[0]["params"]) if info else {}
    params["n_vertices"] = int(len(reference_mesh.vertices))
    return GroupCorrespondence(
        vertices=np.stack([r.vertices for r in results]), faces=np.asarray(reference_mesh.faces),
        landmarks=names, projection_mean_mm=np.array([i["projection_mean_mm"] for i in info]),
        projection_max_mm=np.array([i["projection_max_mm"] for i in info]), params=params)


def tps_image_to_surface(image_landmarks_xy, surface_landmarks_xyz, pixels_xy, smoothing=0.0,
                         surface: trimesh.Trimesh | None = None) -> np.ndarray:
    """Map image pixels (the z = 0 plane) to surface points with a 2D -> 3D thin-plate spline.

    Parameters
    ----------
    image_landmarks_xy : (L, 2) array
        Landmark positions in the image (pixels or mm; the same units as `pixels_xy`).
    surface_landmarks_xyz : (L, 3) array
        The same landmarks on the surface (mm).
    pixels_xy : (N, 2) array
        Image positions to map.
    smoothing : float
        Spline smoothing (0: landmarks exact).
    surface : trimesh.Trimesh, optional
        When given, the mapped points are moved to the closest point of this surface.

    Returns
    -------
    (N, 3) ndarray
    """
    image = np.asarray(image_landmarks_xy, dtype=np.float64)
    surface_points = np.asarray(surface_landmarks_xyz, dtype=np.float64)
    pixels = np.asarray(pixels_xy, dtype=np.float64)
    if image.ndim != 2 or image.shape[1] != 2:
        raise ValueError(f"image_landmarks_xy: expected (L, 2), got shape {image.shape}")
    if surface_points.shape != (len(image), 3):
        raise ValueError(f"surface_landmarks_xyz: expected ({len(image)}, 3), "
                         f"got shape {surface_points.shape}")
    if pixels.ndim != 2 or pixels.shape[1] != 2:
        raise ValueError(f"pixels_xy: expected (N, 2), got shape {pixels.shape}")
    mapped = thin_plate_spline(image, surface_points, smoothing)(pixels)
    if surface is not None:
        mapped, _ = MeshQuery(as_trimesh(surface, "surface")).closest_points(mapped)
    return mapped
