"""The catalogue: one row per record, columnar in ``catalog.h5``, rebuilt from the records.

The records are the truth: the catalogue stores each record file's fingerprint (inode, size,
mtime) so that a reader sees which rows are stale and rebuilds only those.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pandas as pd

from .record import Record, dumps, new_h5_file

__all__ = ["catalog_row", "frame_from_rows", "write_catalog", "read_catalog", "fingerprint",
           "fingerprints_match", "CATALOG_FORMAT_VERSION", "CATALOG_EXTRA_FIELDS"]

CATALOG_FORMAT_VERSION = 1
# Catalog columns every record has, whatever its metadata; subject fields come after these.
_BASE_COLUMNS = ("record_id",)
# Catalog columns beyond schemas/subject.json (filter kinds for dentdb.query).
CATALOG_EXTRA_FIELDS = {"has_volume": "boolean", "has_labels": "boolean", "n_meshes": "integer",
                        "ingested": "string"}

# --------------------------------------------------------------------------------------------
# catalog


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
        return kind, np.array([dumps(v) for v in values], dtype=h5py.string_dtype())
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


def frame_from_rows(rows: list[dict]) -> pd.DataFrame:
    """The catalog frame of ``rows``, with exactly the cell types a catalog read from disk has."""
    columns = _catalog_columns(rows)
    data = {}
    for name in columns:
        kind, values = _encode_column([row.get(name) for row in rows])
        data[name] = _decode_column(kind, values.astype(object) if kind in ("str", "json") else values)
    return pd.DataFrame(data, columns=columns)


def write_catalog(path: Path, rows: list[dict], fingerprints: dict[str, tuple]) -> None:
    columns = _catalog_columns(rows)
    with new_h5_file(path) as f:
        f.attrs["format"] = "dentdb-catalog"
        f.attrs["format_version"] = CATALOG_FORMAT_VERSION
        f.attrs["columns"] = dumps(columns)
        cols = f.create_group("columns")
        for name in columns:
            kind, data = _encode_column([row.get(name) for row in rows])
            ds = cols.create_dataset(name, data=data, compression="gzip" if len(rows) > 1000 else None)
            ds.attrs["kind"] = kind
        ids = [row["record_id"] for row in rows]
        fp = np.array([fingerprints[i] for i in ids], dtype=np.int64).reshape(len(ids), 3)
        f.create_dataset("fingerprints", data=fp)


def read_catalog(path: Path) -> tuple[list[str], pd.DataFrame, np.ndarray] | None:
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


def fingerprints_match(ids: list[str], stored: np.ndarray, current: dict[str, tuple]) -> np.ndarray:
    """Per catalog row: does the record file still have the fingerprint the catalog saw?"""
    now = np.array([current.get(i, (-1, -1, -1)) for i in ids], dtype=np.int64).reshape(-1, 3)
    return np.all(now == stored.reshape(-1, 3), axis=1)


def _from_json_cell(text: str):
    value = json.loads(text)
    return tuple(value) if isinstance(value, list) else value




def fingerprint(path: Path) -> tuple[int, int, int]:
    """(inode, size, mtime) of a record file: changes whenever the file is replaced."""
    st = path.stat()
    return (st.st_ino, st.st_size, st.st_mtime_ns)
