"""Training data of shape models: validation, the model mask and filling of missing values.

Kept apart from the estimators (``shapemodel.pca``): the command line lists :data:`FILL_METHODS`
at start-up, so this module imports only numpy (scikit-learn and scipy are slow to import; the two
fills that need scipy import it themselves).
"""
from __future__ import annotations

import numpy as np

FILL_METHODS = ("mean", "nearest", "pca")
# Iterative (EM-PCA) fill: stop when no filled value moves more than this fraction of the data's sd.
FILL_TOLERANCE = 1e-4
FILL_MAX_ITERATIONS = 500


def prepare_training_data(X, masks=None, *, min_valid_fraction=1.0, fill="mean", fill_modes=3):
    """Validate training shapes, choose the model mask and fill missing values inside it.

    Parameters
    ----------
    X : array_like, shape (M, *feature_shape)
        Training shapes; NaN marks a missing value.
    masks : array_like of bool, shape (M, *feature_shape), optional
        True where a value is valid (e.g. a height map's valid region). Combined with ``isfinite(X)``.
    min_valid_fraction : float in (0, 1]
        A feature enters the model mask if valid in at least this fraction of the shapes:
        1.0 is the intersection of the masks, any value <= 1/M their union.
    fill : {"mean", "nearest", "pca"}
        How a shape's missing values inside the model mask are filled before the decomposition:
        "mean" uses the mean of the valid values of the other shapes at that feature (one
        imputation step; it under-estimates variance where data are missing and can add spurious
        modes), "nearest" the shape's own nearest valid pixel (Euclidean distance transform; 2-D
        height maps only), "pca" iterates a rank-``fill_modes`` PCA fit of all shapes and replaces
        the missing values by their reconstruction until they settle (EM-PCA / hard impute; the
        choice when masks differ a lot). With the default intersection mask nothing is filled.
    fill_modes : int
        Rank of the "pca" fill: the number of modes that are trusted to predict missing values.

    Returns
    -------
    filled : ndarray, float64, shape (M, *feature_shape)
        Training data with missing values inside the model mask filled and NaN outside it.
    model_mask : ndarray of bool, shape feature_shape
    """
    X = np.asarray(X, dtype=np.float64)
    if X.ndim < 2 or X.shape[0] < 2:
        raise ValueError(f"X: need an array (M >= 2 shapes, *feature_shape), got shape {X.shape}")
    if not 0.0 < min_valid_fraction <= 1.0:
        raise ValueError(f"min_valid_fraction: must be in (0, 1], got {min_valid_fraction}")
    if fill not in FILL_METHODS:
        raise ValueError(f"fill: must be one of {FILL_METHODS}, got {fill!r}")
    valid = np.isfinite(X)
    if masks is not None:
        masks = np.asarray(masks, dtype=bool)
        if masks.shape != X.shape:
            raise ValueError(f"masks: shape {masks.shape} does not match X shape {X.shape}")
        valid &= masks
    fraction_valid = valid.mean(axis=0)
    model_mask = fraction_valid >= min_valid_fraction - 1e-12
    if not model_mask.any():
        raise ValueError(f"masks: no feature is valid in {min_valid_fraction:.0%} of the shapes")
    filled = np.where(valid, X, np.nan)
    missing = ~valid & model_mask
    if missing.any():
        if fill in ("mean", "pca"):
            feature_mean = np.nanmean(np.where(model_mask, filled, 0.0), axis=0)
            filled = np.where(missing, feature_mean, filled)
            if fill == "pca":
                filled[:, model_mask] = _low_rank_fill(filled[:, model_mask], missing[:, model_mask], fill_modes)
        else:
            from scipy import ndimage

            if X.ndim != 3:
                raise ValueError(f"fill='nearest' needs 2-D height maps (M, n, m), got shape {X.shape}")
            for i in np.flatnonzero(missing.reshape(len(X), -1).any(axis=1)):
                if not valid[i].any():
                    raise ValueError(f"X: shape {i} has no valid pixel to fill from")
                _, (rows, cols) = ndimage.distance_transform_edt(~valid[i], return_indices=True)
                filled[i] = np.where(missing[i], filled[i][rows, cols], filled[i])
    filled[:, ~model_mask] = np.nan
    return filled, model_mask


def _low_rank_fill(data, missing, n_modes):
    """Iteratively replace ``missing`` entries of ``data`` (M, D) by their rank-n PCA reconstruction."""
    from scipy import linalg

    if not isinstance(n_modes, (int, np.integer)) or not 1 <= n_modes <= len(data) - 2:
        raise ValueError(f"fill_modes: must be an int in 1..{len(data) - 2} (M - 2), got {n_modes!r}")
    data = data.copy()
    tolerance = FILL_TOLERANCE * max(float(np.std(data[~missing])), np.finfo(float).tiny)
    for _ in range(FILL_MAX_ITERATIONS):
        mean = data.mean(axis=0)
        left, singular_values, right = linalg.svd(data - mean, full_matrices=False)
        low_rank = mean + (left[:, :n_modes] * singular_values[:n_modes]) @ right[:n_modes]
        change = np.abs(low_rank[missing] - data[missing]).max()
        data[missing] = low_rank[missing]
        if change < tolerance:
            break
    return data
