"""Segmentation from the image alone (no specimen kind given) on specimens the older tests did not
cover: randomised scanners, the seed-3 bone blocks that were labelled pulp and dentine, metal in a
bone block, and a clinical head CT in HU. Seeds 500-599 are this file's; the population bench
(scripts/bench/bench_segment_population.py) uses others."""
from __future__ import annotations

import functools

import numpy as np
import pytest

from dentdb import labels as L
from dentdb.phantom import make_specimen, random_acquisition
from dentdb.qc import check_segmentation
from dentdb.segment import dice, infer_specimen_kind, segment_volume
from dentdb.teeth import split_teeth
from dentdb.volume import Volume

GROUPS = {"enamel": (L.ENAMEL,), "dentine": (L.DENTINE,), "pulp": (L.PULP,), "bone": L.BONE_CLASSES,
          "metal": (L.METAL,)}


@functools.lru_cache(maxsize=None)
def analysed(kind, seed, randomised=False, **kw):
    """Specimen, segmentation (no kind given), teeth and QC report, computed once per session."""
    if randomised:
        kw = dict(random_acquisition(np.random.default_rng(seed), kind, (0.3, 0.4)), **kw)
    sp = make_specimen(kind, seed=seed, **kw)
    seg = segment_volume(sp.volume)
    instances, teeth, _ = split_teeth(seg.labels, sp.volume)
    report = check_segmentation(seg.labels, instances, teeth, sp.volume, segmentation=seg.to_record(),
                                specimen_kind=seg.params["specimen_kind"])
    return sp, seg, teeth, report


def scores(labels, truth) -> dict:
    return {name: dice(np.isin(labels, codes), np.isin(truth, codes))
            for name, codes in GROUPS.items() if np.isin(truth, codes).any()}


def test_seed_3_bone_block_is_named_by_anatomy():
    """Cortical bone as bright as dentine (1644 / 1649): once labelled pulp and dentine, 4 teeth."""
    sp, seg, teeth, report = analysed("bone_block", 3, spacing=(0.3, 0.3, 0.3))
    inferred = seg.params["specimen_kind_inferred"]
    assert seg.params["specimen_kind"] == "bone_block" and inferred["kind"] == "bone_block"
    assert inferred["rule"] and inferred["dense_share"] > 0
    got = scores(seg.labels, sp.labels)
    # measured: enamel 0.946, dentine 0.931, pulp 0.948, bone 0.970 (before: 0.975/0.503/0.051/0.0)
    assert got["bone"] >= 0.96 and got["dentine"] >= 0.92 and got["pulp"] >= 0.93, got
    assert got["enamel"] >= 0.93, got
    assert len(teeth) == 3
    assert report.verdict != "fail", report.reasons
    assert all(t["root_in_bone"] > 0.8 for t in report.measures["teeth"])


def test_metal_restoration_in_a_bone_block():
    """Once: the metal labelled enamel and the enamel dentine."""
    sp, seg, teeth, report = analysed("bone_block", 3, spacing=(0.3, 0.3, 0.3), metal="amalgam")
    assert seg.params["diagnostics"]["metal_found"] and seg.class_codes[-1] == L.METAL
    got = scores(seg.labels, sp.labels)
    # measured: metal 0.930, enamel 0.934, dentine 0.930, pulp 0.942, bone 0.971
    assert got["metal"] >= 0.9 and got["enamel"] >= 0.92 and got["dentine"] >= 0.92, got
    assert got["bone"] >= 0.96 and got["pulp"] >= 0.92, got
    assert len(teeth) == 3


@pytest.mark.parametrize("metal", ["gold_crown", "titanium_post"])
def test_crown_and_post_in_a_bone_block(metal):
    """Once: enamel 0.000, metal 0.000 (gold: dentine 0.334, bone 0.883; titanium: dentine 0.176):
    the gold took the enamel's class, and the post, only a third brighter than enamel, took a class
    of its own among the tissues."""
    sp, seg, teeth, report = analysed("bone_block", 530, spacing=(0.3, 0.3, 0.3), metal=metal)
    assert seg.params["diagnostics"]["metal_found"] and seg.class_codes[-1] == L.METAL
    got = scores(seg.labels, sp.labels)
    # measured: gold enamel 0.968, dentine 0.941, pulp 0.939, bone 0.971, metal 0.979;
    # titanium 0.977 / 0.948 / 0.947 / 0.971, metal 0.911
    assert got["enamel"] >= 0.95 and got["dentine"] >= 0.93 and got["pulp"] >= 0.92, got
    assert got["bone"] >= 0.96 and got["metal"] >= 0.89, got
    assert len(teeth) == 3 and report.verdict == "pass", report.reasons


@pytest.mark.parametrize("kind, seed", [("teeth_on_wax", 510), ("bone_block", 511)])
def test_randomised_scanner_from_the_image_alone(kind, seed):
    """Gain, offset, storage type, noise, cupping, voxels, metal and tooth types all drawn."""
    sp, seg, teeth, report = analysed(kind, seed, randomised=True)
    assert seg.params["specimen_kind"] == kind
    got = scores(seg.labels, sp.labels)
    floor = {"enamel": 0.9, "dentine": 0.9, "pulp": 0.8, "bone": 0.9}
    low = {n: d for n, d in got.items() if n in floor and d < floor[n]}
    # a specimen under a floor must at least be flagged
    assert not low or report.verdict != "pass", (got, report.reasons)
    assert got["enamel"] >= 0.85 and got["dentine"] >= 0.85, got


@pytest.mark.parametrize("kind, seed", [("teeth_on_wax", 520), ("bone_block", 521), ("mold", 522),
                                        ("jaw", 523)])
def test_kind_inferred_whatever_the_gray_scale(kind, seed):
    kw = {"tooth_types": ("mandibular_premolar", "mandibular_molar")} if kind == "mold" else {}
    sp = make_specimen(kind, seed=seed, spacing=(0.6, 0.6, 0.6), noise_sigma=90.0, **kw)
    for gain, offset in ((1.0, 0.0), (0.4, 3000.0), (2.5, -200.0)):
        volume = sp.volume.with_array(gain * sp.volume.array + offset)
        got = infer_specimen_kind(volume)
        assert got.kind == kind, (gain, offset, got.evidence)


def head_ct(teeth: bool = True) -> tuple[Volume, np.ndarray]:
    """A clinical head CT in HU (2 x 2 x 3 mm, coarse to stay fast): air, scalp and brain, a skull
    (tables and diploe), three teeth (dentine under an enamel cap)."""
    nk, nj, ni = 50, 100, 85
    k, j, i = np.meshgrid(np.arange(nk) * 3.0, np.arange(nj) * 2.0, np.arange(ni) * 2.0, indexing="ij")
    r = np.sqrt(((k - 75) / 70) ** 2 + ((j - 100) / 90) ** 2 + ((i - 85) / 75) ** 2)
    truth = np.zeros((nk, nj, ni), np.uint8)
    truth[r < 1.0] = L.SOFT_TISSUE
    truth[(r < 0.92) & (r > 0.80)] = L.CORTICAL_BONE  # outer and inner tables
    truth[(r < 0.88) & (r > 0.84)] = L.TRABECULAR_BONE  # diploe
    if teeth:
        for centre in ((30, 30, 60), (30, 30, 85), (30, 30, 110)):
            d = np.sqrt(((k - centre[0]) / 9) ** 2 + ((j - centre[1]) / 5) ** 2 + ((i - centre[2]) / 5) ** 2)
            truth[d < 1.0] = L.ENAMEL
            truth[(d < 0.7) | ((d < 1.0) & (k < centre[0]))] = L.DENTINE
    hu = np.array([-1000.0, 0.0, 40.0, 300.0, 1500.0, 40.0, 1800.0, 2500.0, 3000.0, 0.0], np.float32)
    image = hu[truth] + np.random.default_rng(530).normal(0.0, 15.0, truth.shape).astype(np.float32)
    return Volume(image, (2.0, 2.0, 3.0), header={"Modality": "CT", "RescaleType": "HU"}), truth


SOFT_MEASURED, BONE_MEASURED = 0.950, 0.864  # head_ct(): soft tissue labelled so, bone Dice


def test_head_ct_in_hu_is_no_dentition():
    """Once: air split in four classes, brain labelled dentine, 110 'teeth'."""
    volume, truth = head_ct()
    seg = segment_volume(volume)
    assert seg.params["specimen_kind"] == "head_ct", seg.params["specimen_kind_inferred"]
    soft = truth == L.SOFT_TISSUE
    assert np.mean(seg.labels[truth == L.BACKGROUND] == L.BACKGROUND) > 0.999  # one air, not four
    assert not np.isin(seg.labels[soft], (L.DENTINE, L.ENAMEL, L.PULP)).any()  # no brain "dentine"
    # scalp voxels that touch both air and skull go to air by the partial-volume rule (a thin layer
    # between two classes is read as their mix): the share stays below 1
    assert np.mean(seg.labels[soft] == L.SOFT_TISSUE) > SOFT_MEASURED - 0.02
    assert dice(np.isin(seg.labels, L.BONE_CLASSES), np.isin(truth, L.BONE_CLASSES)) > BONE_MEASURED - 0.02
    instances, teeth, _ = split_teeth(seg.labels, volume)
    assert len(teeth) <= 3  # once 110 "teeth"
    report = check_segmentation(seg.labels, instances, teeth, volume, segmentation=seg.to_record(),
                                specimen_kind="head_ct")
    assert report.measures["n_teeth"] == len(teeth) and "bone_share" not in report.measures


@pytest.mark.parametrize("kind, seed", [("teeth_on_wax", 524), ("bone_block", 525), ("jaw", 526),
                                        ("mold", 527)])
def test_a_calibrated_header_does_not_make_a_specimen_a_head(kind, seed):
    """Once: every teeth-on-wax specimen read from DICOM (RescaleType HU) was inferred head_ct, its
    wax read as soft tissue. A header saying HU must leave a specimen's kind as the image gives it."""
    sp = make_specimen(kind, seed=seed, spacing=(0.5, 0.5, 0.5))
    plain = infer_specimen_kind(Volume(sp.volume.array, sp.volume.spacing))
    calibrated = infer_specimen_kind(Volume(sp.volume.array, sp.volume.spacing,
                                            header={"Modality": "CT", "RescaleType": "HU"}))
    assert calibrated.kind == plain.kind != "head_ct", calibrated.evidence
    assert calibrated.evidence["foreground_extent_mm"][1] < 100.0


@pytest.mark.slow  # a 14-tooth jaw; test_segment's histogram test covers the rule in the default run
def test_jaw_whose_dentine_is_as_dense_as_its_cortical_bone():
    """Bench jaw 1042000 (composite filling, gain 0.31): once enamel 0.02, 2 teeth of 14."""
    options = random_acquisition(np.random.default_rng(1042000), "jaw", (0.2, 0.4))
    sp = make_specimen("jaw", seed=1042000, **options)
    seg = segment_volume(sp.volume)
    assert seg.params["diagnostics"]["dentine_in_cortical_class"]
    got = scores(seg.labels, sp.labels)
    # measured: enamel 0.950 (0.964 with the composite's voxels left out, as the bench scores it),
    # dentine 0.958, pulp 0.920, bone 0.985
    assert got["enamel"] >= 0.94 and got["dentine"] >= 0.94 and got["pulp"] >= 0.9 and got["bone"] >= 0.97, got
    _, teeth, _ = split_teeth(seg.labels, sp.volume)
    assert len(teeth) == 14


def test_small_bright_tooth_on_wax_is_no_metal():
    """A premolar over wax whose dentine and enamel stand 1.9 noise SDs apart, the tooth 3 % of the
    voxels (the population bench's seed 1080009): the tooth passed the histogram's metal test (a
    step 3 times any other) and was labelled metal, the wax "dentine" and "enamel" (Dice 0.000).
    Its bright voxels enclose the pulp, which no filling or crown does."""
    options = dict(gain=0.49256, offset=-467.2, gray_dtype="int16", noise_sigma=129.8, cupping=0.1059,
                   spacing=(0.2874, 0.2874, 0.3900), metal=False, fov_cut=0.0,
                   tooth_types=("mandibular_premolar",))
    sp = make_specimen("teeth_on_wax", seed=1080009, **options)
    seg = segment_volume(sp.volume)
    diag = seg.params["diagnostics"]
    assert diag["metal_rejected"] and diag["metal_enclosed_share"] >= 0.005 and not diag["metal_found"]
    assert not (seg.labels == L.METAL).any()
    got = scores(seg.labels, sp.labels)
    # measured: enamel 0.968, dentine 0.974, pulp 0.929
    assert got["enamel"] >= 0.95 and got["dentine"] >= 0.95 and got["pulp"] >= 0.90, got


def test_titanium_post_does_not_take_the_enamel_skin():
    """A canine over wax with a titanium post (the population bench's seed 1090004): the metal
    class's Gaussian, broad with the post's streaks, was cheaper than either narrow tissue class
    for the enamel's partial-volume skin against the wax, and the boundary rule carried that skin
    on: 5,820 enamel voxels 3-7 mm from the post labelled metal (enamel Dice 0.715, QC passed). The
    metal class holds only voxels above its threshold."""
    options = dict(gain=0.32151, offset=-1426.04, gray_dtype="int16", noise_sigma=24.66, cupping=0.0361,
                   spacing=(0.21357, 0.21357, 0.29001), metal="titanium_post", fov_cut=0.1448,
                   tooth_types=("maxillary_canine",))
    sp = make_specimen("teeth_on_wax", seed=1090004, **options)
    seg = segment_volume(sp.volume)
    diag = seg.params["diagnostics"]
    assert diag["metal_found"]
    metal = seg.labels == L.METAL
    assert not (metal & (sp.labels == L.ENAMEL)).any()
    # measured: 557 voxels labelled metal for 586 true, 39 of them outside the post (Dice 0.906)
    assert dice(metal, sp.labels == L.METAL) >= 0.85
    got = scores(seg.labels, sp.labels)
    # measured: enamel 0.988, dentine 0.986, pulp 0.970 (before: 0.715, 0.935, 0.791)
    assert got["enamel"] >= 0.97 and got["dentine"] >= 0.97 and got["pulp"] >= 0.93, got


def test_amalgam_block_whose_enamel_the_fit_split_in_two():
    """A molar block with an amalgam filling, its root dentine as dense as the cortical bone (the
    population bench's seed 1091002): the fit's "dentine" and "enamel" were the two halves of the
    enamel (levels above air 1.03 apart), which the gold-crown rule read as a crown with no enamel
    left: the enamel was named dentine (enamel Dice 0.000, dentine 0.078, pulp 0.000). Without a
    dentine class the enamel stands 1.65 times as far above air as the cortical class, as enamel
    does above dentine: the cortical class holds the dentine, as in metal-free blocks."""
    options = dict(gain=1.16186, offset=2537.5, gray_dtype="uint16", noise_sigma=133.8, cupping=0.0865,
                   spacing=(0.21240, 0.21240, 0.27842), metal="amalgam", fov_cut=0.1369,
                   tooth_types=("mandibular_molar",), contact=False)
    sp = make_specimen("bone_block", seed=1091002, **options)
    seg = segment_volume(sp.volume)
    diag = seg.params["diagnostics"]
    assert diag["metal_found"] and diag["dentine_in_cortical_class"] and "enamel_absent" not in diag
    got = scores(seg.labels, sp.labels)
    # measured: enamel 0.971, dentine 0.964, pulp 0.949, bone 0.976
    assert got["enamel"] >= 0.95 and got["dentine"] >= 0.95 and got["pulp"] >= 0.92 and got["bone"] >= 0.96, got


def test_jaw_whose_cortex_is_less_dense_than_the_dense_level_is_a_jaw():
    """A jaw whose cortical bone stands 0.53 of the way from air to enamel (the population bench's
    seed 1102023, no metal): the cortex fell below the dense level (0.55), so no dense shell
    enclosed the marrow and the jaw was inferred teeth on wax (bone Dice 0.000, 22 "teeth"). The
    shells are read at the lower cortex level too."""
    options = random_acquisition(np.random.default_rng(1102023), "jaw", (0.2, 0.4))
    sp = make_specimen("jaw", seed=1102023, **options)
    inferred = infer_specimen_kind(sp.volume)
    evidence = inferred.evidence
    # measured: 0.117 at the dense level, 1.089 at the cortex level
    assert evidence["enclosed_per_dense"] < 0.3 < evidence["enclosed_per_cortex"]
    assert inferred.kind == "jaw", evidence


def test_coarse_wax_specimen_whose_tooth_passed_for_metal():
    """A molar over wax at 0.37-0.40 mm voxels, the tooth 3 % of the voxels (the population bench's
    seed 1100028): the tooth passed the metal test as 1080009's had, but its pulp, blurred above the
    metal threshold, left the enclosure test nothing at that level; and with no metal the four-class
    fit spent a class on the air/wax partial volume and named the wax dentine (Dice 0.000 for every
    tissue). The enclosure is read half-way up the candidate's gray values too, and classes between
    air and the wax count with the air."""
    options = dict(gain=0.86466, offset=-507.11, gray_dtype="int16", noise_sigma=21.957, cupping=0.02196,
                   spacing=(0.37188, 0.37188, 0.4), metal=False, fov_cut=0.0, tooth_types=("mandibular_molar",))
    sp = make_specimen("teeth_on_wax", seed=1100028, **options)
    seg = segment_volume(sp.volume)
    diag = seg.params["diagnostics"]
    assert diag["metal_rejected"] and diag["metal_enclosed_share"] >= 0.005
    assert seg.params["class_names"][:2] == ["background", "background"]
    got = scores(seg.labels, sp.labels)
    # measured: enamel 0.984, dentine 0.983, pulp 0.930
    assert got["enamel"] >= 0.96 and got["dentine"] >= 0.96 and got["pulp"] >= 0.88, got
    _, teeth, _ = split_teeth(seg.labels, sp.volume)
    assert len(teeth) == 1
