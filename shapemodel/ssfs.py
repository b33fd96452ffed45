"""Statistical shape from shading: a tooth's occlusal surface from one image and a height-map prior.

Methods (laid out like Table 5 of the source):

========  ==================  ===========================================================
method    reflectance         surface
========  ==================  ===========================================================
``aaa``   Oren-Nayar-Wolff    2D-PCA prior (:class:`shapemodel.pca2d.TwoDPCAShapeModel`)
``dd``    Oren-Nayar          PCA prior (:class:`shapemodel.pca.PCAShapeModel`)
``b``     Oren-Nayar          none (:func:`shapemodel.sfs.sfs_without_prior`)
========  ==================  ===========================================================

For DD and AAA the surface is ``mean + sum_n w_n sqrt(lambda_n) mode_n`` on the prior's grid in
the tooth frame; the unknowns are the coefficients w (SD units, limited to +-``sd_limit``), the
pose (a rotation about and a shift of the tooth's reference point, the centroid of the mean
surface) and the albedo. The image model is evaluated at the grid points: each point is placed in
the camera frame, its brightness predicted with its normal (from the height-map gradients) and its
distance to the light, and compared with the image sampled (bilinearly) where the point projects.
The energy ``sum_j rho((I_j - R_j) / noise_level) + prior_weight / 2 |w|^2 + 1/2 ((Z - D) /
(distance_sd D))^2`` (Gaussian priors on the coefficients and on the depth Z of the reference point
about the told distance D; rho the Geman-McClure loss, which stops counting residuals far beyond
its scale: specular highlights and fillings are outliers) is minimised by Levenberg-Marquardt with
iteratively reweighted residuals, coarse to fine (blurred image and strided grid with the leading
modes first, the depth held at D on the coarsest level). A grid point's residual depends on the coefficients only
through its height and slopes, which are linear in them: three pointwise differences and the chain
rule give all the coefficients' Jacobian columns (the pose's and albedo's by forward differences),
so the cost hardly grows with the number of modes.

Before that, the pose: the prior's mean is rendered under the same camera at the working distance,
and the image is registered to it by a 2D rigid transform maximising Mattes mutual information
(SimpleITK), from several in-plane angles. The best registrations, each also turned by a quarter,
a half and three quarters (crowns are nearly symmetric under these turns, where registration and
the coarse level often prefer the wrong one), start the coarse level; the few lowest coarse
energies go through all levels and the lowest final energy wins. When a finalist turned more than
``DISTINCT_TURN_DEG`` from the winner comes within ``POSE_MARGIN_MIN`` of its energy, the image
does not settle the turn and the result says so (``params["pose_ambiguous"]``). That alone need not
matter: a crown symmetric under the turn is the same surface either way. When a turned finalist
within ``ALTERNATIVE_ENERGY_SHARE`` of the winner's energy puts a surface more than
``SURFACE_DISAGREEMENT_MM`` (RMS of nearest-point distances, camera frame) from the winner's, the
image does not settle the surface either, and the result may be wrong: ``params["surface_ambiguous"]``.
A result whose reference point lies more than ``DISTANCE_TOLERANCE_SD`` standard deviations of the
told distance's error from it (+-10 % by default) contradicts it: ``params["distance_outside_told"]``.
Within that, the camera-frame surface shares the told distance's error along the lines of sight:
the image fixes the depth only through the sizes the prior allows.

The Geman-McClure scale shrinks from level to level (graduated non-convexity): the coarse levels
see the whole tooth, the fine ones reject what the model cannot explain.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree

from .camera import Camera, Pose, in_plane_deg, occlusal_pose, turn_between_deg
from .monge import HeightMap, height_map_to_mesh
from .reflectance import OrenNayar, OrenNayarWolff, Reflectance
from .render import render
from .surface import height_map_to_camera_mesh, to_tooth_height_map

METHODS = ("aaa", "dd", "b")
PRIOR_TYPES = {"aaa": ("2dpca", "2d2pca"), "dd": ("pca",)}
# Coarse-to-fine levels: (Gaussian blur of the image in pixels, grid stride, modes used or None = all,
# Levenberg-Marquardt iterations).
DEFAULT_LEVELS = ((2.0, 3, 4, 15), (1.0, 2, None, 12), (0.5, 1, None, 8))
# Finite-difference steps: rotation (rad), translation (mm), log albedo.
STEP_ROTATION, STEP_TRANSLATION, STEP_GAIN = 1e-4, 1e-3, 1e-4
# Pointwise steps of a grid point's height (mm) and slopes du, dv, from which the coefficients'
# Jacobian columns follow by the chain rule (heights and slopes are linear in the coefficients).
POINTWISE_STEPS = (1e-3, 1e-4, 1e-4)
# The projected grid must span at least this many pixels for a distance to be in the prior's range.
MIN_FOOTPRINT_PX = 24
# Standard deviation (a fraction) of the working distance :func:`distance_from_silhouette` estimates:
# 13-31 % short on 36 phantom images (pipeline priors of three types, validation seeds).
SILHOUETTE_DISTANCE_SD = 0.25
# Grid points this close to the model mask's edge are left out of the image term.
RIM_PIXELS = 2
# Fraction of the tooth's pixels the prior's grid must cover in the image: less than the whole
# silhouette (roots and crown sides beside the crown grid), far more than a smaller tooth type gives.
MIN_GRID_COVERAGE = 0.6
# Pose confidence: finalists turned more than this apart are different answers; the chosen pose is
# ambiguous when another answer's final energy is within this fraction of its own.
DISTINCT_TURN_DEG, POSE_MARGIN_MIN = 45.0, 0.05
# Surface confidence: a turned finalist within this fraction of the chosen energy whose camera-frame
# surface lies farther than this (the accuracy the solvers aim at) from the chosen one is another
# answer the image allows. On the bench's mandibular and third molars (AAA and DD, 80 images) a
# turned alternative's surface nearly always lies 0.3-3.7 mm away; flagging those within 25 % of
# the energy caught all 9 surfaces placed more than 0.2 mm off and 46 of the 71 others, within 5 %
# (the pose margin's limit) 5 of the 9 and 16 of the 71.
ALTERNATIVE_ENERGY_SHARE, SURFACE_DISAGREEMENT_MM = 0.05, 0.2
# A result placing the prior's reference point more than this many standard deviations of the told
# distance's error (``distance_sd``) from it contradicts what was told, and one of the two is wrong
# (``params["distance_outside_told"]``); with the default 5 %, the +-10 % the distance is known to.
DISTANCE_TOLERANCE_SD = 2.0


class ReconstructionInputError(ValueError):
    """Input a reconstruction cannot use (a one-line message)."""


def default_reflectance(method: str) -> Reflectance:
    """The reflectance a method assumes (Table 5): Oren-Nayar-Wolff for AAA, Oren-Nayar otherwise."""
    return OrenNayarWolff(sigma=0.3) if method == "aaa" else OrenNayar(sigma=0.3)


@dataclass
class ShapePrior:
    """A fitted height-map shape model with the geometry of its grid (tooth frame, mm)."""

    model: object
    grid: HeightMap

    @classmethod
    def from_model(cls, model, grid) -> "ShapePrior":
        """From a fitted :class:`shapemodel.pca.LinearShapeModel` on height maps and a grid given as a
        HeightMap or a dict with ``pixel_size``, ``origin``, ``frame``."""
        geometry = grid if isinstance(grid, dict) else {
            key: getattr(grid, key) for key in ("pixel_size", "origin", "frame")}
        mean = model.mean_shape_
        if mean.ndim != 2:
            raise ReconstructionInputError(f"prior: a height-map model is needed, its shapes are {mean.shape}")
        frame = np.asarray(geometry["frame"], dtype=np.float64)
        hm = HeightMap(heights=mean, mask=model.mask_ & np.isfinite(mean), pixel_size=float(geometry["pixel_size"]),
                       origin=np.asarray(geometry["origin"], dtype=np.float64).reshape(2), axis=frame[:, 2].copy(),
                       frame=frame)
        return cls(model=model, grid=hm)

    @classmethod
    def load(cls, path) -> "ShapePrior":
        """Read a dentdb prior file (``dentdb prior build`` with height maps)."""
        from .io import load_prior
        from .pca import LinearShapeModel

        try:
            prior = load_prior(path)
        except (OSError, ValueError) as exc:
            raise ReconstructionInputError(f"{path}: not a readable prior file ({exc})") from None
        if prior.get("data_kind") != "heightmap" or "grid/frame" not in prior:
            raise ReconstructionInputError(f"{path}: not a height-map prior with a grid "
                                           f"(data_kind {prior.get('data_kind')!r})")
        model = LinearShapeModel.from_prior(prior, source=str(path))
        return cls.from_model(model, {key: prior[f"grid/{key}"] for key in ("pixel_size", "origin", "frame")})

    @property
    def model_type(self) -> str:
        return self.model.model_type

    def heights(self, coefficients=None) -> np.ndarray:
        """Height map (rows, cols) for coefficients in SD units (None: the mean), NaN off the mask."""
        if coefficients is None or len(coefficients) == 0:
            return self.model.mean_shape_.copy()
        return self.model.inverse_transform(np.asarray(coefficients, dtype=np.float64))

    def height_map(self, coefficients=None) -> HeightMap:
        heights = self.heights(coefficients)
        mask = self.grid.mask & np.isfinite(heights)
        return HeightMap(heights=np.where(mask, heights, np.nan), mask=mask, pixel_size=self.grid.pixel_size,
                         origin=self.grid.origin, axis=self.grid.axis, frame=self.grid.frame,
                         params={"source": "ssfs prior", "model_type": self.model_type})

    @property
    def reference_point(self) -> np.ndarray:
        """Centroid of the mean surface (tooth frame): the point the working distance refers to."""
        return self.grid.points().mean(axis=0)

    def grid_corners(self) -> np.ndarray:
        """(4, 3) tooth-frame corners of the grid at the reference height."""
        rows, cols = self.grid.heights.shape
        height = float(self.reference_point @ self.grid.frame[:, 2])
        corners = self.grid.origin + self.grid.pixel_size * np.array([[0, 0], [cols - 1, 0], [cols - 1, rows - 1],
                                                                      [0, rows - 1]], dtype=np.float64)
        return np.column_stack([corners, np.full(4, height)]) @ self.grid.frame.T

    def distance_range(self, camera: Camera) -> tuple[float, float]:
        """Working distances (mm) at which the grid's longer side, seen straight on, fits the image
        and spans at least :data:`MIN_FOOTPRINT_PX` pixels."""
        extent = self.grid.pixel_size * (max(self.grid.heights.shape) - 1)
        focal = max(camera.fx, camera.fy)
        return float(focal * extent / min(camera.width, camera.height)), float(min(camera.fx, camera.fy) * extent
                                                                                 / MIN_FOOTPRINT_PX)


@dataclass
class Reconstruction:
    """A surface reconstructed from one image, and everything that produced it.

    Attributes
    ----------
    method : "aaa", "dd" or "b".
    mesh_camera : trimesh.Trimesh, the surface in the camera frame (mm).
    mesh_tooth : trimesh.Trimesh or None, in the prior's tooth frame (None for B without a pose).
    height_map : HeightMap or None, on the prior's grid in the tooth frame.
    coefficients : (k,) SD units (empty for B).
    pose : Pose or None, tooth frame -> camera frame.
    albedo : float, image counts x mm^2.
    rendering : (rows, cols) the result rendered with the assumed reflectance and albedo.
    depth : (rows, cols) camera z of the result (mm), NaN where it is not seen.
    residual : (rows, cols) image minus rendering, NaN off the mask.
    mask : (rows, cols) bool, the tooth's pixels.
    params : every parameter, per-level energies and iterations, timings.
    """

    method: str
    mesh_camera: trimesh.Trimesh
    mesh_tooth: trimesh.Trimesh | None
    height_map: HeightMap | None
    coefficients: np.ndarray
    pose: Pose | None
    albedo: float
    rendering: np.ndarray
    depth: np.ndarray
    residual: np.ndarray
    mask: np.ndarray
    params: dict = field(default_factory=dict)


def tooth_mask(image) -> np.ndarray:
    """The tooth's pixels of an image on a dark background: above 8 % of the 99th percentile, the
    largest connected region with its holes (dark fissures) filled."""
    image = np.asarray(image, dtype=np.float64)
    bright = image > 0.08 * np.percentile(image, 99)
    labels, count = ndimage.label(bright)
    if count == 0:
        return bright
    sizes = ndimage.sum(bright, labels, np.arange(1, count + 1))
    return ndimage.binary_fill_holes(labels == 1 + int(np.argmax(sizes)))


def distance_from_silhouette(mask, camera: Camera, prior: ShapePrior, reflectance: Reflectance) -> float:
    """A rough working distance: the prior's mean rendered at a nominal distance, scaled by the
    square root of its silhouette area over the tooth's (area falls as 1 / distance^2).

    The prior covers the crown above its grid's lowest heights while the image shows the whole
    tooth, so this errs short (13-31 % measured): a start for the depth, not a told distance
    (:data:`SILHOUETTE_DISTANCE_SD`).
    """
    nominal = float(np.mean(prior.distance_range(camera)))
    nominal = min(nominal, 2.0 * prior.distance_range(camera)[0])
    seen = render(prior.height_map(), camera, occlusal_pose(nominal, target=prior.reference_point), reflectance)
    return nominal * float(np.sqrt(seen.mask.sum() / max(int(np.sum(mask)), 1)))


# ---- the pose -------------------------------------------------------------------------------------
def _registration_candidates(fixed, moving, angles_deg, shrink_factors, seed, iterations):
    """Mattes-MI rigid registrations of ``moving`` onto ``fixed`` from several angles: a list of
    (metric, angle_rad, centre (x, y), translation (x, y)) in full-resolution pixels, best (lowest
    metric) first.

    Both images are block-averaged by the first shrink factor before registering (SimpleITK would
    shrink them again on every start) and then registered at that resolution and the next ones.
    """
    import SimpleITK as sitk

    first = int(shrink_factors[0])
    rows, cols = (n // first * first for n in fixed.shape)

    def shrunk(values):
        return values[:rows, :cols].reshape(rows // first, first, cols // first, first).mean(axis=(1, 3))

    def as_sitk(values):
        image = sitk.GetImageFromArray(shrunk(values).astype(np.float32))
        # physical coordinates stay full-resolution pixel coordinates (pixel centres)
        image.SetSpacing((float(first), float(first)))
        image.SetOrigin((0.5 * (first - 1), 0.5 * (first - 1)))
        return image

    fixed_image, moving_image = as_sitk(fixed), as_sitk(moving)
    relative_shrink = [max(1, int(s) // first) for s in shrink_factors]

    def centroid(values):
        rows, cols = np.nonzero(values > 0.05)
        return np.array([cols.mean(), rows.mean()])

    fixed_centre, moving_centre = centroid(fixed), centroid(moving)
    results = []
    for angle in np.deg2rad(angles_deg):
        transform = sitk.Euler2DTransform()
        transform.SetCenter(fixed_centre.tolist())
        transform.SetAngle(float(angle))
        transform.SetTranslation((moving_centre - fixed_centre).tolist())
        method = sitk.ImageRegistrationMethod()
        method.SetMetricAsMattesMutualInformation(numberOfHistogramBins=32)
        method.SetMetricSamplingStrategy(method.RANDOM)
        method.SetMetricSamplingPercentage(0.3, seed)
        method.SetInterpolator(sitk.sitkLinear)
        method.SetOptimizerAsRegularStepGradientDescent(learningRate=2.0 * first, minStep=1e-2,
                                                        numberOfIterations=int(iterations),
                                                        gradientMagnitudeTolerance=1e-6)
        method.SetOptimizerScalesFromPhysicalShift()
        method.SetShrinkFactorsPerLevel(relative_shrink)
        method.SetSmoothingSigmasPerLevel([0.5 * s for s in relative_shrink])
        method.SetInitialTransform(transform, inPlace=True)
        method.Execute(fixed_image, moving_image)
        results.append((float(method.GetMetricValue()), float(transform.GetAngle()),
                        np.array(transform.GetCenter()), np.array(transform.GetTranslation())))
    return sorted(results, key=lambda result: result[0])


def estimate_pose(image, camera: Camera, prior: ShapePrior, distance_mm: float, reflectance: Reflectance,
                  mask=None, angles_deg=tuple(range(0, 360, 45)), n_candidates=2, shrink_factors=(4, 2),
                  iterations=60, seed=1, turns_deg=(0.0, 90.0, 180.0, 270.0)):
    """Candidate poses of the tooth in ``image``: the prior's mean rendered at the working distance on
    the optical axis, rigidly registered (2D, mutual information) to the image from ``angles_deg``.

    Returns a list of ``(Pose, metric)``: the ``n_candidates`` best registrations whose in-plane
    angles differ by more than 20 degrees, each turned further by every angle of ``turns_deg``
    (0 is the registration itself). The in-plane turn and image shift become a turn about the
    optical axis and a lateral shift at the working distance.
    """
    reference = prior.reference_point
    base = occlusal_pose(distance_mm, target=reference)
    moving = render(prior.height_map(), camera, base, reflectance).image
    fixed = np.where(mask, image, 0.0) if mask is not None else np.asarray(image, dtype=np.float64)
    fixed = fixed / max(np.percentile(fixed[fixed > 0], 99), np.finfo(float).tiny)
    moving = moving / np.percentile(moving[moving > 0], 99)
    reference_pixel = camera.project(base.apply(reference))
    poses = []
    for metric, angle, centre, translation in _registration_candidates(fixed, moving, angles_deg,
                                                                       shrink_factors, seed, iterations):
        in_plane = -np.rad2deg(angle)
        if any(turn_between_deg(in_plane, other) < 20 for other, _ in poses):
            continue
        back = np.array([[np.cos(angle), np.sin(angle)], [-np.sin(angle), np.cos(angle)]])  # R(-angle)
        pixel = back @ (reference_pixel - centre - translation) + centre
        direction = camera.rays(pixel)
        shift = direction[:2] / direction[2] * distance_mm
        # crowns are nearly symmetric under a half turn (square ones under a quarter turn too), where
        # MI often prefers the wrong one
        for turn in turns_deg:
            poses.append((in_plane + turn, (occlusal_pose(distance_mm, in_plane_deg=in_plane + turn, shift_mm=shift,
                                                          target=reference), metric)))
        if len(poses) == len(turns_deg) * n_candidates:
            break
    return [candidate for _, candidate in poses]


# ---- the image model on the grid ------------------------------------------------------------------
class _GridImageModel:
    """Predicted and observed brightness at the prior's grid points for given parameters.

    Parameters are ``[w_0 .. w_{k-1}, rotation vector (3), translation (3), log albedo]``; heights
    and their gradients are linear in w, so their per-mode bases are computed once.
    """

    def __init__(self, prior: ShapePrior, camera: Camera, reflectance: Reflectance, n_modes: int):
        self.prior, self.camera, self.reflectance = prior, camera, reflectance
        grid = prior.grid
        model = prior.model
        scale = np.sqrt(model.explained_variance_[:n_modes])
        modes = model.components_[:n_modes].reshape((n_modes,) + grid.heights.shape) * scale[:, None, None]
        mean = model.mean_shape_
        self.n_modes = n_modes
        stack = np.concatenate([mean[None], modes])
        gradient_rows, gradient_cols = np.gradient(stack, grid.pixel_size, axis=(1, 2))
        valid = grid.mask & np.all(np.isfinite(gradient_rows[:1]) & np.isfinite(gradient_cols[:1]), axis=0)
        # the model's rim can be the tooth's silhouette, where the image blends with the background:
        # there a smaller (farther) tooth would always fit better
        valid = ndimage.binary_erosion(valid, iterations=RIM_PIXELS)
        self.valid_index = np.flatnonzero(valid)
        self.valid_shape = valid
        flat = lambda a: a.reshape(len(a), -1)[:, self.valid_index]  # noqa: E731 - local reshaper
        self.height_basis, self.du_basis, self.dv_basis = flat(stack), flat(gradient_cols), flat(gradient_rows)
        self.uv = grid.pixel_uv().reshape(-1, 2)[self.valid_index]
        self.frame = grid.frame
        self.points_index = np.arange(len(self.valid_index))

    def select(self, stride: int):
        """Use only the grid points on every ``stride``-th row and column."""
        rows, cols = np.divmod(self.valid_index, self.prior.grid.heights.shape[1])
        self.points_index = np.flatnonzero((rows % stride == 0) & (cols % stride == 0))

    def geometry(self, coefficients, pose: Pose, offsets=(0.0, 0.0, 0.0)):
        """Camera-frame points and unit normals of the selected grid points; ``offsets`` are added to
        every point's (height, du, dv), as the Jacobian's pointwise differences need."""
        index = self.points_index
        weights = np.concatenate([[1.0], coefficients, np.zeros(self.n_modes - len(coefficients))])
        heights = weights @ self.height_basis[:, index] + offsets[0]
        du = weights @ self.du_basis[:, index] + offsets[1]
        dv = weights @ self.dv_basis[:, index] + offsets[2]
        local = np.column_stack([self.uv[index], heights]) @ self.frame.T
        normals = np.column_stack([-du, -dv, np.ones_like(du)]) @ self.frame.T
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        return pose.apply(local), normals @ pose.rotation.T

    def predict(self, coefficients, pose: Pose, gain: float, offsets=(0.0, 0.0, 0.0)):
        """(predicted brightness, pixel coordinates) of the selected grid points."""
        points, normals = self.geometry(coefficients, pose, offsets)
        distance = np.linalg.norm(points, axis=1)
        cos_theta = -np.einsum("ij,ij->i", normals, points) / distance
        return gain * self.reflectance.shading(np.clip(cos_theta, 0.0, 1.0)) / distance**2 * (cos_theta > 0), \
            self.camera.project(points)

    def observed_predicted(self, coefficients, pose: Pose, gain: float, image, offsets=(0.0, 0.0, 0.0)):
        """(observed, predicted) brightness of the selected grid points, the image sampled
        (bilinearly, 0 outside) where each point projects."""
        predicted, pixels = self.predict(coefficients, pose, gain, offsets)
        return ndimage.map_coordinates(image, [pixels[:, 1], pixels[:, 0]], order=1, cval=0.0), predicted

    def differences(self, coefficients, pose: Pose, gain: float, image, offsets=(0.0, 0.0, 0.0)):
        """Observed minus predicted brightness of the selected grid points."""
        observed, predicted = self.observed_predicted(coefficients, pose, gain, image, offsets)
        return observed - predicted

    def coefficient_jacobian(self, coefficients, pose: Pose, gain: float, image, active: int, base=None):
        """d :meth:`differences` / d coefficients of the first ``active`` modes, (points, active).

        A point's difference depends on the coefficients only through its own height and slopes,
        which are linear in them: three pointwise forward differences (:data:`POINTWISE_STEPS`) and
        the chain rule give every column at the cost of three evaluations. ``base``: the
        differences at these parameters, if known."""
        index = self.points_index
        if base is None:
            base = self.differences(coefficients, pose, gain, image)
        columns = np.zeros((len(index), active))
        for step, basis, offsets in zip(POINTWISE_STEPS, (self.height_basis, self.du_basis, self.dv_basis),
                                        np.diag(POINTWISE_STEPS)):
            slope = (self.differences(coefficients, pose, gain, image, offsets) - base) / step
            columns += slope[:, None] * basis[1:active + 1, index].T
        return columns


def pose_margin(chosen: dict, finalists: list) -> float | None:
    """Relative final-energy gap between the chosen pose and the best finalist turned more than
    :data:`DISTINCT_TURN_DEG` from it, ``(E_other - E_chosen) / E_chosen``; None without one."""
    turned = [finalist["energy"] for finalist in finalists
              if turn_between_deg(finalist["in_plane_deg"], chosen["in_plane_deg"]) > DISTINCT_TURN_DEG]
    if not turned:
        return None
    return float((min(turned) - chosen["energy"]) / max(chosen["energy"], np.finfo(float).tiny))


def surface_disagreement_mm(points: np.ndarray, other: np.ndarray) -> float:
    """RMS (mm) of the distances from each point of either set to the nearest point of the other."""
    there = cKDTree(other).query(points)[0]
    back = cKDTree(points).query(other)[0]
    return float(np.sqrt((np.sum(there**2) + np.sum(back**2)) / (len(there) + len(back))))


def turned_alternatives(chosen: dict, finalists: list) -> list[dict]:
    """The finalists turned more than :data:`DISTINCT_TURN_DEG` from the chosen one whose final
    energy is within :data:`ALTERNATIVE_ENERGY_SHARE` of its own, each with its energy gap (a
    fraction of the chosen energy) and :func:`surface_disagreement_mm` from the chosen surface
    (finalists carry their camera-frame ``points``)."""
    alternatives = []
    for finalist in finalists:
        turn = turn_between_deg(finalist["in_plane_deg"], chosen["in_plane_deg"])
        gap = (finalist["energy"] - chosen["energy"]) / max(chosen["energy"], np.finfo(float).tiny)
        if turn > DISTINCT_TURN_DEG and gap <= ALTERNATIVE_ENERGY_SHARE:
            alternatives.append({"candidate": finalist["candidate"], "in_plane_deg": finalist["in_plane_deg"],
                                 "turn_deg": float(turn), "energy_gap": float(gap),
                                 "surface_disagreement_mm": surface_disagreement_mm(chosen["points"],
                                                                                    finalist["points"])})
    return alternatives


def _levenberg_marquardt(residuals, x0, lower, upper, steps, prior_weights, robust_scale, max_iterations,
                         tolerance=1e-5, n_plain=0, jacobian=None):
    """Minimise ``sum rho(r(x)) + 1/2 sum prior_weights x^2`` within bounds, rho the Geman-McClure loss
    ``c^2 / 2 r^2 / (c^2 + r^2)`` (IRLS weights ``1 / (1 + r^2 / c^2)^2``; a redescending loss: a
    highlight's pull fades instead of staying, as Cauchy's does). The Jacobian is
    ``jacobian(x, r)`` when given, else forward differences with ``steps``. The last ``n_plain``
    residuals are no measurements that can be outliers but priors (a told distance): they count
    plainly, ``r^2 / 2``. Returns (x, energy, iterations)."""
    c2 = robust_scale**2

    def energy(r, x):
        robust, plain = r[:len(r) - n_plain], r[len(r) - n_plain:]
        return (0.5 * c2 * np.sum(robust * robust / (c2 + robust * robust)) + 0.5 * np.sum(plain * plain)
                + 0.5 * np.sum(prior_weights * x * x))

    x = np.clip(np.asarray(x0, dtype=np.float64), lower, upper)
    r = residuals(x)
    current = energy(r, x)
    damping = 1e-3
    iterations = 0
    for iterations in range(1, max_iterations + 1):
        matrix = _forward_differences(residuals, x, r, steps, upper) if jacobian is None else jacobian(x, r)
        weights = 1.0 / (1.0 + r * r / c2) ** 2
        weights[len(r) - n_plain:] = 1.0
        normal = matrix.T @ (weights[:, None] * matrix) + np.diag(prior_weights)
        gradient = matrix.T @ (weights * r) + prior_weights * x
        improved = False
        for _ in range(10):
            step = np.linalg.solve(normal + damping * np.diag(np.diag(normal) + 1e-12), -gradient)
            candidate = np.clip(x + step, lower, upper)
            candidate_r = residuals(candidate)
            candidate_energy = energy(candidate_r, candidate)
            if candidate_energy < current:
                improved = True
                damping = max(damping / 3.0, 1e-7)
                break
            damping *= 4.0
        if not improved:
            break
        gain = current - candidate_energy
        x, r, current = candidate, candidate_r, candidate_energy
        if gain < tolerance * current:
            break
    return x, float(current), iterations


def _forward_differences(residuals, x, r, steps, upper, columns=None):
    """Forward-difference Jacobian of ``residuals`` at ``x`` (``r = residuals(x)``) for ``columns``
    (default all), stepping back where a step would cross ``upper``."""
    columns = range(len(x)) if columns is None else columns
    matrix = np.empty((len(r), len(columns)))
    for j, i in enumerate(columns):
        moved = x.copy()
        moved[i] += steps[i] if moved[i] + steps[i] <= upper[i] else -steps[i]
        matrix[:, j] = (residuals(moved) - r) / (moved[i] - x[i])
    return matrix


def fit_prior(image, camera: Camera, prior: ShapePrior, distance_mm: float, reflectance: Reflectance,
              mask=None, *, n_modes=20, sd_limit=3.0, prior_weight=1.0, noise_level=0.02,
              robust_scale=(2.0, 1.0, 0.5), distance_sd=0.05, hold_distance_levels=1, levels=DEFAULT_LEVELS,
              candidates=None, pose_options=None, n_finalists=3):
    """Coefficients, pose and albedo of ``prior`` that explain ``image`` (methods DD and AAA).

    Parameters
    ----------
    image : (rows, cols) linear in radiance (any scale); camera : its Camera.
    prior : ShapePrior. distance_mm : working distance (depth of the prior's reference point), +-10 %.
    reflectance : the model assumed (its albedo is estimated, the given one ignored).
    mask : tooth pixels (default :func:`tooth_mask`); the image is zero outside.
    n_modes : leading modes solved for (at most the model's). sd_limit : |w| bound (SD units).
    prior_weight : weight of the Gaussian prior 1/2 |w|^2 against the image term.
    noise_level : image residual (fraction of the 99.5th percentile of the tooth) of unit weight.
    robust_scale : Geman-McClure scale in units of noise_level: one for all levels or one per level.
        Shrinking it from level to level (graduated non-convexity) lets the coarse levels see the
        whole tooth while the fine ones reject what the model cannot explain (highlights, fillings).
    distance_sd : uncertainty of ``distance_mm`` as a fraction; the depth of the reference point is
        held to it by one residual ``(depth - distance_mm) / (distance_sd distance_mm)``, counted as a
        Gaussian prior (squared, not robustly: a told distance is no outlier to be rejected). The
        image fixes the distance only weakly (a farther tooth with a brighter albedo and slightly
        other coefficients looks almost the same), so the told distance settles that direction.
    hold_distance_levels : the leading levels that hold the depth at ``distance_mm``. The blurred
        coarse image cannot tell a nearer tooth from a smaller one, while its broad robust scale
        still counts highlights, which a nearer, tilted tooth explains: left free there, the depth
        ran off to where the finer levels no longer find their way back.
    levels : coarse-to-fine (blur px, grid stride, modes or None, iterations) per level.
    candidates : list of (Pose, metric) to start from; default :func:`estimate_pose`.
    pose_options : keyword arguments of :func:`estimate_pose`.
    n_finalists : the candidates with the lowest coarse-level energies that go through all levels;
        the lowest final energy wins (the coarse level alone confuses near-symmetric turns).

    Returns
    -------
    coefficients (k,), pose (Pose), albedo (image counts x mm^2), params (dict)
    """
    started = time.perf_counter()
    scales = np.atleast_1d(np.asarray(robust_scale, dtype=np.float64))
    if len(scales) not in (1, len(levels)):
        raise ValueError(f"robust_scale: one value or one per level ({len(levels)}), got {len(scales)}")
    scales = np.broadcast_to(scales, (len(levels),))
    image = np.asarray(image, dtype=np.float64)
    mask = tooth_mask(image) if mask is None else np.asarray(mask, dtype=bool)
    brightness_scale = float(np.percentile(image[mask], 99.5))
    normalised = np.where(mask, image, 0.0) / brightness_scale
    if candidates is None:
        candidates = estimate_pose(normalised, camera, prior, distance_mm, reflectance, mask=mask,
                                   **(pose_options or {}))
    pose_seconds = time.perf_counter() - started
    n_modes = int(min(n_modes, prior.model.n_components_))
    model = _GridImageModel(prior, camera, reflectance, n_modes)
    pivot_tooth = prior.reference_point
    n_pose = 7
    # the albedo is gain_reference * exp(x[-1]); gain_reference is set from the first start
    lower = np.concatenate([np.full(n_modes, -sd_limit), [-0.6] * 3, [-0.25 * distance_mm] * 3, [-3.0]])
    upper = -lower
    gain_reference = None
    # no steps for the coefficients: their columns come from the chain rule (POINTWISE_STEPS)
    steps = np.concatenate([np.full(n_modes, np.nan), [STEP_ROTATION] * 3, [STEP_TRANSLATION] * 3,
                            [STEP_GAIN]])
    prior_weights = np.concatenate([np.full(n_modes, float(prior_weight)), np.zeros(n_pose)])


    def solve_level(index, base_pose, x0):
        blur, stride, level_modes, iterations = levels[index]
        active = n_modes if level_modes is None else min(int(level_modes), n_modes)
        model.select(stride)
        observed_image = ndimage.gaussian_filter(normalised, blur) if blur > 0 else normalised
        pivot = base_pose.apply(pivot_tooth)
        free = np.concatenate([np.arange(active), n_modes + np.arange(n_pose)])
        if index < hold_distance_levels:  # the depth of the reference point stays the told distance
            free = free[free != n_modes + 5]

        def unpack(x):
            pose = base_pose.perturbed(x[n_modes:n_modes + 3], x[n_modes + 3:n_modes + 6], pivot=pivot)
            return x[:n_modes], pose, gain_reference * np.exp(x[-1])

        if x0 is None:
            x0 = np.zeros(n_modes + n_pose)
        nonlocal gain_reference
        if gain_reference is None:  # albedo from the mean shape: the median ratio is robust to highlights
            gain_reference = 1.0
            observed, predicted = model.observed_predicted(*unpack(x0), observed_image)
            lit = predicted > 0
            gain_reference = float(np.median(observed[lit] / predicted[lit]))

        def residuals(x_free):
            x = x0.copy()
            x[free] = x_free
            coefficients, pose, gain = unpack(x)
            depth = pose.apply(pivot_tooth)[2]
            return np.append(model.differences(coefficients, pose, gain, observed_image) / noise_level,
                             (depth - distance_mm) / (distance_sd * distance_mm))

        def jacobian(x_free, r):
            # the coefficients' columns by the chain rule, the pose's and albedo's by differences;
            # the told distance's residual (last) does not depend on the shape
            x = x0.copy()
            x[free] = x_free
            coefficients, pose, gain = unpack(x)
            shape = np.zeros((len(r), active))
            shape[:-1] = model.coefficient_jacobian(coefficients, pose, gain, observed_image, active,
                                                    base=r[:-1] * noise_level) / noise_level
            others = _forward_differences(residuals, x_free, r, steps[free], upper[free],
                                          columns=range(active, len(free)))
            return np.hstack([shape, others])

        x_free, level_energy, level_iterations = _levenberg_marquardt(
            residuals, x0[free], lower[free], upper[free], steps[free], prior_weights[free],
            scales[index], iterations, n_plain=1, jacobian=jacobian)
        x = x0.copy()
        x[free] = x_free
        coefficients, pose, gain = unpack(x)
        # the next level linearises about the new pose: carry it, reset the pose increments
        carried = x.copy()
        carried[n_modes:n_modes + 6] = 0.0
        return pose, carried, level_energy, level_iterations, len(model.points_index)

    trials = [(solve_level(0, pose, None), metric) for pose, metric in candidates]
    order = np.argsort([trial[2] for trial, _ in trials], kind="stable")
    finalists = []
    for rank in order[:max(1, int(n_finalists))]:
        pose, x, level_energy, level_iterations, n_points = trials[rank][0]
        history = [{"level": 0, "energy": level_energy, "iterations": level_iterations, "points": n_points}]
        for index in range(1, len(levels)):
            pose, x, level_energy, level_iterations, n_points = solve_level(index, pose, x)
            history.append({"level": index, "energy": level_energy, "iterations": level_iterations,
                            "points": n_points})
        finalists.append({"candidate": int(rank), "pose": pose, "x": x, "energy": level_energy, "history": history,
                          "in_plane_deg": in_plane_deg(pose), "points": model.geometry(x[:n_modes], pose)[0]})
    chosen = min(finalists, key=lambda finalist: finalist["energy"])
    pose, x, history = chosen["pose"], chosen["x"], chosen["history"]
    margin = pose_margin(chosen, finalists)
    solved_distance = float(pose.apply(pivot_tooth)[2])
    departure = (solved_distance - distance_mm) / distance_mm
    alternatives = turned_alternatives(chosen, finalists)
    coefficients = x[:n_modes]
    params = {"reflectance": reflectance.params(), "distance_mm": float(distance_mm), "n_modes": n_modes,
              "sd_limit": float(sd_limit), "prior_weight": float(prior_weight), "noise_level": float(noise_level),
              "robust_scale": [float(scale) for scale in scales], "distance_sd": float(distance_sd),
              "hold_distance_levels": int(hold_distance_levels), "solved_distance_mm": solved_distance,
              "distance_departure": departure, "distance_tolerance": DISTANCE_TOLERANCE_SD * distance_sd,
              "distance_outside_told": bool(abs(departure) > DISTANCE_TOLERANCE_SD * distance_sd),
              "levels": [list(level) for level in levels],
              "pose_options": dict(pose_options or {}), "n_pose_candidates": len(candidates),
              "candidates": [{"energy": trial[2], "mi_metric": metric} for trial, metric in trials],
              "n_finalists": len(finalists), "chosen_candidate": chosen["candidate"],
              "finalists": [{"candidate": f["candidate"], "energy": f["energy"],
                             "in_plane_deg": f["in_plane_deg"]} for f in finalists],
              "pose_margin": margin, "pose_margin_min": POSE_MARGIN_MIN,
              "pose_ambiguous": bool(margin is not None and margin < POSE_MARGIN_MIN),
              "alternatives": alternatives, "alternative_energy_share": ALTERNATIVE_ENERGY_SHARE,
              "surface_disagreement_mm": SURFACE_DISAGREEMENT_MM,
              "surface_ambiguous": any(a["surface_disagreement_mm"] > SURFACE_DISAGREEMENT_MM
                                       for a in alternatives),
              "history": history, "brightness_scale": brightness_scale,
              "fd_steps": {"point_height_mm": POINTWISE_STEPS[0], "point_slope": POINTWISE_STEPS[1],
                           "rotation_rad": STEP_ROTATION,
                           "translation_mm": STEP_TRANSLATION, "log_albedo": STEP_GAIN},
              "pose_seconds": pose_seconds, "seconds": time.perf_counter() - started}
    return coefficients, pose, float(gain_reference * np.exp(x[-1]) * brightness_scale), params


# ---- the one entry point ------------------------------------------------------------------------------
def check_inputs(image, camera: Camera, prior: ShapePrior | None, distance_mm: float, mask, source="image"):
    """One-line :class:`ReconstructionInputError` for what no method can use; returns the mask."""
    image = np.asarray(image)
    if image.shape != camera.shape:
        raise ReconstructionInputError(f"{source}: {image.shape[1]} x {image.shape[0]} pixels, the camera is "
                                       f"{camera.width} x {camera.height}")
    mask = tooth_mask(image) if mask is None else np.asarray(mask, dtype=bool)
    if mask.shape != image.shape:
        raise ReconstructionInputError(f"mask: shape {mask.shape} differs from the image's {image.shape}")
    if not mask.any() or not np.any(image[mask] > 0):
        raise ReconstructionInputError(f"{source}: the mask is empty (no tooth pixels)")
    if prior is not None:
        low, high = prior.distance_range(camera)
        if not low <= distance_mm <= high:
            raise ReconstructionInputError(f"distance {distance_mm:g} mm is outside the prior's range "
                                           f"{low:.1f}-{high:.1f} mm for this camera")
    elif not distance_mm > 0:
        raise ReconstructionInputError(f"distance {distance_mm:g} mm: must be positive")
    return mask


def _grid_coverage(prior: ShapePrior, camera: Camera, pose: Pose, mask) -> float:
    """Fraction of the mask's pixels inside the prior's grid projected with ``pose``."""
    from skimage.draw import polygon

    corners = camera.project(pose.apply(prior.grid_corners()))
    inside = np.zeros(mask.shape, dtype=bool)
    rows, cols = polygon(corners[:, 1], corners[:, 0], shape=mask.shape)
    inside[rows, cols] = True
    return float((inside & mask).sum() / mask.sum())


def reconstruct(image, camera: Camera, prior: ShapePrior | None, method: str, distance_mm: float, mask=None,
                reflectance: Reflectance | None = None, source="image", **options) -> Reconstruction:
    """A tooth surface from one image by method ``aaa``, ``dd`` (with ``prior``) or ``b``.

    ``options`` go to :func:`fit_prior` (AAA, DD) or :func:`shapemodel.sfs.sfs_without_prior` (B).
    B places its surface in the tooth frame only when a prior is given (pose by :func:`estimate_pose`).
    """
    started = time.perf_counter()
    if method not in METHODS:
        raise ReconstructionInputError(f"method: {method!r} is not one of {', '.join(METHODS)}")
    image = np.asarray(image, dtype=np.float64)
    mask = check_inputs(image, camera, prior, distance_mm, mask, source)
    reflectance = default_reflectance(method) if reflectance is None else reflectance
    if method == "b":
        from .sfs import sfs_without_prior

        result = sfs_without_prior(image, camera, mask, distance_mm, reflectance, **options)
        mesh_camera = result.depth.to_mesh()
        albedo, coefficients, params = result.albedo, np.zeros(0), result.params
        pose = None
        if prior is not None:
            brightness = np.where(mask, image, 0.0) / np.percentile(image[mask], 99.5)
            pose = estimate_pose(brightness, camera, prior, distance_mm, reflectance, mask=mask)[0][0]
        mesh_tooth = None if pose is None else trimesh.Trimesh(pose.apply_inverse(mesh_camera.vertices),
                                                               mesh_camera.faces, process=False)
        hm = None if pose is None else to_tooth_height_map(mesh_camera, pose, prior.grid)
        shown = render(mesh_camera, camera, Pose(np.eye(3), np.zeros(3)), _with_albedo(reflectance, albedo))
    else:
        if prior is None:
            raise ReconstructionInputError(f"method {method}: needs a prior")
        if prior.model_type not in PRIOR_TYPES[method]:
            raise ReconstructionInputError(f"method {method}: needs a {' or '.join(PRIOR_TYPES[method])} prior, "
                                           f"the prior is {prior.model_type}")
        coefficients, pose, albedo, params = fit_prior(image, camera, prior, distance_mm, reflectance, mask,
                                                       **options)
        coverage = _grid_coverage(prior, camera, pose, mask)
        if coverage < MIN_GRID_COVERAGE:
            raise ReconstructionInputError(f"prior: its grid covers only {coverage:.0%} of the tooth's pixels "
                                           f"in the {source} (a prior of a larger tooth type is needed)")
        params["grid_coverage"] = coverage
        hm = prior.height_map(coefficients)
        mesh_tooth = height_map_to_mesh(hm)
        mesh_camera = height_map_to_camera_mesh(hm, pose)
        shown = render(hm, camera, pose, _with_albedo(reflectance, albedo))
    residual = np.where(mask & shown.mask, image - shown.image, np.nan)
    params = {**params, "method": method, "camera": camera.to_dict(), "mask_pixels": int(mask.sum()),
              "residual_rms": float(np.sqrt(np.nanmean(residual**2))) if np.isfinite(residual).any() else None,
              "total_seconds": time.perf_counter() - started}
    return Reconstruction(method=method, mesh_camera=mesh_camera, mesh_tooth=mesh_tooth, height_map=hm,
                          coefficients=np.asarray(coefficients, dtype=np.float64), pose=pose, albedo=albedo,
                          rendering=shown.image, depth=shown.depth, residual=residual, mask=mask, params=params)


def _with_albedo(reflectance: Reflectance, albedo: float) -> Reflectance:
    from dataclasses import replace

    return replace(reflectance, albedo=float(albedo))
