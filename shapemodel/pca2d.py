"""2D-PCA (chapter VII, eq. 46-50 of the source) and two-sided (2D)^2PCA shape models of height maps.

Dimensions, for M height maps U_i of n rows x m columns:

- mean-offset maps Uhat_i = U_i - Ubar;
- image covariance G = (1/M) sum_i Uhat_i^T Uhat_i, m x m (eq. 46);
- B = [b_1 ... b_K], m x K, the K leading eigenvectors of G as COLUMNS;
- feature matrices Y_i = Uhat_i B, n x K. The dissertation writes ``Y_i = U_i B^T`` with the b_k
  stacked as rows; with B as columns the product that type-checks is ``U_i B``, and we project the
  mean-offset maps so that Ubar stays the model mean;
- a conventional PCA on the vectorised Y_i gives L modes D_l (n x K) with variances lambda_l
  (eq. 47-48); a feature matrix maps back to a height map as Y B^T (eq. 49).

The final height-map modes are D_l B^T. Because B has orthonormal columns they are orthonormal
(<D_l B^T, D_k B^T> = <D_l, D_k>), so the model is the linear Gaussian model of eq. 50,
u = Ubar + sum_l alpha_l sqrt(lambda_l) D_l B^T, with the interface of :class:`PCAShapeModel`.

(2D)^2PCA adds the row-side covariance G_row = (1/M) sum_i Uhat_i Uhat_i^T (n x n) and its leading
eigenvectors A (n x K_rows): features C_i = A^T Uhat_i B (K_rows x K), maps back as A C B^T.

Pixels outside the model mask carry no data: their mean offset is set to zero before G is formed
(they add nothing to G) and when a map is projected, and the model returns NaN there. The modes
D_l B^T are orthonormal over the whole grid and may be non-zero outside the mask.
"""
from __future__ import annotations

import numpy as np
from scipy import linalg

from .pca import LinearShapeModel, PCAShapeModel, choose_n_components
from .training import prepare_training_data


def leading_eigenvectors(matrix, count):
    """Eigenvalues (all, descending) and the ``count`` leading eigenvectors (columns) of a symmetric matrix."""
    eigenvalues, eigenvectors = linalg.eigh(matrix)
    order = np.argsort(eigenvalues)[::-1]
    return eigenvalues[order], eigenvectors[:, order[:count]]


class TwoDPCAShapeModel(LinearShapeModel):
    """2D-PCA height-map model (eq. 46-50): column projection B, then PCA on the feature matrices.

    Parameters
    ----------
    k : int
        Number K of leading eigenvectors of the image covariance G (the source uses K = 10);
        clipped to the number of columns m.
    n_components : None, int or float
        Final modes L: None all non-zero, an int that many, a float the fewest modes explaining
        that fraction of the total variance of the training height maps.
    min_valid_fraction, fill, fill_modes :
        Missing-data handling, see :func:`shapemodel.training.prepare_training_data`.

    Fitted attributes (besides those of :class:`LinearShapeModel`)
    --------------------------------------------------------------
    column_basis_ : (m, K) B, orthonormal columns.
    column_eigenvalues_ : (m,) eigenvalues of G, descending.
    feature_components_ : (L, n_rows_features, K) modes D_l of the feature matrices.
    row_basis_ : None here; (n, K_rows) A for :class:`TwoSidedTwoDPCAShapeModel`.
    """

    model_type = "2dpca"

    def __init__(self, k=10, n_components=None, *, min_valid_fraction=1.0, fill="mean", fill_modes=3):
        self.k = k
        self.n_components = n_components
        self.min_valid_fraction = min_valid_fraction
        self.fill = fill
        self.fill_modes = fill_modes

    def _row_basis(self, offsets):
        """Row-side projection A (n x K_rows), or None for one-sided 2D-PCA."""
        return None

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.two_d_array = False  # a stack of height maps (M, n, m), not a data matrix
        tags.input_tags.three_d_array = True
        return tags

    @classmethod
    def from_arrays(cls, mean, components, explained_variance, *, column_basis, column_eigenvalues,
                    feature_components, row_basis=None, **fitted):
        """A fitted model from its arrays: those of :meth:`LinearShapeModel.from_arrays` (``fitted``)
        and the 2D-PCA bases B (``column_basis``), the eigenvalues of G, the feature-matrix modes D_l
        and, for (2D)^2PCA, A (``row_basis``)."""
        model = super().from_arrays(mean, components, explained_variance, **fitted)
        model.column_basis_ = np.asarray(column_basis, dtype=np.float64)
        model.column_eigenvalues_ = np.asarray(column_eigenvalues, dtype=np.float64)
        model.feature_components_ = np.asarray(feature_components, dtype=np.float64)
        model.row_basis_ = None if row_basis is None else np.asarray(row_basis, dtype=np.float64)
        return model

    def fit(self, X, y=None, *, masks=None):
        """Fit on height maps ``X`` (M, n, m), optionally with validity ``masks``; returns self.

        ``y`` is ignored (scikit-learn's transformer signature).
        """
        X = self._training_array(X, y)
        if X.ndim != 3:
            raise ValueError(f"X: 2D-PCA needs height maps (M, n, m), got shape {X.shape}")
        if not isinstance(self.k, (int, np.integer)) or self.k < 1:
            raise ValueError(f"k: must be an int >= 1, got {self.k!r}")
        filled, model_mask = prepare_training_data(X, masks, min_valid_fraction=self.min_valid_fraction,
                                                   fill=self.fill, fill_modes=self.fill_modes)
        n_shapes = len(filled)
        mean = np.where(model_mask, np.nanmean(np.where(model_mask, filled, 0.0), axis=0), np.nan)
        offsets = np.where(model_mask, filled - mean, 0.0)  # Uhat_i, zero where there is no data

        # G = (1/M) sum_i Uhat_i^T Uhat_i == A^T A / M with A the maps stacked row-wise (M n x m)
        stacked = offsets.reshape(-1, offsets.shape[2])
        column_eigenvalues, column_basis = leading_eigenvectors(stacked.T @ stacked / n_shapes,
                                                                min(self.k, offsets.shape[2]))
        row_basis = self._row_basis(offsets)
        features = offsets @ column_basis  # Y_i = Uhat_i B, (M, n, K)
        if row_basis is not None:
            features = np.einsum("rn,inK->irK", row_basis.T, features)  # C_i = A^T Uhat_i B

        feature_model = PCAShapeModel().fit(features.reshape(n_shapes, -1))
        feature_components = feature_model.components_.reshape((-1,) + features.shape[1:])
        modes = feature_components @ column_basis.T  # D_l B^T
        if row_basis is not None:
            modes = np.einsum("nr,lrm->lnm", row_basis, modes)  # A D_l B^T

        total_variance = float((offsets**2).sum() / (n_shapes - 1))
        variances = feature_model.explained_variance_
        n_modes = choose_n_components(variances, total_variance, self.n_components)
        self.column_basis_ = column_basis
        self.column_eigenvalues_ = column_eigenvalues
        self.row_basis_ = row_basis
        self.feature_components_ = feature_components[:n_modes]
        self._store_fit(mean=mean, components=modes[:n_modes], explained_variance=variances[:n_modes],
                        total_variance=total_variance, mask=model_mask, n_samples=n_shapes,
                        params={"k_used": int(column_basis.shape[1]),
                                "k_rows_used": None if row_basis is None else int(row_basis.shape[1])})
        self.training_coefficients_ = self.transform(filled)
        return self

    def features(self, X) -> np.ndarray:
        """Feature matrices of height maps: Y = (U - Ubar) B (one-sided) or A^T (U - Ubar) B (two-sided).

        Pixels outside the model mask count as zero offset, as in the fit; inside it the maps must be
        complete (use :meth:`transform` for partial maps).
        """
        X, single = self._as_batch(X)
        offsets = np.where(self.mask_, X - self.mean_shape_, 0.0)
        features = offsets @ self.column_basis_
        if self.row_basis_ is not None:
            features = np.einsum("rn,inK->irK", self.row_basis_.T, features)
        return features[0] if single else features

    def height_maps_from_features(self, features) -> np.ndarray:
        """Eq. 49 plus the mean: Ubar + Y B^T (one-sided) or Ubar + A C B^T (two-sided); NaN off-mask."""
        features = np.asarray(features, dtype=np.float64)
        offsets = features @ self.column_basis_.T
        if self.row_basis_ is not None:
            offsets = np.einsum("nr,...rm->...nm", self.row_basis_, offsets)
        return np.where(self.mask_, self.mean_shape_ + offsets, np.nan)


class TwoSidedTwoDPCAShapeModel(TwoDPCAShapeModel):
    """(2D)^2PCA: 2D-PCA with both a column projection B (m x K) and a row projection A (n x K_rows).

    Parameters
    ----------
    k : int, columns kept (K); k_rows : int, rows kept (K_rows); other parameters as
    :class:`TwoDPCAShapeModel`.
    """

    model_type = "2d2pca"

    def __init__(self, k=10, k_rows=10, n_components=None, *, min_valid_fraction=1.0, fill="mean", fill_modes=3):
        super().__init__(k=k, n_components=n_components, min_valid_fraction=min_valid_fraction, fill=fill,
                         fill_modes=fill_modes)
        self.k_rows = k_rows

    def _row_basis(self, offsets):
        if not isinstance(self.k_rows, (int, np.integer)) or self.k_rows < 1:
            raise ValueError(f"k_rows: must be an int >= 1, got {self.k_rows!r}")
        stacked = offsets.transpose(0, 2, 1).reshape(-1, offsets.shape[1])  # rows of Uhat_i^T
        _, row_basis = leading_eigenvectors(stacked.T @ stacked / len(offsets),  # (1/M) sum Uhat Uhat^T
                                            min(self.k_rows, offsets.shape[1]))
        return row_basis
