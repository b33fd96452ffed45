"""The memory-lean distance map and h-maxima of dentdb.arrays give scipy's (to float32 precision) and
skimage's (bit for bit) results: tooth separation's instance maps depend on them."""
import numpy as np
import pytest
import SimpleITK as sitk
from scipy import ndimage
from skimage.morphology import h_maxima as skimage_h_maxima

from dentdb import arrays


@pytest.fixture
def blobs(monkeypatch):
    """An anisotropic mask of touching blobs, and slabs small enough that it takes several."""
    monkeypatch.setattr(arrays, "_SLAB_VOXELS", 3000)
    rng = np.random.default_rng(1)
    return ndimage.gaussian_filter(rng.random((31, 42, 53)), 2.5) > 0.5


@pytest.mark.parametrize("spacing", [(0.3, 0.25, 0.2), (1.0, 1.0, 1.0)])
def test_euclidean_distance_is_scipys(blobs, spacing):
    expected = ndimage.distance_transform_edt(blobs, sampling=spacing)
    found = arrays.euclidean_distance(blobs, spacing)
    assert found.dtype == np.float32
    assert np.all(found[~blobs] == 0)
    np.testing.assert_allclose(found, expected, rtol=1e-5, atol=0)


@pytest.mark.parametrize("h", [0.05, 0.2, 0.6, 100.0])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_h_maxima_is_skimages(blobs, h, dtype):
    distance = ndimage.gaussian_filter(ndimage.distance_transform_edt(blobs, sampling=(0.3, 0.25, 0.2)), 1.0)
    distance = (distance * blobs).astype(dtype)
    expected = skimage_h_maxima(distance, h)
    assert np.array_equal(arrays.h_maxima(distance, h), expected)
    assert expected.any() == (h < 100)


def test_h_maxima_keeps_skimages_ties_and_no_thread_dependence(blobs):
    # rounded distances: plateaus and equal neighbours, where skimage's rounding allowance decides
    distance = np.round(ndimage.distance_transform_edt(blobs, sampling=(0.3, 0.25, 0.2)), 1)
    expected = skimage_h_maxima(distance, 0.3)
    threads = sitk.ProcessObject.GetGlobalDefaultNumberOfThreads()
    try:
        for n in (1, 2):
            sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(n)
            assert np.array_equal(arrays.h_maxima(distance, 0.3), expected)
    finally:
        sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(threads)


def test_h_maxima_wants_a_float_image():
    with pytest.raises(TypeError, match="float32 or float64"):
        arrays.h_maxima(np.zeros((3, 3, 3), np.int16), 1.0)
