"""Synthetic CBCT specimens: layout of teeth per specimen kind, truth labels and the scanned volume.

Randomness is split in two seeded streams: the *subject* stream (``subject_seed``: tooth shape
parameters, arch, malalignment, demographics, fake PHI) and the *specimen* stream (``seed``: tooth
poses on wax or in a bone block, class intensities, texture, artifacts and noise). A pre- and a
post-repair cast of one subject share ``subject_seed``; the same ``seed`` gives a byte-identical
volume.

Teeth on the patient's right side of an arch are the left-side shapes rotated, not mirrored, so
that every pose is a rigid transform.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import labels as L
from ..volume import Volume
from . import imaging
from .anatomy import (
    TOOTH_TYPES,
    _surface_along,
    sample_tooth_params,
    tooth_landmarks,
    tooth_mesh,
    tooth_shape,
    tooth_signed_distance,
)
from .scene import _TOOTH_CLEARANCE_MM, Arch, PosedTooth, Scene, affine_points

__all__ = [
    "Specimen",
    "ToothTruth",
    "make_specimen",
    "random_acquisition",
    "SPECIMEN_KINDS",
    "ARCH_TYPES",
    "SPECIMEN_STRUCTURES",
    "METAL_KINDS",
    "GRAY_DTYPES",
]

SPECIMEN_KINDS = ("teeth_on_wax", "bone_block", "jaw", "mold")
_TOOTH_STRUCTURES = ("tooth", "enamel", "dentine", "pulp", "dentine_core")
SPECIMEN_STRUCTURES = _TOOTH_STRUCTURES + ("bone", "base", "stone")

# One quadrant, midline outwards; a full arch is the mirrored quadrant followed by the quadrant.
_QUADRANT = {
    "lower": (
        "mandibular_incisor",
        "mandibular_incisor",
        "mandibular_canine",
        "mandibular_premolar",
        "mandibular_premolar",
        "mandibular_molar",
        "mandibular_molar",
    ),
    "upper": (
        "maxillary_incisor",
        "maxillary_incisor",
        "maxillary_canine",
        "maxillary_premolar",
        "maxillary_premolar",
        "maxillary_molar",
        "maxillary_molar",
    ),
}
ARCH_TYPES = {jaw: tuple(reversed(q)) + q for jaw, q in _QUADRANT.items()}
_DEFAULT_TEETH = {
    "teeth_on_wax": ("mandibular_molar",),
    "bone_block": ("mandibular_premolar", "mandibular_premolar", "mandibular_molar"),
}
# Touching crowns overlap this much, giving a contact patch of a few mm^2 as between real teeth.
_CONTACT_OVERLAP_MM = 0.15
_SURNAMES = ("Doe", "Roe", "Smith", "Moreau", "Tanaka", "Okafor", "Garcia", "Novak", "Khan", "Silva")
_GIVEN = {
    "M": ("John", "Ahmed", "Kenji", "Luis", "Piotr"),
    "F": ("Jane", "Amara", "Yuki", "Sofia", "Ewa"),
    "O": ("Alex", "Sam", "Robin", "Kim", "Noor"),
}
_RACES = ("white", "black", "asian", "hispanic", "other")


@dataclass
class ToothTruth:
    """Ground truth of one tooth of a specimen.

    Attributes
    ----------
    tooth_type : str
    params : dict
        Named shape parameters (:data:`dentdb.phantom.anatomy.PARAM_NAMES`).
    pose : ndarray (4, 4)
        Tooth frame -> LPS mm.
    landmarks : dict
        Name -> LPS mm (3,), see :func:`dentdb.phantom.tooth_landmarks`.
    index : int
        Instance label of the tooth in ``Specimen.instances``.
    """

    tooth_type: str
    params: dict
    pose: np.ndarray
    landmarks: dict
    index: int

    def to_tooth_frame(self, points_lps: np.ndarray) -> np.ndarray:
        pts = np.asarray(points_lps, dtype=float)
        return (pts - self.pose[:3, 3]) @ self.pose[:3, :3]

    def signed_distance(self, structure: str, points_lps: np.ndarray, method: str = "mesh") -> np.ndarray:
        """Signed distance (mm) from LPS points to a structure of this tooth (exact with ``"mesh"``)."""
        return tooth_signed_distance(
            self.tooth_type, self.params, structure, self.to_tooth_frame(points_lps), method=method
        )

    def mesh(self, structure: str = "tooth", voxel_mm: float = 0.1):
        """Reference surface of a structure in LPS mm."""
        m = tooth_mesh(self.tooth_type, self.params, structure, voxel_mm)
        m.apply_transform(self.pose)
        return m


@dataclass
class Specimen:
    """A synthetic CBCT scan with its ground truth (see :func:`make_specimen`)."""

    volume: Volume
    labels: np.ndarray
    instances: np.ndarray
    teeth: list
    intensities: dict
    subject: dict
    params: dict
    scene: Scene = field(repr=False, default=None)

    def truth_labels(self, points_lps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Label codes and tooth instances at any LPS points ``(..., 3)`` (e.g. a finer grid)."""
        pts = np.asarray(points_lps, dtype=float)
        lab, inst = self.scene.classify(pts.reshape(-1, 3))
        return lab.reshape(pts.shape[:-1]), inst.reshape(pts.shape[:-1])

    def signed_distance(self, structure: str, points_lps: np.ndarray) -> np.ndarray:
        """Signed distance (mm, negative inside) from LPS points ``(..., 3)`` to a structure.

        Tooth structures (``tooth``, ``enamel``, ``dentine``, ``pulp``, ``dentine_core``): exact
        Euclidean distance to the teeth's reference surfaces, minimum over teeth. ``bone``: the block
        or jaw envelope (an exact rounded box / arch section) with sockets of PDL width cut around
        the exact tooth distance. ``base`` (wax) and ``stone`` (cast: ridge and plate united with the
        crowns): exact for the primitives, composite regions by min/max (exact inside, a lower bound
        outside near their edges).
        """
        pts = np.asarray(points_lps, dtype=float)
        if pts.shape[-1] != 3:
            raise ValueError(f"points_lps must have shape (..., 3), got {pts.shape}")
        if structure not in SPECIMEN_STRUCTURES:
            raise ValueError(f"structure {structure!r} is not one of {', '.join(SPECIMEN_STRUCTURES)}")
        flat = pts.reshape(-1, 3)

        def teeth_min(name):
            d = np.full(len(flat), np.inf)
            for t in self.teeth:
                d = np.minimum(d, t.signed_distance(name, flat))
            return d

        if structure in _TOOTH_STRUCTURES:
            out = teeth_min(structure)
        elif structure == "bone":
            sockets = teeth_min("tooth") - self.scene.pdl_mm
            out = np.maximum(self.scene.bone_envelope(flat), -sockets)
        elif structure == "base":
            out = np.maximum(self.scene.wax_distance(flat), -teeth_min("tooth"))
        else:
            crowns = np.full(len(flat), np.inf)
            if self.scene.stone is not None:
                crowns = teeth_min("tooth")
            out = np.minimum(self.scene.stone_distance(flat), crowns)
        return out.reshape(pts.shape[:-1])


def _rotation(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _pose(rotation: np.ndarray, translation) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rotation
    m[:3, 3] = translation
    return m


def _surface_points(tooth: PosedTooth) -> np.ndarray:
    m = tooth_mesh(tooth.shape.tooth_type, tooth.shape.params, "tooth", voxel_mm=0.4)
    return tooth.to_lps(np.asarray(m.vertices))


def _gap(a: PosedTooth, b: PosedTooth) -> float:
    """Smallest distance (mm, negative = overlap) between the surfaces of two teeth."""
    pts = _surface_points(b)
    return float(a.shape.outer_distance(a.to_frame(pts), band=(-3.0, 3.0)).min())


def _lay_out_row(teeth: list, gaps: list) -> None:
    """Shift teeth along +x so that neighbours are ``gaps[k]`` apart (negative: overlap)."""
    for k in range(1, len(teeth)):
        for _ in range(6):
            shift = _gap(teeth[k - 1], teeth[k]) - gaps[k - 1]
            if abs(shift) < 0.01:
                break
            teeth[k].pose[0, 3] -= shift


def _row_teeth(shapes, rng, kind: str, contact: bool) -> list:
    teeth = []
    x = 0.0
    for k, s in enumerate(shapes):
        if kind == "teeth_on_wax" and not contact:
            spin = rng.uniform(0, 2 * np.pi)
        else:
            spin = rng.normal(0, np.radians(8))
        tilt_axis = np.array([np.cos(rng.uniform(0, 2 * np.pi)), 0.0, 0.0])
        tilt_axis[1] = np.sqrt(max(0.0, 1 - tilt_axis[0] ** 2))
        r = _rotation(tilt_axis, rng.normal(0, np.radians(4))) @ _rotation((0, 0, 1), spin)
        x += s.params["crown_width"] + 2.0
        t = np.array([x, rng.normal(0, 0.5), rng.normal(0, 0.3)])
        teeth.append(PosedTooth(s, _pose(r, t), k + 1))
    if contact:
        gaps = [-_CONTACT_OVERLAP_MM] * (len(teeth) - 1)
    else:
        lo = 1.0 if kind == "teeth_on_wax" else 0.3
        gaps = list(rng.uniform(lo, lo + 0.8, len(teeth) - 1))
    _lay_out_row(teeth, gaps)
    return teeth


def _root_lateral_extent(shape) -> float:
    return max(
        abs(q[1]) + r + root.split
        for root in shape.roots
        for q, r in ((root.start, root.r_start), (root.apex, root.r_apex))
    )


def _arch_teeth(shapes, subject_rng, arch: Arch, repair: str, contact: bool) -> list:
    widths = np.array([s.params["crown_width"] for s in shapes])
    gap = -_CONTACT_OVERLAP_MM if contact else 0.2
    centres = np.concatenate([[0.0], np.cumsum(0.5 * (widths[:-1] + widths[1:]) + gap)])
    centres -= 0.5 * (centres[0] + centres[-1])
    # malalignment of the pre-repair arch; the post-repair arch keeps 20 % of it
    offsets = subject_rng.normal(0, 0.8, len(shapes))
    spins = subject_rng.normal(0, np.radians(10), len(shapes))
    tips = subject_rng.normal(0, np.radians(4), len(shapes))
    scale = 1.0 if repair == "pre" else 0.2
    teeth = []
    for k, (s, u) in enumerate(zip(shapes, centres)):
        pos, tangent, buccal = arch.frame_at(u)
        base = np.column_stack([-tangent, buccal, [0.0, 0.0, 1.0]])
        r = _rotation(tangent, scale * tips[k]) @ base @ _rotation((0, 0, 1), scale * spins[k])
        pos = pos + scale * offsets[k] * buccal
        teeth.append(PosedTooth(s, _pose(arch.rotation @ r, arch.rotation @ pos + arch.centre), k + 1))
    return teeth


# Restorations by material: the solid they make and their gray value (uncalibrated CBCT scale).
# Amalgam is the default filling ("restoration"); composite lies a little above enamel.
METAL_KINDS = {
    "restoration": ("restoration", (7000.0, 9000.0)),
    "amalgam": ("restoration", (7000.0, 9000.0)),
    "composite": ("restoration", None),  # enamel + U(150, 500), drawn per specimen
    "gold_crown": ("crown", (9000.0, 12000.0)),
    "titanium_post": ("post", (3800.0, 5000.0)),
    "bracket": ("bracket", (7000.0, 9000.0)),
}


def _metal_parts(teeth: list, metal) -> list:
    if metal is False or metal is None:
        return []
    kind = "restoration" if metal is True else metal
    if kind not in METAL_KINDS:
        raise ValueError(f"metal must be False, True or one of {', '.join(METAL_KINDS)}, got {metal!r}")
    solid = METAL_KINDS[kind][0]
    parts = []
    if solid in ("crown", "post"):
        posterior = [t for t in teeth if "molar" in t.shape.tooth_type or "premolar" in t.shape.tooth_type]
        t = (posterior or teeth)[0]
        p = t.shape.params
        if solid == "crown":
            parts.append((t.index, "crown", np.zeros(3), None, 0.0))
        else:  # from the pulp chamber 7 mm down the canal, 1.2 mm wide
            parts.append((t.index, "post", np.array([0.0, 0.0, -3.5]), np.array([0.0, 0.0, 3.5]), 0.6))
        return parts
    if solid == "restoration":
        # an occlusal filling in the first posterior tooth (the first tooth if none)
        posterior = [t for t in teeth if "molar" in t.shape.tooth_type or "premolar" in t.shape.tooth_type]
        t = (posterior or teeth)[0]
        p = t.shape.params
        radius = 0.3 * min(p["crown_width"], p["crown_depth"])
        parts.append((t.index, "restoration", np.array([0.0, 0.0, p["crown_height"] - p["cusp_height"]]), None, radius))
    else:
        for t in teeth:
            z = 0.55 * t.shape.params["crown_height"]
            y_surface = _surface_along(t.shape.outer, np.array([0.0, 0.0, z]), (0, 1, 0))[1]
            parts.append((t.index, "bracket", np.array([0.0, y_surface + 0.5, z]), np.array([1.5, 0.6, 1.3]), 0.3))
    return parts


def _subject(subject_seed: int, rng, kind, repair, jaw, tooth_types) -> dict:
    gender = str(rng.choice(["M", "F", "O"], p=[0.48, 0.48, 0.04]))
    age = int(rng.integers(12, 70))
    birth_year = 2025 - age
    return {
        "subject": f"S{subject_seed:04d}",
        "age": age,
        "gender": gender,
        "race": str(rng.choice(_RACES)),
        "repair": repair,
        "jaw": jaw,
        "specimen_kind": kind,
        "tooth_types": list(tooth_types),
        "PatientName": f"{rng.choice(_SURNAMES)}^{rng.choice(_GIVEN[gender])}^Q{subject_seed:04d}",
        "PatientID": f"PID{int(rng.integers(10**7, 10**8))}",
        "PatientBirthDate": f"{birth_year}{int(rng.integers(1, 13)):02d}{int(rng.integers(1, 29)):02d}",
        "InstitutionName": f"Phantom Dental Clinic {int(rng.integers(1, 100))}",
    }


def _infer_jaw(tooth_types) -> str:
    upper = any(t.startswith("maxillary") for t in tooth_types)
    lower = any(t.startswith("mandibular") for t in tooth_types)
    if upper and lower:
        raise ValueError(f"tooth_types mix maxillary and mandibular teeth: {list(tooth_types)}")
    return "upper" if upper else "lower"


def _build_scene(kind, shapes, subject_rng, layout_rng, jaw, repair, contact, metal) -> Scene:
    if kind in ("teeth_on_wax", "bone_block"):
        teeth = _row_teeth(shapes, layout_rng, kind, contact)
        los, his = zip(*(t.aabb(0.0) for t in teeth))
        lo, hi = np.min(los, axis=0), np.max(his, axis=0)
        z_root = min(s.params["root_length"] for s in shapes)
        if kind == "teeth_on_wax":
            top = -0.45 * z_root
            wax_lo = np.array([lo[0] - 3, lo[1] - 3, lo[2] - 3])
            wax_hi = np.array([hi[0] + 3, hi[1] + 3, top])
            scene = Scene(teeth, wax=((wax_lo + wax_hi) / 2, (wax_hi - wax_lo) / 2, 1.5))
        else:
            crest = -1.5
            half_y = max(_root_lateral_extent(s) for s in shapes) + 1.8
            b_lo = np.array([lo[0] - 2.5, -half_y, lo[2] - 3])
            b_hi = np.array([hi[0] + 2.5, half_y, crest])
            w_lo = np.array([b_lo[0] - 1, b_lo[1] - 1, b_lo[2] - 4])
            w_hi = np.array([b_hi[0] + 1, b_hi[1] + 1, b_lo[2] + 1])
            scene = Scene(
                teeth,
                bone_box=((b_lo + b_hi) / 2, (b_hi - b_lo) / 2, 1.0),
                wax=((w_lo + w_hi) / 2, (w_hi - w_lo) / 2, 1.0),
            )
    else:
        curvature = subject_rng.normal(0.064 if jaw == "lower" else 0.056, 0.004)
        rotation = np.eye(3) if jaw == "lower" else _rotation((0, 1, 0), np.pi)
        arch = Arch(curvature, np.zeros(3), rotation)
        teeth = _arch_teeth(shapes, subject_rng, arch, repair, contact)
        widths = [s.params["crown_width"] for s in shapes]
        u_first = float(arch.to_arch(teeth[0].pose[:3, 3][None])[0, 0])
        u_last = float(arch.to_arch(teeth[-1].pose[:3, 3][None])[0, 0])
        u0 = arch.arc_length(np.array(u_first)) - widths[0] / 2 - 3.0
        u1 = arch.arc_length(np.array(u_last)) + widths[-1] / 2 + 3.0
        depth = max(s.params["crown_depth"] for s in shapes)
        if kind == "jaw":
            half = max(max(_root_lateral_extent(s) for s in shapes) + 1.8, 0.5 * depth)
            bottom = -max(s.params["root_length"] for s in shapes) - 5.0
            scene = Scene(teeth, arch=arch, arch_bone=(half, bottom, -1.5, 2.0, u0, u1), gingiva_mm=1.5)
        else:
            if metal:
                raise ValueError("metal is not available for kind='mold' (a stone cast has no metal)")
            ridge_half = 0.5 * depth + 1.5
            scene = Scene(
                teeth, arch=arch, stone=((ridge_half, -10.0, 0.3, 2.5), (ridge_half + 6.0, -18.0, -8.0, 2.0), (u0, u1))
            )
    scene.metal = _metal_parts(scene.teeth, metal)
    return scene


def _grid(scene: Scene, spacing, direction, margin: float):
    lo, hi = scene.bounds()
    lo, hi = lo - margin, hi + margin
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    q = corners @ direction  # coordinates along the grid axes
    qmin, qmax = q.min(axis=0), q.max(axis=0)
    n = np.ceil((qmax - qmin) / np.asarray(spacing)).astype(int) + 1
    origin = direction @ qmin
    return origin, n  # n = (ni, nj, nk)


def _voxel_lps(vol: Volume, ijk: np.ndarray) -> np.ndarray:
    """LPS of continuous indices, as :meth:`Volume.index_to_lps` but fast for tall arrays."""
    return affine_points(ijk, vol.direction * np.asarray(vol.spacing)[None, :], np.asarray(vol.origin))


def _classify_grid(scene: Scene, vol: Volume, chunk: int = 1_000_000):
    """Voxel-centre labels, instances and a mask of voxels an interface may cross.

    Coarse pass at the centres of ``block^3`` voxel blocks; blocks whose clearance exceeds their
    half diagonal take the centre's label, the others are evaluated voxel by
    voxel. A voxel is *mixed* (needs partial-volume sampling) when its clearance is below its half
    diagonal.
    """
    nk, nj, ni = vol.shape
    shape_kji = np.array([nk, nj, ni])
    half_diag = 0.5 * np.linalg.norm(vol.spacing)
    # blocks up to 3 voxels wide, small enough that the clearance cap (1 mm) can prove them pure
    block = int(max(1, min(3, np.floor(_TOOTH_CLEARANCE_MM / half_diag))))
    nb = -(-shape_kji // block)
    # block centres beyond the last voxel are fine: they are points in space like any other
    centres = np.argwhere(np.ones(nb, dtype=bool)) * block + block // 2
    lab_c, inst_c, clear_c = scene.classify(_voxel_lps(vol, centres[:, ::-1].astype(float)), clearance=True)
    lip = 1.0  # clearance terms are lower bounds of 1-Lipschitz distances
    labels = np.repeat(np.repeat(np.repeat(lab_c.reshape(nb), block, 0), block, 1), block, 2)[:nk, :nj, :ni].copy()
    instances = np.repeat(np.repeat(np.repeat(inst_c.reshape(nb), block, 0), block, 1), block, 2)[:nk, :nj, :ni].copy()
    mixed = np.zeros((nk, nj, ni), dtype=bool)
    refine = np.nonzero(clear_c < lip * block * half_diag)[0]
    offsets = np.argwhere(np.ones((block,) * 3, dtype=bool)) - block // 2
    per = max(1, chunk // len(offsets))
    for start in range(0, len(refine), per):
        kji = (centres[refine[start : start + per]][:, None, :] + offsets[None]).reshape(-1, 3)
        kji = kji[np.all(kji < shape_kji, axis=1)]
        lab, inst, clear = scene.classify(_voxel_lps(vol, kji[:, ::-1].astype(float)), clearance=True)
        k, j, i = kji.T
        labels[k, j, i] = lab
        instances[k, j, i] = inst
        mixed[k, j, i] = clear < lip * half_diag
    return labels, instances, mixed


def _partial_volume(
    scene: Scene,
    vol: Volume,
    labels: np.ndarray,
    mixed: np.ndarray,
    table: np.ndarray,
    n_sub: int,
    chunk: int = 2_000_000,
):
    """Class-intensity image with mixed voxels averaged over ``n_sub^3`` sub-voxel samples."""
    image = table[labels]
    trab = (labels == L.TRABECULAR_BONE).astype(np.float32)
    if n_sub <= 1:
        return image, trab
    kji = np.argwhere(mixed)
    offsets = imaging.subvoxel_offsets(n_sub)
    per = max(1, chunk // len(offsets))
    for start in range(0, len(kji), per):
        block = kji[start : start + per]
        ijk = block[:, ::-1].astype(float)
        sub = (ijk[:, None, :] + offsets[None]).reshape(-1, 3)
        lab, _ = scene.classify(_voxel_lps(vol, sub))
        lab = lab.reshape(len(block), len(offsets))
        k, j, i = block.T
        image[k, j, i] = table[lab].mean(axis=1)
        trab[k, j, i] = (lab == L.TRABECULAR_BONE).mean(axis=1)
    return image, trab


# Integer ranges of stored gray values (12-bit as CBCT detectors give them, 16-bit containers).
GRAY_DTYPES = {
    "float32": None,
    "int16": (-32768, 32767),
    "uint16": (0, 65535),
    "int12": (-2048, 2047),
    "uint12": (0, 4095),
}


def _stored_gray_values(image: np.ndarray, gain: float, offset: float, gray_dtype: str) -> np.ndarray:
    """``gain * image + offset``, rounded and clipped to ``gray_dtype``'s range (float32 out)."""
    if gain != 1.0 or offset != 0.0:
        image = image * np.float32(gain) + np.float32(offset)
    limits = GRAY_DTYPES[gray_dtype]
    if limits is not None:
        image = np.clip(np.rint(image), *limits)
    return image.astype(np.float32, copy=False)


def random_acquisition(rng: np.random.Generator, kind: str, spacing_range=(0.2, 0.4)) -> dict:
    """Randomised scanner and specimen options for :func:`make_specimen` (keyword arguments).

    Gain 0.3-3 and offset -1500..+3000 (gray values far from HU, signed or unsigned, 12- or
    16-bit storage when they fit), noise 20-150, cupping 0-0.12, a third of the specimens with
    metal of one kind, one in five cut by the field of view, anisotropic voxels within
    ``spacing_range`` mm (the slice spacing up to 1.5 times the in-plane size), tooth types,
    counts and contact varied for rows of teeth.
    """
    gain = float(np.exp(rng.uniform(np.log(0.3), np.log(3.0))))
    offset = float(rng.uniform(-1500.0, 3000.0))
    low, high = gain * -1100.0 + offset, gain * 12000.0 + offset
    fits = [d for d, lim in GRAY_DTYPES.items() if lim is None or (lim[0] <= low and high <= lim[1])]
    in_plane = float(rng.uniform(*spacing_range))
    spacing = (in_plane, in_plane, float(np.clip(in_plane * rng.uniform(1.0, 1.5), *spacing_range)))
    metal = False
    if kind != "mold" and rng.uniform() < 1 / 3:
        metal = str(rng.choice([m for m in METAL_KINDS if m not in ("restoration", "bracket")]))
    options = {
        "gain": gain,
        "offset": offset,
        "gray_dtype": str(rng.choice(fits)),
        "noise_sigma": float(rng.uniform(20.0, 150.0)),
        "cupping": float(rng.uniform(0.0, 0.12)),
        "spacing": spacing,
        "metal": metal,
        "fov_cut": float(rng.uniform(0.05, 0.15)) if rng.uniform() < 0.2 else 0.0,
    }
    if kind == "bone_block":
        n = int(rng.integers(1, 4))
        options["tooth_types"] = tuple(
            str(t) for t in rng.choice(["mandibular_premolar", "mandibular_molar", "mandibular_canine"], n)
        )
        options["contact"] = bool(rng.uniform() < 0.3)
    elif kind == "teeth_on_wax":
        options["tooth_types"] = (
            str(rng.choice(["mandibular_molar", "maxillary_molar", "mandibular_premolar", "maxillary_canine"])),
        )
    return options


def make_specimen(
    kind: str = "teeth_on_wax",
    tooth_types=None,
    seed: int = 0,
    spacing=(0.2, 0.2, 0.2),
    noise_sigma: float = 60.0,
    metal=False,
    *,
    subject_seed: int | None = None,
    repair: str = "pre",
    jaw: str | None = None,
    contact: bool = False,
    spread: float = 1.0,
    tooth_params: list | None = None,
    supersample: int = 2,
    psf_fwhm_mm: float = 0.4,
    cupping: float | None = None,
    ring: bool = False,
    direction=None,
    margin_mm: float = 1.5,
    gain: float = 1.0,
    offset: float = 0.0,
    gray_dtype: str = "float32",
    streak_amplitude: float | None = None,
    fov_cut: float = 0.0,
) -> Specimen:
    """Generate one synthetic CBCT specimen with exact ground truth.

    Parameters
    ----------
    kind : {"teeth_on_wax", "bone_block", "jaw", "mold"}
        Extracted teeth standing in a wax base; a row of teeth in a block of alveolar bone
        (cortical shell, trabecular core, PDL, lamina dura) on wax; an arch of teeth in jaw bone
        with gingiva; a dental stone cast (crowns + gingiva + base plate all ``STONE``).
    tooth_types : sequence of str, optional
        Teeth in order (row from -x to +x, arch from the patient's right end to the left end).
        Defaults: one mandibular molar on wax; premolar, premolar, molar in a bone block; the full
        14-tooth arch of ``jaw`` for jaws and casts.
    seed : int
        Specimen stream: poses on wax/in bone, intensities, texture, artifacts, noise.
    spacing : tuple of 3 floats
        Voxel size ``(di, dj, dk)`` mm (anisotropic allowed).
    noise_sigma : float
        Noise standard deviation in gray values (CBCT: 40-80).
    metal : bool or str
        ``True``/``"restoration"``/``"amalgam"``: an occlusal filling in the first posterior
        tooth; ``"composite"``: the same filling a little brighter than enamel;
        ``"gold_crown"``: that tooth's enamel replaced by a gold crown; ``"titanium_post"``: a post
        7 mm down its canal; ``"bracket"``: an orthodontic bracket on every tooth (see
        :data:`METAL_KINDS`). Metal adds streak artifacts.
    subject_seed : int, optional
        Subject stream (shapes, arch, malalignment, demographics); defaults to ``seed``.
    repair : {"pre", "post"}
        Arch kinds: the post-repair arch keeps 20 % of the subject's malalignment.
    jaw : {"lower", "upper"}, optional
        Inferred from the tooth types (maxillary -> upper); upper arches face occlusal -z (inferior).
    contact : bool
        Neighbouring crowns touch (0.15 mm overlap, a contact patch of a few mm^2) instead of
        leaving a gap.
    spread : float
        Scale of the shape-parameter standard deviations (0: mean teeth).
    tooth_params : list of dict, optional
        Explicit shape parameters per tooth (missing names take their means); overrides sampling.
    supersample : int
        Partial volume: boundary voxels average ``supersample^3`` sub-voxel label samples.
    psf_fwhm_mm : float
        Gaussian point-spread function FWHM.
    cupping : float, optional
        Relative darkening at the rotation axis; drawn from U(0.02, 0.08) when None.
    ring : bool
        Add ring artifacts.
    direction : array_like (3, 3), optional
        Grid axes (columns = LPS directions of i, j, k; orthonormal, right-handed); identity when None.
    margin_mm : float
        Air margin around the specimen.
    gain, offset : float
        Scanner calibration: stored gray value = ``gain * value + offset`` (values are not HU
        unless gain 1 and offset 0).
    gray_dtype : {"float32", "int16", "uint16", "int12", "uint12"}
        Gray values as a scanner stores them: rounded and clipped to the integer range (12-bit:
        0..4095 or -2048..2047), see :data:`GRAY_DTYPES`; float32 keeps them exact.
    streak_amplitude : float, optional
        Peak gray-value swing of the metal streaks (before ``gain``); default by metal kind.
    fov_cut : float
        Share (0 to 0.5) of the grid removed at its high-i end: a field of view that cuts the
        specimen (teeth, bone) at its border. Truth arrays are cut alike.

    Returns
    -------
    Specimen
        ``volume`` (float32 gray values), ``labels`` (uint8 :mod:`dentdb.labels` codes at voxel
        centres), ``instances`` (uint16, tooth k = k), ``teeth`` (:class:`ToothTruth`),
        ``intensities``, ``subject`` (demographics + fake PHI) and ``params`` (every argument).
    """
    arguments = {
        "kind": kind,
        "tooth_types": None if tooth_types is None else list(tooth_types),
        "seed": int(seed),
        "spacing": [float(v) for v in spacing],
        "noise_sigma": float(noise_sigma),
        "metal": metal,
        "subject_seed": subject_seed,
        "repair": repair,
        "jaw": jaw,
        "contact": bool(contact),
        "spread": float(spread),
        "tooth_params": tooth_params,
        "supersample": int(supersample),
        "psf_fwhm_mm": float(psf_fwhm_mm),
        "cupping": cupping,
        "ring": bool(ring),
        "direction": None if direction is None else np.asarray(direction, dtype=float).tolist(),
        "margin_mm": float(margin_mm),
        "gain": float(gain),
        "offset": float(offset),
        "gray_dtype": gray_dtype,
        "streak_amplitude": streak_amplitude,
        "fov_cut": float(fov_cut),
    }
    if gray_dtype not in GRAY_DTYPES:
        raise ValueError(f"gray_dtype must be one of {', '.join(GRAY_DTYPES)}, got {gray_dtype!r}")
    if not 0.0 <= fov_cut <= 0.5:
        raise ValueError(f"fov_cut must lie in [0, 0.5], got {fov_cut}")
    if gain == 0:
        raise ValueError("gain must not be 0")
    if kind not in SPECIMEN_KINDS:
        raise ValueError(f"kind {kind!r} is not one of {', '.join(SPECIMEN_KINDS)}")
    if repair not in ("pre", "post"):
        raise ValueError(f"repair must be 'pre' or 'post', got {repair!r}")
    if jaw not in (None, "lower", "upper"):
        raise ValueError(f"jaw must be 'lower' or 'upper', got {jaw!r}")
    spacing = tuple(float(s) for s in spacing)
    if len(spacing) != 3 or min(spacing) <= 0:
        raise ValueError(f"spacing must be three positive mm values, got {spacing}")
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    if tooth_types is None:
        if kind in _DEFAULT_TEETH:
            tooth_types = _DEFAULT_TEETH[kind]
        else:
            tooth_types = ARCH_TYPES[jaw or "lower"]
    tooth_types = tuple(tooth_types)
    if not tooth_types:
        raise ValueError("tooth_types must name at least one tooth")
    for t in tooth_types:
        if t not in TOOTH_TYPES:
            raise ValueError(f"tooth type {t!r} is not one of {', '.join(TOOTH_TYPES)}")
    jaw = jaw or _infer_jaw(tooth_types)
    if tooth_params is not None and len(tooth_params) != len(tooth_types):
        raise ValueError(f"tooth_params has {len(tooth_params)} entries for {len(tooth_types)} tooth_types")
    direction = np.eye(3) if direction is None else np.asarray(direction, dtype=float)
    if direction.shape != (3, 3) or not np.allclose(direction.T @ direction, np.eye(3), atol=1e-6):
        raise ValueError("direction must be a 3x3 orthonormal matrix (columns = LPS axes of i, j, k)")
    if np.linalg.det(direction) < 0:
        # DICOM readers stack slices along i x j: a left-handed grid would come back flipped
        raise ValueError("direction must be right-handed (k = i x j), as DICOM readers assume")
    subject_seed = seed if subject_seed is None else int(subject_seed)

    subject_rng = np.random.default_rng(np.random.SeedSequence([subject_seed, 7001]))
    layout_rng, image_rng = (np.random.default_rng(s) for s in np.random.SeedSequence([seed, 7002]).spawn(2))
    subject = _subject(subject_seed, subject_rng, kind, repair, jaw, tooth_types)
    if tooth_params is None:
        tooth_params = [sample_tooth_params(t, subject_rng, spread) for t in tooth_types]
    shapes = [tooth_shape(t, p) for t, p in zip(tooth_types, tooth_params)]
    scene = _build_scene(kind, shapes, subject_rng, layout_rng, jaw, repair, contact, metal)
    scene.field_step = float(np.clip(0.75 * min(spacing), 0.05, 0.2))

    origin, n = _grid(scene, spacing, direction, margin_mm)
    # geometry only: a read-only broadcast array stands in for the voxels
    grid = Volume(np.broadcast_to(np.float32(0), (n[2], n[1], n[0])), spacing, origin, direction)
    labels, instances, mixed = _classify_grid(scene, grid)

    intensities = imaging.draw_intensities(image_rng)
    metal_kind = "restoration" if metal is True else metal
    if metal_kind and metal_kind not in ("restoration", "bracket"):
        # a stream of its own: the original options keep drawing exactly what they drew
        material_rng = np.random.default_rng(np.random.SeedSequence([seed, 7003]))
        value_range = METAL_KINDS[metal_kind][1]
        intensities["metal"] = (
            intensities["enamel"] + float(material_rng.uniform(150.0, 500.0))
            if value_range is None
            else float(material_rng.uniform(*value_range))
        )
    if streak_amplitude is None:
        streak_amplitude = 500.0
        if metal_kind and metal_kind not in ("restoration", "bracket"):
            # streaks grow with the metal's attenuation above enamel (composite: hardly any)
            streak_amplitude = float(np.clip(0.1 * (intensities["metal"] - intensities["enamel"]), 0.0, 700.0))
    table = imaging.intensity_table(intensities)
    image, trab = _partial_volume(scene, grid, labels, mixed, table, supersample)
    cupping = float(image_rng.uniform(0.02, 0.08)) if cupping is None else float(cupping)
    imaging.apply_scanner(
        image,
        spacing[::-1],
        image_rng,
        psf_fwhm_mm=psf_fwhm_mm,
        noise_sigma=noise_sigma,
        cupping=cupping,
        ring=ring,
        trabecular_fraction=trab,
        trabecular_value=intensities["trabecular_bone"],
        metal_mask=(labels == L.METAL) if scene.metal else None,
        streak_amplitude=streak_amplitude,
    )
    if fov_cut > 0:
        keep = image.shape[2] - int(round(fov_cut * image.shape[2]))
        image, labels, instances = (a[:, :, :keep].copy() for a in (image, labels, instances))
    image = _stored_gray_values(image, gain, offset, gray_dtype)
    params = {
        "arguments": arguments,  # make_specimen(**arguments) regenerates this specimen
        "kind": kind,
        "tooth_types": list(tooth_types),
        "seed": int(seed),
        "subject_seed": subject_seed,
        "spacing": list(spacing),
        "noise_sigma": float(noise_sigma),
        "metal": metal,
        "repair": repair,
        "jaw": jaw,
        "contact": bool(contact),
        "spread": float(spread),
        "supersample": int(supersample),
        "psf_fwhm_mm": float(psf_fwhm_mm),
        "cupping": cupping,
        "ring": bool(ring),
        "direction": direction.tolist(),
        "margin_mm": float(margin_mm),
        "gain": float(gain),
        "offset": float(offset),
        "gray_dtype": gray_dtype,
        "streak_amplitude": float(streak_amplitude),
        "fov_cut": float(fov_cut),
        "pdl_mm": scene.pdl_mm,
        "cortical_mm": scene.cortical_mm,
        "lamina_dura_mm": scene.lamina_dura_mm,
        "field_step_mm": scene.field_step,
        "tooth_params": [dict(s.params) for s in shapes],
    }
    header = {"modality": "CT", "manufacturer": "dentdb phantom", "specimen_kind": kind}
    volume = Volume(image.astype(np.float32, copy=False), spacing, origin, direction, header)
    teeth = []
    for t in scene.teeth:
        marks = {
            name: t.to_lps(xyz[None])[0] for name, xyz in tooth_landmarks(t.shape.tooth_type, t.shape.params).items()
        }
        teeth.append(ToothTruth(t.shape.tooth_type, dict(t.shape.params), t.pose.copy(), marks, t.index))
    return Specimen(volume, labels, instances, teeth, intensities, subject, params, scene)
