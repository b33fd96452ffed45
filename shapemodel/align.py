"""Rigid (optionally similarity) alignment of tooth and jaw surfaces.

The pipeline for one pair is: moment initialisation (centroids and principal axes matched, every
sign-consistent axis flip tried), then open3d ICP over a coarse-to-fine schedule of maximum
correspondence distances, then - only when ``scaling=True`` - an explicit Umeyama step that adds
a uniform scale on closest-point correspondences. Among the initial candidates the one with the
smallest mean surface distance after refinement wins, so the choice does not depend on luck.

A group is aligned to its first member, or to a mean shape re-estimated a few times (generalised
Procrustes with ICP correspondences). Fitting one member to another cannot tell a tooth from the same
tooth turned a quarter or half turn about its long axis when the two differ (a crown deeper than wide
against one wider than deep, splayed roots against parallel ones), so every member's turn is then
chosen against the group's mean shape, which no single member's oddities dominate.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
import trimesh

from dentdb.execution import map_ordered

from .distances import MeshQuery, as_trimesh, sample_surface, surface_distances

#: Sign patterns applied to the principal axes that keep a right-handed frame (proper rotations).
AXIS_FLIPS = ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1))
#: Default coarse-to-fine correspondence distances as fractions of the target's RMS radius.
SCHEDULE_FRACTIONS = (0.5, 0.25, 0.1, 0.05)
#: Initial candidates whose mean distance after the screening ICP (coarsest stage) exceeds this
#: multiple of the best one are dropped.
CANDIDATE_KEEP_RATIO = 1.5
#: Candidates that keep the skewness-resolved axis signs; a flipped candidate replaces the best of
#: them only when its mean surface distance is lower by more than FLIP_MARGIN (relative).
UNFLIPPED = ("moments+1+1+1", "centroids", "identity", "given")
FLIP_MARGIN = 0.1
#: Source samples used to screen the initial candidates (the samples are in random order).
SCREEN_POINTS = 500
#: Quarter turn about the first (long) principal axis: the second and third axes swapped. Near-equal
#: second and third variances (a crown about as wide as deep) leave them in either order.
QUARTER_TURN = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
#: The first two axes swapped (the third reversed: a proper rotation), tried when either shape's
#: first two variances are within VARIANCE_TIE: a deciduous molar's splayed roots make its
#: mesiodistal extent about as large as its long axis, in either order.
SWAP_FIRST = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
VARIANCE_TIE = 1.5
#: Rounds of re-choosing each group member's turn against the mean shape (`align_group`).
MAX_TURN_ROUNDS = 3
#: Source samples and leading `SCHEDULE_FRACTIONS` stages of those turn choices: a wrong turn is
#: off by far more than the finer stages resolve, and the turned members are re-registered in full.
TURN_POINTS, TURN_STAGES = 1000, 3


# ----------------------------------------------------------------------------------------------
# Moments
@dataclass
class MomentFrame:
    """Centroid and principal axes of a surface (area-weighted) or point set.

    ``axes`` holds unit column vectors ordered by decreasing variance and forms a right-handed
    frame. Each axis points towards the positive third moment (the long tail of the shape along
    it); when the three signs would make a left-handed frame, the axis whose skewness is least
    significant is flipped. ``skewness`` is the standardised third moment along each final axis.
    """

    centroid: np.ndarray
    axes: np.ndarray
    variances: np.ndarray
    skewness: np.ndarray
    weight: float

    @property
    def matrix(self) -> np.ndarray:
        """4x4 map from frame coordinates to world coordinates."""
        frame = np.eye(4)
        frame[:3, :3] = self.axes
        frame[:3, 3] = self.centroid
        return frame

    @property
    def rms_radius(self) -> float:
        """Root-mean-square distance of the surface from its centroid (mm)."""
        return float(np.sqrt(self.variances.sum()))


def _surface_moments(mesh: trimesh.Trimesh):
    """Exact area-weighted moments of a triangle surface about its centroid.

    Over a triangle with vertices v_i, E[x] = mean(v_i) and E[x x^T] = (sum v_i v_i^T + s s^T)/12
    with s = sum v_i; for a linear function with vertex values p_i, E[p^3] = h3(p)/10 where h3 is
    the complete homogeneous symmetric polynomial of degree 3.
    """
    tri = np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces)]
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = areas.sum()
    if not total > 0:
        raise ValueError("mesh: total surface area is zero")
    centroid = (areas[:, None] * tri.mean(axis=1)).sum(axis=0) / total
    tri = tri - centroid
    s = tri.sum(axis=1)
    second = (np.einsum("f,fvi,fvj->ij", areas, tri, tri) + np.einsum("f,fi,fj->ij", areas, s, s))
    second /= 12.0 * total

    def third_moments(directions):
        p = tri @ directions  # (faces, 3 vertices, directions)
        p1, p2, p3 = p.sum(axis=1), (p ** 2).sum(axis=1), (p ** 3).sum(axis=1)
        h3 = (p1 ** 3 + 3.0 * p1 * p2 + 2.0 * p3) / 6.0
        return areas @ h3 / (10.0 * total)

    return centroid, second, third_moments, float(total)


def _point_moments(points: np.ndarray):
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 4:
        raise ValueError(f"points: expected an (N>=4, 3) array, got shape {points.shape}")
    centroid = points.mean(axis=0)
    centred = points - centroid
    second = centred.T @ centred / len(points)
    return centroid, second, lambda d: np.mean((centred @ d) ** 3, axis=0), float(len(points))


def moment_frame(points_or_mesh) -> MomentFrame:
    """Centroid and sign-resolved principal axes of a mesh surface or an (N, 3) point array.

    Parameters
    ----------
    points_or_mesh : trimesh.Trimesh or ndarray (N, 3)
        A mesh is weighted by triangle area (exact integrals, independent of tessellation);
        points are weighted equally.

    Returns
    -------
    MomentFrame
    """
    if isinstance(points_or_mesh, trimesh.Trimesh):
        centroid, second, third_moments, weight = _surface_moments(as_trimesh(points_or_mesh))
    else:
        centroid, second, third_moments, weight = _point_moments(points_or_mesh)
    variances, vectors = np.linalg.eigh(second)
    order = np.argsort(variances)[::-1]
    variances, vectors = np.clip(variances[order], 0.0, None), vectors[:, order]
    skew = np.asarray(third_moments(vectors), dtype=np.float64)
    skew /= np.maximum(variances, 1e-300) ** 1.5
    signs = np.where(skew < 0, -1.0, 1.0)
    if np.linalg.det(vectors * signs) < 0:
        weakest = int(np.argmin(np.abs(skew)))
        signs[weakest] *= -1.0
    axes = vectors * signs
    return MomentFrame(centroid=centroid, axes=axes, variances=variances, skewness=skew * signs,
                       weight=weight)


# ----------------------------------------------------------------------------------------------
# Transforms
def similarity_from_points(source_points, target_points, scaling: bool = False) -> np.ndarray:
    """Least-squares rigid or similarity transform mapping paired points (Umeyama 1991).

    Returns the 4x4 matrix T with T @ [source; 1] ~ [target; 1]; with ``scaling`` the upper 3x3 is
    s R with the closed-form optimal uniform scale s, otherwise a pure rotation.
    """
    src = np.asarray(source_points, dtype=np.float64)
    dst = np.asarray(target_points, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"source_points/target_points: need two (N>=3, 3) arrays of equal shape, "
                         f"got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    u, sigma, vt = np.linalg.svd(xd.T @ xs / len(src))
    d = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[2] = -1.0
    rotation = u @ np.diag(d) @ vt
    scale = float((sigma * d).sum() / np.mean((xs ** 2).sum(axis=1))) if scaling else 1.0
    transform = np.eye(4)
    transform[:3, :3] = scale * rotation
    transform[:3, 3] = mu_d - scale * rotation @ mu_s
    return transform


def apply_transform(transform: np.ndarray, points) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points."""
    points = np.asarray(points, dtype=np.float64)
    return points @ transform[:3, :3].T + transform[:3, 3]


def transform_mesh(mesh: trimesh.Trimesh, transform: np.ndarray) -> trimesh.Trimesh:
    """A transformed copy of `mesh` (faces and vertex order kept; winding fixed for reflections)."""
    faces = np.asarray(mesh.faces)
    if np.linalg.det(transform[:3, :3]) < 0:
        faces = faces[:, ::-1]
    return trimesh.Trimesh(apply_transform(transform, mesh.vertices), faces, process=False)


def transform_scale(transform: np.ndarray) -> float:
    """Uniform scale of a similarity transform."""
    return float(np.cbrt(abs(np.linalg.det(transform[:3, :3]))))


def rotation_angle_deg(rotation: np.ndarray) -> float:
    """Angle (degrees) of a 3x3 rotation matrix, robust near 0 and 180 degrees."""
    cos = np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))


# ----------------------------------------------------------------------------------------------
# Pairwise registration
@dataclass
class Registration:
    """Result of `rigid_register`.

    Attributes
    ----------
    transform : (4, 4) ndarray
        Maps source coordinates onto the target (upper 3x3 = scale * rotation).
    scale : float
        Uniform scale (1.0 unless ``scaling=True``).
    fitness : float
        Fraction of source sample points with a target point within the final correspondence
        distance.
    inlier_rmse : float
        RMS distance (mm) of those inlier pairs as measured by ICP.
    mean_distance : float
        Mean distance (mm) from the transformed source samples to the target triangles; the score
        used to pick the best initial candidate.
    iterations : int
        Counted ICP (and Umeyama) iterations of the winning candidate over the whole schedule,
        after the candidate screening.
    init_transform : (4, 4) ndarray
        The winning initial transform.
    init_candidate : str
        Which initial candidate won (e.g. ``"moments+1+1+1"``, ``"identity"``).
    params : dict
        Every parameter that shaped the result.
    """

    transform: np.ndarray
    scale: float
    fitness: float
    inlier_rmse: float
    mean_distance: float
    iterations: int
    init_transform: np.ndarray
    init_candidate: str
    params: dict = field(default_factory=dict)

    def apply(self, mesh: trimesh.Trimesh) -> trimesh.Trimesh:
        """The mesh moved by this registration."""
        return transform_mesh(mesh, self.transform)


def _point_cloud(points, normals=None) -> o3d.geometry.PointCloud:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points)))
    if normals is not None:
        cloud.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals))
    return cloud


def _sample_with_normals(mesh: trimesh.Trimesh, query: MeshQuery, n_points: int, seed: int):
    points = sample_surface(mesh, n_points, seed)
    _, faces = query.closest_points(points)
    return points, query.face_normals[faces]


def _turn_about_axis(frame: MomentFrame, quarters: int) -> np.ndarray:
    """4x4 turn by `quarters` quarter turns about the frame's first axis through its centroid."""
    turn = np.eye(4)
    turn[:3, :3] = np.linalg.matrix_power(QUARTER_TURN, quarters % 4)
    return frame.matrix @ turn @ np.linalg.inv(frame.matrix)


def _initial_candidates(init, frame_s: MomentFrame, frame_t: MomentFrame, scaling: bool,
                        turns: bool) -> list[tuple[str, np.ndarray]]:
    """Initial transforms to refine: user matrix (and its quarter turns about the target's long
    axis when `turns`), identity, or moment matches (sign flips, quarter turns, first two axes
    swapped when their variances tie) + centroid shift."""
    if isinstance(init, np.ndarray) or (isinstance(init, (list, tuple)) and len(init) == 4):
        matrix = np.asarray(init, dtype=np.float64)
        if matrix.shape != (4, 4):
            raise ValueError(f"init: a matrix must be 4x4, got shape {matrix.shape}")
        if not turns:
            return [("given", matrix)]
        return [("given", matrix)] + [(f"given+{90 * q}deg", _turn_about_axis(frame_t, q) @ matrix)
                                      for q in (1, 2, 3)]
    if init == "identity":
        return [("identity", np.eye(4))]
    if init != "moments":
        raise ValueError(f"init: expected 'moments', 'identity' or a 4x4 matrix, got {init!r}")
    scale = frame_t.rms_radius / frame_s.rms_radius if scaling else 1.0
    to_source_frame = np.linalg.inv(frame_s.matrix)
    candidates = []
    orders = [(np.eye(3), ""), (QUARTER_TURN, "+90deg")]
    if any(f.variances[0] < VARIANCE_TIE * f.variances[1] for f in (frame_s, frame_t)):
        orders += [(SWAP_FIRST, "+swap"), (QUARTER_TURN @ SWAP_FIRST, "+swap+90deg")]
    for quarter, suffix in orders:
        for flip in AXIS_FLIPS:
            linear = np.eye(4)
            linear[:3, :3] = scale * quarter @ np.diag(flip)
            name = "moments" + "".join("+1" if f > 0 else "-1" for f in flip) + suffix
            candidates.append((name, frame_t.matrix @ linear @ to_source_frame))
    # Shapes already in a common orientation (e.g. tooth frames) only need their centroids matched;
    # near-equal principal variances make the moment axes unreliable there.
    shift = np.eye(4)
    shift[:3, :3] *= scale
    shift[:3, 3] = frame_t.centroid - scale * frame_s.centroid
    candidates.append(("centroids", shift))
    return candidates


def _icp_schedule(source_cloud, target_cloud, init, schedule, estimation, max_iterations,
                  tolerance, probe_points):
    """One ICP iteration per call, so convergence is judged on the transform increment itself.

    A stage ends when an iteration moves every probe point (the source's bounding-box corners) by
    less than ``tolerance`` times the stage's correspondence distance, or when it returns to the
    pose of two iterations before (a correspondence set flipping back and forth).
    """
    criteria = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=1)
    transform, iterations = np.array(init, dtype=np.float64), 0
    for distance in schedule:
        before = apply_transform(transform, probe_points)
        previous = before
        for _ in range(max_iterations):
            result = o3d.pipelines.registration.registration_icp(
                source_cloud, target_cloud, float(distance), transform, estimation, criteria)
            iterations += 1
            transform = np.array(result.transformation)
            now = apply_transform(transform, probe_points)
            limit = tolerance * distance
            if (len(result.correspondence_set) < 3 or np.abs(now - before).max() < limit
                    or np.abs(now - previous).max() < limit):
                break
            previous, before = before, now
    return transform, iterations


def _umeyama_refine(source_points, target_query, transform, max_distance, max_iterations,
                    tolerance):
    """Similarity ICP: closest points on the target triangles, then a closed-form Umeyama step."""
    iterations = 0
    for _ in range(max_iterations):
        moved = apply_transform(transform, source_points)
        closest, _ = target_query.closest_points(moved)
        inliers = np.linalg.norm(closest - moved, axis=1) < max_distance
        if inliers.sum() < 3:
            break
        updated = similarity_from_points(source_points[inliers], closest[inliers], scaling=True)
        iterations += 1
        change = np.abs(apply_transform(updated, source_points) - moved).max()
        transform = updated
        if change < tolerance * max_distance:
            break
    return transform, iterations


def correspondence_schedule(target_frame: MomentFrame, max_correspondence_mm=None) -> tuple[float, ...]:
    """The coarse-to-fine ICP distances (mm): given ones, or fractions of the target's RMS radius."""
    if max_correspondence_mm is None:
        radius = target_frame.rms_radius
        return tuple(float(f * radius) for f in SCHEDULE_FRACTIONS)
    schedule = tuple(float(d) for d in np.atleast_1d(max_correspondence_mm))
    if not schedule or min(schedule) <= 0:
        raise ValueError(f"max_correspondence_mm: need positive distances, got {max_correspondence_mm}")
    return schedule


def _screen(candidates, source_points, target_cloud, distance, estimation, max_iterations, score):
    """Every candidate start through the coarsest stage on a subsample of the source, in open3d's
    own (fast, uncounted) loop: a wrong flip is obvious there and would cost the most iterations
    later. Returns (score, name, start, transform), unflipped candidates first."""
    criteria = o3d.pipelines.registration.ICPConvergenceCriteria(
        relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=max_iterations)
    cloud = _point_cloud(source_points[:SCREEN_POINTS])
    screened = []
    for name, start in candidates:
        result = o3d.pipelines.registration.registration_icp(cloud, target_cloud, distance, start,
                                                             estimation, criteria)
        transform = np.array(result.transformation)
        screened.append((score(transform), name, start, transform))
    # unflipped first, so that a flipped one screening into the same pose is the one dropped
    screened.sort(key=lambda c: (c[1] not in UNFLIPPED, c[0]))
    return screened


def _distinct_survivors(screened, probe_points, distance):
    """The screened candidates close to the best (unflipped ones always), each pose once."""
    best = min(c[0] for c in screened)
    survivors = []
    for candidate in screened:
        pose = apply_transform(candidate[3], probe_points)
        close = candidate[0] <= CANDIDATE_KEEP_RATIO * best + 1e-9
        if (close or candidate[1] in UNFLIPPED) and all(
                np.abs(pose - apply_transform(s[3], probe_points)).max() > 0.1 * distance
                for s in survivors):
            survivors.append(candidate)
    return survivors


def _best_candidate(refined, flip_margin):
    """The refined candidate to keep. Near-symmetric shapes (a molar turned 180 degrees about
    its long axis) fit almost equally well flipped; the skewness-resolved axes decide unless a
    flip fits clearly better (by `flip_margin`, relative)."""
    best = min(refined, key=lambda c: c[0])
    unflipped = [c for c in refined if c[1] in UNFLIPPED]
    if unflipped and best[1] not in UNFLIPPED:
        best_unflipped = min(unflipped, key=lambda c: c[0])
        if best[0] > (1.0 - flip_margin) * best_unflipped[0]:
            best = best_unflipped
    return best


def rigid_register(source: trimesh.Trimesh, target: trimesh.Trimesh, init="moments",
                   method: str = "point_to_plane", scaling: bool = False,
                   max_correspondence_mm=None, n_points: int = 3000, max_iterations: int = 40,
                   tolerance: float = 1e-3, seed: int = 0, turns: bool = False,
                   flip_margin: float = FLIP_MARGIN) -> Registration:
    """Register `source` onto `target` by ICP with a moment-based start.

    Parameters
    ----------
    source, target : trimesh.Trimesh
        Surfaces in mm (any common frame, e.g. LPS).
    init : {"moments", "identity"} or (4, 4) array
        ``"moments"`` tries the four proper sign patterns of the matched principal axes, each also
        a quarter turn about the first axis (second and third axes swapped) and, when either
        shape's first two variances are within `VARIANCE_TIE`, with the first two axes swapped,
        plus a centroid-only shift and keeps the candidate with the smallest mean surface distance after refinement; a
        candidate with flipped or swapped axes must beat the skewness-resolved ones by
        `flip_margin` (near-symmetric shapes). ``"identity"`` is plain ICP from the current pose.
    method : {"point_to_plane", "point_to_point"}
        open3d transformation estimation.
    scaling : bool
        Add a uniform scale: the moment start matches RMS radii, and after the rigid ICP schedule
        an explicit similarity step (Umeyama's closed form on closest points of the target
        triangles) is iterated to convergence.
    max_correspondence_mm : float or sequence of float, optional
        Coarse-to-fine maximum correspondence distances; default `SCHEDULE_FRACTIONS` times the
        target's RMS radius.
    n_points : int
        Area-uniform samples of the source (the target gets three times as many, with normals).
    max_iterations : int
        ICP iterations per schedule stage.
    tolerance : float
        A stage stops when one iteration moves the points by less than ``tolerance`` times the
        stage's correspondence distance.
    seed : int
        Seed of the surface sampling.
    turns : bool
        With a given matrix: also try it followed by one, two and three quarter turns about the
        target's first principal axis (through its centroid).
    flip_margin : float
        Relative margin by which a flipped, swapped or turned candidate must fit better than the
        skewness-resolved (or given) one to win; 0 keeps the best fit.

    Returns
    -------
    Registration
    """
    source, target = as_trimesh(source, "source"), as_trimesh(target, "target")
    estimations = {
        "point_to_plane": o3d.pipelines.registration.TransformationEstimationPointToPlane,
        "point_to_point": o3d.pipelines.registration.TransformationEstimationPointToPoint}
    if method not in estimations:
        raise ValueError(f"method: expected one of {sorted(estimations)}, got {method!r}")
    if n_points < 10:
        raise ValueError(f"n_points: need at least 10 samples, got {n_points}")
    use_moments = isinstance(init, str) and init == "moments"
    frame_t = (moment_frame(target) if use_moments or turns or max_correspondence_mm is None
               else None)
    frame_s = moment_frame(source) if use_moments else None
    schedule = correspondence_schedule(frame_t, max_correspondence_mm)
    source_points = sample_surface(source, n_points, seed)
    target_query = MeshQuery(target)
    target_points, target_normals = _sample_with_normals(target, target_query, 3 * n_points,
                                                         seed + 1)
    source_cloud = _point_cloud(source_points)
    target_cloud = _point_cloud(target_points, target_normals)
    estimation = estimations[method]()
    probe_points = trimesh.bounds.corners(source.bounds)

    def score(transform):
        return float(target_query.distance(apply_transform(transform, source_points)).mean())

    candidates = _initial_candidates(init, frame_s, frame_t, scaling, turns)
    screened = _screen(candidates, source_points, target_cloud, schedule[0], estimation,
                       max_iterations, score)
    survivors = _distinct_survivors(screened, probe_points, schedule[0])
    refined = []
    for _, name, start, transform in survivors:
        transform, iterations = _icp_schedule(source_cloud, target_cloud, transform, schedule,
                                              estimation, max_iterations, tolerance, probe_points)
        if scaling:
            transform, more = _umeyama_refine(source_points, target_query, transform, schedule[-1],
                                              max_iterations, tolerance)
            iterations += more
        refined.append((score(transform), name, start, transform, iterations))
    distance, name, start, transform, iterations = _best_candidate(refined, flip_margin)
    final = o3d.pipelines.registration.evaluate_registration(
        source_cloud, target_cloud, schedule[-1], transform)
    params = {"init": init if isinstance(init, str) else "given", "method": method,
              "scaling": bool(scaling), "max_correspondence_mm": list(schedule),
              "n_points": int(n_points), "max_iterations": int(max_iterations),
              "tolerance": float(tolerance), "seed": int(seed), "turns": bool(turns),
              "flip_margin": float(flip_margin)}
    return Registration(transform=transform, scale=transform_scale(transform),
                        fitness=float(final.fitness), inlier_rmse=float(final.inlier_rmse),
                        mean_distance=distance, iterations=int(iterations), init_transform=start,
                        init_candidate=name, params=params)


# ----------------------------------------------------------------------------------------------
# Groups
@dataclass
class GroupAlignment:
    """Result of `align_group`.

    Attributes
    ----------
    transforms : (n, 4, 4) ndarray
        Mesh i's coordinates -> the reference frame (the first mesh's frame).
    reference : trimesh.Trimesh
        The first mesh, or the re-estimated mean shape (with the first mesh's triangulation).
    residuals : dict of (n,) ndarrays
        Per mesh after alignment: ``fitness``, ``inlier_rmse_mm``, the symmetric surface
        distances to the reference ``mean_mm``, ``rms_mm``, ``hausdorff_mm``, and ``turned``
        (the mean shape turned it from its pairwise fit, see `align_group`'s `choose_turns`).
    iterations : int
        Mean re-estimation rounds (0 with ``reference="first"``).
    registrations : list of Registration
    params : dict
    """

    transforms: np.ndarray
    reference: trimesh.Trimesh
    residuals: dict
    iterations: int
    registrations: list
    params: dict = field(default_factory=dict)

    def aligned(self, meshes) -> list[trimesh.Trimesh]:
        """The input meshes moved into the reference frame."""
        return [transform_mesh(m, t) for m, t in zip(meshes, self.transforms)]


def _mean_shape(reference: trimesh.Trimesh, aligned: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    """Reference triangulation with each vertex at the mean of its closest points on every shape."""
    vertices = np.asarray(reference.vertices, dtype=np.float64)
    projected = [MeshQuery(mesh).closest_points(vertices)[0] for mesh in aligned]
    return trimesh.Trimesh(np.mean(projected, axis=0), np.asarray(reference.faces), process=False)


def _register(mesh, reference, init=None, **kwargs):
    """One member onto the reference (module level: it runs in worker processes too)."""
    return rigid_register(mesh, reference, **({"init": init} if init is not None else {}), **kwargs)


def _distances(aligned, reference, n_samples):
    return surface_distances(aligned, reference, n_samples=n_samples)


def _choose_turns(meshes, registrations, reference, each, register_kwargs):
    """Every member's quarter turn about the long axis chosen against the group's mean shape.

    Each round builds the mean of the group as aligned and re-registers every member to it from
    its pose and that pose's three quarter turns (coarsely: `TURN_POINTS`, `TURN_STAGES`; the
    best fit wins, no margin), until no member turns or `MAX_TURN_ROUNDS`. A member whose pose
    relative to the first member ends up turned (more than 45 degrees from where the pairwise fit
    put it) is re-registered onto `reference` from the new pose; the others keep their
    registration.

    Returns
    -------
    (registrations, turned)
        The registrations onto `reference`, and per member whether it was turned.
    """
    kwargs = {k: v for k, v in register_kwargs.items() if k != "init"}
    transforms = [r.transform for r in registrations]
    coarse = {**kwargs, "n_points": min(kwargs.get("n_points", TURN_POINTS), TURN_POINTS),
              "turns": True, "flip_margin": 0.0}
    for rounds in range(1, MAX_TURN_ROUNDS + 1):
        mean = _mean_shape(reference, [transform_mesh(m, t) for m, t in zip(meshes, transforms)])
        coarse["max_correspondence_mm"] = correspondence_schedule(
            moment_frame(mean), kwargs.get("max_correspondence_mm"))[:TURN_STAGES]
        to_mean = each(f"turns against the mean (round {rounds})",
                       functools.partial(_register, **coarse),
                       [(m, mean, t) for m, t in zip(meshes, transforms)])
        transforms = [r.transform for r in to_mean]
        if all(r.init_candidate == "given" for r in to_mean):
            break
    # the first member's pose against the mean is the reference's: relative to it, every member
    relative = [np.linalg.solve(transforms[0], t) for t in transforms]
    turned = [k > 0 and rotation_angle_deg(t[:3, :3] @ r.transform[:3, :3].T) > 45.0
              for k, (t, r) in enumerate(zip(relative, registrations))]
    if any(turned):
        again = each("align the turned members", functools.partial(_register, **kwargs),
                     [(m, reference, t) for m, t, x in zip(meshes, relative, turned) if x])
        again = iter(again)
        registrations = [next(again) if x else r for r, x in zip(registrations, turned)]
    return registrations, turned


def align_group(meshes, reference: str = "first", max_mean_iterations: int = 5,
                mean_tolerance_mm: float = 0.01, distance_samples: int = 5000, progress=None,
                execution=None, choose_turns: bool = True, **register_kwargs) -> GroupAlignment:
    """Align every mesh of a group to the first one or to an iteratively re-estimated mean.

    Parameters
    ----------
    meshes : sequence of trimesh.Trimesh
    reference : {"first", "mean"}
        ``"mean"``: after aligning to the first mesh, the mean shape (first mesh's triangulation,
        vertices averaged over closest points on the aligned shapes) replaces the reference and
        every mesh is re-registered from its previous transform, until the mean moves less than
        `mean_tolerance_mm` (max vertex displacement) or `max_mean_iterations` rounds.
    choose_turns : bool
        With three members or more, after the alignment to the first mesh, re-choose each
        member's quarter turn about the long axis against the group's mean shape
        (`_choose_turns`): a fit to the first member alone mixes turns when that member is
        atypical.
    distance_samples : int
        Surface samples per mesh for the residual distances.
    progress : callable, optional
        Called as ``progress(stage, done, total)`` after each mesh of a stage ("align", "align to
        the mean (round k)", "distances"), e.g. to drive a progress bar.
    execution : dentdb.execution.Execution, optional
        Where the per-member registrations run (local processes, a Dask cluster); default: here.
        Each member is one task against the group's reference; results are gathered in order.
    **register_kwargs
        Passed to `rigid_register` (init, method, scaling, max_correspondence_mm, ...).

    Returns
    -------
    GroupAlignment
    """
    meshes = [as_trimesh(m, f"meshes[{i}]") for i, m in enumerate(meshes)]
    if len(meshes) < 1:
        raise ValueError("meshes: the group is empty")
    if reference not in ("first", "mean"):
        raise ValueError(f"reference: expected 'first' or 'mean', got {reference!r}")
    ref_mesh = meshes[0]

    def each(stage, function, arg_tuples):
        report = (lambda done, total: progress(stage, done, total)) if progress else None
        return map_ordered(function, arg_tuples, execution, report)

    registrations = each("align", functools.partial(_register, **register_kwargs),
                         [(m, ref_mesh) for m in meshes])
    register_params = registrations[0].params if registrations else {}
    turned = [False] * len(meshes)
    if choose_turns and len(meshes) > 2:
        registrations, turned = _choose_turns(meshes, registrations, ref_mesh, each,
                                              register_kwargs)
    rounds = 0
    if reference == "mean" and len(meshes) > 1:
        kwargs = {k: v for k, v in register_kwargs.items() if k != "init"}
        for rounds in range(1, max_mean_iterations + 1):
            new_ref = _mean_shape(ref_mesh, [r.apply(m) for r, m in zip(registrations, meshes)])
            shift = np.linalg.norm(new_ref.vertices - ref_mesh.vertices, axis=1).max()
            ref_mesh = new_ref
            registrations = each(f"align to the mean (round {rounds})",
                                 functools.partial(_register, **kwargs),
                                 [(m, ref_mesh, r.transform) for m, r in zip(meshes, registrations)])
            if shift < mean_tolerance_mm:
                break
    distances = each("distances", functools.partial(_distances, n_samples=distance_samples),
                     [(r.apply(m), ref_mesh) for r, m in zip(registrations, meshes)])
    residuals = {
        "fitness": np.array([r.fitness for r in registrations]),
        "inlier_rmse_mm": np.array([r.inlier_rmse for r in registrations]),
        "mean_mm": np.array([d.mean for d in distances]),
        "rms_mm": np.array([d.rms for d in distances]),
        "hausdorff_mm": np.array([d.hausdorff for d in distances]),
        "turned": np.array(turned)}
    params = {"reference": reference, "max_mean_iterations": int(max_mean_iterations),
              "choose_turns": bool(choose_turns),
              "mean_tolerance_mm": float(mean_tolerance_mm),
              "distance_samples": int(distance_samples),
              "register": register_params}
    return GroupAlignment(transforms=np.stack([r.transform for r in registrations]),
                          reference=ref_mesh, residuals=residuals, iterations=rounds,
                          registrations=registrations, params=params)
