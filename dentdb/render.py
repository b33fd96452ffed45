"""A PNG overview of a record: two orthogonal slices with the label overlay, a colour legend and
a millimetre scale bar, and a shaded view of the tooth meshes. Headless (matplotlib Agg).

The label and tooth colours are defined here once, for the pictures and for the 3D Slicer colour
tables that ``dentdb export`` writes beside label maps (:func:`slicer_colour_table`). matplotlib is
imported only to draw, so the colour tables cost no matplotlib import.
"""
from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from dentdb import labels as L
from dentdb.cli import DB_OPTION, EXIT_STATUS_HELP
from dentdb.volume import Volume

__all__ = ["render_record_png", "record_figure", "render_command", "LABEL_COLOURS",
           "TOOTH_COLOURS", "label_colour_entries", "instance_colour_entries",
           "slicer_colour_table", "scale_bar_length"]

# RGBA in 0..1; the alpha is the overlay's opacity on the gray slices.
LABEL_COLOURS = {
    L.BACKGROUND: (0, 0, 0, 0), L.BASE: (0.55, 0.45, 0.3, 0.5), L.SOFT_TISSUE: (0.9, 0.5, 0.5, 0.5),
    L.TRABECULAR_BONE: (0.6, 0.6, 0.2, 0.5), L.CORTICAL_BONE: (0.85, 0.85, 0.3, 0.5),
    L.PULP: (0.9, 0.1, 0.1, 0.6), L.DENTINE: (0.2, 0.5, 1.0, 0.45), L.ENAMEL: (0.3, 1.0, 0.5, 0.5),
    L.METAL: (1.0, 0.0, 1.0, 0.7), L.STONE: (0.7, 0.7, 0.7, 0.5),
}
# One colour per tooth instance, cycled (matplotlib's tab10 palette).
TOOTH_COLOURS = ((0.122, 0.467, 0.706), (1.0, 0.498, 0.055), (0.173, 0.627, 0.173),
                 (0.839, 0.153, 0.157), (0.58, 0.404, 0.741), (0.549, 0.337, 0.294),
                 (0.89, 0.467, 0.761), (0.498, 0.498, 0.498), (0.737, 0.741, 0.133),
                 (0.09, 0.745, 0.812))
_MAX_FACES_SHOWN = 15000
_SCALE_STEPS_MM = (0.5, 1, 2, 5, 10, 20, 50, 100, 200)


def label_colour_entries() -> list[tuple[int, str, tuple]]:
    """(code, name, RGBA) of every tissue label, background first."""
    return [(code, L.NAMES[code], LABEL_COLOURS.get(code, (1, 1, 1, 0.5))) for code in sorted(L.NAMES)]


def instance_colour_entries(teeth: list[dict]) -> list[tuple[int, str, tuple]]:
    """(code, name, RGBA) of a tooth instance map: 0 background, then ``tooth_<k>_<type>``."""
    entries = [(0, "background", (0, 0, 0, 0))]
    for n, tooth in enumerate(sorted(teeth, key=lambda t: int(t["index"]))):
        kind = tooth.get("tooth_type") or "tooth"
        entries.append((int(tooth["index"]), f"tooth_{int(tooth['index'])}_{kind}",
                        TOOTH_COLOURS[n % len(TOOTH_COLOURS)] + (1.0,)))
    return entries


def slicer_colour_table(entries, title: str) -> str:
    """A 3D Slicer colour table (``.ctbl``): one ``code name R G B A`` line (0-255) per entry.

    Slicer reads it as a colour node; set as a label map's colour node it names each value.
    """
    lines = [f"# dentdb {title} colour table", f"# {len(entries)} values"]
    for code, name, rgba in entries:
        rgba = tuple(rgba) + (1.0,) * (4 - len(rgba))
        # Slicer hides alpha-0 entries; the background is the only one meant to be invisible.
        channels = [round(255 * c) for c in rgba[:3]] + [0 if code == 0 else 255]
        lines.append(f"{int(code)} {name.replace(' ', '_')} " + " ".join(str(c) for c in channels))
    return "\n".join(lines) + "\n"


def scale_bar_length(extent_mm: float) -> float:
    """A round bar length (0.5, 1, 2, 5, 10 ... mm) at most a quarter of ``extent_mm``."""
    fitting = [step for step in _SCALE_STEPS_MM if step <= extent_mm / 4]
    return fitting[-1] if fitting else _SCALE_STEPS_MM[0]


def _slice_centre(labels: np.ndarray | None, shape) -> np.ndarray:
    """Centre of the tooth voxels (else of the volume), array index order (k, j, i)."""
    if labels is not None:
        idx = np.argwhere(np.isin(labels[::2, ::2, ::2], L.TOOTH_CLASSES))
        if len(idx):
            return (idx.mean(0) * 2).astype(int)
    return np.asarray(shape) // 2


def _show_slice(ax, image, overlay, aspect, title, column_mm):
    """A gray slice with its label overlay and a scale bar; ``column_mm`` is the width of one
    image column in mm (rows are scaled by ``aspect``)."""
    from matplotlib.colors import ListedColormap
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    lo, hi = np.percentile(image, [1, 99.5])
    ax.imshow(image, cmap="gray", vmin=lo, vmax=hi, origin="lower", aspect=aspect,
              interpolation="nearest")
    if overlay is not None:
        cmap = ListedColormap([LABEL_COLOURS.get(c, (1, 1, 1, 0.5)) for c in range(256)])
        ax.imshow(overlay, cmap=cmap, vmin=0, vmax=255, origin="lower", aspect=aspect,
                  interpolation="nearest")
    bar_mm = scale_bar_length(image.shape[1] * column_mm)
    ax.add_artist(AnchoredSizeBar(ax.transData, bar_mm / column_mm, f"{bar_mm:g} mm", "lower right",
                                  pad=0.4, color="white", frameon=False,
                                  size_vertical=max(image.shape[0] / 80, 0.5),
                                  fontproperties={"size": 8}))
    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])


def _show_meshes(ax, meshes: dict):
    """Lambert-shaded tooth meshes (per-tooth outer surfaces, else the structure meshes), with a
    legend naming each surface."""
    from matplotlib.patches import Patch
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from dentdb.mesh import decimate_mesh

    chosen = {n: m for n, m in meshes.items() if n.endswith("/outer")}
    if not chosen:
        chosen = {n: m for n, m in meshes.items() if n.startswith("structure/")}
    light = np.array([0.3, -0.5, 0.8])
    light /= np.linalg.norm(light)
    all_pts, handles = [], []
    budget = max(500, _MAX_FACES_SHOWN // max(1, len(chosen)))
    for n_mesh, (name, mesh) in enumerate(sorted(chosen.items())):
        if len(mesh.faces) > budget:
            mesh = decimate_mesh(mesh, budget)
        tris = mesh.vertices[mesh.faces]
        shade = 0.25 + 0.75 * np.clip(mesh.face_normals @ light, 0, 1)
        base = 0.45 + 0.55 * np.array(TOOTH_COLOURS[n_mesh % len(TOOTH_COLOURS)])  # pastel, so shading reads
        ax.add_collection3d(Poly3DCollection(tris, facecolors=shade[:, None] * base[None, :],
                                             edgecolor="none"))
        handles.append(Patch(color=base, label=name))
        all_pts.append(mesh.vertices)
    if all_pts:
        pts = np.vstack(all_pts)
        centre, half = pts.mean(0), (pts.max(0) - pts.min(0)).max() / 2
        for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre):
            setter(c - half, c + half)
        ax.legend(handles=handles, loc="upper left", fontsize=7, frameon=False)
    ax.set_xlabel("L (mm)", fontsize=8)
    ax.set_ylabel("P (mm)", fontsize=8)
    ax.set_zlabel("S (mm)", fontsize=8)
    ax.set_title(f"{len(chosen)} surface(s)", fontsize=9)


def record_figure(volume: Volume, labels: np.ndarray | None, meshes: dict):
    """The overview figure of :func:`render_record_png` (a matplotlib Figure, not yet saved).

    The slices carry a scale bar in mm and, below them, a legend of the tissue labels they show.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    if labels is not None and labels.shape != volume.shape:
        raise ValueError(f"render_record_png: labels shape {labels.shape} != volume {volume.shape}")
    k0, j0, i0 = _slice_centre(labels, volume.shape)
    di, dj, dk = volume.spacing
    overlays = [None, None] if labels is None else [labels[:, j0, :], labels[:, :, i0]]
    fig = plt.figure(figsize=(12, 4.6), dpi=110)
    ax1 = fig.add_subplot(1, 3, 1)
    _show_slice(ax1, volume.array[:, j0, :], overlays[0], dk / di,
                f"slice j={j0} (rows: k, columns: i)", di)
    ax2 = fig.add_subplot(1, 3, 2)
    _show_slice(ax2, volume.array[:, :, i0], overlays[1], dk / dj,
                f"slice i={i0} (rows: k, columns: j)", dj)
    ax3 = fig.add_subplot(1, 3, 3, projection="3d")
    _show_meshes(ax3, meshes)
    shown = sorted(set().union(*(np.unique(o).tolist() for o in overlays if o is not None))
                   - {L.BACKGROUND})
    fig.tight_layout(rect=(0, 0.08 if shown else 0, 1, 1))
    if shown:
        handles = [Patch(color=LABEL_COLOURS.get(c, (1, 1, 1, 0.5))[:3], label=L.NAMES.get(c, str(c)))
                   for c in shown]
        fig.legend(handles=handles, loc="lower left", bbox_to_anchor=(0.02, 0.0), ncol=len(handles),
                   fontsize=8, frameon=False, title="labels", title_fontsize=8)
    return fig


def render_record_png(volume: Volume, labels: np.ndarray | None, meshes: dict, out_png) -> Path:
    """Write a PNG: two orthogonal slices through the teeth with labels, a legend and scale bars,
    and the tooth meshes.

    Parameters
    ----------
    volume : Volume
    labels : ndarray of uint8 or None
        Label codes on the grid of ``volume`` (no overlay when None).
    meshes : dict of str to trimesh.Trimesh
        Meshes in LPS mm as named by :func:`dentdb.mesh.build_meshes`.
    out_png : path
        Output file, written atomically.
    """
    import matplotlib.pyplot as plt

    from dentdb import atomic

    out_png = Path(out_png)
    fig = record_figure(volume, labels, meshes)
    try:
        with atomic.atomic_path(out_png) as tmp:
            fig.savefig(tmp, format="png")
    finally:
        plt.close(fig)
    return out_png


@click.command("render", epilog=EXIT_STATUS_HELP)
@DB_OPTION
@click.argument("record_id")
@click.option("--out", "out_png", required=True, type=click.Path(dir_okay=False),
              help="PNG file to write.")
def render_command(db_path, record_id, out_png):
    """Render RECORD_ID (id or unique prefix) as a PNG: two slices with the label overlay, a
    legend of the labels and mm scale bars, and the tooth meshes."""
    from dentdb.cli import BadInput, open_database, resolve_record

    db = open_database(db_path)
    record = db.record(resolve_record(db, record_id))
    if not record.has_volume:
        raise BadInput(f"record {record.record_id} has no volume (ingested with --no-volume or "
                       "shared with --no-volumes): nothing to render")
    meshes = {name: record.mesh(name) for name in record.mesh_names()}
    path = render_record_png(record.volume(), record.labels(), meshes, out_png)
    click.echo(str(path))
