"""`casts` click group: orthodontic change between a subject's stone casts.

    casts compare --db DB PRE POST [--out DIR] [--reference auto|base|teeth]
    casts compare --db DB --pair 'subject == "..." and jaw == "lower"'

Exit status: 0 ok, 1 the teeth of a cast could not be found, 2 bad arguments or input (no such
record, a filter that does not find one pre- and one post-repair cast, a mismatched pair).
"""
from __future__ import annotations

from pathlib import Path

import click

from .cli import DB_PATH, EXIT_STATUS_HELP, BadInput, WorkFailed, open_database, resolve_record

__all__ = ["casts"]


@click.group("casts")
def casts():
    """Stone casts (molds): teeth on a cast and per-tooth motion between two casts."""


def _pair_from_filter(db, pair_filter: str) -> tuple[str, str]:
    """The pre- and post-repair cast a catalogue filter selects (exactly one of each)."""
    try:
        rows = db.query(pair_filter)
    except ValueError as exc:
        raise BadInput(f"--pair: {exc}") from None
    rows = rows[rows["specimen_kind"] == "mold"] if "specimen_kind" in rows else rows.iloc[0:0]
    found = {r: list(rows.loc[rows["repair"] == r, "record_id"]) for r in ("pre", "post")}
    if len(found["pre"]) != 1 or len(found["post"]) != 1:
        raise BadInput(f"--pair {pair_filter!r} selects {len(found['pre'])} pre- and {len(found['post'])} "
                       "post-repair casts; it must select one of each (add jaw == ... or subject == ...)")
    return found["pre"][0], found["post"][0]


@casts.command("compare", epilog=EXIT_STATUS_HELP)
@click.argument("pre", required=False)
@click.argument("post", required=False)
@click.option("--db", "db_path", required=True, type=DB_PATH, help="Database folder, or a release file.")
@click.option("--pair", "pair_filter", default=None,
              help="Catalogue filter selecting one pre- and one post-repair cast, instead of PRE POST.")
@click.option("--reference", type=click.Choice(["auto", "base", "teeth"]), default="auto", show_default=True,
              help="Register on the gingiva and base, on the teeth that agree, or the base when it fits.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=Path("."),
              show_default=True, help="Folder for <subject>-<jaw>.csv/.json/.png.")
@click.option("--no-store", is_flag=True, help="Do not store the result in the database.")
def compare_command(pre, post, db_path, pair_filter, reference, out_dir, no_store):
    """Per-tooth motion from the PRE to the POST cast (records by id or unique prefix).

    Prints the table (mm in the arch frame: mesial, buccal, occlusal; degrees: rotation
    mesial-in, tip mesial, torque buccal crown; surface change mean / 95th percentile) and writes
    it as CSV and JSON with a PNG of the arch; stores it as result cast_motion/<subject>-<jaw>.
    """
    from .casts import CastError, CastMismatch, compare_records

    db = open_database(db_path)
    if pair_filter is not None:
        if pre or post:
            raise BadInput("give PRE POST or --pair, not both")
        pre, post = _pair_from_filter(db, pair_filter)
    elif not (pre and post):
        raise BadInput("give two records PRE POST, or --pair FILTER")
    pre, post = resolve_record(db, pre), resolve_record(db, post)
    try:
        result = compare_records(db, pre, post, reference=reference, store=not no_store)
    except CastMismatch as exc:
        raise BadInput(str(exc)) from None
    except CastError as exc:
        raise WorkFailed(str(exc)) from None
    paths = result.write(out_dir)
    click.echo(f"{result.jaw} casts {result.pre} -> {result.post}; registered on {result.reference}: "
               f"{result.reference_detail}")
    click.echo(f"numbering: pre {result.numbering['pre']}; post {result.numbering['post']}")
    if result.unmatched["pre"] or result.unmatched["post"]:
        click.echo(f"on one cast only: pre {result.unmatched['pre']}, post {result.unmatched['post']}")
    click.echo(result.table().to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    click.echo(f"wrote {paths['csv']}, {paths['json']}, {paths['png']}"
               + ("" if no_store else f"; stored cast_motion/{result.result_name}"))
