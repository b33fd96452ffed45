"""Tetrahedral meshes: structured boxes for validation, and multi-material tooth models.

Tooth models (`tooth_model_mesh`) are built in six steps:

1. The tooth's outer surface (a watertight triangle mesh: a record's ``tooth/<k>/outer`` or the
   phantom's marching-cubes surface) is remeshed by gmsh to the element size (discrete surface,
   ``classifySurfaces`` + ``createGeometry`` + 2D meshing: isotropic triangles, ~4 s per molar).
2. It is cut by the alveolar-crest plane (``crest_depth`` below the cervical line): above it is
   the free crown surface, below it the root surface facing the PDL.
3. The PDL is built geometrically as an offset of the root surface: `pdl_layers` layers of
   prisms along smoothed outward normals (total thickness `pdl_thickness`), split into tets by
   the vertex-index rule of Dompierre et al. (1999), so neighbouring prisms share face diagonals
   and the PDL is conforming with exactly `pdl_layers` element layers. At 0.2 mm voxels the PDL
   is not resolved by CBCT labels; isotropic tets with two layers across 0.25 mm need edges of
   ~0.125 mm: for the phantom molar's 66 mm^3 PDL that is ~290k tets in the PDL alone, against
   30k prism tets at the default 0.6 mm.
4. The bone block (box around the roots, top face at the crest with one hole per tooth) is
   triangulated by gmsh (plane surfaces, hole boundary = the PDL's outer ring, kept exactly).
5. gmsh's 3D Delaunay mesher fills the discrete volumes bounded by these shared triangulations
   (tooth, optional pulp, bone), so all interfaces share nodes by construction.
6. Enamel and dentine are assigned per tooth element from the enamel inside test at the element
   centroid (the enamel-dentine junction therefore follows element faces; both are stiff
   and it is not a boundary of the gmsh volumes); the cortical shell likewise by distance to
   the bone block's outer faces.

Element order: tet4 by default; `elevate_to_tet10` (``--order 2``) adds straight-edge midpoint
nodes. Linear tets lock in the near-incompressible PDL (v = 0.45) and in bending: they are
too stiff, so compare with tet10 before trusting PDL stresses (measured in
scripts/bench/bench_fea.py and tests/test_fea_tooth.py).

Why this route: TetGen wrappers left slivers and fTetWild has no region labels (DESIGN.md);
gmsh meshes discrete volumes from shared triangulations robustly and quickly, and building the
thin PDL as prism layers gives the required layers at a fraction of the element count.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .materials import REGIONS
from .model import TRI6_EDGES, boundary_facets, tet_signed_volumes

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


class MeshingError(RuntimeError):
    pass


@dataclass
class ToothSurfaces:
    """One tooth in the model frame (mm): +z occlusal, crown above z = `cej_z`.

    outer: watertight outward surface; enamel_inside: points (n, 3) -> bool; pulp: watertight
    pulp surface or None; name: label used for region and set names.
    """

    outer: object  # trimesh.Trimesh
    enamel_inside: Callable[[np.ndarray], np.ndarray]
    pulp: object | None = None
    cej_z: float = 0.0
    name: str = "tooth1"
    source: dict = field(default_factory=dict)


def phantom_surfaces(tooth_type: str, params: dict | None = None, offset=(0.0, 0.0, 0.0), name: str = "tooth1",
                     voxel_mm: float = 0.25) -> ToothSurfaces:
    """Surfaces of a phantom tooth (`dentdb.phantom`), translated by `offset` (mm).

    `voxel_mm` is the marching-cubes step of the input surfaces (the pulp uses 2/3 of it); they
    are remeshed to the element size afterwards, so it only needs to resolve the shape.
    """
    from dentdb.phantom import tooth_mesh, tooth_signed_distance

    params = dict(params or {})
    off = np.asarray(offset, float)
    outer = tooth_mesh(tooth_type, params, "tooth", voxel_mm=voxel_mm)
    pulp = tooth_mesh(tooth_type, params, "pulp", voxel_mm=voxel_mm * 2 / 3)
    outer.apply_translation(off)
    pulp.apply_translation(off)

    def enamel_inside(p):
        return tooth_signed_distance(tooth_type, params, "enamel", np.asarray(p) - off, method="implicit") < 0

    return ToothSurfaces(outer, enamel_inside, pulp, cej_z=float(off[2]), name=name,
                         source={"phantom": tooth_type, "params": params, "offset_mm": off.tolist()})


def _frame_from_axis(axis) -> np.ndarray:
    """Rotation (3x3, det +1) whose third row is `axis`: maps LPS to a frame with z = axis."""
    z = np.asarray(axis, float) / np.linalg.norm(axis)
    helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.array([x, np.cross(z, x), z])


def record_surfaces(record, tooth: int = 1, frame: np.ndarray | None = None) -> tuple[ToothSurfaces, np.ndarray]:
    """Surfaces of tooth `tooth` of a stored record, in a tooth frame.

    The frame has z along the tooth's long axis (record.teeth[k]["long_axis"]) pointing to the
    enamel, and z = 0 at the cervical line (the lowest enamel vertex). Returns
    (surfaces, frame 4x4 mapping frame -> LPS). A given `frame` (4x4) is reused (two teeth).
    """
    names = record.mesh_names()
    need = [f"tooth/{tooth}/outer", f"tooth/{tooth}/enamel"]
    missing = [n for n in need if n not in names]
    if missing:
        raise ValueError(f"record {getattr(record, 'record_id', '')}: meshes {missing} not stored (have {names})")
    outer, enamel = record.mesh(need[0]), record.mesh(need[1])
    pulp = record.mesh(f"tooth/{tooth}/pulp") if f"tooth/{tooth}/pulp" in names else None
    if frame is None:
        info = next((t for t in record.teeth if int(t.get("index", -1)) == tooth), None)
        axis = np.asarray(info["long_axis"], float) if info and "long_axis" in info else \
            np.linalg.svd(outer.vertices - outer.vertices.mean(0))[2][0]
        if np.dot(enamel.vertices.mean(0) - outer.vertices.mean(0), axis) < 0:
            axis = -axis
        rot = _frame_from_axis(axis)
        local = (enamel.vertices - outer.vertices.mean(0)) @ rot.T
        origin = outer.vertices.mean(0) + rot[2] * local[:, 2].min()
        frame = np.eye(4)
        frame[:3, :3] = rot.T
        frame[:3, 3] = origin
    inv = np.linalg.inv(frame)

    def to_frame(m):
        m = m.copy()
        m.apply_transform(inv)
        if m.volume < 0:
            m.invert()
        return m

    outer_f, enamel_f = to_frame(outer), to_frame(enamel)
    for m, n in ((outer_f, need[0]), (enamel_f, need[1])):
        if not m.is_watertight:
            raise ValueError(f"record mesh {n} is not watertight; cannot build a solid model from it")
    inside = _inside_test(enamel_f)

    cej = float(enamel_f.vertices[:, 2].min())
    surf = ToothSurfaces(outer_f, inside, to_frame(pulp) if pulp is not None and pulp.is_watertight else None,
                         cej_z=cej, name=f"tooth{tooth}", source={"record_tooth": tooth})
    return surf, frame


def _inside_test(mesh) -> Callable[[np.ndarray], np.ndarray]:
    """Fast point-in-closed-mesh test (open3d ray casting)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))

    def inside(points):
        pts = o3d.core.Tensor(np.asarray(points, np.float32).reshape(-1, 3))
        return scene.compute_occupancy(pts).numpy() > 0.5

    return inside


def _gmsh_session():
    import gmsh

    if gmsh.isInitialized():
        gmsh.finalize()
    gmsh.initialize(interruptible=False)
    gmsh.option.setNumber("General.Terminal", 0)
    gmsh.option.setNumber("General.NumThreads", 1)
    return gmsh


def remesh_surface(vertices: np.ndarray, faces: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    """Isotropic remeshing of a closed triangle surface with gmsh (target edge length `size`)."""
    gmsh = _gmsh_session()
    try:
        gmsh.model.add("remesh")
        gmsh.model.addDiscreteEntity(2, 1)
        gmsh.model.mesh.addNodes(2, 1, np.arange(1, len(vertices) + 1), np.asarray(vertices, float).ravel())
        gmsh.model.mesh.addElementsByType(1, 2, [], (np.asarray(faces) + 1).ravel())
        # smooth anatomy: no feature angle; split into patches that gmsh can parametrise
        gmsh.model.mesh.classifySurfaces(np.pi, True, True, np.pi)
        gmsh.model.mesh.createGeometry()
        for name, value in (("Mesh.MeshSizeMin", 0.7 * size), ("Mesh.MeshSizeMax", size),
                            ("Mesh.MeshSizeFromCurvature", 0), ("Mesh.Algorithm", 6)):
            gmsh.option.setNumber(name, value)
        gmsh.model.mesh.generate(2)
        tags, xyz, _ = gmsh.model.mesh.getNodes()
        index = np.full(int(tags.max()) + 1, -1)
        index[tags] = np.arange(len(tags))
        tri = np.concatenate([gmsh.model.mesh.getElementsByType(2, s)[1] for _, s in gmsh.model.getEntities(2)])
        tri = index[tri.reshape(-1, 3)]
    finally:
        gmsh.finalize()
    used = np.unique(tri)
    remap = np.full(len(tags), -1)
    remap[used] = np.arange(len(used))
    verts, tri = xyz.reshape(-1, 3)[used], remap[tri]
    return verts, _orient_outward(verts, tri)


def _orient_outward(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    import trimesh

    m = trimesh.Trimesh(verts, faces, process=False)
    trimesh.repair.fix_winding(m)
    if m.volume < 0:
        m.invert()
    if not m.is_watertight:
        raise MeshingError(f"remeshed surface is not watertight ({len(faces)} triangles)")
    return np.asarray(m.faces)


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


def _box_surface(lo, hi, rings: list[np.ndarray], size: float) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Triangulated surface of the bone box [lo, hi] whose top face has one hole per ring
    (ordered (m, 3) points in the plane z = hi[2]); ring points are kept exactly (no new nodes
    on the ring). Returns (verts, faces, ring_vertex_ids)."""
    gmsh = _gmsh_session()
    try:
        geo = gmsh.model.geo
        x0, y0, z0 = lo
        x1, y1, z1 = hi
        c = {(i, j, k): geo.addPoint([x0, x1][i], [y0, y1][j], [z0, z1][k], size)
             for i in (0, 1) for j in (0, 1) for k in (0, 1)}

        def loop(points):
            lines = [geo.addLine(points[n], points[(n + 1) % len(points)]) for n in range(len(points))]
            return geo.addCurveLoop(lines), lines

        faces = [[c[0, 0, 0], c[0, 1, 0], c[1, 1, 0], c[1, 0, 0]],  # bottom
                 [c[0, 0, 0], c[1, 0, 0], c[1, 0, 1], c[0, 0, 1]], [c[1, 0, 0], c[1, 1, 0], c[1, 1, 1], c[1, 0, 1]],
                 [c[1, 1, 0], c[0, 1, 0], c[0, 1, 1], c[1, 1, 1]], [c[0, 1, 0], c[0, 0, 0], c[0, 0, 1], c[0, 1, 1]]]
        # geo lines are created per loop; shared box edges must be the same line entity
        line_of = {}

        def shared_loop(points):
            tags = []
            for n in range(len(points)):
                a, b = points[n], points[(n + 1) % len(points)]
                if (b, a) in line_of:
                    tags.append(-line_of[b, a])
                else:
                    line_of[a, b] = geo.addLine(a, b)
                    tags.append(line_of[a, b])
            return geo.addCurveLoop(tags)

        for f in faces:
            geo.addPlaneSurface([shared_loop(f)])
        top_outer = shared_loop([c[0, 0, 1], c[1, 0, 1], c[1, 1, 1], c[0, 1, 1]])
        ring_points, holes, ring_lines = [], [], []
        for ring in rings:
            pts = [geo.addPoint(*p, size) for p in ring]
            tag, lines = loop(pts)
            ring_points.append(pts)
            holes.append(tag)
            ring_lines += lines
        geo.addPlaneSurface([top_outer] + holes)
        geo.synchronize()
        for line in ring_lines:
            gmsh.model.mesh.setTransfiniteCurve(line, 2)
        gmsh.option.setNumber("Mesh.MeshSizeMax", size)
        gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 1)
        gmsh.model.mesh.generate(2)
        tags, xyz, _ = gmsh.model.mesh.getNodes()
        index = np.full(int(tags.max()) + 1, -1)
        index[tags] = np.arange(len(tags))
        tri = index[np.concatenate([gmsh.model.mesh.getElementsByType(2, s)[1] for _, s in gmsh.model.getEntities(2)]).reshape(-1, 3)]
        ring_ids = [index[np.array([gmsh.model.mesh.getNodes(0, p)[0][0] for p in pts])] for pts in ring_points]
    finally:
        gmsh.finalize()
    return xyz.reshape(-1, 3), tri, ring_ids


def _mesh_volumes(nodes: np.ndarray, surfaces: list[np.ndarray], volumes: list[list[int]], size: float) -> list[np.ndarray]:
    """gmsh 3D Delaunay of discrete volumes bounded by shared triangulations.

    nodes: all boundary nodes (global ids = row index); surfaces: triangle arrays (global ids);
    volumes: per volume, its surface loops (outer first, then cavities), each a list of surface
    indices. Returns (new_nodes, tets per volume) with
    tets in global ids (new interior nodes appended after `nodes`)."""
    gmsh = _gmsh_session()
    try:
        gmsh.model.add("volumes")
        for s, tri in enumerate(surfaces, start=1):
            gmsh.model.addDiscreteEntity(2, s)
        gmsh.model.mesh.addNodes(2, 1, np.arange(1, len(nodes) + 1), np.asarray(nodes, float).ravel())
        for s, tri in enumerate(surfaces, start=1):
            gmsh.model.mesh.addElementsByType(s, 2, [], (np.asarray(tri) + 1).ravel())
        for v, loops in enumerate(volumes, start=1):
            tags = [gmsh.model.geo.addSurfaceLoop([b + 1 for b in loop]) for loop in loops]
            gmsh.model.geo.addVolume(tags, v)
        gmsh.model.geo.synchronize()
        for name, value in (("Mesh.MeshSizeMax", size), ("Mesh.Algorithm3D", 1), ("Mesh.Optimize", 1),
                            ("Mesh.OptimizeThreshold", 0.3), ("Mesh.OptimizeNetgen", 1)):
            gmsh.option.setNumber(name, value)
        gmsh.model.mesh.generate(3)
        tags, xyz, _ = gmsh.model.mesh.getNodes()
        index = np.full(int(tags.max()) + 1, -1)
        extra = tags > len(nodes)
        index[tags[~extra]] = tags[~extra] - 1
        index[tags[extra]] = len(nodes) + np.arange(extra.sum())
        new_nodes = xyz.reshape(-1, 3)[extra]
        tets = []
        for v in range(1, len(volumes) + 1):
            types, _, conn = gmsh.model.mesh.getElements(3, v)
            if len(types) == 0 or types[0] != 4:
                raise MeshingError(f"gmsh produced no tetrahedra for volume {v}")
            tets.append(index[conn[0].reshape(-1, 4)])
    except Exception as exc:  # gmsh raises plain Exception with its log message
        raise MeshingError(f"gmsh 3D meshing failed: {exc}") from None
    finally:
        gmsh.finalize()
    return new_nodes, tets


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


def tooth_model_mesh(teeth, *, size: float = 0.6, pdl_thickness: float = 0.25, pdl_layers: int = 2,
                     crest_depth: float = 1.5, bone_margin: float = 2.5, bone_below_apex: float = 2.0,
                     bone_size: float | None = None, pulp: str = "void", cortical_thickness: float | None = None,
                     normal_smoothing: int = 4, frame: np.ndarray | None = None) -> ToothMesh:
    """Mesh teeth (`ToothSurfaces`, one or a list in a common frame) with PDL and bone.

    Parameters
    ----------
    size : element size (mm) on the tooth surfaces (edge length target).
    pdl_thickness, pdl_layers : PDL shell thickness (mm) and element layers across it.
    crest_depth : alveolar crest (bone top) below the cervical line (mm); the PDL covers the root
        below it.
    bone_margin, bone_below_apex : bone block extent beyond the PDL sideways and below (mm).
    bone_size : element size on the bone block faces and inside (default 2 * size).
    pulp : "void" (a cavity), "region" (its own material) or "dentine" (filled as dentine); when
        the volume mesher fails with the pulp surface, the model is meshed with the pulp filled
        and ``params["pulp_fallback"]`` says so.
    cortical_thickness : if given, bone elements within this distance (mm) of the block's outer
        faces and top are "cortical_bone", the rest "trabecular_bone"; otherwise all "bone".
    frame : 4x4 model frame -> LPS recorded with the mesh (default identity).

    See the module docstring for the route and why it was chosen.
    """
    args = dict(size=size, pdl_thickness=pdl_thickness, pdl_layers=pdl_layers, crest_depth=crest_depth,
                bone_margin=bone_margin, bone_below_apex=bone_below_apex, bone_size=bone_size,
                cortical_thickness=cortical_thickness, normal_smoothing=normal_smoothing, frame=frame)
    teeth = [teeth] if isinstance(teeth, ToothSurfaces) else list(teeth)
    try:
        return _mesh_teeth(teeth, pulp=pulp, **args)
    except MeshingError as exc:
        if pulp == "dentine" or all(t.pulp is None for t in teeth):
            raise
        # thin canals remeshed at this size can touch the root surface: retry with a filled pulp
        mesh = _mesh_teeth(teeth, pulp="dentine", **args)
        mesh.params["pulp_fallback"] = f"pulp {pulp!r} failed ({exc}); meshed with the pulp filled as dentine"
        return mesh


def _mesh_teeth(teeth, *, size, pdl_thickness, pdl_layers, crest_depth, bone_margin, bone_below_apex, bone_size,
                pulp, cortical_thickness, normal_smoothing, frame) -> ToothMesh:
    t_start = time.perf_counter()
    if pulp not in ("void", "region", "dentine"):
        raise ValueError(f"pulp={pulp!r}: expected 'void', 'region' or 'dentine'")
    if not (size > 0 and pdl_thickness > 0 and pdl_layers >= 1 and crest_depth >= 0):
        raise ValueError(f"size={size}, pdl_thickness={pdl_thickness}, pdl_layers={pdl_layers}, crest_depth={crest_depth}: need positive values")
    bone_size = 2.0 * size if bone_size is None else float(bone_size)
    z_crest = min(t.cej_z for t in teeth) - crest_depth
    chunks, surfaces, volumes, volume_kind = [], [], [], []
    pdl_tets, pdl_tooth, crown_nodes, root_nodes, outer_nodes, rings, outer_surface_ids = [], [], [], [], [], [], []
    count = 0
    timing = {}
    for ti, tooth in enumerate(teeth):
        t0 = time.perf_counter()
        verts, faces = remesh_surface(tooth.outer.vertices, tooth.outer.faces, size)
        verts, faces, below = split_at_plane(verts, faces, z_crest, 0.3 * size)
        loops = _boundary_loops(faces[below])
        if len(loops) != 1:
            raise MeshingError(f"{tooth.name}: the crest plane z={z_crest:.2f} cuts the tooth in {len(loops)} loops; expected one (change crest_depth)")
        root_v = np.unique(faces[below])
        local = np.full(len(verts), -1)
        local[root_v] = np.arange(len(root_v))
        root_f = local[faces[below]]
        on_ring = np.zeros(len(root_v), bool)
        on_ring[local[loops[0]]] = True
        base = count
        for attempt in range(4):
            normals = _vertex_normals(verts[root_v], root_f, on_ring, normal_smoothing * 4 ** attempt)
            layers = [verts[root_v] + (k / pdl_layers) * pdl_thickness * normals for k in range(1, pdl_layers + 1)]
            tets = [prism_tets(root_f + k * len(root_v), root_f + (k + 1) * len(root_v))
                    for k in range(pdl_layers)]
            stack = np.vstack([verts[root_v]] + layers)
            vol = np.concatenate([tet_signed_volumes(stack, t) for t in tets])
            if vol.min() > 0:
                break
        else:
            raise MeshingError(f"{tooth.name}: the {pdl_thickness} mm PDL offset folds at {(vol <= 0).sum()} places even with smoothed normals (root surface too curved for this thickness/size)")
        if (np.vstack(layers)[:, 2] > z_crest + 1e-9).any():
            raise MeshingError(f"{tooth.name}: the PDL offset rises above the crest plane; increase crest_depth")
        n_layer_nodes = len(root_v) * pdl_layers
        layer_global = base + len(verts) + np.arange(n_layer_nodes)
        # local stack index -> global id: layer 0 = the root surface vertices, then new nodes
        stack_global = np.concatenate([base + root_v, layer_global])
        pdl_tets.append(stack_global[np.concatenate(tets)])
        pdl_tooth.append(np.full(sum(len(t) for t in tets), ti))
        chunks += [verts, np.vstack(layers)]
        count += len(verts) + n_layer_nodes
        outer_ids = stack_global[pdl_layers * len(root_v) + np.arange(len(root_v))]
        crown_nodes.append(base + np.setdiff1d(np.unique(faces[~below]), root_v))
        root_nodes.append(base + root_v)
        outer_nodes.append(outer_ids)
        rings.append((outer_ids[local[loops[0]]], np.vstack(layers)[-len(root_v):][local[loops[0]]]))
        s_crown, s_root = len(surfaces), len(surfaces) + 1
        surfaces += [base + faces[~below], base + faces[below]]
        outer_surface_ids.append(len(surfaces))
        surfaces.append(outer_ids[root_f])
        tooth_bounds = [[s_crown, s_root]]
        if pulp != "dentine" and tooth.pulp is not None:
            try:
                pv, pf = remesh_surface(tooth.pulp.vertices, tooth.pulp.faces, 0.5 * size)
            except Exception as exc:  # gmsh raises plain Exception
                raise MeshingError(f"{tooth.name}: pulp surface could not be remeshed ({exc})") from None
            surfaces.append(count + pf)
            chunks.append(pv)
            count += len(pv)
            tooth_bounds.append([len(surfaces) - 1])
            if pulp == "region":
                volumes.append([[len(surfaces) - 1]])
                volume_kind.append(("pulp", ti))
        volumes.append(tooth_bounds)
        volume_kind.append(("tooth", ti))
        timing[f"{tooth.name}_surfaces_s"] = round(time.perf_counter() - t0, 3)
    # bone block
    t0 = time.perf_counter()
    pdl_pts = np.vstack([c for c in chunks])
    all_outer = np.concatenate(outer_nodes)
    lo = pdl_pts[all_outer].min(0) - bone_margin
    hi = pdl_pts[all_outer].max(0) + bone_margin
    lo[2] = pdl_pts[all_outer][:, 2].min() - bone_below_apex
    hi[2] = z_crest
    box_v, box_f, box_ring_ids = _box_surface(lo, hi, [r[1] for r in rings], bone_size)
    box_global = np.full(len(box_v), -1)
    for (ring_global, _), ids in zip(rings, box_ring_ids):
        box_global[ids] = ring_global
    fresh = box_global < 0
    box_global[fresh] = count + np.arange(fresh.sum())
    chunks.append(box_v[fresh])
    count += int(fresh.sum())
    surfaces.append(box_global[box_f])
    volumes.append([[len(surfaces) - 1] + outer_surface_ids])
    volume_kind.append(("bone", -1))
    boundary_nodes = np.vstack(chunks)
    # the box ring points are the PDL ring points (gmsh keeps geo points exactly)
    ring_err = max(np.abs(box_v[ids] - boundary_nodes[rg]).max() for (rg, _), ids in zip(rings, box_ring_ids))
    if ring_err > 1e-9:
        raise MeshingError(f"bone top face does not meet the PDL ring (gap {ring_err:.2e} mm)")
    new_nodes, vol_tets = _mesh_volumes(boundary_nodes, surfaces, volumes, bone_size)
    nodes = np.vstack([boundary_nodes, new_nodes])
    timing["volume_mesh_s"] = round(time.perf_counter() - t0, 3)
    # regions
    code = {name: i for i, name in enumerate(REGIONS)}
    tets, region, tooth_of = [], [], []
    for (kind, ti), t in zip(volume_kind, vol_tets):
        t = orient_positive(nodes, t)
        if kind == "tooth":
            enamel = np.asarray(teeth[ti].enamel_inside(nodes[t].mean(axis=1)), bool)
            region.append(np.where(enamel, code["enamel"], code["dentine"]))
        elif kind == "pulp":
            region.append(np.full(len(t), code["pulp"]))
        else:
            if cortical_thickness is None:
                region.append(np.full(len(t), code["bone"]))
            else:
                c = nodes[t].mean(axis=1)
                depth = np.min(np.column_stack([c[:, 0] - lo[0], hi[0] - c[:, 0], c[:, 1] - lo[1], hi[1] - c[:, 1],
                                                c[:, 2] - lo[2], hi[2] - c[:, 2]]), axis=1)
                region.append(np.where(depth < cortical_thickness, code["cortical_bone"], code["trabecular_bone"]))
        tets.append(t)
        tooth_of.append(np.full(len(t), ti))
    tets += pdl_tets
    region += [np.full(len(t), code["pdl"]) for t in pdl_tets]
    tooth_of += pdl_tooth
    tets, region, tooth_of = np.concatenate(tets), np.concatenate(region), np.concatenate(tooth_of)
    from .quality import quality_report

    quality = quality_report(nodes, tets, region, REGIONS, shell={
        "region": "pdl", "inner_nodes": np.concatenate(root_nodes), "outer_nodes": all_outer})
    params = {"mesher": f"gmsh {_gmsh_version()} (surface remeshing, discrete-volume Delaunay) + prism-layer PDL",
              "size_mm": size, "pdl_thickness_mm": pdl_thickness, "pdl_layers": pdl_layers,
              "crest_depth_mm": crest_depth, "crest_z_mm": float(z_crest), "bone_margin_mm": bone_margin,
              "bone_below_apex_mm": bone_below_apex, "bone_size_mm": bone_size, "pulp": pulp,
              "cortical_thickness_mm": cortical_thickness, "normal_smoothing": normal_smoothing,
              "bone_box_mm": [lo.tolist(), hi.tolist()], "teeth": [t.name for t in teeth],
              "sources": [t.source for t in teeth], "timing": {**timing, "total_s": round(time.perf_counter() - t_start, 3)}}
    return ToothMesh(nodes, tets, region, tooth_of, [t.name for t in teeth], crown_nodes, root_nodes, outer_nodes,
                     np.flatnonzero(np.isclose(nodes[:, 2], lo[2])), np.eye(4) if frame is None else np.asarray(frame),
                     params, quality)


def _gmsh_version() -> str:
    import gmsh

    return gmsh.__version__


def phantom_pair(tooth_type: str = "mandibular_premolar", neighbour_type: str = "mandibular_molar",
                 gap: float = 0.0, voxel_mm: float = 0.25) -> list[ToothSurfaces]:
    """Two phantom teeth side by side along +x (mesial of the first -> distal of the second),
    crowns `gap` mm apart at their closest points (0: touching); CEJ planes at z = 0.

    The shift along x starts from the x extents and is corrected by the closest distance of the
    two crown surfaces (a few steps; the distance changes by at most the change of shift).
    """
    import trimesh

    first = phantom_surfaces(tooth_type, voxel_mm=voxel_mm, name="tooth1")
    probe = phantom_surfaces(neighbour_type, voxel_mm=voxel_mm, name="tooth2")
    shift = first.outer.vertices[:, 0].max() - probe.outer.vertices[:, 0].min() + gap
    crown = first.outer.vertices[first.outer.vertices[:, 2] > first.cej_z]
    for _ in range(6):
        moved = probe.outer.copy()
        moved.apply_translation((shift, 0.0, 0.0))
        distance = float(trimesh.proximity.closest_point(moved, crown)[1].min())
        if abs(distance - gap) < 1e-3:
            break
        shift -= distance - gap
    second = phantom_surfaces(neighbour_type, voxel_mm=voxel_mm, offset=(shift, 0.0, 0.0), name="tooth2")
    return [first, second]
