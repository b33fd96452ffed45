"""The dentdb database: a folder of per-record HDF5 files, a catalog and group results.

Layout of a database folder::

    DB/
      dentdb.json           format marker
      salt                  32 random bytes, created once; pseudonyms and record ids depend on it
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
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import re
import secrets
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterator

import h5py
import numpy as np
import pandas as pd

from . import __version__, atomic
from .catalog import (CATALOG_EXTRA_FIELDS, catalog_row, fingerprint, fingerprints_match,
                      frame_from_rows, read_catalog, write_catalog)
from .record import (RECORD_FORMAT_VERSION, Record, RecordContent, check_record_file, describe_h5,
                     dumps, new_h5_file, write_record_file)

__all__ = [
    "open",
    "Database",
    "Record",
    "RecordContent",
    "DatabaseBusy",
    "write_record_file",
    "describe_h5",
    "check_record_file",
    "catalog_row",
    "now",
    "RECORD_FORMAT_VERSION",
    "CATALOG_EXTRA_FIELDS",
]

SALT_BYTES = 32
_MARKER = {"format": "dentdb-database", "version": 1}
_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


class DatabaseBusy(RuntimeError):
    """Another process holds the database's write lock."""


# --------------------------------------------------------------------------------------------
# database


class Database:
    """A dentdb database folder. Create or open one with :func:`dentdb.open`.

    Reading needs no lock; writers (ingest) take :meth:`lock`. Record files are immutable once
    renamed into place; re-ingesting with ``force`` replaces a record file as a whole.
    """

    def __init__(self, root: Path, create: bool = True):
        self.root = Path(root)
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
            self._create_salt()
            (self.root / "records").mkdir(exist_ok=True)
            (self.root / "results").mkdir(exist_ok=True)
            atomic.write_bytes(marker, (dumps(_MARKER) + "\n").encode())
        self.records_dir = self.root / "records"
        self.results_dir = self.root / "results"
        self.catalog_path = self.root / "catalog.h5"
        self.salt = self._read_salt()
        self._catalog: pd.DataFrame | None = None
        self._lock_fd: int | None = None

    def __repr__(self) -> str:
        return f"Database({str(self.root)!r}, records={len(self)})"

    # -- salt ---------------------------------------------------------------------------------
    def _create_salt(self) -> None:
        path = self.root / "salt"
        if path.exists():
            return
        tmp = atomic.temporary_name(path)
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.write(fd, secrets.token_bytes(SALT_BYTES))
            os.fsync(fd)
            os.close(fd)
            # link() never overwrites: if two processes create the same database, one salt wins.
            with contextlib.suppress(FileExistsError):
                os.link(tmp, path)
            atomic.fsync_dir(self.root)
        finally:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)

    def _read_salt(self) -> bytes:
        path = self.root / "salt"
        try:
            salt = path.read_bytes()
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: the database's salt is missing; pseudonyms and record "
                                    "ids cannot be computed without it") from None
        if len(salt) != SALT_BYTES:
            raise ValueError(f"{path}: salt must be {SALT_BYTES} bytes, found {len(salt)}")
        return salt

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

    def record(self, record_id: str) -> Record:
        """The stored record ``record_id``."""
        path = self.record_path(record_id)
        if not path.exists():
            raise KeyError(f"{self.root}: no record {record_id!r}")
        return Record(path)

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
        src = self.record_path(record_id)
        if not src.exists():
            raise KeyError(f"{self.root}: no record {record_id!r}")
        with self.lock(timeout=10.0), new_h5_file(src, validate=check_record_file) as dst, \
                h5py.File(src, "r") as old:
            for key, value in old.attrs.items():
                dst.attrs[key] = value
            for name in old:
                if name != "landmarks":
                    old.copy(old[name], dst, name=name)
            lm = dst.create_group("landmarks")
            for name, xyz in sorted(landmarks.items()):
                lm.attrs[name] = np.asarray(xyz, dtype=float).reshape(3)
        self._catalog = None

    # -- catalog ------------------------------------------------------------------------------
    def catalog(self) -> pd.DataFrame:
        """The catalog as a DataFrame, one row per record, rebuilt from records that changed."""
        if self._catalog is None:
            self._catalog = self.refresh_catalog(write=None)
        return self._catalog.copy()

    def refresh_catalog(self, write: bool | None = True) -> pd.DataFrame:
        """Bring the catalog up to date with ``records/``.

        Parameters
        ----------
        write : bool or None
            True: write the catalog file (caller holds the lock). None: write it only if it was
            stale and the lock is free. False: never write.
        """
        current = {p.stem: fingerprint(p) for p in self.records_dir.glob("[!.]*.h5")}
        cached = read_catalog(self.catalog_path)
        unchanged = fingerprints_match(cached[0], cached[2], current) if cached else np.zeros(0, bool)
        if cached is not None and len(cached[0]) == len(current) and unchanged.all():
            frame = cached[1]
        else:
            kept_rows: dict[str, dict] = {}
            if cached is not None:
                ids, old_frame, _ = cached
                old_rows = old_frame.to_dict("records")
                for index in np.flatnonzero(unchanged):
                    kept_rows[ids[index]] = {k: (None if _is_missing(v) else v)
                                             for k, v in old_rows[index].items()}
            rows = []
            for rid in sorted(current):
                if rid in kept_rows:
                    rows.append(kept_rows[rid])
                    continue
                try:
                    rows.append(catalog_row(Record(self.records_dir / f"{rid}.h5")))
                except FileNotFoundError:  # removed meanwhile by a forced re-ingest's replace
                    current.pop(rid)
            frame = frame_from_rows(rows)
            if write is None:
                try:
                    with self.lock():
                        write_catalog(self.catalog_path, rows, current)
                except DatabaseBusy:
                    pass  # the writer holding the lock refreshes it when done
            elif write:
                write_catalog(self.catalog_path, rows, current)
        self._catalog = frame
        return frame.copy()

    def query(self, filter_text: str = "") -> pd.DataFrame:
        """Catalog rows matching ``filter_text`` (dentdb.query grammar; empty = all rows).

        Raises
        ------
        dentdb.query.FilterError
            For a malformed filter, an unknown field or a value outside a field's vocabulary.
        """
        from .query import compile_filter, schema_fields

        compiled = compile_filter(filter_text, schema_fields(extra=CATALOG_EXTRA_FIELDS))
        frame = self.catalog()
        return frame[compiled.mask(frame)].reset_index(drop=True)

    # -- group results ------------------------------------------------------------------------
    def _result_path(self, kind: str, name: str) -> Path:
        for what, value in (("kind", kind), ("name", name)):
            if not isinstance(value, str) or not _SAFE_NAME.match(value):
                raise ValueError(f"result {what} {value!r} must be letters, digits, '_', '-', '.' "
                                 "and start with a letter or digit")
        return self.results_dir / kind / f"{name}.h5"

    def put_result(self, kind: str, name: str, arrays: dict, attrs: dict | None = None) -> Path:
        """Store a group result atomically as ``results/<kind>/<name>.h5``.

        Parameters
        ----------
        kind, name : str
            E.g. ``("prior", "mandibular_molar_pca")``.
        arrays : dict of str -> ndarray
            Keys may contain ``/`` (nested groups). String arrays are stored as UTF-8.
        attrs : dict
            JSON-serialisable; saved with the dentdb version and the time.
        """
        path = self._result_path(kind, name)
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

    def get_result(self, kind: str, name: str) -> tuple[dict, dict]:
        """(arrays, attrs) of a stored group result; attrs gain ``dentdb_version`` and ``time``."""
        path = self._result_path(kind, name)
        if not path.exists():
            raise KeyError(f"{self.root}: no {kind} result {name!r}")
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

    def list_results(self, kind: str) -> list[str]:
        """Names of the stored results of ``kind``."""
        folder = self.results_dir / kind
        self._result_path(kind, "x")  # validates kind
        return sorted(p.stem for p in folder.glob("[!.]*.h5")) if folder.exists() else []


def _is_missing(v) -> bool:
    return v is None or (isinstance(v, float) and np.isnan(v))


def now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def open(path, create: bool = True) -> Database:  # noqa: A001 - dentdb.open is the public name
    """Open the dentdb database at ``path``; create it (empty folder or new) if ``create``."""
    return Database(Path(path), create=create)
