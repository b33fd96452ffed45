"""The image volume every stage passes along: voxels plus their place in DICOM patient space.

Conventions (those of ITK/SimpleITK, so volumes round-trip through them unchanged):

* ``array`` is indexed ``[k, j, i]`` = ``[slice, row, column]``.
* ``spacing`` is ``(di, dj, dk)`` in mm: column spacing, row spacing, slice spacing.
* ``origin`` is the LPS position (mm) of the centre of voxel ``[0, 0, 0]``.
* ``direction`` is a 3x3 matrix whose *columns* are the unit LPS directions of the i, j, k axes.

A voxel centre ``(i, j, k)`` lies at ``origin + direction @ (spacing * (i, j, k))``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Volume"]


@dataclass
class Volume:
    """A 3-D scan in DICOM patient coordinates (LPS, mm).

    Parameters
    ----------
    array : ndarray, shape (nk, nj, ni)
        Voxel values (rescaled gray values, float32 for CT).
    spacing : tuple of 3 floats
        ``(di, dj, dk)`` voxel size in mm along columns, rows and slices.
    origin : tuple of 3 floats
        LPS position in mm of the centre of voxel ``[0, 0, 0]``.
    direction : ndarray, shape (3, 3)
        Columns are the unit LPS direction vectors of the i, j and k axes.
    header : dict
        Non-identifying facts about the source (modality, manufacturer, ...).
    """

    array: np.ndarray
    spacing: tuple[float, float, float]
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    direction: np.ndarray = field(default_factory=lambda: np.eye(3))
    header: dict = field(default_factory=dict)

    def __post_init__(self):
        self.spacing = tuple(float(s) for s in self.spacing)
        self.origin = tuple(float(o) for o in self.origin)
        self.direction = np.asarray(self.direction, dtype=float).reshape(3, 3)
        if self.array.ndim != 3:
            raise ValueError(f"a Volume needs a 3-D array, got shape {self.array.shape}")
        if min(self.spacing) <= 0:
            raise ValueError(f"voxel spacing must be positive, got {self.spacing}")

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.array.shape

    @property
    def voxel_volume(self) -> float:
        """Volume of one voxel in mm^3."""
        return float(np.prod(self.spacing))

    @property
    def affine(self) -> np.ndarray:
        """4x4 matrix mapping homogeneous ``(i, j, k, 1)`` to LPS mm."""
        a = np.eye(4)
        a[:3, :3] = self.direction * np.asarray(self.spacing)[None, :]
        a[:3, 3] = self.origin
        return a

    def index_to_lps(self, ijk: np.ndarray) -> np.ndarray:
        """Map continuous indices ``(..., 3)`` in ``(i, j, k)`` order to LPS mm."""
        ijk = np.asarray(ijk, dtype=float)
        return ijk @ (self.direction * np.asarray(self.spacing)[None, :]).T + np.asarray(self.origin)

    def lps_to_index(self, xyz: np.ndarray) -> np.ndarray:
        """Map LPS mm points ``(..., 3)`` to continuous ``(i, j, k)`` indices."""
        xyz = np.asarray(xyz, dtype=float) - np.asarray(self.origin)
        m = self.direction * np.asarray(self.spacing)[None, :]
        return np.linalg.solve(m, xyz.reshape(-1, 3).T).T.reshape(xyz.shape)

    def with_array(self, array: np.ndarray) -> "Volume":
        """A volume on the same grid holding other voxel values (labels, masks, ...)."""
        return Volume(array, self.spacing, self.origin, self.direction.copy(), dict(self.header))
