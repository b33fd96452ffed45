"""Parametric implicit teeth: named shape parameters, layered solids, meshes and landmarks.

Tooth frame (mm): origin at the centre of the cemento-enamel junction (CEJ) plane, ``+z`` occlusal
(towards the cusps), ``+x`` mesial, ``+y`` buccal/labial. The crown occupies ``0 < z <= crown_height``
and the root apices lie at ``z = -root_length``.

Every tooth type has the same eight named parameters, drawn independently from normal distributions
with the means and standard deviations of :data:`PARAM_TABLE` (sizes after Wheeler/Ash dental
anatomy tables), so a population has known modes of variation:

``crown_width``
    Mesiodistal crown extent (mm).
``crown_depth``
    Buccolingual crown extent (mm).
``crown_height``
    Height of the highest cusp tip (or incisal edge) above the CEJ plane (mm).
``cusp_height``
    Relief of the cusps above the occlusal table (molars, premolars), of the cusp above the crown
    body (canine) or height of the incisal blade (incisors) (mm).
``root_length``
    Depth of the root apices below the CEJ plane (mm).
``root_divergence``
    Angle (degrees) between each root axis and the long axis: the splay of multi-rooted teeth, the
    distal inclination of single roots.
``enamel_thickness``
    Enamel thickness below the highest cusp tip (mm); it thins as ``((z / (h - t)) ** 0.6)`` towards
    a knife edge at the CEJ.
``pulp_scale``
    Size factor of the pulp chamber and canals (1 = typical adult).

Optionally (:data:`DETAIL_NAMES`, drawn only when asked, so populations without them are
unchanged), a crown carries individual surface detail that no named parameter describes, as real
crowns do (accessory ridges, grooves, wear): ``surface_detail_mm`` is the SD of the heights of
:data:`N_DETAIL_BUMPS` Gaussian bumps of random width on the upper crown, placed by
``surface_detail_seed`` (0 when not given: one seed, the same bumps). A shape model of such crowns has no few modes that span every tooth.

Structures: ``"tooth"`` (outer surface), ``"dentine_core"`` (dentine + pulp, bounded by the
dentine-enamel junction and the root surface), ``"pulp"`` (inside the core: horn tips past the junction are enamel), and the label regions ``"enamel"`` =
tooth minus core and ``"dentine"`` = core minus pulp.

Distances. The primitives are exact signed distances; their smooth unions are exact away from the
blend zones. :func:`tooth_signed_distance` with ``method="mesh"`` (default) returns true Euclidean
distances to a marching-cubes reference surface of the implicit shape (0.15 mm grid, closest point on
triangles; error well below 0.01 mm), signed by the implicit inside test; ``method="implicit"`` is the
fast implicit value (a true distance away from blends, a close bound inside them).

Specimens label voxels from :class:`ToothField`: the implicit functions sampled on a 0.1-0.2 mm
tooth-frame grid (exact evaluation from 1 mm outside the surface down to the dentine-enamel
junction, first-order redistanced in the PDL band) and read by trilinear lookup; near the root
surface it agrees with the exact distance to about 0.002 mm (median), so a 0.25 mm PDL measures
0.25 mm.

Right/left: shapes are those of one side; arches use them rotated (not mirrored) on both sides so
that every pose stays rigid.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import trimesh
from scipy import ndimage
from skimage import measure

from .grid import sample_grid
from .sdf import MeshDistance, redistance, round_cone, rounded_box, smooth_min, sphere

__all__ = [
    "TOOTH_TYPES", "PARAM_NAMES", "DETAIL_NAMES", "PARAM_TABLE", "STRUCTURES", "sample_tooth_params",
    "tooth_signed_distance", "tooth_mesh", "tooth_landmarks", "tooth_shape", "ToothShape",
]

PARAM_NAMES = (
    "crown_width", "crown_depth", "crown_height", "cusp_height",
    "root_length", "root_divergence", "enamel_thickness", "pulp_scale",
)

# (mean, sd) per named parameter, in PARAM_NAMES order.
PARAM_TABLE: dict[str, dict[str, tuple[float, float]]] = {
    name: dict(zip(PARAM_NAMES, rows)) for name, rows in {
        "mandibular_molar": ((11.0, 0.6), (10.3, 0.5), (7.5, 0.5), (2.0, 0.3), (14.0, 0.9), (12.0, 4.0), (2.0, 0.15), (1.0, 0.1)),
        "maxillary_molar": ((10.0, 0.6), (11.0, 0.6), (7.5, 0.5), (2.0, 0.3), (13.0, 0.9), (15.0, 4.0), (2.2, 0.15), (1.0, 0.1)),
        "third_molar": ((10.0, 0.8), (9.8, 0.7), (6.8, 0.5), (1.8, 0.3), (11.5, 1.0), (6.0, 3.0), (2.0, 0.15), (1.0, 0.1)),
        "deciduous_molar": ((9.5, 0.5), (8.5, 0.5), (5.5, 0.4), (1.5, 0.25), (9.5, 0.8), (25.0, 5.0), (1.0, 0.1), (1.2, 0.1)),
        "mandibular_premolar": ((7.0, 0.4), (8.0, 0.4), (8.0, 0.5), (2.5, 0.3), (14.0, 0.9), (4.0, 2.0), (1.8, 0.15), (1.0, 0.1)),
        "maxillary_premolar": ((7.0, 0.4), (9.0, 0.4), (8.0, 0.5), (2.5, 0.3), (14.0, 0.9), (4.0, 2.0), (1.8, 0.15), (1.0, 0.1)),
        "maxillary_canine": ((7.5, 0.4), (8.0, 0.4), (10.0, 0.6), (3.0, 0.4), (17.0, 1.0), (3.0, 2.0), (2.0, 0.15), (1.0, 0.1)),
        "mandibular_canine": ((7.0, 0.4), (7.5, 0.4), (11.0, 0.6), (2.8, 0.4), (16.0, 1.0), (3.0, 2.0), (2.0, 0.15), (1.0, 0.1)),
        "maxillary_incisor": ((8.5, 0.5), (7.0, 0.4), (10.5, 0.6), (4.0, 0.4), (13.0, 0.9), (3.0, 2.0), (1.2, 0.1), (1.0, 0.1)),
        "mandibular_incisor": ((5.4, 0.3), (6.0, 0.3), (9.0, 0.5), (3.5, 0.4), (12.5, 0.8), (2.0, 2.0), (1.1, 0.1), (1.0, 0.1)),
    }.items()
}
TOOTH_TYPES = tuple(PARAM_TABLE)
#: Optional parameters: the SD (mm) of the surface detail's bump heights and the seed that places them.
DETAIL_NAMES = ("surface_detail_mm", "surface_detail_seed")
N_DETAIL_BUMPS = 24
DETAIL_SIGMA_MM = (0.6, 1.5)  # range of the bumps' widths (Gaussian SD)
DETAIL_FADE_MM = 1.0  # the detail fades in over this height from 1 mm below the occlusal table
STRUCTURES = ("tooth", "dentine_core", "pulp", "enamel", "dentine")

_FAMILY = {
    "mandibular_molar": "molar", "maxillary_molar": "molar", "third_molar": "molar",
    "deciduous_molar": "molar", "mandibular_premolar": "premolar", "maxillary_premolar": "premolar",
    "maxillary_canine": "canine", "mandibular_canine": "canine",
    "maxillary_incisor": "incisor", "mandibular_incisor": "incisor",
}
# Blend widths (mm) of the smooth unions.
_K_CUSP, _K_NECK, _K_ROOT, _K_PULP, _K_BLADE = 0.8, 2.0, 1.5, 0.5, 1.0
# Grid step of the reference surfaces behind exact distances (marching-cubes vertices of a smooth
# distance function sampled at 0.15 mm lie within about 0.005 mm of the implicit surface).
REFERENCE_STEP_MM = 0.15


def _check_type(tooth_type: str) -> None:
    if tooth_type not in PARAM_TABLE:
        raise ValueError(f"tooth_type {tooth_type!r} is not one of {', '.join(TOOTH_TYPES)}")


def sample_tooth_params(tooth_type: str, rng: np.random.Generator, spread: float = 1.0,
                        surface_detail_mm: float = 0.0) -> dict:
    """Draw the named shape parameters of one tooth.

    Parameters
    ----------
    tooth_type : str
        One of :data:`TOOTH_TYPES`.
    rng : numpy.random.Generator
        Source of randomness (seeded by the caller).
    spread : float
        Multiplies every standard deviation (0 gives the mean tooth).
    surface_detail_mm : float
        With a value > 0, the tooth also gets individual surface detail of this SD (see the module
        docstring), placed by a seed drawn after the named parameters.

    Returns
    -------
    dict
        Parameter name -> value; each is ``mean + spread * sd * N(0, 1)``, independent, with
        (mean, sd) from :data:`PARAM_TABLE` (and :data:`DETAIL_NAMES` with detail).
    """
    _check_type(tooth_type)
    if spread < 0:
        raise ValueError(f"spread must be >= 0, got {spread}")
    if surface_detail_mm < 0:
        raise ValueError(f"surface_detail_mm must be >= 0, got {surface_detail_mm}")
    z = rng.standard_normal(len(PARAM_NAMES))
    params = {name: float(m + spread * s * zi) for (name, (m, s)), zi in zip(PARAM_TABLE[tooth_type].items(), z)}
    if surface_detail_mm > 0:
        params.update(surface_detail_mm=float(surface_detail_mm), surface_detail_seed=float(rng.integers(2**31)))
    return params


@dataclass
class _Root:
    start: np.ndarray  # centre of the cervical end sphere
    apex: np.ndarray  # centre of the apical sphere
    r_start: float
    r_apex: float
    split: float  # half distance (y) of the twin cones that flatten the root buccolingually
    name: str


@dataclass
class ToothShape:
    """Implicit layered solid of one tooth (tooth frame, mm); build with :func:`tooth_shape`."""

    tooth_type: str
    params: dict
    cusps: list = field(default_factory=list)  # (name, centre, radius)
    roots: list = field(default_factory=list)  # _Root
    body: tuple = ()  # rounded box (centre, half extent, radius)
    neck: tuple = ()
    blade: tuple | None = None  # incisors: rounded box of the incisal blade
    ridges: list = field(default_factory=list)  # canine cusp ridges: round cones
    chamber: tuple = ()
    horns: list = field(default_factory=list)
    canals: list = field(default_factory=list)
    detail: tuple | None = None  # surface detail: bump centres (N, 2), widths, heights, fade start z
    _fields: dict = field(default_factory=dict, repr=False, compare=False)

    # ---- implicit functions (points (N, 3) in the tooth frame) ----
    def outer(self, p: np.ndarray) -> np.ndarray:
        """Implicit outer surface (negative inside)."""
        f = _union_culled(rounded_box(p, *self.body), p, self._outer_parts)
        return f if self.detail is None else f - self._detail_height(p)

    def _detail_height(self, p: np.ndarray) -> np.ndarray:
        """Outward offset (mm) of the surface detail at points ``p``: bumps over (x, y), faded in with z."""
        centres, widths, heights, z_start = self.detail
        offset = np.zeros(len(p))
        for centre, width, height in zip(centres, widths, heights):  # one bump at a time: no (N, bumps) array
            offset += height * np.exp(-((p[:, 0] - centre[0]) ** 2 + (p[:, 1] - centre[1]) ** 2) / (2 * width**2))
        fade = np.clip((p[:, 2] - z_start) / DETAIL_FADE_MM, 0.0, 1.0)
        return offset * fade * fade * (3.0 - 2.0 * fade)  # smoothstep: no kink where the detail starts

    @property
    def _outer_parts(self) -> list:
        parts = []
        if self.blade is not None:
            parts.append((rounded_box, self.blade, _box_sphere(self.blade), _K_BLADE))
        for _, c, r in self.cusps:
            parts.append((sphere, (c, r), (c, r), _K_CUSP))
        for cone in self.ridges:
            parts.append((round_cone, cone, _cone_sphere(*cone), _K_CUSP))
        parts.append((rounded_box, self.neck, _box_sphere(self.neck), _K_NECK))
        for root in self.roots:
            c, r = _cone_sphere(root.start, root.apex, root.r_start, root.r_apex)
            parts.append((self._root, (root,), (c, r + root.split), _K_ROOT))
        return parts

    @staticmethod
    def _root(p: np.ndarray, root: _Root) -> np.ndarray:
        if root.split <= 0:
            return round_cone(p, root.start, root.apex, root.r_start, root.r_apex)
        dy = np.array([0.0, root.split, 0.0])
        # Two cones meeting at one apex sphere; the hard minimum keeps the distance exact outside
        # and leaves the shallow developmental groove of a flattened root.
        return np.minimum(round_cone(p, root.start + dy, root.apex, root.r_start, root.r_apex),
                          round_cone(p, root.start - dy, root.apex, root.r_start, root.r_apex))

    def enamel_offset(self, z: np.ndarray) -> np.ndarray:
        """Enamel thickness (mm) as a function of height: ``t`` under the top cusp, 0 at the CEJ."""
        h, t = self.params["crown_height"], self.params["enamel_thickness"]
        return t * np.clip(z / (h - t), 0.0, 1.0) ** 0.6

    def dentine_core(self, p: np.ndarray) -> np.ndarray:
        """Dentine-enamel junction + root surface (dentine and pulp inside): the enamel offset of
        the true depth below the outer surface, read from the 0.1 mm field (see `ToothField`)."""
        return self.field().core(p)

    def pulp(self, p: np.ndarray) -> np.ndarray:
        """Implicit pulp chamber, horns and root canals."""
        f = rounded_box(p, *self.chamber)
        parts = [(round_cone, cone, _cone_sphere(*cone), _K_PULP) for cone in self.horns + self.canals]
        return _union_culled(f, p, parts)

    def implicit(self, structure: str, p: np.ndarray) -> np.ndarray:
        """Implicit function of a structure (see module docstring for the names)."""
        if structure == "tooth":
            return self.outer(p)
        if structure == "dentine_core":
            return self.dentine_core(p)
        if structure == "pulp":
            # horn tips that reach past the dentine-enamel junction are enamel (as labelled)
            return np.maximum(self.pulp(p), self.dentine_core(p))
        if structure == "enamel":
            return np.maximum(self.outer(p), -self.dentine_core(p))
        if structure == "dentine":
            return np.maximum(self.dentine_core(p), -self.pulp(p))
        raise ValueError(f"structure {structure!r} is not one of {', '.join(STRUCTURES)}")

    def outer_distance(self, p: np.ndarray, band: tuple = (-0.05, 1.0)) -> np.ndarray:
        """Outer implicit value, first-order redistanced where ``band[0] < f < band[1]``.

        Used where a thickness measured from the outer surface matters (PDL, lamina dura, gaps).
        """
        f = self.outer(p)
        near = (f > band[0]) & (f < band[1])
        if near.any():
            f[near] = redistance(self.outer, p[near], f[near])
        return f

    def field(self, step: float = 0.1) -> "ToothField":
        """The outer and pulp functions sampled on a ``step`` mm grid (cached per step)."""
        step = float(step)
        if step not in self._fields:
            self._fields[step] = ToothField.build(self, step)
        return self._fields[step]

    def pulp_bounds(self, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Bounding box of the pulp in the tooth frame."""
        c, h, _ = self.chamber
        lo, hi = [c - h], [c + h]
        for a, b, ra, rb in self.horns + self.canals:
            r = max(ra, rb)
            lo += [np.minimum(a, b) - r]
            hi += [np.maximum(a, b) + r]
        pad = margin + _K_PULP / 4 + 0.1
        return np.min(lo, axis=0) - pad, np.max(hi, axis=0) + pad

    def bounds(self, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box ``(lo, hi)`` of the tooth in its frame."""
        c, h, _ = self.body
        lo = [c - h, self.neck[0] - self.neck[1]]
        hi = [c + h, self.neck[0] + self.neck[1]]
        for _, cc, r in self.cusps:
            lo.append(cc - r)
            hi.append(cc + r)
        if self.blade is not None:
            lo.append(self.blade[0] - self.blade[1])
            hi.append(self.blade[0] + self.blade[1])
        for root in self.roots:
            for q, r in ((root.start, root.r_start), (root.apex, root.r_apex)):
                ext = np.array([r, r + root.split, r])
                lo.append(q - ext)
                hi.append(q + ext)
        # smooth unions swell surfaces by at most k / 4
        pad = margin + _K_NECK / 4 + 0.1
        return np.min(lo, axis=0) - pad, np.max(hi, axis=0) + pad


def _lookup(grid: np.ndarray, lo: np.ndarray, step: float, q: np.ndarray, cval: float) -> np.ndarray:
    coords = ((q - lo) / step).T
    return ndimage.map_coordinates(grid, coords, order=1, mode="constant", cval=cval, prefilter=False)


@dataclass
class ToothField:
    """A tooth's outer and pulp functions on regular tooth-frame grids, read by trilinear lookup.

    The outer grid is a true distance near the surface (first-order redistanced from grid
    gradients for ``-0.3 < f < 0.65`` mm, the PDL and lamina-dura band); lookups away from the
    grids return ``margin`` (a lower bound of the distance there).
    """

    shape: "ToothShape"
    step: float
    lo: np.ndarray
    outer_grid: np.ndarray
    core_grid: np.ndarray
    pulp_lo: np.ndarray
    pulp_grid: np.ndarray
    margin: float = 2.0

    @classmethod
    def build(cls, shape: "ToothShape", step: float, margin: float = 2.0) -> "ToothField":
        lo, hi = shape.bounds(margin)
        n = np.ceil((hi - lo) / step).astype(int) + 1
        # exact down to the dentine-enamel junction, enamel_thickness inside
        outer = sample_grid(shape.outer, lo, n, step, coarse=3,
                            levels=(-shape.params["enamel_thickness"] - 0.1, 0.0))
        z = (lo[2] + step * np.arange(n[2])).astype(np.float32)
        # Unions of primitives read shallower than the true depth where parts overlap (inside the
        # crown above the root trunk, under the central fossa): offsetting them would leave false
        # enamel pockets deep inside. The Euclidean distance to the outside grid points (minus half
        # a step, where the surface lies on average) gives the true depth there.
        depth = ndimage.distance_transform_edt(outer < 0, sampling=step) - 0.5 * step
        inner = np.where(outer < 0, np.minimum(outer, -depth.astype(np.float32)), outer)
        core = inner + shape.enamel_offset(z)[None, None, :].astype(np.float32)
        band = (outer > -0.3) & (outer < 0.65)
        grad_sq = sum(g[band] ** 2 for g in np.gradient(outer, step))
        outer[band] /= np.sqrt(np.maximum(grad_sq, 1e-6)).astype(np.float32)
        plo, phi = shape.pulp_bounds(0.5)
        pn = np.ceil((phi - plo) / step).astype(int) + 1
        pulp = sample_grid(shape.pulp, plo, pn, step, coarse=3)
        return cls(shape, step, lo, outer, core, plo, pulp, margin)

    def outer(self, q: np.ndarray) -> np.ndarray:
        return _lookup(self.outer_grid, self.lo, self.step, q, self.margin)

    def core(self, q: np.ndarray) -> np.ndarray:
        return _lookup(self.core_grid, self.lo, self.step, q, self.margin)

    def pulp(self, q: np.ndarray) -> np.ndarray:
        return _lookup(self.pulp_grid, self.pulp_lo, self.step, q, 0.5)

    def structure_grid(self, structure: str) -> tuple[np.ndarray, np.ndarray]:
        """``(values, lo)`` of a structure's implicit function on the field grid."""
        if structure == "pulp":
            # horn tips that reach past the dentine-enamel junction are enamel (as labelled)
            pts = _grid_points(self.pulp_lo, self.pulp_grid.shape, self.step)
            return np.maximum(self.pulp_grid, self.core(pts).reshape(self.pulp_grid.shape)), self.pulp_lo
        core = self.core_grid
        if structure == "tooth":
            return self.outer_grid, self.lo
        if structure == "dentine_core":
            return core, self.lo
        if structure == "enamel":
            return np.maximum(self.outer_grid, -core), self.lo
        if structure == "dentine":
            pts = _grid_points(self.lo, self.outer_grid.shape, self.step)
            pulp = self.pulp(pts).reshape(self.outer_grid.shape)
            return np.maximum(core, -pulp), self.lo
        raise ValueError(f"structure {structure!r} is not one of {', '.join(STRUCTURES)}")


def _box_sphere(box) -> tuple:
    centre, half, _ = box
    return centre, float(np.linalg.norm(half))


def _cone_sphere(a, b, ra, rb) -> tuple:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return 0.5 * (a + b), 0.5 * float(np.linalg.norm(b - a)) + max(ra, rb)


def _union_culled(f: np.ndarray, p: np.ndarray, parts) -> np.ndarray:
    """Smooth union of ``f`` with each part, evaluating a part only where it can change ``f``.

    ``smooth_min(a, b, k) == a`` when ``b >= a + k``, and a part's distance is at least the
    distance to its bounding sphere, so points whose sphere bound exceeds ``f + k`` are skipped.
    """
    for func, args, (centre, radius), k in parts:
        bound = np.sqrt(np.einsum("ij,ij->i", p - centre, p - centre)) - radius
        idx = np.nonzero(bound < f + k)[0]
        if len(idx):
            f[idx] = smooth_min(f[idx], func(p[idx], *args), k)
    return f


def _box_from_z(half_x: float, half_y: float, z0: float, z1: float, radius: float, x0=0.0, y0=0.0):
    half_z = 0.5 * (z1 - z0)
    radius = min(radius, half_x, half_y, half_z) - 1e-3
    return (np.array([x0, y0, 0.5 * (z0 + z1)]), np.array([half_x, half_y, half_z]), radius)


def _root_towards(start_xy, direction_xy, z_start: float, root_length: float, divergence_deg: float,
                  r_start: float, r_apex: float, split: float, name: str) -> _Root:
    """A root from ``z_start`` whose apex tip lies at ``z = -root_length``, tilted by ``divergence``."""
    tilt = np.tan(np.radians(divergence_deg))
    direction_xy = np.asarray(direction_xy, dtype=float)
    norm = np.linalg.norm(direction_xy)
    direction_xy = direction_xy / norm if norm > 0 else direction_xy
    axis = np.array([direction_xy[0] * tilt, direction_xy[1] * tilt, -1.0])
    axis /= np.linalg.norm(axis)
    start = np.array([start_xy[0], start_xy[1], z_start])
    # apex sphere centre chosen so that its lowest point is at -root_length
    depth = (z_start + root_length - r_apex) / -axis[2]
    apex = start + depth * axis
    return _Root(start, apex, r_start, r_apex, split, name)


# Shapes carry their sampled fields (a few MB each): keep enough for the 14 teeth of a pre/post pair.
@lru_cache(maxsize=32)
def _tooth_shape_cached(tooth_type: str, items: tuple) -> ToothShape:
    p = dict(items)
    w, d, h, ch = p["crown_width"], p["crown_depth"], p["crown_height"], p["cusp_height"]
    length, div, te, ps = p["root_length"], p["root_divergence"], p["enamel_thickness"], p["pulp_scale"]
    family = _FAMILY[tooth_type]
    s = ToothShape(tooth_type, p)
    table_top = h - ch
    s.body = _box_from_z(w / 2, d / 2, 1.0, table_top, 0.3 * min(w, d))
    trunk = {"mandibular_molar": 3.0, "maxillary_molar": 4.0, "third_molar": 5.0,
             "deciduous_molar": 1.5}.get(tooth_type, 2.0)
    s.neck = _box_from_z(0.4 * w, 0.42 * d, -trunk, 1.5, 1.2)
    z_root = 1.0
    if family == "molar":
        rc = max(0.27 * min(w, d), te + 1.0)
        cx, cy = w / 2 - rc - 0.25, d / 2 - rc - 0.25
        # lowering of each cusp tip below the highest (functional cusps are the taller ones)
        if tooth_type == "maxillary_molar":
            drops = {"mesiobuccal": 0.3, "distobuccal": 0.5, "mesiolingual": 0.0, "distolingual": 0.8}
        else:
            drops = {"mesiobuccal": 0.4, "distobuccal": 0.6, "mesiolingual": 0.0, "distolingual": 0.2}
        signs = {"mesiobuccal": (1, 1), "distobuccal": (-1, 1), "mesiolingual": (1, -1), "distolingual": (-1, -1)}
        for name, (sx, sy) in signs.items():
            s.cusps.append((f"cusp_{name}", np.array([sx * cx, sy * cy, h - drops[name] * ch / 2 - rc]), rc))
        r_apex = 0.45
        if tooth_type == "maxillary_molar":
            r0 = 0.14 * min(w, d)
            s.roots = [
                _root_towards((0.22 * w, 0.2 * d), (1, 0.6), z_root, length, div, r0, r_apex, 0.0, "apex_mesiobuccal"),
                _root_towards((-0.22 * w, 0.2 * d), (-1, 0.6), z_root, length - 0.5, div, r0, r_apex, 0.0, "apex_distobuccal"),
                _root_towards((0.0, -0.22 * d), (0, -1), z_root, length, div, r0 * 1.15, r_apex, 0.0, "apex_palatal"),
            ]
        else:
            r0 = (0.15 if tooth_type != "deciduous_molar" else 0.12) * w
            split = 0.14 * d
            s.roots = [
                _root_towards((0.22 * w, 0.0), (1, 0), z_root, length, div, r0, r_apex, split, "apex_mesial"),
                _root_towards((-0.22 * w, 0.0), (-1, 0), z_root, length - 0.5, div, r0, r_apex, split, "apex_distal"),
            ]
    elif family == "premolar":
        # cusp spheres at least 1 mm wider than the enamel is thick, or the inward enamel offset
        # would swallow the dentine under the cusp
        rb_, rl_ = max(0.3 * w, te + 1.0), max(0.26 * w, te + 0.9)
        drop = 0.25 if tooth_type == "maxillary_premolar" else 0.5
        s.cusps = [
            ("cusp_buccal", np.array([0.0, d / 2 - rb_ - 0.3, h - rb_]), rb_),
            ("cusp_lingual", np.array([0.0, -(d / 2 - rl_ - 0.3), h - drop * ch - rl_]), rl_),
        ]
        s.roots = [_root_towards((0.0, 0.0), (-1, 0), z_root, length, div, 0.28 * w, 0.5, 0.22 * d, "apex")]
    elif family == "canine":
        rc = max(0.25 * w, te + 1.0)
        tip = np.array([0.0, 0.1 * d, h - rc])
        s.cusps = [("cusp_tip", tip, rc)]
        # ridge cones start thinner than the cusp sphere so the blend leaves the tip where it is
        r_ridge = 0.5 * rc
        for sx in (1, -1):
            end = np.array([sx * (w / 2 - r_ridge - 0.3), 0.05 * d, table_top - 0.5])
            s.ridges.append((tip, end, 0.6 * rc, r_ridge))
        s.roots = [_root_towards((0.0, 0.0), (-1, 0), z_root, length, div, 0.3 * w, 0.5, 0.2 * d, "apex")]
    else:  # incisor
        half_blade = 0.16 * d
        y_blade = 0.08 * d
        # the blade stays 0.5 mm inside the body's mesial and distal walls so that the smooth
        # union does not swell the crown beyond crown_width
        s.blade = _box_from_z(w / 2 - 0.5, half_blade, table_top - 1.5, h, half_blade, y0=y_blade)
        s.roots = [_root_towards((0.0, 0.0), (-1, 0), z_root, length, div, 0.3 * w, 0.45, 0.15 * d, "apex")]
    # pulp: chamber in the cervical third of the crown, horns under the cusps, a canal per root
    s.chamber = _box_from_z(ps * 0.22 * w, ps * 0.22 * d, 0.22 * h - ps * 0.1 * h,
                            0.22 * h + ps * 0.1 * h, 0.6 * ps)
    roof = s.chamber[0][2] + s.chamber[1][2]
    horn_targets = [c[:2] for _, c, _ in s.cusps] or [np.array([0.0, y_blade if s.blade else 0.0])]
    horn_depth = te + (2.5 if family == "incisor" else 1.6)
    for xy in horn_targets:
        base = np.array([0.6 * xy[0], 0.6 * xy[1], roof - 0.3])
        top = np.array([xy[0] * 0.8, xy[1] * 0.8, max(h - horn_depth, roof + 0.2)])
        s.horns.append((base, top, 0.6 * ps, 0.3 * ps))
    for root in s.roots:
        axis = (root.apex - root.start) / np.linalg.norm(root.apex - root.start)
        canal_end = root.apex + axis * (root.r_apex - 0.8)
        canal_start = np.array([root.start[0], root.start[1], s.chamber[0][2]])
        s.canals.append((canal_start, canal_end, 0.55 * ps, 0.15 * ps))
    if p.get("surface_detail_mm", 0.0) > 0:
        rng = np.random.default_rng(int(p["surface_detail_seed"]))
        centres = rng.uniform(-0.5, 0.5, (N_DETAIL_BUMPS, 2)) * np.array([w, d])
        widths = rng.uniform(*DETAIL_SIGMA_MM, N_DETAIL_BUMPS)
        s.detail = (centres, widths, rng.normal(0.0, p["surface_detail_mm"], N_DETAIL_BUMPS), table_top - 1.0)
    return s


def tooth_shape(tooth_type: str, params: dict) -> ToothShape:
    """The implicit layered solid for ``params`` (cached; missing parameters take their means)."""
    _check_type(tooth_type)
    unknown = set(params) - set(PARAM_NAMES) - set(DETAIL_NAMES)
    if unknown:
        raise ValueError(f"unknown tooth parameter(s) {sorted(unknown)}; expected {', '.join(PARAM_NAMES + DETAIL_NAMES)}")
    full = {k: float(params.get(k, m)) for k, (m, _) in PARAM_TABLE[tooth_type].items()}
    detail = float(params.get("surface_detail_mm", 0.0))
    if not 0.0 <= detail <= 0.5:
        raise ValueError(f"surface_detail_mm of {tooth_type} must be within 0-0.5 mm, got {detail}")
    if detail > 0:  # without detail the key stays out: the same shape (and cache entry) as before
        full.update(surface_detail_mm=detail, surface_detail_seed=float(params.get("surface_detail_seed", 0.0)))
    bad = [k for k in PARAM_NAMES if full[k] <= 0 and k != "root_divergence"]
    if bad:
        raise ValueError(f"tooth parameter(s) {bad} of {tooth_type} must be positive: {full}")
    if full["enamel_thickness"] >= full["crown_height"] - full["cusp_height"]:
        raise ValueError(f"enamel_thickness of {tooth_type} must be below crown_height - cusp_height: {full}")
    return _tooth_shape_cached(tooth_type, tuple(sorted(full.items())))


@lru_cache(maxsize=64)
def _mesh_cached(tooth_type: str, items: tuple, structure: str, voxel_mm: float) -> trimesh.Trimesh:
    shape = tooth_shape(tooth_type, dict(items))
    values, lo = shape.field(voxel_mm).structure_grid(structure)
    # grid values exactly on the level give zero-area, non-manifold triangles
    values = np.where(np.abs(values) < 1e-4, np.float32(1e-4), values)
    verts, faces, _, _ = measure.marching_cubes(values, level=0.0, spacing=(voxel_mm,) * 3)
    mesh = trimesh.Trimesh(verts + lo, faces[:, ::-1], process=True)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _grid_points(lo, n, step):
    axes = [lo[a] + step * np.arange(n[a]) for a in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def tooth_mesh(tooth_type: str, params: dict, structure: str = "tooth", voxel_mm: float = 0.1) -> trimesh.Trimesh:
    """Watertight triangle mesh of a tooth structure in the tooth frame (mm, occlusal +z).

    Parameters
    ----------
    tooth_type : str
    params : dict
        Named shape parameters (see module docstring); missing ones take their means.
    structure : str
        ``"tooth"``, ``"dentine_core"``, ``"pulp"``, ``"enamel"`` or ``"dentine"``.
    voxel_mm : float
        Marching-cubes grid step.

    Returns
    -------
    trimesh.Trimesh
        Outward-oriented surface; a copy, safe to modify.
    """
    if structure not in STRUCTURES:
        raise ValueError(f"structure {structure!r} is not one of {', '.join(STRUCTURES)}")
    if voxel_mm <= 0:
        raise ValueError(f"voxel_mm must be positive, got {voxel_mm}")
    shape = tooth_shape(tooth_type, params)
    return _mesh_cached(tooth_type, tuple(sorted(shape.params.items())), structure, float(voxel_mm)).copy()


@lru_cache(maxsize=32)
def _mesh_distance(tooth_type: str, items: tuple, structure: str) -> MeshDistance:
    shape = tooth_shape(tooth_type, dict(items))
    mesh = _mesh_cached(tooth_type, items, structure, REFERENCE_STEP_MM)
    return MeshDistance(mesh.vertices, mesh.faces, inside=lambda q: shape.implicit(structure, q) < 0)


def tooth_signed_distance(tooth_type: str, params: dict, structure: str, points_tooth_frame: np.ndarray,
                          method: str = "mesh") -> np.ndarray:
    """Signed distance (mm, negative inside) from points in the tooth frame to a tooth structure.

    Parameters
    ----------
    tooth_type, params
        As for :func:`tooth_mesh`.
    structure : str
        One of :data:`STRUCTURES`.
    points_tooth_frame : ndarray, shape (..., 3)
    method : {"mesh", "implicit"}
        ``"mesh"``: exact Euclidean distance to the 0.15 mm marching-cubes reference surface (built
        once per tooth and structure, then cached). ``"implicit"``: the implicit function itself, a
        true distance away from smooth-union blends and a bound inside them.

    Returns
    -------
    ndarray, shape (...)
    """
    pts = np.asarray(points_tooth_frame, dtype=float)
    if pts.shape[-1] != 3:
        raise ValueError(f"points_tooth_frame must have shape (..., 3), got {pts.shape}")
    shape = tooth_shape(tooth_type, params)
    flat = pts.reshape(-1, 3)
    if method == "implicit":
        out = shape.implicit(structure, flat)
    elif method == "mesh":
        if structure not in STRUCTURES:
            raise ValueError(f"structure {structure!r} is not one of {', '.join(STRUCTURES)}")
        out = _mesh_distance(tooth_type, tuple(sorted(shape.params.items())), structure)(flat)
    else:
        raise ValueError(f"method must be 'mesh' or 'implicit', got {method!r}")
    return out.reshape(pts.shape[:-1])


def _surface_along(func, origin, direction, t_max: float = 20.0) -> np.ndarray:
    """First zero crossing of ``func`` from inside at ``origin`` outwards along ``direction``."""
    direction = np.asarray(direction, dtype=float) / np.linalg.norm(direction)
    ts = np.linspace(0.0, t_max, 401)
    vals = func(origin + ts[:, None] * direction)
    out = np.nonzero(vals > 0)[0]
    lo, hi = ts[out[0] - 1], ts[out[0]]
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if func((origin + mid * direction)[None])[0] > 0:
            hi = mid
        else:
            lo = mid
    return origin + 0.5 * (lo + hi) * direction


def tooth_landmarks(tooth_type: str, params: dict) -> dict:
    """Named landmarks in the tooth frame (mm).

    Cusp tips (``cusp_*``), incisal edge ends and midpoint (incisors: ``incisal_mesial``,
    ``incisal_distal``, ``incisal_mid``), root apices (``apex*``), and the cervical points where the
    CEJ plane meets the outer surface mesially, distally, buccally and lingually (``cervical_*``).

    Returns
    -------
    dict
        Name -> ndarray (3,).
    """
    s = tooth_shape(tooth_type, params)
    marks = {}
    for name, c, r in s.cusps:
        marks[name] = c + np.array([0.0, 0.0, r])
    if s.blade is not None:
        c, half, r = s.blade
        top = c[2] + half[2]
        for name, x in (("incisal_mesial", half[0] - r), ("incisal_distal", -(half[0] - r)), ("incisal_mid", 0.0)):
            marks[name] = np.array([c[0] + x, c[1], top])
    for root in s.roots:
        axis = (root.apex - root.start) / np.linalg.norm(root.apex - root.start)
        marks[root.name] = root.apex + root.r_apex * axis
    for name, direction in (("cervical_mesial", (1, 0, 0)), ("cervical_distal", (-1, 0, 0)),
                            ("cervical_buccal", (0, 1, 0)), ("cervical_lingual", (0, -1, 0))):
        marks[name] = _surface_along(s.outer, np.zeros(3), direction)
    return marks
