"""The ``dentdb`` command line: ingest scans, query the catalog, inspect, export and share records.

Exit status, the same for every command: 0 when everything worked, 1 when some of the work failed
(e.g. a series was rejected, a release failed verification), 2 on bad arguments or input (unknown
option, malformed filter or manifest, no such database or record, a write asked of a read-only
release), 3 when another process is writing to the database.
"""
from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path

import click
import numpy as np

from . import __version__

__all__ = ["cli", "main", "open_database", "resolve_record", "DB_PATH", "EXIT_OK", "EXIT_FAILED",
           "EXIT_BAD_INPUT", "EXIT_BUSY", "BadInput"]

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_BUSY = 0, 1, 2, 3
EXIT_STATUS_HELP = ("Exit status: 0 ok, 1 some work failed, 2 bad arguments or input, "
                    "3 database busy (another process is writing to it).")

# A database folder or a release file (dentdb share): opened by dentdb.store.open, which says in
# one line what is wrong with anything else.
DB_PATH = click.Path(dir_okay=True, file_okay=True)
DB_OPTION = click.option("--db", "db_path", required=True, type=DB_PATH,
                         help="Database folder, or a release file (read-only).")
KEY_FILE_OPTION = click.option(
    "--key-file", type=click.Path(dir_okay=False, path_type=Path), envvar="DENTDB_KEY_FILE",
    show_envvar=True, default=None,
    help="Key file holding the database's salt when it is kept outside the database folder "
         "(created with the database if missing).")
GROUP_FIELDS = ("specimen_kind", "jaw", "repair", "gender", "race")


class BadInput(click.ClickException):
    """Bad arguments or input: exit status 2."""

    exit_code = EXIT_BAD_INPUT


class WorkFailed(click.ClickException):
    """Some of the asked work failed: exit status 1."""

    exit_code = EXIT_FAILED


class Busy(click.ClickException):
    """Another process holds the database's write lock: exit status 3."""

    exit_code = EXIT_BUSY


def open_database(db_path: str):
    """The database folder or release at ``db_path`` (never created); bad input exits 2."""
    from .store import open as open_db

    try:
        return open_db(db_path, create=False)
    except (FileNotFoundError, ValueError, PermissionError) as exc:
        raise BadInput(str(exc)) from None


def open_writable(db_path, command: str, create: bool = False, key_file=None):
    """The database folder at ``db_path`` for a command that writes to it; a release, or
    anything else that is not a database folder, is refused in one line (exit 2)."""
    from .store import open as open_db

    path = Path(db_path)
    if path.is_file():
        raise BadInput(f"{path}: is a file (a release is read-only); {command} writes to a "
                       "database folder")
    try:
        return open_db(path, create=create, key_file=key_file)
    except (FileNotFoundError, ValueError, PermissionError) as exc:
        raise BadInput(str(exc)) from None


def resolve_record(db, record: str) -> str:
    """A full record id from an id or a unique prefix; no or several matches exit 2."""
    try:
        return db.resolve(record)
    except KeyError as exc:
        raise BadInput(exc.args[0]) from None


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
    "casts": "dentdb.casts_cli:casts",
    "ssfs": "shapemodel.ssfs_cli:ssfs",
}


class _LazyGroup(click.Group):
    """A click group that imports the LAZY_COMMANDS on demand and gives every command the same
    exit status for the same kind of failure (see the module docstring)."""

    def list_commands(self, ctx):
        return sorted(set(super().list_commands(ctx)) | set(LAZY_COMMANDS))

    def get_command(self, ctx, name):
        command = super().get_command(ctx, name)
        if command is None and name in LAZY_COMMANDS:
            import importlib

            module_name, attr = LAZY_COMMANDS[name].split(":")
            command = getattr(importlib.import_module(module_name), attr)
        return command

    def invoke(self, ctx):
        from .errors import DatabaseBusy, ExecutionError, FilterError, ReadOnlyError
        from .keys import KeyFileError

        try:
            return super().invoke(ctx)
        except DatabaseBusy as exc:
            raise Busy(str(exc)) from None
        except (ReadOnlyError, FilterError, KeyFileError, ExecutionError) as exc:
            raise BadInput(str(exc)) from None


@click.group(cls=_LazyGroup, epilog=EXIT_STATUS_HELP,
             context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="dentdb")
def cli():
    """dentdb: CBCT scans of teeth and jaws into a research database, shape priors and FE models.

    Typical use: `dentdb ingest scans/ --db mydb`, then `dentdb query --db mydb 'jaw == "lower"'`.
    Every --db also takes a release written by `dentdb share` (read-only).
    """


# ------------------------------------------------------------------------------------------------
# ingest


@cli.command(epilog=EXIT_STATUS_HELP)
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
              help="Reject series with more voxels than this (default 1024^3), before reading pixels.")
@click.option("--param", "-p", "param_items", multiple=True, metavar="STAGE.NAME=VALUE",
              help="A stage parameter, e.g. segment.beta=0.8 or mesh.target_faces=20000 (stages: "
                   "read, segment, teeth, mesh; VALUE is JSON or text). Repeatable; all parameters "
                   "are saved in each record's provenance.")
@click.option("--wait", "wait_seconds", type=click.FloatRange(min=0), default=2.0, show_default=True,
              help="Seconds to wait for another ingest into the same database before giving up.")
@click.option("--quiet", "-q", is_flag=True, help="No progress bar and no per-series messages.")
@click.option("--json", "as_json", is_flag=True,
              help="Print a machine-readable JSON summary on stdout instead of the summary line.")
@click.option("--update-metadata", is_flag=True,
              help="For series already stored, rewrite their catalogued fields from the manifest "
                   "(nothing is recomputed).")
@click.option("--cluster", default=None, metavar="local:N",
              help="Run on a Dask LocalCluster of N worker processes started for this ingest.")
@click.option("--scheduler", default=None, metavar="ADDRESS|FILE",
              help="Run on a running Dask cluster: scheduler address (tcp://host:8786) or the file "
                   "written by `dask scheduler --scheduler-file`. Workers must see PATHS and, "
                   "unless --no-shared-storage, the database folder at the same paths.")
@click.option("--no-shared-storage", is_flag=True,
              help="With --cluster/--scheduler: workers hand each record back to this process, "
                   "which writes it (for workers that cannot see the database folder).")
@KEY_FILE_OPTION
def ingest(paths, db_path, manifest, jobs, force, no_volume, no_segment, max_voxels, param_items,
           wait_seconds, quiet, as_json, update_metadata, cluster, scheduler, no_shared_storage,
           key_file):
    """Ingest every DICOM series found under PATHS (folders are walked recursively, files are
    recognised by content) as one record each.

    Exit status: 0 when every series was stored whole (or was already stored), 1 when a series
    was rejected or stored with a failed analysis stage, or no DICOM series was found; 2 on bad
    arguments (unreadable manifest, bad manifest row, unknown parameter, a release as --db, a
    wrong key file, an unusable --cluster/--scheduler), 3 when another process is writing to the
    database. Series whose segmentation failed its quality checks are stored and listed
    (`dentdb query 'qc != "pass"'`).
    """
    from .keys import KeyFileError
    from .metadata import ManifestError
    from .pipeline import ingest as run_ingest
    from .store import DatabaseBusy

    params = _stage_params(param_items)
    if max_voxels:
        params.setdefault("read", {})["max_voxels"] = max_voxels
    database = open_writable(db_path, "ingest", create=True, key_file=key_file)
    try:
        database.salt  # a missing or wrong key is bad input, found before any series is read
    except KeyFileError as exc:
        raise BadInput(str(exc)) from None
    try:
        summary = run_ingest(list(paths), database, manifest=manifest, jobs=jobs, force=force,
                             store_volume=not no_volume, segment=not no_segment, params=params,
                             progress=not quiet and not as_json, lock_timeout=wait_seconds,
                             cluster=cluster, scheduler=scheduler,
                             shared_storage=not no_shared_storage,
                             update_metadata=update_metadata)
    except ManifestError as exc:
        click.echo(f"dentdb ingest: {exc}", err=True)
        sys.exit(EXIT_BAD_INPUT)
    except DatabaseBusy as exc:
        click.echo(f"dentdb ingest: {exc}", err=True)
        sys.exit(EXIT_BUSY)
    except (FileNotFoundError, ValueError) as exc:
        click.echo(f"dentdb ingest: {exc}", err=True)
        sys.exit(EXIT_BAD_INPUT)
    if as_json:
        click.echo(json.dumps(summary.to_dict(), indent=2))
    else:
        if not quiet:  # rejections were reported as they happened, above the progress bar
            for series, message in summary.warnings:
                click.echo(f"warning: {series}: {message}", err=True)
        nothing = not (summary.stored or summary.skipped or summary.rejected)
        if nothing:
            click.echo(f"dentdb ingest: no DICOM image series found under {', '.join(paths)}",
                       err=True)
        click.echo(summary.line())
    found = summary.stored or summary.skipped or summary.rejected
    sys.exit(EXIT_OK if summary.ok and found else EXIT_FAILED)


@cli.command("segment", epilog=EXIT_STATUS_HELP)
@DB_OPTION
@click.argument("records", nargs=-1)
@click.option("--failed", "only_failed", is_flag=True,
              help="Every record whose analysis failed or whose quality checks failed "
                   "(qc == \"fail\"), instead of naming RECORDS.")
@click.option("--param", "-p", "param_items", multiple=True, metavar="STAGE.NAME=VALUE",
              help="A segment, teeth or mesh parameter (as for ingest); the stage defaults are "
                   "the base, not the record's earlier parameters. Repeatable.")
@click.option("--wait", "wait_seconds", type=click.FloatRange(min=0), default=2.0, show_default=True,
              help="Seconds to wait for another writer before giving up.")
def segment_command(db_path, records, only_failed, param_items, wait_seconds):
    """Re-run segmentation, tooth separation, meshing and quality checks on stored RECORDS (ids
    or unique prefixes) from their stored volumes; each record is rewritten in one atomic step.

    Exit status: 0 when every record was analysed, 1 when an analysis stage failed again (the
    record keeps its scan and says which stage), 2 on bad arguments (no such record, a record
    stored without its volume, an unknown parameter, a release as --db), 3 when busy.
    """
    from .pipeline import reanalyse_record

    params = _stage_params(param_items)
    database = open_writable(db_path, "segment")
    if only_failed:
        catalog = database.catalog(as_frame=False)
        chosen = ([rid for rid, qc in zip(catalog["record_id"], catalog["qc"]) if qc == "fail"]
                  if "qc" in catalog else [])
    else:
        chosen = [resolve_record(database, r) for r in records]
    if not chosen:
        raise BadInput("name RECORDS to analyse, or --failed" if not only_failed else
                       "no record failed its analysis or quality checks")
    failed = 0
    for record_id in chosen:
        try:
            outcome = reanalyse_record(database, record_id, params, lock_timeout=wait_seconds)
        except (LookupError, ValueError) as exc:
            raise BadInput(str(exc)) from None
        if outcome.status == "incomplete":
            failed += 1
            click.echo(f"{record_id}: {outcome.failure}", err=True)
        else:
            reasons = database.record(record_id).meta.get("qc_reasons") or []
            click.echo(f"{record_id}: qc {outcome.qc}" + (f" ({reasons[0]}" + (
                f"; +{len(reasons) - 1} more)" if len(reasons) > 1 else ")") if reasons else ""))
    if failed:
        raise WorkFailed(f"{failed} of {len(chosen)} records failed an analysis stage again")


def _stage_params(items) -> dict:
    """``("segment.beta=0.8", ...)`` -> ``{"segment": {"beta": 0.8}}``; a bad item is a usage error."""
    from .params import STAGES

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


@cli.command(epilog=EXIT_STATUS_HELP)
@DB_OPTION
@click.argument("filter_text", required=False, default="", metavar="[FILTER]")
@click.option("--format", "fmt", type=click.Choice(["table", "csv", "json"]), default="table",
              show_default=True, help="Output format.")
@click.option("--columns", "-c", default=None,
              help="Comma-separated columns to show (default: all catalogued fields).")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the result to this file (atomically) instead of standard output.")
def query(db_path, filter_text, fmt, columns, out):
    """List the records matching FILTER, e.g.

    \b
      dentdb query --db DB 'gender == "F" and 18 <= age <= 30 and tooth_type == "mandibular_molar"'

    Fields are those of the catalog (schemas/subject.json plus has_volume, has_labels, n_meshes);
    operators ==, !=, <, <=, >, >=, in, and, or, not and parentheses. No code is ever run.
    """
    from . import atomic
    from .query import FilterError

    db = open_database(db_path)
    try:
        table = db.query(filter_text, as_frame=False)  # numpy columns: no pandas import
    except FilterError as exc:
        raise BadInput(f"FILTER: {exc}") from None
    if columns:
        wanted = [c.strip() for c in columns.split(",") if c.strip()]
        unknown = [c for c in wanted if c not in table]
        if unknown:
            raise BadInput(f"--columns: unknown column(s) {', '.join(unknown)}; "
                           f"known: {', '.join(table.columns)}")
        table = table.select(wanted)
    if fmt == "json":
        from .params import json_default

        rows = [{k: list(v) if isinstance(v, tuple) else v for k, v in row.items()}
                for row in table.rows()]
        text = json.dumps(rows, indent=2, default=json_default) + "\n"
    elif fmt == "csv":
        text = _csv_text(table) if table.columns else ""
    else:
        text = ("no matching records" if table.n_rows == 0 else _aligned_text(table)) + "\n"
    if out is None:
        click.echo(text, nl=False)
    else:
        atomic.write_text(out, text)
        click.echo(f"{out}: {table.n_rows} record(s)", err=True)


def _text_columns(table) -> list[list[str]]:
    """Each column of a catalogue table as its header followed by its cells as text."""
    return [[name] + [_cell_text(v) for v in table[name].tolist()] for name in table.columns]


def _csv_text(table) -> str:
    import csv
    import io

    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerows(zip(*_text_columns(table)))
    return buffer.getvalue()


def _aligned_text(table) -> str:
    """The table as aligned columns: numbers right-aligned, text left-aligned."""
    texts = _text_columns(table)
    widths = [max(map(len, column)) for column in texts]
    numeric = [table[name].dtype.kind in "biuf" for name in table.columns]
    lines = ["  ".join(cell.rjust(w) if right else cell.ljust(w)
                       for cell, w, right in zip(row, widths, numeric)).rstrip()
             for row in zip(*texts)]
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------
# info


@cli.command(epilog=EXIT_STATUS_HELP)
@DB_OPTION
@click.argument("record", required=False)
def info(db_path, record):
    """Counts of the database's records by group, and of its teeth by type, or the details of one
    RECORD (id or unique prefix): subject fields, geometry, provenance with every parameter,
    meshes, teeth. A release also shows its id, version and contents."""
    db = open_database(db_path)
    if record:
        _print_record(db.record(resolve_record(db, record)))
        return
    from .query import is_missing

    table = db.catalog(as_frame=False)  # numpy columns: no pandas import
    if db.read_only:
        m = db.manifest
        contents = ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in sorted(m["contents"].items()))
        click.echo(f"release {db.root}: {table.n_rows} records (read-only; release "
                   f"{m['release_id']}, dentdb {m['dentdb_version']}, created {m['created']}, "
                   f"filter {m['filter']!r}, {contents})")
    else:
        click.echo(f"database {db.root}: {table.n_rows} records")
    click.echo("  records by:")
    for name in GROUP_FIELDS:
        if name in table:
            counts = Counter("unknown" if is_missing(v) else v for v in table[name].tolist())
            click.echo(f"    {name}: " + ", ".join(f"{k} {n}" for k, n in sorted(counts.items())))
    for column in ("has_volume", "has_labels"):
        if column in table:
            click.echo(f"    {column}: {int(np.sum(table[column]))}")
    if "tooth_types" in table:
        # A record holds several teeth: these count teeth (one per listed type), not records.
        listed = [list(v) if isinstance(v, (list, tuple)) else [] for v in table["tooth_types"]]
        counts = Counter(t for types in listed for t in types)
        n_with = sum(1 for types in listed if types)
        click.echo(f"  teeth by type ({sum(counts.values())} teeth in {n_with} records): "
                   + (", ".join(f"{k} {n}" for k, n in sorted(counts.items())) or "none"))
    for kind in db.results.kinds():
        click.echo(f"  results/{kind}: {len(db.list_results(kind))}"
                   + (f" (in {db.results.folder})" if db.read_only else ""))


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
    if p.get("failed_stage"):
        click.echo(f"    failed stage: {p['failed_stage']['stage']}: {p['failed_stage']['reason']} "
                   "(dentdb segment re-runs it)")
    costs = p.get("costs") or {}
    if costs:
        click.echo("    costs (wall s / CPU s / peak memory MB): " + "; ".join(
            f"{stage} {c['wall_s']:.1f} / {c['cpu_s']:.1f} / {c['peak_memory_mb']:.0f}"
            for stage, c in costs.items()))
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


def _write_image(image, final: Path) -> Path:
    """Write a SimpleITK image atomically (ITK picks the format and compression from the file
    name, so it writes a same-named file in a scratch folder that is then moved into place)."""
    import tempfile

    import SimpleITK as sitk

    from . import atomic

    with tempfile.TemporaryDirectory(prefix="dentdb-export-") as scratch:
        staged = Path(scratch) / final.name
        sitk.WriteImage(image, str(staged), True)
        atomic.write_bytes(final, staged.read_bytes())
    return final


@cli.command(epilog=EXIT_STATUS_HELP)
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
    geometry, and its meshes as files under OUT/meshes/.

    Beside each label map goes a 3D Slicer colour table (labels.ctbl: tissue names and the
    colours of `dentdb render`; instances.ctbl: one entry per tooth): load it in Slicer's Data
    module and choose it as the label map's colour node, so segments show names, not numbers.
    """
    from . import atomic
    from .render import instance_colour_entries, label_colour_entries, slicer_colour_table

    db = open_database(db_path)
    rec = db.record(resolve_record(db, record))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    suffix = ".nrrd" if fmt == "nrrd" else ".nii.gz"
    written = []
    if rec.has_volume:
        written.append(_write_image(_sitk_image(rec.volume().array, rec.geometry),
                                    out / f"volume{suffix}"))
    for name, array, entries in (("labels", rec.labels(), label_colour_entries),
                                 ("instances", rec.instances(), lambda: instance_colour_entries(rec.teeth))):
        if array is not None:
            written.append(_write_image(_sitk_image(array, rec.geometry), out / f"{name}{suffix}"))
            written.append(atomic.write_text(out / f"{name}.ctbl",
                                             slicer_colour_table(entries(), name)))
    for name in rec.mesh_names():
        path = out / "meshes" / f"{name.replace('/', '_')}.{mesh_format}"
        written.append(atomic.write_bytes(path, rec.mesh(name).export(file_type=mesh_format)))
    for path in written:
        click.echo(str(path))
    if not written:
        raise WorkFailed(f"record {rec.record_id} has no volume, labels or meshes to export")


# ------------------------------------------------------------------------------------------------
# sharing and key custody


@cli.command(epilog=EXIT_STATUS_HELP)
@DB_OPTION
@click.argument("filter_text", required=False, default="", metavar="[FILTER]")
@click.option("--out", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Release file to write (one zip file; refused if it exists, unless --force).")
@click.option("--no-volumes", is_flag=True, help="Leave the gray-value volumes out.")
@click.option("--no-meshes", is_flag=True, help="Leave the meshes out.")
@click.option("--force", is_flag=True, help="Replace an existing release file.")
def share(db_path, filter_text, out, no_volumes, no_meshes, force):
    """Write the records matching FILTER (all when omitted) as one release file for
    collaborators: the record files, their catalogue rows and provenance, a manifest with the
    SHA-256 of every member, the dentdb version and a release id.

    A release never holds the database's salt: its pseudonyms cannot be recomputed, nor tested
    against guessed patient identifiers, by whoever receives it. Every --db reads a release
    (read-only); `dentdb verify RELEASE` checks it.
    """
    from .share import write_release

    db = open_database(db_path)
    try:
        summary = write_release(db, out, filter_text, volumes=not no_volumes, meshes=not no_meshes,
                                overwrite=force)
    except (FileExistsError, ValueError) as exc:  # FilterError is a ValueError
        raise BadInput(str(exc)) from None
    except RuntimeError as exc:  # a record replaced by a concurrent ingest --force
        raise WorkFailed(str(exc)) from None
    click.echo(f"wrote {summary.path}: release {summary.release_id}, {summary.n_records} records, "
               f"{summary.bytes / 1e6:.3g} MB (no salt: pseudonyms cannot be recomputed from it)")


@cli.command(epilog=EXIT_STATUS_HELP)
@click.argument("release", type=click.Path(exists=True, dir_okay=False))
def verify(release):
    """Check a RELEASE against its manifest: every member's SHA-256 and size, nothing added or
    missing, the release id. Exit status 1 when anything differs (each difference one line)."""
    from .share import verify_release

    try:
        report = verify_release(release)
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    for problem in report.problems:
        click.echo(problem, err=True)
    if not report.ok:
        raise WorkFailed(f"{release}: verification failed ({len(report.problems)} problem(s))")
    click.echo(f"{release}: ok, release {report.release_id}, {report.n_records} records, "
               f"{report.n_files} files match their checksums")


KEY_WARNING = ("warning: whoever holds the key can recompute the pseudonym of any guessed patient "
               "identifier and so re-identify the subjects of every copy of the data: keep {where} "
               "apart from the data you share, never send it with a database or release.")


@cli.group(epilog=EXIT_STATUS_HELP)
def key():
    """Move a database's key (the salt of its pseudonyms and record ids) deliberately.

    The key is only needed to ingest. Keep it outside the database folder with `key export`
    (later ingests then need --key-file or DENTDB_KEY_FILE); bring it back with `key import`.
    """


@key.command("export", epilog=EXIT_STATUS_HELP)
@click.option("--db", "db_path", required=True, type=DB_PATH, help="Database folder.")
@click.option("--out", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="New key file (readable by its owner only; never written over).")
@click.option("--keep", is_flag=True, help="Copy the key: leave it in the database folder too.")
def key_export(db_path, out, keep):
    """Write the database's key to a new key file and, unless --keep, remove it from the folder."""
    db = open_writable(db_path, "key export")
    try:
        db.export_key(out, keep=keep)
    except (FileExistsError, ValueError) as exc:
        raise BadInput(str(exc)) from None
    click.echo(KEY_WARNING.format(where=out), err=True)
    click.echo(f"{out}: the key of {db.root}" + ("" if keep else
               "; it is no longer in the folder: ingest with --key-file or DENTDB_KEY_FILE"))


@key.command("import", epilog=EXIT_STATUS_HELP)
@click.option("--db", "db_path", required=True, type=DB_PATH, help="Database folder.")
@click.argument("key_file", type=click.Path(exists=True, dir_okay=False, path_type=Path))
def key_import(db_path, key_file):
    """Bring KEY_FILE (the database's key) into the database folder as its salt."""
    db = open_writable(db_path, "key import")
    try:
        path = db.import_key(key_file)
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    click.echo(KEY_WARNING.format(where=f"{db.root} (which now holds it)"), err=True)
    click.echo(f"{path}: the key is in the database folder; {key_file} was left where it is")


def main():
    """Console-script entry point."""
    cli(prog_name="dentdb")


if __name__ == "__main__":
    main()
