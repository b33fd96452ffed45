"""Linear Gaussian shape models and conventional PCA on height maps, point sets or vectors.

A fitted model is ``x = mean + sum_l alpha_l * sqrt(variance_l) * mode_l`` (eq. 35 of the source
dissertation), with orthonormal modes and coefficients ``alpha`` in units of standard deviation
(the statismo convention). Every model class in this package (PCA, 2D-PCA, (2D)^2PCA) produces a
model of this form, so projection, reconstruction, sampling, evaluation and export are shared.

Data are arrays ``(M, *feature_shape)``: height maps ``(M, n, m)``, corresponded point sets
``(M, N, 3)`` (flattened x0, y0, z0, x1, ... as statismo does) or plain vectors ``(M, D)``.
Missing values (``masks`` False or NaN) are handled by :func:`prepare_training_data`: the model is
built on the pixels valid in at least ``min_valid_fraction`` of the shapes (the model mask); inside
it, a shape's missing pixels are filled (documented in ``fill``); outside it the model returns NaN.
Variances use the unbiased 1/(M-1) normalisation, as statismo does.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy import linalg, ndimage

FILL_METHODS = ("mean", "nearest", "pca")
# Iterative (EM-PCA) fill: stop when no filled value moves more than this fraction of the data's sd.
FILL_TOLERANCE = 1e-4
FILL_MAX_ITERATIONS = 500
# Modes whose variance is below this fraction of the largest are numerically zero (rank deficiency).
RELATIVE_VARIANCE_TOLERANCE = 1e-10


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


def choose_n_components(variances, total_variance, n_components, parameter="n_components"):
    """Number of modes to keep: all (None), a count (int) or a fraction of the total variance (float).

    A count larger than the available modes is clipped to them; a fraction that the available modes
    cannot reach keeps all of them.
    """
    available = len(variances)
    if n_components is None:
        return available
    if isinstance(n_components, (bool, np.bool_)):
        raise ValueError(f"{parameter}: expected None, an int >= 1 or a float in (0, 1], got {n_components!r}")
    if isinstance(n_components, (int, np.integer)):
        if n_components < 1:
            raise ValueError(f"{parameter}: must be >= 1, got {n_components}")
        return min(int(n_components), available)
    fraction = float(n_components)
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"{parameter}: a variance fraction must be in (0, 1], got {fraction}")
    cumulative = np.cumsum(variances) / total_variance
    reached = np.flatnonzero(cumulative >= fraction - 1e-12)
    return int(reached[0]) + 1 if reached.size else available


def principal_modes(centred):
    """Orthonormal principal modes of centred data rows via a thin SVD (never a D x D covariance).

    Parameters
    ----------
    centred : ndarray, shape (M, D)
        Mean-free data; the cost is O(M^2 D) time and O(M D) memory.

    Returns
    -------
    modes : ndarray, shape (r, D)
        Orthonormal rows, sign fixed so that each mode's largest-magnitude entry is positive.
    variances : ndarray, shape (r,)
        Unbiased variances s^2 / (M - 1) of the r numerically non-zero modes, descending.
    total_variance : float
        Sum of all variances (trace of the sample covariance).
    """
    n_shapes = centred.shape[0]
    _, singular_values, modes = linalg.svd(centred, full_matrices=False, lapack_driver="gesdd")
    variances = singular_values**2 / (n_shapes - 1)
    total_variance = float(variances.sum())
    keep = variances > RELATIVE_VARIANCE_TOLERANCE * max(variances[0], np.finfo(float).tiny)
    keep[n_shapes - 1:] = False  # centring removes one degree of freedom
    modes, variances = modes[keep], variances[keep]
    largest = np.argmax(np.abs(modes), axis=1)
    modes *= np.sign(modes[np.arange(len(modes)), largest])[:, None]
    return modes, variances, total_variance


class LinearShapeModel:
    """A fitted linear Gaussian shape model; base of PCA, 2D-PCA and (2D)^2PCA.

    Fitted attributes
    -----------------
    mean_ : ndarray (D,), the mean shape flattened, NaN outside ``mask_``.
    components_ : ndarray (k, D), orthonormal modes (rows); PCA modes are zero outside ``mask_``,
        2D-PCA modes D_l B^T may not be (shapes are NaN there whatever the modes hold).
    explained_variance_ : ndarray (k,), variance of each mode (mm^2 for data in mm).
    explained_variance_ratio_ : ndarray (k,), variance over the total variance of the training data.
    total_variance_ : float, total variance of the (filled) training data inside the mask.
    noise_variance_ : float, isotropic noise variance (0: a plain PCA model).
    feature_shape_ : tuple, shape of one training item, e.g. (n, m) or (N, 3).
    mask_ : ndarray of bool, feature_shape_, features the model describes.
    training_coefficients_ : ndarray (M, k), training shapes' coefficients in SD units.
    params_ : dict, every parameter that shaped the model.
    """

    model_type = "linear"

    # ---- construction -------------------------------------------------------------------------
    def get_params(self) -> dict:
        """Constructor parameters (scikit-learn style)."""
        return {}

    def clone(self):
        """An unfitted model with the same constructor parameters."""
        return type(self)(**self.get_params())

    def _set_fitted(self, *, mean, components, variances, total_variance, mask, feature_shape,
                    n_samples, extra_params=None):
        """Store a fitted model: mean (D,) (ignored outside ``mask``), orthonormal components (k, D)."""
        self.feature_shape_ = tuple(int(s) for s in feature_shape)
        self.mask_ = np.asarray(mask, dtype=bool).reshape(self.feature_shape_)
        self._in_mask = self.mask_.ravel()
        self._mean = np.where(self._in_mask, np.asarray(mean, dtype=np.float64).ravel(), 0.0)
        self._components = np.asarray(components, dtype=np.float64).reshape(len(variances), -1)
        self.explained_variance_ = np.asarray(variances, dtype=np.float64)
        self.total_variance_ = float(total_variance)
        self.noise_variance_ = 0.0
        self.n_samples_ = int(n_samples)
        self.params_ = {"model_type": self.model_type, **self.get_params(), **(extra_params or {}),
                        "n_components_kept": int(len(variances)), "n_training": int(n_samples)}
        return self

    def _check_fitted(self):
        if not hasattr(self, "_mean"):
            raise RuntimeError(f"{type(self).__name__}: call fit() before using the model")

    # ---- fitted views -------------------------------------------------------------------------
    @property
    def n_components_(self) -> int:
        self._check_fitted()
        return len(self.explained_variance_)

    @property
    def explained_variance_ratio_(self) -> np.ndarray:
        self._check_fitted()
        return self.explained_variance_ / self.total_variance_

    @property
    def mean_(self) -> np.ndarray:
        self._check_fitted()
        return np.where(self._in_mask, self._mean, np.nan)

    @property
    def components_(self) -> np.ndarray:
        self._check_fitted()
        return self._components.copy()

    @property
    def mean_shape_(self) -> np.ndarray:
        """The mean shape in the feature shape (e.g. the mean height map), NaN outside the mask."""
        return self.mean_.reshape(self.feature_shape_)

    def mode_shape(self, index: int, sd: float) -> np.ndarray:
        """The mean moved ``sd`` standard deviations along mode ``index`` (feature shape)."""
        coefficients = np.zeros(index + 1)
        coefficients[index] = sd
        return self.inverse_transform(coefficients)

    # ---- projection, reconstruction, sampling ------------------------------------------------
    def _as_batch(self, X, name="X", dtype=np.float64):
        X = np.asarray(X, dtype=dtype)
        single = X.shape == self.feature_shape_
        if single:
            X = X[None]
        if X.shape[1:] != self.feature_shape_:
            raise ValueError(f"{name}: expected shape {self.feature_shape_} or (M, *{self.feature_shape_}), "
                             f"got {X.shape}")
        return X, single

    def _coefficients(self, n_modes):
        if n_modes is None:
            return self.n_components_
        if not 1 <= n_modes <= self.n_components_:
            raise ValueError(f"n_modes: must be in 1..{self.n_components_}, got {n_modes}")
        return int(n_modes)

    def transform(self, X, masks=None, n_modes=None) -> np.ndarray:
        """Coefficients (SD units) of shapes, shape (M, k) or (k,) for a single shape.

        Fully observed shapes are projected on the orthonormal modes. Where a shape has missing
        values inside the model mask (``masks`` False or NaN), the coefficients are the least-squares
        fit to its observed values only, so a partial height map is still explained by the model.
        With a noise variance s^2 > 0 (probabilistic PCA, as statismo models carry) the coefficients
        are the posterior mean (W^T W + s^2 I)^-1 W^T (x - mean), W = modes * sqrt(variances).
        """
        self._check_fitted()
        X, single = self._as_batch(X)
        k = self._coefficients(n_modes)
        values = X.reshape(len(X), -1)
        observed = np.isfinite(values) & self._in_mask
        if masks is not None:
            masks, _ = self._as_batch(masks, name="masks", dtype=bool)
            observed &= masks.reshape(len(X), -1)
        scale = np.sqrt(self.explained_variance_[:k])
        weighted = self._components[:k].T * scale  # (D, k): coefficient -> displacement
        # outside the model mask there are no data: the offset from the mean counts as zero there
        deviation = np.where(observed, values - self._mean, 0.0)
        noise = float(self.noise_variance_)
        # orthonormal modes: W^T W = diag(variances), so the posterior mean is a per-mode shrinkage
        coefficients = deviation @ self._components[:k].T * (scale / (scale ** 2 + noise))
        for i in np.flatnonzero((~observed & self._in_mask).any(axis=1)):
            rows = observed[i]
            if rows.sum() < k:
                raise ValueError(f"X: shape {i} has {rows.sum()} observed values, fewer than {k} modes")
            w = weighted[rows]
            coefficients[i] = linalg.solve(w.T @ w + noise * np.eye(k), w.T @ deviation[i, rows],
                                           assume_a="pos") if noise > 0 else linalg.lstsq(w, deviation[i, rows])[0]
        return coefficients[0] if single else coefficients

    def inverse_transform(self, coefficients) -> np.ndarray:
        """Shapes from coefficients in SD units, (M, *feature_shape) or one shape for a 1-D input.

        Fewer coefficients than modes are allowed (the rest are zero). NaN outside the model mask.
        """
        self._check_fitted()
        coefficients = np.asarray(coefficients, dtype=np.float64)
        single = coefficients.ndim == 1
        coefficients = np.atleast_2d(coefficients)
        k = coefficients.shape[1]
        if coefficients.ndim != 2 or not 1 <= k <= self.n_components_:
            raise ValueError(f"coefficients: expected (M, k<= {self.n_components_}) or (k,), "
                             f"got shape {coefficients.shape}")
        displacement = (coefficients * np.sqrt(self.explained_variance_[:k])) @ self._components[:k]
        shapes = np.where(self._in_mask, self._mean + displacement, np.nan)
        shapes = shapes.reshape((len(coefficients),) + self.feature_shape_)
        return shapes[0] if single else shapes

    def reconstruct(self, X, masks=None, n_modes=None) -> np.ndarray:
        """Best model approximation of shapes using the leading ``n_modes`` modes."""
        return self.inverse_transform(self.transform(X, masks=masks, n_modes=n_modes))

    def sample_coefficients(self, n_samples, rng=None, n_modes=None, sd_limit=None) -> np.ndarray:
        """Standard normal coefficients (n_samples, k); ``sd_limit`` truncates them to +/- sd_limit."""
        self._check_fitted()
        k = self._coefficients(n_modes)
        if sd_limit is not None and not sd_limit > 0:
            raise ValueError(f"sd_limit: must be positive (standard deviations), got {sd_limit}")
        rng = np.random.default_rng(rng)
        coefficients = rng.standard_normal((int(n_samples), k))
        if sd_limit is not None:
            # redraw out-of-range values: a truncated normal, not a pile-up at the limit
            outside = np.abs(coefficients) > sd_limit
            while outside.any():
                coefficients[outside] = rng.standard_normal(int(outside.sum()))
                outside = np.abs(coefficients) > sd_limit
        return coefficients

    def sample(self, n_samples=1, rng=None, n_modes=None, sd_limit=None) -> np.ndarray:
        """Random shapes from the model, (n_samples, *feature_shape); see :meth:`sample_coefficients`."""
        return self.inverse_transform(self.sample_coefficients(n_samples, rng, n_modes, sd_limit))

    # ---- persistence --------------------------------------------------------------------------
    def save(self, path, **metadata) -> Path:
        """Write the model as a dentdb prior HDF5 file; ``metadata`` goes to :func:`shapemodel.io.write_prior`."""
        from .io import write_prior

        return write_prior(path, self, **metadata)

    @classmethod
    def load(cls, path):
        """Read a model written by :meth:`save` (any model type)."""
        from .io import load_prior, model_from_prior

        model = model_from_prior(load_prior(path))
        if not isinstance(model, cls):
            raise TypeError(f"{path}: holds a {type(model).__name__}, not a {cls.__name__}")
        return model


class PCAShapeModel(LinearShapeModel):
    """Conventional PCA shape model (eq. 35) on height maps, point sets or vectors.

    Parameters
    ----------
    n_components : None, int or float
        None keeps every non-zero mode (at most M - 1), an int that many, a float in (0, 1] the
        fewest modes explaining that fraction of the total variance.
    min_valid_fraction, fill, fill_modes :
        Missing-data handling, see :func:`prepare_training_data`.
    """

    model_type = "pca"

    def __init__(self, n_components=None, *, min_valid_fraction=1.0, fill="mean", fill_modes=3):
        self.n_components = n_components
        self.min_valid_fraction = min_valid_fraction
        self.fill = fill
        self.fill_modes = fill_modes

    def get_params(self) -> dict:
        return {"n_components": self.n_components, "min_valid_fraction": self.min_valid_fraction,
                "fill": self.fill, "fill_modes": self.fill_modes}

    def fit(self, X, masks=None):
        """Fit on training shapes ``X`` (M, *feature_shape); returns self."""
        filled, model_mask = prepare_training_data(X, masks, min_valid_fraction=self.min_valid_fraction,
                                                   fill=self.fill, fill_modes=self.fill_modes)
        data = filled.reshape(len(filled), -1)[:, model_mask.ravel()]
        mean = data.mean(axis=0)
        modes, variances, total_variance = principal_modes(data - mean)
        k = choose_n_components(variances, total_variance, self.n_components)
        full_mean = np.full(model_mask.size, np.nan)
        full_mean[model_mask.ravel()] = mean
        components = np.zeros((k, model_mask.size))  # a PCA mode does not move features without data
        components[:, model_mask.ravel()] = modes[:k]
        self._set_fitted(mean=full_mean, components=components, variances=variances[:k],
                         total_variance=total_variance, mask=model_mask, feature_shape=filled.shape[1:],
                         n_samples=len(filled))
        self.training_coefficients_ = self.transform(filled)
        return self
