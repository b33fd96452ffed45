"""shapemodel: statistical shape models of teeth and jaws.

Rigid alignment (``shapemodel.align``), dense correspondence (``shapemodel.correspond``), Monge-patch
height maps (``shapemodel.monge``), anatomical landmarks (``shapemodel.landmarks``), PCA / 2D-PCA /
(2D)^2PCA priors in scikit-learn style (``shapemodel.pca``, ``shapemodel.pca2d``), their evaluation
(``shapemodel.metrics``) and prior files, including statismo-compatible HDF5 (``shapemodel.io``).
"""
from .align import GroupAlignment, Registration, align_group, moment_frame, rigid_register
from .correspond import correspond, correspond_group, tps_image_to_surface, transfer_points
from .distances import surface_distances
from .io import load_prior, read_statismo, write_prior, write_statismo_model
from .landmarks import detect_landmarks, read_landmarks, write_landmarks
from .monge import HeightMap, height_map, height_map_to_mesh
from .pca import PCAShapeModel
from .pca2d import TwoDPCAShapeModel, TwoSidedTwoDPCAShapeModel

__all__ = [
    "GroupAlignment",
    "HeightMap",
    "PCAShapeModel",
    "Registration",
    "TwoDPCAShapeModel",
    "TwoSidedTwoDPCAShapeModel",
    "align_group",
    "correspond",
    "correspond_group",
    "detect_landmarks",
    "height_map",
    "height_map_to_mesh",
    "load_prior",
    "moment_frame",
    "read_landmarks",
    "read_statismo",
    "rigid_register",
    "surface_distances",
    "tps_image_to_surface",
    "transfer_points",
    "write_landmarks",
    "write_prior",
    "write_statismo_model",
]
