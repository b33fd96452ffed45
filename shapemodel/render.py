"""Images of a tooth surface under a calibrated camera with the light at its optical centre.

:func:`render` casts one ray per pixel (open3d ``RaycastingScene``) at a triangle mesh placed in the
camera frame by a :class:`shapemodel.camera.Pose`, and shades the first hits with a
:mod:`shapemodel.reflectance` model (normals interpolated from the vertex normals). It returns the
image with its depth, radial-distance and normal maps and the hit mask. What real images have and the
solvers do not model is optional: sensor noise, a specular lobe, a patch of another albedo (a
filling), vignetting; ``supersample`` renders at a multiple of the resolution and averages blocks of
pixels, so an image is never sampled the way a solver samples its own surface.

Images are read and written here as well: 16-bit PNG out (:func:`write_png16`), 8- or 16-bit
grayscale in (:func:`read_grayscale`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
import trimesh

from .camera import Camera, Pose
from .monge import HeightMap, height_map_to_mesh
from .reflectance import Reflectance

PNG_FULL_SCALE = 60000  # the brightest pixel of a written image, below 65535 to leave headroom


class ImageFileError(ValueError):
    """An image file that cannot be used (a one-line message naming the file)."""


@dataclass
class Rendering:
    """An image and what produced it, all (rows, cols) at the camera's resolution.

    Attributes
    ----------
    image : float64, radiance (albedo / mm^2 units), 0 where no surface is hit.
    depth : float64, camera z of the hit (mm), NaN off the mask.
    distance : float64, distance from the optical centre to the hit (mm), NaN off the mask.
    normals : (rows, cols, 3) float64, unit surface normals in the camera frame, NaN off the mask.
    mask : bool, pixels whose ray hits the surface (at least half of the samples with supersampling).
    params : every parameter of the rendering.
    """

    image: np.ndarray
    depth: np.ndarray
    distance: np.ndarray
    normals: np.ndarray
    mask: np.ndarray
    params: dict = field(default_factory=dict)


def as_mesh(surface) -> trimesh.Trimesh:
    """A trimesh from a trimesh or a :class:`shapemodel.monge.HeightMap` (its valid pixels triangulated)."""
    if isinstance(surface, HeightMap):
        return height_map_to_mesh(surface)
    if isinstance(surface, trimesh.Trimesh):
        if len(surface.faces) == 0:
            raise ValueError("surface: mesh has no faces")
        return surface
    raise TypeError(f"surface: expected a trimesh.Trimesh or a HeightMap, got {type(surface).__name__}")


def cast_camera_rays(mesh_camera_frame: trimesh.Trimesh, camera: Camera):
    """First hits of every pixel's ray on a camera-frame mesh.

    Returns
    -------
    distance : (rows, cols) distance along the unit ray (mm), NaN where nothing is hit.
    normals : (rows, cols, 3) unit normals interpolated from the vertex normals, NaN off the hits.
    rays : (rows, cols, 3) unit ray directions.
    """
    vertices = np.asarray(mesh_camera_frame.vertices, dtype=np.float64)
    faces = np.asarray(mesh_camera_frame.faces, dtype=np.int64)
    # open3d works in float32: shift the mesh to its own centre so precision is kept far away
    offset = vertices.mean(axis=0)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor((vertices - offset).astype(np.float32)),
                        o3d.core.Tensor(faces.astype(np.uint32)))
    rays = camera.rays()
    starts = np.broadcast_to(-offset, rays.shape)
    hits = scene.cast_rays(o3d.core.Tensor(np.concatenate([starts, rays], axis=-1).reshape(-1, 6).astype(np.float32)))
    distance = hits["t_hit"].numpy().astype(np.float64).reshape(camera.shape)
    hit = np.isfinite(distance)
    distance[~hit] = np.nan
    primitive = hits["primitive_ids"].numpy().astype(np.int64).reshape(camera.shape)[hit]
    uv = hits["primitive_uvs"].numpy().astype(np.float64).reshape(camera.shape + (2,))[hit]
    corner_normals = np.asarray(mesh_camera_frame.vertex_normals, dtype=np.float64)[faces[primitive]]
    # open3d's barycentrics: hit = (1 - u - v) v0 + u v1 + v v2
    interpolated = ((1.0 - uv.sum(axis=1))[:, None] * corner_normals[:, 0] + uv[:, :1] * corner_normals[:, 1]
                    + uv[:, 1:] * corner_normals[:, 2])
    normals = np.full(camera.shape + (3,), np.nan)
    normals[hit] = interpolated / np.linalg.norm(interpolated, axis=1, keepdims=True)
    return distance, normals, rays


def _block_mean(values, factor, weights):
    """Mean of ``values`` over ``weights`` in factor x factor blocks (values may have a trailing axis)."""
    rows, cols = weights.shape[0] // factor, weights.shape[1] // factor
    blocks = weights.reshape(rows, factor, cols, factor)
    count = blocks.sum(axis=(1, 3))
    extra = values.shape[2:]
    summed = (np.nan_to_num(values) * weights.reshape(weights.shape + (1,) * len(extra))).reshape(
        (rows, factor, cols, factor) + extra).sum(axis=(1, 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        return summed / count.reshape(count.shape + (1,) * len(extra)), count / factor**2


def render(surface, camera: Camera, pose: Pose, reflectance: Reflectance, *, supersample: int = 1,
           noise_sd: float = 0.0, specular=None, albedo_patch=None, vignetting: float = 0.0,
           rng=None) -> Rendering:
    """Render a surface seen by ``camera`` with the light at its optical centre.

    Parameters
    ----------
    surface : trimesh.Trimesh or shapemodel.monge.HeightMap
        The tooth in its own frame (mm).
    camera : Camera
    pose : Pose
        Tooth frame -> camera frame.
    reflectance : shapemodel.reflectance.Reflectance
        Its albedo is a scalar or an image of the camera's shape.
    supersample : int
        Render at this multiple of the resolution and average blocks (anti-aliasing).
    noise_sd : float
        Standard deviation of additive Gaussian sensor noise, as a fraction of the brightest pixel.
    specular : dict, optional
        ``{"strength": s, "exponent": n}``: adds ``s cos(theta)^n / r^2`` (a Phong lobe about the
        mirror direction, which is the viewing ray here), with ``s`` relative to the albedo 1.
    albedo_patch : dict, optional
        ``{"centre_px": (column, row), "radius_px": R, "factor": k}``: albedo times k in a disc.
    vignetting : float
        Brightness falls as ``1 - vignetting (d / d_corner)^2`` with the distance d from the
        principal point (d_corner: the farthest image corner).
    rng : seed or numpy Generator for the noise.
    """
    factor = int(supersample)
    if factor < 1:
        raise ValueError(f"supersample: must be an int >= 1, got {supersample}")
    if noise_sd < 0 or not 0 <= vignetting < 1:
        raise ValueError(f"noise_sd must be >= 0 and vignetting in [0, 1), got {noise_sd}, {vignetting}")
    mesh = as_mesh(surface)
    placed = trimesh.Trimesh(pose.apply(mesh.vertices), mesh.faces, process=False)
    fine_camera = camera.scaled(factor)
    distance, normals, rays = cast_camera_rays(placed, fine_camera)
    hit = np.isfinite(distance)
    cos_theta = np.where(hit, -np.einsum("ijk,ijk->ij", np.nan_to_num(normals), rays), 0.0)
    safe_distance = np.where(hit, distance, 1.0)

    albedo = np.asarray(reflectance.albedo, dtype=np.float64)
    if albedo.ndim:
        if albedo.shape != camera.shape:
            raise ValueError(f"reflectance.albedo: an albedo image must have the camera's shape {camera.shape}, "
                             f"got {albedo.shape}")
        albedo = np.repeat(np.repeat(albedo, factor, axis=0), factor, axis=1)
    if albedo_patch is not None:
        columns, rows = np.meshgrid(np.arange(fine_camera.width), np.arange(fine_camera.height))
        centre = (np.asarray(albedo_patch["centre_px"], dtype=np.float64) + 0.5) * factor - 0.5
        inside = np.hypot(columns - centre[0], rows - centre[1]) <= albedo_patch["radius_px"] * factor
        albedo = albedo * np.where(inside, float(albedo_patch["factor"]), 1.0)
    image = albedo * reflectance.shading(np.clip(cos_theta, 0.0, 1.0)) / safe_distance**2
    if specular is not None:
        image = image + float(specular["strength"]) * np.clip(cos_theta, 0.0, 1.0) ** float(specular["exponent"]) \
            / safe_distance**2
    image = np.where(hit & (cos_theta > 0), image, 0.0)

    ones = np.ones(hit.shape)
    image = _block_mean(image, factor, ones)[0]
    distance, coverage = _block_mean(distance, factor, hit.astype(float))
    normals = _block_mean(normals, factor, hit.astype(float))[0]
    mask = coverage >= 0.5
    normals = normals / np.linalg.norm(normals, axis=-1, keepdims=True)
    coarse_rays = camera.rays()
    distance[~mask], normals[~mask] = np.nan, np.nan
    depth = distance * coarse_rays[..., 2]

    if vignetting:
        columns, rows = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
        corners = np.array([[0, 0], [camera.width - 1, 0], [0, camera.height - 1],
                            [camera.width - 1, camera.height - 1]], dtype=np.float64)
        corner = np.hypot(corners[:, 0] - camera.cx, corners[:, 1] - camera.cy).max()
        image = image * (1.0 - vignetting * (np.hypot(columns - camera.cx, rows - camera.cy) / corner) ** 2)
    if noise_sd:
        image = image + np.random.default_rng(rng).normal(0.0, noise_sd * image.max(), image.shape)
    params = {"camera": camera.to_dict(), "pose": pose.to_dict(), "reflectance": reflectance.params(),
              "supersample": factor, "noise_sd": float(noise_sd), "specular": specular,
              "albedo_patch": albedo_patch, "vignetting": float(vignetting),
              "n_vertices": int(len(mesh.vertices)), "n_faces": int(len(mesh.faces))}
    return Rendering(image=image, depth=depth, distance=distance, normals=normals, mask=mask, params=params)


def write_png16(path, image, full_scale=None) -> float:
    """Write an image as a 16-bit grayscale PNG, linear in radiance; returns the scale used.

    ``full_scale`` is the radiance written as :data:`PNG_FULL_SCALE`; default the image's maximum.
    Negative values (noise) are clipped to 0.
    """
    from PIL import Image

    image = np.asarray(image, dtype=np.float64)
    full_scale = float(image.max()) if full_scale is None else float(full_scale)
    if not full_scale > 0:
        raise ValueError("image: nothing to write (the image is black)")
    scale = PNG_FULL_SCALE / full_scale
    counts = np.clip(np.rint(image * scale), 0, 65535).astype(np.uint16)
    from dentdb.atomic import atomic_path

    with atomic_path(path) as temporary:
        Image.fromarray(counts).save(temporary, format="PNG")
    return scale


def read_grayscale(path) -> np.ndarray:
    """An 8- or 16-bit grayscale image (PNG, TIFF, ...) as float64 counts; :class:`ImageFileError` otherwise."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as opened:
            mode = opened.mode
            array = np.asarray(opened)
    except FileNotFoundError:
        raise ImageFileError(f"{path}: no such file") from None
    except (UnidentifiedImageError, OSError) as exc:
        raise ImageFileError(f"{path}: not a readable image ({exc})") from None
    if mode in ("RGB", "RGBA", "P", "CMYK", "YCbCr", "LA", "HSV", "LAB"):
        raise ImageFileError(f"{path}: not a grayscale image (mode {mode}); convert it to 8- or 16-bit gray")
    if array.ndim != 2 or array.dtype not in (np.uint8, np.uint16, np.dtype(">u2"), np.int32) \
            or mode not in ("L", "I;16", "I;16B", "I;16L", "I"):
        raise ImageFileError(f"{path}: not an 8- or 16-bit grayscale image (mode {mode}, {array.dtype})")
    if mode == "I" and (array.min() < 0 or array.max() > 65535):
        raise ImageFileError(f"{path}: not an 8- or 16-bit grayscale image (values beyond 16 bits)")
    return array.astype(np.float64)

