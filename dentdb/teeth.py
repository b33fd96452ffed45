"""Separate the teeth of a label volume into instances and describe each one.

Teeth are the connected components of enamel + dentine + pulp (+ metal: fillings, brackets). Teeth
that touch (an approximal contact, or two crowns fused by partial volume) form one component; such
a component is split by a marker-controlled watershed on its distance transform. Markers are the
separate dentine cores (crowns touch enamel to enamel, so each tooth's dentine is its own piece);
a core fused at a contact (the thin approximal enamel blurs into dentine) is split at the maxima
of its own distance map, whose neck at the contact is thin; failing that, the distance maxima of
the whole tooth standing at least ``h_maximum_mm`` above the saddle between them (every tooth body
is a distance maximum, a contact a neck). When the manifest gives the tooth count, the saddle depth
is lowered (x0.7 steps) until broad contacts split as well. Last, an instance that still holds two
pulp chambers in its crown half (:func:`pulp_chambers`: a tooth has one) is split again from them:
thin incisors in contact fuse into one crown whose distance map has a single maximum.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from dentdb import labels as L
from dentdb.arrays import bincount, bounding_box, euclidean_distance, h_maxima, label, watershed
from dentdb.memory import release_freed_memory
from dentdb.params import stage_params
from dentdb.volume import Volume

__all__ = ["split_teeth", "pulp_chambers", "crown_half", "DEFAULT_PARAMS", "MIN_CHAMBER_MM3", "MIN_CHAMBER_SHARE"]

DEFAULT_PARAMS = {
    "min_tooth_mm3": 5.0,  # components smaller than this are debris, not teeth
    "h_maximum_mm": 1.0,  # depth of the distance saddle that separates two touching teeth (start)
    "smooth_distance_voxels": 1.0,  # Gaussian sigma on the distance map before finding maxima
    "tooth_types": None,  # list of tooth types (manifest): the expected count, assigned in order
    "order_axis": None,  # LPS axis index (0, 1, 2) to order instances by; None -> largest spread
    "split_at_pulp_chambers": True,  # split an instance with two pulp chambers in its crown half again
}

#: Saddle depth of the dentine core's maxima as a share of ``h_maximum_mm`` (:func:`_core_maxima`):
#: the core's neck at a contact is deep but its bodies are thinner than the whole tooth's (measured
#: on the spent bench jaws, seeds 962000-962029: 26 of 30 counts right at 0.7, 22 at 1.0).
CORE_H_SHARE = 0.7
#: A pulp piece counts as a chamber when it lies in the crown half of the tooth (the chamber sits in
#: the crown's cervical third, the canals in the roots), holds at least 2 mm^3 (the smallest
#: chamber, a mandibular incisor's, is roughly 1 mm mesiodistally, 2-3 mm labiolingually and a few
#: mm high; specks below that are noise) and at least 0.3 of the tooth's biggest piece (a horn or
#: canal cut off by partial volume is far smaller than its chamber).
MIN_CHAMBER_MM3 = 2.0
MIN_CHAMBER_SHARE = 0.3


def _check_inputs(labels: np.ndarray, volume: Volume) -> None:
    if labels.shape != volume.shape:
        raise ValueError(f"split_teeth: labels shape {labels.shape} != volume shape {volume.shape}")


def _split_component(mask: np.ndarray, tissue: np.ndarray | None, spacing_kji: np.ndarray, h_mm: float,
                     sigma: float, min_core_voxels: float):
    """Watershed split of one connected component (a cropped boolean mask). Returns int labels.

    ``tissue`` is the ``dentdb.labels`` crop (None: no cores, saddles only); a caller that passes it
    as a temporary has it freed once the cores and pulp are taken from it.

    Markers: the separate dentine cores (crowns touch enamel to enamel, so each tooth's dentine is
    its own piece). A core whose teeth fused (partial volume at a contact) is split at the maxima
    of the core's own distance map standing ``CORE_H_SHARE * h_mm`` above their saddle
    (:func:`_core_maxima`) or, for teeth as thin as incisors whose saddle is shallower, at its pulp
    chambers when there are more of them (each tooth has its own) and the whole tooth's distance
    map has as many maxima at half ``h_mm``. With one core or none, the whole tooth's maxima
    standing ``h_mm`` above their saddle.
    """
    if tissue is None:
        core = pulp = np.zeros(mask.shape, bool)
    else:
        core = np.isin(tissue, (L.DENTINE, L.PULP)) & mask
        pulp = tissue == L.PULP
    del tissue
    # the core's maxima first: its distance map is gone before the whole tooth's is made, and the
    # cores' map is not made yet at its peak
    core_peaks = _core_maxima(core, spacing_kji, CORE_H_SHARE * h_mm, sigma) if core.any() else None
    cores, n_cores = _label26(core)
    del core
    # handed over: freed once the markers are made (the last core's masks with them)
    handed_over = [cores, core_peaks, pulp]
    del cores, core_peaks, pulp
    markers, n, dist = _core_markers(handed_over, n_cores, mask, spacing_kji, sigma, h_mm, min_core_voxels)
    if dist is None:  # made after the cores' masks are gone
        dist = _smoothed_distance(mask, spacing_kji, sigma)
    if n <= 1:
        markers, n = _label26(h_maxima(dist, h_mm))
    if n <= 1:
        return mask.astype(np.uint8), 1
    np.negative(dist, out=dist)
    # handed over with no other reference: the watershed frees each once it has its own copy
    handed_over = [markers, dist]
    del markers, dist
    return watershed(handed_over.pop(), handed_over.pop(), mask), n


def _core_markers(handed_over: list, n_cores: int, mask: np.ndarray, spacing_kji: np.ndarray, sigma: float,
                  h_mm: float, min_core_voxels: float):
    """Markers (uint16), their count and the tooth's smoothed distance map if it was needed, from the
    dentine cores (:func:`_split_component`): each core of at least ``min_core_voxels`` one
    marker, or one per maximum of its own distance map, or per pulp chamber. ``handed_over`` holds
    the cores' map, the core maxima's map and the pulp mask, and is emptied (they are freed here).
    The distance map is made only for a chamber test (else None: it is not held beside the cores'
    masks)."""
    pulp, core_peaks, cores = handed_over.pop(), handed_over.pop(), handed_over.pop()
    sizes = bincount(cores, n_cores + 1)[1:]
    dist = shallow = None
    # uint16 like the instance map, whose ids bound the teeth of a scan
    markers = np.zeros(cores.shape, np.uint16)
    n = 0
    for c in np.nonzero(sizes >= min_core_voxels)[0] + 1:
        inside = cores == c
        # the core's maxima as their labels, not one box-sized mask each; pulp chambers as masks
        parts = list(np.unique(core_peaks[inside & (core_peaks > 0)]))
        chambers = _pulp_chambers(pulp & inside, min_core_voxels)
        if len(chambers) > max(1, len(parts)):
            if shallow is None:
                dist = _smoothed_distance(mask, spacing_kji, sigma)
                shallow = h_maxima(dist, 0.5 * h_mm)
            if ndimage.label(shallow & inside)[1] >= len(chambers):
                parts = chambers
        for part in parts if len(parts) > 1 else [inside]:
            n += 1
            markers[part if isinstance(part, np.ndarray) else core_peaks == part] = n
    return markers, n, dist


def _core_maxima(core: np.ndarray, spacing_kji: np.ndarray, h_mm: float, sigma: float) -> np.ndarray:
    """Labelled maxima of the dentine core's own distance map standing ``h_mm`` above their saddle.

    Thin approximal enamel blurs into dentine, so the cores of neighbouring teeth fuse at their
    contact; a fused core is still a tooth body per tooth joined by a thin bridge, a far deeper
    saddle in the core's distance map than in the whole tooth's, where the enamel widens the neck.
    """
    return _label26(h_maxima(_smoothed_distance(core, spacing_kji, sigma), h_mm))[0]


def _smoothed_distance(mask: np.ndarray, spacing_kji: np.ndarray, sigma: float) -> np.ndarray:
    """Distance (mm) of the mask's voxels to its outside, Gaussian-smoothed (``sigma`` voxels, in
    place) and zero outside the mask."""
    dist = euclidean_distance(mask, spacing_kji)
    if sigma > 0:
        ndimage.gaussian_filter(dist, sigma, output=dist)
        dist *= mask
    return dist


def _pulp_chambers(pulp: np.ndarray, min_voxels: float, min_share: float = MIN_CHAMBER_SHARE) -> list[np.ndarray]:
    """The pulp pieces at least ``min_voxels`` big and ``min_share`` of the biggest (a canal cut
    off by partial volume is no second chamber)."""
    pieces, n = _label26(pulp)
    if n < 2:
        return []
    sizes = bincount(pieces, n + 1)[1:]
    big = np.nonzero((sizes >= min_voxels) & (sizes >= min_share * sizes.max()))[0] + 1
    return [pieces == i for i in big]


def _instances(comp, labels, components, spacing_kji, h_mm, sigma, vox_mm3, min_mm3, use_cores):
    """Instance map of the given components, each split by :func:`_split_component`; the
    dentine cores and pulp are taken from ``labels`` on each component's crop only."""
    instances = np.zeros(comp.shape, np.uint16)
    next_id = 1
    for ci, sl in components:
        pad = 2
        padded = np.pad(comp[sl] == ci, pad)
        # the label crop as a temporary: _split_component frees it once it has the cores and pulp
        parts, n = _split_component(padded, np.pad(labels[sl], pad) if use_cores else None,
                                    spacing_kji, h_mm, sigma, 0.3 * min_mm3 / vox_mm3)
        inner = (slice(pad, -pad),) * 3
        parts, mask = parts[inner], padded[inner]  # views: no unpadded copy of the mask alongside
        view = instances[sl]
        for part in range(1, n + 1):
            sel = (parts == part) & mask
            if sel.sum() * vox_mm3 < min_mm3:
                continue
            view[sel] = next_id
            next_id += 1
    return instances, next_id


def pulp_chambers(pulp: np.ndarray, spacing_kji: np.ndarray, axis_kji: np.ndarray, crown_cut_mm: float,
                  crown_up: bool, voxel_mm3: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The pulp chambers among the pulp pieces of one tooth (see :data:`MIN_CHAMBER_MM3`).

    Parameters
    ----------
    pulp : ndarray of bool
        The tooth's pulp voxels on a crop (``k, j, i``).
    spacing_kji : (3,) array
        Voxel size (mm) along k, j, i.
    axis_kji : (3,) array
        Unit long axis in the crop's (k, j, i) mm frame.
    crown_cut_mm : float
        Height along `axis_kji` of the boundary between crown and root halves.
    crown_up : bool
        Whether the crown half lies above `crown_cut_mm`.
    voxel_mm3 : float

    Returns
    -------
    pieces : ndarray
        The 26-connected pulp pieces, labelled 1..n.
    chamber : (n,) bool
        Which pieces are chambers.
    centres_mm : (n, 3) ndarray
        Piece centroids (mm, k j i frame of the crop).
    sizes_mm3 : (n,) ndarray
    """
    pieces, n = _label26(pulp)
    if n == 0:
        return pieces, np.zeros(0, bool), np.zeros((0, 3)), np.zeros(0)
    sizes_mm3 = bincount(pieces, n + 1)[1:] * voxel_mm3
    centres = np.asarray(ndimage.center_of_mass(pulp, pieces, range(1, n + 1))) * spacing_kji
    heights = centres @ axis_kji
    in_crown = heights >= crown_cut_mm if crown_up else heights <= crown_cut_mm
    chamber = in_crown & (sizes_mm3 >= MIN_CHAMBER_MM3) & (sizes_mm3 >= MIN_CHAMBER_SHARE * sizes_mm3.max())
    return pieces, chamber, centres, sizes_mm3


def crown_half(mine: np.ndarray, enamel: np.ndarray, spacing_kji: np.ndarray, axis_kji: np.ndarray):
    """(cut height, crown up) of a tooth's crown half: the mid-height of its voxels along the long
    axis, the crown being whichever end holds most of its enamel."""
    heights = (np.argwhere(mine) * spacing_kji) @ axis_kji
    cut = 0.5 * (heights.min() + heights.max())
    enamel_heights = (np.argwhere(enamel) * spacing_kji) @ axis_kji
    return cut, bool(np.mean(enamel_heights >= cut) >= 0.5)


def _split_at_chambers(instances: np.ndarray, next_id: int, labels: np.ndarray, spacing_kji: np.ndarray,
                       vox_mm3: float, min_mm3: float) -> tuple[int, int]:
    """Split again, in place, every instance holding two or more pulp chambers in its crown half
    (:func:`pulp_chambers`), by a watershed on its distance map from the chambers; a split leaving a
    part under ``min_mm3`` is not made. Returns the next free id and the number of new instances."""
    added = 0
    for k, sl in enumerate(ndimage.find_objects(instances, max_label=next_id - 1), start=1):
        if sl is None:
            continue
        mine = instances[sl] == k
        tissue = labels[sl]
        enamel = mine & (tissue == L.ENAMEL)
        if not enamel.any():
            continue  # no crown to find the crown half by
        points = np.argwhere(mine) * spacing_kji
        axis = _long_axis(points, np.argwhere(enamel) * spacing_kji)
        del points
        cut, up = crown_half(mine, enamel, spacing_kji, axis)
        pieces, chamber, _, _ = pulp_chambers(mine & (tissue == L.PULP), spacing_kji, axis, cut, up, vox_mm3)
        if chamber.sum() < 2:
            continue
        markers = np.zeros(mine.shape, np.uint16)
        for n, piece in enumerate(np.flatnonzero(chamber) + 1, start=1):
            markers[pieces == piece] = n
        dist = euclidean_distance(mine, spacing_kji)
        np.negative(dist, out=dist)
        parts = watershed(dist, markers, mine)
        sizes = bincount(parts, int(chamber.sum()) + 1)[1:] * vox_mm3
        if sizes.min() < min_mm3:
            continue
        view = instances[sl]
        for part in range(2, len(sizes) + 1):
            view[parts == part] = next_id
            next_id += 1
            added += 1
    return next_id, added


#: Slices renumbered at a time by :func:`split_teeth` (bounds the temporary to a thin slab).
_REMAP_SLICES = 16


def _label26(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """26-connected components of the mask and their count, as uint16 while the count fits (half
    the bytes of scipy's int32 map, :func:`dentdb.arrays.label`; the numbering is scipy's either way)."""
    return label(mask, np.ones((3, 3, 3)), compact=True)


def _long_axis(points_lps: np.ndarray, crown_lps: np.ndarray | None) -> np.ndarray:
    """Unit principal axis of the points, pointing from the roots to the crown (enamel side); any
    Cartesian frame in mm (LPS, or a crop's k, j, i scaled by the spacing)."""
    centred = points_lps - points_lps.mean(0)
    _, _, vt = np.linalg.svd(centred[:: max(1, len(centred) // 200000)], full_matrices=False)
    axis = vt[0]
    if crown_lps is not None and len(crown_lps):
        if (crown_lps.mean(0) - points_lps.mean(0)) @ axis < 0:
            axis = -axis
    return axis / np.linalg.norm(axis)


def split_teeth(labels: np.ndarray, volume: Volume, params: dict | None = None):
    """Split the tooth tissue of a label volume into one instance per tooth.

    Parameters
    ----------
    labels : ndarray of uint8
        ``dentdb.labels`` codes on the grid of ``volume``.
    volume : Volume
        Gives the geometry (spacing, origin, direction).
    params : dict, optional
        Overrides of :data:`DEFAULT_PARAMS`.

    Returns
    -------
    instances : ndarray of uint16
        0 = not tooth, k >= 1 = tooth k.
    teeth : list of dict
        Per tooth: ``index`` (k), ``bbox`` (half-open array-index ranges ``[[k0, k1], [j0, j1],
        [i0, i1]]``), ``volume_mm3``, ``centroid`` (LPS mm), ``long_axis`` (unit LPS vector from the
        roots to the crown, first principal axis), ``n_voxels``, ``tooth_type`` (from
        ``params["tooth_types"]`` when given and its length matches the teeth found, else None).
    params : dict
        The parameters used, defaults included, plus ``h_maximum_mm_used`` (the saddle depth that
        split the teeth), ``tooth_count_matches_types`` and ``split_at_pulp_chambers_added`` (the
        instances the pulp-chamber pass added).
    """
    p = stage_params(DEFAULT_PARAMS, params, "split_teeth")
    labels = np.asarray(labels)
    _check_inputs(labels, volume)
    spacing_kji = np.asarray(volume.spacing[::-1])
    vox_mm3 = volume.voxel_volume
    tooth = np.isin(labels, L.TOOTH_CLASSES + (L.METAL,))  # a filling or bracket belongs to its tooth
    # components, splits and pulp chambers on the box of the tooth tissue: no volume-wide map
    # beside the instances (the same numbering: the box keeps the voxels' order)
    box = bounding_box(tooth) or (slice(0, 0),) * labels.ndim
    comp = _label26(tooth[box])[0]
    del tooth
    box_labels = labels[box]
    components = [(ci, sl) for ci, sl in enumerate(ndimage.find_objects(comp), start=1)
                  if sl is not None and np.sum(comp[sl] == ci) * vox_mm3 >= p["min_tooth_mm3"]]
    # with the manifest's tooth count, lower the saddle depth until broad contacts split too
    h_tried = [float(p["h_maximum_mm"])]
    expected = len(p["tooth_types"]) if p["tooth_types"] is not None else None
    use_cores = True
    while True:
        box_instances, next_id = _instances(comp, box_labels, components, spacing_kji, h_tried[-1],
                                            float(p["smooth_distance_voxels"]), vox_mm3,
                                            float(p["min_tooth_mm3"]), use_cores)
        if expected is None or next_id - 1 >= expected or h_tried[-1] < 0.25:
            break
        use_cores = False  # the dentine cores did not tell the teeth apart: saddles only
        h_tried.append(h_tried[-1] * 0.7)
    del comp
    split_at_chambers = 0
    if p["split_at_pulp_chambers"]:
        next_id, split_at_chambers = _split_at_chambers(box_instances, next_id, box_labels, spacing_kji, vox_mm3,
                                                        float(p["min_tooth_mm3"]))
    instances = np.zeros(labels.shape, np.uint16)
    instances[box] = box_instances
    del box_instances

    # describe, then order the instances along the arch (largest centroid spread) for stable ids
    info = []
    for k, sl in enumerate(ndimage.find_objects(instances), start=1):
        if sl is None:
            continue
        kji = np.argwhere(instances[sl] == k) + np.array([s.start for s in sl])
        pts = volume.index_to_lps(kji[:, ::-1].astype(float))
        crown = kji[labels[tuple(kji.T)] == L.ENAMEL]
        crown_pts = volume.index_to_lps(crown[:, ::-1].astype(float)) if len(crown) else None
        info.append({"old": k, "bbox": [[int(s.start), int(s.stop)] for s in sl],
                     "n_voxels": int(len(kji)), "volume_mm3": float(len(kji) * vox_mm3),
                     "centroid": pts.mean(0), "long_axis": _long_axis(pts, crown_pts)})
    if len(info) > 1:
        cents = np.array([t["centroid"] for t in info])
        axis = int(np.argmax(cents.std(0))) if p["order_axis"] is None else int(p["order_axis"])
        info.sort(key=lambda t: t["centroid"][axis])
    types = p["tooth_types"]
    # a count that disagrees with the manifest is recorded, not guessed around
    types_match = types is not None and len(types) == len(info)
    remap = np.zeros(next_id, np.uint16)
    teeth = []
    p_out = dict(p, tooth_types=list(types) if types is not None else None, h_maximum_mm_used=h_tried[-1],
                 tooth_count_matches_types=types_match if types is not None else None,
                 split_at_pulp_chambers_added=split_at_chambers)
    for new, t in enumerate(info, start=1):
        remap[t["old"]] = new
        teeth.append({"index": new, "bbox": t["bbox"], "n_voxels": t["n_voxels"],
                      "volume_mm3": t["volume_mm3"], "centroid": [float(v) for v in t["centroid"]],
                      "long_axis": [float(v) for v in t["long_axis"]],
                      "tooth_type": types[new - 1] if types_match else None})
    for k0 in range(0, len(instances), _REMAP_SLICES):  # in place, slab by slab: no second map
        instances[k0:k0 + _REMAP_SLICES] = remap[instances[k0:k0 + _REMAP_SLICES]]
    release_freed_memory()  # the next stage would carry what the splitting freed as resident memory
    return instances, teeth, p_out
