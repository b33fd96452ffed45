"""The catalogue: one row per record, columnar in ``catalog.h5``, rebuilt from the records.

The records are the truth: the catalogue stores each record file's fingerprint (inode, size,
mtime) so that a reader sees which rows are stale and rebuilds only those.
"""
from __future__ import annotations

import json
import os
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

from .query import is_missing
from .record import Record, dumps, new_h5_file

if TYPE_CHECKING:  # pandas is imported only when a DataFrame is asked for
    import pandas as pd

__all__ = ["CatalogTable", "catalog_row", "write_catalog", "read_catalog", "fingerprint",
           "record_fingerprints", "fingerprints_match", "CATALOG_FORMAT_VERSION", "CATALOG_EXTRA_FIELDS"]

CATALOG_FORMAT_VERSION = 2  # 2: text columns dictionary-encoded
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


def _encode_column(values: list) -> tuple[str, dict[str, np.ndarray]]:
    """(kind, arrays) of one catalog column as stored in catalog.h5.

    Numbers and flags are one array (``values``). Text is dictionary-encoded, as columnar formats
    do: ``codes`` (int32, one per row) index the distinct values, stored as one UTF-8 byte string
    (``text``) cut at ``offsets``. Catalog text repeats a lot (vocabularies, spacings, tooth lists)
    and numbers read far faster than 10,000 variable-length strings.
    """
    kind = _column_kind(values)
    if kind in ("str", "json"):
        texts = ["" if v is None else v for v in values] if kind == "str" else [dumps(v) for v in values]
        distinct: dict[str, int] = {}
        codes = np.array([distinct.setdefault(t, len(distinct)) for t in texts], dtype=np.int32)
        encoded = [t.encode("utf-8") for t in distinct]
        offsets = np.cumsum([0] + [len(b) for b in encoded], dtype=np.int64)
        return kind, {"codes": codes, "text": np.frombuffer(b"".join(encoded), np.uint8),
                      "offsets": offsets}
    if kind == "float":
        return kind, {"values": np.array([np.nan if v is None else v for v in values], dtype=float)}
    return kind, {"values": np.array(values, dtype=np.int64 if kind == "int" else bool)}


def _decode_column(kind: str, arrays: dict[str, np.ndarray]):
    """A stored catalog column as table cells: None for missing text, tuples for lists."""
    if kind not in ("str", "json"):
        return arrays["values"]
    raw, offsets = arrays["text"].tobytes(), arrays["offsets"]
    cells = np.empty(len(offsets) - 1, dtype=object)  # filled one by one: a tuple is one cell
    for index, (a, b) in enumerate(zip(offsets[:-1], offsets[1:])):
        text = raw[a:b].decode("utf-8")
        cells[index] = (text or None) if kind == "str" else _from_json_cell(text)
    return cells[arrays["codes"]]


class CatalogTable(Mapping):
    """The catalogue as columns: name -> 1-D numpy array, one row per record, in record-id order.

    Numbers and flags are numeric arrays; text, lists (as tuples) and mixed cells are object
    arrays with None where a value is missing. A mapping of columns is what
    :meth:`dentdb.query.Filter.mask` filters, so the command line answers without pandas (whose
    import alone takes longer than a query); :meth:`to_frame` gives the DataFrame.
    """

    def __init__(self, columns: Mapping[str, np.ndarray]):
        # read-only views: the store hands out its cached table, which nobody may change (the
        # arrays handed in stay as writable as they were)
        self._columns = {name: np.asarray(values).view() for name, values in columns.items()}
        for values in self._columns.values():
            values.flags.writeable = False
        lengths = {len(v) for v in self._columns.values()}
        if len(lengths) > 1:
            raise ValueError(f"catalogue columns of different lengths {sorted(lengths)}")
        self._n = lengths.pop() if lengths else 0

    @classmethod
    def from_rows(cls, rows: list[dict], columns: list[str] | None = None) -> CatalogTable:
        """The table of ``rows`` (dicts), with exactly the cells a catalogue read from disk has;
        ``columns`` fixes the columns and their order (a column no row has is all missing)."""
        names = _catalog_columns(rows) if columns is None else list(columns)
        return cls({name: _decode_column(*_encode_column([row.get(name) for row in rows]))
                    for name in names})

    def __getitem__(self, name: str) -> np.ndarray:
        return self._columns[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._columns)

    def __len__(self) -> int:
        """The number of columns (a Mapping's length); ``n_rows`` is the number of records."""
        return len(self._columns)

    @property
    def n_rows(self) -> int:
        return self._n

    @property
    def columns(self) -> list[str]:
        return list(self._columns)

    def take(self, rows: np.ndarray) -> CatalogTable:
        """The rows selected by a boolean mask or an index array, in that order."""
        return CatalogTable({name: values[rows] for name, values in self._columns.items()})

    def select(self, columns: list[str]) -> CatalogTable:
        """These columns only, in this order."""
        return CatalogTable({name: self._columns[name] for name in columns})

    def rows(self) -> list[dict]:
        """One dict per row; missing cells are None, numbers plain Python numbers."""
        cells = [[None if is_missing(v) else v for v in values.tolist()]
                 for values in self._columns.values()]
        return [dict(zip(self._columns, row)) for row in zip(*cells)]

    def to_frame(self) -> pd.DataFrame:
        import pandas as pd

        return pd.DataFrame(self._columns, columns=self.columns)


def write_catalog(path: Path, rows: list[dict], fingerprints: dict[str, tuple]) -> None:
    columns = _catalog_columns(rows)
    with new_h5_file(path) as f:
        f.attrs["format"] = "dentdb-catalog"
        f.attrs["format_version"] = CATALOG_FORMAT_VERSION
        f.attrs["columns"] = dumps(columns)
        cols = f.create_group("columns")
        compression = "gzip" if len(rows) > 1000 else None
        for name in columns:
            kind, arrays = _encode_column([row.get(name) for row in rows])
            column = cols.create_group(name)
            column.attrs["kind"] = kind
            for part, values in arrays.items():
                column.create_dataset(part, data=values, compression=compression if values.size else None)
        ids = [row["record_id"] for row in rows]
        fp = np.array([fingerprints[i] for i in ids], dtype=np.int64).reshape(len(ids), 3)
        f.create_dataset("fingerprints", data=fp)


def read_catalog(path: Path) -> tuple[list[str], CatalogTable, np.ndarray] | None:
    """(record ids, catalogue table, fingerprints (n, 3)), or None when missing or unreadable."""
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("format_version") != CATALOG_FORMAT_VERSION:
                return None
            columns = json.loads(f.attrs["columns"])
            data = {}
            for name in columns:
                column = f["columns"][name]
                data[name] = _decode_column(column.attrs["kind"],
                                            {part: column[part][()] for part in column})
            fp = f["fingerprints"][()]
    except (OSError, KeyError, ValueError):
        return None
    table = CatalogTable(data)
    return table["record_id"].tolist(), table, fp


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


def record_fingerprints(folder: Path) -> dict[str, tuple[int, int, int]]:
    """Record id -> :func:`fingerprint` of every record file (``<id>.h5``, no hidden or temporary
    files) in ``folder``; one directory scan, no path objects (a catalogue of 10,000 records is
    checked on every query)."""
    fingerprints: dict[str, tuple[int, int, int]] = {}
    if not os.path.isdir(folder):  # a database folder whose first record is not written yet
        return fingerprints
    with os.scandir(folder) as entries:
        for entry in entries:
            name = entry.name
            if name.endswith(".h5") and not name.startswith("."):
                try:
                    st = entry.stat()
                except FileNotFoundError:  # replaced or removed during the scan
                    continue
                fingerprints[name[:-3]] = (st.st_ino, st.st_size, st.st_mtime_ns)
    return fingerprints
