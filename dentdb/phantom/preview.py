"""PNG preview of a specimen: an axial and a sagittal slice with the truth labels outlined."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import labels as L
from ..volume import Volume

__all__ = ["render_preview"]

_COLOURS = {
    L.BASE: "tab:olive", L.SOFT_TISSUE: "tab:pink", L.TRABECULAR_BONE: "tab:orange",
    L.CORTICAL_BONE: "tab:red", L.PULP: "tab:purple", L.DENTINE: "tab:cyan", L.ENAMEL: "gold",
    L.METAL: "yellow", L.STONE: "tab:green",
}


def render_preview(volume: Volume, labels: np.ndarray | None, out_png, point_lps=None,
                   title: str = "") -> Path:
    """Write an axial and a sagittal slice through ``point_lps`` with label outlines.

    Parameters
    ----------
    volume : Volume
        Gray values.
    labels : ndarray or None
        Truth labels on the same grid (outlined per class); None draws the image only.
    out_png : path
        Output file.
    point_lps : array_like (3,), optional
        Slice position; defaults to the centroid of the tooth voxels (else the volume centre).
    title : str
        Figure title.

    Returns
    -------
    Path
        The written file.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    arr = volume.array
    if labels is not None and labels.shape != arr.shape:
        raise ValueError(f"labels shape {labels.shape} differs from volume shape {arr.shape}")
    if point_lps is None:
        teeth = np.argwhere(np.isin(labels, L.TOOTH_CLASSES + (L.STONE,))) if labels is not None else []
        kji = teeth.mean(axis=0) if len(teeth) else (np.asarray(arr.shape) - 1) / 2
    else:
        kji = volume.lps_to_index(np.asarray(point_lps, dtype=float))[::-1]
    k, j, i = (int(np.clip(round(v), 0, n - 1)) for v, n in zip(kji, arr.shape))
    di, dj, dk = volume.spacing
    # (title, image, labels, pixel size x, pixel size y, rows go down?)
    views = [
        (f"axial k={k}", arr[k], None if labels is None else labels[k], di, dj, True, "i (mm)", "j (mm)"),
        (f"sagittal i={i}", arr[:, :, i], None if labels is None else labels[:, :, i], dj, dk, False,
         "j (mm)", "k (mm)"),
    ]
    # window up to the enamel: metal would flatten everything else
    lo, hi = np.percentile(arr, [1, 99.9])
    hi = min(hi, 3500.0)
    fig, axes = plt.subplots(1, 2, figsize=(12, 6))
    for ax, (name, img, lab, px, py, down, xl, yl) in zip(axes, views):
        w, h = img.shape[1] * px, img.shape[0] * py
        extent = (0, w, h, 0) if down else (0, w, 0, h)
        ax.imshow(img, cmap="gray", vmin=lo, vmax=hi, extent=extent, origin="upper" if down else "lower",
                  interpolation="nearest")
        if lab is not None:
            xs = (np.arange(img.shape[1]) + 0.5) * px
            ys = (np.arange(img.shape[0]) + 0.5) * py
            for code, colour in _COLOURS.items():
                if (lab == code).any():
                    ax.contour(xs, ys, (lab == code).astype(float), levels=[0.5], colors=colour, linewidths=0.6)
        ax.set_title(name)
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
    handles = [plt.Line2D([], [], color=c, label=L.NAMES[code]) for code, c in _COLOURS.items()
               if labels is not None and (labels == code).any()]
    if handles:
        fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8)
    fig.suptitle(title)
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
