"""Quality checks on a segmentation: anatomy that must hold, so a wrong result is never silent.

:func:`check_segmentation` looks at the labels, the tooth instances and the fitted mixture of one
scan and returns a :class:`QualityReport`: a verdict (``pass``, ``warn`` or ``fail``), one short
reason per failed check and the measured values. The ingest pipeline stores the verdict and the
reasons with the record (catalogued, so ``dentdb query 'qc != "pass"'`` finds them) and prints
them in its summary.

The checks are anatomical and physical, not tuned to one scanner:

* tooth count: 1-32 where the specimen has teeth (not for head CT), at least
  ``MIN_TEETH_IN_ARCH`` in a jaw (an arch, even one cut by the field of view, holds many: one or
  two "teeth" there are tooth tissue misnamed or lost), and equal to the manifest's tooth list
  when it gives one;
* tooth volumes plausible for their type (a tooth cut by the field of view is smaller: warn);
* pulp inside dentine: most of the pulp's boundary touches dentine, and the pulp is a small share
  of its tooth (real pulps are about 2-10 % of the tooth);
* enamel is a cap on one end of each tooth (the crown), not spread along it;
* one pulp chamber per tooth: two chamber-sized pulp pieces side by side in the crown half of one
  instance are two teeth merged at their contact (or a fused tooth, a rare anomaly): warn;
* no tooth-wide space between neighbouring teeth in bone (a jaw, or a block cut from one): in an
  arch crowns touch or stand a narrow diastema apart, so a space of ``MIN_MISSING_TOOTH_GAP_MM``
  between neighbours holds a missing tooth (extracted, or lost in segmentation): warn;
* bone present where the specimen kind has bone (bone block, jaw), and around each root: beyond
  the PDL and the lamina dura (0.6-1.5 mm from the root half) lies bone, not wax or soft tissue;
* a tooth without pulp warns (unresolved at the voxel size, or misnamed);
* class volumes consistent with the histogram: each class's share of the labels agrees with the
  weight the mixture fit gave it (a class the labels lost or invented is a misnamed class);
* a specimen kind inferred from the image by a narrow margin warns (it decides the classes).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.sparse.csgraph import minimum_spanning_tree
from scipy.spatial import cKDTree

from . import labels as L
from .arrays import bincount
from .teeth import crown_half, pulp_chambers

__all__ = ["QualityReport", "check_segmentation", "TOOTH_VOLUME_MM3", "VERDICTS"]

VERDICTS = ("pass", "warn", "fail")

#: Plausible volumes (mm^3) of a whole tooth, crown and roots, by type group: from the smallest
#: mandibular incisor to the largest molar, with room for size variation between people.
TOOTH_VOLUME_MM3 = {
    "incisor": (100.0, 900.0),
    "canine": (200.0, 1300.0),
    "premolar": (200.0, 1300.0),
    "molar": (350.0, 2500.0),
}
ANY_TOOTH_MM3 = (80.0, 2500.0)
MAX_PULP_SHARE = (0.15, 0.30)  # warn, fail: pulp volume over tooth volume
MIN_PULP_IN_DENTINE = (0.7, 0.5)  # warn, fail: share of the pulp's boundary that touches dentine
MIN_ENAMEL_AT_CROWN = 0.85  # share of a tooth's enamel in the crown half along its long axis
#: A crown seen along its long axis is about as wide as it is deep: mesiodistal over buccolingual
#: (or labiolingual) width is 0.8-1.3 from incisor to molar. Two crowns side by side in one
#: instance (neighbours merged at their contact) make a footprint about twice as long as wide.
#: The footprint's aspect is the ratio of its two standard deviations across the long axis.
MAX_CROWN_ASPECT = 1.7
MIN_BONE_SHARE = 0.01  # of the non-background volume, for kinds that have bone
MIN_ROOT_IN_BONE = (0.6, 0.4)  # warn, fail: share of the shell around a root's half that is bone,
SOCKET_SHELL_MM = (0.6, 1.5)  # for kinds that have bone; the shell lies beyond PDL and lamina dura
MIN_PULP_SHARE = 0.002  # a tooth with (almost) no pulp: unresolved or misnamed (warn)
# classes that segmentation trades by context, not by gray value: their label shares are compared
# with the mixture weights as one group (dentine/cortical bone by the PDL; pulp and PDL carved out
# of the dark classes)
CONTEXT_GROUPS = ((L.DENTINE, L.CORTICAL_BONE), (L.BASE, L.SOFT_TISSUE, L.TRABECULAR_BONE, L.PULP))
CLASS_SHARE_TOLERANCE = (0.5, 0.02)  # relative and absolute disagreement of label and mixture shares
MIN_KIND_MARGIN = 0.1  # an inferred kind whose deciding values lie within ~10 % of a threshold
KINDS_WITH_BONE = ("bone_block", "jaw")
KINDS_WITHOUT_TEETH = ("head_ct",)
KINDS_WITH_ARCH = ("jaw",)
MIN_TEETH_IN_ARCH = 4  # fail below: the fewest teeth of an arch
#: Neighbouring crowns of an arch touch at their contact points; a space (diastema) over 2 mm is
#: uncommon. The space a missing tooth leaves is its crown's width, at least 5.0 mm (a mandibular
#: central incisor, mesiodistally), narrowed where rotated or displaced
#: neighbours reach into it (10 degrees of rotation of a 6 mm deep incisor crown: 0.5 mm a side):
#: above 3 mm, the limit taken.
MIN_MISSING_TOOTH_GAP_MM = 3.0


@dataclass
class QualityReport:
    """The outcome of :func:`check_segmentation`.

    Attributes
    ----------
    verdict : {"pass", "warn", "fail"}
        The worst outcome of the checks.
    reasons : list of str
        One short line per check that warned or failed, naming the tooth where it applies.
    measures : dict
        The measured values behind the checks (JSON-able), for the record's provenance.
    """

    verdict: str = "pass"
    reasons: list = field(default_factory=list)
    measures: dict = field(default_factory=dict)

    def add(self, level: str, reason: str) -> None:
        """Record a check that warned (``level="warn"``) or failed (``"fail"``)."""
        self.reasons.append(f"{level}: {reason}")
        if VERDICTS.index(level) > VERDICTS.index(self.verdict):
            self.verdict = level


def _type_group(tooth_type: str | None) -> str | None:
    if not tooth_type:
        return None
    return next((group for group in TOOTH_VOLUME_MM3 if group in tooth_type), None)


def check_segmentation(
    labels: np.ndarray,
    instances: np.ndarray,
    teeth: list,
    geometry,
    *,
    segmentation: dict | None = None,
    specimen_kind: str | None = None,
    expected_tooth_types=None,
) -> QualityReport:
    """Check one scan's segmentation against anatomy.

    Parameters
    ----------
    labels : ndarray of uint8
        ``dentdb.labels`` codes.
    instances : ndarray of uint16
        Tooth instances (0 = none), as :func:`dentdb.teeth.split_teeth` gives them.
    teeth : list of dict
        Per tooth facts from ``split_teeth`` (``index``, ``bbox``, ``volume_mm3``, ``long_axis``,
        ``tooth_type``).
    geometry : Volume
        The scan's grid (spacing, direction); its voxels are not read.
    segmentation : dict, optional
        The fitted mixture as stored (``Segmentation.to_record()``): ``weights`` and
        ``class_codes`` for the histogram-consistency check.
    specimen_kind : str, optional
        Known or inferred kind; decides whether bone and teeth are expected.
    expected_tooth_types : sequence of str, optional
        The manifest's tooth list.

    Returns
    -------
    QualityReport
    """
    report = QualityReport()
    labels = np.asarray(labels)
    _check_tooth_count(report, teeth, specimen_kind, expected_tooth_types)
    for tooth in teeth:
        _check_tooth(report, tooth, labels, instances, geometry, specimen_kind in KINDS_WITH_BONE)
    if specimen_kind in KINDS_WITH_BONE:  # teeth in bone stand in a row along the alveolar process
        _check_arch_gaps(report, instances, teeth, geometry)
    _check_bone(report, labels, specimen_kind)
    if segmentation is not None:
        _check_class_shares(report, labels, segmentation)
        _check_inferred_kind(report, segmentation)
    return report


def _check_inferred_kind(report: QualityReport, segmentation: dict) -> None:
    inferred = (segmentation.get("params") or {}).get("specimen_kind_inferred")
    if not inferred or "margin" not in inferred:
        return
    report.measures["specimen_kind_margin"] = inferred["margin"]
    if inferred["margin"] < MIN_KIND_MARGIN:
        report.add(
            "warn",
            f"specimen kind inferred as {inferred['kind']} near a decision threshold "
            f"({inferred.get('rule')}; margin {inferred['margin']:.2f}): give the "
            "kind in the manifest if it is wrong",
        )


def _check_tooth_count(report: QualityReport, teeth: list, kind: str | None, expected) -> None:
    n = len(teeth)
    report.measures["n_teeth"] = n
    if kind in KINDS_WITHOUT_TEETH:
        return
    if n == 0:
        report.add("fail", "no tooth found")
    elif n > 32:
        report.add("fail", f"{n} teeth found (at most 32 in a dentition)")
    if 0 < n < MIN_TEETH_IN_ARCH and kind in KINDS_WITH_ARCH:
        found = "1 tooth" if n == 1 else f"{n} teeth"
        report.add("fail", f"{found} found in a {kind} (an arch holds at least {MIN_TEETH_IN_ARCH})")
    if expected is not None and len(expected) != n:
        report.add("warn", f"{n} teeth found, the manifest lists {len(expected)}")


def _check_arch_gaps(report: QualityReport, instances: np.ndarray, teeth: list, geometry) -> None:
    """Neighbours along the arch are the edges of the minimum spanning tree of the tooth centres (an
    arch's teeth form a chain); the gap between two neighbours is the shortest distance between
    their surfaces. A space of ``MIN_MISSING_TOOTH_GAP_MM`` or more holds a missing tooth."""
    low = ANY_TOOTH_MM3[0]  # debris and slivers cut by the field of view are no neighbours
    whole = [t for t in teeth if np.sum(instances[_box(t)] == t["index"]) * geometry.voxel_volume >= low]
    if len(whole) < 2:
        return
    spacing_kji = np.asarray(geometry.spacing[::-1])
    surfaces, centres = [], []
    for tooth in whole:
        box = _box(tooth)
        mine = instances[box] == tooth["index"]
        offset = np.array([b.start for b in box])
        centres.append((np.argwhere(mine).mean(0) + offset) * spacing_kji)
        surface = mine & ~ndimage.binary_erosion(mine)
        surfaces.append((np.argwhere(surface) + offset) * spacing_kji)
    centres = np.asarray(centres)
    between = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    chain = minimum_spanning_tree(between).tocoo()
    gaps = []
    for a, b in zip(chain.row, chain.col):
        gap = float(cKDTree(surfaces[a]).query(surfaces[b], k=1)[0].min())
        gaps.append(gap)
        if gap >= MIN_MISSING_TOOTH_GAP_MM:
            first, second = sorted((whole[a]["index"], whole[b]["index"]))
            report.add(
                "warn",
                f"a {gap:.1f} mm space between neighbouring teeth {first} and {second} (in an arch "
                "crowns touch, a diastema is rarely over 2 mm): a missing tooth, extracted or lost in "
                "segmentation?",
            )
    report.measures["largest_arch_gap_mm"] = round(max(gaps), 2)


def _box(tooth: dict) -> tuple:
    return tuple(slice(lo, hi) for lo, hi in tooth["bbox"])


def _tooth_crop(tooth: dict, labels: np.ndarray, instances: np.ndarray):
    """The tooth's bounding box of the labels, and its own voxels in it (a one-voxel margin so
    that the pulp's outer boundary stays inside)."""
    box = tuple(slice(max(lo - 1, 0), hi + 1) for lo, hi in tooth["bbox"])
    return labels[box], instances[box] == tooth["index"]


def _check_tooth(
    report: QualityReport, tooth: dict, labels: np.ndarray, instances: np.ndarray, geometry, in_bone: bool = False
) -> None:
    name = f"tooth {tooth['index']}" + (f" ({tooth['tooth_type']})" if tooth.get("tooth_type") else "")
    crop, mine = _tooth_crop(tooth, labels, instances)
    tooth_labels = np.where(mine, crop, 0)
    volume = float(mine.sum() * geometry.voxel_volume)
    pulp = tooth_labels == L.PULP
    pulp_share = float(pulp.sum()) / max(float(mine.sum()), 1.0)
    measures = {"volume_mm3": round(volume, 1), "pulp_share": round(pulp_share, 4)}

    low, high = TOOTH_VOLUME_MM3.get(_type_group(tooth.get("tooth_type")), ANY_TOOTH_MM3)
    if volume > high:
        report.add(
            "fail" if volume > 2 * high else "warn",
            f"{name}: {volume:.0f} mm^3, above the {high:.0f} mm^3 a tooth of its type has",
        )
    elif volume < low:
        report.add(
            "warn", f"{name}: {volume:.0f} mm^3, below {low:.0f} mm^3 (cut by the field of view, or not a tooth)"
        )

    if pulp_share > MAX_PULP_SHARE[0]:
        level = "fail" if pulp_share > MAX_PULP_SHARE[1] else "warn"
        report.add(level, f"{name}: pulp is {100 * pulp_share:.0f} % of the tooth (real pulps: 2-10 %)")
    if pulp_share < MIN_PULP_SHARE:
        report.add(
            "warn",
            f"{name}: pulp is {100 * pulp_share:.2f} % of the tooth (every tooth has "
            "a pulp: unresolved at this voxel size, or misnamed)",
        )
    if pulp.sum() >= 8:
        # the pulp's outer boundary: which labels lie just outside it
        shell = ndimage.binary_dilation(pulp) & ~pulp
        touching = crop[shell]
        in_dentine = float(np.mean(touching == L.DENTINE)) if touching.size else 1.0
        measures["pulp_boundary_in_dentine"] = round(in_dentine, 3)
        if in_dentine < MIN_PULP_IN_DENTINE[0]:
            level = "fail" if in_dentine < MIN_PULP_IN_DENTINE[1] else "warn"
            report.add(
                level,
                f"{name}: only {100 * in_dentine:.0f} % of the pulp's boundary is dentine (pulp lies inside dentine)",
            )

    enamel = np.argwhere(tooth_labels == L.ENAMEL)
    if len(enamel) and tooth.get("long_axis") is not None:
        # heights (mm) along the long axis, in the crop's (k, j, i) index frame
        axis_kji = (geometry.direction.T @ np.asarray(tooth["long_axis"], float))[::-1]
        spacing_kji = np.asarray(geometry.spacing[::-1])
        enamel_heights = (enamel * spacing_kji) @ axis_kji
        crown_cut, crown_up = crown_half(mine, tooth_labels == L.ENAMEL, spacing_kji, axis_kji)
        top = float(np.mean(enamel_heights >= crown_cut))
        share = max(top, 1.0 - top)  # the crown end is whichever end holds the enamel
        measures["enamel_at_crown"] = round(share, 3)
        if share < MIN_ENAMEL_AT_CROWN:
            report.add(
                "warn",
                f"{name}: enamel is spread along the tooth ({100 * share:.0f} % at one end; a crown caps one end)",
            )
        at_border = any(lo == 0 or hi >= n for (lo, hi), n in zip(tooth["bbox"], labels.shape))
        if not at_border:  # a crown the field of view cuts can be any shape
            _check_crown_footprint(report, name, measures, mine, axis_kji, spacing_kji, crown_cut, crown_up)
        _check_pulp_chambers(report, name, measures, pulp, geometry, axis_kji, spacing_kji, crown_cut,
                             crown_up=crown_up)
        if in_bone:
            _check_socket(
                report,
                name,
                measures,
                tooth,
                labels,
                instances,
                geometry,
                axis_kji,
                spacing_kji,
                crown_cut,
                crown_up=crown_up,
            )
    report.measures.setdefault("teeth", []).append({"index": tooth["index"], **measures})


def _check_crown_footprint(report, name, measures, mine, axis_kji, spacing_kji, crown_cut, crown_up: bool) -> None:
    """Warn when the crown half's footprint across the long axis is far longer than wide
    (:data:`MAX_CROWN_ASPECT`): two crowns side by side, e.g. incisors merged at their contact
    whose second pulp was too thin to be found (then the pulp-chamber check has nothing to see)."""
    points = np.argwhere(mine) * spacing_kji
    heights = points @ axis_kji
    crown = points[heights >= crown_cut] if crown_up else points[heights <= crown_cut]
    if len(crown) < 10:
        return
    across = crown - np.outer(crown @ axis_kji, axis_kji)
    spread = np.linalg.eigvalsh(np.cov(across.T))[1:]  # the smallest is along the axis (zero)
    aspect = float(np.sqrt(spread[1] / max(spread[0], 1e-12)))
    measures["crown_aspect"] = round(aspect, 2)
    if aspect > MAX_CROWN_ASPECT:
        report.add(
            "warn",
            f"{name}: its crown is {aspect:.1f} times as long as it is wide across the long axis (a crown: "
            f"up to {MAX_CROWN_ASPECT}): two teeth merged side by side?",
        )


def _check_pulp_chambers(
    report, name, measures, pulp, geometry, axis_kji, spacing_kji, crown_cut, crown_up: bool
) -> None:
    """A tooth has one pulp chamber. Two chamber-sized pulp pieces side by side in the crown half
    of one instance (:func:`dentdb.teeth.pulp_chambers`, the rule by which tooth separation splits
    such an instance) are the chambers of two teeth merged at their contact that no split found, or,
    rarely, a fused tooth (a developmental anomaly): warn, with the pieces' distance across the long
    axis (about one crown width for two teeth)."""
    _, chamber, centres, sizes_mm3 = pulp_chambers(pulp, spacing_kji, axis_kji, crown_cut, crown_up,
                                                   geometry.voxel_volume)
    measures["pulp_chambers"] = int(chamber.sum())
    if chamber.sum() < 2:
        return
    heights = centres[chamber] @ axis_kji
    across = centres[chamber] - np.outer(heights, axis_kji)  # positions across the long axis
    apart = max(float(np.linalg.norm(a - b)) for k, a in enumerate(across) for b in across[:k])
    measures["pulp_chambers_apart_mm"] = round(apart, 1)
    volumes = ", ".join(f"{v:.0f}" for v in sorted(sizes_mm3[chamber], reverse=True))
    report.add(
        "warn",
        f"{name}: {int(chamber.sum())} pulp chambers ({volumes} mm^3, {apart:.1f} mm apart across the "
        "long axis) where a tooth has one: two teeth merged into one instance at their contact?",
    )


def _check_socket(
    report,
    name,
    measures,
    tooth,
    labels,
    instances,
    geometry,
    axis_kji,
    spacing_kji,
    crown_cut,
    crown_up: bool,
    shell_mm=SOCKET_SHELL_MM,
) -> None:
    """The root half of a tooth in bone sits in a socket: beyond the PDL and the lamina dura, the
    shell ``shell_mm`` (from, to) around it is bone, not wax, soft tissue or air (a misnamed bone
    class)."""
    reach = int(np.ceil(shell_mm[1] / float(min(geometry.spacing)))) + 1
    box = tuple(slice(max(lo - reach - 1, 0), hi + reach + 1) for lo, hi in tooth["bbox"])
    mine = instances[box] == tooth["index"]
    distance = ndimage.distance_transform_edt(~mine, sampling=spacing_kji)
    shell = (distance >= shell_mm[0]) & (distance <= shell_mm[1]) & (instances[box] == 0)
    # heights in the frame of _tooth_crop's box, where crown_cut was measured
    crop_start = np.array([max(lo - 1, 0) for lo, _ in tooth["bbox"]])
    heights = ((np.argwhere(shell) + [b.start for b in box] - crop_start) * spacing_kji) @ axis_kji
    root_side = heights < crown_cut if crown_up else heights > crown_cut
    around = labels[box][shell][root_side]
    if around.size < 20:
        return
    in_socket = float(np.mean(np.isin(around, L.BONE_CLASSES)))
    measures["root_in_bone"] = round(in_socket, 3)
    if in_socket < MIN_ROOT_IN_BONE[0]:
        level = "fail" if in_socket < MIN_ROOT_IN_BONE[1] else "warn"
        report.add(
            level,
            f"{name}: only {100 * in_socket:.0f} % of the tissue "
            f"{shell_mm[0]}-{shell_mm[1]} mm around its root is bone (a root sits in "
            "a socket)",
        )


def _check_bone(report: QualityReport, labels: np.ndarray, kind: str | None) -> None:
    if kind not in KINDS_WITH_BONE:
        return
    counts = bincount(labels, max(L.NAMES) + 1)  # in chunks: np.bincount copies to int64
    foreground = max(float(counts.sum() - counts[L.BACKGROUND]), 1.0)
    share = float(sum(counts[c] for c in L.BONE_CLASSES)) / foreground
    report.measures["bone_share"] = round(share, 4)
    if share < MIN_BONE_SHARE:
        report.add("fail", f"a {kind} without bone: {100 * share:.1f} % of the specimen labelled bone")


def _check_class_shares(report: QualityReport, labels: np.ndarray, segmentation: dict) -> None:
    codes = [int(c) for c in segmentation.get("class_codes", [])]
    weights = np.asarray(segmentation.get("weights", []), float)
    if not codes or len(codes) != len(weights):
        return
    counts = bincount(labels, max(max(codes), max(L.NAMES)) + 1).astype(float)
    shares = counts / max(counts.sum(), 1.0)
    relative, absolute = CLASS_SHARE_TOLERANCE
    weights = weights / max(weights.sum(), 1e-12)
    groups = {}  # a class alone, or the context group it belongs to
    for code, weight in zip(codes, weights):
        group = next((g for g in CONTEXT_GROUPS if code in g), (code,))
        members = (
            group if len(group) == 1 else tuple(c for c in group if c in codes or c == L.PULP or c == L.SOFT_TISSUE)
        )
        entry = groups.setdefault(members, 0.0)
        groups[members] = entry + float(weight)
    found = {}
    for members, weight in groups.items():
        share = float(sum(shares[c] for c in members))
        name = "+".join(L.NAMES.get(c, str(c)) for c in members)
        found[name] = {"labels": round(share, 4), "mixture": round(weight, 4)}
        if abs(share - weight) > max(absolute, relative * weight):
            report.add(
                "warn",
                f"{name}: {100 * share:.1f} % of the voxels labelled, the histogram fit gives {100 * weight:.1f} %",
            )
    report.measures["class_shares"] = found
