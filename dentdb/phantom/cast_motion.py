"""Phantom cast pairs whose per-tooth motions are known exactly.

Built on :func:`~dentdb.phantom.specimen.make_specimen` (kind ``"mold"``) and the specimen's
:class:`~dentdb.phantom.scene.Scene`:

* ``moves=None``: the phantom's own orthodontic repair, a pre- and a post-repair cast of one
  subject (the post arch keeps 20 % of the malalignment); the true motion of tooth k is
  ``pose_post[k] @ inv(pose_pre[k])``;
* ``moves={fdi: (translation, rotation)}``: the pre cast with chosen teeth re-posed (the voxels
  those teeth covered or now cover are classified again), e.g. one tooth 1 mm / 5 deg;
* ``rescan=True`` (with ``moves={}`` for no motion): the post cast is the same cast scanned again
  on a rotated voxel grid, so its voxels sample the stone afresh.

``placement`` puts the post cast somewhere else in the scanner (a rigid map of its geometry).
Motions are 4x4 matrices in the pre cast's LPS frame (mm); :meth:`CastPair.truth` writes them,
with the FDI number of each phantom tooth, as the truth JSON of the pair.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .. import labels as L
from ..casts import Cast, fdi_number, positions_outward
from .scene import PosedTooth
from .specimen import Specimen, make_specimen

__all__ = ["CastPair", "make_cast_pair", "phantom_fdi", "motion_error"]


def phantom_fdi(specimen: Specimen) -> dict:
    """FDI number of every tooth of a phantom arch: ``{tooth index: fdi}``.

    The side comes from the tooth's place in LPS (+x is the patient's left; phantom arches are
    built in anatomical orientation), the position from its type counted out from the midline.
    """
    jaw = specimen.subject["jaw"]
    out = {}
    for side, sign in (("right", -1.0), ("left", 1.0)):
        members = sorted((t for t in specimen.teeth if sign * t.pose[0, 3] > 0),
                         key=lambda t: abs(t.pose[0, 3]))
        for t, position in zip(members, positions_outward([t.tooth_type for t in members])):
            out[t.index] = fdi_number(jaw, side, position)
    return out


def motion_error(estimate: np.ndarray, truth: np.ndarray, centre: np.ndarray) -> tuple[float, float]:
    """(translation error at ``centre`` in mm, rotation error in degrees) of two rigid motions."""
    moved = lambda m: m[:3, :3] @ centre + m[:3, 3]  # noqa: E731 - one line, used twice
    turn = Rotation.from_matrix(estimate[:3, :3] @ truth[:3, :3].T).magnitude()
    return float(np.linalg.norm(moved(estimate) - moved(truth))), float(np.degrees(turn))


def _rigid(translation, rotation_deg, centre) -> np.ndarray:
    """Rotation by the rotation vector ``rotation_deg`` (LPS, deg) about ``centre``, then the shift."""
    r = Rotation.from_rotvec(np.radians(np.asarray(rotation_deg, dtype=float))).as_matrix()
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = np.asarray(centre) - r @ np.asarray(centre) + np.asarray(translation, dtype=float)
    return m


@dataclass
class CastPair:
    """Two phantom casts of one arch with the true motion of every tooth.

    Attributes
    ----------
    pre, post : Cast
    motions : dict
        FDI -> (4, 4) true motion pre -> post in the pre cast's LPS frame (mm).
    placement : ndarray (4, 4)
        Where the post cast sits in the scanner relative to the pre cast (pre LPS -> post LPS).
    pre_specimen, post_specimen : Specimen
        ``post_specimen`` is None when the post cast re-poses the pre cast's teeth.
    how : str
        ``"repair"``, ``"moves"`` or ``"rescan"``.
    """

    pre: Cast
    post: Cast
    motions: dict
    placement: np.ndarray
    pre_specimen: Specimen = field(repr=False)
    post_specimen: Specimen | None = field(repr=False)
    how: str

    def truth(self) -> dict:
        """JSON-ready truth: the motions per FDI (pre LPS frame, mm) and how the pair was made."""
        fdi = phantom_fdi(self.pre_specimen)
        teeth = [{"fdi": fdi[t.index], "index": t.index, "tooth_type": t.tooth_type,
                  "motion": self.motions[fdi[t.index]].tolist(), "pose_pre": t.pose.tolist()}
                 for t in self.pre_specimen.teeth]
        return {"how": self.how, "subject": self.pre.subject, "jaw": self.pre.jaw,
                "frame": "pre cast LPS, mm", "placement": self.placement.tolist(),
                "pre_arguments": self.pre_specimen.params["arguments"],
                "post_arguments": None if self.post_specimen is None else self.post_specimen.params["arguments"],
                "teeth": teeth}

    def write_truth(self, path) -> Path:
        """Write :meth:`truth` as JSON to ``path``."""
        path = Path(path)
        path.write_text(json.dumps(self.truth(), indent=1, default=lambda v: np.asarray(v).tolist()))
        return path


def _cast(specimen: Specimen, labels: np.ndarray, affine: np.ndarray, repair: str) -> Cast:
    s = specimen.subject
    return Cast(mask=labels == L.STONE, affine=affine, jaw=s["jaw"], subject=s["subject"], repair=repair,
                tooth_types=list(s["tooth_types"]), specimen_kind="mold")


def _repose(specimen: Specimen, moves: dict) -> tuple[np.ndarray, dict]:
    """Labels of the specimen's cast with the teeth in ``moves`` re-posed, and their motions."""
    fdi = phantom_fdi(specimen)
    scene = specimen.scene
    by_fdi = {fdi[t.index]: t for t in scene.teeth}
    unknown = sorted(set(moves) - set(by_fdi))
    if unknown:
        raise ValueError(f"moves name teeth {unknown} that the arch does not have ({sorted(by_fdi)})")
    motions = {f: np.eye(4) for f in by_fdi}
    teeth = []
    for t in scene.teeth:
        f = fdi[t.index]
        if f in moves:
            translation, rotation_deg = moves[f]
            motions[f] = _rigid(translation, rotation_deg, t.pose[:3, 3])
            t = PosedTooth(t.shape, motions[f] @ t.pose, t.index)
        teeth.append(t)
    moved_scene = replace(scene, teeth=teeth)
    labels = specimen.labels.copy()
    vol = specimen.volume
    # only voxels in the boxes of the moved teeth (before and after) can change label
    for t_old, t_new in zip(scene.teeth, teeth):
        if t_old is t_new:
            continue
        los, his = zip(t_old.aabb(1.0), t_new.aabb(1.0))
        corners = np.array([[x, y, z] for x in (min(los[0][0], los[1][0]), max(his[0][0], his[1][0]))
                            for y in (min(los[0][1], los[1][1]), max(his[0][1], his[1][1]))
                            for z in (min(los[0][2], los[1][2]), max(his[0][2], his[1][2]))])
        ijk = (corners - vol.origin) @ np.linalg.inv(vol.direction * np.asarray(vol.spacing)).T
        lo = np.clip(np.floor(ijk.min(axis=0)).astype(int), 0, None)
        hi = np.minimum(np.ceil(ijk.max(axis=0)).astype(int) + 1, vol.shape[::-1])
        grid = np.stack(np.meshgrid(*(np.arange(a, b) for a, b in zip(lo, hi)), indexing="ij"), -1)
        pts = vol.origin + grid.reshape(-1, 3) @ (vol.direction * np.asarray(vol.spacing)).T
        lab, _ = moved_scene.classify(pts)
        labels[lo[2]:hi[2], lo[1]:hi[1], lo[0]:hi[0]] = lab.reshape(grid.shape[:3]).transpose(2, 1, 0)
    return labels, motions


def make_cast_pair(subject_seed: int, jaw: str = "lower", spacing: float = 0.4, seed: int | None = None,
                   moves: dict | None = None, rescan: bool = False, placement=None,
                   pre: Specimen | None = None, **specimen_kwargs) -> CastPair:
    """A pre/post pair of phantom casts of one arch with exact per-tooth motions.

    Parameters
    ----------
    subject_seed : int
        The subject (teeth, arch, malalignment).
    jaw : {"lower", "upper"}
    spacing : float
        Isotropic voxel size (mm).
    seed : int, optional
        Specimen seed of the pre cast (default ``2 * subject_seed``); the post cast uses ``seed + 1``.
    moves : dict, optional
        ``{fdi: (translation_mm (3,), rotation_deg (3,))}``, LPS vectors, the rotation (a rotation
        vector in degrees) about the tooth's origin on its cervical plane. None: the phantom's repair.
    rescan : bool
        With ``moves``: the post cast is the (moved) cast scanned again on a voxel grid turned by
        about 20 deg; only ``moves={}`` is possible then (the phantom scans only its own poses).
    placement : (4, 4) array, optional
        Rigid map of the post cast's place in the scanner (pre LPS -> post LPS); identity if None.
    pre : Specimen, optional
        A pre cast already made with these arguments (several pairs from one cast).
    **specimen_kwargs
        Passed to :func:`make_specimen` (noise_sigma, tooth_types, ...).

    Returns
    -------
    CastPair
    """
    seed = 2 * subject_seed if seed is None else int(seed)
    common = dict(kind="mold", jaw=jaw, subject_seed=subject_seed, spacing=(spacing,) * 3, **specimen_kwargs)
    if pre is None:
        pre = make_specimen(seed=seed, repair="pre", **common)
    elif pre.params["kind"] != "mold" or pre.params["repair"] != "pre":
        raise ValueError("pre must be a pre-repair phantom cast (kind 'mold')")
    place = np.eye(4) if placement is None else np.asarray(placement, dtype=float)
    fdi = phantom_fdi(pre)
    if moves is None:
        post = make_specimen(seed=seed + 1, repair="post", **common)
        labels = post.labels
        affine = post.volume.affine
        motions = {fdi[a.index]: b.pose @ np.linalg.inv(a.pose) for a, b in zip(pre.teeth, post.teeth)}
        how = "repair"
    elif rescan:
        if moves:
            raise ValueError("rescan=True scans the phantom's own poses: moves must be {}")
        turn = Rotation.from_rotvec(np.radians([8.0, -12.0, 15.0])).as_matrix()
        post = make_specimen(seed=seed + 1, repair="pre", direction=turn, **common)
        labels, affine = post.labels, post.volume.affine
        motions = {f: np.eye(4) for f in fdi.values()}
        how = "rescan"
    else:
        post = None
        labels, motions = _repose(pre, moves)
        affine = pre.volume.affine
        how = "moves"
    return CastPair(pre=_cast(pre, pre.labels, pre.volume.affine, "pre"),
                    post=_cast(pre, labels, place @ affine, "post"), motions=motions, placement=place,
                    pre_specimen=pre, post_specimen=post, how=how)
