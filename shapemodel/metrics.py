"""Evaluation of shape models and a population with a known generating subspace.

For any fitted model with the :class:`shapemodel.pca.LinearShapeModel` interface:

- compactness C(k) = sum_{l<=k} lambda_l, the variance captured by the first k modes;
- generalisation G(k) = (1/M) sum_i d(x_i, x_i'(k)): shape i is left out, the model is rebuilt
  from the other M-1 shapes and x_i'(k) is its reconstruction with k modes;
- specificity S(k) = (1/N) sum_j min_i d(y_j(k), x_i): y_j(k) are N random shapes drawn from the
  model restricted to its first k modes, x_i the training shapes.

The shape distance d is in the data's units (mm): for point sets (N, 3) the mean Euclidean distance
between corresponding points, otherwise the mean absolute difference (for height maps, the mean
height difference in mm) over the values valid in both shapes. Each curve has the usual
standard error: the standard deviation of the per-shape (per-sample) distances over sqrt(count - 1).
Good models have low G (it falls as modes are added) and low S; adding modes that carry only noise
makes samples leave the training distribution, so S(k) rises with k once the signal modes are in.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import linalg
from sklearn.base import clone
from sklearn.utils.validation import check_is_fitted


@dataclass
class ModeCurve:
    """A measure as a function of the number of modes (n_modes[j] -> value[j] +/- std_error[j])."""

    n_modes: np.ndarray
    value: np.ndarray
    std_error: np.ndarray
    params: dict = field(default_factory=dict)


def shape_distances(shapes, reference, distance="auto") -> np.ndarray:
    """Distance of each shape to ``reference`` in data units, ignoring values missing (NaN) in either.

    Parameters
    ----------
    shapes : ndarray (M, *feature_shape); reference : ndarray feature_shape or broadcastable.
    distance : {"auto", "points", "absolute"}
        "points": mean Euclidean distance over points of shape (N, 3); "absolute": mean absolute
        difference; "auto" picks "points" for feature shape (N, 3), otherwise "absolute".
    """
    shapes = np.asarray(shapes, dtype=np.float64)
    difference = shapes - reference
    if distance == "auto":
        distance = "points" if shapes.ndim == 3 and shapes.shape[-1] == 3 else "absolute"
    if distance == "points":
        per_value = np.sqrt((difference**2).sum(axis=-1))
    elif distance == "absolute":
        per_value = np.abs(difference)
    else:
        raise ValueError(f"distance: must be 'auto', 'points' or 'absolute', got {distance!r}")
    per_value = per_value.reshape(len(shapes), -1)
    valid = np.isfinite(per_value)
    if not valid.any(axis=1).all():
        raise ValueError("shape_distances: a shape shares no valid value with the reference")
    return np.where(valid, per_value, 0.0).sum(axis=1) / valid.sum(axis=1)


def _curve(n_modes, per_item, params):
    """ModeCurve from per-item distances (n_modes x items)."""
    per_item = np.asarray(per_item)
    return ModeCurve(n_modes=np.asarray(n_modes), value=per_item.mean(axis=1),
                     std_error=per_item.std(axis=1, ddof=1) / np.sqrt(per_item.shape[1] - 1), params=params)


def _mode_counts(available, max_modes):
    if max_modes is None:
        return np.arange(1, available + 1)
    if max_modes < 1:
        raise ValueError(f"max_modes: must be >= 1, got {max_modes}")
    return np.arange(1, min(int(max_modes), available) + 1)


def compactness(model) -> ModeCurve:
    """Cumulative variance C(k) of a fitted model (mm^2); std error sqrt(2/M) lambda."""
    variances = model.explained_variance_
    cumulative = np.cumsum(variances)
    std_error = np.sqrt(np.cumsum((np.sqrt(2.0 / model.n_samples_) * variances) ** 2))
    return ModeCurve(n_modes=np.arange(1, len(variances) + 1), value=cumulative, std_error=std_error,
                     params={"measure": "compactness", "total_variance": model.total_variance_})


def generalisation(model, X, masks=None, max_modes=None, distance="auto") -> ModeCurve:
    """Leave-one-out reconstruction error G(k) in data units (mm), k = 1..max_modes.

    ``model`` gives the model class and parameters (it is cloned; it need not be fitted). The left-out
    shape is reconstructed from its own valid values and compared on them.
    """
    X = np.asarray(X, dtype=np.float64)
    masks = None if masks is None else np.asarray(masks, dtype=bool)
    n_shapes = len(X)
    if n_shapes < 3:
        raise ValueError(f"X: leave-one-out needs at least 3 shapes, got {n_shapes}")
    observed = np.isfinite(X) if masks is None else np.isfinite(X) & masks
    n_modes = _mode_counts(n_shapes - 2, max_modes)
    errors = np.full((len(n_modes), n_shapes), np.nan)
    for left_out in range(n_shapes):
        keep = np.arange(n_shapes) != left_out
        fitted = clone(model).fit(X[keep], masks=None if masks is None else masks[keep])
        target = np.where(observed[left_out], X[left_out], np.nan)
        usable = n_modes[n_modes <= fitted.n_components_]
        if np.isfinite(target[fitted.mask_]).all():
            # fully observed: the k-mode coefficients are the first k of one orthogonal projection
            coefficients = fitted.transform(target, n_modes=int(usable[-1]))
            reconstructions = [fitted.inverse_transform(coefficients[:k]) for k in usable]
        else:
            reconstructions = [fitted.reconstruct(target, n_modes=int(k)) for k in usable]
        errors[:len(usable), left_out] = shape_distances(np.stack(reconstructions), target, distance)
    complete = ~np.isnan(errors).any(axis=1)
    return _curve(n_modes[complete], errors[complete],
                  {"measure": "generalisation", "distance": distance, "model": model.get_params(),
                   "model_type": model.model_type})


def reconstruction_errors(model, X, masks=None, n_modes=None, distance="auto") -> np.ndarray:
    """Distance (data units, mm) of each shape to its reconstruction by a fitted model, (M,).

    A shape is reconstructed from its valid values (``masks`` True and not NaN) with the leading
    ``n_modes`` modes (default all) and compared on those values, as in :func:`generalisation`.
    """
    X = np.asarray(X, dtype=np.float64)
    target = X if masks is None else np.where(np.asarray(masks, dtype=bool), X, np.nan)
    return shape_distances(model.reconstruct(target, n_modes=n_modes), target, distance)


def neg_reconstruction_error(model, X, y=None) -> float:
    """Scorer for model selection: minus the mean reconstruction error of shapes ``X`` (mm).

    With held-out shapes (``GridSearchCV(..., scoring=neg_reconstruction_error)``) this is the
    cross-validated generalisation of the model; greater is better, as scikit-learn scorers are.
    ``y`` is ignored.
    """
    return -float(reconstruction_errors(model, X).mean())


def specificity(model, X, masks=None, n_samples=200, max_modes=None, rng=0, distance="auto") -> ModeCurve:
    """Mean distance S(k) of ``n_samples`` random model shapes to their nearest training shape (mm).

    ``model`` must be fitted on the training shapes ``X``; samples are standard normal in SD units.
    """
    check_is_fitted(model)
    X = np.asarray(X, dtype=np.float64)
    training = X if masks is None else np.where(np.asarray(masks, dtype=bool), X, np.nan)
    n_modes = _mode_counts(model.n_components_, max_modes)
    coefficients = model.sample_coefficients(n_samples, rng=rng, n_modes=int(n_modes[-1]))
    nearest = np.empty((len(n_modes), int(n_samples)))
    for j, k in enumerate(n_modes):
        samples = model.inverse_transform(coefficients[:, :k])
        nearest[j] = np.min([shape_distances(samples, shape, distance) for shape in training], axis=0)
    return _curve(n_modes, nearest, {"measure": "specificity", "n_samples": int(n_samples), "rng": rng,
                                     "distance": distance, "model_type": model.model_type})


def principal_angles(basis_a, basis_b, degrees=True) -> np.ndarray:
    """Principal angles between the subspaces spanned by the ROWS of two arrays (k, D), ascending."""
    angles = linalg.subspace_angles(np.asarray(basis_a, dtype=float).reshape(len(basis_a), -1).T,
                                    np.asarray(basis_b, dtype=float).reshape(len(basis_b), -1).T)[::-1]
    return np.degrees(angles) if degrees else angles


@dataclass
class KnownSubspacePopulation:
    """Height maps generated as mean + sum_j c_ij * basis_fields[j] + noise, with known c and fields."""

    heights: np.ndarray  # (M, n, m) mm, NaN outside masks
    masks: np.ndarray  # (M, n, m) bool
    mean_field: np.ndarray  # (n, m) mm
    basis_fields: np.ndarray  # (J, n, m) generating fields (not orthogonal)
    coefficients: np.ndarray  # (M, J) mm
    pixel_size: float
    params: dict


def crown_population(n_shapes=40, shape=(64, 64), pixel_size=0.15, n_fields=4,
                     coefficient_sd=(1.0, 0.6, 0.4, 0.25, 0.15), noise_sd=0.01, outline_sd=0.0,
                     rng=0) -> KnownSubspacePopulation:
    """A population of crown-like height maps (mm) spanned by known smooth fields plus noise.

    The mean is a dome of four Gaussian cusps on an elliptic crown outline. The generating fields
    are, in order: overall crown height (the dome), mesio-distal cusp asymmetry, bucco-lingual
    tilt, central fossa depth and cusp 1 height; field j has coefficients ~ N(0, coefficient_sd[j]^2).
    ``outline_sd`` > 0 varies the outline radius per shape (relative sd), giving different masks
    (pixels outside a shape's outline are NaN); 0 gives every shape the same outline.
    """
    if not 1 <= n_fields <= 5 or len(coefficient_sd) < n_fields:
        raise ValueError(f"n_fields: must be 1..5 with as many coefficient_sd values, got {n_fields}")
    rng = np.random.default_rng(rng)
    n, m = shape
    y, x = np.meshgrid(np.linspace(-1.0, 1.0, n), np.linspace(-1.0, 1.0, m), indexing="ij")
    radius = np.sqrt((x / 0.95) ** 2 + (y / 0.85) ** 2)
    dome = np.sqrt(np.clip(1.0 - 0.8 * radius**2, 0.0, None))

    def bump(cx, cy, width):
        return np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2.0 * width**2))

    cusps = [bump(cx, cy, 0.25) for cx, cy in ((-0.4, -0.35), (0.4, -0.35), (-0.4, 0.35), (0.4, 0.35))]
    mean_field = 5.0 * dome + 1.0 * sum(cusps) - 0.8 * bump(0.0, 0.0, 0.2)
    fields = np.stack([
        dome,
        cusps[0] + cusps[2] - cusps[1] - cusps[3],
        y * dome,
        -bump(0.0, 0.0, 0.2),
        cusps[0],
    ])[:n_fields]
    coefficients = rng.standard_normal((n_shapes, n_fields)) * np.asarray(coefficient_sd[:n_fields])
    heights = mean_field + np.einsum("ij,jnm->inm", coefficients, fields)
    heights += noise_sd * rng.standard_normal(heights.shape)
    outline = 1.0 + outline_sd * rng.standard_normal(n_shapes)
    masks = radius[None] <= np.clip(outline, 0.7, 1.05)[:, None, None]
    heights = np.where(masks, heights, np.nan)
    return KnownSubspacePopulation(
        heights=heights, masks=masks, mean_field=mean_field, basis_fields=fields, coefficients=coefficients,
        pixel_size=float(pixel_size),
        params={"n_shapes": n_shapes, "shape": list(shape), "pixel_size": pixel_size, "n_fields": n_fields,
                "coefficient_sd": list(coefficient_sd[:n_fields]), "noise_sd": noise_sd,
                "outline_sd": outline_sd})



def compare_models(models: dict, X, masks=None, max_modes=10, n_samples=200, rng=0, distance="auto") -> dict:
    """Compactness, generalisation and specificity of several models on the same shapes, side by side.

    Parameters
    ----------
    models : {label: unfitted model}, e.g. {"PCA": PCAShapeModel(), "2D-PCA": TwoDPCAShapeModel()}.
    X, masks : training shapes (M, *feature_shape) and optional validity masks.

    Returns
    -------
    {label: {"compactness": ModeCurve (explained variance ratio), "generalisation": ModeCurve (mm),
    "specificity": ModeCurve (mm)}}
    """
    results = {}
    for label, model in models.items():
        fitted = clone(model).fit(X, masks=masks)
        variance = compactness(fitted)
        keep = variance.n_modes <= max_modes
        total = fitted.total_variance_
        results[label] = {
            "compactness": ModeCurve(variance.n_modes[keep], variance.value[keep] / total,
                                     variance.std_error[keep] / total, {**variance.params, "normalised": True}),
            "generalisation": generalisation(model, X, masks, max_modes=max_modes, distance=distance),
            "specificity": specificity(fitted, X, masks, n_samples=n_samples, max_modes=max_modes, rng=rng,
                                       distance=distance),
        }
    return results
