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
