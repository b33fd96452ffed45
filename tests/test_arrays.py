"""dentdb.arrays.watershed, which hands skimage only the markers that can flood anything, labels
every voxel as skimage's watershed does (the dentine/cortical-bone split depends on it)."""
import numpy as np
import pytest
from scipy import ndimage
from skimage.segmentation import watershed as skimage_watershed

from dentdb import arrays


def _distinct_values(rng, shape):
    """An elevation without ties: a shuffled ramp (skimage breaks ties between markers by heap
    layout, which fewer markers change)."""
    return rng.permutation(np.prod(shape)).reshape(shape).astype(np.float32) / np.prod(shape)


def _blobs(rng, shape, level):
    return ndimage.gaussian_filter(rng.random(shape), 2.0) > level


def _markers(rng, shape, mask, configuration):
    markers = np.zeros(shape, np.uint8)
    if configuration == "blobs":  # big marker regions, most of their voxels enclosed
        markers[_blobs(rng, shape, 0.51)] = 1
        markers[_blobs(rng, shape, 0.51) & (markers == 0)] = 2
    elif configuration == "touching":  # two labels meeting face to face, no gap between them
        markers[_blobs(rng, shape, 0.5)] = 1
        markers[(markers == 0) & _blobs(rng, shape, 0.48)] = 2
    elif configuration == "sparse":  # single voxels: none enclosed
        flat = markers.reshape(-1)
        flat[rng.choice(flat.size, 12, replace=False)] = rng.integers(1, 4, 12)
    elif configuration == "outside_mask":  # markers reaching out of the mask, which skimage drops
        markers[_blobs(rng, shape, 0.52)] = 3
        markers[~mask & (rng.random(shape) < 0.3)] = 1
    elif configuration == "everything":  # the whole mask a marker: nothing to flood
        markers[mask] = 2
    return markers


@pytest.mark.parametrize("shape", [(18, 21, 23), (40, 37)])
@pytest.mark.parametrize("connectivity", [1, 2])
@pytest.mark.parametrize("configuration", ["blobs", "touching", "sparse", "outside_mask", "everything"])
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("confined", [False, True])
def test_watershed_is_skimages(shape, connectivity, configuration, seed, confined):
    rng = np.random.default_rng([seed, len(shape), connectivity])
    image = _distinct_values(rng, shape)
    mask = _blobs(rng, shape, 0.45)
    if confined:  # the mask in a box off the array's centre
        inside = np.zeros(shape, bool)
        inside[tuple(slice(2, int(0.7 * n)) for n in shape)] = True
        mask &= inside
    markers = _markers(rng, shape, mask, configuration)
    expected = skimage_watershed(image, markers, connectivity, mask=mask)
    found = arrays.watershed(image.copy(), markers, mask, connectivity)
    assert found.dtype == markers.dtype
    assert np.array_equal(found, expected)


def test_watershed_leaves_enclosed_markers_off_the_heap(monkeypatch):
    """The trimming is exercised: skimage is handed exactly the markers that have an unmarked
    neighbour in the mask, here fewer than half of them, and a mask without the others (else it
    would flood them, pushing them on its heap after all)."""
    rng = np.random.default_rng(5)
    shape = (18, 21, 23)
    image = _distinct_values(rng, shape)
    mask = _blobs(rng, shape, 0.45)
    markers = _markers(rng, shape, mask, "blobs")
    handed = {}

    def recording_watershed(image, markers, connectivity, mask):
        handed["markers"], handed["mask"] = markers.copy(), mask.copy()
        return skimage_watershed(image, markers, connectivity, mask=mask)

    monkeypatch.setattr(arrays, "skimage_watershed", recording_watershed)
    arrays.watershed(image, markers, mask)
    seeds = (markers != 0) & mask
    flooding = seeds & ndimage.binary_dilation(mask & ~seeds)
    assert np.array_equal(handed["markers"] != 0, flooding)
    assert np.array_equal(handed["mask"], mask & ~(seeds & ~flooding))
    assert flooding.sum() < seeds.sum() / 2


def test_bounding_box_is_the_nonzero_extent():
    rng = np.random.default_rng(3)
    mask = np.zeros((30, 20, 25), bool)
    mask[tuple(rng.integers(4, 16, (3, 40)))] = True
    index = np.nonzero(mask)
    for margin in (0, 1, 5):
        expected = tuple(slice(max(0, int(i.min()) - margin), min(n, int(i.max()) + 1 + margin))
                         for i, n in zip(index, mask.shape))
        assert arrays.bounding_box(mask, margin) == expected
    assert arrays.bounding_box(np.zeros((4, 5), bool)) is None
