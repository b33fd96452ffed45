"""Memory-lean helpers for volume-sized arrays (a clinical scan has 10^8-10^9 voxels)."""
from __future__ import annotations

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

from dentdb.memory import release_freed_memory

__all__ = ["bincount", "bounding_box", "euclidean_distance", "h_maxima", "label", "min_or_max_filter_in_place",
           "slabs", "slabs_with_halo", "watershed"]

#: Voxels a slab of :func:`h_maxima` and :func:`_levels_by_rank` holds (8 MB per float64 temporary).
_SLAB_VOXELS = 1 << 20


def bincount(values: np.ndarray, minlength: int) -> np.ndarray:
    """``np.bincount(values.ravel(), minlength=minlength)[:minlength]`` slab by slab (:func:`slabs`).

    ``np.bincount`` first converts its input to int64: 8 bytes a voxel for a uint8 or int32
    volume, and ``ravel`` copies a view that is not contiguous (a crop, the inside of a padded
    array). Slabs keep both copies small; values at or above ``minlength`` are not counted.
    """
    values = np.asarray(values)
    counts = np.zeros(minlength, np.int64)
    for slab in slabs(values.shape):
        counts += np.bincount(values[slab].reshape(-1), minlength=minlength)[:minlength]
    return counts


def bounding_box(mask: np.ndarray, margin: int = 0) -> tuple[slice, ...] | None:
    """Slices of the smallest box holding every nonzero voxel of ``mask`` and ``margin`` voxels
    around it (within the array), or None when there is none.

    Read from the projections of the mask on its axes: ``np.nonzero`` would hold an int64 index
    per axis and nonzero voxel.
    """
    mask = np.asarray(mask, bool)
    if not mask.any():
        return None
    box = []
    for axis in range(mask.ndim):
        present = np.flatnonzero(mask.any(axis=tuple(a for a in range(mask.ndim) if a != axis)))
        box.append(slice(max(0, int(present[0]) - margin), min(mask.shape[axis], int(present[-1]) + 1 + margin)))
    return tuple(box)


def label(mask: np.ndarray, structure=None, compact: bool = False) -> tuple[np.ndarray, int]:
    """``scipy.ndimage.label(mask, structure)``, the same numbering, as uint16 when the pieces are sure
    to fit (half the bytes of scipy's int32 map), else int32.

    scipy gives a provisional label to each run of set voxels along the last axis at most; when
    those could pass the output type's range it labels again into an int32 copy beside the
    narrow map and compares the two (7 bytes a voxel at once). With no more runs than uint16
    holds there can be no more pieces, so the narrow map is asked for only then.

    Parameters
    ----------
    mask : ndarray
    structure : ndarray, optional
        Connectivity, as scipy's (default: face neighbours).
    compact : bool
        For a map kept a while: an int32 map of at most 65535 pieces is copied to uint16 slab by
        slab (6 bytes a voxel while copying, 2 after it).

    Returns
    -------
    labels : ndarray of uint16 or int32
    n : int
    """
    mask = np.asarray(mask, bool)
    runs = 0
    for slab in slabs(mask.shape):
        block = mask[slab]
        runs += int(np.count_nonzero(block[..., :1])) + int(np.count_nonzero(block[..., 1:] & ~block[..., :-1]))
    narrow = np.uint16
    pieces, n = ndimage.label(mask, structure=structure, output=narrow if runs <= np.iinfo(narrow).max else np.int32)
    if compact and pieces.dtype != narrow and n <= np.iinfo(narrow).max:
        wide, pieces = pieces, np.empty(pieces.shape, narrow)
        for slab in slabs(pieces.shape):
            pieces[slab] = wide[slab]
    return pieces, n


def min_or_max_filter_in_place(values: np.ndarray, size, minimum: bool = False) -> np.ndarray:
    """``scipy.ndimage.maximum_filter(values, size)`` (or ``minimum_filter``) written into ``values``,
    bit for bit, without the full-size copy scipy makes when the output is the input.

    A flat box filter is scipy's one-dimensional filter along each axis in turn, the second pass
    on already in place; only the first pass's output needs a new array, and that is the input.

    Parameters
    ----------
    values : ndarray
        Filtered in place.
    size : int or sequence of int
        Box width along each axis (1: that axis is left alone).
    minimum : bool
        The minimum filter (a grey erosion) instead of the maximum.

    Returns
    -------
    ndarray
        ``values``.
    """
    one_axis = ndimage.minimum_filter1d if minimum else ndimage.maximum_filter1d
    for axis, width in enumerate(np.broadcast_to(size, (values.ndim,))):
        if width > 1:
            one_axis(values, int(width), axis, output=values)
    return values


def slabs(shape: tuple[int, ...]):
    """Slices of the first axis of an array of ``shape``, each about ``_SLAB_VOXELS`` voxels (4 MB
    as float32): the unit in which volume-sized work is done a piece at a time."""
    step = max(1, _SLAB_VOXELS // max(1, int(np.prod(shape[1:]))))
    return [slice(start, min(shape[0], start + step)) for start in range(0, shape[0], step)]


def slabs_with_halo(shape: tuple[int, ...], halo: int, min_planes: int | None = None):
    """``(slab, reach, own)`` for slabs of the first axis of an array of ``shape``: ``reach`` the slab
    extended by ``halo`` planes on each side (within the array), ``own`` the slab's planes within
    ``reach``. A filter that reads at most ``halo`` planes along the first axis, run on
    ``array[reach]``, gives at ``[own]`` the values it gives the whole array there.

    The slabs are those of :func:`slabs`, but at least ``min_planes`` planes thick (default
    ``4 * halo``): the halo is filtered twice, once for each slab it borders, and thin slabs of a
    wide volume (4 planes of a 0.15 mm jaw) would filter each plane several times over. At 4
    halos a slab, the filter costs at most 50 % more than on the whole array; its temporaries
    stay a fixed share of the volume (the halo, in voxels, grows with the planes' size).
    """
    step = slabs(shape)[0].stop if shape[0] else 1
    step = max(step, 4 * halo if min_planes is None else min_planes, 1)
    for start in range(0, shape[0], step):
        slab = slice(start, min(shape[0], start + step))
        first = max(0, start - halo)
        yield slab, slice(first, min(shape[0], slab.stop + halo)), slice(start - first, slab.stop - first)


def euclidean_distance(mask: np.ndarray, sampling) -> np.ndarray:
    """Distance (in the units of ``sampling``) of every nonzero voxel of ``mask`` to the nearest zero
    voxel, 0 on the zero voxels: ``scipy.ndimage.distance_transform_edt(mask, sampling=sampling)``
    to float32 precision (within 1e-5 of it, relative), as float32, in a third of its memory.

    scipy's int32 feature transform alone is 12 bytes a voxel in 3-D, its float64 distances 8 more.
    ITK's exact Euclidean distance (SimpleITK ``SignedMaurerDistanceMap``, float32) holds the mask
    (1 byte a voxel), its own float32 copy and the float32 result. It measures the distance to the
    contour of the object it is given: given the zero voxels, to those with a nonzero voxel among
    their 26 neighbours, and the nearest zero voxel of a nonzero voxel is always one of those (a
    zero voxel whose neighbours are all zero has one a step nearer). The zero voxels' own
    (negative) distances are set to 0.

    Parameters
    ----------
    mask : ndarray of bool
        Nonzero voxels get their distance to the nearest zero voxel (there must be one).
    sampling : sequence of float
        Voxel size along each axis, in the order of the array's axes.

    Returns
    -------
    ndarray of float32
    """
    zeros = sitk.GetImageFromArray(np.logical_not(mask).view(np.uint8))
    zeros.SetSpacing([float(s) for s in np.asarray(sampling, float)[::-1]])  # ITK's axes: x first
    release_freed_memory()  # the caller's freed temporaries, before ITK's float32 images
    signed = sitk.SignedMaurerDistanceMap(zeros, insideIsPositive=False, squaredDistance=False,
                                          useImageSpacing=True, backgroundValue=0)
    del zeros
    distance = sitk.GetArrayFromImage(signed)
    del signed
    np.maximum(distance, 0, out=distance)
    return distance


def h_maxima(image: np.ndarray, h: float) -> np.ndarray:
    """``skimage.morphology.h_maxima(image, h)`` of a float32 or float64 image, bit for bit, in less
    memory.

    skimage's grayscale reconstruction sorts marker and mask stacked (argsort and rank order: about
    100 bytes a voxel at its peak). Reconstruction by dilation only takes maxima and minima of
    marker and mask values, so any correct algorithm gives the same values: here ITK's (SimpleITK,
    fully connected like skimage's 3x3x3 footprint, without its padded internal copies) floods from
    the marker with a queue, the marker and mask as ITK images of the image's dtype, its output and
    about 4 bytes a voxel. The marker (``image - h`` less skimage's rounding allowance for the
    dtype) and the residue test are skimage's own arithmetic, slab by slab. Once ITK has its copy
    of the image, the image is read from that copy: a caller that passes its only reference (a
    temporary) has its array freed meanwhile.

    Parameters
    ----------
    image : ndarray of float32 or float64
    h : float
        Minimal height of the maxima above their saddle (> 0).

    Returns
    -------
    ndarray of uint8
        1 on the maxima of height >= ``h`` and the global maxima, as skimage's.
    """
    if image.dtype not in (np.float32, np.float64):
        raise TypeError(f"h_maxima: float32 or float64 image expected, got {image.dtype}")
    maxima = np.zeros(image.shape, np.uint8)
    if h > np.ptp(image):
        return maxima
    release_freed_memory()  # the caller's freed temporaries (a distance map's ITK images), before three float32 images
    mask_image = sitk.GetImageFromArray(image)
    del image
    image = sitk.GetArrayViewFromImage(mask_image)
    allowance = 2 * np.finfo(image.dtype).resolution
    marker = np.empty_like(image)
    for slab in slabs(image.shape):
        marker[slab] = image[slab] - h - allowance * np.abs(image[slab])
    marker_image = sitk.GetImageFromArray(marker)
    del marker
    release_freed_memory()  # the marker's and the caller's freed temporaries, before ITK's peak
    reconstructed = sitk.ReconstructionByDilation(marker_image, mask_image, fullyConnected=True,
                                                  useInternalCopy=False)
    del marker_image
    reconstructed_values = sitk.GetArrayViewFromImage(reconstructed)
    for slab in slabs(image.shape):
        maxima[slab] = (image[slab] - reconstructed_values[slab]) >= h
    return maxima


#: Levels of the quantised image :func:`watershed` floods; the top one is the outside of the mask's.
_WATERSHED_TOP_LEVEL = np.iinfo(np.uint16).max


def _levels_by_rank(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``image`` as uint16 levels preserving its order over the mask: each distinct value in the
    mask its own level when there are at most ``_WATERSHED_TOP_LEVEL`` of them, else bins of about
    equal voxel counts (a bright outlier, metal, does not squeeze the tissue into a few levels);
    ``_WATERSHED_TOP_LEVEL`` outside the mask."""
    values = image[mask]
    values.sort()  # in place: the selection is a copy already
    rises = values[1:] != values[:-1]  # the distinct values are the first and those after a rise
    if np.count_nonzero(rises) < _WATERSHED_TOP_LEVEL:
        edges = values[1:][rises]
    else:
        edges = np.unique(values[(np.arange(1, _WATERSHED_TOP_LEVEL) * values.size) // _WATERSHED_TOP_LEVEL])
    del values, rises
    levels = np.full(image.shape, _WATERSHED_TOP_LEVEL, np.uint16)
    for slab in slabs(image.shape):
        inside = mask[slab]
        levels[slab][inside] = np.searchsorted(edges, image[slab][inside], side="right")
    return levels


def watershed(image: np.ndarray, markers: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Marker-controlled watershed of ``image`` from ``markers`` within ``mask`` (face neighbours),
    as ``skimage.segmentation.watershed(image, markers, mask=mask)`` floods, in far less memory.

    skimage floods a float64 copy of the image, padded: 16 bytes a voxel of the array (the mask
    may be a small part of it). Here ITK's flood (SimpleITK ``MorphologicalWatershedFromMarkers``,
    a queue per level) runs on the image as uint16 levels in the order of its values
    (:func:`_levels_by_rank`; ITK keeps a queue of about 0.5 kB per distinct value waiting, more
    than skimage's copies on a float image with millions of them): 2 bytes a voxel, its status 1,
    markers and output in the markers' dtype. The mask is emulated by the markers: the outside is
    a marker of its own at the top level, so it floods only once every level inside has, and then
    only into the pieces of the mask no marker reaches, which are reset to 0 as skimage leaves them.
    Both floods label a voxel when they reach it, lowest level first and in order of arrival at one
    level; they differ in when a voxel lower than the one that reached it floods on (skimage: at
    once; ITK: after the others waiting at that level) and so, rarely, in which of two labels
    meeting there wins, as they do where rank bins merge values.

    Parameters
    ----------
    image : ndarray
        Elevation.
    markers : ndarray of unsigned int
        Labels to flood from (below the dtype's maximum), 0 elsewhere; those outside the mask are
        dropped, as skimage drops them.
    mask : ndarray of bool
        The voxels to label.

    Returns
    -------
    ndarray, dtype of ``markers``
        0 outside the mask and where no marker's flood reaches.
    """
    mask = np.asarray(mask, bool)
    outside_label = np.iinfo(markers.dtype).max
    if markers.max(initial=0) == outside_label:
        raise ValueError(f"watershed: marker label {outside_label} is taken by the outside of the mask")
    levels = _levels_by_rank(image, mask)
    del image  # a caller that passes its only references has the arrays freed as they are used
    levels = sitk.GetImageFromArray(levels)  # ITK's copy, the image gone (as the levels after it)
    seeds = sitk.GetImageFromArray(np.where(mask, markers, outside_label).astype(markers.dtype, copy=False))
    del mask, markers
    release_freed_memory()  # the caller's and the levels' freed temporaries, before the flood's peak
    flooded = sitk.MorphologicalWatershedFromMarkers(levels, seeds, markWatershedLine=False, fullyConnected=False)
    del levels, seeds
    flood = sitk.GetArrayFromImage(flooded)
    del flooded
    release_freed_memory()  # ITK's queues: many small blocks
    flood[flood == outside_label] = 0
    return flood
