"""Orthodontic change between a subject's stone casts: tooth instances on casts and per-tooth motion.

A cast (specimen kind ``mold``) is one material: crowns, gingiva and base plate are all ``STONE``,
so teeth are found by geometry alone:

1. the stone surface (marching cubes on the lightly smoothed stone mask, LPS mm);
2. the occlusal axis from the base's flat bottom (casts are trimmed with the bottom parallel to the
   occlusal plane), the teeth on the far side;
3. the arch curve: a parabola fitted, in the occlusal plane, to the highest columns (the crowns);
4. the gingival level: the top of the stone columns over the ridge leaves a gap in heights between
   the gingiva and the crowns standing on it (the cervical step); stone above it is teeth;
5. teeth split along the arch at the necks of the crown cross-section profile (interproximal
   embrasures; with the manifest's tooth list, the necks that best fit typical crown widths),
   refined by a watershed on the distance map so that cuts follow the contacts;
6. FDI numbers from the arch position (midline, side from the occlusal and posterior directions
   and the jaw) counted outwards, checked against the manifest's tooth list when given.

:func:`compare` registers the post-repair cast onto the pre-repair one on what did not move (the
gingiva and base, or the teeth that agree), then fits each tooth's rigid motion by trimmed
point-to-plane ICP of its crown and reports it in the tooth's arch frame.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from . import labels as L

__all__ = ["Cast", "CastTeeth", "ToothMotion", "CastComparison", "CastError", "CastMismatch",
           "find_cast_teeth", "check_pair", "compare", "compare_records", "expected_fdi", "fdi_number",
           "fdi_tooth_type", "positions_outward", "MOTION_COLUMNS"]

# Stone above the gingival level by this much is tooth; the band below is the cervical step.
_TOOTH_CUT_MM = 0.5
# Crown points this far above the gingival level drive the ICP: the visible crown margin moves
# with the tooth (intrusion, tip), so the cervical band is left out of the source; so are the
# contacts, where a neighbour's stone can pass for the tooth's.
_ICP_SOURCE_ABOVE_MM = 1.0
_ICP_SOURCE_CLEAR_MM = 1.0
# Reference registration on the base: gingiva and plate this far below the gingival level.
_BASE_BELOW_MM = 0.5
_POSITION_TYPES = {1: "incisor", 2: "incisor", 3: "canine", 4: "premolar", 5: "premolar",
                   6: "molar", 7: "molar", 8: "third_molar"}
_QUADRANT = {("upper", "right"): 1, ("upper", "left"): 2, ("lower", "left"): 3, ("lower", "right"): 4}
MOTION_COLUMNS = ("fdi", "tooth_type", "mesial_mm", "buccal_mm", "occlusal_mm", "rotation_deg",
                  "tip_deg", "torque_deg", "surface_mean_mm", "surface_p95_mm", "fit_rms_mm")


class CastError(ValueError):
    """A cast whose teeth cannot be found (no stone, unknown jaw, no crowns on a gingiva)."""


class CastMismatch(CastError):
    """Two casts that cannot be compared (different subjects or jaws, not casts, nothing to
    register on)."""


# ------------------------------------------------------------------------------------------------
# casts and their teeth


@dataclass
class Cast:
    """A stone cast: its stone mask on the scan grid and what the catalogue says about it.

    Attributes
    ----------
    mask : ndarray of bool, shape (nk, nj, ni)
        Stone voxels.
    affine : ndarray (4, 4)
        Voxel index ``(i, j, k, 1)`` -> LPS mm (``Volume.affine``).
    jaw : {"lower", "upper"}
    subject, repair, record_id : str or None
    tooth_types : list of str or None
        The manifest's teeth, end to end along the arch.
    specimen_kind : str or None
    """

    mask: np.ndarray
    affine: np.ndarray
    jaw: str
    subject: str | None = None
    repair: str | None = None
    record_id: str | None = None
    tooth_types: list | None = None
    specimen_kind: str | None = "mold"

    @classmethod
    def from_record(cls, record) -> "Cast":
        """The cast of a stored record (its segmentation's ``STONE`` voxels)."""
        labels = record.labels()
        if labels is None:
            raise CastError(f"record {record.record_id} has no labels (not segmented)")
        meta, g = record.meta, record.geometry
        affine = np.eye(4)
        affine[:3, :3] = np.asarray(g["direction"], dtype=float) * np.asarray(g["spacing"])[None, :]
        affine[:3, 3] = g["origin"]
        return cls(mask=labels == L.STONE, affine=affine, jaw=meta.get("jaw"),
                   subject=meta.get("subject"), repair=meta.get("repair"), record_id=record.record_id,
                   tooth_types=meta.get("tooth_types") or None, specimen_kind=meta.get("specimen_kind"))

    @property
    def spacing(self) -> float:
        """Largest voxel edge (mm)."""
        return float(np.linalg.norm(self.affine[:3, :3], axis=0).max())

    @property
    def name(self) -> str:
        return self.record_id or f"{self.subject}-{self.jaw}-{self.repair}"

    def catalogue(self) -> dict:
        """The fields :func:`check_pair` looks at."""
        return {"name": self.name, "record_id": self.record_id, "subject": self.subject,
                "jaw": self.jaw, "specimen_kind": self.specimen_kind}


def fdi_tooth_type(fdi: int, jaw: str) -> str:
    """Tooth type name (``dentdb.phantom`` vocabulary) of an FDI number in a jaw."""
    kind = _POSITION_TYPES[fdi % 10]
    if kind == "third_molar":
        return kind
    return f"{'maxillary' if jaw == 'upper' else 'mandibular'}_{kind}"


def fdi_number(jaw: str, side: str, position: int) -> int:
    """FDI number of the tooth at ``position`` (1 central incisor ... 8 third molar) on the
    patient's ``side`` ("right"/"left") of a ``jaw``."""
    return 10 * _QUADRANT[(jaw, side)] + position


def positions_outward(types) -> list:
    """FDI position digits of teeth listed from the midline outwards, by tooth type."""
    counts = {"incisor": 0, "canine": 2, "premolar": 3, "molar": 5}
    out = []
    for t in types:
        kind = "molar" if t in ("third_molar", "deciduous_molar") else t.split("_", 1)[-1]
        counts[kind] += 1
        out.append(counts[kind])
    return out


def expected_fdi(tooth_types, jaw: str) -> list:
    """FDI position digits of a manifest's tooth list, per half, from the midline outwards.

    The list runs end to end along the arch; its halves are the two sides (which side is which is
    not said by the list). Returns ``[positions of the first half, positions of the second half]``.
    """
    types = list(tooth_types)
    half = len(types) // 2
    return [positions_outward(types[:half][::-1]), positions_outward(types[half:])]


@dataclass
class CastTeeth:
    """Teeth found on one cast, in LPS mm.

    Attributes
    ----------
    cast : Cast
    vertices, normals : ndarray (N, 3)
        Stone surface points and outward unit normals.
    faces : ndarray (F, 3)
    vertex_fdi : ndarray (N,) int
        FDI number of the tooth each vertex belongs to, 0 gingiva/base.
    heights : ndarray (N,)
        Height of each vertex above the gingival level along the occlusal axis (mm).
    frame : ndarray (4, 4)
        Arch frame -> LPS: columns lateral (towards the patient's left), posterior, occlusal, origin
        at the arch apex on the gingival level.
    curvature : float
        The arch curve ``posterior = curvature * lateral**2`` in the frame (1/mm).
    fdi : list of int
        Teeth found, from the patient's right end to the left end.
    numbering : str
        How the numbering compares with the manifest (or that there was none).
    """

    cast: Cast
    vertices: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    vertex_fdi: np.ndarray
    heights: np.ndarray
    frame: np.ndarray
    curvature: float
    fdi: list
    numbering: str
    numbering_ok: bool | None

    def tooth_points(self, fdi: int, above_mm: float = 0.0, clear_mm: float = 0.0):
        """Vertices and normals of tooth ``fdi`` higher than ``above_mm`` over the gingival level
        and farther than ``clear_mm`` from every other tooth's vertices (contacts left out)."""
        sel = (self.vertex_fdi == fdi) & (self.heights > above_mm)
        if clear_mm > 0:
            others = self.vertices[(self.vertex_fdi > 0) & (self.vertex_fdi != fdi)]
            if len(others):
                dist, _ = cKDTree(others).query(self.vertices[sel], distance_upper_bound=clear_mm)
                sel[np.nonzero(sel)[0][np.isfinite(dist)]] = False
        return self.vertices[sel], self.normals[sel]

    def base_points(self, below_mm: float = _BASE_BELOW_MM) -> tuple[np.ndarray, np.ndarray]:
        """Gingiva and base vertices lower than ``below_mm`` under the gingival level, along the
        teeth's stretch of the arch (a cast's ends are trimmed where its last teeth stand, so they
        differ between casts of one arch), on surfaces tilted by more than 15 deg from the
        occlusal plane."""
        q = (self.vertices - self.frame[:3, 3]) @ self.frame[:3, :3]
        u, _ = _arch_coordinates(q, self.curvature)
        teeth_u = u[self.vertex_fdi > 0]
        # flats parallel to the occlusal plane are left out: on a voxel grid aligned with them
        # (a cast standing on the scanner's table) a whole flat is found up to half a voxel off
        tilted = np.abs(self.normals @ self.frame[:3, 2]) < np.cos(np.radians(15))
        sel = (self.vertex_fdi == 0) & (self.heights < -below_mm) & tilted & \
            (u > teeth_u.min() + 1.0) & (u < teeth_u.max() - 1.0)
        return self.vertices[sel], self.normals[sel]

    def mesh(self, fdi: int):
        """The tooth's crown surface as a ``trimesh.Trimesh`` (faces whose vertices are all its own),
        to store as ``tooth/<fdi>/outer``."""
        import trimesh

        own = self.vertex_fdi == fdi
        faces = self.faces[own[self.faces].all(axis=1)]
        return trimesh.Trimesh(self.vertices, faces, process=False).submesh([np.arange(len(faces))],
                                                                             append=True)

    def arch_axes(self, point: np.ndarray) -> np.ndarray:
        """Rows mesial, buccal, occlusal (unit LPS vectors) of the arch at an LPS point."""
        r, t = self.frame[:3, :3], self.frame[:3, 3]
        q = (point - t) @ r
        x = q[0]
        tangent = np.array([1.0, 2 * self.curvature * x, 0.0])
        tangent /= np.linalg.norm(tangent)
        mesial = -np.sign(x) * tangent if x != 0 else tangent
        buccal = np.array([2 * self.curvature * x, -1.0, 0.0])  # away from the arch's inside
        buccal /= np.linalg.norm(buccal)
        return np.array([r @ mesial, r @ buccal, r[:, 2]])


def _surface(cast: Cast, smoothing_voxels: float = 0.7):
    """Stone surface: vertices, outward normals (LPS) and faces of the smoothed mask's 0.5 level."""
    from skimage import measure

    field_ = ndimage.gaussian_filter(np.pad(cast.mask, 2).astype(np.float32), smoothing_voxels)
    verts, faces, normals, _ = measure.marching_cubes(field_, 0.5)
    ijk = verts[:, ::-1] - 2.0
    lin = cast.affine[:3, :3]
    vertices = ijk @ lin.T + cast.affine[:3, 3]
    # skimage's normals point down the field's gradient (out of the stone); a gradient maps with
    # the inverse transpose of the index -> LPS matrix
    n = normals[:, ::-1] @ np.linalg.inv(lin)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return vertices, n, faces.astype(np.int64)


def _occlusal_axis(vertices: np.ndarray, normals: np.ndarray, rng) -> tuple[np.ndarray, float]:
    """Occlusal unit vector and the LPS height of the flat bottom along it.

    The most common normal direction (within 8 deg) is the axis of the base's flat faces; of its
    two signs, the bottom is the one whose faces lie in one plane (the up-facing flats are the
    plate top, the gingiva and crown tops at many heights). The bottom's normal is then refined
    by a plane fitted to its points: on a grid turned against the base, the marching-cubes
    normals of a flat face are a staircase's, its points are not biased.
    """
    sample = rng.choice(len(normals), min(len(normals), 20000), replace=False)
    ns = normals[sample]
    cand = ns[rng.choice(len(ns), min(len(ns), 1500), replace=False)]
    scores = ((cand @ ns.T) > np.cos(np.radians(8))).sum(axis=1)
    axis = cand[np.argmax(scores)]
    best = None
    for sign in (1.0, -1.0):
        d = sign * axis
        close = normals @ d > np.cos(np.radians(15))
        heights = vertices[close] @ d
        spread = np.percentile(heights, 90) - np.percentile(heights, 10)
        if best is None or spread < best[0]:
            best = (spread, d)
    bottom_normal = best[1]
    for _ in range(3):
        level = np.median(vertices[normals @ bottom_normal > np.cos(np.radians(15))] @ bottom_normal)
        flat = (normals @ bottom_normal > np.cos(np.radians(30))) & \
            (np.abs(vertices @ bottom_normal - level) < 0.5)
        pts = vertices[flat]
        _, _, vt = np.linalg.svd(pts - pts.mean(axis=0), full_matrices=False)
        bottom_normal = vt[2] * np.sign(vt[2] @ bottom_normal)
    bottom_level = float(np.median(vertices[flat] @ bottom_normal))
    return -bottom_normal, -bottom_level


def _column_tops(points_2d: np.ndarray, heights: np.ndarray, cell: float = 0.5):
    """Highest height per ``cell`` mm column: (column centres (M, 2), tops (M,))."""
    cells = np.floor(points_2d / cell).astype(np.int64)
    key = cells[:, 0] * 1_000_003 + cells[:, 1]
    order = np.argsort(key, kind="stable")
    uniq, start = np.unique(key[order], return_index=True)
    tops = np.maximum.reduceat(heights[order], start)
    centres = (cells[order][start] + 0.5) * cell
    return centres, tops


def _fit_arch(points_2d: np.ndarray):
    """Parabola through crown columns: (angle, curvature, apex_a, apex_b).

    In axes rotated by ``angle``, ``b = curvature * (a - apex_a)**2 + apex_b``; the
    angle with the smallest residual is the arch's axis of symmetry (scanned, then refined).
    """
    def fit(angle):
        c, s = np.cos(angle), np.sin(angle)
        a = points_2d @ np.array([c, s])
        b = points_2d @ np.array([-s, c])
        design = np.column_stack([a * a, a, np.ones_like(a)])
        coef, *_ = np.linalg.lstsq(design, b, rcond=None)
        residual = float(np.sqrt(np.mean((design @ coef - b) ** 2)))
        return residual, coef

    angles = np.radians(np.arange(0.0, 360.0, 3.0))
    # a U opening one way is the same fit as the other way with the curvature's sign flipped:
    # keep the angle where the curve opens towards +b
    fits = [(fit(t), t) for t in angles]
    t0 = min((res, t) for (res, coef), t in fits if coef[0] > 0)[1]
    fine = t0 + np.radians(np.linspace(-3, 3, 61))
    angle = min((fit(t)[0], t) for t in fine)[1]
    k2, k1, k0 = fit(angle)[1]
    return angle, float(k2), float(-k1 / (2 * k2)), float(k0 - k1 * k1 / (4 * k2))


def _arch_coordinates(q: np.ndarray, curvature: float, step: float = 0.05):
    """Arc length ``u`` (signed, + towards the patient's left) and buccal offset ``s`` (mm) of
    arch-frame points, from the nearest point of the curve ``y = curvature * x**2``."""
    x = np.arange(-70.0, 70.0 + step, step)
    curve = np.column_stack([x, curvature * x * x])
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(curve[:, 0]), np.diff(curve[:, 1])))])
    arc -= arc[np.argmin(np.abs(x))]
    dist, idx = cKDTree(curve).query(q[:, :2])
    inside = q[:, 1] > curvature * q[:, 0] ** 2
    return arc[idx], np.where(inside, -dist, dist)


def _gingival_level(tops: np.ndarray, crown_height: float, bin_mm: float = 0.25,
                    min_gap_mm: float = 0.75) -> float:
    """Top of the gingiva under the crowns: lower edge of the highest empty run of column heights
    (at least ``min_gap_mm`` wide) below ``crown_height``."""
    edges = np.arange(float(tops.min()), crown_height + bin_mm, bin_mm)
    counts, _ = np.histogram(tops, edges)
    empty = counts <= max(1, int(0.001 * len(tops)))
    need = int(np.ceil(min_gap_mm / bin_mm))
    run = 0
    for k in range(len(empty) - 1, -1, -1):
        run = run + 1 if empty[k] else 0
        if run >= need:
            j = k
            while j > 0 and empty[j - 1]:
                j -= 1
            return float(edges[j])
    raise CastError("no step between gingiva and crowns found (is this a cast with teeth?)")


# Typical mesio-distal crown widths (mm) by position digit, for splitting an arch whose tooth list
# is known; only their proportions matter (they are scaled to the arch's length).
_TYPICAL_WIDTH_MM = {"upper": {1: 8.5, 2: 6.5, 3: 7.5, 4: 7.0, 5: 6.5, 6: 10.0, 7: 9.0, 8: 8.5},
                     "lower": {1: 5.0, 2: 5.5, 3: 7.0, 4: 7.0, 5: 7.0, 6: 11.0, 7: 10.5, 8: 10.0}}


def _neck_cuts(u: np.ndarray, widths=None, bin_mm: float = 0.25,
               min_width_mm: float = 3.0) -> np.ndarray:
    """Arch positions of the cuts between teeth, at necks (minima) of the crown profile (voxels
    per arc-length bin).

    With ``widths`` (the expected teeth's relative widths in arch order) the cuts are the necks
    that best trade depth against widths near the expected ones (dynamic programming over the
    candidate necks); without, every neck at least a third as deep as the typical section.
    """
    from scipy.signal import find_peaks

    edges = np.arange(u.min() - 1.0, u.max() + 1.0 + bin_mm, bin_mm)
    profile, _ = np.histogram(u, edges)
    profile = ndimage.gaussian_filter1d(profile.astype(float), 0.5 / bin_mm)
    centres = 0.5 * (edges[:-1] + edges[1:])
    level = np.median(profile[profile > 0])
    if widths is None:
        necks, props = find_peaks(-profile, distance=int(min_width_mm / bin_mm), prominence=0.0)
        inner = (centres[necks] > u.min() + min_width_mm) & (centres[necks] < u.max() - min_width_mm)
        keep = props["prominences"][inner] > level / 3
        return np.sort(centres[necks[inner][keep]])
    necks, _ = find_peaks(-profile, distance=int(1.5 / bin_mm))
    cand = centres[necks]
    depth = profile[necks] / level
    n_cuts = len(widths) - 1
    if len(cand) < n_cuts:
        raise CastError(f"the crown profile shows {len(cand) + 1} teeth at most, the manifest lists "
                        f"{len(widths)}")
    expected = np.asarray(widths, float) * (u.max() - u.min()) / np.sum(widths)
    width_weight = 5.0  # a 15 % width error costs about as much as a neck a tenth of a crown deep

    def width_cost(k, length):
        return width_weight * ((length - expected[k]) / expected[k]) ** 2

    # cost[k][j]: best cost with cut k (0-based) at candidate j
    m = len(cand)
    cost = np.full((n_cuts, m), np.inf)
    back = np.zeros((n_cuts, m), dtype=int)
    cost[0] = depth + width_cost(0, cand - u.min())
    for k in range(1, n_cuts):
        for j in range(m):
            prev = cost[k - 1, :j] + width_cost(k, cand[j] - cand[:j])
            if len(prev) and np.isfinite(prev).any():
                back[k, j] = int(np.argmin(prev))
                cost[k, j] = prev[back[k, j]] + depth[j]
    total = cost[-1] + width_cost(n_cuts, u.max() - cand)
    j = int(np.argmin(total))
    chosen = [j]
    for k in range(n_cuts - 1, 0, -1):
        j = back[k, j]
        chosen.append(j)
    return np.sort(cand[chosen])


def _number_teeth(centres_u: np.ndarray, cuts: np.ndarray, jaw: str, sides=None) -> list:
    """FDI numbers of teeth ordered along the arch (right end first), counted out from the midline.

    The midline is the cut that leaves the manifest's count of teeth on each side (``sides``,
    either order) when that cut lies within 6 mm of the arch apex; else the cut nearest the apex
    when within 3 mm of it; else the apex.
    """
    midline = None
    if sides is not None and sum(sides) == len(centres_u) and min(sides) > 0:
        options = [cuts[k - 1] for k in set(sides)]
        nearest = min(options, key=abs)
        midline = nearest if abs(nearest) < 6.0 else None
    if midline is None:
        midline = cuts[np.argmin(np.abs(cuts))] if len(cuts) and np.min(np.abs(cuts)) < 3.0 else 0.0
    right = [k for k in range(len(centres_u)) if centres_u[k] < midline]
    left = [k for k in range(len(centres_u)) if centres_u[k] >= midline]
    fdi = [0] * len(centres_u)
    for side, members in (("right", right[::-1]), ("left", left)):
        for position, k in enumerate(members, start=1):
            fdi[k] = fdi_number(jaw, side, min(position, 9))
    return fdi


def _check_numbering(fdi: list, cast: Cast) -> tuple[str, bool | None]:
    if not cast.tooth_types:
        return "no manifest tooth list to check against", None
    want = expected_fdi(cast.tooth_types, cast.jaw)
    got = [sorted(f % 10 for f in fdi if f // 10 in q) for q in ((1, 4), (2, 3))]
    if sorted(map(sorted, want)) == sorted(got):
        return f"agrees with the manifest ({len(fdi)} teeth)", True
    return (f"found {len(fdi)} teeth (positions right {got[0]}, left {got[1]}), the manifest lists "
            f"{len(cast.tooth_types)} (positions {want[0]} and {want[1]})"), False


def find_cast_teeth(cast: Cast, seed: int = 0) -> CastTeeth:
    """Split a cast's stone into teeth and gingiva/base and number the teeth (FDI).

    Parameters
    ----------
    cast : Cast
        With the manifest's tooth list (``cast.tooth_types``) the arch is split into those teeth
        by their typical widths; without, into as many as the crown profile's necks show.
    seed : int
        Seed of the normal sampling for the occlusal axis.

    Returns
    -------
    CastTeeth

    Raises
    ------
    CastError
        No stone, an unknown jaw, or no crowns standing on the gingiva.
    """
    from skimage.segmentation import watershed

    if cast.jaw not in ("lower", "upper"):
        raise CastError(f"cast {cast.name}: jaw must be 'lower' or 'upper', got {cast.jaw!r}")
    if not cast.mask.any():
        raise CastError(f"cast {cast.name}: no stone in the labels")
    rng = np.random.default_rng(seed)
    vertices, normals, faces = _surface(cast)
    occlusal, bottom = _occlusal_axis(vertices, normals, rng)
    helper = [1.0, 0.0, 0.0] if abs(occlusal[0]) < 0.9 else [0.0, 1.0, 0.0]
    e1 = np.cross(occlusal, helper)
    e1 /= np.linalg.norm(e1)
    plane = np.column_stack([e1, np.cross(occlusal, e1)])
    heights = vertices @ occlusal - bottom
    columns, tops = _column_tops(vertices @ plane, heights)
    crown_columns = tops > np.percentile(tops, 85)
    angle, curvature, apex_a, apex_b = _fit_arch(columns[crown_columns])
    c, s = np.cos(angle), np.sin(angle)
    lateral, posterior = plane @ np.array([c, s]), plane @ np.array([-s, c])
    superior = occlusal if cast.jaw == "lower" else -occlusal
    sign = 1.0 if np.dot(np.cross(posterior, superior), lateral) > 0 else -1.0  # lateral -> left
    lateral = sign * lateral
    rot = np.column_stack([lateral, posterior, occlusal])
    origin = (sign * apex_a) * lateral + apex_b * posterior + bottom * occlusal
    # the gingival level: over the ridge (4 mm either side of the curve), below the crowns
    q_cols = np.column_stack([sign * (columns @ np.array([c, s])) - sign * apex_a,
                              columns @ np.array([-s, c]) - apex_b, tops])
    _, s_cols = _arch_coordinates(q_cols, curvature)
    ridge = np.abs(s_cols) < 4.0
    level = _gingival_level(tops[ridge], float(np.median(tops[crown_columns])))
    origin = origin + level * occlusal
    frame = np.eye(4)
    frame[:3, :3], frame[:3, 3] = rot, origin
    heights = heights - level

    # teeth on the voxel grid: stone above the cervical step, split along the arch
    kji = np.argwhere(cast.mask)
    centres = kji[:, ::-1] @ cast.affine[:3, :3].T + cast.affine[:3, 3]
    q = (centres - origin) @ rot
    tooth = q[:, 2] > _TOOTH_CUT_MM
    u, _ = _arch_coordinates(q[tooth], curvature)
    widths = None
    if cast.tooth_types:
        halves = expected_fdi(cast.tooth_types, cast.jaw)
        widths = [_TYPICAL_WIDTH_MM[cast.jaw][p] for p in halves[0][::-1] + halves[1]]
    cuts = _neck_cuts(u, widths)
    segment = np.searchsorted(cuts, u) + 1
    lo, hi = kji[tooth].min(axis=0), kji[tooth].max(axis=0) + 1
    box = tuple(slice(a, b) for a, b in zip(lo, hi))
    tooth_mask = np.zeros(cast.mask.shape, dtype=bool)
    tooth_mask[tuple(kji[tooth].T)] = True
    sub_mask = tooth_mask[box]
    markers = np.zeros(sub_mask.shape, dtype=np.int32)
    # seeds: crown voxels clear of every cut; the watershed on the distance map places the
    # boundaries at the contacts' necks
    clear = np.min(np.abs(u[:, None] - cuts[None, :]), axis=1) > 1.0 if len(cuts) else np.ones(len(u), bool)
    seeds = kji[tooth][clear] - lo
    markers[tuple(seeds.T)] = segment[clear]
    distance = ndimage.distance_transform_edt(sub_mask)
    instance_box = watershed(-distance, markers, mask=sub_mask)
    n_found = len(cuts) + 1
    centre_u = np.array([np.median(u[segment == k]) if np.any(segment == k) else np.nan
                         for k in range(1, n_found + 1)])
    sides = [len(h) for h in expected_fdi(cast.tooth_types, cast.jaw)] if cast.tooth_types else None
    fdi = _number_teeth(centre_u, cuts, cast.jaw, sides)
    # vertices take the instance of their nearest tooth voxel
    spacing = np.linalg.norm(cast.affine[:3, :3], axis=0)
    far, nearest = ndimage.distance_transform_edt(instance_box == 0, sampling=spacing[::-1],
                                                  return_indices=True)
    ijk = (vertices - cast.affine[:3, 3]) @ np.linalg.inv(cast.affine[:3, :3]).T
    idx = np.rint(ijk[:, ::-1]).astype(int) - lo
    inside = np.all((idx >= 0) & (idx < np.array(sub_mask.shape)), axis=1) & (heights > _TOOTH_CUT_MM)
    vertex_segment = np.zeros(len(vertices), dtype=np.int64)
    ii = idx[inside]
    near = far[tuple(ii.T)] < 1.5 * spacing.max()
    picked = instance_box[tuple(nearest[(slice(None),) + tuple(ii[near].T)])]
    vertex_segment[np.nonzero(inside)[0][near]] = picked
    lookup = np.array([0] + fdi)
    numbering, ok = _check_numbering(fdi, cast)
    return CastTeeth(cast=cast, vertices=vertices, normals=normals, faces=faces,
                     vertex_fdi=lookup[vertex_segment], heights=heights, frame=frame,
                     curvature=curvature, fdi=fdi, numbering=numbering, numbering_ok=ok)


# ------------------------------------------------------------------------------------------------
# rigid fits


def _as_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rotation, translation
    return m


def _apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ transform[:3, :3].T + transform[:3, 3]


@dataclass
class _Fit:
    transform: np.ndarray
    rms: float  # RMS point-to-plane distance of the inliers (mm)
    inliers: float  # share of source points within the final correspondence distance


def _icp(source: np.ndarray, target: np.ndarray, target_normals: np.ndarray, init: np.ndarray,
         schedule=(2.0, 1.0, 0.5), iterations: int = 30, tree: cKDTree | None = None) -> _Fit:
    """Trimmed point-to-plane ICP (linearised, Gauss-Newton) of ``source`` onto ``target``.

    Pairs farther apart than the stage's distance are left out, so parts of the source the target
    lacks (a crown margin the gingiva now hides, a neighbour's contact) do not pull the fit.
    """
    tree = tree or cKDTree(target)
    transform = init.copy()
    for limit in schedule:
        for _ in range(iterations):
            moved = _apply(transform, source)
            dist, idx = tree.query(moved, distance_upper_bound=limit)
            ok = np.isfinite(dist)
            if ok.sum() < 12:
                return _Fit(transform, np.inf, 0.0)
            p, qn, qp = moved[ok], target_normals[idx[ok]], target[idx[ok]]
            residual = np.einsum("ij,ij->i", p - qp, qn)
            jac = np.column_stack([np.cross(p, qn), qn])
            step, *_ = np.linalg.lstsq(jac, -residual, rcond=None)
            update = _as_transform(Rotation.from_rotvec(step[:3]).as_matrix(), step[3:])
            transform = update @ transform
            if np.linalg.norm(step[:3]) < 1e-5 and np.linalg.norm(step[3:]) < 1e-4:
                break
    moved = _apply(transform, source)
    dist, idx = tree.query(moved, distance_upper_bound=schedule[-1])
    ok = np.isfinite(dist)
    if not ok.any():
        return _Fit(transform, np.inf, 0.0)
    residual = np.einsum("ij,ij->i", moved[ok] - target[idx[ok]], target_normals[idx[ok]])
    return _Fit(transform, float(np.sqrt(np.mean(residual ** 2))), float(ok.mean()))


def _fit_tooth(source: np.ndarray, target: np.ndarray, target_normals: np.ndarray, init: np.ndarray,
               axis: np.ndarray, tree: cKDTree, target_centre: np.ndarray) -> _Fit:
    """Best ICP of a crown over starts turned about the occlusal axis through its centre (crowns
    are near-symmetric about it, so one start can settle on a wrong turn); starts are moved in
    the occlusal plane onto ``target_centre``, the post crown's centre."""
    centre = _apply(init, source).mean(axis=0)
    shift = target_centre - centre
    shift -= np.dot(shift, axis) * axis  # the visible crown's height changes with the gingiva
    best = None
    for degrees in (0.0, -12.0, 12.0, -24.0, 24.0):
        spin = Rotation.from_rotvec(np.radians(degrees) * axis).as_matrix()
        start = _as_transform(spin, centre + shift - spin @ centre) @ init
        fit = _icp(source, target, target_normals, start, tree=tree)
        score = fit.rms + 1.0 * (1.0 - fit.inliers)
        if best is None or score < best[0]:
            best = (score, fit)
    return best[1]



# ------------------------------------------------------------------------------------------------
# comparing two casts


@dataclass
class ToothMotion:
    """Rigid motion of one tooth from the pre- to the post-repair cast.

    Translation of the crown centre and rotation, in the tooth's arch frame on the pre cast:
    mesial (along the arch towards the midline), buccal (out of the arch: buccal/labial),
    occlusal (extrusion positive). ``rotation_deg`` turns about the occlusal axis, positive
    mesial-in (the mesial surface turning lingually); ``tip_deg`` positive with the crown tipping
    mesially; ``torque_deg`` positive with the crown tipping buccally (labial crown torque).

    Attributes
    ----------
    fdi : int
    tooth_type : str
    centre : ndarray (3,)
        Pre-cast crown centre (LPS mm).
    translation_mm : ndarray (3,)
        Mesial, buccal, occlusal (mm).
    rotation_deg, tip_deg, torque_deg : float
    surface_mean_mm, surface_p95_mm : float
        Distance of the moved pre crown from the post crown (mean, 95th percentile): the shape
        change the rigid motion leaves unexplained (wear, fracture, a restoration).
    fit_rms_mm : float
        RMS point-to-plane residual of the crown fit.
    transform : ndarray (4, 4)
        The motion in the pre cast's LPS frame (pre crown -> post crown).
    """

    fdi: int
    tooth_type: str
    centre: np.ndarray
    translation_mm: np.ndarray
    rotation_deg: float
    tip_deg: float
    torque_deg: float
    surface_mean_mm: float
    surface_p95_mm: float
    fit_rms_mm: float
    transform: np.ndarray = field(repr=False)

    def row(self) -> dict:
        m, b, o = (float(v) for v in self.translation_mm)
        return {"fdi": self.fdi, "tooth_type": self.tooth_type, "mesial_mm": m, "buccal_mm": b,
                "occlusal_mm": o, "rotation_deg": self.rotation_deg, "tip_deg": self.tip_deg,
                "torque_deg": self.torque_deg, "surface_mean_mm": self.surface_mean_mm,
                "surface_p95_mm": self.surface_p95_mm, "fit_rms_mm": self.fit_rms_mm}


@dataclass
class CastComparison:
    """Per-tooth orthodontic change between two casts of one arch (see :func:`compare`).

    Attributes
    ----------
    pre, post : str
        Record ids (or names) of the casts.
    subject, jaw : str
    reference : {"base", "teeth"}
        What the casts were registered on: the gingiva and base, or the teeth that agree.
    reference_detail : str
        How well it fitted (residual, share of points) or which teeth agreed.
    registration : ndarray (4, 4)
        Pre LPS -> post LPS on the reference.
    motions : list of ToothMotion
        Teeth found on both casts, in arch order (patient's right end first).
    unmatched : dict
        ``{"pre": [...], "post": [...]}`` FDI numbers found on one cast only.
    numbering : dict
        ``{"pre": ..., "post": ...}`` the manifest check of each cast's numbering.
    pre_teeth, post_teeth : CastTeeth
    """

    pre: str
    post: str
    subject: str | None
    jaw: str
    reference: str
    reference_detail: str
    registration: np.ndarray
    motions: list
    unmatched: dict
    numbering: dict
    pre_teeth: CastTeeth = field(repr=False)
    post_teeth: CastTeeth = field(repr=False)

    def motion(self, fdi: int) -> ToothMotion:
        for m in self.motions:
            if m.fdi == fdi:
                return m
        raise KeyError(f"tooth {fdi} is not on both casts")

    def table(self):
        """One row per tooth (:data:`MOTION_COLUMNS`) as a pandas DataFrame."""
        import pandas as pd

        return pd.DataFrame([m.row() for m in self.motions], columns=list(MOTION_COLUMNS))

    def summary(self) -> dict:
        """What the comparison was (pairs, reference, numbering), without the per-tooth rows."""
        return {"pre": self.pre, "post": self.post, "subject": self.subject, "jaw": self.jaw,
                "reference": self.reference, "reference_detail": self.reference_detail,
                "registration": self.registration.tolist(), "unmatched": self.unmatched,
                "numbering": self.numbering,
                "units": {"translation": "mm (mesial, buccal, occlusal in the pre cast's arch frame)",
                          "angles": "deg (rotation mesial-in, tip mesial, torque buccal crown)"}}

    def to_json(self) -> str:
        rows = [{**m.row(), "transform": m.transform.tolist()} for m in self.motions]
        return json.dumps({**self.summary(), "teeth": rows}, indent=1)

    def write(self, out_dir, stem: str | None = None) -> dict:
        """Write ``<stem>.csv``, ``<stem>.json`` and ``<stem>.png`` (arch with arrows) to ``out_dir``."""
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        stem = stem or self.result_name
        paths = {"csv": out_dir / f"{stem}.csv", "json": out_dir / f"{stem}.json",
                 "png": out_dir / f"{stem}.png"}
        self.table().to_csv(paths["csv"], index=False, float_format="%.4f")
        paths["json"].write_text(self.to_json())
        self.plot(paths["png"])
        return paths

    @property
    def result_name(self) -> str:
        """Name of the stored result: ``<subject>-<jaw>`` (the pre record when no subject)."""
        return f"{self.subject or self.pre}-{self.jaw}"

    def store(self, db) -> Path:
        """Store the table under the subject: ``db.put_result("cast_motion", result_name, ...)``."""
        table = self.table()
        arrays = {c: table[c].to_numpy() for c in MOTION_COLUMNS}
        arrays["transform"] = np.array([m.transform for m in self.motions]).reshape(-1, 4, 4)
        arrays["centre"] = np.array([m.centre for m in self.motions]).reshape(-1, 3)
        return db.put_result("cast_motion", self.result_name, arrays, self.summary())

    def plot(self, path, arrow_scale: float | None = None) -> Path:
        """Occlusal view of the pre cast (arch frame) with each tooth's in-plane motion as an arrow.

        Arrows are scaled so the longest is 6 mm on the drawing (``arrow_scale`` overrides:
        drawn mm per moved mm); labels give FDI and the rotation about the long axis.
        """
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        teeth = self.pre_teeth
        r, t = teeth.frame[:3, :3], teeth.frame[:3, 3]
        q = (teeth.vertices - t) @ r
        fig, ax = plt.subplots(figsize=(7, 6.5))
        base = teeth.vertex_fdi == 0
        step = max(1, int(base.sum() // 20000))
        ax.scatter(q[base, 0][::step], q[base, 1][::step], s=0.2, c="0.85", rasterized=True)
        ax.scatter(q[~base, 0], q[~base, 1], s=0.2, c="0.55", rasterized=True)
        moves = [(m, (m.transform[:3, :3] @ m.centre + m.transform[:3, 3] - m.centre) @ r)
                 for m in self.motions]
        longest = max([np.hypot(d[0], d[1]) for _, d in moves] + [1e-6])
        scale = arrow_scale or 6.0 / longest
        for m, d in moves:
            c = (m.centre - t) @ r
            ax.text(c[0], c[1] - 2.0, f"{m.fdi}\n{round(m.rotation_deg, 1) + 0.0:+.1f}°", ha="center",
                    va="top", fontsize=6.5)
            if np.hypot(d[0], d[1]) < 0.02:  # below what the fits resolve: no arrow
                continue
            ax.annotate("", xy=(c[0] + scale * d[0], c[1] + scale * d[1]), xytext=(c[0], c[1]),
                        arrowprops=dict(arrowstyle="->", color="crimson", lw=1.5))
        ax.set_aspect("equal")
        ax.invert_yaxis()  # anterior at the top of the drawing
        ax.set_xlabel("patient right  <-  lateral (mm)  ->  patient left")
        ax.set_ylabel("posterior (mm)")
        ax.set_title(f"{self.jaw} cast {self.pre} -> {self.post}, registered on {self.reference}\n"
                     f"arrows: in-plane crown motion x{scale:.1f}; labels: FDI, rotation (deg, "
                     "mesial-in +)", fontsize=8)
        fig.tight_layout()
        fig.savefig(path, dpi=130)
        plt.close(fig)
        return Path(path)


def check_pair(pre: dict, post: dict) -> None:
    """Refuse a pair that is not two casts of one subject's jaw, in one line (CastMismatch).

    ``pre`` and ``post`` hold catalogue fields: ``name``, ``subject``, ``jaw``, ``specimen_kind``
    and ``record_id`` (:meth:`Cast.catalogue`).
    """
    for cast in (pre, post):
        if cast.get("specimen_kind") not in (None, "mold"):
            raise CastMismatch(f"{cast['name']} is a {cast['specimen_kind']} scan, not a cast (mold)")
    if pre.get("record_id") is not None and pre.get("record_id") == post.get("record_id"):
        raise CastMismatch(f"{pre['name']} is compared with itself")
    if pre.get("subject") != post.get("subject"):
        raise CastMismatch(f"{pre['name']} and {post['name']} are casts of two subjects "
                           f"({pre.get('subject')} and {post.get('subject')})")
    if pre.get("jaw") != post.get("jaw"):
        raise CastMismatch(f"{pre['name']} is a {pre.get('jaw')} cast and {post['name']} a "
                           f"{post.get('jaw')} cast")


def _surface_distance(points: np.ndarray, tree: cKDTree, target: np.ndarray, normals: np.ndarray,
                      near_mm: float) -> np.ndarray:
    """Distance of points from a sampled surface: along the nearest sample's normal when that
    sample is close (within the sampling), else to the sample itself."""
    dist, idx = tree.query(points)
    along = np.abs(np.einsum("ij,ij->i", points - target[idx], normals[idx]))
    return np.where(dist < near_mm, along, dist)


def _rotation_components(rotation: np.ndarray, axes: np.ndarray) -> tuple[float, float, float]:
    """(rotation mesial-in, tip mesial, torque buccal) in degrees of a rotation matrix."""
    omega = np.degrees(Rotation.from_matrix(rotation).as_rotvec())
    m, b, o = axes
    return (float(-omega @ np.cross(m, b)), float(omega @ np.cross(o, m)), float(omega @ np.cross(o, b)))


def _base_reference(pre: CastTeeth, post: CastTeeth, init: np.ndarray, rng) -> tuple[_Fit, int]:
    src, _ = pre.base_points()
    dst, dst_n = post.base_points()
    if len(src) < 500 or len(dst) < 500:
        return _Fit(init, np.inf, 0.0), min(len(src), len(dst))
    src = src[rng.choice(len(src), min(len(src), 20000), replace=False)]
    return _icp(src, dst, dst_n, init, schedule=(3.0, 1.5, 0.75, 0.4)), len(src)


def _teeth_reference(fits: dict, centres: dict, sources: dict, target: np.ndarray,
                     target_normals: np.ndarray, tolerance_mm: float, tolerance_deg: float,
                     names: str) -> tuple[_Fit, list]:
    """The placement most teeth agree on, refitted on them.

    RANSAC over the per-tooth fits, exhaustively: every three crown centres and where their fits
    take them give a rigid placement (the centres span the arch, so it is steadier than any one
    crown's rotation); a tooth agrees when its fit takes its centre within ``tolerance_mm`` of
    where the placement does and turns it within ``tolerance_deg`` of the placement's rotation.
    """
    from itertools import combinations

    from shapemodel.align import similarity_from_points

    keys = list(fits)
    before = np.array([centres[f] for f in keys])
    after = np.array([_apply(fits[f].transform, centres[f]) for f in keys])
    rotations = Rotation.from_matrix(np.array([fits[f].transform[:3, :3] for f in keys]))
    best: list = []
    for trio in combinations(range(len(keys)), 3):
        guess = similarity_from_points(before[list(trio)], after[list(trio)])
        gap = np.linalg.norm(_apply(guess, before) - after, axis=1)
        turn = np.degrees((Rotation.from_matrix(guess[:3, :3]).inv() * rotations).magnitude())
        agree = [keys[k] for k in np.nonzero((gap < tolerance_mm) & (turn < tolerance_deg))[0]]
        if len(agree) > len(best):
            best = agree
    if len(best) < 3:
        raise CastMismatch(f"no three teeth moved alike between {names} (nothing stable to register "
                           "on; use the base)")
    src = np.vstack([sources[f] for f in best])
    start = similarity_from_points(np.array([centres[f] for f in best]),
                                   np.array([_apply(fits[f].transform, centres[f]) for f in best]))
    return _icp(src, target, target_normals, start, schedule=(1.0, 0.5)), best


def compare(pre: Cast, post: Cast, reference: str = "auto", seed: int = 0,
            agree_mm: float = 0.25, agree_deg: float = 1.5) -> CastComparison:
    """Per-tooth rigid motion from a pre-repair cast to a post-repair cast of the same arch.

    Parameters
    ----------
    pre, post : Cast
    reference : {"auto", "base", "teeth"}
        Register on the gingiva and base (``"base"``), on the teeth whose fits agree
        (``"teeth"``: RANSAC over per-tooth transforms, at least three), or ``"auto"``: the base
        when it fits (RMS <= 0.25 mm over >= 80 % of its points), else the teeth.
    seed : int
        Seed of the point sampling.
    agree_mm, agree_deg : float
        With ``"teeth"``: a tooth agrees with a placement when its fit takes its crown centre
        within ``agree_mm`` of where the placement does and turns it within ``agree_deg`` of it.

    Returns
    -------
    CastComparison

    Raises
    ------
    CastMismatch
        Two subjects, two jaws, not casts, or nothing stable to register on (one line).
    CastError
        Teeth not found on a cast.
    """
    if reference not in ("auto", "base", "teeth"):
        raise ValueError(f"reference must be 'auto', 'base' or 'teeth', got {reference!r}")
    check_pair(pre.catalogue(), post.catalogue())
    rng = np.random.default_rng(seed)
    pre_teeth, post_teeth = find_cast_teeth(pre, seed=seed), find_cast_teeth(post, seed=seed)
    coarse = post_teeth.frame @ np.linalg.inv(pre_teeth.frame)  # arch frame onto arch frame
    common = [f for f in pre_teeth.fdi if f in post_teeth.fdi]
    unmatched = {"pre": [f for f in pre_teeth.fdi if f not in post_teeth.fdi],
                 "post": [f for f in post_teeth.fdi if f not in pre_teeth.fdi]}
    if not common:
        raise CastMismatch(f"no tooth found on both {pre.name} and {post.name}")
    post_axis = post_teeth.frame[:3, 2]
    # crowns are fitted to the whole post surface: a contact labelled as the neighbour's on one
    # cast and as the tooth's on the other then costs nothing
    crowns = post_teeth.heights > 0
    target, target_n = post_teeth.vertices[crowns], post_teeth.normals[crowns]
    target_tree = cKDTree(target)
    sources = {f: pre_teeth.tooth_points(f, _ICP_SOURCE_ABOVE_MM, _ICP_SOURCE_CLEAR_MM)[0] for f in common}
    centres = {f: pre_teeth.tooth_points(f, _ICP_SOURCE_ABOVE_MM)[0].mean(axis=0) for f in common}

    def tooth_fits(start: np.ndarray) -> dict:
        return {f: _fit_tooth(sources[f], target, target_n, start, post_axis, target_tree,
                              post_teeth.tooth_points(f)[0].mean(axis=0)) for f in common}

    base_fit, n_base = (_base_reference(pre_teeth, post_teeth, coarse, rng) if reference != "teeth"
                        else (None, 0))
    base_ok = base_fit is not None and base_fit.rms <= 0.25 and base_fit.inliers >= 0.8
    if reference == "base" and not np.isfinite(base_fit.rms):
        raise CastMismatch(f"{pre.name} / {post.name}: too little gingiva and base to register on")
    if reference == "base" or (reference == "auto" and base_ok):
        registration = base_fit.transform
        used = "base"
        detail = (f"gingiva and base, RMS {base_fit.rms:.3f} mm over {100 * base_fit.inliers:.0f} % "
                  f"of {n_base} points")
        fits = tooth_fits(registration)
    else:
        fits = tooth_fits(coarse)
        ref_fit, agreeing = _teeth_reference(fits, centres, sources, target, target_n, agree_mm, agree_deg,
                                             f"{pre.name} and {post.name}")
        registration = ref_fit.transform
        used = "teeth"
        detail = (f"{len(agreeing)} of {len(common)} teeth agree ({', '.join(map(str, agreeing))}), "
                  f"RMS {ref_fit.rms:.3f} mm")
        if reference == "auto" and base_fit is not None:
            detail += f"; the base did not fit (RMS {base_fit.rms:.2f} mm, {100 * base_fit.inliers:.0f} %)"
    inverse = np.linalg.inv(registration)
    motions = []
    for f in common:
        fit = fits[f]
        motion = inverse @ fit.transform
        centre = centres[f]
        axes = pre_teeth.arch_axes(centre)
        translation = axes @ (_apply(motion, centre) - centre)
        rotation, tip, torque = _rotation_components(motion[:3, :3], axes)
        gaps = _surface_distance(_apply(fit.transform, sources[f]), target_tree, target, target_n,
                                 near_mm=2.0 * post.spacing)
        motions.append(ToothMotion(fdi=f, tooth_type=fdi_tooth_type(f, pre.jaw), centre=centre,
                                   translation_mm=translation, rotation_deg=rotation, tip_deg=tip,
                                   torque_deg=torque, surface_mean_mm=float(gaps.mean()),
                                   surface_p95_mm=float(np.percentile(gaps, 95)),
                                   fit_rms_mm=fit.rms, transform=motion))
    return CastComparison(pre=pre.name, post=post.name, subject=pre.subject, jaw=pre.jaw,
                          reference=used, reference_detail=detail, registration=registration,
                          motions=motions, unmatched=unmatched,
                          numbering={"pre": pre_teeth.numbering, "post": post_teeth.numbering},
                          pre_teeth=pre_teeth, post_teeth=post_teeth)


def compare_records(db, pre_id: str, post_id: str, reference: str = "auto", store: bool = True,
                    seed: int = 0) -> CastComparison:
    """:func:`compare` two records of a database and store the result under the subject.

    Records are named by id or unique prefix; the pair is checked on the catalogue's fields
    before any labels are read.
    """
    pre_rec, post_rec = db.record(pre_id), db.record(post_id)
    check_pair(*({**r.meta, "name": r.record_id, "record_id": r.record_id} for r in (pre_rec, post_rec)))
    result = compare(Cast.from_record(pre_rec), Cast.from_record(post_rec), reference=reference, seed=seed)
    if store:
        result.store(db)
        if not getattr(db, "read_only", False):  # a release's records are never rewritten
            for record, teeth in ((pre_rec, result.pre_teeth), (post_rec, result.post_teeth)):
                store_cast_teeth(db, record.record_id, teeth, result.jaw)
    return result


def store_cast_teeth(db, record_id: str, teeth: CastTeeth, jaw: str) -> None:
    """The teeth found on a cast stored with its record as ``tooth/<fdi>/outer`` meshes (LPS mm)
    and per-tooth facts (``index`` = FDI number, ``tooth_type``), like other specimens' teeth."""
    meshes, facts = {}, []
    for fdi in teeth.fdi:
        mesh = teeth.mesh(fdi)
        meshes[f"tooth/{fdi}/outer"] = mesh
        facts.append({"index": int(fdi), "fdi": int(fdi), "tooth_type": fdi_tooth_type(fdi, jaw),
                      "centroid": [float(v) for v in mesh.vertices.mean(axis=0)],
                      "source": "dentdb.casts"})
    db.set_meshes(record_id, meshes, teeth=facts)
