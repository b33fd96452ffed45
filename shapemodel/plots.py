"""PNG figures of shape priors (matplotlib, headless Agg backend).

explained variance, the mean height map, each leading mode at -sd / mean / +sd, and
evaluation curves (compactness, generalisation, specificity) of several models side by side.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (backend must be chosen first)
import numpy as np  # noqa: E402


def _height_map_model(model):
    if len(model.feature_shape_) != 2:
        raise ValueError(f"model: height-map figures need a feature shape (n, m), got {model.feature_shape_}")


def _save(figure, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(figure)
    return path


def plot_explained_variance(model, path) -> Path:
    """Bar chart of each mode's explained variance ratio with the cumulative curve."""
    ratio = model.explained_variance_ratio_
    modes = np.arange(1, len(ratio) + 1)
    figure, axes = plt.subplots(figsize=(6, 4))
    axes.bar(modes, 100 * ratio, color="tab:blue", label="per mode")
    axes.plot(modes, 100 * np.cumsum(ratio), "o-", color="tab:red", label="cumulative")
    axes.set_xlabel("mode")
    axes.set_ylabel("explained variance (%)")
    axes.set_title(f"{model.model_type}: {len(ratio)} modes, {model.n_samples_} shapes")
    axes.set_ylim(0, 105)
    axes.legend()
    return _save(figure, path)


def plot_mean_shape(model, path, pixel_size=1.0) -> Path:
    """The mean height map (mm), blank outside the model mask."""
    _height_map_model(model)
    n, m = model.feature_shape_
    figure, axes = plt.subplots(figsize=(5, 4))
    image = axes.imshow(model.mean_shape_, cmap="viridis", extent=(0, m * pixel_size, n * pixel_size, 0))
    figure.colorbar(image, ax=axes, label="height (mm)")
    axes.set_title(f"{model.model_type} mean shape")
    axes.set_xlabel("mm" if pixel_size != 1.0 else "column")
    axes.set_ylabel("mm" if pixel_size != 1.0 else "row")
    return _save(figure, path)


def plot_modes(model, path, n_modes=3, sd=3.0) -> Path:
    """Rows: leading modes; columns: mean - sd SD, mean, mean + sd SD, and the difference (+sd) - (-sd)."""
    _height_map_model(model)
    n_modes = min(int(n_modes), model.n_components_)
    mean = model.mean_shape_
    shapes = [(model.mode_shape(i, -sd), model.mode_shape(i, sd)) for i in range(n_modes)]
    low = min(np.nanmin(mean), *(np.nanmin(s) for pair in shapes for s in pair))
    high = max(np.nanmax(mean), *(np.nanmax(s) for pair in shapes for s in pair))
    figure, axes = plt.subplots(n_modes, 4, figsize=(12, 2.8 * n_modes), squeeze=False)
    for i, (minus, plus) in enumerate(shapes):
        for j, (image, title) in enumerate(((minus, f"mode {i + 1}: -{sd:g} SD"), (mean, "mean"),
                                            (plus, f"mode {i + 1}: +{sd:g} SD"))):
            shown = axes[i, j].imshow(image, cmap="viridis", vmin=low, vmax=high)
            axes[i, j].set_title(title)
            axes[i, j].axis("off")
        figure.colorbar(shown, ax=axes[i, :3].tolist(), label="height (mm)", shrink=0.8)
        difference = plus - minus
        limit = np.nanmax(np.abs(difference))
        shown = axes[i, 3].imshow(difference, cmap="RdBu_r", vmin=-limit, vmax=limit)
        axes[i, 3].set_title(f"+{sd:g} SD minus -{sd:g} SD")
        axes[i, 3].axis("off")
        figure.colorbar(shown, ax=axes[i, 3], label="mm", shrink=0.8)
    return _save(figure, path)


def plot_mode_curves(curves: dict, path, ylabel="mm", title="") -> Path:
    """Curves {label: ModeCurve} against the number of modes, with standard-error bars."""
    figure, axes = plt.subplots(figsize=(6, 4))
    for label, curve in curves.items():
        axes.errorbar(curve.n_modes, curve.value, yerr=curve.std_error, marker="o", capsize=3, label=label)
    axes.set_xlabel("number of modes")
    axes.set_ylabel(ylabel)
    axes.set_title(title)
    axes.legend()
    return _save(figure, path)


def plot_prior_figures(model, out_dir, n_modes=3, sd=3.0, pixel_size=1.0) -> list[Path]:
    """All figures of one height-map prior into ``out_dir``; returns the PNG paths."""
    out_dir = Path(out_dir)
    return [plot_explained_variance(model, out_dir / "explained_variance.png"),
            plot_mean_shape(model, out_dir / "mean_shape.png", pixel_size=pixel_size),
            plot_modes(model, out_dir / "modes.png", n_modes=n_modes, sd=sd)]


MEASURE_LABELS = {"compactness": "explained variance (fraction)", "generalisation": "generalisation (mm)",
                  "specificity": "specificity (mm)"}


def plot_model_comparison(results: dict, out_dir) -> list[Path]:
    """One PNG per measure of :func:`shapemodel.metrics.compare_models` results, models side by side."""
    out_dir = Path(out_dir)
    measures = next(iter(results.values())).keys()
    return [plot_mode_curves({label: curves[measure] for label, curves in results.items()},
                             out_dir / f"{measure}.png", ylabel=MEASURE_LABELS.get(measure, measure), title=measure)
            for measure in measures]
