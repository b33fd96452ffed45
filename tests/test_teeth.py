"""Tooth separation (dentdb.teeth) on a segmented jaw whose neighbouring crowns touch."""
import numpy as np

from dentdb.phantom import make_specimen, random_acquisition
from dentdb.segment import segment_volume
from dentdb.teeth import split_teeth


def test_touching_crowns_of_a_jaw_are_one_tooth_each():
    """Once two molars of this jaw were one tooth: the thin enamel where neighbouring crowns touch
    blurs into dentine, so their dentine cores fused and the whole tooth's distance map had too
    shallow a neck between them. Seed 962008 of the population bench's spent base 960000 (a
    composite filling, 0.39 mm voxels), examined when this was fixed."""
    seed = 962008
    options = random_acquisition(np.random.default_rng(seed), "jaw", (0.2, 0.4))
    sp = make_specimen("jaw", seed=seed, **options)
    seg = segment_volume(sp.volume)
    instances, teeth, _ = split_teeth(seg.labels, sp.volume)
    assert len(teeth) == len(sp.teeth) == 14
    found = set()
    for tooth in teeth:
        truth = sp.instances[instances == tooth["index"]]
        ids, counts = np.unique(truth[truth > 0], return_counts=True)
        assert counts.max() >= 0.9 * counts.sum(), (tooth["index"], dict(zip(ids, counts)))  # one tooth, not two
        found.add(int(ids[np.argmax(counts)]))
    assert found == {t.index for t in sp.teeth}


def test_an_instance_with_two_pulp_chambers_is_split_at_them():
    """Thin incisors whose crowns touch can fuse into one crown with a single distance maximum
    (bench jaws 972001 and 972017 came out one tooth short so). Each tooth has one pulp chamber:
    given the two incisors as one instance, the chamber pass splits it into the two teeth; given
    them apart, it changes nothing."""
    from dentdb.teeth import _split_at_chambers

    sp = make_specimen("bone_block", tooth_types=("mandibular_incisor", "mandibular_incisor"), seed=22,
                       spacing=(0.4, 0.4, 0.4), contact=True)
    spacing_kji = np.asarray(sp.volume.spacing[::-1])
    merged = (sp.instances > 0).astype(np.uint16)
    next_id, added = _split_at_chambers(merged, 2, sp.labels, spacing_kji, sp.volume.voxel_volume, 5.0)
    assert (next_id, added) == (3, 1)
    for part in (1, 2):
        truth = sp.instances[merged == part]
        ids, counts = np.unique(truth, return_counts=True)
        assert counts.max() >= 0.95 * counts.sum(), (part, dict(zip(ids, counts)))  # one incisor each
    assert set(np.unique(sp.instances[merged == 1])) != set(np.unique(sp.instances[merged == 2]))
    apart = sp.instances.astype(np.uint16)
    assert _split_at_chambers(apart, int(apart.max()) + 1, sp.labels, spacing_kji, sp.volume.voxel_volume,
                              5.0) == (int(sp.instances.max()) + 1, 0)
    np.testing.assert_array_equal(apart, sp.instances)
