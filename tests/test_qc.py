"""Quality checks (dentdb.qc) on phantom truth labels and on labels broken the way real failures
break them: a verdict of pass on anatomy, fail on misnamed classes."""
import functools

import numpy as np
import pytest
from scipy import ndimage

from dentdb import labels as L
from dentdb.phantom import make_specimen
from dentdb.qc import check_segmentation
from dentdb.teeth import split_teeth


@functools.lru_cache(maxsize=None)
def bone_block():
    """Three teeth in a block of bone on wax, 0.4 mm voxels, with its truth labels."""
    return make_specimen("bone_block", seed=21, spacing=(0.4, 0.4, 0.4))


def checked(labels, kind="bone_block", expected=None, segmentation=None):
    sp = bone_block()
    instances, teeth, _ = split_teeth(labels, sp.volume)
    return check_segmentation(labels, instances, teeth, sp.volume, specimen_kind=kind,
                              expected_tooth_types=expected, segmentation=segmentation)


def test_truth_labels_pass_every_check():
    sp = bone_block()
    report = checked(sp.labels, expected=[t.tooth_type for t in sp.teeth])
    assert report.verdict == "pass", report.reasons
    teeth = report.measures["teeth"]
    assert len(teeth) == 3
    for tooth in teeth:
        assert 0.005 < tooth["pulp_share"] < 0.10
        assert tooth["pulp_boundary_in_dentine"] > 0.8
        assert tooth["enamel_at_crown"] > 0.95
    assert report.measures["bone_share"] > 0.2


def test_bone_named_pulp_and_dentine_fails():
    """The failure seen on bone blocks: trabecular bone labelled pulp, cortical bone dentine, so
    the 'teeth' swallow the bone."""
    sp = bone_block()
    broken = sp.labels.copy()
    broken[sp.labels == L.TRABECULAR_BONE] = L.PULP
    broken[sp.labels == L.CORTICAL_BONE] = L.DENTINE
    report = checked(broken)
    assert report.verdict == "fail"
    text = " ".join(report.reasons)
    assert "pulp is" in text and "without bone" in text


def test_missing_bone_and_wrong_tooth_count_are_named():
    sp = bone_block()
    no_bone = np.where(np.isin(sp.labels, L.BONE_CLASSES), L.BASE, sp.labels).astype(np.uint8)
    report = checked(no_bone, expected=["mandibular_molar"] * 5)
    assert report.verdict == "fail"
    assert any("without bone" in r for r in report.reasons)
    assert any("3 teeth found, the manifest lists 5" in r for r in report.reasons)
    # the same labels on wax are fine: teeth on wax have no bone
    assert checked(no_bone, kind="teeth_on_wax").verdict == "pass"


def test_enamel_spread_along_the_tooth_warns():
    sp = bone_block()
    broken = sp.labels.copy()
    broken[sp.labels == L.DENTINE] = L.ENAMEL  # a dentine/enamel swap at a low contrast
    broken[sp.labels == L.ENAMEL] = L.DENTINE
    report = checked(broken)
    assert report.verdict in ("warn", "fail")
    assert any("enamel is spread" in r for r in report.reasons)


def test_class_shares_must_agree_with_the_histogram_fit():
    sp = bone_block()
    counts = np.bincount(sp.labels.reshape(-1), minlength=len(L.NAMES)).astype(float)
    codes = [c for c in range(len(counts)) if counts[c] and c != L.PULP]
    weights = counts[codes] / counts[codes].sum()
    agreeing = {"class_codes": codes, "weights": weights.tolist()}
    assert checked(sp.labels, segmentation=agreeing).verdict == "pass"
    swapped = {"class_codes": codes, "weights": weights[::-1].tolist()}
    report = checked(sp.labels, segmentation=swapped)
    assert report.verdict == "warn" and any("histogram fit gives" in r for r in report.reasons)


@pytest.mark.parametrize("n_teeth", [0, 33])
def test_tooth_count_outside_a_dentition_fails(n_teeth):
    sp = bone_block()
    teeth = [{"index": k + 1, "bbox": [[0, 1], [0, 1], [0, 1]], "tooth_type": None} for k in range(n_teeth)]
    empty = np.zeros_like(sp.labels)
    report = check_segmentation(empty, np.zeros(empty.shape, np.uint16), teeth, sp.volume)
    assert report.verdict == "fail"
    assert check_segmentation(empty, np.zeros(empty.shape, np.uint16), [], sp.volume,
                              specimen_kind="head_ct").verdict == "pass"


def test_bone_named_wax_around_the_roots_fails():
    """The failure with no kind given: trabecular bone labelled base (wax) or soft tissue. Bone is
    still present (the cortex), so only the sockets tell."""
    sp = bone_block()
    broken = sp.labels.copy()
    broken[sp.labels == L.TRABECULAR_BONE] = L.BASE
    report = checked(broken)
    assert report.verdict == "fail", report.reasons
    assert any("around its root is bone" in r for r in report.reasons)
    truth = checked(sp.labels)
    assert min(t["root_in_bone"] for t in truth.measures["teeth"]) > 0.9


def test_context_split_of_dentine_and_cortex_is_no_share_disagreement():
    """Dentine and cortical bone are told apart by the PDL, not by gray value: the labels may move
    voxels between them without disagreeing with the histogram fit, but not invent hard tissue."""
    sp = bone_block()
    counts = np.bincount(sp.labels.reshape(-1), minlength=len(L.NAMES)).astype(float)
    codes = [c for c in range(len(counts)) if counts[c] and c not in (L.PULP, L.SOFT_TISSUE)]
    weights = counts[codes] / counts[codes].sum()
    moved = weights.copy()
    d, c = codes.index(L.DENTINE), codes.index(L.CORTICAL_BONE)
    moved[d], moved[c] = weights[d] + 0.5 * weights[c], 0.5 * weights[c]  # the fit merged them
    assert checked(sp.labels, segmentation={"class_codes": codes, "weights": moved.tolist()}).verdict == "pass"
    invented = sp.labels.copy()
    invented[sp.labels == L.TRABECULAR_BONE] = L.CORTICAL_BONE
    report = checked(invented, segmentation={"class_codes": codes, "weights": weights.tolist()})
    assert any("dentine+cortical_bone" in r for r in report.reasons), report.reasons


def test_tooth_without_pulp_warns():
    sp = bone_block()
    no_pulp = np.where(sp.labels == L.PULP, L.DENTINE, sp.labels).astype(np.uint8)
    report = checked(no_pulp)
    assert report.verdict == "warn" and all("pulp is 0.00 %" in r for r in report.reasons), report.reasons


def test_one_tooth_in_a_jaw_fails():
    """Once: a jaw whose amalgam filling cost it its enamel and dentine kept one 'tooth' of 14, and
    QC only warned (about its pulp). An arch holds many teeth; in a bone block one is fine."""
    sp = bone_block()
    one = np.where(np.isin(sp.instances, (2, 3)), L.TRABECULAR_BONE, sp.labels).astype(np.uint8)
    report = checked(one, kind="jaw")
    assert report.measures["n_teeth"] == 1
    assert report.verdict == "fail" and any("1 tooth found in a jaw" in r for r in report.reasons), report.reasons
    block = checked(one, kind="bone_block")
    assert not any("found in a" in r for r in block.reasons), block.reasons


def test_two_teeth_in_one_instance_warn_by_their_pulp_chambers():
    """The failure of bench jaws 972001 and 972017: two incisors whose crowns touch left as one
    instance, one tooth short and no check failed. Each tooth has one pulp chamber, so the merged
    instance holds two side by side, a crown width apart; each tooth alone holds one."""
    sp = make_specimen("bone_block", tooth_types=("mandibular_incisor", "mandibular_incisor"), seed=22,
                       spacing=(0.4, 0.4, 0.4), contact=True)
    instances, teeth, _ = split_teeth(sp.labels, sp.volume)
    apart = check_segmentation(sp.labels, instances, teeth, sp.volume, specimen_kind="bone_block")
    assert apart.verdict == "pass", apart.reasons
    assert [t["pulp_chambers"] for t in apart.measures["teeth"]] == [1, 1]

    merged = (instances > 0).astype(np.uint16)
    box = ndimage.find_objects(merged)[0]
    one = dict(teeth[0], bbox=[[s.start, s.stop] for s in box], volume_mm3=sum(t["volume_mm3"] for t in teeth))
    report = check_segmentation(sp.labels, merged, [one], sp.volume, specimen_kind="bone_block")
    assert report.verdict == "warn", report.reasons
    assert report.measures["teeth"][0]["pulp_chambers"] == 2
    # the chambers lie about one incisor crown width (5.4 mm mean) apart
    assert 4.0 < report.measures["teeth"][0]["pulp_chambers_apart_mm"] < 7.0
    assert any("2 pulp chambers" in r and "two teeth merged" in r for r in report.reasons), report.reasons


def test_two_crowns_in_one_instance_warn_by_their_footprint_when_one_pulp_is_lost():
    """The failure of bench jaw 1052004: two incisors merged at their contact with one of their
    pulps too thin to be found (labelled dentine), so the pulp-chamber check saw one chamber and
    QC passed. Seen along the long axis their crowns make a footprint about twice as long as
    wide; each crown alone is about as long as wide."""
    sp = make_specimen("bone_block", tooth_types=("mandibular_incisor", "mandibular_incisor"), seed=22,
                       spacing=(0.4, 0.4, 0.4), contact=True)
    instances, teeth, _ = split_teeth(sp.labels, sp.volume)
    apart = check_segmentation(sp.labels, instances, teeth, sp.volume, specimen_kind="bone_block")
    assert all(t["crown_aspect"] < 1.4 for t in apart.measures["teeth"]), apart.measures["teeth"]

    labels = sp.labels.copy()
    labels[(instances == teeth[1]["index"]) & (labels == L.PULP)] = L.DENTINE
    merged = (instances > 0).astype(np.uint16)
    box = ndimage.find_objects(merged)[0]
    one = dict(teeth[0], bbox=[[s.start, s.stop] for s in box], volume_mm3=sum(t["volume_mm3"] for t in teeth))
    report = check_segmentation(labels, merged, [one], sp.volume, specimen_kind="bone_block")
    assert report.measures["teeth"][0]["pulp_chambers"] == 1
    assert report.measures["teeth"][0]["crown_aspect"] > 1.8
    assert report.verdict == "warn"
    assert any("crown is" in r and "two teeth merged side by side" in r for r in report.reasons), report.reasons


def test_a_tooth_lost_from_the_row_leaves_a_space_that_warns():
    """A tooth lost in segmentation (named bone) leaves its neighbours a crown width apart; in the
    truth they stand 0.3-1.1 mm apart."""
    sp = bone_block()
    assert checked(sp.labels).measures["largest_arch_gap_mm"] < 1.5
    lost = np.where(sp.instances == 2, L.TRABECULAR_BONE, sp.labels).astype(np.uint8)
    report = checked(lost)
    assert report.measures["n_teeth"] == 2
    # the lost tooth is a premolar, 7.0 mm wide mesiodistally (mean)
    assert report.measures["largest_arch_gap_mm"] > 5.0
    assert report.verdict == "warn", report.reasons
    assert any("space between neighbouring teeth 1 and 2" in r for r in report.reasons), report.reasons
