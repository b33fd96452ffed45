"""Tetrahedral meshes: structured boxes for validation, and multi-material tooth models.

Tooth models (`tooth_model_mesh`, input `fea.surfaces.ToothSurfaces`) are built in six steps
(gmsh calls in `fea.gmshmesh`):

1. The tooth's outer surface (a watertight triangle mesh: a record's ``tooth/<k>/outer`` or the
   phantom's marching-cubes surface) is remeshed by gmsh to the element size (discrete surface,
   ``classifySurfaces`` + ``createGeometry`` + 2D meshing: isotropic triangles, ~4 s per molar).
2. It is cut by the alveolar-crest plane (``crest_depth`` below the cervical line): above it is
   the free crown surface, below it the root surface facing the PDL.
3. The PDL is built geometrically as an offset of the root surface: `pdl_layers` layers of
   prisms along smoothed outward normals (total thickness `pdl_thickness`), split into tets by
   the vertex-index rule (each quadrilateral face cut by the diagonal from its lowest-numbered
   vertex), so neighbouring prisms share face diagonals
   and the PDL is conforming with exactly `pdl_layers` element layers. At 0.2 mm voxels the PDL
   is not resolved by CBCT labels; isotropic tets with two layers across 0.25 mm need edges of
   ~0.125 mm: for the phantom molar's 66 mm^3 PDL that is ~290k tets in the PDL alone, against
   30k prism tets at 0.6 mm.
4. The bone block (box around the roots, top face at the crest with one hole per tooth) is
   triangulated by gmsh (plane surfaces, hole boundary = the PDL's outer ring, kept exactly).
5. gmsh's 3D Delaunay mesher fills the discrete volumes bounded by these shared triangulations
   (tooth, optional pulp, bone), so all interfaces share nodes by construction; element sizes
   grow from the surface size to the bone size over three elements away from the tooth's
   surfaces (`graded`), since the stiff tooth's interior needs no surface resolution.
6. Enamel and dentine are assigned per tooth element from the enamel inside test at the element
   centroid (the enamel-dentine junction therefore follows element faces; both are stiff
   and it is not a boundary of the gmsh volumes); the cortical shell likewise by distance to
   the bone block's outer faces.

Element order: tet4 by default; `elevate_to_tet10` (``--order 2``) adds straight-edge midpoint
nodes. Linear tets lock in the near-incompressible PDL (v = 0.45) and in bending: they are
too stiff, so compare with tet10 before trusting PDL stresses (measured in
scripts/bench/bench_fea.py and tests/test_fea_tooth.py).

Why this route: TetGen wrappers left slivers and fTetWild writes no region labels, while gmsh
meshes discrete volumes from shared triangulations robustly and quickly; building the thin PDL
as prism layers gives the required layers at a fraction of the element count.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .gmshmesh import MeshingError, box_surface, gmsh_version, mesh_volumes, remesh_surface
from .materials import REGIONS
from .model import TRI6_EDGES, boundary_facets, tet_signed_volumes
from .surfaces import ToothSurfaces, phantom_pair, phantom_surfaces, record_surfaces

__all__ = ["MeshingError", "REGIONS", "ToothMesh", "ToothSurfaces", "elevate_to_tet10", "orient_positive",
           "phantom_pair", "phantom_surfaces", "prism_tets", "record_surfaces", "split_at_plane",
           "structured_box", "tooth_model_mesh", "tooth_size"]

# Kuhn subdivision of the unit cube (corner index = i + 2j + 4k) into six tets along the main
# diagonal 0-7; every cube is cut the same way, so neighbouring cubes share face diagonals.
_KUHN = ((0, 1, 3, 7), (0, 3, 2, 7), (0, 2, 6, 7), (0, 6, 4, 7), (0, 4, 5, 7), (0, 5, 1, 7))


def orient_positive(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Swap two corners of every negatively oriented tet4 (returns a new array)."""
    tets = np.array(tets, copy=True)
    neg = tet_signed_volumes(nodes, tets) < 0
    tets[neg, 1], tets[neg, 2] = tets[neg, 2].copy(), tets[neg, 1].copy()
    return tets


def structured_box(size=(1.0, 1.0, 1.0), shape=(2, 2, 2), origin=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """A box [origin, origin + size] (mm) cut into shape = (nx, ny, nz) cubes of six tets each.

    Returns (nodes (n, 3), tets (6 nx ny nz, 4)) with positive orientation; node (i, j, k) has
    index i + (nx+1) (j + (ny+1) k).
    """
    nx, ny, nz = (int(s) for s in shape)
    if min(nx, ny, nz) < 1:
        raise ValueError(f"structured_box: shape {shape} needs at least one cell per axis")
    axes = [np.linspace(o, o + s, n + 1) for o, s, n in zip(origin, size, (nx, ny, nz))]
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    nodes = np.column_stack([x.ravel(), y.ravel(), z.ravel()])

    def index(i, j, k):
        return i + (nx + 1) * (j + (ny + 1) * k)

    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    i, j, k = i.ravel(), j.ravel(), k.ravel()
    corners = np.stack([index(i + (c & 1), j + ((c >> 1) & 1), k + ((c >> 2) & 1)) for c in range(8)], axis=1)
    tets = np.concatenate([corners[:, list(t)] for t in _KUHN])
    return nodes, orient_positive(nodes, tets)


def elevate_to_tet10(model):
    """A copy of a tet4 `FEModel` as tet10 with straight-edge midpoint nodes.

    Surfaces become tri6 (corner winding kept); a node set gains the midpoint of every edge
    whose two ends are in the set (so a fixed face stays fully fixed); element sets, loads,
    BCs and materials are kept.
    """
    from dataclasses import replace

    from .model import TET10_EDGES, TRI6_EDGES

    if model.element_type != "tet4":
        raise ValueError(f"elevate_to_tet10: model is already {model.element_type}")
    elems, _ = model.all_elements()
    edges = np.concatenate([elems[:, [a, b]] for a, b in TET10_EDGES])
    key = np.sort(edges, axis=1)
    uniq, inverse = np.unique(key, axis=0, return_inverse=True)
    n0 = len(model.nodes)
    mid_of_edge = n0 + np.arange(len(uniq))
    nodes = np.vstack([model.nodes, 0.5 * (model.nodes[uniq[:, 0]] + model.nodes[uniq[:, 1]])])
    mids = mid_of_edge[inverse.ravel()].reshape(len(TET10_EDGES), len(elems)).T
    tet10 = np.hstack([elems, mids])
    lookup = {tuple(e): m for e, m in zip(uniq.tolist(), mid_of_edge.tolist())}
    parts, start = [], 0
    for p in model.parts:
        parts.append(replace(p, element_type="tet10", elements=tet10[start:start + len(p.elements)]))
        start += len(p.elements)
    surfaces = {}
    for name, fac in model.surfaces.items():
        extra = [[lookup[tuple(sorted((f[a], f[b])))] for a, b in TRI6_EDGES] for f in np.asarray(fac).tolist()]
        surfaces[name] = np.hstack([fac, np.array(extra, dtype=np.int64).reshape(len(fac), 3)])
    node_sets = {}
    for name, idx in model.node_sets.items():
        inside = np.zeros(len(nodes), bool)
        inside[idx] = True
        both = inside[uniq[:, 0]] & inside[uniq[:, 1]]
        node_sets[name] = np.concatenate([np.asarray(idx), mid_of_edge[both]])
    return replace(model, nodes=nodes, parts=parts, surfaces=surfaces, node_sets=node_sets,
                   params={**model.params, "element_type": "tet10"})


# ---- tooth models ----


# Prism (bottom 0,1,2 / top 3,4,5) -> three tets, after rotating the smallest vertex id to 0.
_PRISM_ROT = ((0, 1, 2, 3, 4, 5), (1, 2, 0, 4, 5, 3), (2, 0, 1, 5, 3, 4),
              (3, 5, 4, 0, 2, 1), (4, 3, 5, 1, 0, 2), (5, 4, 3, 2, 1, 0))


def split_at_plane(verts: np.ndarray, faces: np.ndarray, z0: float, snap: float):
    """Cut a closed surface by the plane z = z0: vertices within `snap` are moved onto it, the
    crossing triangles split. Returns (verts, faces, below) with `below` marking faces under
    the plane."""
    verts = np.array(verts, float)
    orig = verts[:, 2].copy()
    near = np.abs(orig - z0) < snap
    verts[near, 2] = z0
    while True:  # a triangle flat in the plane would be degenerate: keep its farthest vertex off
        flat = np.all(verts[faces, 2] == z0, axis=1)
        if not flat.any():
            break
        for f in faces[flat]:
            k = f[np.argmax(np.abs(orig[f] - z0))]
            verts[k, 2] = orig[k]
    side = np.sign(verts[:, 2] - z0).astype(int)
    new_pts, edge_point = [], {}

    def cut(a, b):
        key = (min(a, b), max(a, b))
        if key not in edge_point:
            w = (z0 - verts[a, 2]) / (verts[b, 2] - verts[a, 2])
            p = verts[a] + w * (verts[b] - verts[a])
            p[2] = z0
            edge_point[key] = len(verts) + len(new_pts)
            new_pts.append(p)
        return edge_point[key]

    out = []
    for f in faces.tolist():
        s = side[f]
        if s.max() <= 0 or s.min() >= 0:
            out.append(f)
            continue
        if 0 in s:  # one vertex on the plane, the other two on opposite sides
            i = int(np.flatnonzero(s == 0)[0])
            a, b, c = f[i], f[(i + 1) % 3], f[(i + 2) % 3]
            p = cut(b, c)
            out += [[a, b, p], [a, p, c]]
        else:  # one vertex alone on its side
            i = int(np.flatnonzero(s != np.sign(s.sum()))[0])
            a, b, c = f[i], f[(i + 1) % 3], f[(i + 2) % 3]
            p, q = cut(a, b), cut(a, c)
            out += [[a, p, q], [p, b, c], [p, c, q]]
    verts = np.vstack([verts] + ([np.array(new_pts)] if new_pts else []))
    faces = np.array(out)
    below = verts[faces, 2].mean(axis=1) < z0
    return verts, faces, below


def _boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Ordered vertex loops of the boundary edges of an oriented triangle set."""
    bnd = boundary_facets(faces, TRI6_EDGES)
    nxt = dict(zip(bnd[:, 0].tolist(), bnd[:, 1].tolist()))
    if len(nxt) != len(bnd):
        raise MeshingError("surface boundary is not a set of simple loops (non-manifold cut)")
    loops = []
    while nxt:
        start = next(iter(nxt))
        loop = [start]
        while nxt[loop[-1]] != start:
            loop.append(nxt.pop(loop[-1]))
        nxt.pop(loop[-1])
        loops.append(np.array(loop))
    return loops


def _vertex_normals(verts, faces, fixed_horizontal: np.ndarray, smoothing: int) -> np.ndarray:
    """Area-weighted vertex normals, averaged `smoothing` times with the neighbours (so the PDL
    offset does not fold in concave grooves); `fixed_horizontal` vertices keep n_z = 0 (the rim
    stays in the crest plane)."""
    fn = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    normals = np.zeros_like(verts)
    for k in range(3):
        np.add.at(normals, faces[:, k], fn)
    import scipy.sparse as sp

    rows = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2], faces[:, 1], faces[:, 2], faces[:, 0]])
    cols = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0], faces[:, 0], faces[:, 1], faces[:, 2]])
    adj = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(verts), len(verts)))
    adj.data[:] = 1.0
    for _ in range(smoothing + 1):
        normals[fixed_horizontal, 2] = 0.0
        normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-300
        normals = 0.5 * normals + 0.5 * (adj @ normals) / np.maximum(adj.sum(1).A, 1)
    normals[fixed_horizontal, 2] = 0.0
    return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def prism_tets(bottom: np.ndarray, top: np.ndarray) -> np.ndarray:
    """Split prisms (bottom tri i -> top tri i, vertex ids) into 3 tets each, consistently
    between neighbours (diagonal of each quad face from its smallest vertex id)."""
    v = np.hstack([bottom, top])
    rot = np.array(_PRISM_ROT)[np.argmin(v, axis=1)]
    v = np.take_along_axis(v, rot, axis=1)
    first = np.minimum(v[:, 1], v[:, 5]) < np.minimum(v[:, 2], v[:, 4])
    a = v[:, [0, 1, 2, 5, 0, 1, 5, 4, 0, 4, 5, 3]].reshape(-1, 3, 4)
    b = v[:, [0, 1, 2, 4, 0, 4, 2, 5, 0, 4, 5, 3]].reshape(-1, 3, 4)
    return np.where(first[:, None, None], a, b).reshape(-1, 4)


@dataclass
class ToothMesh:
    """A conforming multi-material tet4 mesh of one or more teeth with PDL and a bone block.

    nodes (n, 3) mm in the model frame (+z occlusal); tets (M, 4) positive; region (M,) index
    into `REGIONS`; tooth (M,) tooth index (-1 for bone); crown_nodes / root_nodes: per tooth,
    the node ids of its free crown surface and of its root surface (PDL inner side);
    pdl_outer_nodes: per tooth, the PDL's bone side; base_nodes: the bone block's base;
    frame: 4x4 model frame -> LPS; params and quality as recorded.
    """

    nodes: np.ndarray
    tets: np.ndarray
    region: np.ndarray
    tooth: np.ndarray
    tooth_names: list[str]
    crown_nodes: list[np.ndarray]
    root_nodes: list[np.ndarray]
    pdl_outer_nodes: list[np.ndarray]
    base_nodes: np.ndarray
    frame: np.ndarray
    params: dict
    quality: dict


def tooth_size(teeth, triangles: int = 2300) -> float:
    """The element size (mm, to 0.05 mm) that covers the teeth's outer surfaces (one or a list of
    `ToothSurfaces`) with about `triangles` isotropic triangles: 0.6 mm for the phantom
    mandibular premolar, 0.8 mm for the phantom molar.

    Why scaled to the tooth: every tooth then gets about the same number of surface (and PDL)
    nodes, which is what FEBio's skyline solver pays for (its work grows with the square of the
    nodes in a cross-section); a molar at the premolar's 0.6 mm has twice the equations and
    six times the factorisation work.
    """
    teeth = [teeth] if isinstance(teeth, ToothSurfaces) else list(teeth)
    area = sum(float(t.outer.area) for t in teeth)
    return round(np.sqrt(area / (triangles * np.sqrt(3) / 4)) / 0.05) * 0.05


def tooth_model_mesh(teeth, *, size: float = 0.6, pdl_thickness: float = 0.25, pdl_layers: int = 2,
                     crest_depth: float = 1.5, bone_margin: float = 2.5, bone_below_apex: float = 2.0,
                     bone_size: float | None = None, graded: bool = True, pulp: str = "void",
                     cortical_thickness: float | None = None, normal_smoothing: int = 4,
                     frame: np.ndarray | None = None, strict: bool = False,
                     progress=None) -> ToothMesh:
    """Mesh teeth (`ToothSurfaces`, one or a list in a common frame) with PDL and bone.

    Parameters
    ----------
    size : element size (mm) on the tooth surfaces (edge length target).
    pdl_thickness, pdl_layers : PDL shell thickness (mm) and element layers across it.
    crest_depth : alveolar crest (bone top) below the cervical line (mm); the PDL covers the root
        below it.
    bone_margin, bone_below_apex : bone block extent beyond the PDL sideways and below (mm).
    bone_size : element size on the bone block faces and inside (default 2 * size).
    graded : element sizes grow from `size` at the tooth's surfaces (crown, root, PDL, pulp) to
        `bone_size` over three elements into the tooth and the bone (the stiff tooth's interior
        needs no surface resolution, and FEBio's skyline solver pays for every node of a
        cross-section); False keeps `size` throughout the tooth.
    pulp : "void" (a cavity), "region" (its own material) or "dentine" (filled as dentine); when
        the pulp cannot be meshed, the model is meshed with the pulp filled and
        ``params["pulp_fallback"]`` says why, unless `strict`.
    strict : raise `MeshingError` instead of falling back to a filled pulp.
    cortical_thickness : if given, bone elements within this distance (mm) of the block's outer
        faces and top are "cortical_bone", the rest "trabecular_bone"; otherwise all "bone".
    frame : 4x4 model frame -> LPS recorded with the mesh (default identity).
    progress : callable(stage), optional
        Told the name of each meshing stage as it starts (a tooth's surfaces, the volume mesh,
        the quality report), e.g. to drive a progress bar.

    See the module docstring for the route and why it was chosen.
    """
    args = dict(size=size, pdl_thickness=pdl_thickness, pdl_layers=pdl_layers, crest_depth=crest_depth,
                bone_margin=bone_margin, bone_below_apex=bone_below_apex, bone_size=bone_size, graded=graded,
                cortical_thickness=cortical_thickness, normal_smoothing=normal_smoothing, frame=frame,
                progress=progress or (lambda stage: None))
    teeth = [teeth] if isinstance(teeth, ToothSurfaces) else list(teeth)
    try:
        return _mesh_teeth(teeth, pulp=pulp, **args)
    except MeshingError as exc:
        if pulp == "dentine" or all(t.pulp is None for t in teeth):
            raise
        if strict:
            raise MeshingError(f"meshing with pulp {pulp!r} failed ({exc}); strict: the pulp is not filled as "
                               "dentine instead") from None
        # thin canals remeshed at this size can touch the root surface: retry with a filled pulp
        mesh = _mesh_teeth(teeth, pulp="dentine", **args)
        mesh.params["pulp_fallback"] = f"pulp {pulp!r} failed ({exc}); meshed with the pulp filled as dentine"
        return mesh


@dataclass
class _Boundary:
    """The shared boundary triangulations that gmsh fills, assembled in global node ids.

    chunks: node coordinate blocks in id order; surfaces: triangle arrays; volumes: per gmsh
    volume its surface loops (outer first, then cavities), as surface indices; kinds: per
    volume ("tooth" | "pulp" | "bone", tooth index or -1)."""

    chunks: list = field(default_factory=list)
    count: int = 0
    surfaces: list = field(default_factory=list)
    volumes: list = field(default_factory=list)
    kinds: list = field(default_factory=list)

    def add_nodes(self, xyz: np.ndarray) -> int:
        """Append nodes; returns the global id of the first."""
        base = self.count
        self.chunks.append(np.asarray(xyz, float))
        self.count += len(xyz)
        return base

    def add_surface(self, tri: np.ndarray) -> int:
        self.surfaces.append(np.asarray(tri))
        return len(self.surfaces) - 1

    def nodes(self) -> np.ndarray:
        return np.vstack(self.chunks)


@dataclass
class _ToothBoundary:
    """What one tooth contributes: PDL tets and the node ids of its crown, root and PDL outer
    surfaces; the PDL's rim on the crest plane (global ids and points) for the bone's top face;
    the surface index of the PDL's bone side."""

    pdl_tets: np.ndarray
    crown_nodes: np.ndarray
    root_nodes: np.ndarray
    outer_nodes: np.ndarray
    ring_ids: np.ndarray
    ring_points: np.ndarray
    outer_surface: int


def _pdl_offset(root_pts, root_f, on_ring, pdl_thickness, pdl_layers, normal_smoothing, name):
    """The PDL's node layers along smoothed root normals and its prism tets (local ids: layer 0
    = the root vertices, layer k = k-th offset); the normals are smoothed more until no tet folds."""
    n = len(root_pts)
    for attempt in range(4):
        normals = _vertex_normals(root_pts, root_f, on_ring, normal_smoothing * 4 ** attempt)
        layers = np.vstack([root_pts + (k / pdl_layers) * pdl_thickness * normals for k in range(1, pdl_layers + 1)])
        tets = np.concatenate([prism_tets(root_f + k * n, root_f + (k + 1) * n) for k in range(pdl_layers)])
        vol = tet_signed_volumes(np.vstack([root_pts, layers]), tets)
        if vol.min() > 0:
            return layers, tets
    raise MeshingError(f"{name}: the {pdl_thickness} mm PDL offset folds at {(vol <= 0).sum()} places even with "
                       "smoothed normals (root surface too curved for this thickness/size)")


def _add_tooth(boundary: _Boundary, tooth, ti: int, z_crest: float, *, size, pdl_thickness, pdl_layers,
               normal_smoothing, pulp) -> _ToothBoundary:
    """Steps 1-3 for one tooth: remesh its surface, cut it at the crest, build the PDL layers;
    adds its crown, root, PDL-outer (and pulp) surfaces and its tooth (and pulp) volume."""
    verts, faces = remesh_surface(tooth.outer.vertices, tooth.outer.faces, size)
    verts, faces, below = split_at_plane(verts, faces, z_crest, 0.3 * size)
    loops = _boundary_loops(faces[below])
    if len(loops) != 1:
        raise MeshingError(f"{tooth.name}: the crest plane z={z_crest:.2f} cuts the tooth in {len(loops)} loops; "
                           "expected one (change crest_depth)")
    root_v = np.unique(faces[below])
    local = np.full(len(verts), -1)
    local[root_v] = np.arange(len(root_v))
    root_f = local[faces[below]]
    ring = local[loops[0]]
    on_ring = np.zeros(len(root_v), bool)
    on_ring[ring] = True
    layers, tets = _pdl_offset(verts[root_v], root_f, on_ring, pdl_thickness, pdl_layers, normal_smoothing, tooth.name)
    if (layers[:, 2] > z_crest + 1e-9).any():
        raise MeshingError(f"{tooth.name}: the PDL offset rises above the crest plane; increase crest_depth")
    base = boundary.add_nodes(verts)
    first_layer = boundary.add_nodes(layers)
    # local stack index -> global id: layer 0 = the root surface vertices, then the offset layers
    stack_global = np.concatenate([base + root_v, first_layer + np.arange(len(layers))])
    outer_ids = stack_global[pdl_layers * len(root_v) + np.arange(len(root_v))]
    crown = boundary.add_surface(base + faces[~below])
    root = boundary.add_surface(base + faces[below])
    outer_surface = boundary.add_surface(outer_ids[root_f])
    tooth_loops = [[crown, root]]
    if pulp != "dentine" and tooth.pulp is not None:
        # one cavity per connected piece: a segmented pulp may come in several (a chamber and a
        # detached canal), which gmsh remeshes one by one but not together
        for piece in tooth.pulp.split(only_watertight=False):
            try:
                pv, pf = remesh_surface(piece.vertices, piece.faces, 0.5 * size)
            except MeshingError as exc:
                raise MeshingError(f"{tooth.name}: pulp surface could not be remeshed ({exc})") from None
            cavity = boundary.add_surface(boundary.add_nodes(pv) + pf)
            tooth_loops.append([cavity])
            if pulp == "region":
                boundary.volumes.append([[cavity]])
                boundary.kinds.append(("pulp", ti))
    boundary.volumes.append(tooth_loops)
    boundary.kinds.append(("tooth", ti))
    return _ToothBoundary(stack_global[tets], base + np.setdiff1d(np.unique(faces[~below]), root_v), base + root_v,
                          outer_ids, outer_ids[ring], layers[-len(root_v):][ring], outer_surface)


def _add_bone(boundary: _Boundary, teeth: list[_ToothBoundary], z_crest, bone_margin, bone_below_apex,
              bone_size) -> tuple[np.ndarray, np.ndarray]:
    """Step 4: the bone block's surface around the PDLs (top face at the crest with the PDL rims
    as holes, their nodes shared) and the bone volume. Returns the block's corners (lo, hi)."""
    outer = boundary.nodes()[np.concatenate([t.outer_nodes for t in teeth])]
    lo, hi = outer.min(0) - bone_margin, outer.max(0) + bone_margin
    lo[2], hi[2] = outer[:, 2].min() - bone_below_apex, z_crest
    box_v, box_f, box_ring_ids = box_surface(lo, hi, [t.ring_points for t in teeth], bone_size)
    # the box ring points are the PDL ring points (gmsh keeps geo points exactly)
    ring_err = max(np.abs(box_v[ids] - t.ring_points).max() for t, ids in zip(teeth, box_ring_ids))
    if ring_err > 1e-9:
        raise MeshingError(f"bone top face does not meet the PDL ring (gap {ring_err:.2e} mm)")
    box_global = np.full(len(box_v), -1)
    for t, ids in zip(teeth, box_ring_ids):
        box_global[ids] = t.ring_ids
    fresh = box_global < 0
    box_global[fresh] = boundary.add_nodes(box_v[fresh]) + np.arange(fresh.sum())
    block = boundary.add_surface(box_global[box_f])
    boundary.volumes.append([[block] + [t.outer_surface for t in teeth]])
    boundary.kinds.append(("bone", -1))
    return lo, hi


def _regions(nodes, kinds, vol_tets, teeth, lo, hi, cortical_thickness):
    """Step 6: positively oriented tets per gmsh volume with their region codes and tooth index;
    enamel/dentine by the enamel test at the centroid, cortical/trabecular by depth below the
    block's faces."""
    code = {name: i for i, name in enumerate(REGIONS)}
    tets, region, tooth_of = [], [], []
    for (kind, ti), t in zip(kinds, vol_tets):
        t = orient_positive(nodes, t)
        centre = nodes[t].mean(axis=1)
        if kind == "tooth":
            enamel = np.asarray(teeth[ti].enamel_inside(centre), bool)
            region.append(np.where(enamel, code["enamel"], code["dentine"]))
        elif kind == "pulp":
            region.append(np.full(len(t), code["pulp"]))
        elif cortical_thickness is None:
            region.append(np.full(len(t), code["bone"]))
        else:
            depth = np.min(np.column_stack([centre - lo, hi - centre]), axis=1)
            region.append(np.where(depth < cortical_thickness, code["cortical_bone"], code["trabecular_bone"]))
        tets.append(t)
        tooth_of.append(np.full(len(t), ti))
    return tets, region, tooth_of


def _mesh_teeth(teeth, *, size, pdl_thickness, pdl_layers, crest_depth, bone_margin, bone_below_apex, bone_size,
                graded, pulp, cortical_thickness, normal_smoothing, frame, progress) -> ToothMesh:
    t_start = time.perf_counter()
    if pulp not in ("void", "region", "dentine"):
        raise ValueError(f"pulp={pulp!r}: expected 'void', 'region' or 'dentine'")
    if not (size > 0 and pdl_thickness > 0 and pdl_layers >= 1 and crest_depth >= 0):
        raise ValueError(f"size={size}, pdl_thickness={pdl_thickness}, pdl_layers={pdl_layers}, "
                         f"crest_depth={crest_depth}: need positive values")
    bone_size = 2.0 * size if bone_size is None else float(bone_size)
    z_crest = min(t.cej_z for t in teeth) - crest_depth
    boundary, parts, timing = _Boundary(), [], {}
    for ti, tooth in enumerate(teeth):
        progress(f"{tooth.name}: surfaces and PDL layers")
        t0 = time.perf_counter()
        parts.append(_add_tooth(boundary, tooth, ti, z_crest, size=size, pdl_thickness=pdl_thickness,
                                pdl_layers=pdl_layers, normal_smoothing=normal_smoothing, pulp=pulp))
        timing[f"{tooth.name}_surfaces_s"] = round(time.perf_counter() - t0, 3)
    progress("bone block and volume mesh")
    t0 = time.perf_counter()
    lo, hi = _add_bone(boundary, parts, z_crest, bone_margin, bone_below_apex, bone_size)
    boundary_nodes = boundary.nodes()
    block = len(boundary.surfaces) - 1  # the bone block's outer faces, meshed at bone_size
    new_nodes, vol_tets = mesh_volumes(boundary_nodes, boundary.surfaces, boundary.volumes, bone_size,
                                       graded_from=list(range(block)) if graded else None, fine_size=size)
    nodes = np.vstack([boundary_nodes, new_nodes])
    timing["volume_mesh_s"] = round(time.perf_counter() - t0, 3)
    tets, region, tooth_of = _regions(nodes, boundary.kinds, vol_tets, teeth, lo, hi, cortical_thickness)
    tets += [p.pdl_tets for p in parts]
    region += [np.full(len(p.pdl_tets), REGIONS.index("pdl")) for p in parts]
    tooth_of += [np.full(len(p.pdl_tets), ti) for ti, p in enumerate(parts)]
    tets, region, tooth_of = np.concatenate(tets), np.concatenate(region), np.concatenate(tooth_of)
    from .quality import quality_report

    progress("quality report")
    root_nodes, outer_nodes = [p.root_nodes for p in parts], [p.outer_nodes for p in parts]
    quality = quality_report(nodes, tets, region, REGIONS, shell={
        "region": "pdl", "inner_nodes": np.concatenate(root_nodes), "outer_nodes": np.concatenate(outer_nodes)})
    params = {"mesher": f"gmsh {gmsh_version()} (surface remeshing, discrete-volume Delaunay) + prism-layer PDL",
              "size_mm": size, "pdl_thickness_mm": pdl_thickness, "pdl_layers": pdl_layers,
              "crest_depth_mm": crest_depth, "crest_z_mm": float(z_crest), "bone_margin_mm": bone_margin,
              "bone_below_apex_mm": bone_below_apex, "bone_size_mm": bone_size, "graded": graded, "pulp": pulp,
              "cortical_thickness_mm": cortical_thickness, "normal_smoothing": normal_smoothing,
              "bone_box_mm": [lo.tolist(), hi.tolist()], "teeth": [t.name for t in teeth],
              "sources": [t.source for t in teeth],
              "timing": {**timing, "total_s": round(time.perf_counter() - t_start, 3)}}
    return ToothMesh(nodes, tets, region, tooth_of, [t.name for t in teeth], [p.crown_nodes for p in parts],
                     root_nodes, outer_nodes, np.flatnonzero(np.isclose(nodes[:, 2], lo[2])),
                     np.eye(4) if frame is None else np.asarray(frame), params, quality)
