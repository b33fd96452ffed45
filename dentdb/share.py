"""Releases: a selection of a database as one file for collaborators (``dentdb share``).

A release holds the selected records, their catalogue rows (each record's provenance is inside its
record file), a manifest with the SHA-256 and size of every member, the dentdb version and a
release id. It never holds the database's salt, nor anything else computed from it other than the
pseudonyms and hashed ids themselves (HMAC outputs, which cannot be recomputed, and so cannot be
tested against a guessed identifier, without the salt); see dentdb.keys.

Container: a zip archive (ZIP64) whose members are the record files as they are in the database.

- The record files stay byte for byte what the database holds, so a member's checksum can be
  compared with the source file's, and any zip tool (or Python's ``zipfile``) lists and extracts a
  release without dentdb.
- The manifest and catalogue are plain JSON, readable without HDF5 libraries.
- Record files are already compressed chunk by chunk inside HDF5, so the members are stored
  uncompressed (nothing to gain, and extraction is a copy).

An HDF5 container would have needed the records rewritten as groups of one big file, losing the
byte identity with the source records and making the release opaque to anything but HDF5.

Layout::

    manifest.json       {"format": "dentdb-release", "format_version", "release_id",
                         "dentdb_version", "created", "filter", "contents": {"volumes", "meshes"},
                         "records": [ids], "files": {member: {"sha256", "bytes"}}}
    catalog.json        {"columns": [the source catalogue's columns],
                         "rows": [catalogue row of each record]}
    records/<id>.h5     one record file per selected record (schemas/record.json)

The release id is the first 32 hex digits of the SHA-256 of the canonical JSON of ``files``: the
same contents give the same id, and ``dentdb verify`` recomputes it. Checksums detect damage and
edits of members; they are not a signature (whoever edits a member can rewrite the manifest too).

:class:`Release` reads a release through the API of :class:`dentdb.store.Database` (``record``,
``record_ids``, ``catalog``, ``query``, ``get_result`` ...). Records are read from a verified copy
extracted on first use into a private temporary folder, removed when the release is closed or
garbage-collected. Group results computed from a release (``dentdb align`` etc.) are stored
beside it, in ``RELEASE.results/``; the release file itself is never written.
"""
from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
import weakref
import zipfile
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Iterator

import h5py

from . import __version__, atomic
from .catalog import CatalogTable, catalog_row, fingerprint
from .params import json_default
from .record import Record, check_record_file, dumps, new_h5_file
from .store import ReadOnlyError, ResultStore, filter_catalog, resolve_record_id

if TYPE_CHECKING:  # pandas is imported when a catalogue is built, not to open a record
    import pandas as pd

__all__ = ["Release", "write_release", "verify_release", "ReleaseSummary", "VerifyReport",
           "is_release", "RELEASE_FORMAT", "RELEASE_FORMAT_VERSION"]

RELEASE_FORMAT = "dentdb-release"
RELEASE_FORMAT_VERSION = 1
MANIFEST = "manifest.json"
CATALOG = "catalog.json"
_CHUNK = 1 << 20


def _record_member(record_id: str) -> str:
    return f"records/{record_id}.h5"


def release_id_of(files: dict) -> str:
    """The release id of a manifest's ``files`` table (content-derived, see module docstring)."""
    return hashlib.sha256(dumps(files).encode()).hexdigest()[:32]


def is_release(path) -> bool:
    """Whether ``path`` is a file that looks like a release (a zip holding a manifest.json)."""
    path = Path(path)
    if not path.is_file() or not zipfile.is_zipfile(path):
        return False
    with zipfile.ZipFile(path) as zf:
        return MANIFEST in zf.namelist()


# --------------------------------------------------------------------------------------------
# writing


@dataclass
class ReleaseSummary:
    """What :func:`write_release` wrote: the file, its id, record count and size in bytes."""

    path: Path
    release_id: str
    n_records: int
    bytes: int


def _copy_selected_parts(source: Path, target: Path, volumes: bool, meshes: bool) -> None:
    """A record file without its volume and/or its meshes (an empty /meshes group is kept: the
    layout requires it), checked against the layout before it appears."""
    with h5py.File(source, "r") as old, new_h5_file(target, validate=check_record_file) as new:
        for key, value in old.attrs.items():
            new.attrs[key] = value
        for name in old:
            if name == "volume" and not volumes:
                continue
            if name == "meshes" and not meshes:
                group = new.create_group("meshes")
                for key, value in old["meshes"].attrs.items():
                    group.attrs[key] = value
                continue
            old.copy(old[name], new, name=name)


def _add_file(zf: zipfile.ZipFile, member: str, source: Path, when: tuple) -> dict:
    """Stream ``source`` into the zip as an uncompressed member; its manifest entry."""
    info = zipfile.ZipInfo(member, date_time=when)
    info.compress_type = zipfile.ZIP_STORED
    digest, size = hashlib.sha256(), 0
    with source.open("rb") as src, zf.open(info, "w", force_zip64=True) as dst:
        while chunk := src.read(_CHUNK):
            digest.update(chunk)
            dst.write(chunk)
            size += len(chunk)
    return {"sha256": digest.hexdigest(), "bytes": size}


def _add_bytes(zf: zipfile.ZipFile, member: str, data: bytes, when: tuple) -> dict:
    info = zipfile.ZipInfo(member, date_time=when)
    info.compress_type = zipfile.ZIP_DEFLATED
    zf.writestr(info, data)
    return {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}


def write_release(db, out, filter_text: str = "", volumes: bool = True, meshes: bool = True,
                  overwrite: bool = False) -> ReleaseSummary:
    """Write the records of ``db`` matching ``filter_text`` as the release file ``out``.

    Parameters
    ----------
    db : dentdb.store.Database or Release
        The source; it is only read (a release can be re-shared, e.g. a subset of it).
    out : path
        The release file, written atomically (dentdb.atomic).
    filter_text : str
        dentdb.query filter; empty selects every record.
    volumes, meshes : bool
        Keep the gray-value volumes / the meshes. Without them a record file is rewritten without
        those datasets; labels, teeth, landmarks, metadata and provenance are always kept.
    overwrite : bool
        Replace an existing ``out``; by default an existing file is an error.

    Returns
    -------
    ReleaseSummary

    Raises
    ------
    dentdb.query.FilterError
        For a bad filter. ValueError when it selects no record; FileExistsError for an existing
        ``out`` (without ``overwrite``) or one inside the database folder.
    """
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: exists; choose another name (or --force to replace it)")
    source_root = Path(db.root).resolve()
    if source_root.is_dir() and source_root in out.resolve().parents:
        raise FileExistsError(f"{out}: inside the database folder {db.root}; a release goes elsewhere")
    selected = db.query(filter_text)
    record_ids = sorted(selected["record_id"].astype(str))
    if not record_ids:
        raise ValueError(f"{db.root}: the filter {filter_text!r} selects no record; nothing to share")
    created = datetime.now(timezone.utc)
    when = created.timetuple()[:6]
    files: dict[str, dict] = {}
    rows = []
    with tempfile.TemporaryDirectory(prefix="dentdb-share-") as scratch, \
            atomic.atomic_path(out) as tmp, \
            zipfile.ZipFile(tmp, "w", allowZip64=True) as zf:
        for record_id in record_ids:
            member = _record_member(record_id)
            if volumes and meshes:
                source = db.record(record_id).path
                # Record files are replaced, never changed, by a forced re-ingest: a file whose
                # fingerprint is the same before and after the copy was copied whole and
                # consistent with the catalogue row read from it.
                before = fingerprint(source)
                row = catalog_row(Record(source))
                files[member] = _add_file(zf, member, source, when)
                if fingerprint(source) != before:
                    raise RuntimeError(f"{source}: replaced while being shared (an ingest --force "
                                       "is running?); share again when it is done")
            else:
                part = Path(scratch) / f"{record_id}.h5"
                _copy_selected_parts(db.record(record_id).path, part, volumes, meshes)
                row = catalog_row(Record(part))
                files[member] = _add_file(zf, member, part, when)
                part.unlink()
            rows.append(row)
        # The source's columns, in its order, so that a query lists the same columns on both.
        columns = list(selected.columns) + sorted({k for row in rows for k in row} - set(selected.columns))
        catalog_text = json.dumps({"columns": columns, "rows": rows}, default=json_default,
                                  allow_nan=True)
        files[CATALOG] = _add_bytes(zf, CATALOG, (catalog_text + "\n").encode(), when)
        release_id = release_id_of(files)
        manifest = {"format": RELEASE_FORMAT, "format_version": RELEASE_FORMAT_VERSION,
                    "release_id": release_id, "dentdb_version": __version__,
                    "created": created.isoformat(timespec="seconds"), "filter": filter_text,
                    "contents": {"volumes": volumes, "meshes": meshes},
                    "records": record_ids, "files": files}
        _add_bytes(zf, MANIFEST, (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode(), when)
    return ReleaseSummary(out, release_id, len(record_ids), out.stat().st_size)


# --------------------------------------------------------------------------------------------
# verifying


@dataclass
class VerifyReport:
    """Outcome of :func:`verify_release`: ``problems`` is empty when the release is intact."""

    path: Path
    release_id: str | None = None
    n_records: int = 0
    n_files: int = 0
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def _read_manifest(zf: zipfile.ZipFile, path: Path) -> dict:
    try:
        manifest = json.loads(zf.read(MANIFEST))
    except KeyError:
        raise ValueError(f"{path}: not a dentdb release (no {MANIFEST} inside)") from None
    except (ValueError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: {MANIFEST} is unreadable: {exc}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != RELEASE_FORMAT:
        raise ValueError(f"{path}: not a dentdb release ({MANIFEST} has no format "
                         f"{RELEASE_FORMAT!r})")
    if manifest.get("format_version") != RELEASE_FORMAT_VERSION:
        raise ValueError(f"{path}: release format version {manifest.get('format_version')!r}; "
                         f"this dentdb reads version {RELEASE_FORMAT_VERSION}")
    return manifest


def _member_digest(zf: zipfile.ZipFile, member: str, copy_to=None) -> tuple[str, int]:
    digest, size = hashlib.sha256(), 0
    with zf.open(member) as src:
        while chunk := src.read(_CHUNK):
            digest.update(chunk)
            size += len(chunk)
            if copy_to is not None:
                copy_to.write(chunk)
    return digest.hexdigest(), size


def verify_release(path) -> VerifyReport:
    """Check every member of a release against the manifest's SHA-256 and size, that nothing was
    added or removed, that the release id matches the contents and that the catalogue lists
    exactly the records.

    Raises
    ------
    ValueError
        When ``path`` is not a release at all (not a zip, no manifest).
    """
    path = Path(path)
    report = VerifyReport(path)
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise ValueError(f"{path}: not a dentdb release ({exc})") from None
    with zf:
        manifest = _read_manifest(zf, path)
        files = manifest.get("files") or {}
        report.release_id = manifest.get("release_id")
        report.n_records = len(manifest.get("records") or [])
        problems = report.problems
        present = set(zf.namelist())
        for member in sorted(present - set(files) - {MANIFEST}):
            problems.append(f"{path}: {member}: not listed in the manifest")
        for member, expected in sorted(files.items()):
            if member not in present:
                problems.append(f"{path}: {member}: listed in the manifest but missing")
                continue
            try:
                digest, size = _member_digest(zf, member)
            except (zipfile.BadZipFile, OSError, EOFError) as exc:  # zip CRC or structure damage
                problems.append(f"{path}: {member}: unreadable ({exc})")
                continue
            report.n_files += 1
            if size != expected.get("bytes") or digest != expected.get("sha256"):
                problems.append(f"{path}: {member}: checksum differs from the manifest "
                                f"(sha256 {digest[:12]}..., {size} bytes; manifest "
                                f"{str(expected.get('sha256'))[:12]}..., {expected.get('bytes')} bytes)")
        if release_id_of(files) != report.release_id:
            problems.append(f"{path}: release id {report.release_id} does not match its contents")
        records = sorted(manifest.get("records") or [])
        members = sorted(m[len("records/"):-len(".h5")] for m in files if m.startswith("records/"))
        if records != members:
            problems.append(f"{path}: the manifest's records and record files differ")
        if CATALOG in present and not any(CATALOG in p for p in problems):
            catalogued = sorted(row.get("record_id") for row in json.loads(zf.read(CATALOG))["rows"])
            if catalogued != records:
                problems.append(f"{path}: {CATALOG} does not list exactly the release's records")
    return report


# --------------------------------------------------------------------------------------------
# reading


class Release:
    """A release opened read-only, with the reading API of :class:`dentdb.store.Database`.

    Parameters
    ----------
    path : path
        The release file (``dentdb share``).

    Attributes
    ----------
    root, path : Path
        The release file (``root`` as for a database, for messages).
    manifest : dict
        Its manifest (release id, dentdb version, contents, records, checksums).
    results : dentdb.store.ResultStore
        Group results computed from the release, stored in ``RELEASE.results/`` beside it.
    """

    read_only = True

    def __init__(self, path):
        self.path = self.root = Path(path)
        try:
            with zipfile.ZipFile(self.path) as zf:
                self.manifest = _read_manifest(zf, self.path)
                catalog_bytes = zf.read(CATALOG)
            # The catalogue answers every query: it is checked on opening (records on first read).
            if hashlib.sha256(catalog_bytes).hexdigest() != self.manifest["files"][CATALOG]["sha256"]:
                raise ValueError(f"{self.path}: {CATALOG} does not match its checksum (the release "
                                 "was damaged or altered; dentdb verify lists what)")
            catalog = json.loads(catalog_bytes)
            self._rows, self._columns = list(catalog["rows"]), list(catalog["columns"])
            self.release_id = str(self.manifest["release_id"])
            self._ids = sorted(self.manifest["records"])
        except zipfile.BadZipFile as exc:
            raise ValueError(f"{self.path}: not a dentdb database or release ({exc})") from None
        except (KeyError, TypeError, ValueError) as exc:
            if str(exc).startswith(str(self.path)):
                raise  # already one line naming the file (_read_manifest)
            raise ValueError(f"{self.path}: damaged release: {CATALOG} or {MANIFEST} lacks "
                             f"{exc}") from None
        self.results = ResultStore(self.path.with_name(self.path.name + ".results"), where=self.path)
        self.results_dir = self.results.folder
        self._extracted: dict[str, Path] = {}
        self._scratch: Path | None = None
        self._cleanup = None

    def __repr__(self) -> str:
        return f"Release({str(self.path)!r}, id={self.release_id}, records={len(self)})"

    def __enter__(self) -> "Release":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Remove the extracted record copies (records already returned keep working until then)."""
        if self._cleanup is not None:
            self._cleanup()
        self._extracted.clear()
        self._scratch = self._cleanup = None

    # -- records ------------------------------------------------------------------------------
    def record_ids(self) -> list[str]:
        return list(self._ids)

    def __len__(self) -> int:
        return len(self._ids)

    def __contains__(self, record_id: str) -> bool:
        return record_id in self._ids

    def __iter__(self) -> Iterator[Record]:
        return (self.record(i) for i in self._ids)

    def resolve(self, record: str) -> str:
        """The full id of the record named by its id or a unique prefix (KeyError if none)."""
        return resolve_record_id(self._ids, record, self.path)

    def record(self, record_id: str) -> Record:
        """The record named by ``record_id`` or a unique prefix, read from a verified copy.

        Raises
        ------
        KeyError
            When no record, or more than one, matches.
        ValueError
            When the record's bytes differ from the manifest's checksum.
        """
        record_id = self.resolve(record_id)
        if record_id not in self._extracted:
            self._extracted[record_id] = self._extract(_record_member(record_id))
        return Record(self._extracted[record_id])

    def _extract(self, member: str) -> Path:
        if self._scratch is None:
            self._scratch = Path(tempfile.mkdtemp(prefix="dentdb-release-"))
            self._cleanup = weakref.finalize(self, shutil.rmtree, self._scratch, True)
        target = self._scratch / Path(member).name
        expected = self.manifest["files"][member]
        with zipfile.ZipFile(self.path) as zf, target.open("wb") as copy:
            try:
                digest, size = _member_digest(zf, member, copy_to=copy)
            except (zipfile.BadZipFile, OSError, EOFError) as exc:
                digest, size = f"unreadable: {exc}", -1
        if digest != expected["sha256"] or size != expected["bytes"]:
            target.unlink()
            raise ValueError(f"{self.path}: {member} does not match its checksum (the release was "
                             "damaged or altered; dentdb verify lists what)")
        target.chmod(0o400)
        return target

    # -- catalog ------------------------------------------------------------------------------
    def catalog(self, as_frame: bool = True) -> pd.DataFrame | CatalogTable:
        """The catalogue rows of the release's records, as a database's catalog() gives them
        (with the source's columns: those none of the records has a value for are empty)."""
        table = CatalogTable.from_rows(self._rows, columns=self._columns)
        return table.to_frame() if as_frame else table

    def refresh_catalog(self, write: bool | None = None, as_frame: bool = True):
        """The catalogue (a release's never goes stale); ``write=True`` is refused."""
        if write:
            self._refuse("its catalogue is never rewritten")
        return self.catalog(as_frame=as_frame)

    def query(self, filter_text: str = "", as_frame: bool = True) -> pd.DataFrame | CatalogTable:
        """Catalogue rows matching ``filter_text`` (see :func:`dentdb.store.filter_catalog`)."""
        return filter_catalog(self.catalog(as_frame=as_frame), filter_text)

    # -- group results ------------------------------------------------------------------------
    def put_result(self, kind: str, name: str, arrays: dict, attrs: dict | None = None) -> Path:
        """Store a group result in ``RELEASE.results/`` (see :meth:`ResultStore.put`)."""
        return self.results.put(kind, name, arrays, dict(attrs or {}, release_id=self.release_id))

    def get_result(self, kind: str, name: str) -> tuple[dict, dict]:
        return self.results.get(kind, name)

    def list_results(self, kind: str) -> list[str]:
        return self.results.names(kind)

    # -- writes: refused ----------------------------------------------------------------------
    def _refuse(self, what: str):
        raise ReadOnlyError(f"{self.path}: a release is read-only and {what}; "
                            "writes go to a database folder")

    @property
    def salt(self) -> bytes:
        self._refuse("carries no salt, so no pseudonym or record id can be computed with it")

    def lock(self, timeout: float = 0.0):
        self._refuse("has no write lock")

    def write_record(self, content, force: bool = False) -> bool:
        self._refuse("takes no new records")

    def set_landmarks(self, record_id: str, landmarks: dict) -> None:
        self._refuse("its landmarks cannot be changed")
