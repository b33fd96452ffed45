"""`fea` click group: export tooth models to FEBio 4.0 and solve or check them.

    fea export --db DB RECORD [--tooth K] --load tipping:2N --out model.feb [--vtu]
    fea export --phantom mandibular_molar --load occlusal:200N --out model.feb
    fea solve model.feb [--check]

The lead wires `fea` into the main `dentdb` CLI (`dentdb fea ...`).
"""

from __future__ import annotations

import contextlib
import json
import sys
from pathlib import Path

import click
import numpy as np

from dentdb.cli import DB_PATH

from .febio import FebFormatError, read_feb, write_feb, write_vtu
from .loads import build_model, parse_load, ramp
from .materials import REGIONS, load_materials
from .model import InvalidModel
from .quality import check_valid
from .results import (
    ResultsError,
    febio_log_facts,
    linear_check,
    read_febio_results,
    store_results,
    write_pdl_png,
    write_results_vtu,
)
from .solve import FEBioNotInstalled, SolverFailed, find_febio, run_febio, solve_linear, summarize
from .tetmesh import MeshingError, phantom_pair, phantom_surfaces, record_surfaces, tooth_model_mesh, tooth_size


@contextlib.contextmanager
def _stage_bar(description: str, total: int | None = None):
    """A progress bar on stderr (shown on a terminal only); yields the callback that advances it,
    showing the stage it is given when that is text."""
    from tqdm import tqdm

    with tqdm(total=total, desc=description, file=sys.stderr, disable=None, leave=False) as bar:

        def advance(stage=None):
            if isinstance(stage, str):
                bar.set_postfix_str(stage)
            bar.update(1)

        yield advance


def _bad_input(message: str) -> None:
    """Bad arguments or input: one line, exit status 2 (the scheme of every dentdb command)."""
    from dentdb.cli import BadInput

    raise BadInput(message)


def _fail(message: str) -> None:
    """The asked work failed (meshing, solving): one line, exit status 1."""
    from dentdb.cli import WorkFailed

    raise WorkFailed(message)


@click.group("fea")
def fea():
    """Finite-element tooth models (FEBio 4.0 export, independent linear-elastic check)."""


@fea.command("export")
@click.argument("record", required=False)
@click.option("--db", type=DB_PATH, help="Database folder (or a release file) holding RECORD.")
@click.option(
    "--tooth", type=int, default=1, show_default=True, help="Tooth index k of the record (meshes tooth/<k>/...)."
)
@click.option("--neighbour", type=int, default=None, help="Second tooth index for the contact case (default k + 1).")
@click.option("--phantom", "phantom_type", default=None, help="Use a phantom tooth of this type instead of a record.")
@click.option(
    "--load",
    "load_text",
    required=True,
    help="tipping:<F>N | occlusal:<F>N | contact:<F>N[,gap=<g>mm] (gap default: measured on the mesh)",
)
@click.option("--materials", default="dissertation-2014", show_default=True, help="Preset name or JSON/TOML file.")
@click.option(
    "--override",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    help="JSON/TOML file overriding material values.",
)
@click.option(
    "--order",
    type=click.Choice(["1", "2"]),
    default="1",
    show_default=True,
    help="1 = tet4, 2 = tet10 (tet4 locks in the near-incompressible PDL).",
)
@click.option(
    "--size",
    default="auto",
    show_default=True,
    help="Element size on the tooth surface (mm), or auto: scaled to the tooth (fea.tetmesh.tooth_size).",
)
@click.option(
    "--uniform",
    is_flag=True,
    help="Keep the surface element size throughout the tooth (default: coarser inside the tooth and bone).",
)
@click.option("--pdl-thickness", type=float, default=0.25, show_default=True, help="PDL thickness (mm).")
@click.option("--pdl-layers", type=int, default=2, show_default=True, help="Element layers across the PDL (>= 2).")
@click.option("--pulp", type=click.Choice(["void", "region", "dentine"]), default="void", show_default=True)
@click.option("--cortical", type=float, default=None, help="Cortical shell thickness (mm); default one bone material.")
@click.option(
    "--min-dihedral",
    type=float,
    default=1.0,
    show_default=True,
    help="Refuse meshes with a smaller dihedral angle (degrees).",
)
@click.option(
    "--steps",
    type=int,
    default=1,
    show_default=True,
    help="FEBio load steps (1: linear small strain needs no ramp; more ramp the load, e.g. for contact).",
)
@click.option(
    "--linear-check",
    type=float,
    default=None,
    help="First step to this load fraction (e.g. 0.01), where fea solve --check compares FEBio's "
    "finite-deformation solid with our linear solve; the full load follows.",
)
@click.option(
    "--allow-gap", is_flag=True, help="Contact: accept a push that does not close the gap (teeth never touch)."
)
@click.option(
    "--strict", is_flag=True, help="Fail instead of falling back (a pulp that does not mesh is filled as dentine)."
)
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="Output .feb file.")
@click.option("--vtu", is_flag=True, help="Also write <out>.vtu with region ids for ParaView.")
def export(
    record,
    db,
    tooth,
    neighbour,
    phantom_type,
    load_text,
    materials,
    override,
    order,
    size,
    uniform,
    pdl_thickness,
    pdl_layers,
    pulp,
    cortical,
    min_dihedral,
    steps,
    linear_check,
    allow_gap,
    strict,
    out,
    vtu,
):
    """Mesh a tooth (or two for contact) with PDL and bone, apply a load, write an FEBio 4.0 deck."""
    try:
        load = parse_load(load_text, allow_gap=allow_gap)
        mats = load_materials(materials, override)
    except ValueError as exc:
        _bad_input(str(exc))
    if pdl_layers < 2:
        _bad_input(f"--pdl-layers {pdl_layers}: at least two element layers across the PDL are required")
    try:
        fractions = ramp(steps, linear_check)
    except ValueError as exc:
        _bad_input(f"--steps {steps} --linear-check {linear_check}: {exc}")
    if size != "auto":
        try:
            size = float(size)
        except ValueError:
            _bad_input(f"--size {size}: expected a size in mm or auto")
        if not size > 0:
            _bad_input(f"--size {size}: expected a positive size in mm")
    frame = None
    if phantom_type:
        try:
            teeth = (
                phantom_pair(phantom_type, phantom_type) if load.kind == "contact" else [phantom_surfaces(phantom_type)]
            )
        except (ValueError, KeyError) as exc:
            _bad_input(f"--phantom {phantom_type}: {exc}")
        source = {"phantom": phantom_type}
    else:
        if not (db and record):
            _bad_input("give --db DB RECORD (or --phantom TOOTH_TYPE)")
        from dentdb.cli import open_database, resolve_record

        database = open_database(db)
        record = resolve_record(database, record)  # a unique prefix names the record too
        try:
            rec = database.record(record)
            first, frame = record_surfaces(rec, tooth)
            teeth = [first]
            if load.kind == "contact":
                teeth.append(record_surfaces(rec, neighbour or tooth + 1, frame=frame)[0])
        except (KeyError, ValueError, FileNotFoundError) as exc:
            message = str(exc.args[0]) if exc.args else type(exc).__name__
            _bad_input(message if message.startswith(f"record {record}") else f"record {record}: {message}")
        source = {"db": str(db), "record": record, "tooth": tooth}
    try:
        with _stage_bar("meshing", total=len(teeth) + 2) as advance:
            tm = tooth_model_mesh(
                teeth,
                size=tooth_size(teeth) if size == "auto" else size,
                graded=not uniform,
                pdl_thickness=pdl_thickness,
                pdl_layers=pdl_layers,
                pulp=pulp,
                cortical_thickness=cortical,
                frame=frame,
                strict=strict,
                progress=advance,
            )
        check_valid(tm.quality, min_dihedral_deg=min_dihedral, min_layers=2)
    except (MeshingError, ValueError) as exc:
        _fail(str(exc))
    if "pulp_fallback" in tm.params:
        click.echo(f"warning: {tm.params['pulp_fallback']} (--strict makes this an error)", err=True)
    out = Path(out)
    try:
        model = build_model(tm, mats, load, order=int(order), stem=out.stem, load_fractions=fractions)
    except ValueError as exc:
        _fail(str(exc))
    model.params["source"] = source
    write_feb(model, out)
    q = tm.quality
    counts = ", ".join(f"{k} {v['elements']}" for k, v in q["regions"].items())
    click.echo(
        f"wrote {out}: {len(model.nodes)} nodes, {q['elements']} {'tet4' if order == '1' else 'tet10'} elements "
        f"({counts}); min dihedral "
        f"{q['min_dihedral_deg']:.1f} deg, min radius ratio {q['min_radius_ratio']:.3f}, "
        f"{q['layers_pdl']} layers across the PDL, {q['inverted']} inverted, {q['zero_volume']} zero-volume; "
        "units mm, N, MPa"
    )
    if load.kind == "contact":
        info = model.params["load"]
        click.echo(
            f"contact: FEBio sliding-elastic between the crowns; our check's contact force "
            f"{info['contact_force_N']:.3g} N: initial gap {1e3 * info['initial_gap_mm']:.3g} um "
            f"({info['initial_gap_source']}), the push alone closes {1e3 * info['closing_without_contact_mm']:.3g} um"
        )
    if vtu:
        click.echo(f"wrote {write_vtu(model, out.with_suffix('.vtu'))}")
    if db and record:
        from dentdb import store

        name = f"{record}_tooth{tooth}_{load.kind}{load.force_N:g}N"
        store.open(db, create=False).put_result(
            "fe_model",
            name,
            {
                "nodes": tm.nodes.astype(np.float64),
                "tets": tm.tets.astype(np.int64),
                "region": tm.region.astype(np.int16),
            },
            {
                "feb": str(out.resolve()),
                "regions": list(REGIONS),
                "params": json.loads(json.dumps(model.params, default=str)),
            },
        )


@fea.command("solve")
@click.argument("feb", type=click.Path(exists=True, dir_okay=False))
@click.option(
    "--check",
    is_flag=True,
    help="Also solve the deck with our own linear-elastic solver; with FEBio, "
    "print the largest difference between the two.",
)
@click.option("--febio", "febio_exe", default=None, help="FEBio executable (default: febio4 on PATH).")
@click.option("--timeout", type=float, default=None, help="Stop FEBio after this many seconds.")
@click.option("--quiet", is_flag=True, help="Do not stream FEBio's console output.")
def solve(feb, check, febio_exe, timeout, quiet):
    """Run FEBio on a deck and read its results back; --check solves it with our own solver too.

    Writes beside the deck: FEBio's own files (<deck>.log, .xplt, logfiles), <deck>_febio.vtu
    and <deck>_pdl_stress.png from FEBio's results, and <deck>_check.vtu from ours. A deck
    exported from a database stores FEBio's results there too (kind fe_result).
    """
    feb = Path(feb)
    try:
        model = read_feb(feb)
    except (FebFormatError, InvalidModel) as exc:
        _bad_input(str(exc))
    summaries, solutions = {}, {}
    try:
        exe = find_febio(febio_exe)
    except FEBioNotInstalled as exc:
        click.echo(str(exc), err=True)
        if not check:
            sys.exit(2)
        exe = None
    if exe is not None:
        echo = None if quiet else (lambda line: click.echo(f"febio | {line}", err=True))
        click.echo(f"running {exe} on {feb} ...", err=True)
        try:
            run = run_febio(feb, exe, timeout=timeout, echo=echo)
            sol = read_febio_results(feb, model)
        except (SolverFailed, ResultsError) as exc:
            _fail(str(exc))
        log = run.log
        sol.params.update(febio_log_facts(log), executable=exe, wall_s=run.wall_s, peak_memory_mb=run.peak_memory_mb)
        solutions["febio"] = sol
        summaries["febio"] = {**summarize(model, sol), "solver": sol.params}
        stem = feb.with_name(feb.stem)
        outputs = [write_results_vtu(model, sol, f"{stem}_febio.vtu")]
        if "PDL" in model.element_sets:
            outputs.append(
                write_pdl_png(
                    model,
                    sol,
                    f"{stem}_pdl_stress.png",
                    title=f"{model.title}: FEBio, PDL hydrostatic stress on the root",
                )
            )
        stored = store_results(model, feb, sol, summaries["febio"])
        click.echo(
            f"FEBio finished normally ({sol.params['wall_s']} s): {log}; wrote "
            + ", ".join(str(o) for o in outputs)
            + (f"; stored {stored}" if stored else "")
        )
    if check:
        try:
            with _stage_bar("our solve (CG iterations)") as advance:
                sol = solve_linear(model, progress=advance)
        except SolverFailed as exc:
            _fail(f"{feb}: {exc}")
        solutions["check"] = sol
        summaries["check"] = {**summarize(model, sol), "solver": sol.params}
        check_vtu = write_results_vtu(model, sol, feb.with_name(feb.stem + "_check.vtu"))
    if len(summaries) == 1:
        ((name, summary),) = summaries.items()
        click.echo(json.dumps(summary, indent=1))
    else:
        try:
            checked = linear_check(feb, model, solutions["check"])
        except ResultsError as exc:
            _fail(str(exc))
        summaries["difference"] = {**checked["linear"], "load_fraction": checked["load_fraction"]}
        if checked["load_fraction"] is not None:
            summaries["finite_deformation_departure"] = checked["full_load"]
        click.echo(json.dumps(summaries, indent=1))
    for name, summary in summaries.items():
        if name in ("check", "febio"):
            _echo_headline("FEBio" if name == "febio" else "our solve", summary)
    if "difference" in summaries:
        _echo_difference(summaries["difference"], summaries.get("finite_deformation_departure"))
    if check:
        click.echo(f"wrote {check_vtu}")


def _echo_difference(linear: dict, full_load: dict | None) -> None:
    """The check's verdict: FEBio vs our solve where linear theory holds (a ramp's small first
    step scaled to the full load, or the full load itself), and, after a small first step,
    FEBio's finite-deformation departure from linear at the full load, flagged above 1 %."""
    f = linear["load_fraction"]
    where = f"at {100 * f:g} % of the load, scaled to the full load" if f else "at the full load"
    worst = linear["largest"]
    click.echo(
        f"FEBio vs our solve {where}: largest difference {100 * worst['relative_difference']:.2f} % "
        f"({worst['what']}); displacement {100 * linear['displacement_difference_rel']:.3f} %"
    )
    if full_load is not None:
        big = full_load["largest"]
        flag = "NONLINEAR: " if big["relative_difference"] > 0.01 else ""
        click.echo(
            f"{flag}FEBio's finite-deformation answer at the full load departs from linear theory by "
            f"{100 * big['relative_difference']:.2f} % ({big['what']}); displacement "
            f"{100 * full_load['displacement_difference_rel']:.3f} %"
        )
    elif worst["relative_difference"] > 0.01:
        click.echo(
            "the deck has no small first load step, so this difference may be FEBio's finite deformation rather "
            "than a disagreement: export with --linear-check 0.01 to tell them apart"
        )


def _echo_headline(solver: str, summary: dict) -> None:
    parts = summary["parts"]
    line = f"{solver}: max displacement {1e3 * summary['max_displacement_mm']:.3f} um"
    pdl = parts.get("pdl_part")
    if pdl:
        line += (
            f"; PDL von Mises max {1e3 * pdl['max_von_mises_MPa']:.2f} kPa, hydrostatic "
            f"{1e3 * pdl['min_hydrostatic_MPa']:.2f}..{1e3 * pdl['max_hydrostatic_MPa']:.2f} kPa, principal "
            f"s3 min {1e3 * pdl['min_principal_MPa']:.2f} / s1 max {1e3 * pdl['max_principal_MPa']:.2f} kPa"
        )
    for name in ("enamel_part", "dentine_part"):
        if name in parts:
            line += f"; {name.split('_')[0]} von Mises max {parts[name]['max_von_mises_MPa']:.3g} MPa"
    click.echo(line)


def main() -> None:  # pragma: no cover - `python -m fea.cli`
    fea()


if __name__ == "__main__":  # pragma: no cover
    main()
