"""Load cases and boundary conditions for tooth models, and the `FEModel` built from them.

All loads are spread over small surface patches as uniform tractions (a point load gives a
stress singularity); the patch traction is F / (patch area) so the resultant is exactly F.

- ``tipping:<F>N``: horizontal force (0.5-3 N in orthodontics) perpendicular to the long axis
  (+z), default towards -y (buccal -> lingual in the phantom's tooth frame), on a patch around
  the crown point furthest against the push (the side it pushes) between 40 % and 70 % of the
  crown height (cervical line to crown top).
- ``occlusal:<F>N``: vertical force -z (biting, e.g. 200 N) split equally over up to 4 cusp
  regions; cusps are the height maxima of the crown surface (local maxima of z over the crown
  top, at least `cusp_separation` apart).
- ``contact:<F>N[,gap=<g>mm]``: two teeth; the first is pushed by F towards the second (patch on
  its far side). The contact points are the closest points of the two crown surfaces; the
  initial gap g0 is their separation along the push direction d, measured on the mesh, or the
  given `gap` (``gap=0`` declares teeth that touch, e.g. a CBCT pair whose contact the mesh
  cannot resolve: straight-edged triangles leave a chordal gap of ~size^2 / (8 x crown radius)
  on each crown). The deck carries a frictionless FEBio contact (``sliding-elastic``, penalty)
  between crown patches around the two contact points (radius `contact_radius_mm`), with an
  offset of (measured - g0) so that FEBio sees the declared gap. Our own solver has no
  contact: it applies the force R of a one-unknown linear complementarity instead, with the
  closing c = c_push - R k of the patch-averaged normal displacements (c_push from the push
  alone, k from a unit pair of contact forces, two solves of `fea.solve.solve_linear`), the gap
  after loading g = g0 - c >= 0 and R g = 0, so R = max(0, (c_push - g0) / k), as equal and
  opposite tractions on the two patches. A push that does not close the gap (R = 0) is refused
  unless the load case allows it (``--allow-gap``): such a deck models two free teeth.

The bone block's base nodes are fixed (zero displacement, all dofs).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from .febio import default_logs
from .materials import REGIONS
from .model import ContactPair, FEModel, FixedBC, Material, Part, SurfaceLoad, boundary_facets
from .tetmesh import ToothMesh, elevate_to_tet10

PDL_SET = "PDL"


@dataclass
class LoadCase:
    kind: str  # "tipping", "occlusal" or "contact"
    force_N: float
    direction: tuple = (0.0, -1.0, 0.0)  # tipping direction (model frame), normalised in use
    patch_radius_mm: float = 1.0
    n_cusps: int = 4
    cusp_separation_mm: float | None = None  # default: 0.3 x the crown's larger horizontal extent
    initial_gap_mm: float | None = None  # contact: None = measured on the mesh
    contact_radius_mm: float = 1.5  # contact: radius of the FEBio contact patches
    allow_gap: bool = False  # contact: accept a push that does not close the gap


_NUMBER = r"([-+]?[0-9]*\.?[0-9]+(?:[eE][-+]?\d+)?)"


def parse_load(text: str, allow_gap: bool = False) -> LoadCase:
    """'tipping:2N', 'occlusal:200N', 'contact:3N', 'contact:3N,gap=0mm' (units optional)."""
    m = re.fullmatch(
        r"\s*(tipping|occlusal|contact)\s*:\s*"
        + _NUMBER
        + r"\s*(?:N)?\s*(?:,\s*gap\s*=\s*"
        + _NUMBER
        + r"\s*(?:mm)?\s*)?",
        text or "",
    )
    if not m:
        raise ValueError(
            f"--load {text!r}: expected tipping:<F>N, occlusal:<F>N or contact:<F>N[,gap=<g>mm] (e.g. tipping:2N)"
        )
    force = float(m.group(2))
    if force <= 0:
        raise ValueError(f"--load {text!r}: force must be positive")
    if m.group(3) is not None and m.group(1) != "contact":
        raise ValueError(f"--load {text!r}: gap= applies only to the contact load")
    return LoadCase(
        m.group(1), force, initial_gap_mm=None if m.group(3) is None else float(m.group(3)), allow_gap=allow_gap
    )


def crown_facets(tm: ToothMesh, tooth: int) -> np.ndarray:
    """Outward boundary facets of the mesh on the free crown surface of tooth `tooth`."""
    facets = boundary_facets(tm.tets)
    on_crown = np.zeros(len(tm.nodes), bool)
    on_crown[tm.crown_nodes[tooth]] = True
    return facets[on_crown[facets].all(axis=1)]


def _areas_normals(nodes, facets):
    n = np.cross(nodes[facets[:, 1]] - nodes[facets[:, 0]], nodes[facets[:, 2]] - nodes[facets[:, 0]])
    area = 0.5 * np.linalg.norm(n, axis=1)
    return area, n / (2 * area[:, None])


def patch(nodes, facets, centre, radius) -> np.ndarray:
    """Facets whose centroid lies within `radius` (mm) of `centre` (at least the nearest one)."""
    d = np.linalg.norm(nodes[facets].mean(axis=1) - centre, axis=1)
    sel = d <= radius
    if not sel.any():
        sel[np.argmin(d)] = True
    return facets[sel]


def detect_cusps(nodes: np.ndarray, facets: np.ndarray, n_max: int = 4, separation: float | None = None) -> np.ndarray:
    """Cusp tips (k, 3): height maxima of the upward-facing crown surface, highest first, at
    least `separation` mm apart horizontally and in the upper half of the crown.

    A tip is a point with nothing higher within a horizontal radius of max(1 mm, 12 % of the
    crown extent) (a smaller radius than `separation`, so that a lower cusp next to the slope of
    a higher one still counts)."""
    _, normals = _areas_normals(nodes, facets)
    top = np.unique(facets[normals[:, 2] > 0.3])
    pts = nodes[top]
    extent = np.ptp(nodes[np.unique(facets)][:, :2], axis=0).max()
    separation = 0.3 * extent if separation is None else separation
    local = max(1.0, 0.12 * extent)
    z_lo = nodes[np.unique(facets)][:, 2].min()
    pts = pts[pts[:, 2] > 0.5 * (z_lo + pts[:, 2].max())]
    order = np.argsort(-pts[:, 2])
    tips = []
    for i in order:
        p = pts[i]
        # a local maximum: nothing higher within the horizontal radius `local`
        near = np.linalg.norm(pts[:, :2] - p[:2], axis=1) < local
        if pts[near, 2].max() > p[2]:
            continue
        if all(np.linalg.norm(p[:2] - t[:2]) >= separation for t in tips):
            tips.append(p)
        if len(tips) == n_max:
            break
    return np.array(tips)


def _tooth_parts(tm: ToothMesh, materials: dict[str, Material]):
    parts, used = [], []
    order = np.argsort(tm.region, kind="stable")
    region_sorted = tm.region[order]
    for code in np.unique(region_sorted):
        name = REGIONS[code]
        if name not in materials:
            raise ValueError(f"materials have no entry for region {name!r} (have {sorted(materials)})")
        parts.append(Part(f"{name}_part", name, "tet4", tm.tets[order][region_sorted == code]))
        used.append(name)
    return parts, [Material(**{**vars(materials[n]), "name": n}) for n in used], order


def build_model(
    tm: ToothMesh,
    materials: dict[str, Material],
    load: LoadCase | str,
    order: int = 1,
    stem: str = "model",
    load_fractions: tuple[float, ...] = (1.0,),
) -> FEModel:
    """The FEBio-ready model of a tooth mesh with materials, a load case and the fixed base.

    Elements are grouped per region into parts (`<region>_part`, material `<region>`); the PDL
    elements also form the element set "PDL". `order=2` gives tet10. `load_fractions`: the load
    factor at the end of each of FEBio's time steps ((1.0,): one step, all a linear small-strain
    case needs; `ramp` makes others).
    """
    from .quality import check_valid

    check_valid(tm.quality, min_dihedral_deg=0.0)  # never export inverted or zero-volume elements
    load = parse_load(load) if isinstance(load, str) else load
    if order not in (1, 2):
        raise ValueError(f"order={order}: expected 1 (tet4) or 2 (tet10)")
    parts, mats, perm = _tooth_parts(tm, materials)
    pdl_part = [i for i, p in enumerate(parts) if p.material == "pdl"]
    model = FEModel(
        nodes=tm.nodes,
        materials=mats,
        parts=parts,
        node_sets={"bone_base": tm.base_nodes},
        fixed=[FixedBC("fixed_base", "bone_base")],
        load_fractions=tuple(load_fractions),
    )
    if pdl_part:
        i = pdl_part[0]
        offsets = model.part_offsets()
        model.element_sets[PDL_SET] = np.arange(offsets[i], offsets[i + 1])
    info = _apply_load(model, tm, load)
    model.title = f"dentdb tooth model ({load.kind} {load.force_N:g} N{info.pop('title_note', '')})"
    model.logs = default_logs(stem)
    model.params = {
        "mesh": tm.params,
        "quality": tm.quality,
        "frame_to_lps": np.asarray(tm.frame).tolist(),
        "materials": {m.name: {"E_MPa": m.E, "v": m.v, "type": m.type, "source": m.source} for m in mats},
        "load": {"kind": load.kind, "force_N": load.force_N, **info},
        "element_type": "tet4" if order == 1 else "tet10",
        "units": "mm, N, MPa",
        "bc": "bone block base fixed (zero displacement x, y, z)",
    }
    if order == 2:
        model = elevate_to_tet10(model)
    return model


def ramp(steps: int = 1, linear_check: float | None = None) -> tuple[float, ...]:
    """Load fractions for FEBio's time steps: `steps` equal increments to the full load, after a
    first step to `linear_check` (a small fraction, below 1 / steps) when given.

    The small first step is where FEBio's finite-deformation solid and a linear small-strain
    solve (`fea.solve.solve_linear`) must agree once scaled to the full load; the last step is
    FEBio's finite-deformation answer at the full load (`fea.results.linear_check`).
    """
    if steps < 1:
        raise ValueError(f"steps={steps}: at least one load step is required")
    fractions = [(k + 1) / steps for k in range(steps)]
    if linear_check is not None:
        if not 0 < linear_check < fractions[0]:
            raise ValueError(f"linear check at {linear_check:g} of the load: needs 0 < fraction < 1/steps")
        fractions.insert(0, float(linear_check))
    return tuple(fractions)


def _traction_patch(model: FEModel, name: str, facets: np.ndarray, force: np.ndarray) -> dict:
    area, _ = _areas_normals(model.nodes, facets)
    model.surfaces[name] = facets
    model.surface_loads.append(SurfaceLoad(name, name, "traction", force / area.sum()))
    return {
        "area_mm2": float(area.sum()),
        "force_N": force.tolist(),
        "centre_mm": model.nodes[facets].mean(axis=(0, 1)).tolist(),
    }


def _side_patch(tm: ToothMesh, tooth: int, towards: np.ndarray, radius: float):
    """Crown facets on the side of tooth `tooth` facing `towards` (unit, horizontal), around the
    extreme crown point in that direction at 40-70 % of the crown height."""
    facets = crown_facets(tm, tooth)
    pts = tm.nodes[np.unique(facets)]
    z0, z1 = tm.params["crest_z_mm"] + tm.params["crest_depth_mm"], pts[:, 2].max()
    band = pts[(pts[:, 2] > z0 + 0.4 * (z1 - z0)) & (pts[:, 2] < z0 + 0.7 * (z1 - z0))]
    centre = band[np.argmax(band @ towards)]
    return patch(tm.nodes, facets, centre, radius), centre


def _apply_load(model: FEModel, tm: ToothMesh, load: LoadCase) -> dict:
    if load.kind == "tipping":
        d = np.asarray(load.direction, float)
        d[2] = 0.0
        d /= np.linalg.norm(d)
        facets, centre = _side_patch(tm, 0, -d, load.patch_radius_mm)
        return {
            "patches": {"tipping": _traction_patch(model, "tipping_patch", facets, load.force_N * d)},
            "load_point_mm": centre.tolist(),
            "direction": d.tolist(),
        }
    if load.kind == "occlusal":
        facets = crown_facets(tm, 0)
        tips = detect_cusps(tm.nodes, facets, load.n_cusps, load.cusp_separation_mm)
        if len(tips) == 0:
            raise ValueError("occlusal load: no cusp found on the crown surface")
        _, normals = _areas_normals(tm.nodes, facets)
        top = facets[normals[:, 2] > 0.3]
        info = {}
        for k, tip in enumerate(tips):
            info[f"cusp{k + 1}"] = _traction_patch(
                model,
                f"cusp{k + 1}_patch",
                patch(tm.nodes, top, tip, load.patch_radius_mm),
                np.array([0.0, 0.0, -load.force_N / len(tips)]),
            )
        return {"patches": info, "cusp_tips_mm": tips.tolist(), "n_cusps": len(tips)}
    if load.kind == "contact":
        return _apply_contact(model, tm, load)
    raise ValueError(f"load kind {load.kind!r} not tipping, occlusal or contact")


def closest_crown_points(tm: ToothMesh, first: int = 0, second: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The closest pair of points (p on tooth `first`, q on tooth `second`) of the two crown
    surfaces of the mesh: crown nodes of each tooth projected onto the other's crown facets."""
    import trimesh

    best = (np.inf, None, None)
    for here, there in ((first, second), (second, first)):
        facets = crown_facets(tm, there)
        surface = trimesh.Trimesh(tm.nodes, facets, process=False)
        pts = tm.nodes[tm.crown_nodes[here]]
        closest, dist, _ = trimesh.proximity.closest_point(surface, pts)
        i = int(np.argmin(dist))
        if dist[i] < best[0]:
            best = (dist[i], pts[i], closest[i]) if here == first else (dist[i], closest[i], pts[i])
    return best[1], best[2]


def _apply_contact(model: FEModel, tm: ToothMesh, load: LoadCase) -> dict:
    from .solve import solve_linear

    if len(tm.crown_nodes) < 2:
        raise ValueError("contact load needs a model with two teeth (the pushed tooth first)")
    c0 = tm.nodes[tm.crown_nodes[0]].mean(axis=0)
    c1 = tm.nodes[tm.crown_nodes[1]].mean(axis=0)
    d = c1 - c0
    d[2] = 0.0
    d /= np.linalg.norm(d)
    push_f, push_c = _side_patch(tm, 0, -d, load.patch_radius_mm)
    a_c, b_c = closest_crown_points(tm)
    a_f = patch(tm.nodes, crown_facets(tm, 0), a_c, load.contact_radius_mm)
    b_f = patch(tm.nodes, crown_facets(tm, 1), b_c, load.contact_radius_mm)
    measured_gap = float((b_c - a_c) @ d)
    gap0 = measured_gap if load.initial_gap_mm is None else float(load.initial_gap_mm)

    def closing(sol):
        """How far patch a moves towards patch b (patch-averaged displacement along d)."""
        return float((sol.displacement[np.unique(a_f)] @ d).mean() - (sol.displacement[np.unique(b_f)] @ d).mean())

    # Unit solutions: push alone; unit contact pair (-d on tooth 0, +d on tooth 1).
    push = _with_loads(model, {"push": (push_f, load.force_N * d)})
    pair = _with_loads(model, {"contact_a": (a_f, -d), "contact_b": (b_f, d)})
    closing_push = closing(solve_linear(push))
    compliance = -closing(solve_linear(pair))  # mm/N; > 0: the unit pair opens the gap
    if not compliance > 0:
        raise ValueError(f"contact load: the contact pair does not open the gap (compliance {compliance:.3g} mm/N)")
    # One-unknown linear complementarity: g = gap0 - closing_push + R compliance >= 0, R >= 0, R g = 0.
    contact = max(0.0, (closing_push - gap0) / compliance)
    info = {
        "patches": {"push": _traction_patch(model, "push_patch", push_f, load.force_N * d)},
        "direction": d.tolist(),
        "contact_force_N": contact,
        "initial_gap_mm": gap0,
        "measured_gap_mm": measured_gap,
        "initial_gap_source": "measured on the mesh" if load.initial_gap_mm is None else "given",
        "closing_without_contact_mm": closing_push,
        "contact_compliance_mm_per_N": compliance,
        "gap_after_loading_mm": gap0 - closing_push + contact * compliance,
        "contact_points_mm": [a_c.tolist(), b_c.tolist()],
        "contact_radius_mm": load.contact_radius_mm,
        "contact_model": "FEBio: frictionless sliding-elastic penalty contact of the two crown patches, offset "
        "by (measured - initial gap); our check: linear complementarity of patch-averaged "
        "normal displacement with the initial gap, as equal and opposite tractions",
    }
    check_contact_closes(load, info)
    model.surfaces["contact_a_patch"], model.surfaces["contact_b_patch"] = a_f, b_f
    model.contacts.append(
        ContactPair("crown_contact", "contact_a_patch", "contact_b_patch", d, contact, offset_mm=measured_gap - gap0)
    )
    if contact > 0:
        info["title_note"] = f", contact force {contact:.3g} N in our check"
    else:
        info["title_note"] = (
            f", contact force 0 N: the push closes {1e3 * closing_push:.3g} um of the {1e3 * gap0:.3g} um gap"
        )
    return info


def check_contact_closes(load: LoadCase, info: dict) -> None:
    """Refuse a contact load case whose push does not close the gap (contact force 0: the teeth
    never touch, the deck would model two free teeth), unless the load case allows it."""
    if info["contact_force_N"] == 0.0 and not load.allow_gap:
        raise ValueError(
            f"contact:{load.force_N:g}N: the push closes {1e3 * info['closing_without_contact_mm']:.3g} um "
            f"of the {1e3 * info['initial_gap_mm']:.3g} um gap, so the teeth never touch (raise the force, "
            "declare touching teeth with gap=0mm, or accept it with --allow-gap)"
        )


def _with_loads(base: FEModel, loads: dict) -> FEModel:
    """A copy of `base` carrying only the given traction patches {name: (facets, force N)}."""
    from dataclasses import replace

    m = replace(base, surfaces={}, surface_loads=[], logs=[], contacts=[])
    for name, (facets, force) in loads.items():
        _traction_patch(m, name, facets, np.asarray(force, float))
    return m
