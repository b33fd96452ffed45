"""Memory-lean helpers for volume-sized arrays (a clinical scan has 10^8-10^9 voxels)."""
from __future__ import annotations

import numpy as np
import SimpleITK as sitk
from scipy import ndimage
from skimage.segmentation import watershed as skimage_watershed

__all__ = ["bincount", "bounding_box", "euclidean_distance", "h_maxima", "watershed"]

#: Voxels a slab of :func:`euclidean_distance` and :func:`h_maxima` holds (8 MB per float64 temporary).
_SLAB_VOXELS = 1 << 20


def bincount(values: np.ndarray, minlength: int, chunk: int = 1 << 22) -> np.ndarray:
    """``np.bincount(values.ravel(), minlength=minlength)[:minlength]`` in chunks.

    ``np.bincount`` first converts its input to int64: 8 bytes a voxel for a uint8 or int32
    volume. Chunks keep that copy small; values at or above ``minlength`` are not counted.
    """
    flat = values.reshape(-1)
    counts = np.zeros(minlength, np.int64)
    for start in range(0, flat.size, chunk):
        part = np.bincount(flat[start : start + chunk], minlength=minlength)
        counts += part[:minlength]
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


def _slabs(shape: tuple[int, ...]):
    """Slices of the first axis, each about ``_SLAB_VOXELS`` voxels."""
    step = max(1, _SLAB_VOXELS // max(1, int(np.prod(shape[1:]))))
    return [slice(start, start + step) for start in range(0, shape[0], step)]


def euclidean_distance(mask: np.ndarray, sampling) -> np.ndarray:
    """``scipy.ndimage.distance_transform_edt(mask, sampling=sampling)``, bit for bit, in less memory.

    scipy turns its int32 feature transform (12 bytes a voxel in 3-D) into distances with three
    more full-size arrays (the offsets, as int32 and as float64: 49 bytes a voxel at its peak).
    Here the same arithmetic (offset times spacing, squared, summed over the axes in order, square
    root) runs slab by slab: the feature transform, the float64 result and one slab's temporaries.

    Parameters
    ----------
    mask : ndarray of bool
        Nonzero voxels get their distance to the nearest zero voxel.
    sampling : sequence of float
        Voxel size along each axis, in the order of the array's axes.

    Returns
    -------
    ndarray of float64
    """
    sampling = np.asarray(sampling, dtype=np.float64)
    nearest = ndimage.distance_transform_edt(mask, sampling=sampling, return_distances=False,
                                             return_indices=True)
    distance = np.empty(mask.shape, np.float64)
    for slab in _slabs(mask.shape):
        squared = None
        for axis in range(mask.ndim):
            position = np.arange(mask.shape[axis], dtype=np.int32)[slab if axis == 0 else slice(None)]
            position = position.reshape((-1,) + (1,) * (mask.ndim - 1 - axis))
            offset = (nearest[axis, slab] - position).astype(np.float64)
            offset *= sampling[axis]
            offset *= offset
            squared = offset if squared is None else np.add(squared, offset, out=squared)
        np.sqrt(squared, out=distance[slab])
    return distance


def h_maxima(image: np.ndarray, h: float) -> np.ndarray:
    """``skimage.morphology.h_maxima(image, h)`` of a float64 image, bit for bit, in less memory.

    skimage's grayscale reconstruction sorts marker and mask stacked (argsort and rank order: about
    100 bytes a voxel at its peak). Reconstruction by dilation only takes maxima and minima of
    marker and mask values, so any correct algorithm gives the same values: here ITK's (SimpleITK,
    fully connected like skimage's 3x3x3 footprint, without its padded internal copies) floods from
    the marker with a queue, the marker and mask as ITK images, its output and about 4 bytes a voxel.
    The marker (``image - h`` less skimage's rounding allowance) and the residue test are skimage's
    own arithmetic, slab by slab. Once ITK has its copy of the image, the image is read from that
    copy: a caller that passes its only reference (a temporary) has its array freed meanwhile.

    Parameters
    ----------
    image : ndarray of float64
    h : float
        Minimal height of the maxima above their saddle (> 0).

    Returns
    -------
    ndarray of uint8
        1 on the maxima of height >= ``h`` and the global maxima, as skimage's.
    """
    if image.dtype != np.float64:
        raise TypeError(f"h_maxima: float64 image expected, got {image.dtype}")
    maxima = np.zeros(image.shape, np.uint8)
    if h > np.ptp(image):
        return maxima
    mask_image = sitk.GetImageFromArray(image)
    del image
    image = sitk.GetArrayViewFromImage(mask_image)
    allowance = 2 * np.finfo(image.dtype).resolution
    marker = np.empty_like(image)
    for slab in _slabs(image.shape):
        marker[slab] = image[slab] - h - allowance * np.abs(image[slab])
    marker_image = sitk.GetImageFromArray(marker)
    del marker
    reconstructed = sitk.ReconstructionByDilation(marker_image, mask_image, fullyConnected=True,
                                                  useInternalCopy=False)
    del marker_image
    reconstructed_values = sitk.GetArrayViewFromImage(reconstructed)
    for slab in _slabs(image.shape):
        maxima[slab] = (image[slab] - reconstructed_values[slab]) >= h
    return maxima


def watershed(image: np.ndarray, markers: np.ndarray, mask: np.ndarray, connectivity: int = 1) -> np.ndarray:
    """``skimage.segmentation.watershed(image, markers, connectivity, mask=mask)``, same labels, in
    less memory: only the markers that can flood anything are put on skimage's heap.

    skimage pushes every marker voxel on its heap (with its flat int64 index: about 50 bytes a
    marker) although a marker whose neighbours (in ``connectivity``, inside the mask) are all
    markers labels nothing when popped. Such enclosed markers are left out of the markers and of
    the mask and get their labels back afterwards. Why the flood is unchanged: every neighbour of
    an enclosed marker is a marker, which skips it whether it is labelled or outside the mask, and
    popping it pushes nothing and draws no age; so every other voxel is labelled by the same
    sequence of pops. One caveat: markers all enter the heap at age 0, and skimage pops markers of
    equal image value in the order of its heap's layout, which fewer markers change. Where the
    remaining markers' values are distinct the labels are skimage's bit for bit. A caller that
    passes its only references to the arrays lets their copies replace them.

    Parameters
    ----------
    image : ndarray
        Elevation (skimage converts it to float64).
    markers : ndarray of int
        Labels to flood from, 0 elsewhere; the result has their dtype (skimage >= 0.21), so uint8
        markers give a uint8 result.
    mask : ndarray of bool
        The voxels to label.
    connectivity : int
        As skimage's (1: face neighbours).

    Returns
    -------
    ndarray, dtype of ``markers``
        0 outside the mask (and where no marker's flood reaches).
    """
    mask = np.asarray(mask, bool)
    seeds = markers * mask  # skimage drops the markers outside the mask too
    del markers
    open_voxels = mask & (seeds == 0)
    footprint = ndimage.generate_binary_structure(mask.ndim, connectivity)
    enclosed = (seeds != 0) & ~ndimage.binary_dilation(open_voxels, footprint)
    del open_voxels
    enclosed_labels = seeds[enclosed]
    seeds[enclosed] = 0
    flood_mask = mask & ~enclosed
    del mask
    enclosed_bits = np.packbits(enclosed)  # an eighth of the mask through skimage's peak
    del enclosed
    # handed over with no other reference: skimage's float64, masked and int8 copies then replace
    # the image, the markers and the mask instead of adding to them
    handed_over = [flood_mask, seeds, image]
    del flood_mask, seeds, image
    flood = skimage_watershed(handed_over.pop(), handed_over.pop(), connectivity, mask=handed_over.pop())
    flood[np.unpackbits(enclosed_bits, count=flood.size).reshape(flood.shape).view(bool)] = enclosed_labels
    return flood
