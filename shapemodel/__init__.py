"""shapemodel: statistical shape models of teeth and jaws.

Rigid alignment (``shapemodel.align``), dense correspondence (``shapemodel.correspond``), Monge-patch
height maps (``shapemodel.monge``), anatomical landmarks (``shapemodel.landmarks``), PCA / 2D-PCA /
(2D)^2PCA priors as scikit-learn estimators (``shapemodel.pca``, ``shapemodel.pca2d``), their
evaluation (``shapemodel.metrics``), prior files (``shapemodel.io``) and statismo-compatible HDF5
(``shapemodel.statismo``).

The names below are imported on first use (PEP 562): open3d, trimesh and scikit-learn take
seconds to import, and reading a prior file needs none of them.
"""
from __future__ import annotations

import importlib

# public name -> the submodule that defines it
_LAZY_NAMES = {
    "GroupAlignment": "align", "Registration": "align", "align_group": "align", "moment_frame": "align",
    "rigid_register": "align",
    "correspond": "correspond", "correspond_group": "correspond", "tps_image_to_surface": "correspond",
    "transfer_points": "correspond",
    "surface_distances": "distances",
    "load_prior": "io", "write_prior": "io",
    "detect_landmarks": "landmarks", "read_landmarks": "landmarks", "write_landmarks": "landmarks",
    "expected_landmarks": "landmarks", "match_names": "landmarks",
    "MissingLandmarksWarning": "landmarks",
    "HeightMap": "monge", "height_map": "monge", "height_map_to_mesh": "monge",
    "PCAShapeModel": "pca",
    "TwoDPCAShapeModel": "pca2d", "TwoSidedTwoDPCAShapeModel": "pca2d",
    "read_statismo": "statismo", "write_statismo_model": "statismo",
}

__all__ = sorted(_LAZY_NAMES)


def __getattr__(name):
    if name not in _LAZY_NAMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_LAZY_NAMES[name]}", __name__), name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY_NAMES))
