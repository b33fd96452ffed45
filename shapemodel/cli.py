"""``dentdb align``, ``dentdb correspond``, ``dentdb heightmaps``: groups of teeth.

A group is every tooth of one type in the records that match ``--group`` (the ``dentdb query``
filter language): the type is ``--tooth-type``, else the one type the filter names
(``tooth_type == "X"``), else the one type the matching records hold. Each member is named
``record/tooth`` (e.g. ``f893ab12.../2``: tooth 2 of that record, ``Record.teeth`` index) and
brings its mesh ``tooth/<k>/<--surface>``. Results are stored with every parameter via
``db.put_result``; every result has ``members`` (M,) ``record/tooth``, ``record_ids`` (M,) and
``teeth`` (M,) tooth indices, attrs ``tooth_type``, ``surface`` and ``left_out`` (members that
could not be used, with the reason):

- ``alignment/NAME``: ``transforms`` (M, 4, 4) record LPS -> aligned frame,
  ``reference_vertices``/``reference_faces``, residuals ``fitness``, ``inlier_rmse_mm``,
  ``mean_mm``, ``rms_mm``, ``hausdorff_mm`` (M,), and ``turned`` (M,): members whose quarter
  turn about the long axis the group's mean shape changed from their fit to the reference.
- ``correspondence/NAME``: ``points`` (M, N, 3) in the aligned frame, ``faces`` (F, 3),
  ``landmark_names`` (L,), ``landmarks`` (M, L, 3) aligned-frame landmarks used,
  ``projection_mean_mm``, ``projection_max_mm``.
- ``heightmaps/NAME``: ``heights`` (M, rows, cols) mm (NaN off the mask), ``masks``,
  ``pixel_size``, ``origin``, ``axis``, ``frame`` (one grid for the whole group).

The aligned frame (``--frame principal``, default) has its origin at the reference's centroid, z
along the reference's long principal axis pointing away from its thin end (for teeth: occlusal,
away from the roots) and x along the second principal axis; ``--frame reference`` keeps the
reference member's LPS coordinates. ``correspond`` and ``heightmaps`` use the stored alignment
``--alignment NAME`` or, without it, align the group first and store that alignment as NAME.

Exit status: 0 when every member was used; 1 when some work failed (a member left out, with a
line saying why, the rest stored; or the group's correspondence could not be made); 2 on bad
arguments or input (a malformed filter, no tooth of the type, fewer than 2 members, an unknown
alignment). Progress bars (stderr, per member) appear once a step has run a few seconds.
"""
from __future__ import annotations

import sys
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import click
import numpy as np

from dentdb.cli import DB_PATH, BadInput

from .align import (
    VARIANCE_TIE,
    GroupAlignment,
    align_group,
    apply_transform,
    moment_frame,
    transform_mesh,
)
from .landmarks import MissingLandmarksWarning, detect_landmarks, expected_landmarks

__all__ = ["align_command", "correspond_command", "heightmaps_command", "COMMANDS", "Member",
           "select_group", "principal_frame"]

SURFACES = ("outer", "enamel", "dentine", "pulp")
#: Mean surface distance (mm) to the reference above which an aligned member is reported: teeth
#: of one type lie 0.1-0.7 mm apart (phantom populations), another tooth several mm.
FAR_FROM_REFERENCE_MM = 1.5
#: Seconds a step runs before its progress bar appears (quick runs print nothing).
PROGRESS_DELAY_S = 2.0


class InputError(click.ClickException):
    """Bad arguments or input: exit status 2 (1 is for work that failed)."""

    exit_code = 2


def _tooth_types() -> tuple[str, ...]:
    from dentdb.query import schema_fields

    return schema_fields()["tooth_types"].vocabulary


@dataclass(frozen=True)
class Member:
    """One tooth of a group: tooth `tooth` (``Record.teeth`` index) of `record`."""

    record: object
    tooth: int

    @property
    def name(self) -> str:
        return f"{self.record.record_id}/{self.tooth}"


def _open(db_path: str):
    from dentdb.store import open as open_db

    try:
        return open_db(db_path, create=False)
    except (FileNotFoundError, ValueError) as exc:
        raise InputError(str(exc)) from None


def _named_tooth_types(node: tuple, negated: bool = False) -> list[str]:
    """Tooth types a compiled filter asks for (``tooth_type == "X"``, ``tooth_type in [...]``),
    outside any negation."""
    kind = node[0]
    if kind in ("and", "or"):
        return [t for child in node[1] for t in _named_tooth_types(child, negated)]
    if kind == "not":
        return _named_tooth_types(node[1], not negated)
    if negated or kind not in ("cmp", "in") or node[1].name != "tooth_types":
        return []
    if kind == "cmp":
        return [node[3]] if node[2] == "==" else []
    return [] if node[3] else list(node[2])


def _list(names, limit: int = 5) -> str:
    names = list(names)
    return ", ".join(names[:limit]) + (f" and {len(names) - limit} more" if len(names) > limit else "")


def select_group(db, group: str, tooth_type: str | None, surface: str = "outer"):
    """The members of a group and their meshes.

    Parameters
    ----------
    db : dentdb.store.Database
    group : str
        Filter selecting records (``dentdb query`` language).
    tooth_type : str or None
        The type of the group's teeth; None: the one type the filter names, else the one type
        the matching records hold.
    surface : str
        Mesh of each tooth: ``tooth/<k>/<surface>``.

    Returns
    -------
    (tooth_type, members, meshes, left_out)
        ``left_out`` lists ``(member name, reason)`` of teeth of the type that have no such mesh.

    Raises
    ------
    InputError
        A malformed filter, no record or no tooth of the type, an ambiguous type, fewer than 2
        members.
    """
    from dentdb.query import FilterError, compile_filter, schema_fields
    from dentdb.store import CATALOG_EXTRA_FIELDS

    try:
        compiled = compile_filter(group, schema_fields(extra=CATALOG_EXTRA_FIELDS))
        rows = db.query(group)
    except FilterError as exc:
        raise InputError(f"--group {group!r}: {exc}") from None
    if rows.empty:
        raise InputError(f"--group {group!r}: no record matches")
    records = [db.record(record_id) for record_id in rows["record_id"]]
    if tooth_type is None:
        named = sorted(set(_named_tooth_types(compiled.tree)))
        if len(named) > 1:
            raise InputError(f"--group {group!r} names tooth types {_list(named)}; a group is "
                             f"one tooth type: give --tooth-type")
        if named:
            tooth_type = named[0]
        else:
            held = sorted({t["tooth_type"] for r in records for t in r.teeth if t.get("tooth_type")})
            if len(held) != 1:
                found = f"teeth of types {_list(held)}" if held else "no typed teeth"
                raise InputError(f"--group {group!r}: the {len(records)} matching record(s) hold "
                                 f"{found}; give --tooth-type")
            tooth_type = held[0]
    members, meshes, left_out = [], [], []
    for record in records:
        untyped = [t["index"] for t in record.teeth if not t.get("tooth_type")]
        if untyped:
            click.echo(f"warning: record {record.record_id}: tooth {_list(map(str, untyped))} has "
                       f"no type (the teeth found differ from the manifest's tooth_types); "
                       f"not in the group", err=True)
        for tooth in record.teeth:
            if tooth.get("tooth_type") != tooth_type:
                continue
            member = Member(record, int(tooth["index"]))
            mesh_name = f"tooth/{member.tooth}/{surface}"
            if mesh_name not in record.mesh_names():
                left_out.append((member.name, f"no mesh {mesh_name}"))
                continue
            members.append(member)
            meshes.append(record.mesh(mesh_name))
    for name, reason in left_out:
        click.echo(f"warning: {name}: {reason}; left out", err=True)
    if not members and not left_out:
        held = sorted({t["tooth_type"] or "untyped" for r in records for t in r.teeth})
        raise InputError(f"--group {group!r}: {len(records)} record(s) match but none has a "
                         f"{tooth_type} (their teeth: {_list(held) or 'none'})")
    if len(members) < 2:
        raise InputError(f"--group {group!r}: {len(members)} {tooth_type} tooth/teeth with mesh "
                         f"{surface!r}; a group needs at least 2")
    return tooth_type, members, meshes, left_out


@contextmanager
def _progress(quiet: bool):
    """A ``progress(stage, done, total)`` callable drawing one tqdm bar per stage on stderr."""
    from tqdm import tqdm

    bars = {}

    def update(stage, done, total):
        if stage not in bars:
            for bar in bars.values():
                bar.close()
            bars[stage] = tqdm(total=total, desc=stage, unit="tooth", file=sys.stderr,
                               delay=PROGRESS_DELAY_S, disable=quiet, leave=False)
        bars[stage].update(done - bars[stage].n)

    try:
        yield update
    finally:
        for bar in bars.values():
            bar.close()


def principal_frame(mesh) -> np.ndarray:
    """4x4 map from a mesh's coordinates to its principal frame (see the module docstring)."""
    frame = moment_frame(mesh)
    # Principal axes point towards positive skewness; a tooth's long tail is its roots, so the
    # occlusal direction is minus the long axis: the first axis, or the second when their
    # variances are within VARIANCE_TIE and the second is the more skewed (a deciduous molar's
    # splayed roots make its mesiodistal extent rival its height; its roots still skew it most)
    long = 0
    if frame.variances[1] * VARIANCE_TIE >= frame.variances[0] and abs(frame.skewness[1]) > abs(frame.skewness[0]):
        long = 1
    z, x = -frame.axes[:, long], frame.axes[:, 1 - long]
    rotation = np.column_stack([x, np.cross(z, x), z])
    to_frame = np.eye(4)
    to_frame[:3, :3] = rotation.T
    to_frame[:3, 3] = -rotation.T @ frame.centroid
    return to_frame


def _member_arrays(members) -> dict:
    return {"members": np.array([m.name for m in members]),
            "record_ids": np.array([m.record.record_id for m in members]),
            "teeth": np.array([m.tooth for m in members], dtype=np.int64)}


def _group_attrs(group, tooth_type, surface, left_out) -> dict:
    return {"group": group, "tooth_type": tooth_type, "surface": surface,
            "left_out": [list(item) for item in left_out]}


def _align(db, members, meshes, name, attrs, progress, reference, init, method, scaling, n_points,
           frame) -> tuple[np.ndarray, object]:
    group_alignment: GroupAlignment = align_group(meshes, reference=reference, init=init,
                                                  method=method, scaling=scaling,
                                                  n_points=n_points, progress=progress,
                                                  execution=_execution())
    to_frame = principal_frame(group_alignment.reference) if frame == "principal" else np.eye(4)
    transforms = np.einsum("ij,njk->nik", to_frame, group_alignment.transforms)
    reference_mesh = transform_mesh(group_alignment.reference, to_frame)
    arrays = {"transforms": transforms, "reference_vertices": np.asarray(reference_mesh.vertices),
              "reference_faces": np.asarray(reference_mesh.faces), **_member_arrays(members)}
    arrays.update(group_alignment.residuals)
    attrs = {**attrs, "frame": frame, "mean_iterations": group_alignment.iterations,
             "params": group_alignment.params,
             "init_candidates": [r.init_candidate for r in group_alignment.registrations],
             "icp_iterations": [r.iterations for r in group_alignment.registrations]}
    db.put_result("alignment", name, arrays, attrs)
    far = [(m.name, d) for m, d in zip(members, group_alignment.residuals["mean_mm"])
           if d > FAR_FROM_REFERENCE_MM]
    if far:
        click.echo(f"warning: {len(far)} of {len(members)} members lie more than "
                   f"{FAR_FROM_REFERENCE_MM} mm (mean surface distance) from the reference "
                   f"{members[0].name if reference == 'first' else '(the group mean)'}: "
                   f"{_list(f'{n} {d:.2f} mm' for n, d in far)}; a tooth split or typed wrongly "
                   f"at ingest looks like this (dentdb render RECORD)", err=True)
    return transforms, reference_mesh


def _stored_alignment(db, alignment, tooth_type, surface, members):
    """(transforms of `members`, reference mesh) from the stored alignment/`alignment`."""
    import trimesh

    try:
        arrays, attrs = db.get_result("alignment", alignment)
    except (KeyError, ValueError) as exc:
        raise InputError(f"--alignment: {exc}") from None
    if "members" not in arrays:
        raise InputError(f"--alignment {alignment!r} was made before groups of teeth (it names "
                         f"records, not record/tooth members); re-run dentdb align")
    stored = (attrs.get("tooth_type"), attrs.get("surface"))
    if stored != (tooth_type, surface):
        raise InputError(f"--alignment {alignment!r} aligned {stored[0]} {stored[1]} surfaces, "
                         f"not {tooth_type} {surface}")
    index = {str(m): k for k, m in enumerate(arrays["members"])}
    absent = [m.name for m in members if m.name not in index]
    if absent:
        raise InputError(f"--alignment {alignment!r} lacks {_list(absent)}; re-run dentdb align")
    reference = trimesh.Trimesh(arrays["reference_vertices"], arrays["reference_faces"],
                                process=False)
    return arrays["transforms"][[index[m.name] for m in members]], reference


def _aligned_group(db, group, tooth_type, surface, alignment, name, align_options, progress):
    """The group aligned: from a stored alignment or a new one stored as `name`."""
    tooth_type, members, meshes, left_out = select_group(db, group, tooth_type, surface)
    if alignment is None:
        transforms, reference = _align(db, members, meshes, name,
                                       _group_attrs(group, tooth_type, surface, left_out),
                                       progress, **align_options)
        source = name
    else:
        transforms, reference = _stored_alignment(db, alignment, tooth_type, surface, members)
        source = alignment
    aligned = [transform_mesh(m, t) for m, t in zip(meshes, transforms)]
    return tooth_type, members, aligned, transforms, reference, source, left_out


def _detect(mesh, tooth_type, cervical_height) -> dict:
    """`detect_landmarks` without its missing-landmark warning (reported after `match_names`,
    under the names the group uses)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MissingLandmarksWarning)
        return detect_landmarks(mesh, tooth_type, cervical_height=cervical_height)


def _report_missing(who: str, tooth_type: str, marks: dict) -> None:
    expected = expected_landmarks(tooth_type)
    missing = [n for n in expected if n not in marks]
    if missing:
        click.echo(f"warning: {who}: {len(expected) - len(missing)} of {len(expected)} "
                   f"{tooth_type} landmarks found; missing {', '.join(missing)}", err=True)


def _tooth_landmarks(points: dict, member: Member) -> dict:
    """The landmarks of `member` among a record's: ``<k>/name`` for tooth k, or plain names
    when the record has one tooth."""
    prefix = f"{member.tooth}/"
    own = {n[len(prefix):]: x for n, x in points.items() if n.startswith(prefix)}
    if own or len(member.record.teeth) > 1:
        return own
    return {n: x for n, x in points.items() if "/" not in n}


def _read_landmarks(source: str, member: Member) -> tuple[dict, str | None]:
    """LPS landmarks of `member` from its record or a folder, or ({}, why not)."""
    from .landmarks import read_landmarks

    record = member.record
    if source == "record":
        points, where = record.landmarks, "stored with its record"
    else:
        files = [Path(source) / f"{record.record_id}{suffix}" for suffix in (".mrk.json", ".fcsv")]
        found = [f for f in files if f.exists()]
        if not found:
            return {}, f"no {files[0].name} or {files[1].name} in {source}"
        try:
            points, where = read_landmarks(found[0]), str(found[0])
        except ValueError as exc:
            return {}, str(exc)
    own = _tooth_landmarks(points, member)
    if not own:
        plain = " or plain names" if len(member.record.teeth) == 1 else ""
        return {}, f"no landmarks {where} (tooth {member.tooth}: '{member.tooth}/NAME'{plain})"
    return own, None


def _group_landmarks(source, tooth_type, members, aligned, transforms, reference,
                     cervical_height, progress):
    """(reference landmarks, per-member landmarks or None, [(member index, why not)]) in the
    aligned frame.

    Auto landmarks are detected on the reference and on each member, and each member's cusps and
    apices take the names of the reference's nearest (`match_names`), so names agree across the
    group whatever the frame's mesial axis. Given landmarks (record, folder): the reference gets
    the group's mean of each, moved onto its surface.
    """
    from .distances import MeshQuery
    from .landmarks import match_names

    if source == "auto":
        reference_marks = _detect(reference, tooth_type, cervical_height)
        _report_missing("the group's reference", tooth_type, reference_marks)
    result, unusable = [], []
    for k, (member, mesh, transform) in enumerate(zip(members, aligned, transforms)):
        if source == "auto":
            marks = match_names(reference_marks, _detect(mesh, tooth_type, cervical_height),
                                tooth_type)
            _report_missing(member.name, tooth_type, marks)
            result.append(marks)
        else:
            lps, why = _read_landmarks(source, member)
            if why:
                unusable.append((k, why))
                result.append(None)
            else:
                names = list(lps)
                result.append(dict(zip(names, apply_transform(transform,
                                                               np.array([lps[n] for n in names])))))
        progress("landmarks", k + 1, len(members))
    if source != "auto":
        used = [lm for lm in result if lm is not None]
        if len(used) < 2:
            for k, why in unusable:
                click.echo(f"warning: {members[k].name}: {why}", err=True)
            raise InputError(f"--landmarks {source}: {len(used)} member(s) with landmarks; a "
                             f"group needs at least 2")
        names = sorted({n for lm in used for n in lm})
        mean_points = [np.mean([lm[n] for lm in used if n in lm], axis=0) for n in names]
        on_reference, _ = MeshQuery(reference).closest_points(np.array(mean_points))
        reference_marks = dict(zip(names, on_reference))
    return reference_marks, result, unusable


def _report_shared(reference_marks, landmarks, members, tooth_type, source) -> list[str]:
    """Names every member and the reference have; a line says which were left out and where."""
    from .landmarks import shared_names

    names = shared_names(reference_marks, *landmarks)
    wanted = expected_landmarks(tooth_type) if source == "auto" else list(reference_marks)
    dropped = [n for n in wanted if n not in names]
    if dropped:
        lacking = []
        for n in dropped:
            where = [m.name for m, lm in zip(members, landmarks) if n not in lm]
            if n not in reference_marks:
                where.insert(0, "the reference")
            lacking.append(f"{n} (missing on {_list(where, 3)})")
        click.echo(f"warning: correspondence uses {len(names)} of the {len(wanted)} "
                   f"{'landmarks of a ' + tooth_type if source == 'auto' else 'landmarks given'}, "
                   f"those every member has; left out: {'; '.join(lacking)}", err=True)
    return names


ALIGN_OPTIONS = [
    click.option("--reference", type=click.Choice(["first", "mean"]), default="first",
                 show_default=True, help="Align to the first member or to the re-estimated mean."),
    click.option("--init", type=click.Choice(["moments", "identity"]), default="moments",
                 show_default=True, help="ICP start: matched principal axes, or the stored poses."),
    click.option("--method", type=click.Choice(["point_to_plane", "point_to_point"]),
                 default="point_to_plane", show_default=True),
    click.option("--scaling", is_flag=True, help="Similarity alignment (uniform scale) instead of rigid."),
    click.option("--n-points", type=click.IntRange(min=100), default=3000, show_default=True,
                 help="Surface samples per mesh for ICP."),
    click.option("--frame", type=click.Choice(["principal", "reference"]), default="principal",
                 show_default=True,
                 help="Coordinates of the aligned group: 'principal' has its origin at the "
                      "reference's centroid and z along its long axis, occlusal; 'reference' "
                      "keeps the reference member's LPS coordinates."),
]


def _remember_execution(ctx, param, value):
    # where the per-member tasks run: kept on the context for _execution(), not a command argument
    if value is not None:
        ctx.meta.setdefault("dentdb.execution", {})[param.name] = value
    return value


def _execution():
    """The Execution the group command's --jobs / --cluster / --scheduler ask for."""
    from dentdb.execution import Execution, ExecutionError

    try:
        return Execution(**click.get_current_context().meta.get("dentdb.execution", {}))
    except ExecutionError as exc:
        raise BadInput(str(exc)) from None


def _group_options():
    return [
        click.option("--db", "db_path", required=True, type=DB_PATH,
                     help="Database folder, or a release file (read-only)."),
        click.option("--group", required=True,
                     help='Records whose teeth make the group (dentdb query filter), e.g. '
                          '\'tooth_type == "mandibular_molar" and repair == "pre"\'.'),
        click.option("--tooth-type", type=click.Choice(_tooth_types()), default=None,
                     help="Type of the group's teeth (default: the one tooth_type the --group "
                          "filter names, else the one type its records hold)."),
        click.option("--surface", type=click.Choice(SURFACES), default="outer", show_default=True,
                     help="Mesh of each tooth: tooth/<k>/<surface>."),
        click.option("--name", required=True, help="Name of the stored result."),
        click.option("--quiet", "-q", is_flag=True, help="No progress bars."),
        click.option("--jobs", "-j", type=click.IntRange(min=1), default=None, expose_value=False,
                     callback=_remember_execution,
                     help="Members processed in parallel local worker processes."),
        click.option("--cluster", default=None, metavar="local:N", expose_value=False,
                     callback=_remember_execution,
                     help="Members processed on a Dask LocalCluster of N worker processes."),
        click.option("--scheduler", default=None, metavar="ADDRESS|FILE", expose_value=False,
                     callback=_remember_execution,
                     help="Members processed on a running Dask cluster (address or scheduler file)."),
    ]


def _options(options):
    def decorate(function):
        for option in reversed(options):
            function = option(function)
        return function
    return decorate


EXIT_STATUS_HELP = ("The group is every tooth of one type in the records --group selects, each "
                    "member named record/tooth (tooth index of `dentdb info RECORD`). Exit status: "
                    "0 all members used, 1 some work failed (a member left out, the rest stored), "
                    "2 bad arguments or input.")


def _finish(left_out) -> None:
    """Exit 1 when members were left out (each was reported when it was)."""
    if left_out:
        click.echo(f"{len(left_out)} member(s) left out: {_list(n for n, _ in left_out)}", err=True)
        sys.exit(1)


@click.command("align", epilog=EXIT_STATUS_HELP)
@_options(_group_options() + ALIGN_OPTIONS)
def align_command(db_path, group, tooth_type, surface, name, quiet, **align_options):
    """Rigidly align a group of teeth (moment-started ICP); stores alignment/NAME."""
    db = _open(db_path)
    tooth_type, members, meshes, left_out = select_group(db, group, tooth_type, surface)
    with _progress(quiet) as progress:
        _align(db, members, meshes, name, _group_attrs(group, tooth_type, surface, left_out),
               progress, **align_options)
    arrays, _ = db.get_result("alignment", name)
    click.echo(f"aligned {len(members)} {tooth_type} teeth: mean surface distance to the reference "
               f"{np.mean(arrays['mean_mm']):.3f} mm (max Hausdorff "
               f"{np.max(arrays['hausdorff_mm']):.3f} mm) -> alignment/{name}")
    _finish(left_out)


@click.command("correspond", epilog=EXIT_STATUS_HELP)
@_options(_group_options() + [
    click.option("--alignment", default=None, help="Stored alignment to use (default: align now)."),
    click.option("--landmarks", "landmark_source", default="auto", show_default=True,
                 help="'auto' (detected on the aligned meshes), 'record' (stored with each record) "
                      "or a folder of <record_id>.mrk.json / .fcsv files. Given landmarks of "
                      "tooth k are named 'k/NAME' (plain names in a one-tooth record)."),
    click.option("--cervical-height", type=float, default=0.0, show_default=True,
                 help="Auto landmarks: height (mm, along z of the aligned frame) of the cervical "
                      "points; 0 is the frame origin (the reference centroid in the principal frame)."),
    click.option("--n-refine", type=click.IntRange(min=0), default=2, show_default=True),
    click.option("--smoothing", type=click.FloatRange(min=0), default=0.0, show_default=True,
                 help="Landmark spline smoothing (0 = landmarks exact)."),
] + ALIGN_OPTIONS)
def correspond_command(db_path, group, tooth_type, surface, name, quiet, alignment,
                       landmark_source, cervical_height, n_refine, smoothing, **align_options):
    """Dense correspondence of a group of teeth (landmark TPS + projection); stores
    correspondence/NAME.

    Every member is warped with the landmarks all members share; when that is fewer than the
    tooth type has, a warning names the ones left out and the members that lack them.
    """
    from .correspond import correspond_group

    if landmark_source not in ("auto", "record") and not Path(landmark_source).is_dir():
        raise InputError(f"--landmarks {landmark_source!r}: not 'auto', 'record' or a folder")
    db = _open(db_path)
    with _progress(quiet) as progress:
        tooth_type, members, aligned, transforms, reference, source, left_out = _aligned_group(
            db, group, tooth_type, surface, alignment, name, align_options, progress)
        reference_marks, landmarks, unusable = _group_landmarks(
            landmark_source, tooth_type, members, aligned, transforms, reference,
            cervical_height, progress)
        for k, why in unusable:
            click.echo(f"warning: {members[k].name}: {why}; left out", err=True)
        keep = [k for k in range(len(members)) if landmarks[k] is not None]
        left_out = left_out + [(members[k].name, why) for k, why in unusable]
        members = [members[k] for k in keep]
        aligned = [aligned[k] for k in keep]
        landmarks = [landmarks[k] for k in keep]
        names = _report_shared(reference_marks, landmarks, members, tooth_type, landmark_source)
        if len(names) < 4:
            raise click.ClickException(f"--landmarks {landmark_source}: only {len(names)} landmark "
                                       f"name(s) shared by the whole group; need at least 4")
        try:
            result = correspond_group(reference, {n: reference_marks[n] for n in names}, aligned,
                                      landmarks, progress=progress, execution=_execution(),
                                      n_refine=n_refine, smoothing=smoothing)
        except ValueError as exc:
            raise click.ClickException(str(exc)) from None
    arrays = {"points": result.vertices, "faces": result.faces, "landmark_names": np.array(names),
              "landmarks": np.array([[lm[n] for n in names] for lm in landmarks]),
              "projection_mean_mm": result.projection_mean_mm,
              "projection_max_mm": result.projection_max_mm, **_member_arrays(members)}
    attrs = {**_group_attrs(group, tooth_type, surface, left_out), "alignment": source,
             "landmark_source": landmark_source, "params": result.params,
             "landmark_params": {"cervical_height_mm": cervical_height}
             if landmark_source == "auto" else {}}
    db.put_result("correspondence", name, arrays, attrs)
    click.echo(f"corresponded {len(members)} {tooth_type} teeth with {len(names)} landmarks, "
               f"{result.vertices.shape[1]} points each -> correspondence/{name}")
    _finish(left_out)


def _parse_vector(text: str, what: str) -> np.ndarray:
    try:
        values = np.array([float(v) for v in text.split(",")])
    except ValueError:
        values = np.zeros(0)
    if values.shape != (3,):
        raise click.BadParameter(f"{text!r}: expected three comma-separated numbers", param_hint=what)
    return values


def _parse_shape(text: str) -> tuple[int, int]:
    try:
        rows, cols = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"{text!r}: expected ROWSxCOLS, e.g. 100x100",
                                 param_hint="--shape") from None
    return rows, cols


@click.command("heightmaps", epilog=EXIT_STATUS_HELP)
@_options(_group_options() + [
    click.option("--alignment", default=None, help="Stored alignment to use (default: align now)."),
    click.option("--axis", default="0,0,1", show_default=True,
                 help="Height direction in the aligned frame (occlusal for the principal frame)."),
    click.option("--shape", "shape_text", default="100x100", show_default=True, help="Grid ROWSxCOLS."),
    click.option("--pixel-size", type=click.FloatRange(min=0, min_open=True), default=None,
                 help="mm per pixel (default: the grid just covers the whole aligned group)."),
    click.option("--min-height", type=float, default=None,
                 help="Keep only the surface at or above this height (mm along --axis), e.g. the "
                      "crown above the cervical line; default: everything seen from above."),
] + ALIGN_OPTIONS)
def heightmaps_command(db_path, group, tooth_type, surface, name, quiet, alignment, axis,
                       shape_text, pixel_size, min_height, **align_options):
    """Height maps (Monge patches) of an aligned group of teeth on one grid; stores
    heightmaps/NAME."""
    from .monge import covering_grid, height_map, viewing_frame

    axis_vector = _parse_vector(axis, "--axis")
    rows, cols = _parse_shape(shape_text)
    db = _open(db_path)
    with _progress(quiet) as progress:
        tooth_type, members, aligned, _, _, source, left_out = _aligned_group(
            db, group, tooth_type, surface, alignment, name, align_options, progress)
        # One grid for the group: centred on, and (by default) just covering, all projections.
        frame = viewing_frame(axis_vector)
        try:
            pixel_size, origin = covering_grid(aligned, frame, (rows, cols), pixel_size, min_height)
        except ValueError as exc:
            raise InputError(f"--min-height {min_height}: {exc}") from None
        maps = []
        for mesh in aligned:
            maps.append(height_map(mesh, axis=axis_vector, shape=(rows, cols),
                                   pixel_size=pixel_size, origin=origin, min_height=min_height))
            progress("height maps", len(maps), len(aligned))
    arrays = {"heights": np.stack([m.heights for m in maps]),
              "masks": np.stack([m.mask for m in maps]), "pixel_size": np.array(pixel_size),
              "origin": origin, "axis": frame[:, 2], "frame": frame, **_member_arrays(members)}
    attrs = {**_group_attrs(group, tooth_type, surface, left_out), "alignment": source,
             "params": maps[0].params}
    db.put_result("heightmaps", name, arrays, attrs)
    coverage = np.mean([m.mask.mean() for m in maps])
    click.echo(f"{len(members)} {tooth_type} height maps {rows}x{cols} at {pixel_size:.4f} "
               f"mm/pixel ({coverage:.0%} of pixels covered on average) -> heightmaps/{name}")
    _finish(left_out)


#: name -> click command, for the main ``dentdb`` group.
COMMANDS = {"align": align_command, "correspond": correspond_command,
            "heightmaps": heightmaps_command}
