"""``dentdb prior``: build shape priors from a database group, inspect and export them.

Group results read from the store (``db.get_result(kind, name)``):

- ``heightmaps`` results: arrays ``heights`` (M, n, m) mm, ``masks`` (M, n, m) bool (else NaN marks
  missing pixels), ``record_ids`` (M,), grid geometry ``pixel_size``/``origin``/``axis``/``frame``
  as arrays (optionally under ``grid/``) or attrs;
- ``correspondence`` results: arrays ``points`` (or ``vertices``) (M, N, 3) mm, ``faces`` (F, 3),
  ``record_ids`` (M,).

The group's members are the result's records that match the ``--group`` query.

The model classes (scikit-learn) are imported by the commands that fit models, so that
``dentdb prior info`` starts fast.
"""
from __future__ import annotations

import json
from pathlib import Path

import click
import h5py
import numpy as np

from dentdb.cli import DB_PATH, BadInput

from .io import GRID_KEYS, PRIOR_FORMAT, export_npz, load_prior, write_prior
from .statismo import read_statismo, write_statismo_model
from .training import FILL_METHODS

SOURCE_KINDS = {"heightmaps": "heightmaps", "points": "correspondence"}
METHODS = ("pca", "2dpca", "2d2pca")


def _first(arrays: dict, names, what: str, source: str):
    for name in names:
        if name in arrays:
            return arrays[name]
    raise ValueError(f"{source}: no {what} array (looked for {', '.join(names)}; has {', '.join(sorted(arrays))})")


def _grid(arrays: dict, attrs: dict) -> dict:
    grid = {}
    for key in GRID_KEYS:
        for container, name in ((arrays, key), (arrays, f"grid/{key}"), (attrs, key), (attrs.get("grid", {}), key)):
            if isinstance(container, dict) and name in container:
                grid[key] = np.asarray(container[name], dtype=np.float64)
                break
    if "pixel_size" in grid and grid["pixel_size"].size == 1:
        grid["pixel_size"] = grid["pixel_size"].reshape(())
    return grid


def parse_n_components(text):
    """None, an int count or a float variance fraction from a command-line string."""
    if text is None or str(text).lower() in ("", "all", "none"):
        return None
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"--n-components: expected an int, a fraction or 'all', got {text!r}") from None


def make_model(method, n_components=None, k=10, k_rows=10, min_valid_fraction=1.0, fill="mean", fill_modes=3):
    """An unfitted model for ``method`` in pca | 2dpca | 2d2pca."""
    from .pca import PCAShapeModel
    from .pca2d import TwoDPCAShapeModel, TwoSidedTwoDPCAShapeModel

    common = {"n_components": n_components, "min_valid_fraction": min_valid_fraction, "fill": fill,
              "fill_modes": fill_modes}
    if method == "pca":
        return PCAShapeModel(**common)
    if method == "2dpca":
        return TwoDPCAShapeModel(k=k, **common)
    if method == "2d2pca":
        return TwoSidedTwoDPCAShapeModel(k=k, k_rows=k_rows, **common)
    raise ValueError(f"method: must be one of {METHODS}, got {method!r}")


def resolve_source(db, source):
    """(kind, name) of the group result to build from; default: the database's only height-map result."""
    if source is None:
        names = db.list_results("heightmaps")
        if len(names) != 1:
            raise ValueError(f"--source: give heightmaps:NAME or points:NAME (height-map results: {names or 'none'})")
        return "heightmaps", names[0]
    prefix, _, name = str(source).partition(":")
    if prefix not in SOURCE_KINDS or not name:
        raise ValueError(f"--source: expected heightmaps:NAME or points:NAME, got {source!r}")
    return SOURCE_KINDS[prefix], name


def load_group(db, group="", source=None) -> dict:
    """The training data of a group: the source result's records that match the ``group`` query.

    Returns a dict: kind ("heightmaps" | "correspondence"), label ("kind:name"), data (M, ...) mm,
    masks (M, n, m) bool or None, record_ids (M,), grid (dict or None), faces ((F, 3) or None),
    attrs (the source result's attrs).
    """
    kind, name = resolve_source(db, source)
    label = f"{kind}:{name}"
    arrays, attrs = db.get_result(kind, name)
    record_ids = np.asarray(_first(arrays, ("record_ids",), "record_ids", label)).astype(str)
    members = set(db.query(group)["record_id"].astype(str)) if group else set(record_ids)
    selected = np.flatnonzero(np.isin(record_ids, sorted(members)))
    if len(selected) < 3:
        raise ValueError(f"--group: {len(selected)} of the {len(record_ids)} records in {label} match "
                         f"{group!r}; a prior needs at least 3")
    group_data = {"kind": kind, "label": label, "record_ids": record_ids[selected], "attrs": attrs,
                  "masks": None, "grid": None, "faces": None}
    if kind == "heightmaps":
        heights = np.asarray(_first(arrays, ("heights", "height_maps"), "heights", label), dtype=np.float64)
        masks = arrays.get("masks", arrays.get("mask"))
        group_data.update(data=heights[selected], grid=_grid(arrays, attrs) or None,
                          masks=None if masks is None else np.asarray(masks, dtype=bool)[selected])
    else:
        points = np.asarray(_first(arrays, ("points", "vertices"), "points", label), dtype=np.float64)
        group_data.update(data=points[selected], faces=np.asarray(_first(arrays, ("faces",), "faces", label)))
    return group_data


def build_prior(db, out, *, group="", method="pca", source=None, n_components=None, k=10, k_rows=10,
                min_valid_fraction=1.0, fill="mean", fill_modes=3):
    """Fit a prior on the members of a database group and write it to ``out``; returns (model, path).

    Parameters
    ----------
    db : dentdb.store.Database. out : output prior file (HDF5).
    group : query filter selecting the member records (empty: every record of the source result).
    method : pca | 2dpca | 2d2pca. source : heightmaps:NAME or points:NAME (see :func:`resolve_source`).
    n_components, k, k_rows, min_valid_fraction, fill, fill_modes : model parameters.
    """
    training = load_group(db, group, source)
    if training["kind"] != "heightmaps" and method != "pca":
        raise ValueError(f"--method: {method} works on height maps only; use pca for {training['label']}")
    model = make_model(method, n_components, k, k_rows, min_valid_fraction, fill, fill_modes)
    model.fit(training["data"], masks=training["masks"])
    attrs = training["attrs"]
    params = {"source": training["label"], "group": group, "method": method,
              "source_params": attrs.get("params", {}), "source_dentdb_version": attrs.get("dentdb_version", "")}
    path = write_prior(out, model, grid=training["grid"], faces=training["faces"], record_ids=training["record_ids"],
                       group_query=group, source=training["label"], params=params)
    return model, path


def evaluate_group(db, out_dir, *, group="", source=None, methods=("pca", "2dpca"), max_modes=10, n_samples=200,
                   k=10, k_rows=10, min_valid_fraction=1.0, fill="mean", fill_modes=3) -> dict:
    """Compactness, generalisation and specificity of several methods on a group; PNGs + metrics.json."""
    from .metrics import compare_models
    from .plots import plot_model_comparison

    training = load_group(db, group, source)
    models = {method: make_model(method, None, k, k_rows, min_valid_fraction, fill, fill_modes) for method in methods}
    results = compare_models(models, training["data"], training["masks"], max_modes=max_modes, n_samples=n_samples)
    out_dir = Path(out_dir)
    paths = plot_model_comparison(results, out_dir)
    summary = {"source": training["label"], "group": group, "n_training": len(training["record_ids"]),
               "record_ids": training["record_ids"].tolist(),
               "measures": {method: {measure: {"n_modes": curve.n_modes.tolist(), "value": curve.value.tolist(),
                                               "std_error": curve.std_error.tolist()}
                                     for measure, curve in curves.items()}
                            for method, curves in results.items()}}
    (out_dir / "metrics.json").write_text(json.dumps(summary, indent=1))
    return {"results": results, "figures": paths, "metrics": out_dir / "metrics.json"}


CELL_NAMES = {"POLYGON_MESH": "triangles", "VOLUME_MESH": "tetrahedra"}


def describe(path) -> str:
    """A short human-readable summary of a prior or statismo file."""
    try:
        with h5py.File(path, "r") as f:
            is_prior = f.attrs.get("format") in (PRIOR_FORMAT, PRIOR_FORMAT.encode())
            is_statismo = not is_prior and ("model" in f or "representer" in f)
    except OSError as error:
        raise ValueError(f"{path}: unreadable HDF5 ({' '.join(str(error).split())})") from None
    if not (is_prior or is_statismo):
        raise ValueError(f"{path}: neither a dentdb prior (no format attribute) nor a statismo model")
    if is_statismo:
        model = read_statismo(path)
        total = float(model.variance.sum())
        ratio = model.variance / total if total > 0 else np.zeros_like(model.variance)
        cells = (f"{len(model.cells)} {CELL_NAMES[model.dataset_type]}" if model.cells is not None
                 else "no cells (a point set)")
        lines = [f"{path}: statismo {model.version[0]}.{model.version[1]} {model.dataset_type} model "
                 f"({model.representer_attrs.get('name', 'unnamed representer')})",
                 f"points {len(model.mean)}, {cells}, modes {model.n_components}, "
                 f"noise variance {model.noise_variance:g}",
                 f"builder {model.model_info.get('builder_name') or '?'}, "
                 f"{len(model.model_info.get('data_uris', []))} data sets",
                 "variance share of the first modes: " + ", ".join(f"{100 * r:.1f}%" for r in ratio[:5])]
        if model.ignored_groups:
            lines.append("ignored (not part of the shape model): "
                         + ", ".join(f"/{name}" for name in model.ignored_groups))
        return "\n".join(lines)
    prior = load_prior(path)
    ratio = prior["variances"] / prior["total_variance"]
    lines = [f"{path}: dentdb prior {prior['model_type']} on {prior['data_kind']} "
             f"{tuple(prior['mean'].shape)}",
             f"modes {prior['n_components']}, training shapes {prior['n_training']}, "
             f"explained {100 * ratio.sum():.1f}% (first: " + ", ".join(f"{100 * r:.1f}%" for r in ratio[:5]) + ")",
             f"mask: {int(prior['mask'].sum())} of {prior['mask'].size} values",
             f"group {prior['group_query'] or '(all records)'!r} from {prior['source'] or '-'}, "
             f"{len(prior['record_ids'])} records",
             f"created {prior['created']} with dentdb {prior['dentdb_version']}"]
    grid = {key.split("/", 1)[1]: np.round(value, 4).tolist() for key, value in prior.items()
            if key.startswith("grid/")}
    if grid:
        lines.append(f"grid {json.dumps(grid)}")
    return "\n".join(lines)


def export_prior(path, fmt, out) -> Path:
    """Export a prior file as npz, or as statismo (point models with faces only)."""
    if fmt == "npz":
        return export_npz(path, out)
    if fmt == "statismo":
        prior = load_prior(path)
        if prior["data_kind"] != "points" or "faces" not in prior:
            raise ValueError(f"{path}: statismo export needs a point model with faces, this is a "
                             f"{prior['data_kind']} {prior['model_type']} prior")
        from .pca import PCAShapeModel

        uris = list(prior["record_ids"]) or None
        return write_statismo_model(out, PCAShapeModel.from_prior(prior, source=path), prior["faces"],
                                    data_uris=uris)
    raise ValueError(f"--format: must be npz or statismo, got {fmt!r}")


def _run(action):
    """Bad input becomes a one-line error with exit status 2 instead of a traceback."""
    try:
        return action()
    except KeyError as error:  # str() of a KeyError quotes its message
        raise BadInput(str(error.args[0]) if error.args else "missing key") from None
    except (ValueError, OSError) as error:
        raise BadInput(str(error)) from None


@click.group("prior")
def prior():
    """Statistical shape priors (PCA, 2D-PCA) for shape-from-shading."""


@prior.command("build")
@click.option("--db", "db_path", required=True, type=DB_PATH,
              help="database folder, or a release file")
@click.option("--group", default="", help="query filter selecting the member records (default: all)")
@click.option("--method", type=click.Choice(METHODS), default="pca", show_default=True)
@click.option("--source", default=None, help="heightmaps:NAME or points:NAME (default: the only height-map result)")
@click.option("--n-components", default=None, help="modes: a count, a variance fraction (e.g. 0.98) or 'all'")
@click.option("--k", default=10, show_default=True, help="2D-PCA: eigenvectors of G kept (columns)")
@click.option("--k-rows", default=10, show_default=True, help="(2D)^2PCA: row eigenvectors kept")
@click.option("--min-valid-fraction", default=1.0, show_default=True,
              help="a pixel is modelled if valid in this fraction of the maps (1 = intersection)")
@click.option("--fill", type=click.Choice(FILL_METHODS), default="mean", show_default=True,
              help="filling of a map's missing pixels inside the model mask (pca: iterative, best for union masks)")
@click.option("--fill-modes", default=3, show_default=True, help="rank of the iterative pca fill")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="prior HDF5 file to write")
@click.option("--figures", default=None, type=click.Path(file_okay=False),
              help="also write PNG figures (height maps) into this folder")
def build_command(db_path, group, method, source, n_components, k, k_rows, min_valid_fraction, fill, fill_modes,
                  out, figures):
    """Build a prior from the group's height maps or corresponded points."""
    from dentdb.store import open as open_database

    def action():
        model, path = build_prior(open_database(db_path, create=False), out, group=group, method=method,
                                  source=source, n_components=parse_n_components(n_components), k=k,
                                  k_rows=k_rows, min_valid_fraction=min_valid_fraction, fill=fill,
                                  fill_modes=fill_modes)
        click.echo(f"{path}: {model.model_type} prior, {model.n_components_} modes from {model.n_samples_} "
                   f"shapes, {100 * model.explained_variance_ratio_.sum():.1f}% of the variance")
        if figures and len(model.feature_shape_) == 2 and model.feature_shape_[1] != 3:
            from .plots import plot_prior_figures

            for figure in plot_prior_figures(model, figures):
                click.echo(str(figure))

    _run(action)


@prior.command("info")
@click.argument("path", type=click.Path(exists=True, dir_okay=False))
def info_command(path):
    """Summarise a prior (or statismo) file."""
    if not h5py.is_hdf5(path):
        raise BadInput(f"{path}: not an HDF5 file (prior and statismo files are HDF5)")
    click.echo(_run(lambda: describe(path)))


@prior.command("export")
@click.argument("path", type=click.Path(exists=True, dir_okay=False))
@click.option("--format", "fmt", type=click.Choice(["npz", "statismo"]), required=True)
@click.option("--out", required=True, type=click.Path(dir_okay=False))
def export_command(path, fmt, out):
    """Export a prior as NPZ (numpy only) or statismo HDF5 (mesh point models)."""
    click.echo(str(_run(lambda: export_prior(path, fmt, out))))


@prior.command("evaluate")
@click.option("--db", "db_path", required=True, type=DB_PATH,
              help="database folder, or a release file")
@click.option("--group", default="", help="query filter selecting the member records (default: all)")
@click.option("--source", default=None, help="heightmaps:NAME or points:NAME")
@click.option("--methods", default="pca,2dpca", show_default=True, help="comma-separated methods to compare")
@click.option("--max-modes", default=10, show_default=True)
@click.option("--samples", "n_samples", default=200, show_default=True, help="random shapes for specificity")
@click.option("--k", default=10, show_default=True)
@click.option("--k-rows", default=10, show_default=True)
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="folder for the figures and the metrics file")
def evaluate_command(db_path, group, source, methods, max_modes, n_samples, k, k_rows, out_dir):
    """Compactness, generalisation and specificity of methods side by side."""
    from dentdb.store import open as open_database

    def action():
        chosen = tuple(method.strip() for method in methods.split(",") if method.strip())
        unknown = [method for method in chosen if method not in METHODS]
        if unknown or not chosen:
            raise ValueError(f"--methods: choose from {', '.join(METHODS)}, got {methods!r}")
        report = evaluate_group(open_database(db_path, create=False), out_dir, group=group, source=source,
                                methods=chosen, max_modes=max_modes, n_samples=n_samples, k=k, k_rows=k_rows)
        for method, curves in report["results"].items():
            click.echo(f"{method}: generalisation (mm) " + " ".join(f"{v:.3f}" for v in curves["generalisation"].value)
                       + " | specificity (mm) " + " ".join(f"{v:.3f}" for v in curves["specificity"].value))
        click.echo(str(report["metrics"]))

    _run(action)
