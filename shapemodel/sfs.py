"""Shape from shading without a prior (method B): perspective camera, light at the optical centre.

The unknown is the radial-depth map rho(x) of :mod:`shapemodel.surface` (surface point
``rho(x) d(x)``), solved as ``v = log rho`` on a pixel grid. The energy is

    sum over mask pixels of  loss((I(x) - R(v)(x)) / noise_level)
    + smoothness * sum of squared second differences of v along rows and columns,

with ``R = shading(cos theta) / rho^2`` (a :mod:`shapemodel.reflectance` model, albedo 1 on the
image divided by its brightest mask value), the normal from central differences of the surface
points and ``loss`` scipy's soft-L1. The near light makes the problem well posed up to one exact
symmetry: scaling rho by s and the albedo by s^2 leaves image and normals unchanged, so the albedo
is fixed to 1 during the solve and the scale is set at the end from the working distance (the mean
camera z of the surface over the mask). The start is rho = 1 / sqrt(I), the depth the near light
alone would give (bright = near): convex where a crown is convex, deep in dark fissures.

Second differences of log rho (not of rho) make the smoothness term scale-free, so the scale
symmetry is exact for the whole energy. The solve is a sparse trust-region Gauss-Newton
(``scipy.optimize.least_squares``, finite differences grouped by the Jacobian's sparsity).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage, sparse
from scipy.optimize import least_squares

from .camera import Camera
from .reflectance import OrenNayar, Reflectance
from .surface import RadialDepthMap

# Darkest relative brightness the start trusts: darker pixels (grazing slopes) start no farther.
START_FLOOR = 0.15


@dataclass
class SFSResult:
    """Method B's surface and how it was found.

    Attributes
    ----------
    depth : RadialDepthMap on the working grid (``depth.camera`` is the cropped, strided camera).
    albedo : float, the albedo (image counts x mm^2) implied by the working distance.
    cost : float, final energy. params : every parameter and measure of the solve.
    """

    depth: RadialDepthMap
    albedo: float
    cost: float
    params: dict = field(default_factory=dict)


def working_camera(camera: Camera, mask: np.ndarray, max_pixels: int):
    """The camera of a cropped, strided pixel grid covering ``mask`` with at most about ``max_pixels``
    mask pixels: ``(camera, stride, first_row, first_col)``; its pixel (i, j) is the full image's
    pixel (first_row + stride i, first_col + stride j)."""
    rows, cols = np.nonzero(mask)
    stride = max(1, int(np.ceil(np.sqrt(len(rows) / max_pixels))))
    first_row, first_col = rows.min() - stride, cols.min() - stride  # one grid pixel of margin
    n_rows = (rows.max() + stride - first_row) // stride + 1
    n_cols = (cols.max() + stride - first_col) // stride + 1
    sub = Camera(camera.fx / stride, camera.fy / stride, (camera.cx - first_col) / stride,
                 (camera.cy - first_row) / stride, int(n_cols), int(n_rows), camera.k1, camera.k2)
    return sub, stride, int(first_row), int(first_col)


def _surface_terms(v, rays, reflectance):
    """Predicted brightness of pixels [:-1, :-1] of the log-radial map v (rows, cols).

    The normal at a pixel is that of the triangle through it and its right and lower neighbours:
    forward differences couple every pixel to its neighbours (central differences would leave the
    odd and even pixels free to zigzag against each other).
    """
    rho = np.exp(v)
    points = rho[..., None] * rays
    along_cols = points[:-1, 1:] - points[:-1, :-1]
    along_rows = points[1:, :-1] - points[:-1, :-1]
    normals = np.cross(along_rows, along_cols)  # faces the camera (-z) for x right, y down
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    cos_theta = -np.einsum("ijk,ijk->ij", normals, rays[:-1, :-1])
    return reflectance.radiance(cos_theta, rho[:-1, :-1])


def _sparsity(shape, data_index):
    """Jacobian sparsity: a brightness row sees its pixel and 2 neighbours, a smoothness row 3 pixels."""
    rows, cols = shape
    index = np.arange(rows * cols).reshape(shape)
    entries = []
    r, c = np.divmod(data_index, cols - 1)
    corner = index[:-1, :-1][r, c]
    for offset in (0, 1, cols):
        entries.append((np.arange(len(data_index)), corner + offset))
    n_data = len(data_index)
    horizontal = index[:, 1:-1].ravel()
    vertical = index[1:-1, :].ravel()
    for k, (centres, step) in enumerate(((horizontal, 1), (vertical, cols))):
        row_ids = n_data + k * len(horizontal) + np.arange(len(centres))
        for offset in (0, step, -step):
            entries.append((row_ids, centres + offset))
    row_ids = np.concatenate([e[0] for e in entries])
    col_ids = np.concatenate([e[1] for e in entries])
    n_rows = n_data + len(horizontal) + len(vertical)
    return sparse.coo_matrix((np.ones(len(row_ids)), (row_ids, col_ids)), shape=(n_rows, rows * cols)).tocsr()


def _solve_level(image, camera, mask, max_pixels, reflectance, previous, smoothness, noise_level,
                 max_evaluations, loss):
    """One level of the coarse-to-fine solve on a grid with about ``max_pixels`` mask pixels.

    ``previous`` is the coarser level's (grid, v) or None (start from the near-light depth).
    Returns the level's grid ``(camera, stride, first_row, first_col)``, its ``inside`` mask, the
    solved v and the solver's result.
    """
    grid = working_camera(camera, mask, max_pixels)
    sub, stride, first_row, first_col = grid
    grid_rows, grid_cols = np.meshgrid(first_row + stride * np.arange(sub.height),
                                       first_col + stride * np.arange(sub.width), indexing="ij")
    smoothed = ndimage.gaussian_filter(image, 0.5 * (stride - 1)) if stride > 1 else image
    observed = ndimage.map_coordinates(smoothed, [grid_rows, grid_cols], order=1, cval=0.0)
    inside = ndimage.map_coordinates(mask.astype(float), [grid_rows, grid_cols], order=0, cval=0.0) > 0.5
    inside = ndimage.binary_erosion(inside)  # the rim's normals would use pixels off the surface
    if previous is None:
        start = -0.5 * np.log(np.clip(observed, START_FLOOR, None))
        start[~inside] = start[inside].max()  # off the surface: as far as the darkest slope
        start = ndimage.gaussian_filter(start, 1.0)
    else:
        (_, coarse_stride, coarse_row, coarse_col), coarse_v = previous
        start = ndimage.map_coordinates(coarse_v, [(grid_rows - coarse_row) / coarse_stride,
                                                   (grid_cols - coarse_col) / coarse_stride],
                                        order=1, mode="nearest")
    rays = sub.rays()
    data_index = np.flatnonzero(inside[:-1, :-1])
    target = observed[:-1, :-1].ravel()[data_index]
    weight = np.sqrt(smoothness)

    def residuals(x):
        v = x.reshape(sub.shape)
        predicted = _surface_terms(v, rays, reflectance).ravel()[data_index]
        return np.concatenate([(target - predicted) / noise_level,
                               weight * (v[:, 2:] - 2 * v[:, 1:-1] + v[:, :-2]).ravel(),
                               weight * (v[2:, :] - 2 * v[1:-1, :] + v[:-2, :]).ravel()])

    solution = least_squares(residuals, start.ravel(), jac_sparsity=_sparsity(sub.shape, data_index),
                             method="trf", loss=loss, x_scale="jac", tr_solver="lsmr",
                             max_nfev=max_evaluations)
    return grid, inside, solution.x.reshape(sub.shape), solution


def sfs_without_prior(image, camera: Camera, mask, distance_mm: float, reflectance: Reflectance | None = None,
                      *, level_pixels=(100, 400, 1600), smoothness: float = 3.0, noise_level: float = 0.02,
                      max_evaluations: int = 40, loss: str = "linear") -> SFSResult:
    """Method B: the surface seen in ``image`` from shading alone.

    Parameters
    ----------
    image : (rows, cols) array, linear in radiance (any scale).
    camera : Camera of the image.
    mask : (rows, cols) bool, the surface's pixels.
    distance_mm : float, working distance: the mean camera z of the surface over the mask.
    reflectance : the model assumed (default Oren-Nayar, sigma 0.3 rad); its albedo is ignored.
    level_pixels : mask pixels of the coarse-to-fine grids (the image strided to about this many);
        each level starts from the previous one's surface (the low frequencies converge slowly
        on a fine grid).
    smoothness : weight of the squared second differences of log rho.
    noise_level : brightness residual (fraction of the brightest mask value) of unit weight.
    max_evaluations : residual evaluations of the sparse solver per level.
    loss : scipy ``least_squares`` loss of the brightness and smoothness residuals.
    """
    started = time.perf_counter()
    reflectance = OrenNayar(sigma=0.3) if reflectance is None else reflectance
    image = np.asarray(image, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        raise ValueError("mask: empty, no surface to reconstruct")
    brightest = float(np.percentile(image[mask], 99.5))
    normalised = image / brightest
    previous, evaluations = None, []
    for max_pixels in level_pixels:
        grid, inside, v, solution = _solve_level(normalised, camera, mask, max_pixels, reflectance, previous,
                                                 smoothness, noise_level, max_evaluations, loss)
        previous = (grid, v)
        evaluations.append(int(solution.nfev))
    sub, stride, first_row, first_col = grid
    rho = np.exp(v)
    mean_z = float(np.mean((rho[..., None] * sub.rays())[inside][:, 2]))
    scale = float(distance_mm) / mean_z
    radial = np.where(inside, rho * scale, np.nan)
    params = {"method": "b", "reflectance": reflectance.params(), "distance_mm": float(distance_mm),
              "level_pixels": [int(n) for n in level_pixels], "stride": stride, "first_row": first_row,
              "first_col": first_col, "working_shape": list(sub.shape), "smoothness": float(smoothness),
              "noise_level": float(noise_level), "loss": loss, "max_evaluations": int(max_evaluations),
              "evaluations": evaluations, "start_floor": START_FLOOR, "status": solution.message,
              "seconds": time.perf_counter() - started}
    return SFSResult(depth=RadialDepthMap(radial=radial, mask=inside, camera=sub),
                     albedo=float(brightest * scale**2), cost=float(solution.cost), params=params)
