"""``dentdb align``, ``dentdb correspond``, ``dentdb heightmaps``: groups of stored meshes.

Each command selects records with ``--group`` (the ``dentdb query`` filter language), reads one
mesh per record (``--mesh``, default ``tooth/1/outer``) and stores its result with every parameter
via ``db.put_result``:

- ``alignment/NAME``: ``transforms`` (M, 4, 4) record LPS -> aligned frame, ``record_ids`` (M,),
  ``reference_vertices``/``reference_faces``, residuals ``fitness``, ``inlier_rmse_mm``,
  ``mean_mm``, ``rms_mm``, ``hausdorff_mm`` (M,).
- ``correspondence/NAME``: ``points`` (M, N, 3) in the aligned frame, ``faces`` (F, 3),
  ``record_ids``, ``landmark_names`` (L,), ``landmarks`` (M, L, 3) aligned-frame landmarks used,
  ``projection_mean_mm``, ``projection_max_mm``.
- ``heightmaps/NAME``: ``heights`` (M, rows, cols) mm (NaN off the mask), ``masks``, ``record_ids``,
  ``pixel_size``, ``origin``, ``axis``, ``frame`` (one grid for the whole group).

The aligned frame (``--frame principal``, default) has its origin at the reference's centroid, z
along the reference's long principal axis pointing away from its thin end (for teeth: occlusal,
away from the roots) and x along the second principal axis; ``--frame reference`` keeps the
reference record's LPS coordinates. ``correspond`` and ``heightmaps`` use the stored alignment
``--alignment NAME`` or, without it, align the group first and store that alignment as NAME.
"""
from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from .align import GroupAlignment, align_group, moment_frame, transform_mesh
from .distances import MeshQuery

__all__ = ["align_command", "correspond_command", "heightmaps_command", "COMMANDS"]


def _open(db_path: str):
    from dentdb.store import open as open_db

    try:
        return open_db(db_path, create=False)
    except (FileNotFoundError, ValueError) as exc:
        raise click.ClickException(str(exc)) from None


def _group_meshes(db, group: str, mesh_name: str):
    """(record_ids, meshes, records) of the records matching `group` that have `mesh_name`."""
    try:
        rows = db.query(group)
    except Exception as exc:  # dentdb.query.FilterError and friends: one clear line
        raise click.ClickException(f"--group {group!r}: {exc}") from None
    ids, meshes, records, missing = [], [], [], []
    for record_id in rows["record_id"]:
        record = db.record(record_id)
        if mesh_name not in record.mesh_names():
            missing.append(record_id)
            continue
        ids.append(record_id)
        meshes.append(record.mesh(mesh_name))
        records.append(record)
    if missing:
        click.echo(f"warning: {len(missing)} record(s) without mesh {mesh_name!r} left out: "
                   f"{', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}", err=True)
    if len(ids) < 2:
        raise click.ClickException(f"--group {group!r}: {len(ids)} record(s) with mesh "
                                   f"{mesh_name!r}; a group needs at least 2")
    return ids, meshes, records


def principal_frame(mesh) -> np.ndarray:
    """4x4 map from a mesh's coordinates to its principal frame (see the module docstring)."""
    frame = moment_frame(mesh)
    # Principal axes point towards positive skewness; a tooth's long tail is its roots, so the
    # occlusal direction is minus the first axis.
    z, x = -frame.axes[:, 0], frame.axes[:, 1]
    rotation = np.column_stack([x, np.cross(z, x), z])
    to_frame = np.eye(4)
    to_frame[:3, :3] = rotation.T
    to_frame[:3, 3] = -rotation.T @ frame.centroid
    return to_frame


def _align(db, ids, meshes, name, group, mesh_name, reference, init, method, scaling, n_points,
           frame) -> tuple[np.ndarray, object]:
    group_alignment: GroupAlignment = align_group(meshes, reference=reference, init=init,
                                                  method=method, scaling=scaling,
                                                  n_points=n_points)
    to_frame = principal_frame(group_alignment.reference) if frame == "principal" else np.eye(4)
    transforms = np.einsum("ij,njk->nik", to_frame, group_alignment.transforms)
    reference_mesh = transform_mesh(group_alignment.reference, to_frame)
    arrays = {"transforms": transforms, "record_ids": np.array(ids),
              "reference_vertices": np.asarray(reference_mesh.vertices),
              "reference_faces": np.asarray(reference_mesh.faces)}
    arrays.update(group_alignment.residuals)
    attrs = {"group": group, "mesh": mesh_name, "frame": frame,
             "mean_iterations": group_alignment.iterations,
             "params": group_alignment.params,
             "init_candidates": [r.init_candidate for r in group_alignment.registrations],
             "icp_iterations": [r.iterations for r in group_alignment.registrations]}
    db.put_result("alignment", name, arrays, attrs)
    return transforms, reference_mesh


def _aligned_group(db, group, mesh_name, alignment, name, align_options):
    """Aligned meshes of the group, from a stored alignment or a new one stored as `name`."""
    ids, meshes, records = _group_meshes(db, group, mesh_name)
    if alignment is None:
        transforms, reference = _align(db, ids, meshes, name, group, mesh_name, **align_options)
        source = name
    else:
        try:
            arrays, attrs = db.get_result("alignment", alignment)
        except KeyError as exc:
            raise click.ClickException(str(exc)) from None
        if attrs.get("mesh") != mesh_name:
            raise click.ClickException(f"--alignment {alignment!r} aligned mesh "
                                       f"{attrs.get('mesh')!r}, not {mesh_name!r}")
        stored = {str(r): k for k, r in enumerate(arrays["record_ids"])}
        absent = [r for r in ids if r not in stored]
        if absent:
            raise click.ClickException(f"--alignment {alignment!r} lacks record(s) "
                                       f"{', '.join(absent[:5])}; re-run dentdb align")
        transforms = arrays["transforms"][[stored[r] for r in ids]]
        import trimesh

        reference = trimesh.Trimesh(arrays["reference_vertices"], arrays["reference_faces"],
                                    process=False)
        source = alignment
    aligned = [transform_mesh(m, t) for m, t in zip(meshes, transforms)]
    return ids, aligned, records, transforms, reference, source


def _tooth_type(record, mesh_name: str, given: str | None) -> str:
    if given:
        return given
    types = record.meta.get("tooth_types") or []
    parts = mesh_name.split("/")
    if len(types) == 1:
        return types[0]
    if len(parts) >= 2 and parts[0] == "tooth" and parts[1].isdigit() and int(parts[1]) <= len(types):
        return types[int(parts[1]) - 1]
    raise click.ClickException(f"record {record.record_id}: cannot tell the tooth type of "
                               f"{mesh_name!r} (tooth_types {types}); give --tooth-type")


def _landmarks(source: str, records, aligned, transforms, mesh_name, tooth_type,
               cervical_height):
    """One landmark dict per aligned mesh (aligned-frame coordinates)."""
    from .landmarks import detect_landmarks, read_landmarks
    from .align import apply_transform

    result = []
    for record, mesh, transform in zip(records, aligned, transforms):
        if source == "auto":
            kind = _tooth_type(record, mesh_name, tooth_type)
            try:
                result.append(detect_landmarks(mesh, kind, cervical_height=cervical_height))
            except ValueError as exc:
                raise click.ClickException(f"record {record.record_id}: {exc}") from None
            continue
        if source == "record":
            lps = record.landmarks
        else:
            folder = Path(source)
            files = [folder / f"{record.record_id}{suffix}" for suffix in (".mrk.json", ".fcsv")]
            found = [f for f in files if f.exists()]
            if not found:
                raise click.ClickException(f"--landmarks {source}: no {files[0].name} or "
                                           f"{files[1].name}")
            try:
                lps = read_landmarks(found[0])
            except ValueError as exc:
                raise click.ClickException(str(exc)) from None
        if not lps:
            raise click.ClickException(f"record {record.record_id}: no landmarks ({source})")
        names = list(lps)
        moved = apply_transform(transform, np.array([lps[n] for n in names]))
        result.append(dict(zip(names, moved)))
    return result


ALIGN_OPTIONS = [
    click.option("--reference", type=click.Choice(["first", "mean"]), default="first",
                 show_default=True, help="Align to the first record or to the re-estimated mean."),
    click.option("--init", type=click.Choice(["moments", "identity"]), default="moments",
                 show_default=True, help="ICP start: matched principal axes, or the stored poses."),
    click.option("--method", type=click.Choice(["point_to_plane", "point_to_point"]),
                 default="point_to_plane", show_default=True),
    click.option("--scaling", is_flag=True, help="Similarity alignment (uniform scale) instead of rigid."),
    click.option("--n-points", type=click.IntRange(min=100), default=3000, show_default=True,
                 help="Surface samples per mesh for ICP."),
    click.option("--frame", type=click.Choice(["principal", "reference"]), default="principal",
                 show_default=True, help="Coordinates of the aligned group (see dentdb align --help)."),
]
GROUP_OPTIONS = [
    click.option("--db", "db_path", required=True, type=click.Path(file_okay=False),
                 help="Database folder."),
    click.option("--group", required=True,
                 help='Records to use (dentdb query filter), e.g. \'jaw == "lower"\'.'),
    click.option("--mesh", "mesh_name", default="tooth/1/outer", show_default=True,
                 help="Mesh of each record to use."),
    click.option("--name", required=True, help="Name of the stored result."),
]


def _options(options):
    def decorate(function):
        for option in reversed(options):
            function = option(function)
        return function
    return decorate


@click.command("align")
@_options(GROUP_OPTIONS + ALIGN_OPTIONS)
def align_command(db_path, group, mesh_name, name, **align_options):
    """Rigidly align a group of meshes (moment-started ICP); stores alignment/NAME."""
    db = _open(db_path)
    ids, meshes, _ = _group_meshes(db, group, mesh_name)
    _align(db, ids, meshes, name, group, mesh_name, **align_options)
    arrays, _ = db.get_result("alignment", name)
    click.echo(f"aligned {len(ids)} meshes: mean surface distance to the reference "
               f"{np.mean(arrays['mean_mm']):.3f} mm (max Hausdorff {np.max(arrays['hausdorff_mm']):.3f} mm)"
               f" -> alignment/{name}")


@click.command("correspond")
@_options(GROUP_OPTIONS + [
    click.option("--alignment", default=None, help="Stored alignment to use (default: align now)."),
    click.option("--landmarks", "landmark_source", default="auto", show_default=True,
                 help="'auto' (detected on the aligned meshes), 'record' (stored with each record) "
                      "or a folder of <record_id>.mrk.json / .fcsv files."),
    click.option("--tooth-type", default=None, help="Tooth type for auto landmarks (default: the record's)."),
    click.option("--cervical-height", type=float, default=0.0, show_default=True,
                 help="Auto landmarks: height (mm, along z of the aligned frame) of the cervical "
                      "points; 0 is the frame origin (the reference centroid in the principal frame)."),
    click.option("--n-refine", type=click.IntRange(min=0), default=2, show_default=True),
    click.option("--smoothing", type=click.FloatRange(min=0), default=0.0, show_default=True,
                 help="Landmark spline smoothing (0 = landmarks exact)."),
] + ALIGN_OPTIONS)
def correspond_command(db_path, group, mesh_name, name, alignment, landmark_source, tooth_type,
                       cervical_height, n_refine, smoothing, **align_options):
    """Dense correspondence of a group (landmark TPS + projection); stores correspondence/NAME."""
    from .correspond import correspond_group

    db = _open(db_path)
    ids, aligned, records, transforms, reference, source = _aligned_group(
        db, group, mesh_name, alignment, name, align_options)
    landmarks = _landmarks(landmark_source, records, aligned, transforms, mesh_name, tooth_type,
                           cervical_height)
    from .landmarks import shared_names

    names = shared_names(*landmarks)
    if len(names) < 4:
        raise click.ClickException(f"--landmarks {landmark_source}: only {len(names)} landmark "
                                   f"name(s) shared by the whole group; need at least 4")
    # Reference landmarks: the group's mean position of each, moved onto the reference surface.
    mean_points = np.mean([[lm[n] for n in names] for lm in landmarks], axis=0)
    on_reference, _ = MeshQuery(reference).closest_points(mean_points)
    try:
        result = correspond_group(reference, dict(zip(names, on_reference)), aligned, landmarks,
                                  n_refine=n_refine, smoothing=smoothing)
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    arrays = {"points": result.vertices, "faces": result.faces, "record_ids": np.array(ids),
              "landmark_names": np.array(names),
              "landmarks": np.array([[lm[n] for n in names] for lm in landmarks]),
              "projection_mean_mm": result.projection_mean_mm,
              "projection_max_mm": result.projection_max_mm}
    attrs = {"group": group, "mesh": mesh_name, "alignment": source,
             "landmark_source": landmark_source, "params": result.params,
             "landmark_params": {"tooth_type": tooth_type, "cervical_height_mm": cervical_height}
             if landmark_source == "auto" else {}}
    db.put_result("correspondence", name, arrays, attrs)
    click.echo(f"corresponded {len(ids)} meshes with {len(names)} landmarks, "
               f"{result.vertices.shape[1]} points each -> correspondence/{name}")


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


@click.command("heightmaps")
@_options(GROUP_OPTIONS + [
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
def heightmaps_command(db_path, group, mesh_name, name, alignment, axis, shape_text, pixel_size,
                       min_height, **align_options):
    """Height maps (Monge patches) of an aligned group on one grid; stores heightmaps/NAME."""
    from .monge import covering_grid, height_map, viewing_frame

    axis_vector = _parse_vector(axis, "--axis")
    rows, cols = _parse_shape(shape_text)
    db = _open(db_path)
    ids, aligned, _, _, _, source = _aligned_group(db, group, mesh_name, alignment, name,
                                                   align_options)
    # One grid for the group: centred on, and (by default) just covering, all projections.
    frame = viewing_frame(axis_vector)
    try:
        pixel_size, origin = covering_grid(aligned, frame, (rows, cols), pixel_size, min_height)
    except ValueError as exc:
        raise click.ClickException(f"--min-height {min_height}: {exc}") from None
    maps = [height_map(m, axis=axis_vector, shape=(rows, cols), pixel_size=pixel_size,
                       origin=origin, min_height=min_height) for m in aligned]
    arrays = {"heights": np.stack([m.heights for m in maps]),
              "masks": np.stack([m.mask for m in maps]), "record_ids": np.array(ids),
              "pixel_size": np.array(pixel_size), "origin": origin, "axis": frame[:, 2],
              "frame": frame}
    attrs = {"group": group, "mesh": mesh_name, "alignment": source, "params": maps[0].params}
    db.put_result("heightmaps", name, arrays, attrs)
    coverage = np.mean([m.mask.mean() for m in maps])
    click.echo(f"{len(ids)} height maps {rows}x{cols} at {pixel_size:.4f} mm/pixel "
               f"({coverage:.0%} of pixels covered on average) -> heightmaps/{name}")


#: name -> click command, for the main ``dentdb`` group.
COMMANDS = {"align": align_command, "correspond": correspond_command,
            "heightmaps": heightmaps_command}
