"""dentdb.arrays.watershed, ITK's flood of the image as uint16 levels by rank with the mask as a
marker of its own, labels as skimage's watershed does (the dentine/cortical-bone split and tooth
separation depend on it); dentdb.arrays.bounding_box and the in-place box filter."""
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
@pytest.mark.parametrize("configuration", ["blobs", "touching", "sparse", "outside_mask", "everything"])
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("confined", [False, True])
def test_watershed_is_skimages(shape, configuration, seed, confined):
    rng = np.random.default_rng([seed, len(shape)])
    image = _distinct_values(rng, shape)
    mask = _blobs(rng, shape, 0.45)
    if confined:  # the mask in a box off the array's centre
        inside = np.zeros(shape, bool)
        inside[tuple(slice(2, int(0.7 * n)) for n in shape)] = True
        mask &= inside
    markers = _markers(rng, shape, mask, configuration)
    expected = skimage_watershed(image, markers, mask=mask)
    found = arrays.watershed(image, markers, mask)
    assert found.dtype == markers.dtype
    assert np.array_equal(found, expected)


def test_watershed_leaves_pieces_without_a_marker_unlabelled():
    """The outside's own marker floods the mask's pieces no marker reaches (it floods last) and
    they end up 0, as skimage leaves them; a uint16 label map keeps its dtype."""
    image = np.linspace(0.0, 1.0, 12 * 14 * 16, dtype=np.float32).reshape(12, 14, 16)
    mask = np.zeros(image.shape, bool)
    mask[1:6, 1:13, 1:15] = True
    mask[7:11, 1:13, 1:15] = True  # a second piece, no marker in it
    markers = np.zeros(image.shape, np.uint16)
    markers[2, 2, 2], markers[4, 10, 12] = 1, 300
    found = arrays.watershed(image, markers, mask)
    assert found.dtype == np.uint16
    assert np.array_equal(found, skimage_watershed(image, markers, mask=mask))
    assert set(np.unique(found[1:6, 1:13, 1:15])) == {1, 300} and not found[6:].any()


def test_watershed_levels_keep_the_order_in_bins_of_equal_counts():
    """More distinct values than uint16 levels: bins of about equal voxel counts, in the values'
    order, whatever the outliers; few distinct values: each its own level."""
    rng = np.random.default_rng(7)
    image = rng.normal(size=(100, 100, 40)).astype(np.float32)
    mask = rng.random(image.shape) < 0.9
    image[0, 0, 0], mask[0, 0, 0] = 1e9, True  # metal: one bright voxel must not squeeze the rest
    levels = arrays._levels_by_rank(image, mask)
    assert np.all(levels[~mask] == arrays._WATERSHED_TOP_LEVEL)
    order = np.argsort(image[mask], kind="stable")
    assert np.all(np.diff(levels[mask][order].astype(int)) >= 0)
    counts = np.bincount(levels[mask])
    # (a few float32 draws coincide: equal values share a level)
    assert counts.size > 0.99 * arrays._WATERSHED_TOP_LEVEL and counts.max() <= 2 * mask.sum() / counts.size
    few = np.round(image, 1)
    few_levels = arrays._levels_by_rank(few, mask)[mask]
    assert np.array_equal(np.unique(few_levels), np.arange(np.unique(few[mask]).size))


def test_watershed_refuses_the_outsides_label():
    markers = np.zeros((4, 5, 6), np.uint8)
    markers[1, 1, 1] = 255
    with pytest.raises(ValueError, match="255"):
        arrays.watershed(np.zeros(markers.shape, np.float32), markers, np.ones(markers.shape, bool))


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


@pytest.mark.parametrize("size", [3, (5, 1, 3), (2, 4, 7)])
@pytest.mark.parametrize("minimum", [False, True])
def test_min_or_max_filter_in_place_is_scipys(size, minimum):
    values = np.random.default_rng(4).normal(size=(17, 20, 23)).astype(np.float32)
    expected = (ndimage.minimum_filter if minimum else ndimage.maximum_filter)(values, size=size)
    found = arrays.min_or_max_filter_in_place(values, size, minimum)
    assert found is values
    assert np.array_equal(found, expected)


@pytest.mark.parametrize("halo, min_planes", [(0, None), (1, None), (3, None), (2, 30), (5, 1)])
def test_slabs_with_halo_tile_the_array_and_filters_give_the_whole_arrays_values(monkeypatch, halo, min_planes):
    """Slabs cover the first axis once, in order, at least ``min_planes`` (default 4 halos) thick
    but the last; a Gaussian reaching ``halo`` planes gives on each slab's own planes the whole
    array's values, bit for bit."""
    monkeypatch.setattr(arrays, "_SLAB_VOXELS", 2 * 12 * 11)  # 2 planes a slab by voxel count
    values = np.random.default_rng(4).random((97, 12, 11)).astype(np.float32)
    whole = ndimage.gaussian_filter(values, 1.0, truncate=halo or 0.1)  # radius int(truncate + 0.5)
    pieces = list(arrays.slabs_with_halo(values.shape, halo, min_planes))
    starts = [slab.start for slab, _, _ in pieces]
    assert starts[0] == 0 and [s.stop for s, _, _ in pieces][:-1] == starts[1:] and pieces[-1][0].stop == 97
    thickness = max(2, 4 * halo if min_planes is None else min_planes)
    assert all(s.stop - s.start == thickness for s, _, _ in pieces[:-1])
    for slab, reach, own in pieces:
        assert reach.start == max(0, slab.start - halo) and reach.stop == min(97, slab.stop + halo)
        part = ndimage.gaussian_filter(values[reach], 1.0, truncate=halo or 0.1)[own]
        np.testing.assert_array_equal(part, whole[slab])
