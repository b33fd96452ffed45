"""Ingest: DICOM folders -> one de-identified, optionally segmented record per series.

One task per series: read (dentdb.dicom) -> subject metadata and header scrubbing
(dentdb.metadata) -> segmentation, tooth separation and meshes (dentdb.segment, dentdb.teeth,
dentdb.mesh) -> one record file written atomically by the task itself. With ``jobs > 1`` the tasks
run in a spawn-started process pool; each worker writes only its own record file and the parent,
which holds the database lock, updates the catalog. A task's result does not depend on the process
it ran in, so ``jobs=N`` stores the same records as ``jobs=1`` (only the ingest time differs).
"""
from __future__ import annotations

import hashlib
import json
import multiprocessing
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__
from . import store as _store
from .params import json_default

__all__ = ["ingest", "IngestSummary", "input_hash"]

CATALOG_REFRESH_SECONDS = 30.0  # a long batch keeps its catalog current; the records stay the truth


@dataclass
class IngestSummary:
    """What one ingest did.

    Attributes
    ----------
    stored : list of (series, record_id)
    skipped : list of (series, record_id)
        Already in the database (re-ingest without ``force``).
    rejected : list of (series, reason)
    warnings : list of (series, message)
        Metadata problems that did not stop the series (malformed age, manifest overrides, ...).
    """

    stored: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    rejected: list = field(default_factory=list)
    warnings: list = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.rejected

    def line(self) -> str:
        """One-line human summary."""
        return (f"{len(self.stored)} stored, {len(self.skipped)} skipped, "
                f"{len(self.rejected)} rejected")

    def to_dict(self) -> dict:
        return {"stored": len(self.stored), "skipped": len(self.skipped),
                "rejected": len(self.rejected),
                "records": {"stored": [{"series": s, "record_id": r} for s, r in self.stored],
                            "skipped": [{"series": s, "record_id": r} for s, r in self.skipped],
                            "rejected": [{"series": s, "reason": r} for s, r in self.rejected]},
                "warnings": [{"series": s, "message": m} for s, m in self.warnings]}


@dataclass
class _Task:
    """Everything one worker needs for one series (picklable)."""

    ref: object  # dentdb.dicom.SeriesRef
    series: str  # name for messages: the series folder relative to its ingest root
    record_path: str
    record_id: str
    salt: bytes
    manifest_row: dict | None
    store_volume: bool
    segment: bool
    params: dict


def _relative(path: Path, root: Path) -> str:
    """``path`` relative to the ingest root, '/'-separated ('' for the root itself)."""
    try:
        rel = Path(path).resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return Path(path).as_posix()
    return "" if rel == "." else rel


def _series_name(ref, root: Path) -> str:
    """A series named for messages by its folder, or an unidentified file by its path (never by a
    UID or a patient name)."""
    if ref.series_uid is None and getattr(ref, "unidentified_file", None):
        return _relative(ref.unidentified_file, root)
    label = _relative(ref.folder, root) or root.resolve().name
    return f"{label} part {ref.part}" if ref.part else label


def input_hash(volume) -> str:
    """sha256 over the voxel values and the geometry: the same image gives the same hash whatever
    its file names, file order or transfer syntax."""
    h = hashlib.sha256()
    array = np.ascontiguousarray(volume.array, dtype=np.float32)
    h.update(json.dumps({"shape": list(array.shape), "spacing": list(volume.spacing),
                         "origin": list(volume.origin),
                         "direction": np.asarray(volume.direction).round(12).tolist()}).encode())
    h.update(memoryview(array).cast("B"))
    return h.hexdigest()


ENHANCED_CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2.1"


def _series_meta(volume, record_id: str) -> dict:
    """Catalogued series facts of schemas/subject.json that come from the image, not the subject."""
    header = volume.header
    meta = {"record_id": record_id,
            "modality": header.get("Modality"),
            "manufacturer": header.get("Manufacturer") or None,
            "manufacturer_model": header.get("ManufacturerModelName") or None,
            "spacing_mm": [float(s) for s in volume.spacing],
            "voxel_mm": float(max(volume.spacing)),
            "shape": [int(s) for s in volume.shape],
            "enhanced": header.get("SOPClassUID") == ENHANCED_CT_IMAGE_STORAGE}
    return {k: v for k, v in meta.items() if v is not None}


def _json_safe(obj):
    return json.loads(json.dumps(obj, default=json_default))


def _analyse(volume, meta: dict, params: dict, stage: list) -> dict:
    """Segmentation, tooth separation and meshes: the parts of a record they produce.
    ``stage[0]`` names the step running, for the rejection message if one fails."""
    from .mesh import build_meshes
    from .segment import segment_volume
    from .teeth import split_teeth

    stage[0] = "segmentation"
    seg_params = dict(params.get("segment") or {})
    if "specimen_kind" in meta:  # picks the tissue classes to fit
        seg_params.setdefault("specimen_kind", meta["specimen_kind"])
    seg = segment_volume(volume, seg_params)
    stage[0] = "tooth separation"
    teeth_params = dict(params.get("teeth") or {})
    if meta.get("tooth_types"):  # names the instances when the count matches
        teeth_params.setdefault("tooth_types", list(meta["tooth_types"]))
    instances, teeth = split_teeth(seg.labels, volume, teeth_params)
    if teeth:
        teeth_params = teeth[0]["params"]  # the parameters used, defaults included
    stage[0] = "meshing"
    meshes, mesh_params = build_meshes(seg.labels, instances, volume, params.get("mesh"))
    segmentation = {"means": np.asarray(seg.means, float).tolist(),
                    "variances": np.asarray(seg.variances, float).tolist(),
                    "weights": np.asarray(seg.weights, float).tolist(),
                    "class_codes": np.asarray(seg.class_codes, int).tolist(),
                    "log_likelihood": float(seg.log_likelihood), "n_iter": int(seg.n_iter),
                    "converged": bool(seg.converged), "params": _json_safe(seg.params)}
    return {"labels": seg.labels, "instances": instances, "segmentation": segmentation,
            "meshes": meshes, "teeth": _json_safe([{k: v for k, v in t.items() if k != "params"}
                                                    for t in teeth]),
            "params": {"segment": _json_safe(seg.params), "teeth": _json_safe(teeth_params),
                       "mesh": _json_safe(mesh_params)}}


def _run_task(task: _Task) -> tuple:
    """Ingest one series. Returns ("stored", series, record_id, warnings) or
    ("rejected", series, reason, warnings); never raises, so the batch goes on."""
    from .dicom import SeriesRejected, read_series
    from .metadata import DEIDENTIFICATION, scrub_header, subject_metadata, validate

    stage = ["read"]  # the step running, named in a rejection
    warnings: list[str] = []
    try:
        read_params = dict(task.params.get("read") or {})
        volume = read_series(task.ref, **read_params)
        stage[0] = "metadata"
        header = dict(volume.header)
        read_params = header.pop("params", read_params)
        # The instance UIDs sit among the header facts; the subject stage hashes the study's.
        tags = {k: header[k] for k in ("StudyInstanceUID", "SeriesInstanceUID") if k in header}
        tags.update(header.get("dicom_subject") or {})
        subject, warnings = subject_metadata(tags, task.manifest_row, task.salt)
        meta = dict(subject)
        meta.update(_series_meta(volume, task.record_id))
        source = scrub_header(header, salt=task.salt)
        parts: dict = {"labels": None, "instances": None, "segmentation": None, "meshes": {},
                       "teeth": [], "params": {}}
        if task.segment:
            parts = _analyse(volume, meta, task.params, stage)
            meta["n_teeth"] = len(parts["teeth"])
        meta = validate(meta, "subject", where=f"series {task.series}")
        parameters = {"read": read_params, "store_volume": task.store_volume,
                      "segmented": task.segment, **parts["params"]}
        provenance = {"dentdb_version": __version__, "input_hash": input_hash(volume),
                      "parameters": parameters, "time": _store.now(),
                      "deidentification": DEIDENTIFICATION,
                      "series_uid_hash": task.record_id, "source": source}
        if "study" in meta:
            provenance["study_uid_hash"] = meta["study"]
        if task.ref.files:
            provenance["n_files"] = len(task.ref.files)
        stage[0] = "store"
        content = _store.RecordContent(
            record_id=task.record_id, meta=meta, provenance=provenance,
            spacing=volume.spacing, origin=volume.origin, direction=volume.direction,
            shape=volume.shape, volume=volume.array if task.store_volume else None,
            labels=parts["labels"], instances=parts["instances"],
            segmentation=parts["segmentation"], meshes=parts["meshes"], teeth=parts["teeth"])
        _store.write_record_file(Path(task.record_path), content)
    except SeriesRejected as exc:
        return ("rejected", task.series, str(getattr(exc, "reason", exc)), warnings)
    except MemoryError:
        return ("rejected", task.series, f"{stage[0]}: out of memory", warnings)
    except Exception as exc:  # noqa: BLE001 - one bad series must not stop the batch
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        return ("rejected", task.series, f"{stage[0]} failed: {message}", warnings)
    return ("stored", task.series, task.record_id, warnings)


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


def ingest(paths, db, manifest=None, jobs: int = 1, force: bool = False,
           store_volume: bool = True, segment: bool = True, params: dict | None = None,
           progress: bool = True, lock_timeout: float = 2.0, on_outcome=None) -> IngestSummary:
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
        Worker processes; 1 runs in this process.
    force : bool
        Re-ingest series already stored (replacing their records).
    store_volume : bool
        Keep the gray-value volume in the record (``--no-volume`` keeps geometry, labels, meshes).
    segment : bool
        Run segmentation, tooth separation and meshing.
    params : dict, optional
        Per stage parameters: ``{"read": {"max_voxels": N}, "segment": {...}, "teeth": {...},
        "mesh": {...}}``; all saved in each record's provenance.
    progress : bool
        tqdm progress bar on stderr.
    lock_timeout : float
        Seconds to wait for another writer before raising DatabaseBusy.
    on_outcome : callable(status, series, detail), optional
        Called as each series finishes: ("stored", series, record_id) once its record is on disk,
        or ("rejected", series, reason).

    Returns
    -------
    IngestSummary
    """
    from .metadata import hash_uid, read_manifest

    if isinstance(paths, (str, Path)):
        paths = [paths]
    if jobs < 1:
        raise ValueError(f"ingest: jobs must be >= 1, got {jobs}")
    database = db if isinstance(db, _store.Database) else _store.open(db)
    params = dict(params or {})
    params["read"] = dict(params.get("read") or {})
    manifest_obj = read_manifest(manifest) if manifest is not None else None
    summary = IngestSummary()

    with database.lock(timeout=lock_timeout):
        tasks: list[_Task] = []
        for ref, root in _discover(paths, progress):
            series = _series_name(ref, root)
            # ref.key is the SeriesInstanceUID (plus #part when one UID holds several stacks).
            record_id = hash_uid(ref.key, database.salt)
            if record_id in database and not force:
                summary.skipped.append((series, record_id))
                continue
            row = (manifest_obj.match(ref.series_uid, _relative(ref.folder, root))
                   if manifest_obj else None)
            tasks.append(_Task(ref=ref, series=series,
                               record_path=str(database.record_path(record_id)),
                               record_id=record_id, salt=database.salt, manifest_row=row,
                               store_volume=store_volume, segment=segment, params=params))
        _reject_duplicates(tasks, summary)
        if manifest_obj is not None and manifest_obj.unmatched_rows():
            rows = ", ".join(str(n) for n in manifest_obj.unmatched_rows())
            summary.warnings.append((str(manifest), f"rows {rows} matched no series"))
        try:
            _run_all(tasks, jobs, summary, database, progress, on_outcome)
        finally:
            database.refresh_catalog(write=True)
    summary.stored.sort(key=lambda s: s[0])
    summary.rejected.sort(key=lambda s: s[0])
    return summary


def _reject_duplicates(tasks: list[_Task], summary: IngestSummary) -> None:
    """Two series with one SeriesInstanceUID (e.g. the same folder given twice): keep the first."""
    seen: dict[str, str] = {}
    for task in list(tasks):
        if task.record_id in seen:
            tasks.remove(task)
            summary.rejected.append((task.series, f"same SeriesInstanceUID as {seen[task.record_id]}"))
        else:
            seen[task.record_id] = task.series


def _record_outcome(outcome: tuple, summary: IngestSummary, bar, on_outcome) -> None:
    status, series, detail, warnings = outcome
    if on_outcome is not None:
        on_outcome(status, series, detail)
    summary.warnings.extend((series, w) for w in warnings)
    if status == "stored":
        summary.stored.append((series, detail))
    else:
        summary.rejected.append((series, detail))
        if bar is not None:
            bar.write(f"rejected: {series}: {detail}", file=sys.stderr)
    if bar is not None:
        bar.update(1)


def _run_all(tasks: list[_Task], jobs: int, summary: IngestSummary, database, progress: bool,
             on_outcome):
    from tqdm import tqdm

    bar = tqdm(total=len(tasks), unit="series", desc="ingest", file=sys.stderr,
               disable=not progress or not tasks)
    last_refresh = [time.monotonic()]

    def keep_catalog_current():
        if time.monotonic() - last_refresh[0] > CATALOG_REFRESH_SECONDS:
            database.refresh_catalog(write=True)
            last_refresh[0] = time.monotonic()

    try:
        if jobs == 1 or len(tasks) <= 1:
            for task in tasks:
                _record_outcome(_run_task(task), summary, bar, on_outcome)
                keep_catalog_current()
            return
        context = multiprocessing.get_context("spawn")
        pool = ProcessPoolExecutor(max_workers=min(jobs, len(tasks)), mp_context=context)
        try:
            pending = {pool.submit(_run_task, task): task for task in tasks}
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    task = pending.pop(future)
                    try:
                        outcome = future.result()
                    except Exception as exc:  # noqa: BLE001 - a worker died (killed, OOM)
                        outcome = ("rejected", task.series, f"worker process failed: {exc}", [])
                    _record_outcome(outcome, summary, bar, on_outcome)
                keep_catalog_current()
        except BaseException:
            # Interrupted (Ctrl-C): drop the queued series instead of waiting for all of them;
            # records already renamed into place are complete and stay.
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown()
    finally:
        bar.close()

