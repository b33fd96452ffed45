"""Subject metadata and privacy: DICOM ages, manifest validation and matching, pseudonyms, PS3.15 scrub."""
import datetime
import json
import re

import pytest

from dentdb import metadata, schemas
from dentdb.deid import DEIDENTIFICATION, DeidentificationError, hash_uid, pseudonym, scrub_header
from dentdb.manifest import read_manifest
from dentdb.metadata import ManifestError, MetadataError, parse_dicom_age, subject_metadata, validate

SALT = b"0123456789abcdef-test-salt"
OTHER_SALT = b"another-database-salt-000"

# Fake PHI of the kind the phantom writes into its DICOM headers.
PHI = {
    "PatientName": "Doe^Jane^Q", "PatientID": "MRN-884213", "PatientBirthDate": "19870412",
    "PatientAddress": "12 Harbour Road, Leeds", "OtherPatientIDs": "ALT-55120",
    "InstitutionName": "St Elsewhere Dental Hospital", "OperatorsName": "Smith^Tom",
    "ReferringPhysicianName": "House^Greg", "DeviceSerialNumber": "SN-7731-XQ",
    "StationName": "CBCT-ROOM-3", "AccessionNumber": "ACC99812",
}
STUDY_UID = "1.2.826.0.1.3680043.8.498.1001"
SERIES_UID = "1.2.826.0.1.3680043.8.498.1001.7"
FRAME_UID = "1.2.826.0.1.3680043.8.498.1001.9"


def dicom_subject(**overrides):
    tags = {**PHI, "PatientAge": "034Y", "PatientSex": "F", "EthnicGroup": "Caucasian",
            "StudyDate": "20210301", "StudyInstanceUID": STUDY_UID, "SeriesInstanceUID": SERIES_UID}
    tags.update(overrides)
    return tags


# ---------------------------------------------------------------------------------------- ages

@pytest.mark.parametrize("text, years", [
    ("023Y", 23.0), ("006M", 0.5), ("018M", 1.5), ("010W", 70 / 365.25), ("003D", 3 / 365.25),
    ("000D", 0.0), (" 045Y", 45.0),
])
def test_dicom_ages_convert_to_years(text, years):
    assert parse_dicom_age(text) == pytest.approx(years, rel=1e-12)


@pytest.mark.parametrize("text", ["23", "23Y", "0023Y", "023", "02AY", "023X", "", "Y023", None, "-23Y"])
def test_malformed_dicom_age_names_the_value(text):
    with pytest.raises(MetadataError, match=re.escape(repr(text))):
        parse_dicom_age(text)


# ------------------------------------------------------------------------------------- schemas

def test_vocabularies_defined_once_match_the_contract():
    defs = schemas.load("subject")["$defs"]
    assert defs["gender"]["enum"] == ["M", "F", "O"]
    assert defs["race"]["enum"] == ["white", "black", "asian", "hispanic", "other", "unknown"]
    assert defs["repair"]["enum"] == ["pre", "post"]
    assert defs["jaw"]["enum"] == ["upper", "lower"]
    assert defs["specimen_kind"]["enum"] == ["teeth_on_wax", "bone_block", "jaw", "mold", "head_ct"]
    assert set(defs["tooth_type"]["enum"]) == {
        "maxillary_molar", "mandibular_molar", "maxillary_premolar", "mandibular_premolar",
        "maxillary_incisor", "mandibular_incisor", "maxillary_canine", "mandibular_canine",
        "deciduous_molar", "third_molar"}
    # the manifest refers to these definitions instead of repeating them
    manifest_text = json.dumps(schemas.load("manifest"))
    assert "teeth_on_wax" not in manifest_text and "subject.json#/$defs/gender" in manifest_text
    assert metadata.schema_properties("manifest")["gender"]["enum"] == ["M", "F", "O"]


def test_store_validation_rejects_identifying_and_invalid_fields():
    good = {"subject": pseudonym("S1", SALT), "age": 30.0, "gender": "O", "tooth_types": ["third_molar"]}
    assert validate({**good, "race": None}) == good  # None means unknown, dropped
    with pytest.raises(MetadataError, match="field 'PatientName': unknown field"):
        validate({**good, "PatientName": "Doe^Jane"})
    with pytest.raises(MetadataError, match="field 'subject'"):
        validate({**good, "subject": "MRN-884213"})  # a raw ID is not a pseudonym
    with pytest.raises(MetadataError, match="field 'age': -1 is less than the minimum of 0"):
        validate({**good, "age": -1})


# ------------------------------------------------------------------------------------ manifest

def write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_manifest_csv_rows_are_typed_and_matched(tmp_path):
    path = write(tmp_path, "manifest.csv",
                 "folder,series_uid,subject,age,gender,race,repair,jaw,specimen_kind,tooth_types\n"
                 "spec_001,,S001,23,F,white,pre,lower,teeth_on_wax,mandibular_molar; third_molar\n"
                 "spec_001/extra,,S009,,M,,,,,\n"
                 ",1.2.3.4,S002,006M,O,asian,post,upper,jaw,\n"
                 "spec_003,,S003,,,,,,mold,\n")
    manifest = read_manifest(path)
    assert len(manifest) == 4 and manifest.row_numbers == [2, 3, 4, 5]
    first = manifest.match(series_uid="9.9", folder="spec_001/DICOM/S1")
    assert first == {"subject": "S001", "age": 23.0, "gender": "F", "race": "white", "repair": "pre",
                     "jaw": "lower", "specimen_kind": "teeth_on_wax",
                     "tooth_types": ["mandibular_molar", "third_molar"]}
    assert manifest.match(folder="./spec_001/extra/") == {"subject": "S009", "gender": "M"}  # deepest wins
    assert manifest.match(folder="spec_001\\extra\\a")["subject"] == "S009"
    # a series_uid row wins over a folder row, DICOM-style ages are accepted in the manifest
    assert manifest.match(series_uid="1.2.3.4", folder="spec_001") == {
        "subject": "S002", "age": 0.5, "gender": "O", "race": "asian", "repair": "post",
        "jaw": "upper", "specimen_kind": "jaw"}
    assert manifest.match(series_uid="1.2.3", folder="spec_0011") is None  # no prefix matching
    assert manifest.unmatched_rows() == [5]


def test_manifest_json_list(tmp_path):
    rows = [{"series_uid": "1.2.3", "subject": "S1", "age": 41, "tooth_types": ["maxillary_canine"]},
            {"folder": "b", "gender": None, "repair": "pre"}]
    manifest = read_manifest(write(tmp_path, "m.json", json.dumps(rows)))
    assert manifest.match("1.2.3") == {"subject": "S1", "age": 41, "tooth_types": ["maxillary_canine"]}
    assert manifest.match(None, "b/c") == {"repair": "pre"}


@pytest.mark.parametrize("body, message", [
    ("folder,gender\na,F\nb,M\nc,X\n",
     "manifest.csv row 4, field 'gender': 'X' is not one of ['M', 'F', 'O']"),
    ("folder,age\na,12\nb,twelve\n", "manifest.csv row 3, field 'age': 'twelve' is not a number"),
    ("folder,age\na,-4\n", "manifest.csv row 2, field 'age': -4.0 is less than the minimum of 0"),
    ("folder,tooth_types\na,mandibular_molar;molar\n",
     "manifest.csv row 2, field 'tooth_types': 'molar' is not one of"),
    ("folder,gendr\na,F\n", "manifest.csv row 2, field 'gendr': unknown field (did you mean 'gender'?)"),
    ("subject,age\nS1,30\n", "manifest.csv row 2: needs a 'series_uid' or a 'folder' key"),
    ("folder,subject\na,S1\n./a/,S2\n", "manifest.csv row 3, field 'folder': './a/' already used by row 2"),
    ("folder,folder\na,b\n", "manifest.csv row 1: duplicate columns ['folder']"),
    ("folder,jaw\na,lower,extra\n", "manifest.csv row 2: 3 cells but the header has 2"),
    ("folder,specimen_kind\n../up,jaw\n", "manifest.csv row 2, field 'folder'"),
    ("series_uid\n1.2.x\n", "manifest.csv row 2, field 'series_uid': '1.2.x' is not valid: Exact "
                            "SeriesInstanceUID of the series this row describes (digits separated by dots"),
    ("", "empty file"),
])
def test_bad_manifest_rows_name_row_and_field(tmp_path, body, message):
    with pytest.raises(ManifestError, match=re.escape(message)):
        read_manifest(write(tmp_path, "manifest.csv", body))


def test_bad_json_manifest(tmp_path):
    with pytest.raises(ManifestError, match=re.escape("m.json row 2, field 'jaw': 'left' is not one of")):
        read_manifest(write(tmp_path, "m.json", '[{"folder": "a"}, {"folder": "b", "jaw": "left"}]'))
    with pytest.raises(ManifestError, match="expected a JSON list of objects"):
        read_manifest(write(tmp_path, "m.json", '{"folder": "a"}'))
    with pytest.raises(ManifestError, match="not valid JSON"):
        read_manifest(write(tmp_path, "m.json", '[{"folder": '))
    with pytest.raises(ManifestError, match="cannot read"):
        read_manifest(tmp_path / "missing.csv")


# ---------------------------------------------------------------------------------- pseudonyms

def test_pseudonyms_are_stable_salted_and_short():
    p = pseudonym("MRN-884213", SALT)
    assert re.fullmatch(r"[0-9a-f]{16}", p)
    assert pseudonym("MRN-884213", SALT) == p == pseudonym(" MRN-884213 ", SALT)
    assert pseudonym("MRN-884213", OTHER_SALT) != p
    assert pseudonym("MRN-884214", SALT) != p
    assert hash_uid("MRN-884213", SALT) != p  # UIDs and subjects hash in separate domains
    assert hash_uid(SERIES_UID, SALT) == hash_uid(SERIES_UID, SALT) != hash_uid(SERIES_UID, OTHER_SALT)
    with pytest.raises(DeidentificationError, match="salt must be at least 16 bytes"):
        pseudonym("x", b"short")
    with pytest.raises(DeidentificationError, match="empty subject identifier"):
        pseudonym("  ", SALT)


# ---------------------------------------------------------------------------- subject metadata

def assert_no_phi(obj):
    text = json.dumps(obj)
    for value in [*PHI.values(), "Doe", "Jane", STUDY_UID, SERIES_UID, FRAME_UID, "1987", "20210301"]:
        assert value not in text, f"{value!r} leaked into {text}"


def test_subject_from_dicom_only():
    fields, warnings = subject_metadata(dicom_subject(), None, SALT)
    assert fields == {"subject": pseudonym("MRN-884213", SALT), "study": hash_uid(STUDY_UID, SALT),
                      "age": 34.0, "gender": "F", "race": "white"}
    assert warnings == []
    assert_no_phi(fields)


def test_manifest_wins_over_dicom_and_disagreements_are_reported():
    row = {"subject": "S017", "age": 34.6, "gender": "M", "repair": "post", "jaw": "upper",
           "specimen_kind": "jaw", "tooth_types": ["maxillary_molar", "maxillary_premolar"]}
    fields, warnings = subject_metadata(dicom_subject(), row, SALT)
    assert fields["subject"] == pseudonym("S017", SALT) != pseudonym("MRN-884213", SALT)
    assert fields["age"] == 34.6 and fields["gender"] == "M" and fields["race"] == "white"
    assert (fields["repair"], fields["jaw"], fields["specimen_kind"]) == ("post", "upper", "jaw")
    assert fields["tooth_types"] == ["maxillary_molar", "maxillary_premolar"]
    assert warnings == ["gender: manifest value 'M' overrides DICOM value 'F'"]  # 34.6 vs 034Y agree
    assert_no_phi(fields)


def test_same_patient_same_pseudonym_across_batches_and_databases_differ():
    a, _ = subject_metadata(dicom_subject(StudyInstanceUID="1.2.3.1"), None, SALT)
    b, _ = subject_metadata(dicom_subject(StudyInstanceUID="1.2.3.2", PatientAge="035Y"), None, SALT)
    c, _ = subject_metadata(dicom_subject(), None, OTHER_SALT)
    assert a["subject"] == b["subject"] != c["subject"]
    assert a["study"] != b["study"]


AGE_FROM_DATES = round((datetime.date(2021, 3, 1) - datetime.date(1987, 4, 12)).days / 365.25, 2)


@pytest.mark.parametrize("tags, expected, absent, warning", [
    ({"PatientAge": "34"}, {"gender": "F"}, "age", "PatientAge '34' is not a DICOM age string"),
    ({"PatientAge": None, "PatientBirthDate": "19870412", "StudyDate": "20210301"},
     {"age": AGE_FROM_DATES}, None, None),
    ({"PatientSex": "female", "EthnicGroup": "African  American"}, {"gender": "F", "race": "black"},
     None, None),
    ({"PatientSex": "X"}, {"age": 34.0}, "gender", "PatientSex 'X' is not M, F or O"),
    ({"EthnicGroup": "Jane Doe"}, {"age": 34.0}, "race", "EthnicGroup (8 characters) matches no race"),
])
def test_dicom_values_mapped_or_reported(tags, expected, absent, warning):
    base = {"PatientID": "MRN-884213", "PatientAge": "034Y", "PatientSex": "F", "EthnicGroup": "white"}
    fields, warnings = subject_metadata({**base, **tags}, None, SALT)
    assert {k: fields.get(k) for k in expected} == expected
    assert absent is None or absent not in fields
    if warning is None:
        assert warnings == []
    else:
        assert len(warnings) == 1 and warnings[0].startswith(warning)
        assert "Jane" not in warnings[0]  # free text is not echoed


def test_subject_key_fallbacks():
    fields, warnings = subject_metadata({"StudyInstanceUID": STUDY_UID}, None, SALT)
    assert fields == {"subject": pseudonym(STUDY_UID, SALT), "study": hash_uid(STUDY_UID, SALT)}
    assert warnings == ["no PatientID or manifest subject: subject key derived from the StudyInstanceUID"]
    with pytest.raises(MetadataError, match="no manifest subject, PatientID"):
        subject_metadata({"PatientAge": "020Y"}, None, SALT)


# ------------------------------------------------------------------------------ PS3.15 scrubbing

def identifying_header():
    return {
        "Modality": "CT", "Manufacturer": "dentdb phantom", "ManufacturerModelName": "Synthetic CBCT",
        "KVP": 90.0, "ExposureTime": 12, "PatientPosition": "HFS", "BodyPartExamined": "JAW",
        "ImageType": ["ORIGINAL", "PRIMARY", "AXIAL"], "SOPClassUID": "1.2.840.10008.5.1.4.1.1.2",
        "PatientAge": "034Y", "PatientSex": "F", "PatientWeight": 61.0,
        "StudyInstanceUID": STUDY_UID, "SeriesInstanceUID": SERIES_UID, "FrameOfReferenceUID": FRAME_UID,
        "StudyDate": "20210301", "AcquisitionDateTime": "20210301101500", "SeriesTime": "101500",
        "SeriesDescription": "Doe jaw scan", "StudyID": "ST-4411", "ProtocolName": "Jane dental",
        "patient_name": "Doe^Jane^Q",  # non-keyword spelling
        "(0010,0020)": PHI["PatientID"], "0x00081090": "Model X",  # tag forms (PatientID; ManufacturerModelName)
        0x00100030: PHI["PatientBirthDate"], 0x00180060: 90.0,  # int tags (PatientBirthDate; KVP)
        "(0009,1010)": "private vendor data MRN-884213",
        "ReferencedImageSequence": [{"ReferencedSOPInstanceUID": SERIES_UID + ".1"}],
        "AnatomicRegionSequence": [{"CodeValue": "T-D0100", "CodeMeaning": "Jaw region",
                                    "PerformingPhysicianName": "House^Greg"}],
        "ContrastBolusAgent": "none (Doe)",  # a value still holding the patient's name
        "series_key": SERIES_UID, "notes": [f"from {STUDY_UID}"],  # raw UIDs under other names
        **PHI,
    }


def test_scrub_header_removes_phi_and_keeps_characteristics():
    scrubbed = scrub_header(identifying_header(), salt=SALT, subject_tags=dicom_subject())
    assert_no_phi(scrubbed)
    for key in ("Modality", "Manufacturer", "ManufacturerModelName", "KVP", "ExposureTime",
                "PatientPosition", "BodyPartExamined", "ImageType", "SOPClassUID",
                "PatientAge", "PatientSex", "PatientWeight", "0x00081090", 0x00180060):
        assert key in scrubbed, key
    assert scrubbed["SOPClassUID"] == "1.2.840.10008.5.1.4.1.1.2"  # a class UID identifies no one
    assert scrubbed["SeriesInstanceUID"] == hash_uid(SERIES_UID, SALT)
    assert scrubbed["FrameOfReferenceUID"] == hash_uid(FRAME_UID, SALT)
    assert scrubbed["AnatomicRegionSequence"] == [{"CodeValue": "T-D0100", "CodeMeaning": "Jaw region"}]
    for key in ("(0009,1010)", "(0010,0020)", "patient_name", "StudyDate",
                "SeriesTime", "AcquisitionDateTime", "SeriesDescription", "ProtocolName", "StudyID",
                "ContrastBolusAgent", "ReferencedImageSequence", "series_key", *PHI):
        assert key not in scrubbed, key


def test_scrub_header_without_salt_drops_uids_and_leaves_input_intact():
    header = identifying_header()
    scrubbed = scrub_header(header)
    assert not any(str(k).endswith("InstanceUID") or k == "FrameOfReferenceUID" for k in scrubbed)
    assert "SOPClassUID" in scrubbed
    assert header["PatientName"] == PHI["PatientName"]  # a copy, not in place
    with pytest.raises(DeidentificationError, match="scrub_header: expected a dict"):
        scrub_header(["PatientName"])


def test_deidentification_record_for_provenance():
    record = json.loads(json.dumps(DEIDENTIFICATION))  # JSON-serialisable as stored
    codes = [c["CodeValue"] for c in record["DeidentificationMethodCodeSequence"]]
    assert codes == ["113100", "113108"]
    assert record["PatientIdentityRemoved"] == "YES"
    removed = set(record["removed_attributes"])
    assert {"PatientName", "PatientID", "PatientBirthDate", "PatientAddress", "InstitutionName",
            "OperatorsName", "ReferringPhysicianName", "DeviceSerialNumber"} <= removed
    assert not removed & set(record["retained_patient_characteristics"])


def test_real_dicom_header_scrubbed_end_to_end(tmp_path):
    """A series written with fake PHI and read back: the subject fields and the scrubbed header
    (what the store keeps) hold none of it, in any field, under any name."""
    import numpy as np

    from dentdb import Volume
    from dentdb.dicom import discover_series, read_series
    from dentdb.dicom_write import write_ct_series

    patient = {k: PHI[k] for k in ("PatientName", "PatientID", "PatientBirthDate", "PatientAddress",
                                   "InstitutionName", "OperatorsName", "ReferringPhysicianName",
                                   "DeviceSerialNumber", "StationName")}
    patient.update(PatientAge="034Y", PatientSex="F", EthnicGroup="Hispanic")
    volume = Volume(np.zeros((3, 6, 6), np.float32), (0.3, 0.3, 0.4))
    write_ct_series(volume, tmp_path / "scan", patient=patient)
    series = read_series(discover_series([tmp_path])[0])
    header = series.header
    uids = sorted({v for k, v in header.items() if k.endswith("UID") and k != "SOPClassUID"}
                  | {v for k, v in series.subject_tags.items() if k.endswith("UID")})
    assert len(uids) >= 3  # study, series, frame of reference (+ SOP instance)
    tags = {**{k: header[k] for k in ("StudyInstanceUID", "SeriesInstanceUID")}, **series.subject_tags}
    fields, warnings = subject_metadata(tags, None, SALT)
    assert (fields["age"], fields["gender"], fields["race"], warnings) == (34.0, "F", "hispanic", [])
    kept = json.dumps([fields, scrub_header(header, salt=SALT, subject_tags=series.subject_tags),
                       series.volume.header], default=str)
    for value in [*patient.values(), "Doe", "Jane", *uids]:
        if value not in ("034Y", "F", "Hispanic"):  # retained patient characteristics
            assert value not in kept, value
    assert hash_uid(header["SeriesInstanceUID"], SALT) in kept
