"""Record files: one HDF5 file per ingested series (layout: schemas/record.json).

:func:`write_record_file` writes a :class:`RecordContent` atomically (dentdb.atomic) and checks its
layout before the rename; :class:`Record` reads one lazily.
"""
from __future__ import annotations

import contextlib
import functools
import json
import os
import zlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import h5py
import numpy as np

from .atomic import atomic_path
from .memory import measured
from .params import json_default
from .volume import Volume

__all__ = ["Record", "RecordContent", "write_record_file", "describe_h5", "check_record_file",
           "RECORD_FORMAT_VERSION", "new_h5_file", "to_attr", "from_attr", "dumps"]

RECORD_FORMAT_VERSION = 1

@contextlib.contextmanager
def new_h5_file(final: Path, validate=None) -> Iterator[h5py.File]:
    """Yield a new HDF5 file that appears at ``final`` only once complete and on disk (and, with
    ``validate(temp_path)``, only if it passes that check): dentdb.atomic around h5py."""
    with atomic_path(final, validate) as tmp:
        with h5py.File(tmp, "w", libver="latest") as f:
            yield f


# --------------------------------------------------------------------------------------------
# attribute (de)serialisation


def to_attr(value: Any):
    """A metadata value as an HDF5 attribute: str, number, bool or 1-D array of them."""
    if isinstance(value, (list, tuple)):
        if all(isinstance(v, str) for v in value):
            return np.array(list(value), dtype=h5py.string_dtype())
        return np.asarray(value)
    if isinstance(value, np.ndarray) and value.dtype.kind in "OUS":
        return np.array([str(v) for v in value.ravel()], dtype=h5py.string_dtype())
    return value


def from_attr(value: Any):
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


def dumps(obj) -> str:
    return json.dumps(obj, default=json_default, sort_keys=True, allow_nan=True)


@functools.lru_cache(maxsize=1)
def subject_field_order() -> dict[str, int]:
    """Catalog column order: that of the fields in schemas/subject.json."""
    from .schemas import load

    return {name: i for i, name in enumerate(load("subject").get("properties", {}))}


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


#: Slices of a grid checked at a time by :func:`stored_volume_dtype` (bounds its temporaries).
_CHECK_SLICES = 16


def stored_volume_dtype(array: np.ndarray) -> np.dtype:
    """The gray values' type on disk: int16 when every value is an integer in its range (CT with
    slope 1: fewer bytes to compress, read back exactly as float32), else float32. Checked slab
    by slab, so no volume-sized int16 copy or comparison mask is ever made."""
    if array.dtype.kind not in "fiu" or not array.size:
        return np.dtype(np.float32)
    info = np.iinfo(np.int16)
    for k0 in range(0, len(array), _CHECK_SLICES):
        slab = array[k0:k0 + _CHECK_SLICES]
        low, high = slab.min(), slab.max()  # NaN propagates and fails the range test
        if not (info.min <= low and high <= info.max and np.array_equal(slab.astype(np.int16), slab)):
            return np.dtype(np.float32)
    return np.dtype(np.int16)


def _shuffled_deflate(chunk: np.ndarray, level: int) -> bytes:
    """One chunk as HDF5's shuffle + deflate filters would store it."""
    raw = np.ascontiguousarray(chunk).view(np.uint8).reshape(-1, chunk.dtype.itemsize)
    return zlib.compress(np.ascontiguousarray(raw.T).tobytes(), level)


def _write_grid_dataset(f: h5py.File, name: str, data: np.ndarray, dtype: np.dtype,
                        level: int) -> None:
    """A chunked, shuffled, gzip-compressed 3-D dataset of ``dtype``; chunks compressed on all
    cores, each converted from ``data`` on its own (no converted copy of the whole grid).

    HDF5 compresses chunk by chunk in one thread. zlib releases the GIL, so compressing the chunks
    in a thread pool and handing them to HDF5 already filtered (direct chunk write) gives the same
    file, readable by any HDF5 reader, in a fraction of the time.
    """
    chunks = _volume_chunks(data.shape)
    ds = f.create_dataset(name, shape=data.shape, dtype=dtype, chunks=chunks,
                          compression="gzip", compression_opts=level, shuffle=True)
    origins = [(k, j, i) for k in range(0, data.shape[0], chunks[0])
               for j in range(0, data.shape[1], chunks[1])
               for i in range(0, data.shape[2], chunks[2])]

    def compress(origin):
        block = np.asarray(data[tuple(slice(o, o + c) for o, c in zip(origin, chunks))], dtype)
        if block.shape != chunks:  # edge chunks are stored full size
            full = np.zeros(chunks, dtype=dtype)
            full[tuple(slice(0, n) for n in block.shape)] = block
            block = full
        return origin, _shuffled_deflate(block, level)

    workers = min(4, os.cpu_count() or 1)
    batch = 16 * workers  # chunks in flight: compressed ones wait for HDF5 in memory
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for start in range(0, len(origins), batch):
            for origin, payload in pool.map(compress, origins[start:start + batch]):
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
    with new_h5_file(path, validate=check_record_file) as f:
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
                meta.attrs[key] = to_attr(value)

        provenance = dict(content.provenance)
        # a record that holds its stages' costs holds its writing's too: all of it but the
        # provenance's own attributes (written after), the layout check and the fsync
        costs = dict(provenance["costs"]) if isinstance(provenance.get("costs"), dict) else None
        writing = measured(costs, "write") if costs is not None else contextlib.nullcontext()
        with writing:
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
                dtype = (stored_volume_dtype(array) if name == "volume" else
                         np.dtype(np.uint8 if name == "labels" else np.uint16))
                _write_grid_dataset(f, name, array, dtype, level)

            if content.segmentation is not None:
                seg = f.create_group("segmentation")
                for key, value in sorted(content.segmentation.items()):
                    if key == "params":
                        seg.attrs["params"] = dumps(value)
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
            teeth.attrs["json"] = dumps(list(content.teeth))

            lm = f.create_group("landmarks")
            for name, xyz in sorted(content.landmarks.items()):
                lm.attrs[name] = np.asarray(xyz, dtype=float).reshape(3)
        if costs is not None:
            provenance["costs"] = costs

        prov = f.create_group("provenance")
        for key, value in sorted(provenance.items()):
            if isinstance(value, (dict, list, tuple)):
                prov.attrs[key] = dumps(value)
            elif value is not None:
                prov.attrs[key] = value
    return path


def describe_h5(path: Path) -> dict:
    """A JSON-able description of an HDF5 file: every object by path, with its attributes.

    Groups are ``{"type": "group", "attrs": {...}}``; datasets are ``{"type": "dataset",
    "dtype": "float32", "shape": [...], "chunks": [...] | None, "compression": str | None,
    "attrs": {...}}``. ``schemas/record.json`` is a JSON Schema over this description.
    """
    out: dict[str, dict] = {}

    def attrs_of(obj) -> dict:
        return {k: from_attr(v) for k, v in obj.attrs.items()}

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
            order = subject_field_order()
            self.meta = {k: from_attr(v) for k, v in
                         sorted(f["meta"].attrs.items(), key=lambda kv: order.get(kv[0], len(order)))}
            self.provenance = {}
            for k, v in f["provenance"].attrs.items():
                v = from_attr(v)
                if isinstance(v, str) and v[:1] in "[{":
                    with contextlib.suppress(ValueError):
                        v = json.loads(v)
                self.provenance[k] = v
            self.teeth = json.loads(f["teeth"].attrs["json"])
            self.landmarks = {k: np.asarray(v, dtype=float) for k, v in f["landmarks"].attrs.items()}
            self.segmentation = None
            if "segmentation" in f:
                seg = {k: from_attr(v) for k, v in f["segmentation"].attrs.items()}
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

    def _read(self, name: str, dtype=None) -> np.ndarray | None:
        """Dataset ``name`` whole, converted to ``dtype`` by HDF5 as it is read (no copy of the
        stored type alongside), or None when the record has no such dataset."""
        if name not in self._datasets:
            return None
        with h5py.File(self.path, "r") as f:
            return f[name][()] if dtype is None else f[name].astype(dtype)[()]

    def volume(self) -> Volume:
        """The gray-value volume with its geometry (LPS mm)."""
        array = self._read("volume", np.float32)  # int16 on disk when the values are integers
        if array is None:
            raise LookupError(f"record {self.record_id} was stored without its volume (--no-volume)")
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

    def content(self) -> RecordContent:
        """Everything the record file holds, as the :class:`RecordContent` that writes it again
        (volume, labels and meshes read into memory): for rewriting a record with a part changed."""
        g = self.geometry
        with h5py.File(self.path, "r") as f:
            meshes = {name: (f["meshes"][name]["vertices"][()], f["meshes"][name]["faces"][()])
                      for name in self._mesh_names}
        volume = self._read("volume", np.float32)
        return RecordContent(
            record_id=self.record_id, meta=dict(self.meta), provenance=dict(self.provenance),
            spacing=g["spacing"], origin=g["origin"], direction=g["direction"], shape=g["shape"],
            volume=volume,
            labels=self.labels(), instances=self.instances(),
            segmentation=None if self.segmentation is None else dict(self.segmentation),
            meshes=meshes, teeth=list(self.teeth),
            landmarks={k: v.tolist() for k, v in self.landmarks.items()})


