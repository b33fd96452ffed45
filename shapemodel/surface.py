"""The perspective surface parametrisation and its conversions to meshes and Monge height maps.

A surface seen by a camera is a radial-depth map: every pixel x has a unit ray d(x) from the optical
centre and the surface point ``S(x) = rho(x) d(x)``, rho being the distance from the optical centre.
This is the source's ``S(x) = f u(x) / sqrt(|x|^2 + f^2) (x, -f)`` with ``rho = f u`` (its image
plane at z = -f, ours, OpenCV's, at z = +f): for a distortion-free camera with fx = fy = f,
``d(x) = (x, f) / sqrt(|x|^2 + f^2)`` in pixel coordinates relative to the principal point.

Conversions: :func:`radial_depth_map` (mesh or height map in the tooth frame -> radial depth, by ray
casting), :meth:`RadialDepthMap.to_mesh` (-> camera-frame trimesh), :func:`to_tooth_height_map`
(camera-frame mesh -> Monge height map on a prior's grid in the tooth frame) and
:func:`height_map_to_camera_mesh` (height map -> camera-frame trimesh).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from .camera import Camera, Pose
from .monge import HeightMap, height_map, height_map_to_mesh
from .render import as_mesh, cast_camera_rays


@dataclass
class RadialDepthMap:
    """Distances rho (mm) from the optical centre along each pixel's ray; NaN off ``mask``."""

    radial: np.ndarray
    mask: np.ndarray
    camera: Camera

    @property
    def seed_u(self) -> np.ndarray:
        """The source's u(x) = rho(x) / f (f = sqrt(fx fy))."""
        return self.radial / self.camera.focal

    def points(self) -> np.ndarray:
        """(n_valid, 3) camera-frame surface points of the valid pixels, row-major order."""
        return self.radial[self.mask][:, None] * self.camera.rays()[self.mask]

    def to_mesh(self) -> trimesh.Trimesh:
        """The valid pixels triangulated (as :func:`shapemodel.monge.height_map_to_mesh` does a grid),
        vertices at the camera-frame surface points; normals face the camera."""
        grid = HeightMap(heights=np.where(self.mask, 0.0, np.nan), mask=self.mask, pixel_size=1.0,
                         origin=np.zeros(2), axis=np.array([0.0, 0.0, -1.0]),
                         frame=np.diag([1.0, 1.0, 1.0]))
        flat = height_map_to_mesh(grid)
        # the flat grid's vertices are the valid pixels in row-major order, as points() lists them;
        # pixel rows run along +y (down) so the winding faces -z, towards the camera
        return trimesh.Trimesh(self.points(), np.asarray(flat.faces)[:, ::-1], process=False)


def radial_depth_map(surface, camera: Camera, pose: Pose) -> RadialDepthMap:
    """The radial-depth map of a tooth-frame mesh or height map placed by ``pose`` (ray casting)."""
    mesh = as_mesh(surface)
    placed = trimesh.Trimesh(pose.apply(mesh.vertices), mesh.faces, process=False)
    distance, _, _ = cast_camera_rays(placed, camera)
    return RadialDepthMap(radial=distance, mask=np.isfinite(distance), camera=camera)


def height_map_to_camera_mesh(hm: HeightMap, pose: Pose) -> trimesh.Trimesh:
    """A tooth-frame height map triangulated and placed in the camera frame."""
    mesh = height_map_to_mesh(hm)
    return trimesh.Trimesh(pose.apply(mesh.vertices), mesh.faces, process=False)


def to_tooth_height_map(mesh_camera_frame: trimesh.Trimesh, pose: Pose, grid: HeightMap) -> HeightMap:
    """A camera-frame surface as a Monge height map on ``grid``'s pixels in the tooth frame.

    ``grid`` supplies the geometry (pixel size, origin, frame, shape), e.g. a prior's grid.
    """
    tooth = trimesh.Trimesh(pose.apply_inverse(mesh_camera_frame.vertices), mesh_camera_frame.faces,
                            process=False)
    return height_map(tooth, axis=grid.frame[:, 2], shape=grid.heights.shape, pixel_size=grid.pixel_size,
                      origin=grid.origin, u_hint=grid.frame[:, 0])
