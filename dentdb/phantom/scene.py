"""The solid geometry of a specimen in LPS mm: posed teeth plus bone, wax, stone and metal.

:class:`Scene` answers "which tissue (label code) and which tooth is at these points", the single
question that both the voxel-centre truth labels and the partial-volume supersampling ask.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import labels as L
from .anatomy import ToothShape
from .sdf import rounded_box

__all__ = ["Scene", "PosedTooth", "Arch", "affine_points"]


def affine_points(p: np.ndarray, m: np.ndarray, t=None) -> np.ndarray:
    """``p @ m.T + t`` for tall ``(N, 3)`` arrays (einsum: about 3x faster than a matmul there)."""
    out = np.einsum("ij,kj->ik", p, m)
    if t is not None:
        out += t
    return out


@dataclass
class PosedTooth:
    """One tooth placed in LPS: ``pose`` maps tooth-frame homogeneous points to LPS."""

    shape: ToothShape
    pose: np.ndarray
    index: int

    def to_frame(self, points_lps: np.ndarray) -> np.ndarray:
        r, t = self.pose[:3, :3], self.pose[:3, 3]
        return affine_points(points_lps - t, r.T)

    def to_lps(self, points_frame: np.ndarray) -> np.ndarray:
        return affine_points(points_frame, self.pose[:3, :3], self.pose[:3, 3])

    def aabb(self, margin: float) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.shape.bounds(margin)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        c = self.to_lps(corners)
        return c.min(axis=0), c.max(axis=0)


_TOOTH_CLEARANCE_MM = 1.0


@dataclass
class Arch:
    """A dental arch curve ``y = c x^2`` (LPS mm; +y posterior) at the height of the CEJ plane.

    Points are described by their signed lateral offset ``s`` from the curve (positive buccal, i.e.
    outside the arch) and arc length ``u`` from the midline (positive towards +x, patient left).
    """

    curvature: float
    centre: np.ndarray  # LPS of the curve vertex (midline, incisors)
    rotation: np.ndarray  # arch frame -> LPS (identity for lower, 180 deg about y for upper)

    def arc_length(self, x: np.ndarray) -> np.ndarray:
        c = self.curvature
        return 0.5 * x * np.sqrt(1 + 4 * c * c * x * x) + np.arcsinh(2 * c * x) / (4 * c)

    def x_at(self, u: np.ndarray) -> np.ndarray:
        xs = np.linspace(-80, 80, 16001)
        return np.interp(u, self.arc_length(xs), xs)

    def frame_at(self, u: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Point on the curve and unit tangent (+u) and buccal normal, in the arch frame."""
        x = float(self.x_at(u))
        c = self.curvature
        n = np.hypot(1.0, 2 * c * x)
        tangent = np.array([1.0, 2 * c * x, 0.0]) / n
        buccal = np.array([2 * c * x, -1.0, 0.0]) / n
        return np.array([x, c * x * x, 0.0]), tangent, buccal

    def to_arch(self, points_lps: np.ndarray) -> np.ndarray:
        return affine_points(points_lps - self.centre, self.rotation.T)

    def coordinates(self, points_lps: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(s, u, z)`` of points: lateral offset, arc length of the nearest curve point, height."""
        q = self.to_arch(points_lps)
        px, py = q[:, 0], q[:, 1]
        c = self.curvature
        # nearest curve point: the outer root of 2c^2 x^3 + (1 - 2 c py) x - px = 0 (the one of the
        # sign of px). Newton started beyond it, where the cubic is convex, converges monotonically.
        side = np.where(px >= 0, 1.0, -1.0)
        x = px + side * np.sqrt(np.maximum(py, 0.0) / c) + side
        a, b = 2 * c * c, 1 - 2 * c * py
        for _ in range(7):
            x2 = x * x
            x -= ((a * x2 + b) * x - px) / np.maximum(3 * a * x2 + b, 1e-9)
        dist = np.hypot(px - x, py - c * x * x)
        s = np.where(py < c * px * px, dist, -dist)
        return s, self.arc_length(x), q[:, 2]


def _rounded_rect_2d(a: np.ndarray, b: np.ndarray, half_a: float, b0: float, b1: float, r: float) -> np.ndarray:
    """Exact 2-D signed distance to a rounded rectangle ``|a| <= half_a``, ``b0 <= b <= b1``."""
    qa = np.abs(a) - (half_a - r)
    qb = np.abs(b - 0.5 * (b0 + b1)) - (0.5 * (b1 - b0) - r)
    outside = np.hypot(np.maximum(qa, 0), np.maximum(qb, 0))
    return outside + np.minimum(np.maximum(qa, qb), 0) - r


@dataclass
class Scene:
    """Solids of one specimen. Label precedence: wax < stone < gingiva < bone < PDL < tooth < metal.

    Parameters
    ----------
    teeth : list of PosedTooth
    wax : tuple or None
        Rounded box ``(centre, half_extent, radius)`` in LPS of the wax base.
    bone_box : tuple or None
        Rounded box of a bone block (LPS).
    arch : Arch or None
        Arch of a jaw or cast.
    arch_bone : tuple or None
        ``(half_width, z_bottom, z_crest, radius, u_min, u_max)`` cross-section of jaw bone.
    gingiva_mm : float
        Thickness of soft tissue over jaw bone (0 = none).
    stone : tuple or None
        ``(ridge, plate)`` cross-sections ``(half_width, z0, z1, radius)`` of a cast, plus arc range.
    cortical_mm, pdl_mm, lamina_dura_mm : float
        Cortical shell, PDL and socket-wall (lamina dura, cortical) thicknesses.
    field_step : float
        Grid step (mm) of the sampled tooth functions (:class:`~dentdb.phantom.anatomy.ToothField`).
    metal : list
        ``(tooth_index, kind, centre_tooth_frame, half_extent, radius)`` rounded boxes/spheres.
    """

    teeth: list
    wax: tuple | None = None
    bone_box: tuple | None = None
    arch: Arch | None = None
    arch_bone: tuple | None = None
    gingiva_mm: float = 0.0
    stone: tuple | None = None
    cortical_mm: float = 1.2
    pdl_mm: float = 0.25
    lamina_dura_mm: float = 0.3
    metal: list = field(default_factory=list)
    field_step: float = 0.1

    # ---- component distances (LPS points) ----
    def wax_distance(self, p: np.ndarray) -> np.ndarray:
        return rounded_box(p, *self.wax) if self.wax is not None else np.full(len(p), np.inf)

    def bone_envelope(self, p: np.ndarray, arch_coords=None) -> np.ndarray:
        """Signed distance to the bone block or jaw bone before the sockets are cut."""
        if self.bone_box is not None:
            return rounded_box(p, *self.bone_box)
        if self.arch is not None and self.arch_bone is not None:
            half, z0, z1, r, u0, u1 = self.arch_bone
            s, u, z = self.arch.coordinates(p) if arch_coords is None else arch_coords
            d = _rounded_rect_2d(s, z, half, z0, z1, r)
            return np.maximum(d, np.maximum(u0 - u, u - u1))
        return np.full(len(p), np.inf)

    def stone_distance(self, p: np.ndarray) -> np.ndarray:
        """Ridge (gingiva) plus base plate of a cast; the crowns are added per tooth."""
        if self.stone is None:
            return np.full(len(p), np.inf)
        ridge, plate, (u0, u1) = self.stone
        s, u, z = self.arch.coordinates(p)
        ends = np.maximum(u0 - u, u - u1)
        d_ridge = np.maximum(_rounded_rect_2d(s, z, *ridge), ends)
        d_plate = np.maximum(_rounded_rect_2d(s, z, *plate), ends - 2.0)
        return np.minimum(d_ridge, d_plate)

    def metal_distance(self, tooth: PosedTooth, q: np.ndarray) -> np.ndarray:
        d = np.full(len(q), np.inf)
        for index, kind, centre, half, radius in self.metal:
            if index != tooth.index:
                continue
            if kind == "restoration":
                d = np.minimum(d, np.linalg.norm(q - centre, axis=1) - radius)
            elif kind == "post":  # a cylinder along the tooth axis, half-length half[2]
                dq = q - centre
                d = np.minimum(d, np.maximum(np.hypot(dq[:, 0], dq[:, 1]) - radius, np.abs(dq[:, 2]) - half[2]))
            elif kind == "crown":  # the enamel cap replaced (classify does it); no solid of its own
                continue
            else:
                d = np.minimum(d, rounded_box(q, centre, half, radius))
        return d

    # ---- classification ----
    def classify(self, p: np.ndarray, clearance: bool = False):
        """Label code (uint8) and tooth instance (uint16, 0 none) at LPS points ``(N, 3)``.

        With ``clearance=True`` also returns a lower bound (mm, capped at 1 mm) on the distance from
        each point to the nearest interface between labels, so a caller can skip regions that are
        certainly pure.
        """
        n = len(p)
        lab = np.zeros(n, dtype=np.uint8)
        inst = np.zeros(n, dtype=np.uint16)
        clear = np.full(n, np.inf)
        if self.wax is not None:
            d_wax = self.wax_distance(p)
            lab[d_wax < 0] = L.BASE
            np.minimum(clear, np.abs(d_wax), out=clear)
        stone = self.stone is not None
        if stone:
            d_stone = self.stone_distance(p)
            lab[d_stone < 0] = L.STONE
            np.minimum(clear, np.abs(d_stone), out=clear)
        has_bone = self.bone_box is not None or self.arch_bone is not None
        arch_coords = self.arch.coordinates(p) if self.arch_bone is not None else None
        bone_env = self.bone_envelope(p, arch_coords) if has_bone else None
        if has_bone:
            if self.gingiva_mm > 0:
                lab[(bone_env < self.gingiva_mm) & (arch_coords[2] < 0.5)] = L.SOFT_TISSUE
                np.minimum(
                    clear, np.minimum(np.abs(bone_env - self.gingiva_mm), np.abs(arch_coords[2] - 0.5)), out=clear
                )
            inside = bone_env < 0
            lab[inside] = L.TRABECULAR_BONE
            lab[inside & (bone_env > -self.cortical_mm)] = L.CORTICAL_BONE
            np.minimum(clear, np.minimum(np.abs(bone_env), np.abs(bone_env + self.cortical_mm)), out=clear)
        best = np.full(n, np.inf)
        top_level = self.pdl_mm + self.lamina_dura_mm if has_bone else 0.0
        margin = top_level + _TOOTH_CLEARANCE_MM + 3.0 * bool(self.metal)
        # tooth surfaces lie at least _TOOTH_CLEARANCE_MM inside each tooth's box, so points outside
        # every box need no tooth evaluation; clearance is reported capped at that value
        np.minimum(clear, _TOOTH_CLEARANCE_MM, out=clear)
        # candidates per tooth by a binary search on x instead of a box test of every point
        x_order = np.argsort(p[:, 0], kind="stable")
        x_sorted = p[x_order, 0]
        for tooth in self.teeth:
            lo, hi = tooth.aabb(margin)
            cand = x_order[np.searchsorted(x_sorted, lo[0]) : np.searchsorted(x_sorted, hi[0], side="right")]
            pc = p[cand]
            sel = cand[(pc[:, 1] >= lo[1]) & (pc[:, 1] <= hi[1]) & (pc[:, 2] >= lo[2]) & (pc[:, 2] <= hi[2])]
            if len(sel) == 0:
                continue
            q = tooth.to_frame(p[sel])
            tf = tooth.shape.field(self.field_step)
            d = tf.outer(q)
            c = np.abs(d)
            if has_bone:
                in_bone = bone_env[sel] < 0
                free = ~np.isin(lab[sel], L.TOOTH_CLASSES + (L.METAL,))
                socket = in_bone & free & (d >= 0)
                lab[sel[socket & (d < top_level)]] = L.CORTICAL_BONE
                lab[sel[socket & (d < self.pdl_mm)]] = L.SOFT_TISSUE
                c = np.minimum(c, np.minimum(np.abs(d - self.pdl_mm), np.abs(d - top_level)))
            mine = (d < 0) & (d < best[sel])
            if stone:
                # a cast shows only the crowns above the ridge; they are stone too
                mine &= (d_stone[sel] >= 0) & (q[:, 2] > -2.0)
                c = np.minimum(c, np.abs(q[:, 2] + 2.0))
                idx = sel[mine]
                lab[idx] = L.STONE
            else:
                idx = sel[mine]
                qm = q[mine]
                tissue = np.full(len(idx), L.ENAMEL, dtype=np.uint8)
                core = tf.core(qm)
                tissue[core < 0] = L.DENTINE
                pulp = np.full(len(idx), np.inf)
                pulp[core < 0] = tf.pulp(qm[core < 0])
                tissue[pulp < 0] = L.PULP
                if any(kind == "crown" for i, kind, *_ in self.metal if i == tooth.index):
                    tissue[tissue == L.ENAMEL] = L.METAL  # a full-coverage crown over the dentine
                lab[idx] = tissue
                # the enamel offset steepens near the CEJ: a conservative Lipschitz factor of 3
                c[mine] = np.minimum(c[mine], np.minimum(np.abs(core) / 3.0, np.abs(pulp)))
            inst[idx] = tooth.index
            best[idx] = d[mine]
            if self.metal:
                dm = self.metal_distance(tooth, q)
                hit = dm < 0
                if any(kind in ("restoration", "post") for i, kind, *_ in self.metal if i == tooth.index):
                    # a filling or a post replaces tooth substance only
                    hit &= d < 0
                lab[sel[hit]] = L.METAL
                c = np.minimum(c, np.abs(dm))
            clear[sel] = np.minimum(clear[sel], c)
        if clearance:
            return lab, inst, clear
        return lab, inst

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """LPS bounding box of every solid."""
        los, his = [], []
        for t in self.teeth:
            lo, hi = t.aabb(self.pdl_mm + 1.0)
            los.append(lo)
            his.append(hi)
        for box in (self.wax, self.bone_box):
            if box is not None:
                los.append(box[0] - box[1])
                his.append(box[0] + box[1])
        if self.arch is not None:
            half = 0.0
            zs = []
            if self.arch_bone is not None:
                half = max(half, self.arch_bone[0] + self.gingiva_mm)
                zs += [self.arch_bone[1], self.arch_bone[2] + self.gingiva_mm]
                u0, u1 = self.arch_bone[4], self.arch_bone[5]
            if self.stone is not None:
                ridge, plate, (u0, u1) = self.stone
                half = max(half, ridge[0], plate[0])
                zs += [ridge[1], ridge[2], plate[1], plate[2]]
            us = np.linspace(u0 - 2, u1 + 2, 200)
            pts = []
            for u in us:
                c, _, b = self.arch.frame_at(u)
                for sgn in (-1, 1):
                    for z in (min(zs), max(zs)):
                        pts.append(c + sgn * half * b + np.array([0, 0, z]))
            pts = np.asarray(pts) @ self.arch.rotation.T + self.arch.centre
            los.append(pts.min(axis=0))
            his.append(pts.max(axis=0))
        return np.min(los, axis=0), np.max(his, axis=0)
