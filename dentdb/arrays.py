"""Memory-lean helpers for volume-sized arrays (a clinical scan has 10^8-10^9 voxels)."""
from __future__ import annotations

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

__all__ = ["bincount", "euclidean_distance", "h_maxima"]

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
