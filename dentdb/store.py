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

import builtins
import contextlib
import errno
import fcntl
import functools
import json
import os
import re
import secrets
import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator

import h5py
import numpy as np
import pandas as pd

from . import __version__
from .params import json_default
from .volume import Volume

__all__ = [
    "open",
    "Database",
    "Record",
    "RecordContent",
    "DatabaseBusy",
    "write_record_file",
    "describe_h5",
    "check_record_file",
    "RECORD_FORMAT_VERSION",
]

RECORD_FORMAT_VERSION = 1
CATALOG_FORMAT_VERSION = 1
SALT_BYTES = 32
_MARKER = {"format": "dentdb-database", "version": 1}
_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
# Catalog columns every record has, whatever its metadata; subject fields come after these.
_BASE_COLUMNS = ("record_id",)
# Catalog columns beyond schemas/subject.json (filter kinds for dentdb.query).
CATALOG_EXTRA_FIELDS = {"has_volume": "boolean", "has_labels": "boolean", "n_meshes": "integer",
                        "ingested": "string"}


class DatabaseBusy(RuntimeError):
    """Another process holds the database's write lock."""


# --------------------------------------------------------------------------------------------
# atomic files


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _temp_name(final: Path) -> Path:
    return final.with_name(f".{final.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")


@contextlib.contextmanager
def _atomic_h5(final: Path, validate=None) -> Iterator[h5py.File]:
    """Yield an HDF5 file that appears at ``final`` only once it is complete and on disk
    (and, with ``validate(temp_path)``, only if it passes that check)."""
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_name(final)
    try:
        with h5py.File(tmp, "w", libver="latest") as f:
            yield f
        if validate is not None:
            validate(tmp)
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, final)
        _fsync_dir(final.parent)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def _atomic_bytes(final: Path, data: bytes) -> None:
    tmp = _temp_name(final)
    try:
        with builtins.open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, final)
        _fsync_dir(final.parent)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


# --------------------------------------------------------------------------------------------
# attribute (de)serialisation


def _to_attr(value: Any):
    """A metadata value as an HDF5 attribute: str, number, bool or 1-D array of them."""
    if isinstance(value, (list, tuple)):
        if all(isinstance(v, str) for v in value):
            return np.array(list(value), dtype=h5py.string_dtype())
        return np.asarray(value)
    if isinstance(value, np.ndarray) and value.dtype.kind in "OUS":
        return np.array([str(v) for v in value.ravel()], dtype=h5py.string_dtype())
    return value


def _from_attr(value: Any):
    """An HDF5 attribute as plain Python (str, int, float, bool, list)."""
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.ndarray):
        if value.dtype.kind == "O":
            return [v.decode("utf-8") if isinstance(v, bytes) else str(v) for v in value]
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _dumps(obj) -> str:
    return json.dumps(obj, default=json_default, sort_keys=True, allow_nan=True)


# --------------------------------------------------------------------------------------------
# record files


@dataclass
class RecordContent:
    """Everything one record file holds; computed by an ingest worker, written by write_record_file.

    Parameters
    ----------
    record_id : str
        Salted hash of the SeriesInstanceUID.
    meta : dict
        De-identified subject fields (schemas/subject.json); None values are left out.
    provenance : dict
        dentdb version, input hash, parameters, time, de-identification profile, source facts.
    spacing, origin, direction, shape
        Grid geometry of the volume (see dentdb.volume).
    volume : ndarray or None
        Gray values ``[k, j, i]``; None when ingested without the volume.
    labels, instances : ndarray or None
        Tissue labels (uint8, dentdb.labels codes) and tooth instances (uint16) on the same grid.
    segmentation : dict or None
        Mixture fit: means, variances, weights, class_codes, log_likelihood, n_iter, converged, params.
    meshes : dict
        name -> (vertices (n, 3) float LPS mm, faces (m, 3) int) or a trimesh.Trimesh.
    teeth : list of dict
        Per tooth instance facts (index, bbox, volume_mm3, centroid, long_axis, ...).
    landmarks : dict
        name -> LPS xyz in mm.
    """

    record_id: str
    meta: dict
    provenance: dict
    spacing: tuple
    origin: tuple
    direction: np.ndarray
    shape: tuple
    volume: np.ndarray | None = None
    labels: np.ndarray | None = None
    instances: np.ndarray | None = None
    segmentation: dict | None = None
    meshes: dict = field(default_factory=dict)
    teeth: list = field(default_factory=list)
    landmarks: dict = field(default_factory=dict)


def _volume_chunks(shape: tuple) -> tuple:
    # Slabs of whole slices keep slice-wise reads cheap; ~0.5 MB float32 chunks compress well.
    return (min(shape[0], 8), min(shape[1], 128), min(shape[2], 128))


def _volume_on_disk(array: np.ndarray) -> np.ndarray:
    """The gray values as stored: int16 when every value is an integer in its range (CT with
    slope 1: fewer bytes to compress, read back exactly as float32), else float32."""
    if array.dtype.kind in "fiu" and array.size:
        info = np.iinfo(np.int16)
        low, high = array.min(), array.max()  # NaN propagates and fails the range test
        if info.min <= low and high <= info.max:
            packed = array.astype(np.int16)
            if np.array_equal(packed, array):
                return packed
    return np.asarray(array, dtype=np.float32)


def _shuffled_deflate(chunk: np.ndarray, level: int) -> bytes:
    """One chunk as HDF5's shuffle + deflate filters would store it."""
    raw = np.ascontiguousarray(chunk).view(np.uint8).reshape(-1, chunk.dtype.itemsize)
    return zlib.compress(np.ascontiguousarray(raw.T).tobytes(), level)


def _write_grid_dataset(f: h5py.File, name: str, data: np.ndarray, level: int) -> None:
    """A chunked, shuffled, gzip-compressed 3-D dataset; chunks compressed on all cores.

    HDF5 compresses chunk by chunk in one thread. zlib releases the GIL, so compressing the chunks
    in a thread pool and handing them to HDF5 already filtered (direct chunk write) gives the same
    file, readable by any HDF5 reader, in a fraction of the time.
    """
    chunks = _volume_chunks(data.shape)
    ds = f.create_dataset(name, shape=data.shape, dtype=data.dtype, chunks=chunks,
                          compression="gzip", compression_opts=level, shuffle=True)
    origins = [(k, j, i) for k in range(0, data.shape[0], chunks[0])
               for j in range(0, data.shape[1], chunks[1])
               for i in range(0, data.shape[2], chunks[2])]

    def compress(origin):
        block = data[tuple(slice(o, o + c) for o, c in zip(origin, chunks))]
        if block.shape != chunks:  # edge chunks are stored full size
            full = np.zeros(chunks, dtype=data.dtype)
            full[tuple(slice(0, n) for n in block.shape)] = block
            block = full
        return origin, _shuffled_deflate(block, level)

    workers = min(4, os.cpu_count() or 1)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for origin, payload in pool.map(compress, origins):
            ds.id.write_direct_chunk(origin, payload)


def write_record_file(path: Path, content: RecordContent) -> Path:
    """Write one record atomically to ``path`` (temp file, layout check, fsync, rename).

    Returns
    -------
    Path
        ``path``, which now holds the complete record.
    """
    path = Path(path)
    shape = tuple(int(s) for s in content.shape)
    # A file that breaks the documented layout never becomes a record.
    with _atomic_h5(path, validate=check_record_file) as f:
        f.attrs["format"] = "dentdb-record"
        f.attrs["format_version"] = RECORD_FORMAT_VERSION
        f.attrs["record_id"] = content.record_id

        geo = f.create_group("geometry")
        geo.attrs["spacing"] = np.asarray(content.spacing, dtype=float)
        geo.attrs["origin"] = np.asarray(content.origin, dtype=float)
        geo.attrs["direction"] = np.asarray(content.direction, dtype=float).reshape(3, 3)
        geo.attrs["shape"] = np.asarray(shape, dtype=np.int64)

        meta = f.create_group("meta")
        for key, value in sorted(content.meta.items()):
            if value is not None:
                meta.attrs[key] = _to_attr(value)

        prov = f.create_group("provenance")
        for key, value in sorted(content.provenance.items()):
            if isinstance(value, (dict, list, tuple)):
                prov.attrs[key] = _dumps(value)
            elif value is not None:
                prov.attrs[key] = value

        for name, array, level in (
            ("volume", content.volume, 1),
            ("labels", content.labels, 4),
            ("instances", content.instances, 4),
        ):
            if array is None:
                continue
            if tuple(array.shape) != shape:
                raise ValueError(f"record {content.record_id}: {name} has shape {array.shape}, "
                                 f"the grid is {shape}")
            data = (_volume_on_disk(array) if name == "volume" else
                    np.asarray(array, dtype=np.uint8 if name == "labels" else np.uint16))
            _write_grid_dataset(f, name, data, level)

        if content.segmentation is not None:
            seg = f.create_group("segmentation")
            for key, value in sorted(content.segmentation.items()):
                if key == "params":
                    seg.attrs["params"] = _dumps(value)
                elif value is not None:
                    seg.attrs[key] = np.asarray(value) if isinstance(value, (list, tuple)) else value

        meshes = f.create_group("meshes")
        for name, mesh in sorted(content.meshes.items()):
            vertices, faces = (mesh.vertices, mesh.faces) if hasattr(mesh, "vertices") else mesh
            g = meshes.create_group(name)
            g.create_dataset("vertices", data=np.asarray(vertices, dtype=np.float32),
                             compression="gzip", compression_opts=4, shuffle=True)
            g.create_dataset("faces", data=np.asarray(faces, dtype=np.int32),
                             compression="gzip", compression_opts=4, shuffle=True)

        teeth = f.create_group("teeth")
        teeth.attrs["json"] = _dumps(list(content.teeth))

        lm = f.create_group("landmarks")
        for name, xyz in sorted(content.landmarks.items()):
            lm.attrs[name] = np.asarray(xyz, dtype=float).reshape(3)
    return path


def describe_h5(path: Path) -> dict:
    """A JSON-able description of an HDF5 file: every object by path, with its attributes.

    Groups are ``{"type": "group", "attrs": {...}}``; datasets are ``{"type": "dataset",
    "dtype": "float32", "shape": [...], "chunks": [...] | None, "compression": str | None,
    "attrs": {...}}``. ``schemas/record.json`` is a JSON Schema over this description.
    """
    out: dict[str, dict] = {}

    def attrs_of(obj) -> dict:
        return {k: _from_attr(v) for k, v in obj.attrs.items()}

    with h5py.File(path, "r") as f:
        out["/"] = {"type": "group", "attrs": attrs_of(f)}

        def visit(name, obj):
            key = "/" + name
            if isinstance(obj, h5py.Dataset):
                out[key] = {"type": "dataset", "dtype": obj.dtype.name if obj.dtype.kind != "O"
                            else "string", "shape": list(obj.shape),
                            "chunks": list(obj.chunks) if obj.chunks else None,
                            "compression": obj.compression, "attrs": attrs_of(obj)}
            else:
                out[key] = {"type": "group", "attrs": attrs_of(obj)}

        f.visititems(visit)
    return out


def check_record_file(path: Path) -> None:
    """Validate a record file against ``schemas/record.json`` (layout) and its /meta against
    ``schemas/subject.json`` (fields and vocabularies); raise ValueError naming the problem."""
    import jsonschema

    from .schemas import load

    description = describe_h5(path)
    errors = sorted(jsonschema.Draft202012Validator(load("record")).iter_errors(description),
                    key=lambda e: list(e.absolute_path))
    if errors:
        e = errors[0]
        where = "/".join(str(p) for p in e.absolute_path) or "file"
        raise ValueError(f"{path}: record layout: at {where}: {e.message}")
    from .metadata import validate

    validate(description["/meta"]["attrs"], "subject", where=f"{path}: /meta")
    shape = description["/geometry"]["attrs"]["shape"]
    for name in ("volume", "labels", "instances"):
        if f"/{name}" in description and description[f"/{name}"]["shape"] != shape:
            raise ValueError(f"{path}: record layout: /{name} shape differs from /geometry shape")


class Record:
    """One stored record (read-only). Small parts are read at once, arrays on demand.

    Attributes
    ----------
    record_id : str
    path : Path
    meta : dict
        De-identified subject fields.
    provenance : dict
        dentdb version, input hash, parameters (decoded JSON), time, de-identification profile.
    geometry : dict
        spacing, origin, direction (3x3 ndarray), shape.
    teeth : list of dict
    landmarks : dict of name -> ndarray (3,)
    segmentation : dict or None
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        with h5py.File(self.path, "r") as f:
            if f.attrs.get("format") != "dentdb-record":
                raise ValueError(f"{self.path}: not a dentdb record file")
            self.record_id = str(f.attrs["record_id"])
            g = f["geometry"].attrs
            self.geometry = {"spacing": tuple(float(s) for s in g["spacing"]),
                             "origin": tuple(float(o) for o in g["origin"]),
                             "direction": np.asarray(g["direction"], dtype=float),
                             "shape": tuple(int(s) for s in g["shape"])}
            order = _subject_field_order()
            self.meta = {k: _from_attr(v) for k, v in
                         sorted(f["meta"].attrs.items(), key=lambda kv: order.get(kv[0], len(order)))}
            self.provenance = {}
            for k, v in f["provenance"].attrs.items():
                v = _from_attr(v)
                if isinstance(v, str) and v[:1] in "[{":
                    with contextlib.suppress(ValueError):
                        v = json.loads(v)
                self.provenance[k] = v
            self.teeth = json.loads(f["teeth"].attrs["json"])
            self.landmarks = {k: np.asarray(v, dtype=float) for k, v in f["landmarks"].attrs.items()}
            self.segmentation = None
            if "segmentation" in f:
                seg = {k: _from_attr(v) for k, v in f["segmentation"].attrs.items()}
                seg["params"] = json.loads(seg.get("params", "{}"))
                self.segmentation = seg
            self._datasets = {n for n in ("volume", "labels", "instances") if n in f}
            self._mesh_names = []
            f["meshes"].visititems(
                lambda name, obj: self._mesh_names.append(name)
                if isinstance(obj, h5py.Group) and "vertices" in obj else None)

    def __repr__(self) -> str:
        return f"Record({self.record_id!r}, shape={self.geometry['shape']}, meshes={len(self._mesh_names)})"

    @property
    def has_volume(self) -> bool:
        return "volume" in self._datasets

    def _read(self, name: str) -> np.ndarray | None:
        if name not in self._datasets:
            return None
        with h5py.File(self.path, "r") as f:
            return f[name][()]

    def volume(self) -> Volume:
        """The gray-value volume with its geometry (LPS mm)."""
        array = self._read("volume")
        if array is None:
            raise LookupError(f"record {self.record_id} was stored without its volume (--no-volume)")
        array = array.astype(np.float32, copy=False)  # int16 on disk when the values are integers
        g = self.geometry
        header = dict(self.provenance.get("source", {}) or {})
        return Volume(array, g["spacing"], g["origin"], g["direction"], header)

    def labels(self) -> np.ndarray | None:
        """Tissue labels (uint8, dentdb.labels codes), or None when not segmented."""
        return self._read("labels")

    def instances(self) -> np.ndarray | None:
        """Tooth instance map (uint16, 0 = no tooth), or None when not segmented."""
        return self._read("instances")

    def mesh_names(self) -> list[str]:
        """Names of the stored meshes, e.g. ``structure/enamel``, ``tooth/1/outer``."""
        return sorted(self._mesh_names)

    def mesh(self, name: str):
        """The mesh ``name`` as a trimesh.Trimesh in LPS mm."""
        import trimesh

        if name not in self._mesh_names:
            raise KeyError(f"record {self.record_id} has no mesh {name!r} "
                           f"(it has: {', '.join(self.mesh_names()) or 'none'})")
        with h5py.File(self.path, "r") as f:
            g = f["meshes"][name]
            return trimesh.Trimesh(g["vertices"][()].astype(float), g["faces"][()], process=False)


# --------------------------------------------------------------------------------------------
# catalog


@functools.lru_cache(maxsize=1)
def _subject_field_order() -> dict[str, int]:
    """Catalog column order: that of the fields in schemas/subject.json."""
    from .schemas import load

    return {name: i for i, name in enumerate(load("subject").get("properties", {}))}


def catalog_row(record: Record) -> dict:
    """The catalog's row for one record: its id, subject fields and a few grid facts."""
    row: dict[str, Any] = {"record_id": record.record_id}
    row.update(record.meta)  # subject and series fields of schemas/subject.json, in schema order
    if record.segmentation is not None:
        row["n_teeth"] = len(record.teeth)
    row["has_volume"] = record.has_volume
    row["has_labels"] = "labels" in record._datasets
    row["n_meshes"] = len(record._mesh_names)
    row["ingested"] = record.provenance.get("time")
    return row


def _column_kind(values: list) -> str:
    present = [v for v in values if v is not None and not (isinstance(v, float) and np.isnan(v))]
    if not present:
        return "str"
    if all(isinstance(v, (bool, np.bool_)) for v in present):
        return "bool" if len(present) == len(values) else "json"
    if all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in present):
        return "int" if len(present) == len(values) else "float"
    if all(isinstance(v, (int, float, np.number)) and not isinstance(v, bool) for v in present):
        return "float"
    if all(isinstance(v, str) for v in present):
        return "str"
    return "json"


def _catalog_columns(rows: list[dict]) -> list[str]:
    columns: list[str] = list(_BASE_COLUMNS)
    for row in rows:
        columns.extend(k for k in row if k not in columns)
    return columns


def _encode_column(values: list) -> tuple[str, np.ndarray]:
    """(kind, array) of one catalog column as stored in catalog.h5."""
    kind = _column_kind(values)
    if kind == "str":
        return kind, np.array(["" if v is None else v for v in values], dtype=h5py.string_dtype())
    if kind == "json":
        return kind, np.array([_dumps(v) for v in values], dtype=h5py.string_dtype())
    if kind == "float":
        return kind, np.array([np.nan if v is None else v for v in values], dtype=float)
    return kind, np.array(values, dtype=np.int64 if kind == "int" else bool)


def _decode_column(kind: str, values: np.ndarray):
    """A stored catalog column as DataFrame cells: None for missing text, tuples for lists."""
    if kind not in ("str", "json"):
        return values
    # Catalog text repeats a lot (vocabularies, spacings, tooth lists): decode each value once.
    decoded: dict = {b"": None, "": None} if kind == "str" else {}
    out = []
    for v in values:
        cell = decoded.get(v, _MISSING)
        if cell is _MISSING:
            text = v.decode("utf-8") if isinstance(v, bytes) else v
            cell = decoded[v] = text if kind == "str" else _from_json_cell(text)
        out.append(cell)
    return out


_MISSING = object()


def _frame_from_rows(rows: list[dict]) -> pd.DataFrame:
    """The catalog frame of ``rows``, with exactly the cell types a catalog read from disk has."""
    columns = _catalog_columns(rows)
    data = {}
    for name in columns:
        kind, values = _encode_column([row.get(name) for row in rows])
        data[name] = _decode_column(kind, values.astype(object) if kind in ("str", "json") else values)
    return pd.DataFrame(data, columns=columns)


def _write_catalog(path: Path, rows: list[dict], fingerprints: dict[str, tuple]) -> None:
    columns = _catalog_columns(rows)
    with _atomic_h5(path) as f:
        f.attrs["format"] = "dentdb-catalog"
        f.attrs["format_version"] = CATALOG_FORMAT_VERSION
        f.attrs["columns"] = _dumps(columns)
        cols = f.create_group("columns")
        for name in columns:
            kind, data = _encode_column([row.get(name) for row in rows])
            ds = cols.create_dataset(name, data=data, compression="gzip" if len(rows) > 1000 else None)
            ds.attrs["kind"] = kind
        ids = [row["record_id"] for row in rows]
        fp = np.array([fingerprints[i] for i in ids], dtype=np.int64).reshape(len(ids), 3)
        f.create_dataset("fingerprints", data=fp)


def _read_catalog(path: Path) -> tuple[list[str], pd.DataFrame, np.ndarray] | None:
    """(record ids, catalog frame, fingerprints (n, 3)), or None when missing or unreadable."""
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("format_version") != CATALOG_FORMAT_VERSION:
                return None
            columns = json.loads(f.attrs["columns"])
            data = {name: _decode_column(f["columns"][name].attrs["kind"], f["columns"][name][()])
                    for name in columns}
            fp = f["fingerprints"][()]
    except (OSError, KeyError, ValueError):
        return None
    frame = pd.DataFrame(data, columns=columns)
    return list(frame["record_id"]), frame, fp


def _fingerprints_match(ids: list[str], stored: np.ndarray, current: dict[str, tuple]) -> np.ndarray:
    """Per catalog row: does the record file still have the fingerprint the catalog saw?"""
    now = np.array([current.get(i, (-1, -1, -1)) for i in ids], dtype=np.int64).reshape(-1, 3)
    return np.all(now == stored.reshape(-1, 3), axis=1)


def _from_json_cell(text: str):
    value = json.loads(text)
    return tuple(value) if isinstance(value, list) else value


# --------------------------------------------------------------------------------------------
# database


def _fingerprint(path: Path) -> tuple[int, int, int]:
    st = path.stat()
    return (st.st_ino, st.st_size, st.st_mtime_ns)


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
            _atomic_bytes(marker, (_dumps(_MARKER) + "\n").encode())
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
        tmp = _temp_name(path)
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.write(fd, secrets.token_bytes(SALT_BYTES))
            os.fsync(fd)
            os.close(fd)
            # link() never overwrites: if two processes create the same database, one salt wins.
            with contextlib.suppress(FileExistsError):
                os.link(tmp, path)
            _fsync_dir(self.root)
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
            for tmp in folder.glob(".*.tmp"):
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
        with self.lock(timeout=10.0), _atomic_h5(src, validate=check_record_file) as dst, \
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
        current = {p.stem: _fingerprint(p) for p in self.records_dir.glob("[!.]*.h5")}
        cached = _read_catalog(self.catalog_path)
        unchanged = _fingerprints_match(cached[0], cached[2], current) if cached else np.zeros(0, bool)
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
            frame = _frame_from_rows(rows)
            if write is None:
                try:
                    with self.lock():
                        _write_catalog(self.catalog_path, rows, current)
                except DatabaseBusy:
                    pass  # the writer holding the lock refreshes it when done
            elif write:
                _write_catalog(self.catalog_path, rows, current)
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
        text = _dumps(attrs)  # fails early on what JSON cannot hold
        with _atomic_h5(path) as f:
            f.attrs["format"] = "dentdb-result"
            f.attrs["kind"] = kind
            f.attrs["name"] = name
            f.attrs["dentdb_version"] = __version__
            f.attrs["time"] = _now()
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


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def open(path, create: bool = True) -> Database:  # noqa: A001 - dentdb.open is the public name
    """Open the dentdb database at ``path``; create it (empty folder or new) if ``create``."""
    return Database(Path(path), create=create)
