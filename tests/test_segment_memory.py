"""Segmentation and tooth separation in bounded memory give the labels of the whole-volume steps:
the volume read in its own type (an int16 scan is not copied as float32), work done slab by slab
(any slab size gives the same labels) and the compact helpers of dentdb.arrays."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from dentdb import arrays
from dentdb.phantom.specimen import make_specimen
from dentdb.segment import _coarse, _gaussian_at, segment_volume
from dentdb.teeth import split_teeth
from dentdb.volume import Volume


def _integer_jaw() -> Volume:
    """A small phantom jaw with metal, its gray values rounded to integers (as a scan stores them)."""
    sp = make_specimen("jaw", seed=3, spacing=(0.6, 0.6, 0.6), metal="amalgam")
    return Volume(np.round(sp.volume.array).astype(np.float32), sp.volume.spacing, sp.volume.origin,
                  sp.volume.direction, header=dict(sp.volume.header))


def _analysed(volume: Volume):
    seg = segment_volume(volume)
    instances, teeth, _ = split_teeth(seg.labels, volume, {})
    return seg, instances, len(teeth)


@pytest.fixture(scope="module")
def jaw_float32():
    volume = _integer_jaw()
    return volume, _analysed(volume)


def test_an_int16_volume_is_segmented_as_its_float32_values(jaw_float32):
    volume, (seg, instances, n_teeth) = jaw_float32
    assert n_teeth > 4 and seg.params["diagnostics"]["metal_found"]
    as_int16 = Volume(volume.array.astype(np.int16), volume.spacing, volume.origin, volume.direction,
                      header=dict(volume.header))
    seg16, instances16, _ = _analysed(as_int16)
    assert np.array_equal(seg16.labels, seg.labels)
    assert np.array_equal(instances16, instances)
    np.testing.assert_array_equal(seg16.means, seg.means)
    assert seg16.params["specimen_kind_inferred"] == seg.params["specimen_kind_inferred"]


def test_the_slab_size_does_not_change_the_labels(jaw_float32, monkeypatch):
    volume, (seg, instances, _) = jaw_float32
    # slabs of a few planes: every slab-wise step (bins, block means, smoothing at the rim, the
    # pulp model's blur and ridge filter, labelling, counts) meets many slab borders
    monkeypatch.setattr(arrays, "_SLAB_VOXELS", 3 * volume.shape[1] * volume.shape[2])
    seg_slabs, instances_slabs, _ = _analysed(volume)
    assert np.array_equal(seg_slabs.labels, seg.labels)
    assert np.array_equal(instances_slabs, instances)


@pytest.mark.parametrize("sigma, order", [(0.7, 0), ((1.3, 0.6, 0.9), 0), ((1.3, 0.6, 0.9), (1, 0, 0)),
                                          ((0.8, 1.1, 0.5), (0, 0, 1))])
@pytest.mark.parametrize("dtype", [np.float32, np.int16])
def test_gaussian_at_a_mask_is_scipys_filter_bit_for_bit(sigma, order, dtype, monkeypatch):
    rng = np.random.default_rng(5)
    y = (rng.normal(0, 400, (23, 17, 19))).astype(dtype)
    mask = rng.random(y.shape) < 0.3
    expected = ndimage.gaussian_filter(y.astype(np.float32), sigma, order=order)[mask]
    for plane_count in (1, 2, 5, 100):
        monkeypatch.setattr(arrays, "_SLAB_VOXELS", plane_count * 17 * 19)
        found = _gaussian_at(y, mask, sigma, order)
        assert found.dtype == np.float32 and np.array_equal(found, expected)


def test_block_means_of_slabs_are_those_of_the_whole_volume(monkeypatch):
    rng = np.random.default_rng(2)
    values = (rng.normal(100, 300, (41, 37, 30)) * 1.37).astype(np.float32)  # not integers
    volume = Volume(values, (0.2, 0.25, 0.16))
    step = (3, 2, 2)  # k, j, i: 0.5 mm blocks
    cut = values[:39, :36, :30].reshape(13, 3, 18, 2, 15, 2)
    monkeypatch.setattr(arrays, "_SLAB_VOXELS", 2 * 37 * 30)
    coarse, spacing = _coarse(volume)
    assert coarse.shape == (13, 18, 15) and np.allclose(spacing, np.array([0.16, 0.25, 0.2]) * step)
    assert np.array_equal(coarse, cut.mean(axis=(1, 3, 5)))


def test_label_is_scipys_numbering_in_the_smallest_type_it_can_make():
    rng = np.random.default_rng(4)
    few = ndimage.gaussian_filter(rng.random((20, 30, 40)), 1.5) > 0.55
    specks = np.zeros((2, 600, 600), bool)
    specks[0, ::2, ::2] = True  # 90000 runs, 90000 pieces
    rows = np.zeros((300, 500, 4), bool)
    rows[:, :, 0] = True  # 75000 runs in 150 pieces (a line along j at every odd k)
    rows[::2, :, 0] = False
    for mask, compact, dtype in ((few, False, np.uint16), (specks, True, np.int32), (rows, False, np.int32),
                                 (rows, True, np.uint16)):
        found, n = arrays.label(mask, compact=compact)
        expected, n_expected = ndimage.label(mask)
        assert found.dtype == dtype and n == n_expected
        np.testing.assert_array_equal(found, expected)


def test_bincount_of_a_view_is_numpys():
    rng = np.random.default_rng(6)
    padded = rng.integers(0, 9, (12, 13, 14)).astype(np.uint16)
    inner = padded[1:-1, 2:-1, 1:-2]  # not contiguous
    np.testing.assert_array_equal(arrays.bincount(inner, 7), np.bincount(inner.ravel(), minlength=9)[:7])
