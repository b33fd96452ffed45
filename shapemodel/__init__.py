"""shapemodel: statistical shape models of teeth and jaws.

Rigid alignment (``shapemodel.align``), dense correspondence (``shapemodel.correspond``), Monge-patch
height maps (``shapemodel.monge``), PCA / 2D-PCA / (2D)^2PCA priors in scikit-learn style
(``shapemodel.pca``, ``shapemodel.pca2d``), their evaluation (``shapemodel.metrics``) and prior files,
including statismo-compatible HDF5 (``shapemodel.io``).
"""
from .io import load_prior, read_statismo, write_prior, write_statismo_model
from .pca import PCAShapeModel
from .pca2d import TwoDPCAShapeModel, TwoSidedTwoDPCAShapeModel

__all__ = [
    "PCAShapeModel",
    "TwoDPCAShapeModel",
    "TwoSidedTwoDPCAShapeModel",
    "load_prior",
    "read_statismo",
    "write_prior",
    "write_statismo_model",
]
