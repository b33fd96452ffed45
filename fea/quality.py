"""Tetrahedral mesh quality: volumes, dihedral angles, radius ratio, element layers across a shell."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import shortest_path

from .model import tet_signed_volumes


def dihedral_angles(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """The six interior dihedral angles (degrees) of each tet, shape (M, 6)."""
    p = nodes[tets[:, :4]]
    # outward-ish normal of the face opposite vertex k (sign is irrelevant after the fix below)
    opp = ((1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1))
    normals = []
    for k, (a, b, c) in enumerate(opp):
        n = np.cross(p[:, b] - p[:, a], p[:, c] - p[:, a])
        # orient away from vertex k
        s = np.sign(np.einsum("ij,ij->i", n, p[:, a] - p[:, k]))[:, None]
        normals.append(s * n / (np.linalg.norm(n, axis=1, keepdims=True) + 1e-300))
    pairs = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
    cos = np.stack([np.einsum("ij,ij->i", normals[k], normals[m]) for k, m in pairs], axis=1)
    return np.degrees(np.pi - np.arccos(np.clip(cos, -1.0, 1.0)))


def radius_ratio(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """3 r_in / r_circ per tet: 1 for the regular tet, 0 for a degenerate one."""
    p = nodes[tets[:, :4]]
    vol = np.abs(tet_signed_volumes(nodes, tets))
    area = sum(
        0.5 * np.linalg.norm(np.cross(p[:, b] - p[:, a], p[:, c] - p[:, a]), axis=1)
        for a, b, c in ((1, 2, 3), (0, 2, 3), (0, 1, 3), (0, 1, 2))
    )
    r_in = 3 * vol / np.maximum(area, 1e-300)

    def length(i, j):
        return np.linalg.norm(p[:, i] - p[:, j], axis=1)

    aA, bB, cC = length(0, 1) * length(2, 3), length(0, 2) * length(1, 3), length(0, 3) * length(1, 2)
    prod = (aA + bB + cC) * (aA + bB - cC) * (aA - bB + cC) * (-aA + bB + cC)
    r_circ = np.sqrt(np.maximum(prod, 0)) / np.maximum(24 * vol, 1e-300)
    return np.where(vol > 0, 3 * r_in / np.maximum(r_circ, 1e-300), 0.0)


def layers_across(tets: np.ndarray, shell: np.ndarray, inner_nodes: np.ndarray, outer_nodes: np.ndarray) -> int:
    """Fewest element edges, moving only inside the shell elements, from any inner-side node to
    any outer-side node: the number of element layers across the thinnest place of the shell."""
    t = tets[shell][:, :4]
    if len(t) == 0 or len(inner_nodes) == 0 or len(outer_nodes) == 0:
        return 0
    used, local = np.unique(t, return_inverse=True)
    local = local.reshape(t.shape)
    pairs = np.concatenate([local[:, [a, b]] for a in range(4) for b in range(a + 1, 4)])
    graph = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(used), len(used))).tocsr()
    pos = {n: i for i, n in enumerate(used.tolist())}
    src = np.array([pos[n] for n in np.asarray(inner_nodes).tolist() if n in pos])
    dst = np.array([pos[n] for n in np.asarray(outer_nodes).tolist() if n in pos])
    # one multi-source search: a virtual source joined to every inner node
    n = len(used)
    rows = np.concatenate([graph.tocoo().row, np.full(len(src), n)])
    cols = np.concatenate([graph.tocoo().col, src])
    g = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n + 1, n + 1)).tocsr()
    dist = shortest_path(g, directed=False, unweighted=True, indices=[n])[0]
    return int(dist[dst].min() - 1)


def quality_report(
    nodes: np.ndarray, tets: np.ndarray, region: np.ndarray, region_names, shell: dict | None = None
) -> dict:
    """Counts per region, inverted / zero-volume elements, dihedral angle and radius ratio
    statistics (overall and per region), and `shell` layers ({"region": name,
    "inner_nodes": ids, "outer_nodes": ids}) when given."""
    vol = tet_signed_volumes(nodes, tets)
    scale = np.median(np.abs(vol)) if len(vol) else 1.0
    dih = dihedral_angles(nodes, tets)
    rr = radius_ratio(nodes, tets)
    rep = {
        "elements": int(len(tets)),
        "nodes": int(len(nodes)),
        "inverted": int((vol < 0).sum()),
        "zero_volume": int((np.abs(vol) <= 1e-12 * scale).sum()),
        "min_volume_mm3": float(vol.min()),
        "min_dihedral_deg": float(dih.min()),
        "max_dihedral_deg": float(dih.max()),
        "p1_min_dihedral_deg": float(np.percentile(dih.min(1), 1)),
        "min_radius_ratio": float(rr.min()),
        "mean_radius_ratio": float(rr.mean()),
        "regions": {},
    }
    for code in np.unique(region):
        sel = region == code
        rep["regions"][str(region_names[code])] = {
            "elements": int(sel.sum()),
            "volume_mm3": float(vol[sel].sum()),
            "min_dihedral_deg": float(dih[sel].min()),
            "min_radius_ratio": float(rr[sel].min()),
        }
    if shell is not None:
        code = list(region_names).index(shell["region"])
        rep["layers_" + shell["region"]] = layers_across(
            tets, region == code, shell["inner_nodes"], shell["outer_nodes"]
        )
    return rep


def check_valid(
    report: dict, min_dihedral_deg: float = 1.0, min_layers: int | None = None, shell_region: str = "pdl"
) -> None:
    """Raise ValueError naming the failed invariant (inverted or zero-volume elements, slivers
    below `min_dihedral_deg`, fewer than `min_layers` layers across the shell)."""
    if report["inverted"] or report["zero_volume"]:
        raise ValueError(
            f"mesh has {report['inverted']} inverted and {report['zero_volume']} zero-volume elements; "
            "refusing to export"
        )
    if report["min_dihedral_deg"] < min_dihedral_deg:
        raise ValueError(
            f"mesh min dihedral angle {report['min_dihedral_deg']:.2f} deg < {min_dihedral_deg} deg; refusing to export"
        )
    key = "layers_" + shell_region
    if min_layers is not None and report.get(key, 0) < min_layers:
        raise ValueError(
            f"mesh has {report.get(key, 0)} element layers across the {shell_region}, need >= {min_layers}"
        )
