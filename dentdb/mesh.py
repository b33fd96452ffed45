"""Watertight surface meshes of the segmented structures and teeth, in patient LPS mm.

Sub-voxel surfaces: a binary mask only knows on which side of a voxel centre the surface passes
(staircase error up to half a voxel). Near the mask boundary the gray value itself says where the
edge is: a voxel between an inside tissue of mean ``mu_in`` and an outside tissue of mean
``mu_out`` holds the fraction ``(y - mu_out) / (mu_in - mu_out)`` of the inside tissue (partial
volume). Marching cubes runs at level 0.5 on that fraction field (the mask far from the boundary,
the mask itself where the two sides have the same gray value, e.g. two teeth in contact), which puts
the surface at the half-intensity point of the blurred edge. Then the mesh is cleaned (small
components dropped, holes closed, winding made consistent and outward), smoothed with Taubin's
volume-preserving filter, optionally decimated (open3d quadric), and checked.
"""
from __future__ import annotations

import contextlib
import functools
import gc

import numpy as np
import open3d as o3d
import trimesh
from scipy import ndimage, sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree
from skimage.measure import marching_cubes

from dentdb import labels as L
from dentdb.arrays import bincount, bounding_box, label, slabs, slabs_with_halo
from dentdb.memory import release_freed_memory
from dentdb.params import stage_params
from dentdb.volume import Volume

__all__ = ["build_meshes", "mesh_report", "decimate_mesh", "fraction_field", "class_means_from_labels",
           "taubin_smooth", "DEFAULT_PARAMS"]

DEFAULT_PARAMS = {
    "subvoxel": True,  # fraction field from gray values (False: lightly smoothed binary mask)
    "band_voxels": 2,  # half-width of the boundary band where gray values set the surface
    "min_contrast_sigma": 4.0,  # sides closer than this many noise sigmas: use the mask there
    "label_margin": 0.05,  # fractions stay this far on the labels' side of 0.5
    "field_smoothing_voxels": "auto",  # Gaussian sigma on the field: auto = 0 sub-voxel, 0.5 binary
    "min_component_mm3": 0.2,  # smaller closed pieces are debris
    "keep_fraction": 0.01,  # ... as are pieces below this fraction of the largest one
    "taubin_iterations": 10,  # trimesh counts each shrink or inflate half-step
    "taubin_lambda": 0.5,
    "taubin_nu": 0.52,
    "target_faces": None,  # decimate each mesh to about this many faces (None: keep all)
    "structures": ("enamel", "dentine", "pulp", "bone"),
    "per_tooth": True,
}

STRUCTURE_CODES = {
    "enamel": (L.ENAMEL,),
    "dentine": (L.DENTINE,),
    "pulp": (L.PULP,),
    "bone": L.BONE_CLASSES,
    "tooth": L.TOOTH_CLASSES,
}


#: Gray values per label code that :func:`class_means_from_labels` takes its median from: a code
#: with more interior voxels is sampled every n-th voxel (in array order), so the median's own
#: standard error stays below 0.1 % of the noise sigma while a volume-wide class costs 8 MB.
CLASS_SAMPLE_VOXELS = 1 << 21
def _slab_results(array: np.ndarray, halo: int, local):
    """(slab, ``local(block)`` on that slab) for the slabs of :func:`dentdb.arrays.slabs_with_halo`,
    ``block`` being the slab with ``halo`` slices of its neighbours on either side (fewer at the
    array's ends).

    ``local`` must be a neighbourhood operation reaching at most ``halo`` voxels (a 3x3x3 filter:
    1; ``n`` iterations of a 3x3x3 erosion: ``n``) that treats the array's ends as its own
    border handling does: the slab's result is then that of the whole array, while each
    temporary is one slab's.
    """
    for slab, reach, own in slabs_with_halo(array.shape, halo):
        yield slab, local(array[reach])[own]


def _voxels_by_slabs(mask: np.ndarray, halo: int = 0, local=None):
    """``np.argwhere(mask)`` (or of ``local(mask)``, as :func:`_voxels`) slab by slab: one int32
    array of a slab's voxels at a time, in ``np.argwhere``'s order."""
    for slab, selected in _slab_results(mask, halo, local or (lambda block: block)):
        part = np.argwhere(selected).astype(np.int32)
        part[:, 0] += slab.start
        yield part


def _voxels(mask: np.ndarray, halo: int = 0, local=None) -> np.ndarray:
    """``np.argwhere(mask)``, or ``np.argwhere(local(mask))`` for a neighbourhood operation
    ``local`` reaching ``halo`` voxels (:func:`_slab_results`), as int32 and slab by slab: no int64
    index array of all the voxels, no volume-sized temporaries of ``local``."""
    return np.concatenate([np.zeros((0, mask.ndim), np.int32), *_voxels_by_slabs(mask, halo, local)])


def _interior(labels: np.ndarray) -> np.ndarray:
    """The voxels whose 3x3x3 neighbourhood is all their own label (edges reflected)."""
    return ndimage.minimum_filter(labels, size=3) == ndimage.maximum_filter(labels, size=3)


def _class_samples(labels: np.ndarray, array: np.ndarray, interior_only: bool):
    """(code, gray values as float32) of each label code present, of its interior voxels or of
    all, every n-th voxel of a code with more than :data:`CLASS_SAMPLE_VOXELS`: two passes over
    slabs, counting then taking, so no volume-sized selection is ever made (the interior is one
    bit a voxel between them)."""
    # the interiors are filtered once and kept as bits (1/8 of a byte a voxel) for both passes
    interiors = ([(slab, np.packbits(inner)) for slab, inner in _slab_results(labels, 1, _interior)]
                 if interior_only else [(slab, None) for slab in slabs(labels.shape)])

    def pieces():
        for slab, bits in interiors:
            if bits is None:
                yield slab, None
                continue
            shape = labels[slab].shape
            yield slab, np.unpackbits(bits, count=int(np.prod(shape))).reshape(shape).view(bool)

    counts = np.zeros(256, np.int64)
    for slab, interior in pieces():
        counts += bincount(labels[slab] if interior is None else labels[slab][interior], 256)
    steps = np.maximum(1, -(-counts // CLASS_SAMPLE_VOXELS))
    seen = np.zeros(256, np.int64)
    samples: dict = {int(code): [] for code in np.flatnonzero(counts)}
    for slab, interior in pieces():
        codes, values = labels[slab], array[slab]
        if interior is not None:
            codes, values = codes[interior], values[interior]
        for code in np.unique(codes):
            mine = values[codes == code]
            # global ranks of these voxels among the code's: every steps[code]-th is taken
            first = (-seen[code]) % steps[code]
            # a copy when strided: a view would keep all of ``mine`` alive
            samples[int(code)].append(np.ascontiguousarray(mine[first::steps[code]], dtype=np.float32))
            seen[code] += len(mine)
    for code in list(samples):  # one code's values joined at a time, its pieces then freed
        yield code, np.concatenate(samples.pop(code))


def class_means_from_labels(labels: np.ndarray, array: np.ndarray) -> tuple[np.ndarray, float]:
    """Median gray value of each label's interior voxels (3x3x3 all that label), and noise sigma.

    Returns an array indexed by label code (NaN for absent codes) and the median absolute
    deviation based noise sigma of the interiors (robust to partial volume at edges). A code with
    more than :data:`CLASS_SAMPLE_VOXELS` interior voxels is sampled evenly (every n-th voxel).
    """
    # statistics inside the bounding box of the non-air labels (plus some air) are enough
    found = bounding_box(labels != L.BACKGROUND, 4)
    if found is not None:
        labels, array = labels[found], array[found]
    means = np.full(256, np.nan)
    sigmas = []
    for code, values in _class_samples(labels, array, interior_only=True):
        med = float(np.median(values))
        means[code] = med
        sigmas.append(1.4826 * float(np.median(np.abs(values - med))))
    if not sigmas:  # everything is a boundary: fall back to all voxels
        for code, values in _class_samples(labels, array, interior_only=False):
            means[code] = float(np.median(values))
        sigmas = [float(np.std(array))]
    return means, float(np.median(sigmas))


#: Voxels equally near a band voxel are common on a grid, and which one is its partner decides the
#: tissues of the mix. The k-d trees are queried from this far off each voxel (in voxels), so of
#: equally near partners the one farthest along it wins (its components are rationally
#: independent: no two integer offsets tie again; 1e-4 voxels never reorders offsets whose squared
#: lengths, integers, differ): the rule is the offsets', not the tree's, so any block of the grid
#: holding the partners finds the same ones.
TIE_DIRECTION = 1e-4 * np.array([1.0, 2 ** -0.5, 3 ** -0.5])

#: Band voxels handled at a time by :func:`_band_partners` and :func:`fraction_field` (their per
#: voxel float64 temporaries, about ten, then stay near 10 MB whatever the surface).
BAND_BLOCK_VOXELS = 1 << 17


def _band_partners(mask: np.ndarray, band_voxels: int):
    """Blocks of (``points``, ``across``, ``back``): the voxels within ``band_voxels`` of the other
    side of ``mask``'s boundary, the nearest voxel across and that one's nearest voxel back on the
    first side, as int32 index tuples; distances Euclidean in voxels (those of
    ``ndimage.distance_transform_edt``). Every band voxel is in exactly one block.

    The nearest voxel of a side to a voxel off it always has a face neighbour off that side, so
    k-d trees of the two sides' boundary voxels find them: memory grows with the surface, and the
    blocks are handed out as they are found (none of them is kept here).
    """
    cross = ndimage.generate_binary_structure(3, 1)

    def side(block, own):
        return block if own == 0 else ~block

    def boundary(block, own):  # the side's voxels with a face neighbour on the other side
        return side(block, own) & ndimage.binary_dilation(side(block, 1 - own), cross)

    def candidates(block, own):  # the side's voxels within band_voxels of the other along every axis
        own_side = side(block, own)
        # band_voxels erosions by the 3x3x3 cube are one by the (2 band + 1)^3 cube: separable
        return own_side & ~ndimage.minimum_filter(own_side, size=2 * band_voxels + 1, mode="constant", cval=True)

    # slab by slab: the dilations and erosions of a volume-wide mask hold slab-sized temporaries
    sides = [_voxels(mask, 1, lambda block, own=own: boundary(block, own)) for own in (0, 1)]
    trees = [cKDTree(points) for points in sides]

    def nearest(points: np.ndarray, side: int) -> tuple[np.ndarray, np.ndarray]:
        """Nearest voxel of ``side`` (0 = mask, 1 = outside) within ``band_voxels``, and whether
        there is one; of equally near ones, the one farthest along :data:`TIE_DIRECTION`. The
        tree's threads split the points: the answer does not depend on them."""
        _, index = trees[side].query(points - TIE_DIRECTION, distance_upper_bound=band_voxels + 1e-3, workers=-1)
        found = index < len(sides[side])
        return sides[side][np.where(found, index, 0)], found

    for own in (0, 1):
        # a superset of the band, refined by the trees; one slab's candidates at a time (a bone's
        # all joined were more than its trees)
        for near in _voxels_by_slabs(mask, band_voxels, lambda block, own=own: candidates(block, own)):
            for start in range(0, len(near), BAND_BLOCK_VOXELS):
                points = near[start:start + BAND_BLOCK_VOXELS]
                across, found = nearest(points, 1 - own)
                # exact integer distances decide the band's edge (voxels at sqrt(5) > 2 are out)
                keep = found & (((across - points) ** 2).sum(axis=1) <= band_voxels ** 2)
                points, across = points[keep], across[keep]
                # the way back is never longer than the way across: always found
                yield tuple(points.T), tuple(across.T), tuple(nearest(across, own)[0].T)


def fraction_field(mask: np.ndarray, labels: np.ndarray, array: np.ndarray, means: np.ndarray,
                   noise_sigma: float, band_voxels: int = 2, min_contrast_sigma: float = 4.0,
                   label_margin: float = 0.05, out: np.ndarray | None = None) -> np.ndarray:
    """Partial-volume fraction of ``mask`` per voxel, float32 in [0, 1] (see module docstring),
    written into ``out`` (a float32 array of the mask's shape, e.g. the inside of a padded one)
    when given.

    ``labels`` and ``array`` are the label codes and gray values on the same (cropped) grid;
    ``means`` the gray value per label code. Within ``band_voxels`` of the mask boundary a voxel
    takes the fraction its gray value implies between the tissue just inside and just outside;
    elsewhere, where the two sides have no usable contrast, or where the gray value is no mix of
    the two (beyond either mean by 3 noise sigmas), it keeps the mask value. Fractions are kept
    ``label_margin`` on the mask's side of 0.5, so the surface never cuts off a labelled voxel.

    The voxel across the boundary is the nearest voxel of the other side (Euclidean, in voxels),
    found with k-d trees of the two sides' boundary voxels, which hold every such nearest voxel:
    memory grows with the surface, not the grid. Of voxels exactly equally near, the one farthest
    along :data:`TIE_DIRECTION` is the partner, whatever block of the grid is given.
    """
    if out is None:
        out = np.empty(mask.shape, np.float32)
    band = _band_fractions(mask, labels, array, means, noise_sigma, band_voxels, min_contrast_sigma, label_margin)
    for slab in slabs(mask.shape):
        out[slab] = mask[slab]
        _write_band(out[slab], band, slab.start, slab.stop)
    return out


def _band_fractions(mask: np.ndarray, labels: np.ndarray, array: np.ndarray, means: np.ndarray,
                   noise_sigma: float, band_voxels: int = 2, min_contrast_sigma: float = 4.0,
                   label_margin: float = 0.05) -> list[tuple[np.ndarray, np.ndarray]]:
    """The voxels where :func:`fraction_field` differs from the mask and their fractions, in
    memory that grows with the surface: the field is the mask with these written in.

    Parameters are those of :func:`fraction_field`.

    Returns
    -------
    list of (ndarray, ndarray)
        Runs of flat indices into ``mask`` (ascending within a run; int32 below 2^31 voxels,
        else int64) with their fractions (float32); no voxel is in two runs.
    """
    index_type = np.int32 if mask.size < 2 ** 31 else np.int64
    if band_voxels < 1 or mask.all() or not mask.any():
        return []
    tol = 3.0 * noise_sigma
    indices, fractions = [], []
    # each band voxel is in one block, from the mask, labels and gray values only
    for b, across, back in _band_partners(mask, band_voxels):
        # the two tissues of the mix: the voxel's own, and that across the nearest boundary. A voxel
        # is a two-tissue mix only if its own tissue is also the one that borders the mask there
        # (pulp | thin dentine | air: the air voxel is no pulp-air mix).
        inside = mask[b]
        own_label = labels[b]
        consistent = own_label == labels[back]
        mu_own, mu_across = means[own_label], means[labels[across]]
        mu_in = np.where(inside, mu_own, mu_across)
        mu_out = np.where(inside, mu_across, mu_own)
        y = array[b]
        contrast = mu_in - mu_out
        usable = (consistent & np.isfinite(contrast) & (np.abs(contrast) > min_contrast_sigma * noise_sigma)
                  & (y >= np.minimum(mu_in, mu_out) - tol) & (y <= np.maximum(mu_in, mu_out) + tol))
        frac = (y - mu_out) / np.where(usable, contrast, 1.0)
        # keep the surface on the labels' side of every voxel centre: a canal thinner than the blur
        # never reaches half intensity, yet the segmentation found it
        frac = np.where(inside, np.clip(frac, 0.5 + label_margin, 1.0), np.clip(frac, 0.0, 0.5 - label_margin))
        # elsewhere the field keeps the mask's value: only the usable voxels are kept
        indices.append(np.ravel_multi_index(tuple(axis[usable] for axis in b), mask.shape).astype(index_type))
        fractions.append(frac[usable].astype(np.float32))
    if not indices:
        return []
    flat = np.concatenate(indices)
    del indices
    values = np.concatenate(fractions)
    del fractions
    # the blocks come in np.argwhere's order side by side: split where the order starts again
    cuts = np.concatenate([[0], np.flatnonzero(flat[1:] < flat[:-1]) + 1, [len(flat)]])
    return [(flat[a:b], values[a:b]) for a, b in zip(cuts[:-1], cuts[1:])]


def _write_band(out: np.ndarray, band: list, lo: int, hi: int) -> None:
    """Write the fractions of :func:`_band_fractions` that fall on planes ``lo .. hi - 1`` of the
    mask into ``out``, those planes' field (the mask there)."""
    plane = int(np.prod(out.shape[1:]))
    for flat, values in band:
        first, last = np.searchsorted(flat, [lo * plane, hi * plane])
        if last > first:
            out[np.unravel_index(flat[first:last] - lo * plane, out.shape)] = values[first:last]


def _edge_pairs(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The faces' edges grouped by the vertex pair they join, from one sort of int64 keys.

    Edge slot ``3 f + c`` of face ``f`` runs from its corner ``c`` to corner ``c + 1`` (mod 3).
    Returns, for every edge that exactly two faces share, its two slots (``first`` the lower), and
    for every distinct edge the number of faces using it.
    """
    n_vertices = int(faces.max()) + 1
    # key of slot 3 f + c: its lower vertex times the vertex count plus its higher one, one
    # corner column at a time (a (3 F, 2) array of vertex pairs and its sorted copy would be
    # four times the keys)
    keys = np.empty(3 * len(faces), np.int64)
    for c in range(3):
        start, end = faces[:, c].astype(np.int64), faces[:, (c + 1) % 3].astype(np.int64)
        low = np.minimum(start, end)
        np.maximum(start, end, out=end)
        low *= n_vertices
        np.add(low, end, out=keys[c::3])
    del start, end, low
    # the slots of one edge in ascending order, as int32 (3 F slots fit), and the keys sorted in
    # place along with them (the same stable order)
    order = np.argsort(keys, kind="stable").astype(np.int32)
    keys.sort(kind="stable")
    starts = np.flatnonzero(np.concatenate([[True], keys[1:] != keys[:-1]]))
    del keys
    uses = np.diff(np.append(starts, len(order)))
    paired = starts[uses == 2]
    return order[paired], order[paired + 1], uses


def _next_corner(slot: np.ndarray) -> np.ndarray:
    """The slot (corner) after ``slot`` in its face: an edge slot's end vertex is there."""
    return slot - slot % 3 + (slot % 3 + 1) % 3


def _winding_consistent(faces: np.ndarray, first: np.ndarray, second: np.ndarray) -> bool:
    """Whether the two faces of every edge that exactly two share (slots ``first`` and ``second``,
    :func:`_edge_pairs`) run along it in opposite directions: the first slot's end vertex is
    where the second starts."""
    flat = faces.reshape(-1)
    return bool(np.all(flat[_next_corner(first)] == flat[second]))


def _fans_per_vertex(faces: np.ndarray, n_vertices: int, first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """Number of separate face fans around each vertex (1 everywhere on a manifold surface).

    ``first`` and ``second`` are the two edge slots of every edge that exactly two faces share.
    Across such an edge the two faces' corners at each of its vertices belong to one fan; the
    fans are the connected components of the corners so linked.
    """
    flat = faces.reshape(-1)
    first_end, second_end = _next_corner(first), _next_corner(second)
    # corner of the second face at the first slot's start vertex, and at its end vertex
    at_start = np.where(flat[second] == flat[first], second, second_end)
    at_end = np.where(flat[second] == flat[first_end], second, second_end)
    links = np.concatenate([first, first_end]), np.concatenate([at_start, at_end])
    del first_end, second_end, at_start, at_end
    # links join corners at one vertex only: each fan's root corner names its vertex
    return np.bincount(flat[_link_roots(len(flat), *links)], minlength=n_vertices)


def _link_roots(n_nodes: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The lowest node of each connected component of nodes ``0 .. n_nodes - 1`` joined by the
    links ``a[i] -- b[i]``, as int32 node ids.

    Hooking and pointer jumping on one int32 array: every round links each link's larger root to
    the smaller, then points every node straight at its root; a vertex's corners make short
    chains, so a few rounds do (a scipy graph of the links would hold float64 weights, an index
    copy and its transpose: several times this).
    """
    root = np.arange(n_nodes, dtype=np.int32)
    while True:
        root_a, root_b = root[a], root[b]
        if np.array_equal(root_a, root_b):
            break
        lower = np.minimum(root_a, root_b)
        np.minimum.at(root, root_a, lower)
        np.minimum.at(root, root_b, lower)
        while True:  # every node to its root: a root is the lowest node it has reached
            jumped = root[root]
            if np.array_equal(jumped, root):
                break
            root = jumped
    return np.flatnonzero(root == np.arange(n_nodes, dtype=np.int32))


def mesh_report(mesh: trimesh.Trimesh) -> dict:
    """Checked (not assumed) topology and size of a mesh.

    Returns watertight (every edge in exactly two faces), winding_consistent (the two faces of
    every edge shared by two run along it in opposite directions),
    edge_manifold (no edge in more than two faces), vertex_manifold (the faces round every
    vertex form one fan), euler_number (referenced vertices - edges + faces), n_components,
    volume (mm^3), area (mm^2), n_vertices, n_faces. From one sort of the edges
    (:func:`_edge_pairs`) and blocks of faces: no adjacency arrays cached on the mesh.
    """
    faces = np.asarray(mesh.faces)
    n_faces, n_vertices = len(faces), len(mesh.vertices)
    if n_faces == 0:
        return {"watertight": False, "winding_consistent": False, "edge_manifold": False,
                "vertex_manifold": False, "euler_number": 0, "n_components": 0, "volume": 0.0,
                "area": 0.0, "n_vertices": int(n_vertices), "n_faces": 0}
    first, second, uses = _edge_pairs(faces)
    flat = faces.reshape(-1)
    winding_consistent = _winding_consistent(faces, first, second)
    used = np.zeros(n_vertices, bool)
    used[flat] = True
    fans = _fans_per_vertex(faces, n_vertices, first, second)
    volumes, areas = _face_measures(mesh)
    return {
        "watertight": bool(np.all(uses == 2)),
        "winding_consistent": winding_consistent,
        "edge_manifold": bool(np.all(uses <= 2)),
        "vertex_manifold": bool(np.all(fans[used] == 1)),
        "euler_number": int(used.sum()) - len(uses) + n_faces,
        "n_components": _face_components(n_faces, first, second)[0],
        "volume": float(volumes.sum()),
        "area": float(areas.sum()),
        "n_vertices": int(n_vertices),
        "n_faces": int(n_faces),
    }


@contextlib.contextmanager
def _released(mesh: trimesh.Trimesh):
    """Drop the derived arrays trimesh caches on ``mesh`` (edges, adjacency, triangles, mass
    properties) when the block ends: they stay referenced until some later access notices a change,
    and for a volume-wide structure those of a few checks together are many times the mesh's own
    vertices and faces."""
    try:
        yield mesh
    finally:
        mesh._cache.clear()


def _face_components(n_faces: int, first: np.ndarray, second: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of faces joined across edges that exactly two faces share (trimesh's
    ``face_adjacency``), given those edges' two slots (:func:`_edge_pairs`): no adjacency arrays
    or submeshes.

    Returns the number of components and the component of every face, numbered in the order of
    each component's first face.
    """
    graph = sparse.coo_matrix((np.ones(len(first), np.int8), (first // 3, second // 3)),
                              shape=(n_faces, n_faces))
    # scipy numbers components in the order of their lowest node: here, their first face
    return csgraph.connected_components(graph, directed=False)


#: Faces per block of the volume and area sums: a triangle's corners as float64 are 72 bytes a face.
MEASURE_BLOCK_FACES = 1 << 16


def _face_measures(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """Per face: the signed volume (mm^3) of its tetrahedron with the origin (their sum over a closed
    surface is the volume it encloses: the divergence theorem) and its area (mm^2), in blocks."""
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    volumes, areas = np.empty(len(faces)), np.empty(len(faces))
    for start in range(0, len(faces), MEASURE_BLOCK_FACES):
        tri = vertices[faces[start:start + MEASURE_BLOCK_FACES]]
        block = slice(start, start + len(tri))
        volumes[block] = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])) / 6.0
        areas[block] = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    return volumes, areas


def _nondegenerate_faces(mesh: trimesh.Trimesh) -> np.ndarray:
    """``mesh.nondegenerate_faces()`` (trimesh's test: both sides of the triangle's oriented box
    longer than ``trimesh.tol.merge``) in blocks of faces: trimesh's builds every triangle's
    corners and cross product at once and caches them on the mesh."""
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    keep = np.empty(len(faces), bool)
    for start in range(0, len(faces), MEASURE_BLOCK_FACES):
        block = slice(start, start + MEASURE_BLOCK_FACES)
        keep[block] = trimesh.triangles.nondegenerate(vertices[faces[block]], height=trimesh.tol.merge)
    return keep


def _clean(mesh: trimesh.Trimesh, p: dict) -> trimesh.Trimesh:
    """Drop debris, close holes, make winding consistent and outward."""
    with _released(mesh):
        mesh.update_faces(_nondegenerate_faces(mesh))
        mesh.remove_unreferenced_vertices()
    if len(mesh.faces) == 0:
        return mesh
    n_parts, part = _face_components(len(mesh.faces), *_edge_pairs(np.asarray(mesh.faces))[:2])
    if n_parts > 1:
        # components kept in place (no submeshes): their faces stay in order
        sizes = np.abs(np.bincount(part, weights=_face_measures(mesh)[0], minlength=n_parts))  # enclosed volumes
        keep = sizes >= max(float(p["min_component_mm3"]), float(p["keep_fraction"]) * sizes.max())
        with _released(mesh):
            mesh.update_faces(keep[part])
            mesh.remove_unreferenced_vertices()
    del part
    # the checks from one sort of the edges each (trimesh's is_watertight caches six arrays of
    # edges and groups, several times the mesh)
    first, second, uses = _edge_pairs(np.asarray(mesh.faces))
    if not np.all(uses == 2):
        with _released(mesh):
            trimesh.repair.fill_holes(mesh)
        first, second, _ = _edge_pairs(np.asarray(mesh.faces))
    # marching cubes winds every shell (outer surfaces and cavities) the same way round already;
    # repair only if that failed, then make the total enclosed volume positive (normals outward)
    if not _winding_consistent(np.asarray(mesh.faces), first, second):
        with _released(mesh):
            trimesh.repair.fix_winding(mesh)
    del first, second, uses
    if _face_measures(mesh)[0].sum() < 0:
        mesh.invert()
    return mesh


def taubin_smooth(mesh: trimesh.Trimesh, lamb: float, nu: float, iterations: int) -> trimesh.Trimesh:
    """Taubin's volume-preserving smoothing of ``mesh``, in place: ``trimesh.smoothing.filter_taubin``
    with its default equal-weight Laplacian (to rounding), in less memory.

    Each step moves every vertex by ``lamb`` (even steps, shrinking) or ``-nu`` (odd steps,
    inflating) times the offset from it to the mean of its neighbours, the ends of the edges that
    leave it in its faces (on a closed surface, every neighbour once). The means are one sparse
    matrix on the faces' int32 edge slots: trimesh's builds its Laplacian from the int64 edge list
    and vertex adjacency it caches on the mesh, about twice the memory.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    lamb, nu : float
        Shrink and inflate factors (``0 < lamb < nu``).
    iterations : int
        Steps, shrink and inflate each counting one (as trimesh counts them).

    Returns
    -------
    trimesh.Trimesh
        ``mesh``, its vertices moved. A vertex in no face stays where it is.
    """
    faces = np.asarray(mesh.faces)
    n, slots = len(mesh.vertices), 3 * len(faces)
    # the mean of the neighbours as one int32-indexed sparse matrix (repeated edges add up, as
    # in trimesh's); a vertex in no face is its own mean. Its entries are written into their
    # arrays in place: each built and then joined was 24 more bytes a face at the bone's peak
    degree = np.bincount(faces.reshape(-1), minlength=n).astype(np.float64)
    lonely = np.flatnonzero(degree == 0).astype(np.int32)
    starts = np.empty(slots + len(lonely), np.int32)
    starts[:slots], starts[slots:] = faces.reshape(-1), lonely
    ends = np.empty_like(starts)
    for c in range(3):
        ends[c:slots:3] = faces[:, (c + 1) % 3]
    ends[slots:] = lonely
    weights = np.ones(len(starts))
    np.take(degree, starts[:slots], out=weights[:slots])
    np.divide(1.0, weights[:slots], out=weights[:slots])
    mean = sparse.csr_matrix((weights, (starts, ends)), shape=(n, n))
    del starts, ends, weights
    vertices = np.array(mesh.vertices, dtype=np.float64)
    for step in range(iterations):
        offset = mean @ vertices
        offset -= vertices
        vertices += (lamb if step % 2 == 0 else -nu) * offset
    mesh.vertices = vertices
    return mesh


def decimate_mesh(mesh: trimesh.Trimesh, target_faces: int) -> trimesh.Trimesh:
    """Quadric-error decimation (open3d) to about ``target_faces`` faces."""
    o3 = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(mesh.vertices)),
                                   o3d.utility.Vector3iVector(np.asarray(mesh.faces)))
    o3 = o3.simplify_quadric_decimation(target_number_of_triangles=int(target_faces))
    return trimesh.Trimesh(np.asarray(o3.vertices), np.asarray(o3.triangles), process=True)


def _marching_cubes_by_slabs(shape: tuple[int, int, int], field_on, halo: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Marching cubes at level 0.5 of a field inside a zero frame (which closes surfaces cut by
    the crop or volume border), slab by slab along the first axis.

    ``field_on(lo, hi, out)`` writes the field of planes ``lo .. hi - 1`` of an array of ``shape``
    into ``out``; a plane's value depends on the planes within ``halo`` of it only. The cubes
    between framed planes come in :func:`dentdb.arrays.slabs` (about 1 M voxels); each slab's
    field is built with ``halo`` planes more on either side, in one framed array whose middle
    planes (contiguous) marching cubes reads. Slabs share their end planes, so every cube lies in
    exactly one slab and gets the triangles the whole field gives it, and the shared planes'
    vertices come twice, at the same positions (trimesh merges them). Returns vertices (index
    coordinates of the framed field: 1 less is the array's) and faces, or None where the field
    never passes 0.5.
    """
    nk, nj, ni = shape
    vertices, faces, n_vertices = [], [], 0
    # cubes from framed plane c to c + 1, c in 0 .. nk: a slab's framed planes are start .. stop
    for cubes in slabs((nk + 1, nj + 2, ni + 2)):
        start, stop = cubes.start, cubes.stop
        first, last = max(0, start - halo), min(nk + 1, stop + halo)  # with the halo
        block = np.zeros((last - first + 1, nj + 2, ni + 2), np.float32)
        lo, hi = max(0, first - 1), min(nk, last)  # the mask's planes among them
        field_on(lo, hi, block[lo + 1 - first:hi + 1 - first, 1:-1, 1:-1])
        slab = block[start - first:stop - first + 1]
        if slab.max() > 0.5:
            slab_vertices, slab_faces, _, _ = marching_cubes(slab, level=0.5, allow_degenerate=False)
            slab_vertices[:, 0] += start
            vertices.append(slab_vertices)
            faces.append(slab_faces + n_vertices)
            n_vertices += len(slab_vertices)
        del block, slab
    if not vertices:
        return None
    return np.concatenate(vertices), np.concatenate(faces)


def _field_halo(sigma_field: float) -> int:
    """Planes of the mask the field of a plane depends on, either side, besides the band's
    fractions (found on the whole mask beforehand): the Gaussian's reach, 4 sigma."""
    return int(4 * sigma_field + 0.5) + 1 if sigma_field else 0


def _field_planes(bits: np.ndarray, width: int, band: list, sigma_field: float, lo: int, hi: int,
                  out: np.ndarray) -> None:
    """The field whose 0.5 level is the surface of a mask (the mask with the fractions ``band`` of
    :func:`_band_fractions` written in, Gaussian-smoothed by ``sigma_field`` voxels) on planes
    ``lo .. hi - 1`` of the mask, written into ``out``; right on the planes at least
    :func:`_field_halo` from ``lo`` and ``hi`` (or from the mask's ends).

    ``bits`` is the mask packed along its last axis (``np.packbits(mask, axis=-1)``), of
    ``width`` voxels: an eighth of its bytes while the field's slabs are built.
    """
    out[...] = np.unpackbits(bits[lo:hi], axis=-1, count=width)
    _write_band(out, band, lo, hi)
    if sigma_field:
        ndimage.gaussian_filter(out, sigma_field, output=out)


def _surface(masks: list, offset_kji: np.ndarray, crop_labels, crop_array, means, sigma,
             volume: Volume, p: dict) -> trimesh.Trimesh | None:
    """Mesh of one mask given on a crop whose voxel [0,0,0] is ``offset_kji`` of the volume.

    ``masks`` holds the mask (bool, C-contiguous) and is emptied: handed over so that it is freed
    here once its packed bits and the band's fractions are all the field needs. The mask is
    changed in place meanwhile (debris cleared).
    """
    mask = masks.pop()
    # debris (single partial-volume voxels, noise specks) would become hundreds of tiny shells
    min_voxels = float(p["min_component_mm3"]) / volume.voxel_volume
    # uint16 while the pieces fit, int32 from the start when they might not (scipy would label
    # again into an int32 copy beside the uint16 map: the bone's peak at 0.095 mm)
    pieces, n_pieces = label(mask)
    if n_pieces > 1:
        sizes = bincount(pieces, n_pieces + 1)
        keep = sizes >= max(min_voxels, float(p["keep_fraction"]) * sizes[1:].max())
        keep[0] = False
        for slab in slabs(mask.shape):  # in place: no second mask beside the pieces
            mask[slab] = keep[pieces[slab]]
    del pieces
    sigma_field = p["field_smoothing_voxels"]
    if sigma_field == "auto":
        sigma_field = 0.0 if p["subvoxel"] else 0.5
    band = []
    if p["subvoxel"]:
        band = _band_fractions(mask, crop_labels, crop_array, means, sigma, int(p["band_voxels"]),
                               float(p["min_contrast_sigma"]), float(p["label_margin"]))
    shape, bits = mask.shape, np.packbits(mask, axis=-1)
    del mask
    field_on = functools.partial(_field_planes, bits, shape[-1], band, float(sigma_field))
    surface = _marching_cubes_by_slabs(shape, field_on, _field_halo(float(sigma_field)))
    del field_on, bits, band  # gone before the mesh is cleaned
    if surface is None:
        return None
    verts, faces = surface
    lps = volume.index_to_lps((verts - 1.0 + offset_kji)[:, ::-1])
    del verts
    mesh = trimesh.Trimesh(lps, faces, process=True)
    del lps, faces
    mesh = _clean(mesh, p)
    if len(mesh.faces) == 0:  # only degenerate slivers: no surface to mesh (nor to smooth)
        return None
    if p["taubin_iterations"]:
        taubin_smooth(mesh, float(p["taubin_lambda"]), float(p["taubin_nu"]), int(p["taubin_iterations"]))
    if p["target_faces"] and len(mesh.faces) > int(p["target_faces"]):
        mesh = _clean(decimate_mesh(mesh, int(p["target_faces"])), p)
    return mesh


def _of_codes(labels: np.ndarray, codes) -> np.ndarray:
    """Mask of the uint8 ``labels`` holding any of ``codes``, by a lookup table (``np.isin``
    holds two more bytes a voxel meanwhile)."""
    table = np.zeros(256, bool)
    table[list(codes)] = True
    return table[labels]


def _mesh_jobs(labels: np.ndarray, instances, p: dict, margin: int):
    """(mesh name, region origin kji, mask on the region), one at a time: a structure's mask
    covers the volume, a tooth's masks only its bounding box plus ``margin``, so no more than one
    volume-sized mask is alive at once whatever the number of teeth.

    The structures come largest first (most voxels): the temporaries of meshing one grow with its
    surface, and the biggest's then meet none of the other meshes built so far.
    """
    origin = np.zeros(3, int)
    counts = bincount(labels, 256)
    for s in sorted(p["structures"], key=lambda s: -int(counts[list(STRUCTURE_CODES[s])].sum())):
        yield f"structure/{s}", origin, _of_codes(labels, STRUCTURE_CODES[s])
    if not p["per_tooth"] or instances is None:
        return
    instances = np.asarray(instances)
    for k, sl in enumerate(ndimage.find_objects(instances), start=1):
        if sl is None:
            continue
        grown = tuple(slice(max(0, s.start - margin), s.stop + margin) for s in sl)
        region_lo = np.array([s.start for s in grown])
        mine = instances[grown] == k
        yield f"tooth/{k}/outer", region_lo, mine
        for part in ("enamel", "dentine", "pulp"):
            yield f"tooth/{k}/{part}", region_lo, mine & _of_codes(labels[grown], STRUCTURE_CODES[part])


def build_meshes(labels: np.ndarray, instances: np.ndarray, volume: Volume, params: dict | None = None,
                 as_stored: bool = False):
    """Surface meshes of every structure and every tooth.

    Parameters
    ----------
    labels : ndarray of uint8
        ``dentdb.labels`` codes on the grid of ``volume``.
    instances : ndarray of uint16 or None
        Tooth instances from :func:`dentdb.teeth.split_teeth` (0 = none).
    volume : Volume
        Gray values (for sub-voxel surfaces) and geometry (meshes are in its LPS mm).
    params : dict, optional
        Overrides of :data:`DEFAULT_PARAMS`.
    as_stored : bool
        Hold each mesh as a record stores it, ``(vertices float32, faces int32)``, from the moment
        it is made: half of trimesh's float64 / int64 arrays through the rest of the stage (the
        meshes of a jaw are 2.4x its int16 volume as trimesh holds them). Meshes that are one and
        the same (a one-tooth specimen's structure and tooth part) share their arrays.

    Returns
    -------
    meshes : dict of str to trimesh.Trimesh, or to (vertices, faces) with ``as_stored``
        ``"structure/<enamel|dentine|pulp|bone>"`` and ``"tooth/<k>/<outer|enamel|dentine|pulp>"``
        for the structures present.
    params : dict
        Parameters used, plus ``reports``: :func:`mesh_report` of every mesh.
    """
    p = stage_params(DEFAULT_PARAMS, params, "build_meshes")
    labels = np.asarray(labels)
    if labels.shape != volume.shape:
        raise ValueError(f"build_meshes: labels shape {labels.shape} != volume shape {volume.shape}")
    if instances is not None and np.asarray(instances).shape != volume.shape:
        raise ValueError(f"build_meshes: instances shape {np.asarray(instances).shape} != volume "
                         f"shape {volume.shape}")
    for s in p["structures"]:
        if s not in STRUCTURE_CODES:
            raise ValueError(f"params['structures']: unknown structure {s!r}; "
                             f"expected some of {sorted(STRUCTURE_CODES)}")
    array = volume.array  # float32, or int16 as stored: read block by block, as float where it matters
    means, sigma = class_means_from_labels(labels, array)
    margin = int(p["band_voxels"]) + 3

    meshes, reports, done = {}, {}, {}
    for name, region_lo, mask in _mesh_jobs(labels, instances, p, margin):
        box = bounding_box(mask, margin)
        if box is None:
            continue
        # only the box is meshed: a structure's volume-wide mask is freed here, the box's copy
        # handed over to _surface, which frees it in turn
        held = [np.ascontiguousarray(mask[box])]
        del mask
        lo = np.array([b.start for b in box]) + region_lo
        whole = tuple(slice(a, a + (s.stop - s.start)) for a, s in zip(lo, box))
        # a structure of a one-tooth specimen is that tooth's part: mesh each distinct mask once
        key = (tuple(lo), hash(np.packbits(held[0]).tobytes()))
        if key in done:
            meshes[name] = meshes[done[key]] if as_stored else meshes[done[key]].copy()
            reports[name] = dict(reports[done[key]])
            continue
        mesh = _surface(held, lo.astype(float), labels[whole], array[whole], means, sigma, volume, p)
        # the intermediate meshes (marching cubes output, split parts, pre-decimation) hold
        # reference cycles through trimesh's caches: free those of a volume-wide structure now,
        # not at some later collection (not after every tooth: a full collection traverses every
        # object made since the imports)
        if name.startswith("structure/"):
            gc.collect()
        if mesh is not None and len(mesh.faces) > 0:
            reports[name] = mesh_report(mesh)  # which leaves only the vertices and faces cached
            meshes[name] = ((np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32))
                            if as_stored else mesh)
            done[key] = name
        del mesh
        # and hand the freed temporaries back before the next mesh adds its own: a tooth's are
        # below glibc's mmap threshold, and without this those of the 56 tooth meshes of the
        # 0.22 mm bench jaw stayed resident, 1.8x the volume's bytes at the end of meshing
        release_freed_memory()
    # in the order of the structures asked for, then the teeth
    order = [f"structure/{s}" for s in p["structures"]] + [n for n in meshes if not n.startswith("structure/")]
    meshes = {n: meshes[n] for n in order if n in meshes}
    reports = {n: reports[n] for n in order if n in reports}
    p_out = dict(p, structures=list(p["structures"]), reports=reports, noise_sigma=sigma)
    return meshes, p_out
