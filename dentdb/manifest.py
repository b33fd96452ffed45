"""The ingest manifest: a CSV or JSON table of subject fields matched to series.

A row is matched to a series by ``series_uid`` (exact SeriesInstanceUID) or by ``folder`` (the
series folder relative to the ingest root; the deepest matching folder wins). Fields and
vocabularies follow ``schemas/manifest.json``; a bad row is a :class:`ManifestError` naming the row
and the field.
"""
from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

from .metadata import ManifestError, MetadataError, first_schema_error, parse_dicom_age, schema_properties

__all__ = ["Manifest", "read_manifest", "ManifestError"]


# ----------------------------------------------------------------------------------------------
# Manifest
# ----------------------------------------------------------------------------------------------

_KEY_FIELDS = ("series_uid", "folder")


def _folder_parts(folder) -> tuple[str, ...]:
    """Normalised parts of a relative series folder ('./a\\b/' -> ('a', 'b'))."""
    text = str(folder).replace("\\", "/")
    return tuple(p for p in PurePosixPath(text).parts if p not in ("", ".", "/"))


def _csv_value(name: str, text: str, prop: dict, where: str):
    """Convert one CSV cell to the JSON type the schema expects for ``name``."""
    kind = prop.get("type")
    if kind == "array":
        return [item.strip() for item in text.split(";") if item.strip()]
    if kind in ("number", "integer"):
        try:
            return float(text) if kind == "number" else int(text)
        except ValueError:
            if name == "age":  # a DICOM-style age ("023Y") is accepted in the manifest too
                try:
                    return parse_dicom_age(text)
                except MetadataError:
                    pass
            raise ManifestError(f"{where}, field '{name}': {text!r} is not a number") from None
    return text


@dataclass
class Manifest:
    """Validated manifest rows and their matching to series.

    Attributes
    ----------
    path : Path
        The manifest file.
    rows : list of dict
        Validated rows (types converted, empty cells dropped), including the key field.
    row_numbers : list of int
        Row number of each row as error messages count it (CSV: spreadsheet row, header = 1).
    """

    path: Path
    rows: list[dict]
    row_numbers: list[int]
    _by_uid: dict = field(default_factory=dict, repr=False)
    _by_folder: dict = field(default_factory=dict, repr=False)
    _matched: set = field(default_factory=set, repr=False)

    def __post_init__(self):
        for index, row in enumerate(self.rows):
            for key, table, norm in (("series_uid", self._by_uid, str),
                                     ("folder", self._by_folder, _folder_parts)):
                if key not in row:
                    continue
                value = norm(row[key])
                if value in table:
                    raise ManifestError(
                        f"{self.path.name} row {self.row_numbers[index]}, field '{key}': "
                        f"{row[key]!r} already used by row {self.row_numbers[table[value]]}")
                table[value] = index

    def __len__(self) -> int:
        return len(self.rows)

    def match(self, series_uid: str | None = None, folder=None) -> dict | None:
        """The subject fields for a series, or None when no row matches.

        Parameters
        ----------
        series_uid : str, optional
            The series' exact SeriesInstanceUID (a matching row wins over folder rows).
        folder : str or PurePath, optional
            The series folder relative to the ingest root. A folder row matches a series in that
            folder or anywhere below it; the deepest matching folder row wins.

        Returns
        -------
        dict or None
            The row's subject fields (without the key columns).
        """
        index = self._by_uid.get(str(series_uid).strip()) if series_uid is not None else None
        if index is None and folder is not None:
            parts = _folder_parts(folder)
            for depth in range(len(parts), 0, -1):
                index = self._by_folder.get(parts[:depth])
                if index is not None:
                    break
        if index is None:
            return None
        self._matched.add(index)
        return {k: v for k, v in self.rows[index].items() if k not in _KEY_FIELDS}

    def unmatched_rows(self) -> list[int]:
        """Row numbers no ``match`` call has used so far (worth a warning after an ingest)."""
        return [self.row_numbers[i] for i in range(len(self.rows)) if i not in self._matched]


def read_manifest(path) -> Manifest:
    """Read and validate a manifest (CSV with a header line, or a JSON list of objects).

    The format is described in ``schemas/manifest.json``: a key column ``series_uid`` or
    ``folder``, plus subject fields; CSV cells that are empty mean unknown, ``tooth_types`` is
    semicolon-separated. The ``.json`` suffix selects JSON, anything else is read as CSV.

    Raises
    ------
    ManifestError
        Naming the file, row and field: ``"manifest.csv row 4, field 'gender': 'X' is not one of
        ['M', 'F', 'O']"``; also for unreadable files and duplicate keys.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise ManifestError(f"manifest {path}: cannot read ({exc})") from None
    properties = schema_properties("manifest")
    raw_rows: list[tuple[int, dict]] = []
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ManifestError(f"manifest {path.name}: not valid JSON ({exc})") from None
        if not isinstance(data, list) or not all(isinstance(r, dict) for r in data):
            raise ManifestError(f"manifest {path.name}: expected a JSON list of objects")
        raw_rows = [(i + 1, {k: v for k, v in r.items() if v is not None and v != ""})
                    for i, r in enumerate(data)]
    else:
        reader = csv.reader(text.splitlines())
        header = [h.strip() for h in next(reader, [])]
        if not any(header):
            raise ManifestError(f"manifest {path.name}: empty file (expected a header line)")
        if len(set(header)) != len(header):
            duplicates = sorted({h for h in header if header.count(h) > 1})
            raise ManifestError(f"manifest {path.name} row 1: duplicate columns {duplicates}")
        for number, cells in enumerate(reader, start=2):
            if not any(c.strip() for c in cells):
                continue
            where = f"{path.name} row {number}"
            if len(cells) > len(header):
                raise ManifestError(f"{where}: {len(cells)} cells but the header has {len(header)}")
            row = {}
            for name, cell in zip(header, cells):
                cell = cell.strip()
                if cell:
                    row[name] = _csv_value(name, cell, properties.get(name, {}), where)
            raw_rows.append((number, row))
    for number, row in raw_rows:
        problem = first_schema_error(row, "manifest")
        if problem is not None:
            fieldname, message = problem
            at = f", field '{fieldname}'" if fieldname else ""
            raise ManifestError(f"{path.name} row {number}{at}: {message}")
    return Manifest(path=path, rows=[r for _, r in raw_rows], row_numbers=[n for n, _ in raw_rows])


