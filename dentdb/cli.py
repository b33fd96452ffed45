"""The ``dentdb`` command line: ingest scans, query the catalog, inspect and export records."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import click
import numpy as np

from . import __version__

__all__ = ["cli", "main"]

DB_OPTION = click.option("--db", "db_path", required=True, type=click.Path(file_okay=False),
                         help="Database folder (created by the first ingest).")
GROUP_FIELDS = ("specimen_kind", "jaw", "repair", "gender", "race")


def open_database(db_path: str):
    from .store import open as open_db

    try:
        return open_db(db_path, create=False)
    except (FileNotFoundError, ValueError) as exc:
        raise click.ClickException(str(exc)) from None


# Commands owned by other modules, imported only when used (matplotlib, open3d, gmsh are slow to
# import): name -> "module:click object".
LAZY_COMMANDS = {
    "phantom": "dentdb.phantom.cli:phantom",
    "render": "dentdb.render:render_command",
    "align": "shapemodel.cli:align_command",
    "correspond": "shapemodel.cli:correspond_command",
    "heightmaps": "shapemodel.cli:heightmaps_command",
    "prior": "shapemodel.prior_cli:prior",
    "fea": "fea.cli:fea",
}


class _LazyGroup(click.Group):
    """A click group that imports the LAZY_COMMANDS on demand."""

    def list_commands(self, ctx):
        return sorted(set(super().list_commands(ctx)) | set(LAZY_COMMANDS))

    def get_command(self, ctx, name):
        command = super().get_command(ctx, name)
        if command is None and name in LAZY_COMMANDS:
            import importlib

            module_name, attr = LAZY_COMMANDS[name].split(":")
            command = getattr(importlib.import_module(module_name), attr)
        return command


@click.group(cls=_LazyGroup,
             context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="dentdb")
def cli():
    """dentdb: CBCT scans of teeth and jaws into a research database, shape priors and FE models.

    Typical use: `dentdb ingest scans/ --db mydb`, then `dentdb query --db mydb 'jaw == "lower"'`.
    """


# ------------------------------------------------------------------------------------------------
# ingest


@cli.command()
@click.argument("paths", nargs=-1, required=True, type=click.Path(exists=True))
@DB_OPTION
@click.option("--manifest", type=click.Path(exists=True, dir_okay=False),
              help="CSV or JSON file of subject fields per series (key: series_uid or folder); "
                   "it wins over DICOM tags. Format: schemas/manifest.json.")
@click.option("--jobs", "-j", type=click.IntRange(min=1), default=1, show_default=True,
              help="Series ingested in parallel worker processes.")
@click.option("--force", is_flag=True, help="Re-ingest series already in the database.")
@click.option("--no-volume", is_flag=True,
              help="Do not keep the gray-value volume (geometry, labels and meshes are kept).")
@click.option("--no-segment", is_flag=True,
              help="Skip segmentation, tooth separation and meshing.")
@click.option("--max-voxels", type=click.IntRange(min=1), default=None,
              help="Reject series with more voxels than this (default 512^3), before reading pixels.")
@click.option("--param", "-p", "param_items", multiple=True, metavar="STAGE.NAME=VALUE",
              help="A stage parameter, e.g. segment.beta=0.8 or mesh.target_faces=20000 (stages: "
                   "read, segment, teeth, mesh; VALUE is JSON or text). Repeatable; all parameters "
                   "are saved in each record's provenance.")
@click.option("--wait", "wait_seconds", type=click.FloatRange(min=0), default=2.0, show_default=True,
              help="Seconds to wait for another ingest into the same database before giving up.")
@click.option("--quiet", "-q", is_flag=True, help="No progress bar and no per-series messages.")
@click.option("--json", "as_json", is_flag=True,
              help="Print a machine-readable JSON summary on stdout instead of the summary line.")
def ingest(paths, db_path, manifest, jobs, force, no_volume, no_segment, max_voxels, param_items,
           wait_seconds, quiet, as_json):
    """Ingest every DICOM series found under PATHS (folders are walked recursively, files are
    recognised by content) as one record each.

    Exit status: 0 when nothing was rejected, 1 when a series was rejected, 2 on bad arguments
    (unreadable manifest, bad manifest row), 3 when another process is writing to the database.
    """
    from .metadata import ManifestError
    from .pipeline import ingest as run_ingest
    from .store import DatabaseBusy

    params = _stage_params(param_items)
    if max_voxels:
        params.setdefault("read", {})["max_voxels"] = max_voxels
    try:
        summary = run_ingest(list(paths), db_path, manifest=manifest, jobs=jobs, force=force,
                             store_volume=not no_volume, segment=not no_segment, params=params,
                             progress=not quiet and not as_json, lock_timeout=wait_seconds)
    except ManifestError as exc:
        click.echo(f"dentdb ingest: {exc}", err=True)
        sys.exit(2)
    except DatabaseBusy as exc:
        click.echo(f"dentdb ingest: {exc}", err=True)
        sys.exit(3)
    except (FileNotFoundError, ValueError) as exc:
        click.echo(f"dentdb ingest: {exc}", err=True)
        sys.exit(2)
    if as_json:
        click.echo(json.dumps(summary.to_dict(), indent=2))
    else:
        if not quiet:  # rejections were reported as they happened, above the progress bar
            for series, message in summary.warnings:
                click.echo(f"warning: {series}: {message}", err=True)
            if not (summary.stored or summary.skipped or summary.rejected):
                click.echo(f"warning: no DICOM image series found under {', '.join(paths)}", err=True)
        click.echo(summary.line())
    sys.exit(0 if summary.ok else 1)


STAGES = ("read", "segment", "teeth", "mesh")


def _stage_params(items) -> dict:
    """``("segment.beta=0.8", ...)`` -> ``{"segment": {"beta": 0.8}}``; a bad item is a usage error."""
    params: dict = {}
    for item in items:
        key, sep, text = item.partition("=")
        stage, dot, name = key.strip().partition(".")
        if not sep or not dot or not name:
            raise click.BadParameter(f"{item!r}: expected STAGE.NAME=VALUE", param_hint="--param")
        if stage not in STAGES:
            raise click.BadParameter(f"{item!r}: unknown stage {stage!r} (one of {', '.join(STAGES)})",
                                     param_hint="--param")
        try:
            value = json.loads(text)
        except ValueError:
            value = text
        params.setdefault(stage, {})[name] = value
    return params


# ------------------------------------------------------------------------------------------------
# query


def _cell_text(value) -> str:
    """A catalog cell as text: lists ';'-joined (as in manifests), missing as '', floats to 10
    significant digits (spacings derived from positions carry float noise in the last digit)."""
    if isinstance(value, (list, tuple, np.ndarray)):
        return ";".join(_cell_text(v) for v in value)
    if value is None or (isinstance(value, float) and value != value):
        return ""
    if isinstance(value, (float, np.floating)):
        return f"{value:.10g}"
    return str(value)


@cli.command()
@DB_OPTION
@click.argument("filter_text", required=False, default="", metavar="[FILTER]")
@click.option("--format", "fmt", type=click.Choice(["table", "csv", "json"]), default="table",
              show_default=True, help="Output format.")
@click.option("--columns", "-c", default=None,
              help="Comma-separated columns to show (default: all catalogued fields).")
def query(db_path, filter_text, fmt, columns):
    """List the records matching FILTER, e.g.

    \b
      dentdb query --db DB 'gender == "F" and 18 <= age <= 30 and tooth_type == "mandibular_molar"'

    Fields are those of the catalog (schemas/subject.json plus has_volume, has_labels, n_meshes);
    operators ==, !=, <, <=, >, >=, in, and, or, not and parentheses. No code is ever run.
    """
    from .query import FilterError

    db = open_database(db_path)
    try:
        frame = db.query(filter_text)
    except FilterError as exc:
        click.echo(f"dentdb query: {exc}", err=True)
        sys.exit(2)
    if columns:
        wanted = [c.strip() for c in columns.split(",") if c.strip()]
        unknown = [c for c in wanted if c not in frame.columns]
        if unknown:
            click.echo(f"dentdb query: unknown column(s) {', '.join(unknown)}; "
                       f"known: {', '.join(frame.columns)}", err=True)
            sys.exit(2)
        frame = frame[wanted]
    if fmt == "json":
        from .params import json_default

        rows = [{k: (None if v is None or (isinstance(v, float) and v != v) else
                     list(v) if isinstance(v, tuple) else v) for k, v in row.items()}
                for row in frame.to_dict("records")]
        click.echo(json.dumps(rows, indent=2, default=json_default))
    elif fmt == "csv":
        text = frame.map(_cell_text).to_csv(index=False) if len(frame.columns) else ""
        click.echo(text, nl=False)
    else:
        if frame.empty:
            click.echo("no matching records")
        else:
            click.echo(frame.map(_cell_text).to_string(index=False))


# ------------------------------------------------------------------------------------------------
# info


def resolve_record(db, record: str) -> str:
    """A full record id from a unique prefix."""
    matches = [r for r in db.record_ids() if r.startswith(record)]
    if len(matches) == 1:
        return matches[0]
    if not matches:
        raise click.ClickException(f"{db.root}: no record {record!r}")
    raise click.ClickException(f"record prefix {record!r} is ambiguous: {', '.join(matches[:5])} ...")


@cli.command()
@DB_OPTION
@click.argument("record", required=False)
def info(db_path, record):
    """Counts of the database's records by group, or the details of one RECORD (id or unique
    prefix): subject fields, geometry, provenance with every parameter, meshes, teeth."""
    db = open_database(db_path)
    if record:
        _print_record(db.record(resolve_record(db, record)))
        return
    frame = db.catalog()
    click.echo(f"database {db.root}: {len(frame)} records")
    for name in GROUP_FIELDS:
        if name in frame:
            counts = frame[name].map(lambda v: "unknown" if v is None or v != v else v).value_counts()
            click.echo(f"  {name}: " + ", ".join(f"{k} {n}" for k, n in sorted(counts.items())))
    if "tooth_types" in frame:
        counts = frame["tooth_types"].explode().dropna().value_counts()
        if len(counts):
            click.echo("  tooth_type: " + ", ".join(f"{k} {n}" for k, n in sorted(counts.items())))
    for column in ("has_volume", "has_labels"):
        if column in frame:
            click.echo(f"  {column}: {int(frame[column].sum())}")
    kinds = sorted(p.name for p in db.results_dir.iterdir() if p.is_dir()) if db.results_dir.exists() else []
    for kind in kinds:
        click.echo(f"  results/{kind}: {len(db.list_results(kind))}")


def _print_record(rec) -> None:
    click.echo(f"record {rec.record_id}")
    click.echo("  subject:")
    for key, value in rec.meta.items():
        click.echo(f"    {key}: {_cell_text(value)}")
    g = rec.geometry
    click.echo("  geometry:")
    click.echo(f"    shape (k, j, i): {g['shape']}")
    click.echo(f"    spacing (mm): {_cell_text(g['spacing'])}")
    click.echo(f"    origin (LPS mm): {_cell_text(g['origin'])}")
    click.echo(f"    direction (columns i, j, k): {_cell_text(g['direction'].T.ravel())}")
    click.echo(f"  volume stored: {'yes' if rec.has_volume else 'no'}; labels: "
               f"{'yes' if rec.segmentation is not None else 'no'}")
    p = rec.provenance
    click.echo("  provenance:")
    for key in ("dentdb_version", "time", "input_hash"):
        click.echo(f"    {key}: {p.get(key)}")
    deid = p.get("deidentification") or {}
    click.echo(f"    de-identification: {deid.get('profile', '')} "
               f"({', '.join(deid.get('options', []))})")
    parameters = dict(p.get("parameters", {}))
    reports = (parameters.get("mesh") or {}).get("reports", {})
    click.echo("    parameters:")
    for stage, value in parameters.items():
        if isinstance(value, dict):
            value = {k: v for k, v in value.items() if k != "reports"}  # shown with the meshes
        click.echo(f"      {stage}: {json.dumps(value, sort_keys=True)}")
    if rec.segmentation is not None:
        s = rec.segmentation
        classes = ", ".join(f"{code}:{mean:.0f}" for code, mean in zip(s["class_codes"], s["means"]))
        click.echo(f"  segmentation: {len(s['means'])} classes (label:mean {classes}), "
                   f"log-likelihood {s['log_likelihood']:.6g}, {s['n_iter']} iterations, "
                   f"converged {s['converged']}")
    names = rec.mesh_names()
    click.echo(f"  meshes: {len(names)}")
    for name in names:
        mesh = rec.mesh(name)
        report = reports.get(name, {})
        extra = (f", watertight {report['watertight']}, {report['volume']:.1f} mm^3"
                 if "watertight" in report and "volume" in report else "")
        click.echo(f"    {name}: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces{extra}")
    click.echo(f"  teeth: {len(rec.teeth)}")
    for tooth in rec.teeth:
        click.echo("    " + json.dumps(tooth, sort_keys=True))
    if rec.landmarks:
        click.echo(f"  landmarks: {', '.join(sorted(rec.landmarks))}")


# ------------------------------------------------------------------------------------------------
# export


def _sitk_image(array, geometry):
    import SimpleITK as sitk

    image = sitk.GetImageFromArray(array)  # array [k, j, i] -> image size (i, j, k)
    image.SetSpacing([float(s) for s in geometry["spacing"]])
    image.SetOrigin([float(o) for o in geometry["origin"]])
    image.SetDirection([float(d) for d in geometry["direction"].ravel()])  # row-major 3x3
    return image


@cli.command()
@DB_OPTION
@click.argument("record")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Output folder (created if missing).")
@click.option("--format", "fmt", type=click.Choice(["nrrd", "nifti"]), default="nrrd",
              show_default=True, help="Image format of volume and labels (3D Slicer opens both).")
@click.option("--meshes", "mesh_format", type=click.Choice(["stl", "ply", "obj"]), default="stl",
              show_default=True, help="Mesh file format (coordinates in LPS mm, as Slicer expects).")
def export(db_path, record, out_dir, fmt, mesh_format):
    """Write a RECORD's volume, labels and tooth instances (when stored) as images with their
    geometry, and its meshes as files under OUT/meshes/."""
    import SimpleITK as sitk

    db = open_database(db_path)
    rec = db.record(resolve_record(db, record))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    suffix = ".nrrd" if fmt == "nrrd" else ".nii.gz"
    written = []
    if rec.has_volume:
        written.append(out / f"volume{suffix}")
        sitk.WriteImage(_sitk_image(rec.volume().array, rec.geometry), str(written[-1]), True)
    for name, array in (("labels", rec.labels()), ("instances", rec.instances())):
        if array is not None:
            written.append(out / f"{name}{suffix}")
            sitk.WriteImage(_sitk_image(array, rec.geometry), str(written[-1]), True)
    for name in rec.mesh_names():
        path = out / "meshes" / f"{name.replace('/', '_')}.{mesh_format}"
        path.parent.mkdir(exist_ok=True)
        rec.mesh(name).export(str(path))
        written.append(path)
    for path in written:
        click.echo(str(path))
    if not written:
        click.echo(f"record {rec.record_id} has no volume, labels or meshes to export", err=True)
        sys.exit(1)


def main():
    """Console-script entry point."""
    cli(prog_name="dentdb")


if __name__ == "__main__":
    main()
