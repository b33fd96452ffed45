"""The dentdb database: a folder of per-record HDF5 files, a catalog and group results.

Layout of a database folder::

    DB/
      dentdb.json           format marker
      salt                  32 random bytes, created once; pseudonyms and record ids depend on it
                            (absent when the key is kept outside the folder: dentdb.keys)
      lock                  fcntl lock file: one writer (ingest) at a time
      catalog.h5            one row per record, columnar; rebuilt from the records when stale
      records/<id>.h5       one HDF5 file per ingested series (layout: schemas/record.json)
      results/<kind>/<name>.h5   group results (alignments, priors, FE models, ...)

Crash safety comes from never modifying a visible file: every HDF5 file is written under a
temporary name in its destination folder (``.<name>.<pid>.<token>.tmp``), flushed, fsync'ed and
renamed over its final name with ``os.replace`` (atomic on POSIX). A process killed at any moment
leaves either the old file, the new file or a stray ``*.tmp`` that no reader lists. The records are
the truth: the catalog stores each record file's fingerprint (inode, size, mtime) and is rebuilt
from the records that changed whenever it disagrees with the ``records/`` folder.

:func:`open` also opens a release (a single file written by ``dentdb share``, see dentdb.share):
it offers the same reading API, and every write to it raises :class:`ReadOnlyError`.
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import re
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Iterator

import h5py
import numpy as np

from . import __version__, atomic, keys
from .catalog import (
    CATALOG_EXTRA_FIELDS,
    CatalogTable,
    catalog_row,
    fingerprints_match,
    read_catalog,
    record_fingerprints,
    write_catalog,
)
from .errors import DatabaseBusy, ReadOnlyError
from .record import (
    RECORD_FORMAT_VERSION,
    Record,
    RecordContent,
    check_record_file,
    describe_h5,
    dumps,
    new_h5_file,
    to_attr,
    write_record_file,
)

if TYPE_CHECKING:  # pandas is imported only when a DataFrame is asked for
    import pandas as pd

__all__ = [
    "open",
    "Database",
    "Record",
    "RecordContent",
    "DatabaseBusy",
    "ReadOnlyError",
    "ResultStore",
    "resolve_record_id",
    "filter_catalog",
    "write_record_file",
    "describe_h5",
    "check_record_file",
    "catalog_row",
    "now",
    "RECORD_FORMAT_VERSION",
    "CATALOG_EXTRA_FIELDS",
]

SALT_BYTES = keys.KEY_BYTES
_MARKER = {"format": "dentdb-database", "version": 1}
_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


def resolve_record_id(record_ids, text: str, where) -> str:
    """The one id of ``record_ids`` that equals or starts with ``text`` (as git names commits).

    Raises
    ------
    KeyError
        When no id or more than one id matches; the message names ``where`` and the candidates.
    """
    if not isinstance(text, str) or not text:
        raise KeyError(f"{where}: a record id or prefix must be a non-empty text, not {text!r}")
    matches = [r for r in record_ids if r.startswith(text)]
    if text in matches:
        return text
    if len(matches) == 1:
        return matches[0]
    if not matches:
        raise KeyError(f"{where}: no record {text!r}")
    raise KeyError(f"{where}: record prefix {text!r} is ambiguous: {', '.join(matches[:5])}"
                   f"{' ...' if len(matches) > 5 else ''}")


def filter_catalog(table: CatalogTable | pd.DataFrame, filter_text: str = ""):
    """Rows of a catalogue (a :class:`~dentdb.catalog.CatalogTable` or a DataFrame) matching
    ``filter_text`` (dentdb.query grammar; empty = all rows), of the same type.

    Raises
    ------
    dentdb.query.FilterError
        For a malformed filter, an unknown field or a value outside a field's vocabulary.
    """
    from .query import compile_filter, schema_fields

    compiled = compile_filter(filter_text, schema_fields(extra=CATALOG_EXTRA_FIELDS))
    if isinstance(table, CatalogTable):
        return table.take(compiled.mask(table))
    return table[compiled.mask(table)].reset_index(drop=True)


# --------------------------------------------------------------------------------------------
# database


class Database:
    """A dentdb database folder. Create or open one with :func:`dentdb.open`.

    Reading needs no lock and no key; writers (ingest) take :meth:`lock`. Record files are
    immutable once renamed into place; re-ingesting with ``force`` replaces a record file as a whole.

    Parameters
    ----------
    root : Path
        The database folder.
    create : bool
        Make a new database when ``root`` is missing or an empty folder.
    key_file : Path, optional
        Where the salt (the pseudonym key) is kept when not in the folder; default the
        ``DENTDB_KEY_FILE`` environment variable. A new database made with a key file has no
        ``salt`` in its folder; the key file is created if it does not exist (an existing one is
        used, so that several databases share pseudonyms). See dentdb.keys.
    """

    read_only = False

    def __init__(self, root: Path, create: bool = True, key_file: Path | None = None):
        self.root = Path(root)
        self.key_file = Path(key_file) if key_file is not None else keys.key_file_from_env()
        marker = self.root / "dentdb.json"
        if not marker.exists():
            if not create:
                raise FileNotFoundError(f"{self.root}: no dentdb database here (no dentdb.json)")
            # A folder holding only a salt file is a database to be made with that salt (so two
            # databases can share pseudonyms); anything else must not be taken over.
            if self.root.exists() and any(p.name not in ("lock", "salt") for p in self.root.iterdir()):
                raise ValueError(f"{self.root}: folder is not empty and is not a dentdb database; "
                                 "choose an empty or new folder")
            self.root.mkdir(parents=True, exist_ok=True)
            fields = dict(_MARKER)
            if self.key_file is not None and not (self.root / "salt").exists():
                fields.update(key="external", key_check=keys.key_check(keys.create_key(self.key_file)))
            else:
                keys.create_key(self.root / "salt")
            (self.root / "records").mkdir(exist_ok=True)
            (self.root / "results").mkdir(exist_ok=True)
            atomic.write_bytes(marker, (dumps(fields) + "\n").encode())
        self.records_dir = self.root / "records"
        self.results = ResultStore(self.root / "results", where=self.root)
        self.results_dir = self.results.folder
        self.catalog_path = self.root / "catalog.h5"
        self._salt: bytes | None = None
        self._catalog: CatalogTable | None = None
        self._lock_fd: int | None = None

    def __repr__(self) -> str:
        return f"Database({str(self.root)!r}, records={len(self)})"

    # -- key ----------------------------------------------------------------------------------
    def _marker(self) -> dict:
        return json.loads((self.root / "dentdb.json").read_text())

    @property
    def salt(self) -> bytes:
        """The database's key (32 bytes), read on first use from the folder or the key file.

        Raises
        ------
        dentdb.keys.KeyFileError
            When the key is kept outside and no key file is given, or the key file is not this
            database's key.
        """
        if self._salt is None:
            self._salt = self._read_salt()
        return self._salt

    def _read_salt(self) -> bytes:
        folder_key = self.root / "salt"
        if folder_key.exists():
            salt = keys.read_key(folder_key)
            if (self.key_file is not None and self.key_file.resolve() != folder_key.resolve()
                    and keys.read_key(self.key_file) != salt):
                raise keys.KeyFileError(f"{self.key_file}: not the key of {self.root}, which keeps "
                                        "its own salt; drop --key-file / DENTDB_KEY_FILE")
            return salt
        marker = self._marker()
        if marker.get("key") != "external":
            raise keys.KeyFileError(f"{folder_key}: the database's salt is missing; pseudonyms and "
                                    "record ids cannot be computed without it")
        if self.key_file is None:
            raise keys.KeyFileError(f"{self.root}: the database's key is kept outside its folder; "
                                    f"name the key file with --key-file or {keys.KEY_ENV}")
        salt = keys.read_key(self.key_file)
        if keys.key_check(salt) != marker.get("key_check"):
            raise keys.KeyFileError(f"{self.key_file}: not the key of {self.root} (its check value "
                                    "differs)")
        return salt

    def key_location(self) -> Path:
        """Where the key is kept: ``root/salt`` or the external key file."""
        folder_key = self.root / "salt"
        return folder_key if folder_key.exists() or self.key_file is None else self.key_file

    def export_key(self, out: Path, keep: bool = False) -> Path:
        """Move the key out of the folder into the new key file ``out`` (copy it with ``keep``).

        The database records the key's check value, so later ingests need ``--key-file out`` (or
        ``DENTDB_KEY_FILE``) and refuse any other key. Order: key file written and fsync'ed, then
        the marker updated, then the folder's salt removed, so a crash never loses the key.
        """
        out = Path(out)
        folder_key = self.root / "salt"
        with self.lock():
            if not folder_key.exists():
                raise keys.KeyFileError(f"{self.root}: holds no key to export (it is kept outside; "
                                        "key import brings it back)")
            salt = keys.read_key(folder_key)
            if out.exists() or out.is_symlink():
                raise FileExistsError(f"{out}: exists; a key is never written over another file")
            keys.write_key(out, salt)
            if not keep:
                self._write_marker(dict(self._marker(), key="external", key_check=keys.key_check(salt)))
                folder_key.unlink()
                atomic.fsync_dir(self.root)
                self.key_file = out
        return out

    def import_key(self, path: Path) -> Path:
        """Bring the key file ``path`` into the folder as ``salt`` (the file itself is left).

        Raises
        ------
        dentdb.keys.KeyFileError
            When the database already holds a key, or ``path`` is not its key.
        """
        folder_key = self.root / "salt"
        salt = keys.read_key(Path(path))
        with self.lock():
            marker = self._marker()
            if folder_key.exists():
                same = keys.read_key(folder_key) == salt
                raise keys.KeyFileError(f"{self.root}: already holds {'this' if same else 'another'} "
                                        "key in its folder")
            if marker.get("key_check") and keys.key_check(salt) != marker["key_check"]:
                raise keys.KeyFileError(f"{path}: not the key of {self.root} (its check value differs)")
            keys.write_key(folder_key, salt)
            marker.pop("key", None)
            self._write_marker(dict(marker, key_check=keys.key_check(salt)))
        self._salt = salt
        return folder_key

    def _write_marker(self, fields: dict) -> None:
        atomic.write_bytes(self.root / "dentdb.json", (dumps(fields) + "\n").encode())

    # -- lock ---------------------------------------------------------------------------------
    @contextlib.contextmanager
    def lock(self, timeout: float = 0.0) -> Iterator["Database"]:
        """Hold the database's write lock (``fcntl.flock``) for the duration of the block.

        Parameters
        ----------
        timeout : float
            Seconds to wait for another writer to finish; 0 fails at once.

        Raises
        ------
        DatabaseBusy
            When another process holds the lock past ``timeout``.
        """
        if self._lock_fd is not None:  # re-entrant within one Database object
            yield self
            return
        path = self.root / "lock"
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        deadline = time.monotonic() + timeout
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError as exc:
                if exc.errno not in (errno.EAGAIN, errno.EACCES):
                    os.close(fd)
                    raise
                if time.monotonic() >= deadline:
                    holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
                    os.close(fd)
                    raise DatabaseBusy(f"{self.root}: another process (pid {holder}) is writing to "
                                       "this database; wait for it to finish and retry") from None
                time.sleep(0.1)
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        self._lock_fd = fd
        try:
            self._remove_stale_temp_files()
            yield self
        finally:
            self._lock_fd = None
            os.close(fd)  # closing releases the flock

    def _remove_stale_temp_files(self) -> None:
        # Under the lock no other writer is running, so any temp file is a crashed writer's.
        for folder in (self.root, self.records_dir):
            for tmp in folder.glob(f".*{atomic.TEMP_SUFFIX}"):
                with contextlib.suppress(FileNotFoundError):
                    tmp.unlink()

    # -- records ------------------------------------------------------------------------------
    def record_path(self, record_id: str) -> Path:
        if not _SAFE_NAME.match(record_id):
            raise ValueError(f"invalid record id {record_id!r}")
        return self.records_dir / f"{record_id}.h5"

    def record_ids(self) -> list[str]:
        """Ids of all complete records (temp files are never listed)."""
        return sorted(p.stem for p in self.records_dir.glob("[!.]*.h5"))

    def __len__(self) -> int:
        return len(self.record_ids())

    def __contains__(self, record_id: str) -> bool:
        return self.record_path(record_id).exists()

    def __iter__(self) -> Iterator[Record]:
        return (self.record(i) for i in self.record_ids())

    def resolve(self, record: str) -> str:
        """The full id of the record named by its id or a unique prefix of it (KeyError if none)."""
        if isinstance(record, str) and _SAFE_NAME.match(record) and self.record_path(record).exists():
            return record  # a full id: no listing of records/ needed
        return resolve_record_id(self.record_ids(), record, self.root)

    def record(self, record_id: str) -> Record:
        """The stored record named by ``record_id`` or a unique prefix of it.

        Raises
        ------
        KeyError
            When no record, or more than one, matches.
        """
        return Record(self.record_path(self.resolve(record_id)))

    def write_record(self, content: RecordContent, force: bool = False) -> bool:
        """Store a record atomically under the write lock; returns False (and writes nothing) if it
        exists and not ``force``."""
        path = self.record_path(content.record_id)
        with self.lock(timeout=10.0):
            if path.exists() and not force:
                return False
            write_record_file(path, content)
        self._catalog = None
        return True

    def set_landmarks(self, record_id: str, landmarks: dict) -> None:
        """Replace a record's landmarks (name -> LPS xyz mm), rewriting the record atomically
        under the write lock."""
        self._replace_attrs(record_id, "landmarks", {
            name: np.asarray(xyz, dtype=float).reshape(3) for name, xyz in sorted(landmarks.items())})

    def set_meta(self, record_id: str, meta: dict) -> None:
        """Replace a record's catalogued fields (validated against schemas/subject.json when the
        record is checked), rewriting the record atomically under the write lock."""
        self._replace_attrs(record_id, "meta", {
            key: to_attr(value) for key, value in sorted(meta.items()) if value is not None})

    def set_meshes(self, record_id: str, meshes: dict, teeth: list | None = None) -> None:
        """Add or replace meshes of a record (name -> trimesh or (vertices, faces), LPS mm), and
        with ``teeth`` its per-tooth facts, rewriting the record atomically under the write lock
        (for results made after ingest, e.g. the teeth found on a stone cast)."""
        content = self.record(record_id).content()
        content.meshes.update(meshes)
        if teeth is not None:
            content.teeth = list(teeth)
            content.meta["n_teeth"] = len(teeth)
        self.write_record(content, force=True)

    def _replace_attrs(self, record_id: str, group: str, attrs: dict) -> None:
        """Rewrite a record with the attributes of one group replaced, everything else copied."""
        src = self.record_path(record_id)
        if not src.exists():
            raise KeyError(f"{self.root}: no record {record_id!r}")
        with self.lock(timeout=10.0), new_h5_file(src, validate=check_record_file) as dst, \
                h5py.File(src, "r") as old:
            for key, value in old.attrs.items():
                dst.attrs[key] = value
            for name in old:
                if name != group:
                    old.copy(old[name], dst, name=name)
            dst.create_group(group).attrs.update(attrs)
        self._catalog = None

    # -- catalog ------------------------------------------------------------------------------
    def catalog(self, as_frame: bool = True) -> pd.DataFrame | CatalogTable:
        """The catalog, one row per record, rebuilt from records that changed.

        Parameters
        ----------
        as_frame : bool
            True: a pandas DataFrame. False: a :class:`~dentdb.catalog.CatalogTable` of numpy
            columns (what the command line uses: no pandas import).
        """
        if self._catalog is None:
            self._catalog = self._refreshed(write=None)
        return self._catalog.to_frame() if as_frame else self._catalog

    def refresh_catalog(self, write: bool | None = True, as_frame: bool = True):
        """Bring the catalog up to date with ``records/`` and return it (see :meth:`catalog`).

        Parameters
        ----------
        write : bool or None
            True: write the catalog file (caller holds the lock). None: write it only if it was
            stale and the lock is free. False: never write.
        as_frame : bool
            A DataFrame (True) or a :class:`~dentdb.catalog.CatalogTable` (False).
        """
        self._catalog = self._refreshed(write)
        return self._catalog.to_frame() if as_frame else self._catalog

    def _refreshed(self, write: bool | None) -> CatalogTable:
        current = record_fingerprints(self.records_dir)
        cached = read_catalog(self.catalog_path)
        unchanged = fingerprints_match(cached[0], cached[2], current) if cached else np.zeros(0, bool)
        if cached is not None and len(cached[0]) == len(current) and unchanged.all():
            return cached[1]
        kept_rows: dict[str, dict] = {}
        if cached is not None:
            ids, old_table, _ = cached
            old_rows = old_table.rows()
            for index in np.flatnonzero(unchanged):
                kept_rows[ids[index]] = old_rows[index]
        rows = []
        for rid in sorted(current):
            if rid in kept_rows:
                rows.append(kept_rows[rid])
                continue
            try:
                rows.append(catalog_row(Record(self.records_dir / f"{rid}.h5")))
            except FileNotFoundError:  # removed meanwhile by a forced re-ingest's replace
                current.pop(rid)
        if write is None:
            try:
                with self.lock():
                    write_catalog(self.catalog_path, rows, current)
            except DatabaseBusy:
                pass  # the writer holding the lock refreshes it when done
        elif write:
            write_catalog(self.catalog_path, rows, current)
        return CatalogTable.from_rows(rows)

    def query(self, filter_text: str = "", as_frame: bool = True) -> pd.DataFrame | CatalogTable:
        """Catalog rows matching ``filter_text`` (see :func:`filter_catalog` and :meth:`catalog`)."""
        return filter_catalog(self.catalog(as_frame=as_frame), filter_text)

    # -- group results ------------------------------------------------------------------------
    def put_result(self, kind: str, name: str, arrays: dict, attrs: dict | None = None) -> Path:
        """Store a group result (see :meth:`ResultStore.put`)."""
        return self.results.put(kind, name, arrays, attrs)

    def get_result(self, kind: str, name: str) -> tuple[dict, dict]:
        """(arrays, attrs) of a stored group result (see :meth:`ResultStore.get`)."""
        return self.results.get(kind, name)

    def list_results(self, kind: str) -> list[str]:
        """Names of the stored results of ``kind``."""
        return self.results.names(kind)


# --------------------------------------------------------------------------------------------
# group results


class ResultStore:
    """Group results (alignments, correspondences, height maps, FE models) as
    ``<folder>/<kind>/<name>.h5``, each written atomically.

    Parameters
    ----------
    folder : Path
        ``DB/results`` for a database; ``RELEASE.results`` beside a release (a release file is
        never written, so the results computed from it live next to it).
    where : path
        Named in error messages (the database or release).
    """

    def __init__(self, folder: Path, where):
        self.folder = Path(folder)
        self.where = where

    def path(self, kind: str, name: str) -> Path:
        """Where the result ``kind/name`` is stored (names are checked)."""
        for what, value in (("kind", kind), ("name", name)):
            if not isinstance(value, str) or not _SAFE_NAME.match(value):
                raise ValueError(f"result {what} {value!r} must be letters, digits, '_', '-', '.' "
                                 "and start with a letter or digit")
        return self.folder / kind / f"{name}.h5"

    def put(self, kind: str, name: str, arrays: dict, attrs: dict | None = None) -> Path:
        """Store a group result atomically as ``<folder>/<kind>/<name>.h5``.

        Parameters
        ----------
        kind, name : str
            E.g. ``("prior", "mandibular_molar_pca")``.
        arrays : dict of str -> ndarray
            Keys may contain ``/`` (nested groups). String arrays are stored as UTF-8.
        attrs : dict
            JSON-serialisable; saved with the dentdb version and the time.
        """
        path = self.path(kind, name)
        attrs = dict(attrs or {})
        text = dumps(attrs)  # fails early on what JSON cannot hold
        with new_h5_file(path) as f:
            f.attrs["format"] = "dentdb-result"
            f.attrs["kind"] = kind
            f.attrs["name"] = name
            f.attrs["dentdb_version"] = __version__
            f.attrs["time"] = now()
            f.attrs["attrs_json"] = text
            arrays_group = f.create_group("arrays")
            for key, value in arrays.items():
                value = np.asarray(value)
                if value.dtype.kind in "OUS":
                    data = np.array([str(v) for v in value.ravel()],
                                    dtype=h5py.string_dtype()).reshape(value.shape)
                    ds = arrays_group.create_dataset(key, data=data)
                    ds.attrs["strings"] = True
                else:
                    big = value.size > 4096
                    arrays_group.create_dataset(key, data=value,
                                                compression="gzip" if big else None,
                                                shuffle=big)
        return path

    def get(self, kind: str, name: str) -> tuple[dict, dict]:
        """(arrays, attrs) of a stored group result; attrs gain ``dentdb_version`` and ``time``."""
        path = self.path(kind, name)
        if not path.exists():
            raise KeyError(f"{self.where}: no {kind} result {name!r}")
        arrays: dict[str, np.ndarray] = {}
        with h5py.File(path, "r") as f:
            attrs = json.loads(f.attrs["attrs_json"])
            attrs.setdefault("dentdb_version", str(f.attrs["dentdb_version"]))
            attrs.setdefault("time", str(f.attrs["time"]))

            def visit(key, obj):
                if isinstance(obj, h5py.Dataset):
                    if obj.attrs.get("strings", False):
                        arrays[key] = obj.asstr()[()].astype(str) if obj.shape else \
                            np.array(obj.asstr()[()])
                    else:
                        arrays[key] = obj[()]

            f["arrays"].visititems(visit)
        return arrays, attrs

    def names(self, kind: str) -> list[str]:
        """Names of the stored results of ``kind``."""
        folder = self.folder / kind
        self.path(kind, "x")  # validates kind
        return sorted(p.stem for p in folder.glob("[!.]*.h5")) if folder.exists() else []

    def kinds(self) -> list[str]:
        """Kinds of which results are stored (alignment, heightmaps, prior, ...)."""
        if not self.folder.is_dir():
            return []
        return sorted(p.name for p in self.folder.iterdir() if p.is_dir() and _SAFE_NAME.match(p.name))


def now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def open(path, create: bool = True, key_file=None):  # noqa: A001 - dentdb.open is the public name
    """Open the dentdb database folder, or the release file, at ``path``.

    Parameters
    ----------
    path : path
        A database folder (made, when missing or empty, if ``create``) or a release written by
        ``dentdb share`` (always opened read-only, whatever ``create``).
    create : bool
        Make a new database folder at ``path`` when there is none.
    key_file : path, optional
        Where the database's key is kept when not in its folder (see :class:`Database`).

    Returns
    -------
    Database or dentdb.share.Release
        Both offer the same reading API; a release raises :class:`ReadOnlyError` on writes.
    """
    path = Path(path)
    if path.is_file():
        from .share import Release

        return Release(path)
    return Database(path, create=create, key_file=key_file)
