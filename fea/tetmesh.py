"""Tetrahedral meshes: structured boxes for validation, and tooth models (see `tooth_model`)."""
from __future__ import annotations

import numpy as np

# Kuhn subdivision of the unit cube (corner index = i + 2j + 4k) into six tets along the main
# diagonal 0-7; every cube is cut the same way, so neighbouring cubes share face diagonals.
_KUHN = ((0, 1, 3, 7), (0, 3, 2, 7), (0, 2, 6, 7), (0, 6, 4, 7), (0, 4, 5, 7), (0, 5, 1, 7))


def orient_positive(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Swap two corners of every negatively oriented tet4 (returns a new array)."""
    from .model import tet_signed_volumes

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
