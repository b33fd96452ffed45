"""The privacy boundary: pseudonyms, UID hashes and header scrubbing, in one file to audit.

De-identification follows DICOM PS3.15 Annex E, Basic Application Level Confidentiality Profile with
the Retain Patient Characteristics Option: names, IDs, birth date, addresses, telephone numbers,
institution, physician and operator names, device serial numbers, station names, free-text
descriptions and comments, all dates and times, and private attributes are removed; instance UIDs are
replaced by salted hashes; age, sex, ethnic group, size and weight are kept. ``DEIDENTIFICATION``
describes this profile and goes into every record's provenance.

Pseudonyms and UID hashes are HMAC-SHA256 keyed by the database salt: without the salt they cannot
be recomputed from a guessed identifier.
"""
from __future__ import annotations

import hashlib
import hmac
import re

__all__ = ["DeidentificationError", "pseudonym", "hash_uid", "scrub_header", "dicom_text",
           "DEIDENTIFICATION"]


class DeidentificationError(ValueError):
    """Input the de-identification cannot work with (a missing or short salt, a non-dict header)."""


def dicom_text(value) -> str | None:
    """A DICOM value (str, PersonName, MultiValue, None) as stripped text, None when empty."""
    if value is None:
        return None
    text = str(value).strip()
    return text or None


# ----------------------------------------------------------------------------------------------
# Pseudonyms
# ----------------------------------------------------------------------------------------------

def _check_salt(salt: bytes) -> bytes:
    if not isinstance(salt, (bytes, bytearray)) or len(salt) < 16:
        raise DeidentificationError("salt must be at least 16 bytes (the database's secret salt), "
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
        raise DeidentificationError("pseudonym: empty subject identifier")
    return _keyed_hash(b"dentdb-subject", text, salt)


def hash_uid(uid: str, salt: bytes) -> str:
    """Salted hash of a DICOM UID (16 hex digits); used as record identity and for stored UIDs."""
    text = str(uid).strip()
    if not text:
        raise DeidentificationError("hash_uid: empty UID")
    return _keyed_hash(b"dentdb-uid", text, salt)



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


def _phi_strings(subject_tags) -> list[str]:
    """Identifying strings of the raw demographic block to hunt for in remaining values."""
    if not isinstance(subject_tags, dict):
        return []
    found = []
    for key in ("PatientName", "PatientID", "OtherPatientIDs", "OtherPatientNames",
                "PatientBirthDate", "PatientAddress", "PatientTelephoneNumbers"):
        text = dicom_text(subject_tags.get(key))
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
                             if dicom_text(u))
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
        if norm is None or _removed(norm):
            continue
        if _is_instance_uid(norm):
            if salt is not None and dicom_text(value):
                out[key] = ([hash_uid(v, salt) for v in value if dicom_text(v)] if isinstance(value, (list, tuple))
                            else hash_uid(value, salt))
            continue
        value = _scrub(value, salt, phi)
        if value is not _DROP:
            out[key] = value
    return out


def scrub_header(header: dict, salt: bytes | None = None, subject_tags: dict | None = None) -> dict:
    """A copy of a header dict with every identifying attribute removed (PS3.15 Basic Profile).

    Parameters
    ----------
    header : dict
        DICOM facts keyed by keyword (or tag strings like ``"(0010,0010)"``), possibly nested
        (dicts and lists of dicts, as sequences are).
    salt : bytes, optional
        Database salt. Instance UIDs (StudyInstanceUID, SeriesInstanceUID, FrameOfReferenceUID, ...)
        are replaced by ``hash_uid(uid, salt)``; without a salt they are removed.
    subject_tags : dict, optional
        The series' identifying tags (``SeriesRead.subject_tags``): any header string that contains
        the patient's name or ID from them is removed too.

    Returns
    -------
    dict
        The scrubbed copy. What is removed is listed in ``DEIDENTIFICATION``: the attributes of
        PS3.15 Table E.1-1 dentdb knows, all dates and times of day, Patient* attributes except the
        retained characteristics (age, sex, size, weight, ethnic group, ...), anything naming a
        physician, operator, institution, address or telephone, private tags, and any remaining
        string that contains the patient's name or ID from ``subject_tags`` or an instance UID
        (e.g. a raw SeriesInstanceUID copied under a non-DICOM key).
    """
    if not isinstance(header, dict):
        raise DeidentificationError(f"scrub_header: expected a dict, got {type(header).__name__}")
    if salt is not None:
        _check_salt(salt)
    phi = _phi_strings(subject_tags) + sorted(_instance_uids(header), key=len, reverse=True)
    return _scrub_dict(header, salt, phi)
