"""Ingest: DICOM folders -> one de-identified, optionally segmented record per series.

Read top to bottom: :func:`ingest` plans the batch (discovery, record ids, manifest rows) and runs
one :class:`SeriesTask` per series through :func:`ingest_series`, the per-series work. That is a
pure function of (series files, parameters) that writes one record file atomically and returns a
:class:`SeriesOutcome`; where it runs (this process, a local process pool or a Dask cluster:
:mod:`dentdb.execution`) is the caller's choice, and every choice stores the same records (only
the times differ). The coordinating process alone holds the database lock and updates the
catalogue.

The stages of one series, each a plain function returning its result with the parameters it used:

1. read (:func:`dentdb.dicom.read_series` -> ``SeriesRead``: volume, DICOM facts, identifying
   tags kept apart, parameters);
2. metadata (:func:`dentdb.metadata.subject_metadata`, :func:`dentdb.deid.scrub_header`);
3. analysis (:func:`analyse_volume`: segmentation, tooth separation, meshes -> ``Analysis``);
4. store (:func:`dentdb.record.write_record_file`).

A stage that fails raises :class:`StageFailed` naming itself; a failed read or metadata stage
rejects the series, a failed analysis stage still stores the scan (volume, metadata) with the
failed stage and its reason in the record, so nothing that was read is lost.
"""
from __future__ import annotations

import hashlib
import inspect
import json
import os
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__
from . import store as _store
from .errors import first_line
from .memory import freeze_long_lived_objects, measured
from .params import STAGES, json_safe

__all__ = ["ingest", "ingest_series", "analyse_volume", "reanalyse_record", "check_params",
           "IngestSummary", "IngestFailed",
           "SeriesTask", "SeriesOutcome", "Analysis", "StageFailed", "input_hash", "STAGES"]

CATALOG_REFRESH_SECONDS = 30.0  # a long batch keeps its catalog current; the records stay the truth
ENHANCED_CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2.1"


@dataclass
class IngestSummary:
    """What one ingest did.

    Attributes
    ----------
    stored : list of (series, record_id)
        Records written, complete or not (see ``incomplete``).
    skipped : list of (series, record_id)
        Already in the database (re-ingest without ``force``).
    rejected : list of (series, reason)
        Series not stored (unreadable, not CT, bad metadata, ...).
    incomplete : list of (series, record_id, reason)
        Stored with the scan and its metadata, but a later stage (segmentation, tooth separation,
        meshing) failed; the reason names the stage.
    updated : list of (series, record_id, fields)
        Stored records whose catalogued fields were rewritten from the manifest
        (``update_metadata``), with the names of the fields that changed.
    flagged : list of (series, record_id, verdict)
        Stored, but the segmentation's quality checks warned or failed (``dentdb.qc``; the
        reasons are among the warnings and in the record's ``qc_reasons``).
    warnings : list of (series, message)
        Metadata problems that did not stop the series (malformed age, manifest overrides, ...).
    problems : dict of series -> list of str
        Every problem behind a rejection whose one-line reason summarises several (one entry per
        defective file); also written to the database folder's ``ingest.log``.
    """

    stored: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    rejected: list = field(default_factory=list)
    incomplete: list = field(default_factory=list)
    updated: list = field(default_factory=list)
    flagged: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    problems: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """True when every series was stored whole or skipped."""
        return not self.rejected and not self.incomplete

    def line(self) -> str:
        """One-line human summary."""
        text = (f"{len(self.stored)} stored, {len(self.skipped)} skipped, "
                f"{len(self.rejected)} rejected")
        notes = []
        if self.updated:
            notes.append(f"metadata of {len(self.updated)} updated from the manifest")
        if self.incomplete:
            notes.append(f"{len(self.incomplete)} stored with a failed stage")
        if self.flagged:
            verdicts = [v for _, _, v in self.flagged]
            notes.append(f"{verdicts.count('fail')} failed and {verdicts.count('warn')} warned "
                         "quality checks: dentdb query 'qc != \"pass\"'")
        return text + (f" ({'; '.join(notes)})" if notes else "")

    def to_dict(self) -> dict:
        return {"stored": len(self.stored), "skipped": len(self.skipped),
                "rejected": len(self.rejected), "incomplete": len(self.incomplete),
                "updated": len(self.updated), "flagged": len(self.flagged),
                "records": {"stored": [{"series": s, "record_id": r} for s, r in self.stored],
                            "skipped": [{"series": s, "record_id": r} for s, r in self.skipped],
                            "rejected": [{"series": s, "reason": r,
                                          "problems": self.problems.get(s, [r])}
                                         for s, r in self.rejected],
                            "incomplete": [{"series": s, "record_id": r, "reason": why}
                                           for s, r, why in self.incomplete],
                            "flagged": [{"series": s, "record_id": r, "qc": v}
                                        for s, r, v in self.flagged]},
                "warnings": [{"series": s, "message": m} for s, m in self.warnings]}


class IngestFailed(RuntimeError):
    """``ingest(strict=True)`` found rejected or incomplete series."""


def ingest(paths, db, manifest=None, jobs: int = 1, force: bool = False,
           store_volume: bool = True, segment: bool = True, params: dict | None = None,
           progress: bool = True, lock_timeout: float = 2.0, on_outcome=None,
           strict: bool = False, *, cluster: str | None = None, scheduler: str | None = None,
           shared_storage: bool = True, update_metadata: bool = False) -> IngestSummary:
    """Ingest every DICOM series under ``paths`` into the database ``db``.

    Parameters
    ----------
    paths : path or list of paths
        Files or folders, walked recursively; DICOM files are found by content.
    db : Database or path
        Target database (created if a new path).
    manifest : path, optional
        CSV or JSON manifest (schemas/manifest.json); its fields win over DICOM tags.
    jobs : int
        Local worker processes; 1 runs in this process. From a script, call ``ingest(jobs>1)``
        under ``if __name__ == "__main__":`` (the worker processes import the script).
    force : bool
        Re-ingest series already stored (replacing their records).
    store_volume : bool
        Keep the gray-value volume in the record (``--no-volume`` keeps geometry, labels, meshes).
    segment : bool
        Run segmentation, tooth separation and meshing.
    params : dict, optional
        Per stage parameters: ``{"read": {"max_voxels": N}, "segment": {...}, "teeth": {...},
        "mesh": {...}}``; checked before any work, saved in each record's provenance.
    progress : bool
        tqdm progress bar on stderr.
    lock_timeout : float
        Seconds to wait for another writer before raising DatabaseBusy.
    on_outcome : callable(status, series, detail), optional
        Called as each series finishes: ("stored", series, record_id) once its record is on disk,
        ("incomplete", series, record_id) when stored with a failed stage, or ("rejected", series,
        reason).
    strict : bool
        Raise :class:`IngestFailed` after the batch when a series was rejected or incomplete
        (the other series are stored either way).
    cluster : str, optional
        ``"local:N"``: run the series on a Dask LocalCluster of N worker processes.
    scheduler : str, optional
        Address (``tcp://host:port``) or scheduler file of a running Dask cluster.
    shared_storage : bool
        With a Dask cluster: the workers see the database folder at the same path and write their
        record files there themselves (temp + fsync + rename). False: they hand each record back
        and this process writes it. The input folders must be visible to the workers either way;
        both are checked on every worker before any series runs.
    update_metadata : bool
        For series already stored: rewrite their catalogued fields from the manifest (subject,
        age, gender, race, repair, jaw, specimen kind, tooth types) without recomputing anything.
        Without it, a manifest that disagrees with stored records is reported as a warning.

    Returns
    -------
    IngestSummary
    """
    from .deid import hash_uid
    from .execution import Execution, in_worker_import
    from .manifest import read_manifest

    if isinstance(paths, (str, Path)):
        paths = [paths]
    if jobs < 1:
        raise ValueError(f"ingest: jobs must be >= 1, got {jobs}")
    if in_worker_import():
        # a spawn-started worker is importing the caller's script: an unguarded ingest() there
        # would start a batch of its own in every worker
        raise RuntimeError("dentdb.ingest() ran while a worker process imported your script: put "
                           "the call under `if __name__ == \"__main__\":` (or use jobs=1)")
    params = check_params(params)
    database = db if isinstance(db, _store.Database) else _store.open(db)
    execution = Execution(jobs=jobs, cluster=cluster, scheduler=scheduler,
                          shared_paths=tuple(str(Path(p).resolve()) for p in [*paths, database.root])
                          if shared_storage else tuple(str(Path(p).resolve()) for p in paths))
    manifest_obj = read_manifest(manifest) if manifest is not None else None
    summary = IngestSummary()

    with database.lock(timeout=lock_timeout):
        tasks: list[SeriesTask] = []
        found = _discover(paths, progress)
        stale: list = []  # (series, record_id, manifest row) of series already stored
        per_folder = Counter(ref.folder for ref, _ in found if ref.series_uid is not None)
        for ref, root in found:
            series = _series_name(ref, root, several_in_folder=per_folder[ref.folder] > 1)
            # ref.key is the SeriesInstanceUID (plus #part when one UID holds several stacks).
            record_id = hash_uid(ref.key, database.salt)
            row = (manifest_obj.match(ref.series_uid, _relative(ref.folder, root))
                   if manifest_obj else None)
            if record_id in database and not force:
                summary.skipped.append((series, record_id))
                if row is not None:
                    stale.append((series, record_id, row))
                continue
            tasks.append(SeriesTask(ref=ref, series=series,
                                    record_path=str(database.record_path(record_id)),
                                    record_id=record_id, salt=database.salt, manifest_row=row,
                                    store_volume=store_volume, segment=segment, params=params,
                                    write_record=shared_storage or not execution.distributed))
        _reject_duplicates(tasks, summary)
        _apply_manifest_to_stored(database, stale, update_metadata, summary)
        if manifest_obj is not None and manifest_obj.unmatched_rows():
            rows = ", ".join(str(n) for n in manifest_obj.unmatched_rows())
            summary.warnings.append((str(manifest), f"rows {rows} matched no series"))
        try:
            _run_all(tasks, execution, summary, database, progress, on_outcome)
        finally:
            database.refresh_catalog(write=True, as_frame=False)
            _append_log(database, summary)
    for part in (summary.stored, summary.rejected, summary.incomplete, summary.flagged):
        part.sort(key=lambda s: s[0])
    if strict and not summary.ok:
        raise IngestFailed(f"ingest: {summary.line()}; first problem: "
                           f"{(summary.rejected or summary.incomplete)[0]}")
    return summary


#: Where each stage's parameters are defined: its function's keywords, or its DEFAULT_PARAMS.
_STAGE_DEFAULTS = {"segment": "dentdb.segment", "teeth": "dentdb.teeth", "mesh": "dentdb.mesh"}


def _known_params(stage: str) -> list[str]:
    import importlib

    if stage == "read":
        from .dicom import read_series

        return [name for name in inspect.signature(read_series).parameters if name != "ref"]
    return list(importlib.import_module(_STAGE_DEFAULTS[stage]).DEFAULT_PARAMS)


def check_params(params: dict | None) -> dict:
    """Per-stage parameters with every stage and name checked, before any series is read.

    Only the stages given are looked up (a stage's module loads meshing and imaging libraries
    that an ingest without segmentation never needs).

    Raises
    ------
    ValueError
        Naming the unknown stage or parameter and the known ones.
    """
    checked = {stage: {} for stage in STAGES}
    for stage, values in (params or {}).items():
        if stage not in STAGES:
            raise ValueError(f"params: unknown stage {stage!r}; stages: {', '.join(STAGES)}")
        if not values:
            continue
        known = _known_params(stage)
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise ValueError(f"params: unknown {stage} parameter {unknown[0]!r}; known: "
                             f"{', '.join(sorted(known))}")
        checked[stage] = dict(values)
    return checked


# ------------------------------------------------------------------------------------------------
# planning: which series, named how


def _discover(paths, progress: bool) -> list[tuple[object, Path]]:
    """(SeriesRef, ingest root) for every series under ``paths``."""
    from tqdm import tqdm

    from .dicom import discover_series

    found = []
    for p in paths:
        root = Path(p)
        if not root.exists():
            raise FileNotFoundError(f"ingest: {root} does not exist")
        with tqdm(desc=f"scan {root.name or root}", unit="file", file=sys.stderr,
                  disable=not progress, leave=False) as bar:
            def advance(done, total):
                bar.total = total
                bar.update(done - bar.n)

            refs = discover_series([root], progress=advance)
        found.extend((ref, root if root.is_dir() else root.parent) for ref in refs)
    return found


def _relative(path: Path, root: Path) -> str:
    """``path`` relative to the ingest root, '/'-separated ('' for the root itself)."""
    try:  # absolute, not resolved: a series linked in from elsewhere keeps its name here
        rel = Path(os.path.abspath(path)).relative_to(os.path.abspath(root)).as_posix()
    except ValueError:
        return Path(path).as_posix()
    return "" if rel == "." else rel


def _series_name(ref, root: Path, several_in_folder: bool = False) -> str:
    """A series named for messages by its folder (and, where a folder holds several series, its
    SeriesNumber and description), or an unidentified file by its path; never by a UID or a
    patient name."""
    if ref.series_uid is None and getattr(ref, "unidentified_file", None):
        return _relative(ref.unidentified_file, root)
    label = _relative(ref.folder, root) or Path(os.path.abspath(root)).name
    if several_in_folder:
        if ref.number:
            label += f" series {ref.number}"
        if ref.description:
            label += f" '{ref.description[:40]}'"
    return f"{label} part {ref.part}" if ref.part else label


#: The database folder's log of what each ingest did not store, with every problem in full.
INGEST_LOG = "ingest.log"


def _append_log(database, summary: IngestSummary) -> None:
    if not (summary.rejected or summary.incomplete or summary.flagged):
        return
    lines = [f"# ingest {_store.now()}: {summary.line()}"]
    for series, reason in summary.rejected:
        lines.append(f"rejected\t{series}\t{reason}")
        lines.extend(f"\t\t{problem}" for problem in summary.problems.get(series, []))
    lines.extend(f"incomplete\t{s}\t{record_id}\t{why}" for s, record_id, why in summary.incomplete)
    lines.extend(f"qc {verdict}\t{s}\t{record_id}" for s, record_id, verdict in summary.flagged)
    with open(database.root / INGEST_LOG, "a", encoding="utf-8") as fh:  # a log, appended
        fh.write("\n".join(lines) + "\n")


def _apply_manifest_to_stored(database, stale: list, update: bool, summary: IngestSummary) -> None:
    """Compare the manifest rows of already stored series with their records: rewrite the
    catalogued fields that differ (``update``), or say that they differ."""
    differing = []
    for series, record_id, row in stale:
        meta = database.record(record_id).meta
        changes = _manifest_changes(meta, row, database.salt)
        if not changes:
            continue
        if update:
            database.set_meta(record_id, {**meta, **changes})
            summary.updated.append((series, record_id, sorted(changes)))
        else:
            differing.append(series)
    if differing:
        summary.warnings.append((
            f"{len(differing)} stored series",
            f"the manifest differs from their catalogued fields ({', '.join(differing[:3])}"
            f"{', ...' if len(differing) > 3 else ''}): --update-metadata rewrites those fields, "
            "--force re-ingests"))


def _manifest_changes(meta: dict, row: dict, salt: bytes) -> dict:
    """The catalogued fields a manifest row sets to another value than ``meta`` has."""
    from .deid import pseudonym
    from .metadata import SUBJECT_FIELDS

    wanted = {name: row[name] for name in SUBJECT_FIELDS if row.get(name) is not None}
    if row.get("subject"):
        wanted["subject"] = pseudonym(str(row["subject"]), salt)
    changes = {k: v for k, v in wanted.items() if json_safe(meta.get(k)) != json_safe(v)}
    if "specimen_kind" in changes or ("specimen_kind" in wanted and
                                      meta.get("specimen_kind_source") != "manifest"):
        changes.update(specimen_kind=wanted["specimen_kind"], specimen_kind_source="manifest")
    return changes


def _reject_duplicates(tasks: list[SeriesTask], summary: IngestSummary) -> None:
    """Two series with one SeriesInstanceUID (e.g. the same folder given twice): keep the first."""
    seen: dict[str, str] = {}
    for task in list(tasks):
        if task.record_id in seen:
            tasks.remove(task)
            summary.rejected.append((task.series, f"same SeriesInstanceUID as {seen[task.record_id]}"))
        else:
            seen[task.record_id] = task.series


# ------------------------------------------------------------------------------------------------
# running the tasks: in this process or in a process pool


def _run_all(tasks: list[SeriesTask], execution, summary: IngestSummary, database, progress: bool,
             on_outcome) -> None:
    from tqdm import tqdm

    from .execution import WorkerDied, run_tasks

    bar = tqdm(total=len(tasks), unit="series", desc="ingest", file=sys.stderr,
               disable=not progress or not tasks)
    if execution.distributed or execution.jobs > 1:
        # the largest series first: one started last would run alone while the other workers idle
        tasks = sorted(tasks, key=lambda task: -task.ref.declared_voxels)
    last_refresh = time.monotonic()
    try:
        for task, result in run_tasks(ingest_series, tasks, execution,
                                      announce=lambda text: bar.write(text, file=sys.stderr)):
            if isinstance(result, WorkerDied):
                result = SeriesOutcome("rejected", task.series, str(result))
            elif isinstance(result, BaseException):
                result = SeriesOutcome("rejected", task.series,
                                       f"worker failed: {first_line(result)}")
            elif result.content is not None:  # the worker handed the record back: write it here
                result = _write_returned(task, result)
            _record_outcome(result, summary, bar, on_outcome)
            if time.monotonic() - last_refresh > CATALOG_REFRESH_SECONDS:
                database.refresh_catalog(write=True, as_frame=False)
                last_refresh = time.monotonic()
    finally:
        bar.close()


def _write_returned(task: SeriesTask, outcome: SeriesOutcome) -> SeriesOutcome:
    try:
        _store.write_record_file(Path(task.record_path), outcome.content)
    except Exception as exc:  # noqa: BLE001 - named and reported, the batch goes on
        return SeriesOutcome("rejected", task.series, f"store failed: {first_line(exc)}",
                             outcome.warnings)
    outcome.content = None
    return outcome


def _record_outcome(outcome: SeriesOutcome, summary: IngestSummary, bar, on_outcome) -> None:
    if on_outcome is not None:
        on_outcome(outcome.status, outcome.series, outcome.detail)
    summary.warnings.extend((outcome.series, w) for w in outcome.warnings)
    if outcome.status in ("stored", "incomplete"):
        summary.stored.append((outcome.series, outcome.detail))
    if outcome.status == "stored" and outcome.qc in ("warn", "fail"):
        summary.flagged.append((outcome.series, outcome.detail, outcome.qc))
    if outcome.status == "incomplete":
        summary.incomplete.append((outcome.series, outcome.detail, outcome.failure))
    elif outcome.status == "rejected":
        summary.rejected.append((outcome.series, outcome.detail))
        if outcome.problems:
            summary.problems[outcome.series] = list(outcome.problems)
    if bar is not None:
        if outcome.status != "stored":
            problem = outcome.failure if outcome.status == "incomplete" else outcome.detail
            verb = "stored without analysis" if outcome.status == "incomplete" else "rejected"
            bar.write(f"{verb}: {outcome.series}: {problem}", file=sys.stderr)
        bar.update(1)


# ------------------------------------------------------------------------------------------------
# one series


@dataclass
class SeriesTask:
    """Everything the work on one series needs (picklable, so it can run in any process).

    Attributes
    ----------
    ref : dentdb.dicom.SeriesRef
        The discovered series (its files and header facts).
    series : str
        Name for messages: the series folder relative to its ingest root.
    record_path, record_id : str
        Where the record file goes, and its id (salted hash of the SeriesInstanceUID).
    salt : bytes
        The database salt (pseudonyms, UID hashes).
    manifest_row : dict or None
        The manifest row matched to the series.
    store_volume, segment : bool
        Keep the gray values; run the analysis stages.
    params : dict
        Per-stage parameters (:func:`check_params`).
    write_record : bool
        Write the record file (True), or hand its content back in the outcome (False: workers
        without shared storage).
    """

    ref: object
    series: str
    record_path: str
    record_id: str
    salt: bytes
    manifest_row: dict | None
    store_volume: bool
    segment: bool
    params: dict
    write_record: bool = True


@dataclass
class SeriesOutcome:
    """What :func:`ingest_series` did: ``status`` "stored", "incomplete" (stored, a later stage
    failed: ``failure``) or "rejected"; ``detail`` is the record id, or the rejection reason;
    ``qc`` the quality verdict of a segmented record; ``content`` the record itself when the
    task was asked to hand it back instead of writing it; ``problems`` every problem behind a
    rejection (its reason is their one-line summary)."""

    status: str
    series: str
    detail: str
    warnings: list = field(default_factory=list)
    failure: str | None = None
    qc: str | None = None
    content: object = None  # the record, when the task does not write it itself
    problems: list = field(default_factory=list)  # every problem behind a rejection


class StageFailed(Exception):
    """A stage of one series failed; ``stage`` names it ("read", "metadata", "segmentation",
    "tooth separation", "meshing", "store"), ``reason`` says why in one short line and
    ``detail`` lists every problem behind it (e.g. one per defective file)."""

    def __init__(self, stage: str, reason: str, detail: list | None = None):
        super().__init__(f"{stage} failed: {reason}")
        self.stage, self.reason, self.detail = stage, reason, list(detail or [])

    def __reduce__(self):  # picklable across worker processes despite the three-argument init
        return (StageFailed, (self.stage, self.reason, self.detail))


@dataclass
class Analysis:
    """What the analysis stages made of one volume (:func:`analyse_volume`).

    Attributes
    ----------
    labels : ndarray of uint8
        ``dentdb.labels`` codes.
    instances : ndarray of uint16
        Tooth instances (0 = none).
    segmentation : dict
        The fitted mixture as stored (``Segmentation.to_record()``).
    teeth : list of dict
        Per tooth facts (``split_teeth``).
    meshes : dict
        name -> trimesh.Trimesh (LPS mm), or ``(vertices float32, faces int32)`` when compacted.
    params : dict
        ``{"segment": ..., "teeth": ..., "mesh": ...}``: every parameter used, defaults included.
    quality : dentdb.qc.QualityReport
        The quality checks of the result.
    fields : dict
        The catalogued fields the analysis produced (n_teeth, qc, qc_reasons, and an inferred
        specimen_kind with its source), for the record's metadata.
    costs : dict
        Per stage wall time, CPU time and peak memory (:class:`dentdb.memory.measured`).
    """

    labels: np.ndarray
    instances: np.ndarray
    segmentation: dict
    teeth: list
    meshes: dict
    params: dict
    quality: object
    fields: dict
    costs: dict


def ingest_series(task: SeriesTask) -> SeriesOutcome:
    """Read, describe, analyse and store one series; never raises, so the batch goes on.

    A failed read or metadata stage rejects the series. A failed analysis stage (segmentation,
    tooth separation, meshing) still stores the record, with its volume, metadata and the failed
    stage and reason under ``provenance["failed_stage"]``.
    """
    warnings: list[str] = []
    try:
        costs: dict = {}
        with measured(costs, "read"):
            series = _read(task)
        meta, source, warnings = _describe(task, series)
        # of the volume as read (analysis may hold its values in another type afterwards)
        read_hash = input_hash(series.volume)
        analysis, failure = None, None
        if task.segment:
            try:
                analysis = analyse_volume(series.volume, meta, task.params, compact_volume=True,
                                          compact_meshes=True)
                costs.update(analysis.costs)
                meta.update(analysis.fields)
            except StageFailed as exc:
                failure = exc
                meta.update(qc="fail", qc_reasons=[f"fail: {exc}"])
        content = _record_content(task, series, meta, source, analysis, failure, costs, read_hash)
        if task.write_record:
            try:
                _store.write_record_file(Path(task.record_path), content)
            except Exception as exc:  # noqa: BLE001 - named and reported, the batch goes on
                raise StageFailed("store", first_line(exc)) from None
    except StageFailed as exc:
        return SeriesOutcome("rejected", task.series, str(exc), warnings, problems=exc.detail)
    handed_back = None if task.write_record else content
    if failure is not None:
        return SeriesOutcome("incomplete", task.series, task.record_id, warnings, str(failure),
                             content=handed_back)
    flags = meta.get("qc_reasons") or []
    return SeriesOutcome("stored", task.series, task.record_id, warnings + [f"qc {r}" for r in flags],
                         qc=meta.get("qc"), content=handed_back)


def _read(task: SeriesTask):
    from .dicom import SeriesRejected, read_series

    try:
        # as the record stores it (int16 for CT): no float32 volume through the analysis
        return read_series(task.ref, **{"as_stored": True, **task.params.get("read", {})})
    except SeriesRejected as exc:
        raise StageFailed("read", exc.reason, detail=exc.detail) from None
    except MemoryError:
        raise StageFailed("read", "out of memory") from None
    except Exception as exc:  # noqa: BLE001 - one bad series must not stop the batch
        raise StageFailed("read", first_line(exc)) from None


def _describe(task: SeriesTask, series) -> tuple[dict, dict, list[str]]:
    """The record's catalogued fields (subject + series facts), its scrubbed source header and
    the metadata warnings."""
    from .deid import scrub_header
    from .metadata import subject_metadata, validate

    try:
        # The instance UIDs sit among the header facts; the subject stage hashes the study's.
        tags = {k: series.header[k] for k in ("StudyInstanceUID", "SeriesInstanceUID")
                if k in series.header}
        tags.update(series.subject_tags)
        subject, warnings = subject_metadata(tags, task.manifest_row, task.salt)
        meta = {**subject, **_series_meta(series, task.record_id)}
        if "specimen_kind" in subject:
            meta["specimen_kind_source"] = "manifest"
        meta = validate(meta, "subject", where=f"series {task.series}")
        source = scrub_header(series.header, salt=task.salt, subject_tags=series.subject_tags)
    except Exception as exc:  # noqa: BLE001 - named and reported, the batch goes on
        raise StageFailed("metadata", first_line(exc)) from None
    return meta, source, warnings


def analyse_volume(volume, meta: dict, params: dict, compact_volume: bool = False,
                   compact_meshes: bool = False) -> Analysis:
    """Segmentation, tooth separation and meshes of one volume.

    Parameters
    ----------
    volume : Volume
    meta : dict
        Catalogued fields (read, not changed); ``specimen_kind`` picks the tissue classes and
        ``tooth_types`` names the teeth when given (the stage parameters win over both). Without
        a kind, segmentation infers it from the image: ``Analysis.fields`` then holds it, with
        ``specimen_kind_source = "image"`` (the evidence is in the segment parameters,
        ``specimen_kind_inferred``).
    params : dict
        Per-stage parameters ``{"segment": ..., "teeth": ..., "mesh": ...}``.
    compact_volume : bool
        Hold ``volume.array`` as the record stores it (int16 when every value is an integer in
        its range, :func:`dentdb.record.stored_volume_dtype`) from the start: the same values in
        half the bytes through segmentation, tooth separation, meshing and writing.
        ``volume.array`` is replaced: for a caller that owns the volume (ingest does).
    compact_meshes : bool
        Hold the meshes as the record stores them, ``(vertices float32, faces int32)`` instead of
        trimesh meshes, from the moment each is made (:func:`dentdb.mesh.build_meshes`
        ``as_stored``): half the bytes through meshing, the quality checks and writing.

    Raises
    ------
    StageFailed
        Naming the stage that failed ("segmentation", "tooth separation", "meshing").
    """
    from .mesh import build_meshes
    from .qc import check_segmentation
    from .segment import segment_volume
    from .teeth import split_teeth

    freeze_long_lived_objects()
    costs: dict = {}
    seg_params = dict(params.get("segment") or {})
    if meta.get("specimen_kind"):  # the manifest wins; without it the image decides
        seg_params.setdefault("specimen_kind", meta["specimen_kind"])
    teeth_params = dict(params.get("teeth") or {})
    if meta.get("tooth_types"):  # names the instances when the count matches
        teeth_params.setdefault("tooth_types", list(meta["tooth_types"]))
    with _stage("segmentation"), measured(costs, "segment"):
        if compact_volume:  # segmentation reads int16 as it is: no float32 volume beside it
            volume.array = as_stored(volume.array)
        seg = segment_volume(volume, seg_params)
    fields: dict = {}
    if seg.params.get("specimen_kind_inferred"):
        # catalogued as the kind; seg.params["specimen_kind_inferred"] says it was inferred, and why
        fields.update(specimen_kind=seg.params["specimen_kind"], specimen_kind_source="image")
    with _stage("tooth separation"), measured(costs, "teeth"):
        instances, teeth, teeth_used = split_teeth(seg.labels, volume, teeth_params)
    with _stage("meshing"), measured(costs, "mesh"):
        meshes, mesh_used = build_meshes(seg.labels, instances, volume, params.get("mesh"), as_stored=compact_meshes)
    with _stage("quality checks"), measured(costs, "qc"):
        quality = check_segmentation(seg.labels, instances, teeth, volume,
                                     segmentation=seg.to_record(),
                                     specimen_kind=seg.params.get("specimen_kind"),
                                     expected_tooth_types=meta.get("tooth_types"))
    fields.update(n_teeth=len(teeth), qc=quality.verdict, qc_reasons=list(quality.reasons))
    return Analysis(labels=seg.labels, instances=instances, segmentation=seg.to_record(),
                    teeth=json_safe(teeth), meshes=meshes,
                    params={"segment": json_safe(seg.params), "teeth": json_safe(teeth_used),
                            "mesh": json_safe(mesh_used)},
                    quality=quality, fields=fields, costs=costs)


def _record_content(task: SeriesTask, series, meta: dict, source: dict,
                    analysis: Analysis | None, failure: StageFailed | None, costs: dict, read_hash: str):
    from .deid import DEIDENTIFICATION

    volume = series.volume
    parameters = {"read": series.params, "store_volume": task.store_volume,
                  "segmented": analysis is not None,
                  **(analysis.params if analysis is not None else {})}
    provenance = {"dentdb_version": __version__, "input_hash": read_hash,
                  "parameters": parameters, "time": _store.now(), "costs": costs,
                  "deidentification": DEIDENTIFICATION,
                  "series_uid_hash": task.record_id, "source": source}
    if analysis is not None:
        provenance["qc"] = json_safe(analysis.quality.measures)
    if failure is not None:
        provenance["failed_stage"] = {"stage": failure.stage, "reason": failure.reason}
        # what the failed analysis would have used, so a re-run can start from it
        provenance["parameters"].update({k: task.params.get(k, {}) for k in ("segment", "teeth", "mesh")})
    if "study" in meta:
        provenance["study_uid_hash"] = meta["study"]
    if task.ref.files:
        provenance["n_files"] = len(task.ref.files)
    return _store.RecordContent(
        record_id=task.record_id, meta=meta, provenance=provenance,
        spacing=volume.spacing, origin=volume.origin, direction=volume.direction,
        shape=volume.shape, volume=volume.array if task.store_volume else None,
        labels=analysis.labels if analysis else None,
        instances=analysis.instances if analysis else None,
        segmentation=analysis.segmentation if analysis else None,
        meshes=analysis.meshes if analysis else {}, teeth=analysis.teeth if analysis else [])


# ------------------------------------------------------------------------------------------------
# re-running the analysis of stored records

#: Catalogued fields that the analysis stages produce (replaced when they are re-run).
ANALYSIS_FIELDS = ("n_teeth", "qc", "qc_reasons")


def reanalyse_record(db, record_id: str, params: dict | None = None,
                     lock_timeout: float = 2.0) -> SeriesOutcome:
    """Re-run segmentation, tooth separation, meshing and quality checks on a stored record.

    For records whose analysis failed, or to try other parameters: the stored volume (the values
    the ingest read, exactly) and the catalogued metadata are the input; labels, instances,
    meshes, teeth, the quality verdict and the parameters and costs of these stages are replaced
    in one atomic rewrite of the record; everything else (metadata, landmarks, the read stage's
    provenance) is kept.

    Parameters
    ----------
    db : Database or path
    record_id : str
        Id or unique prefix.
    params : dict, optional
        ``{"segment": ..., "teeth": ..., "mesh": ...}`` overrides of the stage defaults (the
        defaults, not the record's earlier parameters, are the base: the new provenance lists
        every value used).
    lock_timeout : float
        Seconds to wait for another writer.

    Returns
    -------
    SeriesOutcome
        "stored" (``qc`` set) or "incomplete" (``failure`` names the stage that failed again).

    Raises
    ------
    LookupError
        The record was stored without its volume (``--no-volume``): re-ingest it instead.
    ValueError
        An unknown stage or parameter name, or a "read" parameter (reading is not re-run).
    """
    params = check_params(params)
    if params["read"]:
        raise ValueError("reanalyse: reading is not re-run; re-ingest with --force to change "
                         f"read parameters ({', '.join(params['read'])})")
    database = db if isinstance(db, _store.Database) else _store.open(db, create=False)
    record = database.record(record_id)
    if not record.has_volume:
        raise LookupError(f"record {record.record_id} was stored without its volume "
                          "(--no-volume): re-ingest the series to analyse it")
    meta = {k: v for k, v in record.meta.items() if k not in ANALYSIS_FIELDS}
    if meta.get("specimen_kind_source") == "image":  # inferred before: inferred again
        meta = {k: v for k, v in meta.items() if k not in ("specimen_kind", "specimen_kind_source")}
    costs = {k: v for k, v in (record.provenance.get("costs") or {}).items() if k == "read"}
    volume = record.volume()
    try:
        analysis, failure = analyse_volume(volume, meta, params, compact_meshes=True), None
        costs.update(analysis.costs)
        meta.update(analysis.fields)
    except StageFailed as exc:
        analysis, failure = None, exc
        meta.update(qc="fail", qc_reasons=[f"fail: {exc}"])
    provenance = {k: v for k, v in record.provenance.items() if k not in ("qc", "failed_stage")}
    kept = {k: v for k, v in (provenance.get("parameters") or {}).items()
            if k in ("read", "store_volume")}
    provenance.update(dentdb_version=__version__, time=_store.now(), costs=costs,
                      parameters={**kept, "segmented": analysis is not None,
                                  **(analysis.params if analysis is not None else
                                     {k: params[k] for k in ("segment", "teeth", "mesh")})})
    if analysis is not None:
        provenance["qc"] = json_safe(analysis.quality.measures)
    else:
        provenance["failed_stage"] = {"stage": failure.stage, "reason": failure.reason}
    g = record.geometry
    content = _store.RecordContent(
        record_id=record.record_id, meta=meta, provenance=provenance, spacing=g["spacing"],
        origin=g["origin"], direction=g["direction"], shape=g["shape"], volume=volume.array,
        labels=analysis.labels if analysis else None,
        instances=analysis.instances if analysis else None,
        segmentation=analysis.segmentation if analysis else None,
        meshes=analysis.meshes if analysis else {}, teeth=analysis.teeth if analysis else [],
        landmarks=dict(record.landmarks))
    with database.lock(timeout=lock_timeout):
        database.write_record(content, force=True)
        database.refresh_catalog(write=True, as_frame=False)
    if failure is not None:
        return SeriesOutcome("incomplete", record.record_id, record.record_id, failure=str(failure))
    return SeriesOutcome("stored", record.record_id, record.record_id, qc=meta["qc"])


# ------------------------------------------------------------------------------------------------
# helpers


def input_hash(volume) -> str:
    """sha256 over the voxel values (as float32, C order) and the geometry: the same image gives
    the same hash whatever its file names, file order, transfer syntax or the array's type."""
    from .arrays import slabs

    h = hashlib.sha256()
    array = volume.array
    h.update(json.dumps({"shape": list(array.shape), "spacing": list(volume.spacing),
                         "origin": list(volume.origin),
                         "direction": np.asarray(volume.direction).round(12).tolist()}).encode())
    for slab in slabs(array.shape):  # float32 slab by slab: no volume-sized copy
        h.update(memoryview(np.ascontiguousarray(array[slab], dtype=np.float32)).cast("B"))
    return h.hexdigest()


def as_stored(array: np.ndarray) -> np.ndarray:
    """The gray values in the type a record stores them in (:func:`dentdb.record.stored_volume_dtype`):
    the array itself when it has that type already (numpy casts element by element: the copy is
    the only new array)."""
    from .record import stored_volume_dtype

    return array.astype(stored_volume_dtype(array), copy=False)


def _series_meta(series, record_id: str) -> dict:
    """Catalogued series facts of schemas/subject.json that come from the image, not the subject."""
    header, volume = series.header, series.volume
    meta = {"record_id": record_id,
            "modality": header.get("Modality"),
            "manufacturer": header.get("Manufacturer") or None,
            "manufacturer_model": header.get("ManufacturerModelName") or None,
            "spacing_mm": [float(s) for s in volume.spacing],
            "voxel_mm": float(max(volume.spacing)),
            "shape": [int(s) for s in volume.shape],
            "enhanced": header.get("SOPClassUID") == ENHANCED_CT_IMAGE_STORAGE}
    return {k: v for k, v in meta.items() if v is not None}


class _stage:
    """``with _stage("meshing"):`` turns any failure inside into ``StageFailed("meshing", ...)``."""

    def __init__(self, name: str):
        self.name = name

    def __enter__(self):
        return self

    def __exit__(self, kind, exc, tb):
        if exc is None or isinstance(exc, (StageFailed, KeyboardInterrupt, SystemExit)):
            return False
        reason = "out of memory" if isinstance(exc, MemoryError) else first_line(exc)
        raise StageFailed(self.name, reason) from None
