"""Subject metadata and privacy: DICOM ages, the ingest manifest, pseudonyms and header scrubbing.

The store calls this module between reading a series and writing a record:

1. ``read_manifest(path)`` once per ingest, then ``manifest.match(series_uid, folder)`` per series;
2. ``subject_metadata(volume.header["dicom_subject"], row, salt)`` -> the catalogued subject fields
   (pseudonymous subject key, age, gender, ...) and warnings;
3. ``scrub_header(volume.header, salt=salt)`` -> the header without any identifying attribute;
4. ``DEIDENTIFICATION`` goes into the record's provenance.

Vocabularies and field types come from ``schemas/subject.json`` and ``schemas/manifest.json`` (the one
definition); ``validate(record)`` enforces them.

De-identification follows DICOM PS3.15 Annex E, Basic Application Level Confidentiality Profile with
the Retain Patient Characteristics Option: names, IDs, birth date, addresses, telephone numbers,
institution, physician and operator names, device serial numbers, station names, free-text
descriptions and comments, all dates and times, and private attributes are removed; instance UIDs are
replaced by salted hashes; age, sex, ethnic group, size and weight are kept.
"""
from __future__ import annotations

import csv
import datetime as _dt
import difflib
import hashlib
import hmac
import json
import re
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path, PurePosixPath

from jsonschema import Draft202012Validator
from referencing import Registry, Resource

from dentdb import schemas

__all__ = [
    "MetadataError", "ManifestError", "parse_dicom_age", "pseudonym", "hash_uid", "validate",
    "read_manifest", "Manifest", "subject_metadata", "scrub_header", "DEIDENTIFICATION",
    "SUBJECT_FIELDS",
]


class MetadataError(ValueError):
    """Subject metadata that cannot be read or does not follow ``schemas/subject.json``."""


class ManifestError(ValueError):
    """A manifest file or row that cannot be read or does not follow ``schemas/manifest.json``."""


# ----------------------------------------------------------------------------------------------
# Schemas
# ----------------------------------------------------------------------------------------------

@lru_cache(maxsize=None)
def _validator(name: str) -> Draft202012Validator:
    """Validator for ``schemas/<name>.json`` with the sibling schemas registered for ``$ref``."""
    resources = [
        (schemas.load(n)["$id"], Resource.from_contents(schemas.load(n)))
        for n in ("subject", "manifest")
    ]
    return Draft202012Validator(schemas.load(name), registry=Registry().with_resources(resources))


def _first_error(instance: dict, name: str) -> tuple[str | None, str] | None:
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
    problem = _first_error(clean, schema)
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


def _check_salt(salt: bytes) -> bytes:
    if not isinstance(salt, (bytes, bytearray)) or len(salt) < 16:
        raise MetadataError("salt must be at least 16 bytes (the database's secret salt), "
                            f"got {type(salt).__name__} of length {len(salt) if salt else 0}")
    return bytes(salt)


def _keyed_hash(domain: bytes, text: str, salt: bytes) -> str:
    digest = hmac.new(_check_salt(salt), domain + b"\0" + text.strip().encode("utf-8"), hashlib.sha256)
    return digest.hexdigest()[:16]


def pseudonym(identifier: str, salt: bytes) -> str:
    """Stable salted pseudonym of a subject identifier (PatientID or manifest subject).

    HMAC-SHA256 keyed by the database salt, first 16 hex digits (64 bits). The same identifier and
    salt always give the same pseudonym (so a patient scanned in two batches is one subject); without
    the salt it cannot be recomputed from a guessed PatientID. Surrounding whitespace is ignored.
    """
    text = str(identifier).strip()
    if not text:
        raise MetadataError("pseudonym: empty subject identifier")
    return _keyed_hash(b"dentdb-subject", text, salt)


def hash_uid(uid: str, salt: bytes) -> str:
    """Salted hash of a DICOM UID (16 hex digits); used as record identity and for stored UIDs."""
    text = str(uid).strip()
    if not text:
        raise MetadataError("hash_uid: empty UID")
    return _keyed_hash(b"dentdb-uid", text, salt)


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
        problem = _first_error(row, "manifest")
        if problem is not None:
            fieldname, message = problem
            at = f", field '{fieldname}'" if fieldname else ""
            raise ManifestError(f"{path.name} row {number}{at}: {message}")
    return Manifest(path=path, rows=[r for _, r in raw_rows], row_numbers=[n for n, _ in raw_rows])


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


def _text(value) -> str | None:
    """A DICOM value (str, PersonName, MultiValue, None) as stripped text, None when empty."""
    if value is None:
        return None
    text = str(value).strip()
    return text or None


def _parse_da(text: str | None) -> _dt.date | None:
    try:
        return _dt.datetime.strptime(text, "%Y%m%d").date() if text else None
    except ValueError:
        return None


def _dicom_fields(tags: dict, warnings: list[str]) -> dict:
    """Subject fields readable from DICOM tags, in the schema's vocabularies."""
    fields = {}
    age_text = _text(tags.get("PatientAge"))
    if age_text is not None:
        try:
            fields["age"] = parse_dicom_age(age_text)
        except MetadataError as exc:
            warnings.append(f"{exc}; age left unknown")
    if "age" not in fields:
        # Retain Patient Characteristics keeps the age; the birth date itself is never stored.
        birth = _parse_da(_text(tags.get("PatientBirthDate")))
        scan = next((d for d in (_parse_da(_text(tags.get(k))) for k in _REFERENCE_DATES) if d), None)
        if birth and scan and scan >= birth:
            fields["age"] = round((scan - birth).days / _DAYS_PER_YEAR, 2)
    sex = _text(tags.get("PatientSex"))
    if sex is not None:
        if sex.upper() in _SEX_LOOKUP:
            fields["gender"] = _SEX_LOOKUP[sex.upper()]
        else:
            warnings.append(f"PatientSex {sex!r} is not M, F or O; gender left unknown")
    ethnic = _text(tags.get("EthnicGroup"))
    if ethnic is not None:
        race = _RACE_LOOKUP.get(re.sub(r"\s+", " ", ethnic.lower()))
        if race is not None:
            fields["race"] = race
        else:
            # the free text itself is not echoed: it may hold anything an operator typed
            warnings.append(f"EthnicGroup ({len(ethnic)} characters) matches no race category; "
                            "race left unknown (set it in the manifest)")
    return fields


def subject_metadata(dicom_subject: dict | None, manifest_row: dict | None,
                     salt: bytes) -> tuple[dict, list[str]]:
    """Merge DICOM demographics and the manifest row into the catalogued, non-identifying fields.

    Parameters
    ----------
    dicom_subject : dict or None
        Raw DICOM tags by keyword (``Volume.header["dicom_subject"]``): PatientID, PatientAge,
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
    tags = dict(dicom_subject or {})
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

    key_sources = [("manifest subject", _text(row.get("subject"))),
                   ("PatientID", _text(tags.get("PatientID"))),
                   ("StudyInstanceUID", _text(tags.get("StudyInstanceUID"))),
                   ("SeriesInstanceUID", _text(tags.get("SeriesInstanceUID")))]
    source, identifier = next(((s, i) for s, i in key_sources if i), (None, None))
    if identifier is None:
        raise MetadataError("subject metadata: no manifest subject, PatientID, StudyInstanceUID or "
                            "SeriesInstanceUID to derive the subject key from")
    if source in ("StudyInstanceUID", "SeriesInstanceUID"):
        warnings.append(f"no PatientID or manifest subject: subject key derived from the {source}")
    fields["subject"] = pseudonym(identifier, salt)
    study_uid = _text(tags.get("StudyInstanceUID"))
    if study_uid:
        fields["study"] = hash_uid(study_uid, salt)
    ordered = {k: fields[k] for k in ("subject", "study", *SUBJECT_FIELDS) if k in fields}
    return validate(ordered, "subject", where="subject metadata"), warnings


# ----------------------------------------------------------------------------------------------
# Header scrubbing (PS3.15 Basic Profile + Retain Patient Characteristics)
# ----------------------------------------------------------------------------------------------

# Attributes of PS3.15 Table E.1-1 with action X/Z/D (removed here) that are neither dates/times
# nor UIDs (those are handled by rule below), grouped by what they identify.
_REMOVED_KEYWORDS = frozenset("""
    PatientName PatientID IssuerOfPatientID IssuerOfPatientIDQualifiersSequence TypeOfPatientID
    OtherPatientIDs OtherPatientIDsSequence OtherPatientNames PatientBirthName PatientMotherBirthName
    PatientBirthDate PatientBirthTime PatientBirthDateInAlternativeCalendar
    PatientDeathDateInAlternativeCalendar PatientAlternativeCalendar PatientAddress
    PatientTelephoneNumbers PatientTelecomInformation PatientReligiousPreference PatientComments
    PatientInsurancePlanCodeSequence PatientPrimaryLanguageCodeSequence PatientState
    PatientInstitutionResidence MedicalRecordLocator MilitaryRank BranchOfService CountryOfResidence
    RegionOfResidence Occupation AdditionalPatientHistory MedicalAlerts Allergies SpecialNeeds
    ResponsiblePerson ResponsiblePersonRole ResponsibleOrganization PatientSpeciesCodeSequence
    ReferencedPatientSequence ReferencedPatientPhotoSequence CurrentPatientLocation
    AdmissionID IssuerOfAdmissionIDSequence AdmittingDiagnosesDescription AdmittingDiagnosesCodeSequence
    ServiceEpisodeID ServiceEpisodeDescription IssuerOfServiceEpisodeIDSequence VisitComments
    ReferringPhysicianName ReferringPhysicianAddress ReferringPhysicianTelephoneNumbers
    ReferringPhysicianIdentificationSequence ConsultingPhysicianName
    ConsultingPhysicianIdentificationSequence PerformingPhysicianName
    PerformingPhysicianIdentificationSequence NameOfPhysiciansReadingStudy
    PhysiciansReadingStudyIdentificationSequence PhysiciansOfRecord
    PhysiciansOfRecordIdentificationSequence RequestingPhysician RequestingPhysicianIdentificationSequence
    ScheduledPerformingPhysicianName ScheduledPerformingPhysicianIdentificationSequence
    OperatorsName OperatorIdentificationSequence ReviewerName VerifyingObserverName
    VerifyingObserverIdentificationCodeSequence VerifyingObserverSequence PersonName PersonAddress
    PersonTelephoneNumbers PersonTelecomInformation PersonIdentificationCodeSequence
    ContentCreatorName ContentCreatorIdentificationCodeSequence EvaluatorName HumanPerformerName
    HumanPerformerOrganization OrderEnteredBy OrderEntererLocation OrderCallbackPhoneNumber
    OrderCallbackTelecomInformation IntendedRecipientsOfResultsIdentificationSequence
    InstitutionName InstitutionAddress InstitutionalDepartmentName InstitutionCodeSequence
    InstitutionalDepartmentTypeCodeSequence StationName StationAETitle ScheduledStationAETitle
    PerformedStationAETitle ScheduledStationName PerformedStationName PerformedLocation
    ScheduledProcedureStepLocation DeviceSerialNumber DeviceLabel DeviceDescription DetectorID
    GantryID PlateID CassetteID GeneratorID SourceSerialNumber XRayDetectorID XRayDetectorLabel
    DeviceAlternateIdentifier ManufacturerDeviceIdentifier UniqueDeviceIdentifier
    AccessionNumber IssuerOfAccessionNumberSequence StudyID RequestedProcedureID
    RequestedProcedureDescription RequestedProcedureCodeSequence RequestedProcedureLocation
    ScheduledProcedureStepID ScheduledProcedureStepDescription PerformedProcedureStepID
    PerformedProcedureStepDescription PerformedProcedureCodeSequence RequestAttributesSequence
    PlacerOrderNumberImagingServiceRequest FillerOrderNumberImagingServiceRequest
    ReasonForStudy ReasonForTheRequestedProcedure ReasonForRequestedProcedureCodeSequence
    RequestedContrastAgent RequestingService StudyComments StudyDescription SeriesDescription
    ProtocolName ImageComments DerivationDescription TextComments TextString FrameComments
    AcquisitionComments InterpretationAuthor InterpretationRecorder InterpretationTranscriber
    InterpretationApproverSequence InterpretationText InterpretationDiagnosisDescription
    ResultsIDIssuer ResultsComments ReferencedStudySequence ReferencedPerformedProcedureStepSequence
    ReferencedImageSequence SourceImageSequence ModifiedAttributesSequence OriginalAttributesSequence
    DigitalSignaturesSequence ContributingEquipmentSequence OverlayComments OverlayLabel
    ImagePathFilterTypeStackCodeSequence SlideIdentifier ContainerIdentifier SpecimenAccessionNumber
    SpecimenIdentifier SpecimenDescriptionSequence IdentifyingComments ClinicalTrialSponsorName
    ClinicalTrialProtocolID ClinicalTrialProtocolName ClinicalTrialSiteID ClinicalTrialSiteName
    ClinicalTrialSubjectID ClinicalTrialSubjectReadingID ClinicalTrialTimePointID
    ClinicalTrialTimePointDescription ClinicalTrialCoordinatingCenterName
    StorageMediaFileSetID FiducialUID
""".split())

# Retain Patient Characteristics Option (PS3.15 E.3.3): kept as they describe, not identify.
_RETAINED_CHARACTERISTICS = ("PatientAge", "PatientSex", "PatientSize", "PatientWeight",
                             "EthnicGroup", "SmokingStatus", "PregnancyStatus", "PatientSexNeutered",
                             "PatientSpeciesDescription", "PatientBreedDescription")

# UIDs naming a kind of object (not an instance) identify nobody and are kept as they are.
_KEPT_UIDS = frozenset(("SOPClassUID", "MediaStorageSOPClassUID", "ReferencedSOPClassUID",
                        "TransferSyntaxUID", "ImplementationClassUID", "RelatedGeneralSOPClassUID",
                        "OriginalSpecializedSOPClassUID", "CodingSchemeUID",
                        "ReferencedSOPClassUIDInFile", "ReferencedTransferSyntaxUIDInFile"))

_TAG_RE = re.compile(r"^\(?(?:0x)?([0-9A-Fa-f]{4}),?\s*([0-9A-Fa-f]{4})\)?$")
_IDENTIFYING_WORDS = ("Physician", "Operator", "Institution", "Address", "Telephone", "Telecom",
                      "Birth", "PersonName", "Signature")

DEIDENTIFICATION = {
    "standard": "DICOM PS3.15 Annex E (Attribute Confidentiality Profiles)",
    "profile": "Basic Application Level Confidentiality Profile",
    "options": ["Retain Patient Characteristics Option"],
    "PatientIdentityRemoved": "YES",
    "DeidentificationMethod": "dentdb Basic Profile with Retain Patient Characteristics",
    "DeidentificationMethodCodeSequence": [
        {"CodeValue": "113100", "CodingSchemeDesignator": "DCM",
         "CodeMeaning": "Basic Application Confidentiality Profile"},
        {"CodeValue": "113108", "CodingSchemeDesignator": "DCM",
         "CodeMeaning": "Retain Patient Characteristics Option"},
    ],
    "removed_attributes": sorted(_REMOVED_KEYWORDS),
    "removed_by_rule": [
        "keywords are compared case- and underscore-insensitively (PatientName = patient_name)",
        "every date, time of day and date-time (StudyDate, AcquisitionTime, ...; no Retain "
        "Longitudinal Temporal Information option); durations such as ExposureTime are kept",
        "every Patient* keyword not in retained_patient_characteristics",
        "every keyword containing " + ", ".join(_IDENTIFYING_WORDS),
        "private attributes (odd group) and tags that are not known DICOM keywords",
        "the raw demographic block dicom_subject (consumed by subject_metadata)",
        "values still containing the patient's name or ID, or a raw instance UID under another key",
    ],
    "hashed_attributes": "every keyword ending in UID except class/syntax UIDs: replaced by "
                         "HMAC-SHA256 with the database salt (16 hex digits), removed without salt",
    "retained_patient_characteristics": list(_RETAINED_CHARACTERISTICS),
    "subject_key": "HMAC-SHA256 keyed by the database salt of the manifest subject, else PatientID, "
                   "else StudyInstanceUID (16 hex digits)",
}

# Time-valued keywords that are durations or acquisition parameters, not moments: kept.
_DURATIONS = frozenset(("ExposureTime", "ExposureTimeInms", "ExposureTimeInuS", "FrameTime",
                        "RevolutionTime", "RepetitionTime", "EchoTime", "InversionTime",
                        "TriggerTime", "RotationTime", "FrameTimeVector", "ActualFrameDuration"))


def _norm(keyword: str) -> str:
    """Keyword folded for the rules, so 'PatientName', 'patient_name' and 'patientname' agree."""
    return keyword.replace("_", "").replace(" ", "").lower()


_REMOVED_NORM = frozenset(_norm(k) for k in _REMOVED_KEYWORDS)
_RETAINED_NORM = frozenset(_norm(k) for k in (*_RETAINED_CHARACTERISTICS, "PatientPosition",
                                              "PatientOrientation"))
_KEPT_UIDS_NORM = frozenset(_norm(k) for k in _KEPT_UIDS)
_DURATIONS_NORM = frozenset(_norm(k) for k in _DURATIONS)
_IDENTIFYING_NORM = tuple(_norm(w) for w in _IDENTIFYING_WORDS)


def _keyword(key) -> str | None:
    """The DICOM keyword of a header key (keywords pass; '(0010,0010)' or '0x00100010' looked up);
    None for private or unknown tags."""
    if isinstance(key, int):  # a pydicom Tag or a plain 0xGGGGEEEE number
        group, element = key >> 16, key & 0xFFFF
    else:
        match = _TAG_RE.match(str(key))
        if not match:
            return str(key)
        group, element = int(match.group(1), 16), int(match.group(2), 16)
    if group % 2 == 1:
        return None  # private attribute
    from pydicom.datadict import keyword_for_tag
    return keyword_for_tag((group << 16) | element) or None


def _removed(norm: str) -> bool:
    """True for identifying attributes (``norm`` from ``_norm``); UIDs are handled separately."""
    if norm in _RETAINED_NORM:
        return False
    is_moment = norm not in _DURATIONS_NORM and (
        "date" in norm or norm.endswith("time") or norm.startswith("timeof") or "timezone" in norm)
    return (norm in _REMOVED_NORM or is_moment or norm.startswith("patient")
            or any(word in norm for word in _IDENTIFYING_NORM))


def _is_instance_uid(norm: str) -> bool:
    return norm.endswith("uid") and norm not in _KEPT_UIDS_NORM


def _phi_strings(dicom_subject) -> list[str]:
    """Identifying strings of the raw demographic block to hunt for in remaining values."""
    if not isinstance(dicom_subject, dict):
        return []
    found = []
    for key in ("PatientName", "PatientID", "OtherPatientIDs", "OtherPatientNames",
                "PatientBirthDate", "PatientAddress", "PatientTelephoneNumbers"):
        text = _text(dicom_subject.get(key))
        if text is None:
            continue
        # a PersonName "Doe^Jane" also appears as "Doe", "Jane"; short fragments would over-match
        found.extend(p.lower() for p in re.split(r"[\^=\\]", text) + [text] if len(p.strip()) >= 3)
    return sorted(set(found), key=len, reverse=True)


def _instance_uids(value) -> set[str]:
    """Every instance UID value anywhere in a (nested) header, to catch copies under other names."""
    found = set()
    if isinstance(value, dict):
        for key, item in value.items():
            keyword = _keyword(key)
            if keyword is not None and _is_instance_uid(_norm(keyword)):
                found.update(str(u).strip() for u in (item if isinstance(item, (list, tuple)) else [item])
                             if _text(u))
            else:
                found |= _instance_uids(item)
    elif isinstance(value, (list, tuple)):
        for item in value:
            found |= _instance_uids(item)
    return found


_DROP = object()  # marks a value to leave out


def _scrub(value, salt: bytes | None, phi: list[str]):
    """Scrub one value: dicts and sequences recursively; a value holding PHI text -> _DROP."""
    if isinstance(value, dict):
        return _scrub_dict(value, salt, phi)
    if isinstance(value, (list, tuple)):
        items = [_scrub(v, salt, phi) for v in value]
        return [v for v in items if v is not _DROP]
    if isinstance(value, (str, bytes)) and phi:
        text = value.decode("latin-1") if isinstance(value, bytes) else value
        if any(p in text.lower() for p in phi):
            return _DROP
    return value


def _scrub_dict(header: dict, salt: bytes | None, phi: list[str]) -> dict:
    out = {}
    for key, value in header.items():
        keyword = _keyword(key)
        norm = _norm(keyword) if keyword is not None else None
        if norm is None or norm == "dicomsubject" or _removed(norm):
            continue
        if _is_instance_uid(norm):
            if salt is not None and _text(value):
                out[key] = ([hash_uid(v, salt) for v in value if _text(v)] if isinstance(value, (list, tuple))
                            else hash_uid(value, salt))
            continue
        value = _scrub(value, salt, phi)
        if value is not _DROP:
            out[key] = value
    return out


def scrub_header(header: dict, salt: bytes | None = None) -> dict:
    """A copy of a header dict with every identifying attribute removed (PS3.15 Basic Profile).

    Parameters
    ----------
    header : dict
        DICOM facts keyed by keyword (or tag strings like ``"(0010,0010)"``), possibly nested
        (dicts and lists of dicts, as sequences are). ``header["dicom_subject"]`` is dropped whole:
        call ``subject_metadata`` on it first.
    salt : bytes, optional
        Database salt. Instance UIDs (StudyInstanceUID, SeriesInstanceUID, FrameOfReferenceUID, ...)
        are replaced by ``hash_uid(uid, salt)``; without a salt they are removed.

    Returns
    -------
    dict
        The scrubbed copy. What is removed is listed in ``DEIDENTIFICATION``: the attributes of
        PS3.15 Table E.1-1 dentdb knows, all dates and times of day, Patient* attributes except the
        retained characteristics (age, sex, size, weight, ethnic group, ...), anything naming a
        physician, operator, institution, address or telephone, private tags, and any remaining
        string that contains the patient's name or ID from ``dicom_subject`` or an instance UID
        (e.g. a raw SeriesInstanceUID copied under a non-DICOM key).
    """
    if not isinstance(header, dict):
        raise MetadataError(f"scrub_header: expected a dict, got {type(header).__name__}")
    if salt is not None:
        _check_salt(salt)
    phi = _phi_strings(header.get("dicom_subject")) + sorted(_instance_uids(header), key=len, reverse=True)
    return _scrub_dict(header, salt, phi)
