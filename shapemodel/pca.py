"""Linear Gaussian shape models and conventional PCA on height maps, point sets or vectors.

A fitted model is ``x = mean + sum_l alpha_l * sqrt(variance_l) * mode_l`` (eq. 35 of the source
dissertation), with orthonormal modes and coefficients ``alpha`` in units of standard deviation
(the statismo convention). Every model class in this package (PCA, 2D-PCA, (2D)^2PCA) produces a
model of this form, so projection, reconstruction, sampling, evaluation and export are shared.

Data are arrays ``(M, *feature_shape)``: height maps ``(M, n, m)``, corresponded point sets
``(M, N, 3)`` (flattened x0, y0, z0, x1, ... as statismo does) or plain vectors ``(M, D)``.
Missing values (``masks`` False or NaN) are handled by :func:`shapemodel.training.prepare_training_data`:
the model is built on the pixels valid in at least ``min_valid_fraction`` of the shapes (the model
mask); inside it, a shape's missing pixels are filled (documented in ``fill``); outside it the
model returns NaN.
Variances use the unbiased 1/(M-1) normalisation, as statismo does.

The models are scikit-learn estimators (``get_params``, ``set_params``, ``sklearn.base.clone``,
``check_is_fitted``), so model selection works as for any transformer. Choosing the number of
modes by cross-validated generalisation (held-out reconstruction error in mm) keeps the fewest
modes whose error is within one standard error of the best (``std_test_score`` is the spread
over the 5 folds, divided by sqrt(5 - 1) it is the standard error of their mean):

>>> import numpy as np
>>> from sklearn.model_selection import GridSearchCV, KFold
>>> from shapemodel.metrics import crown_population, neg_reconstruction_error
>>> population = crown_population(n_shapes=30, shape=(24, 24), n_fields=4, noise_sd=0.01, rng=0)
>>> def fewest_modes_within_one_se(results):
...     best = np.argmax(results["mean_test_score"])
...     standard_error = results["std_test_score"][best] / np.sqrt(5 - 1)
...     good = results["mean_test_score"] >= results["mean_test_score"][best] - standard_error
...     return int(np.flatnonzero(good)[np.argmin(np.asarray(results["param_n_components"])[good])])
>>> search = GridSearchCV(PCAShapeModel(), {"n_components": [2, 3, 4, 5, 6]},
...                       scoring=neg_reconstruction_error, cv=KFold(5, shuffle=True, random_state=0),
...                       refit=fewest_modes_within_one_se)
>>> search.fit(population.heights).best_params_
{'n_components': 4}
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy import linalg
from sklearn.base import BaseEstimator, TransformerMixin
from sklearn.utils.validation import check_array, check_is_fitted

from .io import load_prior, write_prior
from .training import prepare_training_data

# Modes whose variance is below this fraction of the largest are numerically zero (rank deficiency).
RELATIVE_VARIANCE_TOLERANCE = 1e-10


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


class LinearShapeModel(TransformerMixin, BaseEstimator):
    """A linear Gaussian shape model, base of PCA, 2D-PCA and (2D)^2PCA (a scikit-learn transformer).

    Subclasses set ``model_type``, take their parameters in ``__init__`` (stored as given) and
    implement ``fit``; a fitted model can also be built from its arrays with :meth:`from_arrays`.

    Fitted attributes
    -----------------
    mean_ : ndarray (D,), the mean shape flattened, NaN outside ``mask_``.
    components_ : ndarray (k, D), orthonormal modes (rows); PCA modes are zero outside ``mask_``,
        2D-PCA modes D_l B^T may not be (shapes are NaN there whatever the modes hold).
    explained_variance_ : ndarray (k,), variance of each mode (mm^2 for data in mm).
    explained_variance_ratio_ : ndarray (k,), variance over the total variance of the training data.
    n_components_ : int, k.
    total_variance_ : float, total variance of the (filled) training data inside the mask.
    noise_variance_ : float, isotropic noise variance (0: a plain PCA model).
    feature_shape_ : tuple, shape of one training item, e.g. (n, m) or (N, 3).
    n_features_in_ : int, values per shape (the product of ``feature_shape_``).
    mask_ : ndarray of bool, feature_shape_, features the model describes.
    n_samples_ : int, number of training shapes.
    training_coefficients_ : ndarray (M, k), training shapes' coefficients in SD units.
    params_ : dict, every parameter that shaped the model.
    """

    model_type = "linear"

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.allow_nan = True  # NaN marks a missing value (see prepare_training_data)
        return tags

    # ---- construction -------------------------------------------------------------------------
    @classmethod
    def from_arrays(cls, mean, components, explained_variance, *, total_variance, n_samples, mask=None,
                    noise_variance=0.0, training_coefficients=None, params=None, model_params=None):
        """A fitted model from its arrays, as prior and statismo files store them.

        Parameters
        ----------
        mean : array_like, feature_shape
            Mean shape; its shape is the model's feature shape. Ignored outside ``mask``.
        components : array_like, (k, *feature_shape) or (k, D)
            Orthonormal modes.
        explained_variance : array_like, (k,)
            Variance of each mode.
        total_variance : float
            Total variance of the training data (the denominator of ``explained_variance_ratio_``).
        n_samples : int
            Number of training shapes.
        mask : array_like of bool, feature_shape, optional
            Features the model describes; default all.
        noise_variance : float
            Isotropic noise variance (probabilistic PCA); 0 for a plain PCA model.
        training_coefficients : array_like, (M, k), optional
            Training shapes' coefficients in SD units; default none stored, shape (0, k).
        params : dict, optional
            Entries of ``params_`` beyond the model's own (e.g. where it was imported from).
        model_params : dict, optional
            Constructor parameters of the model (``get_params()`` of the model that was fitted).
        """
        mean = np.asarray(mean, dtype=np.float64)
        model = cls(**(model_params or {}))
        model._store_fit(mean=mean, components=components, explained_variance=explained_variance,
                         total_variance=total_variance,
                         mask=np.ones(mean.shape, bool) if mask is None else mask, n_samples=n_samples,
                         noise_variance=noise_variance, params=params)
        model.training_coefficients_ = (np.zeros((0, model.n_components_)) if training_coefficients is None
                                        else np.asarray(training_coefficients, dtype=np.float64))
        return model

    @classmethod
    def from_prior(cls, prior: dict, source="prior"):
        """A fitted model from a :func:`shapemodel.io.load_prior` dict, of the class its model_type names.

        The class is ``cls`` or one of its subclasses; ``source`` names the prior in error messages.
        """
        from . import pca2d  # noqa: F401 - defines the 2D-PCA model types, which a fresh process lacks

        model_type = prior["model_type"]
        classes = {model_class.model_type: model_class for model_class in _with_subclasses(cls)}
        if model_type not in classes:
            raise TypeError(f"{source}: holds a {model_type!r} model, not a {cls.__name__} "
                            f"(model types: {', '.join(sorted(classes))})")
        # the prior's model/<key> datasets are the model's own fitted arrays (2D-PCA bases)
        own_arrays = {key.removeprefix("model/"): value for key, value in prior.items() if key.startswith("model/")}
        return classes[model_type].from_arrays(
            prior["mean"], prior["modes"], prior["variances"], total_variance=prior["total_variance"],
            n_samples=prior["n_training"], mask=prior["mask"], noise_variance=prior["noise_variance"],
            training_coefficients=prior["training_coefficients"], params=prior["params"],
            model_params=prior["model_params"], **own_arrays)

    def _store_fit(self, *, mean, components, explained_variance, total_variance, mask, n_samples,
                   noise_variance=0.0, params=None):
        """Set the fitted attributes; mean and mask have the feature shape, components (k, D)."""
        self.feature_shape_ = tuple(int(s) for s in np.shape(mean))
        self.n_features_in_ = int(np.prod(self.feature_shape_))
        self.mask_ = np.asarray(mask, dtype=bool).reshape(self.feature_shape_)
        self._in_mask = self.mask_.ravel()
        self.mean_ = np.where(self._in_mask, np.asarray(mean, dtype=np.float64).ravel(), np.nan)
        self._mean_or_zero = np.where(self._in_mask, self.mean_, 0.0)  # what projections subtract
        self.explained_variance_ = np.asarray(explained_variance, dtype=np.float64)
        self.n_components_ = len(self.explained_variance_)
        self.components_ = np.asarray(components, dtype=np.float64).reshape(self.n_components_, -1)
        self.total_variance_ = float(total_variance)
        self.explained_variance_ratio_ = self.explained_variance_ / self.total_variance_
        self.noise_variance_ = float(noise_variance)
        self.n_samples_ = int(n_samples)
        self.params_ = {"model_type": self.model_type, **self.get_params(),
                        "n_components_kept": self.n_components_, "n_training": self.n_samples_, **(params or {})}

    def _training_array(self, X, y):
        """Training shapes as float64 (M >= 2, *feature_shape); complex or sparse input is refused."""
        X = check_array(X, dtype=np.float64, ensure_all_finite=False, allow_nd=True, ensure_min_samples=2)
        if isinstance(y, np.ndarray) and y.dtype == bool and y.shape == X.shape:
            # fit(X, masks) was the call before masks became keyword-only: refuse it, never ignore it
            raise TypeError(f"{type(self).__name__}.fit: pass validity masks as fit(X, masks=masks); y is ignored")
        return X

    # ---- fitted views -------------------------------------------------------------------------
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
        check_is_fitted(self)
        X = check_array(X, dtype=dtype, ensure_all_finite=False, allow_nd=True, ensure_2d=False)
        single = X.shape == self.feature_shape_
        if single:
            X = X[None]
        if X.ndim < 2 or X.shape[1:] != self.feature_shape_:
            n_features = int(np.prod(X.shape[1:])) if X.ndim >= 2 else X.size
            raise ValueError(f"{name} has {n_features} features, but {type(self).__name__} is expecting "
                             f"{self.n_features_in_} features as input (a shape {self.feature_shape_} or "
                             f"shapes (M, *{self.feature_shape_}), got {X.shape})")
        return X, single

    def _coefficients(self, n_modes):
        if n_modes is None:
            return self.n_components_
        if not 1 <= n_modes <= self.n_components_:
            raise ValueError(f"n_modes: must be in 1..{self.n_components_}, got {n_modes}")
        return int(n_modes)

    def fit_transform(self, X, y=None, *, masks=None):
        """Fit, then the coefficients of the training shapes with the same masks, (M, k)."""
        return self.fit(X, y, masks=masks).transform(X, masks=masks)

    def transform(self, X, masks=None, n_modes=None) -> np.ndarray:
        """Coefficients (SD units) of shapes, shape (M, k) or (k,) for a single shape.

        Fully observed shapes are projected on the orthonormal modes. Where a shape has missing
        values inside the model mask (``masks`` False or NaN), the coefficients are the least-squares
        fit to its observed values only, so a partial height map is still explained by the model.
        With a noise variance s^2 > 0 (probabilistic PCA, as statismo models carry) the coefficients
        are the posterior mean (W^T W + s^2 I)^-1 W^T (x - mean), W = modes * sqrt(variances).
        """
        X, single = self._as_batch(X)
        k = self._coefficients(n_modes)
        values = X.reshape(len(X), -1)
        observed = np.isfinite(values) & self._in_mask
        if masks is not None:
            masks, _ = self._as_batch(masks, name="masks", dtype=bool)
            observed &= masks.reshape(len(X), -1)
        scale = np.sqrt(self.explained_variance_[:k])
        weighted = self.components_[:k].T * scale  # (D, k): coefficient -> displacement
        # outside the model mask there are no data: the offset from the mean counts as zero there
        deviation = np.where(observed, values - self._mean_or_zero, 0.0)
        noise = float(self.noise_variance_)
        # orthonormal modes: W^T W = diag(variances), so the posterior mean is a per-mode shrinkage
        coefficients = deviation @ self.components_[:k].T * (scale / (scale ** 2 + noise))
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
        check_is_fitted(self)
        coefficients = np.asarray(coefficients, dtype=np.float64)
        single = coefficients.ndim == 1
        coefficients = np.atleast_2d(coefficients)
        k = coefficients.shape[1]
        if coefficients.ndim != 2 or not 1 <= k <= self.n_components_:
            raise ValueError(f"coefficients: expected (M, k<= {self.n_components_}) or (k,), "
                             f"got shape {coefficients.shape}")
        displacement = (coefficients * np.sqrt(self.explained_variance_[:k])) @ self.components_[:k]
        shapes = np.where(self._in_mask, self._mean_or_zero + displacement, np.nan)
        shapes = shapes.reshape((len(coefficients),) + self.feature_shape_)
        return shapes[0] if single else shapes

    def reconstruct(self, X, masks=None, n_modes=None) -> np.ndarray:
        """Best model approximation of shapes using the leading ``n_modes`` modes."""
        return self.inverse_transform(self.transform(X, masks=masks, n_modes=n_modes))

    def sample_coefficients(self, n_samples, rng=None, n_modes=None, sd_limit=None) -> np.ndarray:
        """Standard normal coefficients (n_samples, k); ``sd_limit`` truncates them to +/- sd_limit."""
        check_is_fitted(self)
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
        return write_prior(path, self, **metadata)

    @classmethod
    def load(cls, path):
        """Read a model written by :meth:`save`: a ``cls`` or a subclass, as the file's model_type says."""
        return cls.from_prior(load_prior(path), source=path)


def _with_subclasses(cls):
    """``cls`` and every class derived from it (the model types it can load)."""
    yield cls
    for subclass in cls.__subclasses__():
        yield from _with_subclasses(subclass)


class PCAShapeModel(LinearShapeModel):
    """Conventional PCA shape model (eq. 35) on height maps, point sets or vectors.

    Parameters
    ----------
    n_components : None, int or float
        None keeps every non-zero mode (at most M - 1), an int that many, a float in (0, 1] the
        fewest modes explaining that fraction of the total variance.
    min_valid_fraction, fill, fill_modes :
        Missing-data handling, see :func:`shapemodel.training.prepare_training_data`.
    """

    model_type = "pca"

    def __init__(self, n_components=None, *, min_valid_fraction=1.0, fill="mean", fill_modes=3):
        self.n_components = n_components
        self.min_valid_fraction = min_valid_fraction
        self.fill = fill
        self.fill_modes = fill_modes

    def fit(self, X, y=None, *, masks=None):
        """Fit on training shapes ``X`` (M, *feature_shape), optionally with validity ``masks``; returns self.

        ``y`` is ignored (scikit-learn's transformer signature).
        """
        X = self._training_array(X, y)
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
        self._store_fit(mean=full_mean.reshape(model_mask.shape), components=components,
                        explained_variance=variances[:k], total_variance=total_variance, mask=model_mask,
                        n_samples=len(filled))
        self.training_coefficients_ = self.transform(filled)
        return self
