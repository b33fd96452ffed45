"""Subject metadata: the schemas, DICOM ages and the catalogued subject fields of a series.

The ingest pipeline calls, between reading a series and writing a record:

1. ``dentdb.manifest.read_manifest(path)`` once per ingest, then ``manifest.match(series_uid,
   folder)`` per series;
2. ``subject_metadata(series.subject_tags, row, salt)`` -> the catalogued subject fields
   (pseudonymous subject key, age, gender, ...) and warnings;
3. ``dentdb.deid.scrub_header(series.header, salt, series.subject_tags)`` -> the header without
   any identifying attribute; ``dentdb.deid.DEIDENTIFICATION`` goes into the record's provenance.

Vocabularies and field types come from ``schemas/subject.json`` and ``schemas/manifest.json`` (the one
definition); ``validate(record)`` enforces them.

What de-identification removes, and how pseudonyms are made, is in ``dentdb.deid`` alone.
"""
from __future__ import annotations

import datetime as _dt
import difflib
import re
from functools import lru_cache

from dentdb import schemas

from .deid import dicom_text, hash_uid, pseudonym

__all__ = [
    "MetadataError", "ManifestError", "parse_dicom_age", "validate", "first_schema_error",
    "schema_properties", "subject_metadata", "SUBJECT_FIELDS",
]


class MetadataError(ValueError):
    """Subject metadata that cannot be read or does not follow ``schemas/subject.json``."""


class ManifestError(ValueError):
    """A manifest file or row that cannot be read or does not follow ``schemas/manifest.json``."""


# ----------------------------------------------------------------------------------------------
# Schemas
# ----------------------------------------------------------------------------------------------

@lru_cache(maxsize=None)
def _validator(name: str):
    """Validator for ``schemas/<name>.json`` with the sibling schemas registered for ``$ref``."""
    # imported here: a query reads the schemas' fields, only manifests and records are validated
    from jsonschema import Draft202012Validator
    from referencing import Registry, Resource

    resources = [
        (schemas.load(n)["$id"], Resource.from_contents(schemas.load(n)))
        for n in ("subject", "manifest")
    ]
    return Draft202012Validator(schemas.load(name), registry=Registry().with_resources(resources))


def first_schema_error(instance: dict, name: str) -> tuple[str | None, str] | None:
    """The first schema violation in ``instance`` (in key order) as ``(field, message)``."""
    errors = list(_validator(name).iter_errors(instance))
    if not errors:
        return None
    order = {key: i for i, key in enumerate(instance)}
    properties = schemas.load(name)["properties"]

    def described(err) -> tuple[str | None, str]:
        if err.absolute_path:
            if err.validator in ("pattern", "not"):  # the regex itself would not help the reader
                rule = err.schema.get("description", "see schemas/")
                return str(err.absolute_path[0]), f"{err.instance!r} is not valid: {rule}"
            return str(err.absolute_path[0]), err.message
        if err.validator == "additionalProperties":
            extra = sorted(set(instance) - set(properties), key=lambda k: order.get(k, 0))[0]
            close = difflib.get_close_matches(extra, list(properties), n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            return extra, f"unknown field{hint}; known fields: {', '.join(properties)}"
        if err.validator == "anyOf" and name == "manifest":
            return None, "needs a 'series_uid' or a 'folder' key to match it to a series"
        return None, err.message

    described_errors = [described(e) for e in errors]
    return min(described_errors, key=lambda fe: order.get(fe[0], len(order)))


def validate(record: dict, schema: str = "subject", where: str = "metadata") -> dict:
    """Check ``record`` against ``schemas/<schema>.json``; ``None`` values count as unknown.

    Parameters
    ----------
    record : dict
        Field name -> value.
    schema : str
        Schema name ("subject" or "manifest").
    where : str
        What the record is, for the error message (e.g. "manifest.csv row 4").

    Returns
    -------
    dict
        ``record`` without its ``None`` values.

    Raises
    ------
    MetadataError
        ``"<where>, field 'gender': 'X' is not one of ['M', 'F', 'O']"``.
    """
    clean = {k: v for k, v in record.items() if v is not None}
    problem = first_schema_error(clean, schema)
    if problem is not None:
        fieldname, message = problem
        at = f", field '{fieldname}'" if fieldname else ""
        raise MetadataError(f"{where}{at}: {message}")
    return clean


def _resolve(fragment: dict, schema: dict) -> dict:
    """A schema fragment with ``$ref`` (local or ``subject.json#...``) and ``items`` resolved."""
    ref = fragment.get("$ref")
    if ref is not None:
        if ref.startswith("subject.json"):
            schema = schemas.load("subject")
        target = schema
        for part in ref.split("#", 1)[1].strip("/").split("/"):
            target = target[part]
        fragment = {**_resolve(target, schema), **{k: v for k, v in fragment.items() if k != "$ref"}}
    if isinstance(fragment.get("items"), dict):
        fragment = {**fragment, "items": _resolve(fragment["items"], schema)}
    return fragment


def schema_properties(name: str = "subject") -> dict[str, dict]:
    """Property name -> fully resolved JSON Schema fragment of ``schemas/<name>.json``."""
    schema = schemas.load(name)
    return {key: _resolve(fragment, schema) for key, fragment in schema["properties"].items()}


#: The subject fields a manifest may set and ``subject_metadata`` returns (besides ``subject``).
SUBJECT_FIELDS = ("age", "gender", "race", "repair", "jaw", "specimen_kind", "tooth_types")


# ----------------------------------------------------------------------------------------------
# Ages and pseudonyms
# ----------------------------------------------------------------------------------------------

_AGE_RE = re.compile(r"^(\d{3})([DWMY])$")
_DAYS_PER_YEAR = 365.25
_AGE_UNIT_YEARS = {"D": 1.0 / _DAYS_PER_YEAR, "W": 7.0 / _DAYS_PER_YEAR, "M": 1.0 / 12.0, "Y": 1.0}


def parse_dicom_age(value) -> float:
    """Convert a DICOM Age String (VR AS, ``nnnD|W|M|Y``) to years.

    Parameters
    ----------
    value : str
        E.g. ``"023Y"`` (23.0), ``"006M"`` (0.5), ``"010W"``, ``"003D"``.

    Returns
    -------
    float
        Age in years (days and weeks use 365.25 days per year).

    Raises
    ------
    MetadataError
        When the value is not four characters ``nnn`` + D/W/M/Y, naming the value.
    """
    text = str(value).strip() if value is not None else ""
    match = _AGE_RE.match(text)
    if not match:
        raise MetadataError(
            f"PatientAge {value!r} is not a DICOM age string (three digits + D, W, M or Y, e.g. '023Y')"
        )
    return int(match.group(1)) * _AGE_UNIT_YEARS[match.group(2)]


# ----------------------------------------------------------------------------------------------
# Subject metadata from DICOM + manifest
# ----------------------------------------------------------------------------------------------

# EthnicGroup (0010,2160) is free text (SH); these spellings map onto the race vocabulary.
_RACE_SYNONYMS = {
    "white": ("white", "caucasian", "european", "w"),
    "black": ("black", "african american", "african-american", "african", "afro-american", "b"),
    "asian": ("asian", "east asian", "south asian", "chinese", "japanese", "korean", "indian",
              "vietnamese", "filipino", "a"),
    "hispanic": ("hispanic", "latino", "latina", "latinx", "hispanic/latino", "h"),
    "other": ("other", "mixed", "multiracial", "native american", "american indian",
              "pacific islander", "middle eastern", "o"),
    "unknown": ("unknown", "unk", "not reported", "declined", "u"),
}
_RACE_LOOKUP = {syn: race for race, syns in _RACE_SYNONYMS.items() for syn in syns}
_SEX_LOOKUP = {"M": "M", "MALE": "M", "F": "F", "FEMALE": "F", "O": "O", "OTHER": "O"}
_REFERENCE_DATES = ("StudyDate", "SeriesDate", "AcquisitionDate", "ContentDate")


def _parse_da(text: str | None) -> _dt.date | None:
    try:
        return _dt.datetime.strptime(text, "%Y%m%d").date() if text else None
    except ValueError:
        return None


def _dicom_fields(tags: dict, warnings: list[str]) -> dict:
    """Subject fields readable from DICOM tags, in the schema's vocabularies."""
    fields = {}
    age_text = dicom_text(tags.get("PatientAge"))
    if age_text is not None:
        try:
            fields["age"] = parse_dicom_age(age_text)
        except MetadataError as exc:
            warnings.append(f"{exc}; age left unknown")
    if "age" not in fields:
        # Retain Patient Characteristics keeps the age; the birth date itself is never stored.
        birth = _parse_da(dicom_text(tags.get("PatientBirthDate")))
        scan = next((d for d in (_parse_da(dicom_text(tags.get(k))) for k in _REFERENCE_DATES) if d), None)
        if birth and scan and scan >= birth:
            fields["age"] = round((scan - birth).days / _DAYS_PER_YEAR, 2)
    sex = dicom_text(tags.get("PatientSex"))
    if sex is not None:
        if sex.upper() in _SEX_LOOKUP:
            fields["gender"] = _SEX_LOOKUP[sex.upper()]
        else:
            warnings.append(f"PatientSex {sex!r} is not M, F or O; gender left unknown")
    ethnic = dicom_text(tags.get("EthnicGroup"))
    if ethnic is not None:
        race = _RACE_LOOKUP.get(re.sub(r"\s+", " ", ethnic.lower()))
        if race is not None:
            fields["race"] = race
        else:
            # the free text itself is not echoed: it may hold anything an operator typed
            warnings.append(f"EthnicGroup ({len(ethnic)} characters) matches no race category; "
                            "race left unknown (set it in the manifest)")
    return fields


def subject_metadata(subject_tags: dict | None, manifest_row: dict | None,
                     salt: bytes) -> tuple[dict, list[str]]:
    """Merge DICOM demographics and the manifest row into the catalogued, non-identifying fields.

    Parameters
    ----------
    subject_tags : dict or None
        Raw DICOM tags by keyword (``SeriesRead.subject_tags``): PatientID, PatientAge,
        PatientSex, EthnicGroup, PatientBirthDate, StudyDate, StudyInstanceUID, SeriesInstanceUID...
    manifest_row : dict or None
        ``Manifest.match(...)`` result; its fields win over DICOM field by field.
    salt : bytes
        The database salt.

    Returns
    -------
    fields : dict
        Valid under ``schemas/subject.json``: ``subject`` (pseudonym of the manifest subject, else
        of PatientID, else of StudyInstanceUID, else of SeriesInstanceUID), ``study`` (hash of the
        StudyInstanceUID) when known, and whichever of age, gender, race, repair, jaw,
        specimen_kind, tooth_types are known. Nothing identifying.
    warnings : list of str
        Malformed or unmapped DICOM values, manifest/DICOM disagreements, key fallbacks.

    Raises
    ------
    MetadataError
        When no identifier at all is available for the subject key, or the merged result breaks
        the schema.
    """
    tags = dict(subject_tags or {})
    row = dict(manifest_row or {})
    warnings: list[str] = []
    fields = _dicom_fields(tags, warnings)
    for name in SUBJECT_FIELDS:
        if row.get(name) is None:
            continue
        dicom_value = fields.get(name)
        if dicom_value is not None and dicom_value != row[name] and not (
                name == "age" and abs(dicom_value - row[name]) < 1.0):
            warnings.append(f"{name}: manifest value {row[name]!r} overrides DICOM value {dicom_value!r}")
        fields[name] = row[name]

    key_sources = [("manifest subject", dicom_text(row.get("subject"))),
                   ("PatientID", dicom_text(tags.get("PatientID"))),
                   ("StudyInstanceUID", dicom_text(tags.get("StudyInstanceUID"))),
                   ("SeriesInstanceUID", dicom_text(tags.get("SeriesInstanceUID")))]
    source, identifier = next(((s, i) for s, i in key_sources if i), (None, None))
    if identifier is None:
        raise MetadataError("subject metadata: no manifest subject, PatientID, StudyInstanceUID or "
                            "SeriesInstanceUID to derive the subject key from")
    if source in ("StudyInstanceUID", "SeriesInstanceUID"):
        warnings.append(f"no PatientID or manifest subject: subject key derived from the {source}")
    fields["subject"] = pseudonym(identifier, salt)
    study_uid = dicom_text(tags.get("StudyInstanceUID"))
    if study_uid:
        fields["study"] = hash_uid(study_uid, salt)
    ordered = {k: fields[k] for k in ("subject", "study", *SUBJECT_FIELDS) if k in fields}
    return validate(ordered, "subject", where="subject metadata"), warnings


