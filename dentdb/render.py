"""A PNG overview of a record: two orthogonal slices with the label overlay and a shaded view of
the tooth meshes. Headless (matplotlib Agg)."""
from __future__ import annotations

from pathlib import Path

import click
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from dentdb import labels as L  # noqa: E402
from dentdb.mesh import decimate_mesh  # noqa: E402
from dentdb.volume import Volume  # noqa: E402

__all__ = ["render_record_png", "render_command", "LABEL_COLOURS"]

LABEL_COLOURS = {
    L.BACKGROUND: (0, 0, 0, 0), L.BASE: (0.55, 0.45, 0.3, 0.5), L.SOFT_TISSUE: (0.9, 0.5, 0.5, 0.5),
    L.TRABECULAR_BONE: (0.6, 0.6, 0.2, 0.5), L.CORTICAL_BONE: (0.85, 0.85, 0.3, 0.5),
    L.PULP: (0.9, 0.1, 0.1, 0.6), L.DENTINE: (0.2, 0.5, 1.0, 0.45), L.ENAMEL: (0.3, 1.0, 0.5, 0.5),
    L.METAL: (1.0, 0.0, 1.0, 0.7), L.STONE: (0.7, 0.7, 0.7, 0.5),
}
_MAX_FACES_SHOWN = 15000


def _slice_centre(labels: np.ndarray | None, shape) -> np.ndarray:
    """Centre of the tooth voxels (else of the volume), array index order (k, j, i)."""
    if labels is not None:
        idx = np.argwhere(np.isin(labels[::2, ::2, ::2], L.TOOTH_CLASSES))
        if len(idx):
            return (idx.mean(0) * 2).astype(int)
    return np.asarray(shape) // 2


def _show_slice(ax, image, overlay, aspect, title):
    lo, hi = np.percentile(image, [1, 99.5])
    ax.imshow(image, cmap="gray", vmin=lo, vmax=hi, origin="lower", aspect=aspect,
              interpolation="nearest")
    if overlay is not None:
        cmap = ListedColormap([LABEL_COLOURS.get(c, (1, 1, 1, 0.5)) for c in range(256)])
        ax.imshow(overlay, cmap=cmap, vmin=0, vmax=255, origin="lower", aspect=aspect,
                  interpolation="nearest")
    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])


def _show_meshes(ax, meshes: dict):
    """Lambert-shaded tooth meshes (per-tooth outer surfaces, else the structure meshes)."""
    chosen = {n: m for n, m in meshes.items() if n.endswith("/outer")}
    if not chosen:
        chosen = {n: m for n, m in meshes.items() if n.startswith("structure/")}
    light = np.array([0.3, -0.5, 0.8])
    light /= np.linalg.norm(light)
    cmap = plt.get_cmap("tab10")
    all_pts = []
    budget = max(500, _MAX_FACES_SHOWN // max(1, len(chosen)))
    for n_mesh, (name, mesh) in enumerate(sorted(chosen.items())):
        if len(mesh.faces) > budget:
            mesh = decimate_mesh(mesh, budget)
        tris = mesh.vertices[mesh.faces]
        shade = 0.25 + 0.75 * np.clip(mesh.face_normals @ light, 0, 1)
        base = 0.45 + 0.55 * np.array(cmap(n_mesh % 10)[:3])  # pastel, so shading reads
        ax.add_collection3d(Poly3DCollection(tris, facecolors=shade[:, None] * base[None, :],
                                             edgecolor="none"))
        all_pts.append(mesh.vertices)
    if all_pts:
        pts = np.vstack(all_pts)
        centre, half = pts.mean(0), (pts.max(0) - pts.min(0)).max() / 2
        for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre):
            setter(c - half, c + half)
    ax.set_xlabel("L (mm)", fontsize=8)
    ax.set_ylabel("P (mm)", fontsize=8)
    ax.set_zlabel("S (mm)", fontsize=8)
    ax.set_title(f"{len(chosen)} surface(s)", fontsize=9)


def render_record_png(volume: Volume, labels: np.ndarray | None, meshes: dict, out_png) -> Path:
    """Write a PNG: two orthogonal slices through the teeth with labels, and the tooth meshes.

    Parameters
    ----------
    volume : Volume
    labels : ndarray of uint8 or None
        Label codes on the grid of ``volume`` (no overlay when None).
    meshes : dict of str to trimesh.Trimesh
        Meshes in LPS mm as named by :func:`dentdb.mesh.build_meshes`.
    out_png : path
        Output file.
    """
    if labels is not None and labels.shape != volume.shape:
        raise ValueError(f"render_record_png: labels shape {labels.shape} != volume {volume.shape}")
    out_png = Path(out_png)
    k0, j0, i0 = _slice_centre(labels, volume.shape)
    di, dj, dk = volume.spacing
    fig = plt.figure(figsize=(12, 4.2), dpi=110)
    ax1 = fig.add_subplot(1, 3, 1)
    _show_slice(ax1, volume.array[:, j0, :], None if labels is None else labels[:, j0, :], dk / di,
                f"slice j={j0} (rows: k, columns: i)")
    ax2 = fig.add_subplot(1, 3, 2)
    _show_slice(ax2, volume.array[:, :, i0], None if labels is None else labels[:, :, i0], dk / dj,
                f"slice i={i0} (rows: k, columns: j)")
    ax3 = fig.add_subplot(1, 3, 3, projection="3d")
    _show_meshes(ax3, meshes)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png)
    plt.close(fig)
    return out_png


@click.command("render")
@click.option("--db", "db_path", required=True, type=click.Path(exists=True, file_okay=False),
              help="Database folder.")
@click.argument("record_id")
@click.option("--out", "out_png", required=True, type=click.Path(dir_okay=False),
              help="PNG file to write.")
def render_command(db_path, record_id, out_png):
    """Render RECORD_ID of the database as a PNG (slices with labels + tooth meshes)."""
    from dentdb.cli import open_database, resolve_record

    db = open_database(db_path)
    record = db.record(resolve_record(db, record_id))
    if not record.has_volume:
        raise click.ClickException(f"record {record.record_id} was stored without its volume "
                                   "(ingest --no-volume): nothing to render")
    meshes = {name: record.mesh(name) for name in record.mesh_names()}
    path = render_record_png(record.volume(), record.labels(), meshes, out_png)
    click.echo(str(path))
