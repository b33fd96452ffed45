"""The finite-element model object shared by the FEBio writer, the reader and our own solver.

One `FEModel` holds everything a static linear or hyperelastic analysis needs: nodes (mm),
element blocks ("parts", one material each), named node sets, surfaces and element sets,
materials (MPa), fixed-displacement boundary conditions and loads (N, MPa). The `.feb` file is
written from this object and read back into it, so the FEBio deck and the independent check
(`fea.solve`) always see the same model.

Indices inside the object are 0-based (numpy); the FEBio writer turns them into FEBio's 1-based
ids. Element blocks are numbered consecutively: part 0 holds elements 0..m0-1, part 1 the next
m1, and so on; element sets use these global 0-based element indices.

Node ordering of the element types (FEBio's convention, also used by `fea.solve`):
tet4 corners 0..3 with positive volume ((x1-x0) x (x2-x0)) . (x3-x0) > 0; tet10 adds the
edge midpoints (0,1), (1,2), (2,0), (0,3), (1,3), (2,3). Surface tri3 facets wind
counter-clockwise seen from outside the body; tri6 adds midpoints of (0,1), (1,2), (2,0).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

ELEMENT_NODES = {"tet4": 4, "tet10": 10}
FACET_NODES = {"tri3": 3, "tri6": 6}
FACET_FOR_ELEMENT = {"tet4": "tri3", "tet10": "tri6"}
MATERIAL_TYPES = ("isotropic elastic", "neo-Hookean")
# Edges of a tet10 in node order 4..9 and of a tri6 in node order 3..5 (local corner indices).
TET10_EDGES = ((0, 1), (1, 2), (2, 0), (0, 3), (1, 3), (2, 3))
TRI6_EDGES = ((0, 1), (1, 2), (2, 0))
# The four faces of a tet, each wound counter-clockwise seen from outside (outward normal)
# for a positively oriented tet (corners 0..3).
TET_FACES = ((0, 2, 1), (0, 1, 3), (1, 2, 3), (0, 3, 2))
_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_.\-]*$")


@dataclass
class Material:
    """One material: `type` is "isotropic elastic" (St Venant-Kirchhoff in FEBio) or
    "neo-Hookean"; E in MPa, v (Poisson's ratio) dimensionless, density in FEBio's units (it does
    not enter a static analysis)."""

    name: str
    E: float
    v: float
    type: str = "isotropic elastic"
    density: float = 1.0
    source: str = ""


@dataclass
class Part:
    """A block of elements of one type and one material; `elements` (m, 4|10) 0-based node ids."""

    name: str
    material: str
    element_type: str
    elements: np.ndarray


@dataclass
class FixedBC:
    """Zero displacement of the listed dofs ("x", "y", "z") on a node set."""

    name: str
    node_set: str
    dofs: tuple = ("x", "y", "z")


@dataclass
class SurfaceLoad:
    """A load on a named surface. kind "traction": `value` is the traction vector (MPa, fixed
    direction); kind "pressure": `value` is a scalar pressure (MPa, positive pushes inward)."""

    name: str
    surface: str
    kind: str
    value: np.ndarray | float
    load_controller: int = 1


@dataclass
class NodalLoad:
    """The force `value` (N, vector) applied to EACH node of a node set."""

    name: str
    node_set: str
    value: np.ndarray
    load_controller: int = 1


@dataclass
class LogEntry:
    """A logfile request: kind "node" or "element", FEBio variable string, file name, and an
    optional element set name (element entries) restricting the output."""

    kind: str
    data: str
    file: str
    element_set: str | None = None


@dataclass
class ContactPair:
    """Frictionless contact between two surfaces (FEBio ``sliding-elastic``, penalty method).

    primary, secondary: surface names; offset_mm: added to FEBio's gap function, so that an
    initial separation of `offset_mm` counts as touching (a mesh's chordal gap between teeth
    declared touching); penalty: FEBio's penalty factor (scaled by its automatic penalty).
    check_force_N: the contact force our own solver applies instead, as equal and opposite
    tractions on the two surfaces along `direction` (unit, from primary to secondary): the
    linear complementarity solution of `fea.loads` (0 when the load does not close the gap).
    """

    name: str
    primary: str
    secondary: str
    direction: np.ndarray
    check_force_N: float
    offset_mm: float = 0.0
    penalty: float = 1.0


@dataclass
class FEModel:
    """A complete static model; see the module docstring for conventions."""

    nodes: np.ndarray
    materials: list[Material]
    parts: list[Part]
    node_sets: dict[str, np.ndarray] = field(default_factory=dict)
    surfaces: dict[str, np.ndarray] = field(default_factory=dict)
    element_sets: dict[str, np.ndarray] = field(default_factory=dict)
    fixed: list[FixedBC] = field(default_factory=list)
    surface_loads: list[SurfaceLoad] = field(default_factory=list)
    nodal_loads: list[NodalLoad] = field(default_factory=list)
    logs: list[LogEntry] = field(default_factory=list)
    contacts: list[ContactPair] = field(default_factory=list)
    load_fractions: tuple[float, ...] = (1.0,)
    title: str = "dentdb model"
    params: dict = field(default_factory=dict)

    @property
    def time_steps(self) -> int:
        """FEBio time steps: one per entry of `load_fractions` (the load factor at the end of
        each step, increasing to 1; the steps are equal in pseudo-time, ending at t = 1)."""
        return len(self.load_fractions)

    @property
    def element_type(self) -> str:
        types = {p.element_type for p in self.parts}
        if len(types) != 1:
            raise ValueError(f"model mixes element types {sorted(types)}; expected one")
        return types.pop()

    def part_offsets(self) -> np.ndarray:
        """Global 0-based index of the first element of each part (plus the total at the end)."""
        return np.concatenate([[0], np.cumsum([len(p.elements) for p in self.parts])]).astype(int)

    def all_elements(self) -> tuple[np.ndarray, np.ndarray]:
        """(elements (M, k) stacked over parts, part index per element)."""
        elems = np.concatenate([np.asarray(p.elements, dtype=np.int64) for p in self.parts])
        part_of = np.concatenate([np.full(len(p.elements), i) for i, p in enumerate(self.parts)])
        return elems, part_of

    def material(self, name: str) -> Material:
        for m in self.materials:
            if m.name == name:
                return m
        raise KeyError(f"material {name!r} not in model (have {[m.name for m in self.materials]})")

    def part(self, name: str) -> Part:
        for p in self.parts:
            if p.name == name:
                return p
        raise KeyError(f"part {name!r} not in model (have {[p.name for p in self.parts]})")


def renumber_nodes(model: FEModel, order: np.ndarray) -> FEModel:
    """A copy of `model` whose node i is node ``order[i]`` of `model` (a permutation); elements,
    node sets and surfaces are mapped, so it is the same model with other node ids."""
    from dataclasses import replace

    order = np.asarray(order, dtype=np.int64)
    if not np.array_equal(np.sort(order), np.arange(len(model.nodes))):
        raise ValueError("renumber_nodes: order is not a permutation of the node ids")
    new_id = np.empty_like(order)
    new_id[order] = np.arange(len(order))
    parts = [replace(p, elements=new_id[np.asarray(p.elements)]) for p in model.parts]
    return replace(
        model,
        nodes=np.asarray(model.nodes)[order],
        parts=parts,
        node_sets={k: new_id[np.asarray(v)] for k, v in model.node_sets.items()},
        surfaces={k: new_id[np.asarray(v)] for k, v in model.surfaces.items()},
    )


def node_graph(model: FEModel):
    """Sparse symmetric node adjacency (n x n, CSR): nodes sharing an element are neighbours."""
    import scipy.sparse as sp

    elems, _ = model.all_elements()
    k = elems.shape[1]
    rows = np.repeat(elems, k, axis=1).ravel()
    cols = np.tile(elems, (1, k)).ravel()
    n = len(model.nodes)
    return sp.csr_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n, n))


def rcm_order(model: FEModel) -> np.ndarray:
    """Node order by reverse Cuthill-McKee (``scipy.sparse.csgraph``): a small stiffness-matrix
    bandwidth and profile, which FEBio's skyline solver needs to factorise quickly."""
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    return np.asarray(reverse_cuthill_mckee(node_graph(model), symmetric_mode=True), dtype=np.int64)


def skyline_cost(model: FEModel, order: np.ndarray | None = None) -> dict:
    """What FEBio's skyline solver (every build without MKL) stores and computes for the model
    with its nodes numbered in `order` (default: as they are) and bandwidth optimisation off:
    equations (3 per node not held in x, y and z, in node order), the profile (entries of the
    lower triangle under the skyline; FEBio's log calls it "nonzeroes in stiffness matrix") and
    the factorisation's multiply-adds, estimated as the sum of squared column heights / 2 (what
    the column-reduction LDL^T costs; its wall time follows this number).
    """
    n = len(model.nodes)
    order = np.arange(n) if order is None else np.asarray(order, dtype=np.int64)
    fixed = np.zeros(n, bool)
    for bc in model.fixed:
        if len(bc.dofs) == 3:
            fixed[model.node_sets[bc.node_set]] = True
    free = order[~fixed[order]]
    rank = np.full(n, -1)
    rank[free] = np.arange(len(free))
    g = node_graph(model).tocoo()
    keep = (rank[g.row] >= 0) & (rank[g.col] >= 0)
    first = np.arange(len(free))
    np.minimum.at(first, rank[g.row[keep]], rank[g.col[keep]])
    # equation 3k + d of free node k reaches up to the first equation of its lowest neighbour
    heights = (3 * (np.arange(len(free)) - first)[:, None] + np.arange(1, 4)).ravel().astype(float)
    return {"equations": int(3 * len(free)), "profile": int(heights.sum()),
            "factor_madds": float((heights**2).sum() / 2)}


def profile_order(model: FEModel) -> np.ndarray:
    """The node order that makes FEBio's skyline factorisation cheapest (`skyline_cost`) among
    reverse Cuthill-McKee and sweeps along each coordinate axis, both ways.

    Why sweeps: a tooth model is a tall body (crown, roots, bone block), and numbering it slab
    by slab along its long axis keeps the front (nodes numbered but still connected to
    unnumbered ones) at one cross-section; RCM's graph-distance fronts are curved and wider.
    """
    x = np.asarray(model.nodes, float)
    candidates = [rcm_order(model)] + [np.argsort(s * x[:, a], kind="stable") for a in range(3) for s in (1, -1)]
    costs = [skyline_cost(model, o)["factor_madds"] for o in candidates]
    return candidates[int(np.argmin(costs))]


def bandwidth(model: FEModel) -> tuple[int, int]:
    """(half-bandwidth, profile) of the node graph in the model's numbering: the largest and the
    summed distance |i - j| over node pairs sharing an element (x 3 per dof in the stiffness)."""
    g = node_graph(model).tocoo()
    d = np.abs(g.row - g.col)
    lower = g.row >= g.col
    per_row = np.zeros(len(model.nodes), np.int64)
    np.maximum.at(per_row, g.row[lower], d[lower])
    return int(d.max()), int(per_row.sum())


class InvalidModel(ValueError):
    """The model would give FEBio (or any solver) an inconsistent deck."""


def tet_signed_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volumes (mm^3) of the corner tets; positive for FEBio's orientation."""
    p = nodes[tets[:, :4]]
    return np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0]) / 6.0


def boundary_facets(cells: np.ndarray, local_faces=TET_FACES, return_owner: bool = False):
    """Faces that belong to exactly one cell, in the cell's own winding: for tets (default
    `TET_FACES`) the boundary facets (f, 3) wound outward (CCW from outside); for triangles
    with `local_faces=TRI6_EDGES` the boundary edges (e, 2) in the triangles' direction.
    With `return_owner`, also the index of the cell owning each face."""
    cells = np.asarray(cells)
    faces = np.concatenate([cells[:, list(f)] for f in local_faces])
    owner = np.tile(np.arange(len(cells)), len(local_faces))
    key = np.sort(faces, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    once = counts[inverse.ravel()] == 1
    return (faces[once], owner[once]) if return_owner else faces[once]


def _check_name(kind: str, name: str) -> None:
    if not isinstance(name, str) or not _NAME.match(name):
        raise InvalidModel(f"{kind} name {name!r} must start with a letter and use only letters, digits, '_', '-', '.'")


def _check_indices(kind: str, name: str, idx: np.ndarray, n: int) -> None:
    idx = np.asarray(idx)
    if idx.size == 0:
        raise InvalidModel(f"{kind} {name!r} is empty")
    if not np.issubdtype(idx.dtype, np.integer):
        raise InvalidModel(f"{kind} {name!r} holds non-integer indices ({idx.dtype})")
    if idx.min() < 0 or idx.max() >= n:
        raise InvalidModel(
            f"{kind} {name!r} refers to index "
            f"{int(idx.max()) if idx.max() >= n else int(idx.min())}, outside 0..{n - 1}"
        )


def validate(model: FEModel, volume_tol: float = 0.0) -> None:
    """Check every invariant FEBio relies on but does not check itself; raise `InvalidModel`.

    Checked: finite nodes; unique valid names; materials with E > 0 and -1 < v < 0.5 of a known
    type; every part's material exists; element connectivity in range, no repeated node, one
    element type, every corner tet of positive volume (> `volume_tol`), tet10 edge nodes at
    their edge and positive Jacobian at corners and centroid; every node used by an element;
    node sets, element sets and surfaces in range and non-empty; every surface facet is a
    boundary facet of the mesh wound counter-clockwise seen from outside (tri6: with the
    matching edge nodes); every BC, load and log references an existing set.
    """
    nodes = np.asarray(model.nodes, dtype=float)
    if nodes.ndim != 2 or nodes.shape[1] != 3 or len(nodes) == 0:
        raise InvalidModel(f"nodes must be an (n, 3) array, got shape {nodes.shape}")
    if not np.isfinite(nodes).all():
        raise InvalidModel("nodes contain NaN or infinite coordinates")
    n = len(nodes)
    names = set()
    for m in model.materials:
        _check_name("material", m.name)
        if m.name in names:
            raise InvalidModel(f"material name {m.name!r} used twice")
        names.add(m.name)
        if m.type not in MATERIAL_TYPES:
            raise InvalidModel(f"material {m.name!r}: type {m.type!r} not one of {MATERIAL_TYPES}")
        if not (np.isfinite(m.E) and m.E > 0):
            raise InvalidModel(f"material {m.name!r}: Young's modulus E={m.E} must be > 0 (MPa)")
        if not (-1.0 < m.v < 0.5):
            raise InvalidModel(f"material {m.name!r}: Poisson's ratio v={m.v} must be in (-1, 0.5)")
    if not model.parts:
        raise InvalidModel("model has no element parts")
    part_names = set()
    for p in model.parts:
        _check_name("part", p.name)
        if p.name in part_names or p.name in names:
            raise InvalidModel(f"part name {p.name!r} used twice (parts and materials need distinct names)")
        part_names.add(p.name)
        if p.material not in names:
            raise InvalidModel(f"part {p.name!r} uses material {p.material!r}, which is not defined")
        if p.element_type not in ELEMENT_NODES:
            raise InvalidModel(f"part {p.name!r}: element type {p.element_type!r} not one of {list(ELEMENT_NODES)}")
        el = np.asarray(p.elements)
        k = ELEMENT_NODES[p.element_type]
        if el.ndim != 2 or el.shape[1] != k:
            raise InvalidModel(f"part {p.name!r}: {p.element_type} elements need {k} nodes, got shape {el.shape}")
        _check_indices("part", p.name, el, n)
        srt = np.sort(el, axis=1)
        if (srt[:, 1:] == srt[:, :-1]).any():
            raise InvalidModel(f"part {p.name!r}: an element repeats a node")
        vol = tet_signed_volumes(nodes, el)
        bad = np.flatnonzero(vol <= volume_tol)
        if bad.size:
            raise InvalidModel(
                f"part {p.name!r}: {bad.size} elements with non-positive volume "
                f"(first: element {bad[0]}, volume {vol[bad[0]]:.3g} mm^3)"
            )
        if p.element_type == "tet10":
            _check_tet10(p.name, nodes, el)
    etype = model.element_type
    elems, _ = model.all_elements()
    used = np.zeros(n, bool)
    used[elems.ravel()] = True
    if not used.all():
        raise InvalidModel(
            f"{int((~used).sum())} nodes belong to no element (first: node "
            f"{int(np.flatnonzero(~used)[0])}); FEBio would get a singular stiffness"
        )
    for name, idx in model.node_sets.items():
        _check_name("node set", name)
        _check_indices("node set", name, idx, n)
        if len(np.unique(idx)) != len(idx):
            raise InvalidModel(f"node set {name!r} repeats nodes")
    for name, idx in model.element_sets.items():
        _check_name("element set", name)
        _check_indices("element set", name, idx, len(elems))
        if len(np.unique(idx)) != len(idx):
            raise InvalidModel(f"element set {name!r} repeats elements")
    if model.surfaces:
        _check_surfaces(model, nodes, elems, etype)
    for bc in model.fixed:
        _check_name("boundary condition", bc.name)
        if bc.node_set not in model.node_sets:
            raise InvalidModel(f"boundary condition {bc.name!r} uses node set {bc.node_set!r}, which is not defined")
        if not bc.dofs or set(bc.dofs) - {"x", "y", "z"}:
            raise InvalidModel(f"boundary condition {bc.name!r}: dofs {bc.dofs} must be a non-empty subset of x, y, z")
    for load in model.surface_loads:
        _check_name("load", load.name)
        if load.surface not in model.surfaces:
            raise InvalidModel(f"load {load.name!r} uses surface {load.surface!r}, which is not defined")
        if load.kind == "traction":
            if np.shape(load.value) != (3,) or not np.isfinite(load.value).all():
                raise InvalidModel(f"traction load {load.name!r} needs a finite 3-vector (MPa)")
        elif load.kind == "pressure":
            if np.ndim(load.value) != 0 or not np.isfinite(load.value):
                raise InvalidModel(f"pressure load {load.name!r} needs a finite scalar (MPa)")
        else:
            raise InvalidModel(f"load {load.name!r}: kind {load.kind!r} not 'traction' or 'pressure'")
        if load.load_controller != 1:
            raise InvalidModel(
                f"load {load.name!r} uses load controller {load.load_controller}; only 1 (linear ramp) is written"
            )
    for load in model.nodal_loads:
        _check_name("load", load.name)
        if load.node_set not in model.node_sets:
            raise InvalidModel(f"nodal load {load.name!r} uses node set {load.node_set!r}, which is not defined")
        if np.shape(load.value) != (3,) or not np.isfinite(load.value).all():
            raise InvalidModel(f"nodal load {load.name!r} needs a finite 3-vector (N)")
        if load.load_controller != 1:
            raise InvalidModel(
                f"load {load.name!r} uses load controller {load.load_controller}; only 1 (linear ramp) is written"
            )
    for log in model.logs:
        if log.kind not in ("node", "element"):
            raise InvalidModel(f"log entry {log.file!r}: kind {log.kind!r} not 'node' or 'element'")
        if log.element_set is not None and log.element_set not in model.element_sets:
            raise InvalidModel(f"log entry {log.file!r} uses element set {log.element_set!r}, which is not defined")
    for c in model.contacts:
        _check_name("contact", c.name)
        for side in (c.primary, c.secondary):
            if side not in model.surfaces:
                raise InvalidModel(f"contact {c.name!r} uses surface {side!r}, which is not defined")
        if c.primary == c.secondary:
            raise InvalidModel(f"contact {c.name!r}: primary and secondary are the same surface")
        d = np.asarray(c.direction, float)
        if d.shape != (3,) or not np.isclose(np.linalg.norm(d), 1.0):
            raise InvalidModel(f"contact {c.name!r}: direction must be a unit 3-vector")
        if not (np.isfinite(c.check_force_N) and c.check_force_N >= 0 and np.isfinite(c.offset_mm) and c.penalty > 0):
            raise InvalidModel(f"contact {c.name!r}: needs check_force_N >= 0, a finite offset and penalty > 0")
    f = np.asarray(model.load_fractions, float)
    if f.ndim != 1 or len(f) < 1 or f[-1] != 1.0 or not (f > 0).all() or not (np.diff(f) > 0).all():
        raise InvalidModel(f"load_fractions={tuple(model.load_fractions)}: need increasing fractions in (0, 1] "
                           "ending at 1 (one per time step)")


def tet10_shape_derivatives(xi) -> np.ndarray:
    """dN/d(r, s, t) (3, 10) of the tet10 shape functions at reference point xi = (r, s, t),
    N = [u(2u-1), r(2r-1), s(2s-1), t(2t-1), 4ur, 4rs, 4su, 4ut, 4rt, 4st] with u = 1-r-s-t
    (FEBio node order)."""
    r, s, t = xi
    u = 1 - r - s - t
    return np.array(
        [
            [1 - 4 * u, 4 * r - 1, 0, 0, 4 * (u - r), 4 * s, -4 * s, -4 * t, 4 * t, 0],
            [1 - 4 * u, 0, 4 * s - 1, 0, -4 * r, 4 * r, 4 * (u - s), -4 * t, 0, 4 * t],
            [1 - 4 * u, 0, 0, 4 * t - 1, -4 * r, 0, -4 * s, 4 * (u - t), 4 * r, 4 * s],
        ],
        dtype=float,
    )


def _tet10_jacobians(nodes: np.ndarray, el: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """det J of the quadratic tet map at reference point xi (barycentric r, s, t)."""
    jac = np.einsum("ak,mkc->mac", tet10_shape_derivatives(xi), nodes[el])
    return np.linalg.det(jac)


def _check_tet10(name: str, nodes: np.ndarray, el: np.ndarray) -> None:
    for j, (a, b) in enumerate(TET10_EDGES):
        edge = nodes[el[:, b]] - nodes[el[:, a]]
        mid = nodes[el[:, 4 + j]] - 0.5 * (nodes[el[:, a]] + nodes[el[:, b]])
        off = np.linalg.norm(mid, axis=1) / np.linalg.norm(edge, axis=1)
        if (off > 0.25).any():
            raise InvalidModel(
                f"part {name!r}: tet10 node {4 + j} of element {int(np.argmax(off))} is not near "
                f"the middle of edge {a}-{b}"
            )
    for xi in ((0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1), (0.25, 0.25, 0.25)):
        det = _tet10_jacobians(nodes, el, np.array(xi, float))
        if (det <= 0).any():
            raise InvalidModel(
                f"part {name!r}: tet10 element {int(np.argmin(det))} has a non-positive Jacobian at {xi}"
            )


def _check_surfaces(model: FEModel, nodes: np.ndarray, elems: np.ndarray, etype: str) -> None:
    ftype = FACET_FOR_ELEMENT[etype]
    # Every outward-wound boundary facet, keyed by its sorted corners.
    b_faces, b_owner = boundary_facets(elems[:, :4], return_owner=True)
    lookup = {tuple(k): i for i, k in enumerate(np.sort(b_faces, axis=1).tolist())}
    for name, fac in model.surfaces.items():
        _check_name("surface", name)
        fac = np.asarray(fac)
        k = FACET_NODES[ftype]
        if fac.ndim != 2 or fac.shape[1] != k:
            raise InvalidModel(
                f"surface {name!r}: a {etype} mesh needs {ftype} facets with {k} nodes, got shape {fac.shape}"
            )
        _check_indices("surface", name, fac, len(nodes))
        for i, f in enumerate(fac):
            j = lookup.get(tuple(sorted(f[:3])))
            if j is None:
                raise InvalidModel(
                    f"surface {name!r}: facet {i} {tuple(int(x) for x in f[:3])} is not a boundary facet of the mesh"
                )
            ref = b_faces[j]
            # Same cyclic order as the outward facet means counter-clockwise seen from outside.
            shift = int(np.flatnonzero(ref == f[0])[0])
            if not np.array_equal(np.roll(ref, -shift), f[:3]):
                raise InvalidModel(f"surface {name!r}: facet {i} winds clockwise seen from outside (reverse it)")
            if ftype == "tri6":
                el = elems[b_owner[j]]
                edge_node = {frozenset((el[a], el[b])): el[4 + m] for m, (a, b) in enumerate(TET10_EDGES)}
                for m, (a, b) in enumerate(TRI6_EDGES):
                    if edge_node[frozenset((f[a], f[b]))] != f[3 + m]:
                        raise InvalidModel(
                            f"surface {name!r}: tri6 facet {i} node {3 + m} is not the element's edge node"
                        )
        if len(np.unique(np.sort(fac[:, :3], axis=1), axis=0)) != len(fac):
            raise InvalidModel(f"surface {name!r} repeats a facet")
