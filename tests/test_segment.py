"""Segmentation and tooth separation against the phantom's exact ground truth."""
from __future__ import annotations

import numpy as np
import pytest

from dentdb import labels as L
from dentdb.segment import (
    DEFAULT_PARAMS,
    _boundary_by_mixing,
    _select_mixture,
    dice,
    fit_histogram_mixture,
    segment_volume,
)
from dentdb.teeth import split_teeth
from dentdb.volume import Volume

from support import segmented, specimen

GROUPS = {"enamel": (L.ENAMEL,), "dentine": (L.DENTINE,), "pulp": (L.PULP,), "bone": L.BONE_CLASSES,
          "base": (L.BASE,), "metal": (L.METAL,)}


def scores(labels, truth) -> dict:
    return {name: dice(np.isin(labels, codes), np.isin(truth, codes))
            for name, codes in GROUPS.items() if np.isin(truth, codes).any()}


def test_histogram_em_recovers_a_known_mixture():
    rng = np.random.default_rng(1)
    means, sigmas = [-1000.0, -100.0, 1600.0, 2800.0], [60.0, 50.0, 70.0, 65.0]
    weights = [0.7, 0.2, 0.07, 0.03]
    x = np.concatenate([rng.normal(m, s, int(w * 400_000)) for m, s, w in zip(means, sigmas, weights)])
    counts, edges = np.histogram(x, bins=2048)
    fit = fit_histogram_mixture(0.5 * (edges[1:] + edges[:-1]), counts, 4)
    assert fit["converged"]
    np.testing.assert_allclose(fit["means"], means, atol=4.0)
    np.testing.assert_allclose(np.sqrt(fit["variances"]), sigmas, rtol=0.04)
    np.testing.assert_allclose(fit["weights"], weights, atol=0.005)
    assert fit["pv_fraction"] < 0.005  # no mixels in this sample
    # BIC picks the four classes when nothing says how many there are (no kind: noise is no specimen)
    seg = segment_volume(Volume(rng.permutation(x)[: 64 ** 3].reshape(64, 64, 64).astype(np.float32),
                                (0.2, 0.2, 0.2)), {"regularization": "none", "metal": False,
                                                   "specimen_kind": None})
    assert len(seg.params["class_names"]) == 4
    bic = seg.params["diagnostics"]["bic"]
    assert seg.params["diagnostics"]["bic_chosen"] == 4 and bic[4] < bic[3] and bic[4] < bic[2]


@pytest.mark.parametrize("seed", [0, 2])
def test_dice_on_default_specimens(seed):
    sp = specimen(seed=seed)
    seg = segmented(seed=seed)
    got = scores(seg.labels, sp.labels)
    # measured: enamel 0.987 / 0.985, dentine 0.987 / 0.986, pulp 0.964 / 0.966, wax 0.995 / 0.994
    # (pulp: canals 1-2 voxels wide under the 0.4 mm PSF, placed by the blurred-image model;
    # the plain mid-contrast threshold gave 0.889 / 0.940)
    assert got["enamel"] >= 0.98, got
    assert got["dentine"] >= 0.98, got
    assert got["pulp"] >= 0.95, got
    # the edge spread measured on the scan: PSF sigma 0.4 / 2.355 = 0.170 mm plus partial volume
    assert 0.165 <= seg.params["diagnostics"]["psf_sigma_mm_used"] <= 0.19
    assert got["base"] >= 0.99, got
    diag = seg.params["diagnostics"]
    assert not diag["metal_found"] and max(diag["metal_gap"]) < 0.5 and max(diag["metal_outlier"]) < 1.0
    assert seg.converged and list(seg.class_codes) == [L.BACKGROUND, L.BASE, L.DENTINE, L.ENAMEL]
    # class means are fitted per scan: they land on the specimen's drawn intensities
    for name in ("background", "base", "dentine", "enamel"):
        k = seg.params["class_names"].index(name)
        assert abs(seg.means[k] - sp.intensities[name]) < 0.1 * abs(sp.intensities[name]) + 60, name


def test_labels_do_not_depend_on_the_scanner_calibration():
    sp = specimen(seed=0)
    ref = segmented(seed=0).labels
    # another scanner's gray scale, and no specimen kind: BIC picks the classes, order names them
    other = segment_volume(sp.volume.with_array(0.55 * sp.volume.array + 2300.0))
    assert other.params["class_names"] == ["background", "base", "dentine", "enamel"]
    assert np.mean(ref == other.labels) > 0.999


def crop_to_teeth(sp, margin: int = 8):
    """The specimen's volume and truth labels cut to the teeth plus ``margin`` voxels."""
    idx = np.nonzero(sp.instances)
    box = tuple(slice(max(0, int(a.min()) - margin), int(a.max()) + margin + 1) for a in idx)
    start = np.array([b.start for b in box], float)
    vol = sp.volume
    cut = Volume(np.ascontiguousarray(vol.array[box]), vol.spacing, vol.index_to_lps(start[::-1]),
                 vol.direction)
    return cut, sp.labels[box]


def test_boundary_rule_keeps_a_tissue_where_three_meet_and_removes_a_skin():
    # classes 0 air, 1 dentine, 2 enamel (means 0, 1000, 2000); left half: a dentine block under
    # air with enamel beside it (where the enamel ends at the air, as at the neck of a tooth);
    # right half: enamel under air with a one-voxel "dentine" skin between them (a blurred edge)
    means = np.array([0.0, 1000.0, 2000.0], np.float32)
    cls = np.zeros((16, 16, 16), np.uint8)
    cls[:8, :, :4] = 1
    cls[:8, :, 4:8] = 2
    cls[:7, :, 10:] = 2
    cls[7, :, 10:] = 1
    y = means[cls]
    y[7, :, 10:] = 1100.0  # the skin's gray value: past the air-enamel mid-point
    junction = np.zeros(cls.shape, bool)
    junction[7, :, 3] = True  # dentine touching both the air above and the enamel beside it
    _boundary_by_mixing(cls, y, means, passes=2)
    # a mix of air and enamel would take enamel (1000 >= their mid-point): it is dentine
    assert (cls[junction] == 1).all()
    assert (cls[:8, 1:-1, :3] == 1).all()
    # the skin has no dentine body near it: the air-enamel edge's mix, decided as enamel
    assert (cls[7, :, 11:] == 2).all()


def test_dentine_as_dense_as_cortical_bone_is_not_named_from_the_enamel():
    # a jaw's histogram where root dentine has the cortical bone's gray value (2090) and a small
    # composite filling sits just above the enamel (2440 / 2586): the class to spare went to the
    # enamel and "dentine" and "enamel" were its two halves (enamel 1.08 times as far above air)
    components = [(1357, 43, 0.76), (1667, 45, 0.056), (1797, 62, 0.11), (2090, 45, 0.06), (2440, 48, 0.012),
                  (2586, 40, 0.0006)]
    width = 1800.0 / 2048
    centres = 1100.0 + (np.arange(2048) + 0.5) * width
    counts = np.round(sum(w * 3e6 * width * np.exp(-0.5 * ((centres - m) / s) ** 2) / (s * np.sqrt(2 * np.pi))
                          for m, s, w in components))
    fit, names, diag = _select_mixture(centres, counts, dict(DEFAULT_PARAMS, specimen_kind="jaw"), 1357.0)
    assert diag.get("dentine_in_cortical_class") is True
    assert names == ["background", "soft_tissue", "trabecular_bone", "cortical_bone", "enamel"]
    assert abs(fit["means"][names.index("cortical_bone")] - 2090) < 20
    assert abs(fit["means"][names.index("enamel")] - 2440) < 20


def test_regularised_em_beats_plain_em_at_high_noise():
    vol, truth = crop_to_teeth(specimen(seed=0, noise_sigma=250.0))

    def run(reg, **extra):
        return scores(segment_volume(vol, {"specimen_kind": "teeth_on_wax", "regularization": reg, **extra}).labels,
                      truth)

    # the Potts prior's own gain, on the labels before the boundary rule re-decides the edges
    # measured: plain EM enamel 0.851, dentine 0.899, base 0.915; HMRF-EM 0.877, 0.912, 0.967
    raw = {reg: run(reg, partial_volume=False) for reg in ("none", "mrf")}
    for name, gain in (("enamel", 0.015), ("dentine", 0.008), ("base", 0.03)):
        assert raw["mrf"][name] - raw["none"][name] > gain, (name, raw)
    # with the boundary rule, which re-decides most of plain EM's noisy edges, it still leads
    # measured: plain EM enamel 0.972, dentine 0.972, pulp 0.886; HMRF-EM 0.973, 0.974, 0.894
    got = {reg: run(reg) for reg in ("none", "mrf")}
    for name in ("enamel", "dentine", "pulp", "base"):
        assert got["mrf"][name] > got["none"][name], (name, got)
    assert got["mrf"]["enamel"] >= 0.97 and got["mrf"]["dentine"] >= 0.97, got


def test_metal_restoration_is_its_own_class():
    kw = {"metal": True, "tooth_types": ("mandibular_premolar",)}
    sp = specimen(seed=0, **kw)
    seg = segmented(seed=0, **kw)
    assert seg.params["diagnostics"]["metal_found"] and seg.class_codes[-1] == L.METAL
    got = scores(seg.labels, sp.labels)
    # measured: metal 0.970, enamel 0.959 (streaks), dentine 0.981, pulp 0.952
    assert got["metal"] >= 0.95, got
    assert got["enamel"] >= 0.95 and got["dentine"] >= 0.97 and got["pulp"] >= 0.94, got
    assert max(seg.params["diagnostics"]["metal_gap"]) > 1.0
    # the edge spread is measured away from the streaked metal edges
    assert 0.165 <= seg.params["diagnostics"]["psf_sigma_mm_used"] <= 0.19


def test_bone_block_with_two_teeth_in_contact():
    kw = {"contact": True, "tooth_types": ("mandibular_premolar", "mandibular_premolar")}
    sp = specimen("bone_block", 0, **kw)
    seg = segmented("bone_block", 0, **kw)
    got = scores(seg.labels, sp.labels)
    # measured: bone 0.989, enamel 0.984, dentine 0.980, pulp 0.959
    assert got["bone"] >= 0.985, got
    assert got["enamel"] >= 0.975 and got["dentine"] >= 0.97 and got["pulp"] >= 0.945, got
    # the crowns touch: one connected component, split into exactly two teeth
    instances, teeth, _ = split_teeth(seg.labels, sp.volume, {"tooth_types": list(kw["tooth_types"])})
    assert len(teeth) == 2 and instances.max() == 2
    assert [t["tooth_type"] for t in teeth] == list(kw["tooth_types"])
    for t in teeth:
        truth_ids, overlap = np.unique(sp.instances[instances == t["index"]], return_counts=True)
        match = truth_ids[np.argmax(overlap)]
        assert match > 0
        d = dice(instances == t["index"], sp.instances == match)
        assert d >= 0.98, (t["index"], d)  # measured 0.991, 0.992
        truth = sp.teeth[match - 1]
        assert t["volume_mm3"] == pytest.approx(np.sum(sp.instances == match) * sp.volume.voxel_volume,
                                                rel=0.02)
        # long axis: roots -> crown, along the tooth's occlusal axis
        occlusal = np.asarray(truth.pose)[:3, 2]
        assert np.degrees(np.arccos(np.clip(np.dot(t["long_axis"], occlusal), -1, 1))) < 7.0  # 4.0, 4.5


def test_bad_parameters_are_named():
    vol = Volume(np.zeros((4, 4, 4), np.float32), (1, 1, 1))
    with pytest.raises(ValueError, match="constant"):
        segment_volume(vol)
    with pytest.raises(ValueError, match="unknown params"):
        segment_volume(vol, {"betta": 1.0})
    with pytest.raises(ValueError, match="regularization"):
        segment_volume(vol, {"regularization": "crf"})
    with pytest.raises(ValueError, match="specimen_kind"):
        segment_volume(vol.with_array(np.arange(64, dtype=np.float32).reshape(4, 4, 4)),
                       {"specimen_kind": "skull"})


def test_dental_stone_cast():
    kw = {"tooth_types": ("mandibular_premolar", "mandibular_molar")}
    sp = specimen("mold", 1, **kw)
    seg = segmented("mold", 1, **kw)
    assert [L.NAMES[c] for c in seg.class_codes] == ["background", "stone"]  # no metal search
    stone = dice(seg.labels == L.STONE, sp.labels == L.STONE)
    assert stone >= 0.995, stone  # measured 0.998


def test_root_class_is_the_cortical_class_when_the_dentine_class_is_a_sliver():
    """The PDL level is half-way from the roots' gray level to the marrow's: taken from the class
    holding the roots. A "dentine" class of partial-volume voxels (0.6 % of the cortical class in a
    randomised jaw whose roots fell in the cortical class) would put it 480 gray values too high
    and half the root surface would become PDL."""
    from dentdb.segment import SPURIOUS_ROOT_CLASS_SHARE, _root_class

    names = ["background", "soft_tissue", "trabecular_bone", "cortical_bone", "dentine", "enamel"]
    cortical, dentine = names.index("cortical_bone"), names.index("dentine")
    counts = np.array([745, 53, 113, 1000, 0, 13])
    counts[dentine] = 6  # the jaw's sliver
    assert _root_class(names, counts) == cortical
    counts[dentine] = int(SPURIOUS_ROOT_CLASS_SHARE * 1000) + 1
    assert _root_class(names, counts) == dentine
    counts[dentine] = 2600  # a bone block: the roots hold more voxels than the socket walls
    assert _root_class(names, counts) == dentine
    assert _root_class([n for n in names if n != "dentine"], np.delete(counts, dentine)) == cortical


def test_enclosed_share_counts_what_bright_voxels_enclose():
    """A bright shell round a dark core encloses the core; a solid ball and a cup open to the
    outside enclose nothing (a filling, a crown open at its margin)."""
    from dentdb.segment import _enclosed_share

    k, j, i = np.mgrid[:30, :30, :30] - 14.5
    r = np.sqrt(k**2 + j**2 + i**2)
    shell = np.where(r < 10, 100, 0).astype(np.int16)
    shell[r < 5] = 20  # the pulp
    share = _enclosed_share(shell, 50.0)
    assert share == pytest.approx(np.count_nonzero(r < 5) / np.count_nonzero((r < 10) & (r >= 5)))
    assert _enclosed_share(np.where(r < 10, 100, 0).astype(np.float32), 50.0) == 0.0
    cup = shell.copy()
    cup[15:, 12:18, 12:18] = 20  # the core opened to the outside on one side
    assert _enclosed_share(cup, 50.0) == 0.0
    assert _enclosed_share(shell, 500.0) == 0.0  # nothing above the level
