"""gmsh wrappers of the tooth mesher: surface remeshing, the bone block's surface, volume filling.

Every function opens its own gmsh session (`gmsh_session`) and closes it, so no gmsh state leaks
between calls; gmsh node tags are turned into 0-based row indices by one helper
(`node_index`). gmsh is imported on first use only.

Why gmsh: it meshes discrete volumes bounded by given triangulations robustly (the shared
triangulations make all interfaces conforming) and without slivers after its Netgen
optimisation; TetGen wrappers left slivers and fTetWild writes no region labels.
"""
from __future__ import annotations

import numpy as np


class MeshingError(RuntimeError):
    """A tooth or bone surface could not be meshed (the message says which and why)."""


def gmsh_session():
    """A fresh, quiet, single-threaded gmsh session (the caller finalizes it)."""
    import gmsh

    if gmsh.isInitialized():
        gmsh.finalize()
    gmsh.initialize(interruptible=False)
    gmsh.option.setNumber("General.Terminal", 0)
    gmsh.option.setNumber("General.NumThreads", 1)
    return gmsh


def gmsh_version() -> str:
    import gmsh

    return gmsh.__version__


def node_index(tags: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
    """Lookup array mapping a gmsh node tag to a row index: ``node_index(tags)[tag]``.

    `rows` gives the row of each tag (default: its position in `tags`); tags not listed map
    to -1.
    """
    tags = np.asarray(tags, dtype=np.int64)
    index = np.full(int(tags.max()) + 1, -1, dtype=np.int64)
    index[tags] = np.arange(len(tags)) if rows is None else rows
    return index


def _surface_triangles(gmsh, index: np.ndarray) -> np.ndarray:
    """All triangles of the current gmsh model's surfaces, as rows of `index`."""
    tri = np.concatenate([gmsh.model.mesh.getElementsByType(2, s)[1] for _, s in gmsh.model.getEntities(2)])
    return index[tri.reshape(-1, 3)]


# gmsh splits a discrete surface into patches it can parametrise at creases above this angle:
# first none (smooth anatomy), then finer patches for surfaces where two sheets nearly touch
# (thin segmented pulp canals), which at one patch come out with non-manifold seams.
CLASSIFY_ANGLES_DEG = (180.0, 40.0, 20.0)


def remesh_surface(vertices: np.ndarray, faces: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    """Isotropic remeshing of a closed triangle surface with gmsh (target edge length `size`).

    Returns (vertices, faces) wound outward. The surface is classified into patches at each of
    `CLASSIFY_ANGLES_DEG` in turn until the remeshed surface is watertight; raises
    `MeshingError` when none is.
    """
    errors = []
    for angle in CLASSIFY_ANGLES_DEG:
        try:
            verts, tri = _remesh_once(vertices, faces, size, np.radians(angle))
            return verts, orient_outward(verts, tri)
        except Exception as exc:  # gmsh raises plain Exception with its log message
            errors.append(f"{angle:g} deg: {exc}")
    raise MeshingError("surface remeshing failed at every patch angle (" + "; ".join(errors) + ")")


def _remesh_once(vertices, faces, size: float, angle: float) -> tuple[np.ndarray, np.ndarray]:
    gmsh = gmsh_session()
    try:
        gmsh.model.add("remesh")
        gmsh.model.addDiscreteEntity(2, 1)
        gmsh.model.mesh.addNodes(2, 1, np.arange(1, len(vertices) + 1), np.asarray(vertices, float).ravel())
        gmsh.model.mesh.addElementsByType(1, 2, [], (np.asarray(faces) + 1).ravel())
        gmsh.model.mesh.classifySurfaces(angle, True, True, np.pi)
        gmsh.model.mesh.createGeometry()
        for name, value in (("Mesh.MeshSizeMin", 0.7 * size), ("Mesh.MeshSizeMax", size),
                            ("Mesh.MeshSizeFromCurvature", 0), ("Mesh.Algorithm", 6)):
            gmsh.option.setNumber(name, value)
        gmsh.model.mesh.generate(2)
        tags, xyz, _ = gmsh.model.mesh.getNodes()
        tri = _surface_triangles(gmsh, node_index(tags))
    finally:
        gmsh.finalize()
    used = np.unique(tri)
    remap = np.full(len(tags), -1)
    remap[used] = np.arange(len(used))
    return xyz.reshape(-1, 3)[used], remap[tri]


def orient_outward(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces of a closed surface wound consistently outward; `MeshingError` if not watertight."""
    import trimesh

    m = trimesh.Trimesh(verts, faces, process=False)
    trimesh.repair.fix_winding(m)
    if m.volume < 0:
        m.invert()
    if not m.is_watertight:
        raise MeshingError(f"remeshed surface is not watertight ({len(faces)} triangles)")
    return np.asarray(m.faces)


def box_surface(lo, hi, rings: list[np.ndarray], size: float) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Triangulated surface of the bone box [lo, hi] whose top face has one hole per ring
    (ordered (m, 3) points in the plane z = hi[2]); ring points are kept exactly (no new nodes
    on the ring). Returns (verts, faces, ring_vertex_ids)."""
    gmsh = gmsh_session()
    try:
        geo = gmsh.model.geo
        x0, y0, z0 = lo
        x1, y1, z1 = hi
        c = {(i, j, k): geo.addPoint([x0, x1][i], [y0, y1][j], [z0, z1][k], size)
             for i in (0, 1) for j in (0, 1) for k in (0, 1)}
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
            lines = [geo.addLine(pts[n], pts[(n + 1) % len(pts)]) for n in range(len(pts))]
            ring_points.append(pts)
            holes.append(geo.addCurveLoop(lines))
            ring_lines += lines
        geo.addPlaneSurface([top_outer] + holes)
        geo.synchronize()
        for line in ring_lines:  # one segment per ring edge: the ring nodes are the PDL's rim nodes
            gmsh.model.mesh.setTransfiniteCurve(line, 2)
        gmsh.option.setNumber("Mesh.MeshSizeMax", size)
        gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 1)
        gmsh.model.mesh.generate(2)
        tags, xyz, _ = gmsh.model.mesh.getNodes()
        index = node_index(tags)
        tri = _surface_triangles(gmsh, index)
        ring_ids = [index[np.array([gmsh.model.mesh.getNodes(0, p)[0][0] for p in pts])] for pts in ring_points]
    finally:
        gmsh.finalize()
    return xyz.reshape(-1, 3), tri, ring_ids


def mesh_volumes(nodes: np.ndarray, surfaces: list[np.ndarray], volumes: list[list[list[int]]],
                 size: float, graded_from: list[int] | None = None,
                 fine_size: float | None = None) -> tuple[np.ndarray, list[np.ndarray]]:
    """gmsh 3D Delaunay (+ Netgen optimisation) of discrete volumes bounded by shared triangulations.

    nodes: all boundary nodes (global ids = row index); surfaces: triangle arrays (global ids);
    volumes: per volume, its surface loops (outer first, then cavities), each a list of surface
    indices; size: the largest element size. Without `graded_from`, interior sizes follow the
    boundary triangles'. With it (surface indices), the size is `fine_size` within `fine_size`
    of those surfaces and grows linearly to `size` at 4 `fine_size` from them. Returns
    (new_nodes, tets per volume) with tets in global ids (new interior nodes appended after
    `nodes`).
    """
    gmsh = gmsh_session()
    try:
        gmsh.model.add("volumes")
        for s in range(1, len(surfaces) + 1):
            gmsh.model.addDiscreteEntity(2, s)
        gmsh.model.mesh.addNodes(2, 1, np.arange(1, len(nodes) + 1), np.asarray(nodes, float).ravel())
        for s, tri in enumerate(surfaces, start=1):
            gmsh.model.mesh.addElementsByType(s, 2, [], (np.asarray(tri) + 1).ravel())
        for v, loops in enumerate(volumes, start=1):
            tags = [gmsh.model.geo.addSurfaceLoop([b + 1 for b in loop]) for loop in loops]
            gmsh.model.geo.addVolume(tags, v)
        gmsh.model.geo.synchronize()
        if graded_from is not None:
            field = gmsh.model.mesh.field
            distance = field.add("Distance")
            field.setNumbers(distance, "SurfacesList", [s + 1 for s in graded_from])
            threshold = field.add("Threshold")
            for name, value in (("InField", distance), ("SizeMin", fine_size), ("SizeMax", size),
                                ("DistMin", fine_size), ("DistMax", 4.0 * fine_size)):
                field.setNumber(threshold, name, value)
            field.setAsBackgroundMesh(threshold)
            # the field alone sets the interior sizes (else the fine boundary's spread inwards)
            gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
        for name, value in (("Mesh.MeshSizeMax", size), ("Mesh.Algorithm3D", 1), ("Mesh.Optimize", 1),
                            ("Mesh.OptimizeThreshold", 0.3), ("Mesh.OptimizeNetgen", 1)):
            gmsh.option.setNumber(name, value)
        gmsh.model.mesh.generate(3)
        tags, xyz, _ = gmsh.model.mesh.getNodes()
        # given nodes keep their ids (tag - 1); gmsh's new interior nodes follow them
        extra = tags > len(nodes)
        rows = np.where(extra, len(nodes) + np.cumsum(extra) - 1, tags - 1)
        index = node_index(tags, rows)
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
