"""Test data shared by several test modules (specimens, records, fake PHI), imported as
``support`` (pytest puts tests/ on sys.path: ``pythonpath`` in pyproject.toml), so no test module
imports another."""
from __future__ import annotations

import functools
import shutil

import h5py
import numpy as np
import pydicom
import pytest

from dentdb.dicom_write import write_ct_series
from dentdb.phantom.specimen import make_specimen
from dentdb.record import RecordContent
from dentdb.volume import Volume

# ---- small series for ingest tests (test_ingest, test_distributed, test_share) ---------------------

INGEST_PHI = {"PatientName": "Quixotehaven^Zebulon", "PatientID": "PID-73519-XQ",
              "PatientBirthDate": "19790315", "PatientAge": "031Y", "PatientSex": "F",
              "EthnicGroup": "white", "InstitutionName": "Springfieldia Dental Clinic",
              "OperatorsName": "Operatorovich^Boris", "ReferringPhysicianName": "Referrerson^Ada"}


def rotation(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def small_volume(seed=0, shape=(10, 12, 14), spacing=(0.3, 0.25, 0.4), angle=0.3,
                 origin=(-4.5, 7.25, 30.0)) -> Volume:
    """Integer CT gray values on an oblique, anisotropic grid."""
    rng = np.random.default_rng(seed)
    array = rng.integers(-1000, 2500, size=shape).astype(np.float32)
    return Volume(array, spacing, origin, rotation(angle))


@functools.lru_cache(maxsize=None)
def tooth_specimen():
    """A phantom molar and premolar on wax (0.5 mm voxels) with its ground truth labels."""
    return make_specimen("teeth_on_wax", tooth_types=TOOTH_TYPES, seed=1, spacing=(0.5, 0.5, 0.5))


TOOTH_TYPES = ("mandibular_molar", "mandibular_premolar")


def write_specimens(root, n=3, patient=INGEST_PHI, **kwargs) -> dict[str, Volume]:
    """n small series in nested folders (one without file extensions, one RLE); name -> truth."""
    truths = {}
    for s in range(n):
        name = f"specimen_{s:03d}"
        truths[name] = small_volume(seed=s, angle=0.2 * s)
        write_ct_series(truths[name], root / name / "ct", patient=dict(patient, PatientID=f"P{s}"),
                        file_naming="noext" if s == 1 else "numbered",
                        transfer_syntax="rle" if s == 2 else "explicit_le",
                        series_description=f"specimen {s}", **kwargs)
    return truths


def record_content(path) -> dict:
    """Every dataset and attribute of a record file, except the ingest time and its costs
    (seconds and megabytes measured while it ran)."""
    out = {}
    with h5py.File(path, "r") as f:
        def visit(name, obj):
            for key, value in obj.attrs.items():
                if not (name == "provenance" and key in ("time", "costs")):
                    out[f"{name}@{key}"] = value.tolist() if isinstance(value, np.ndarray) else value
            if isinstance(obj, h5py.Dataset):
                out[name] = obj[()].tobytes()
        f.visititems(visit)
    return out



# ---- a record made in memory (test_store, test_cli) ------------------------------------------------

def make_content(record_id="0123456789abcdef", age=23.0, seed=0, shape=(6, 7, 8)):
    rng = np.random.default_rng(seed)
    direction = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    labels = rng.integers(0, 8, size=shape).astype(np.uint8)
    return RecordContent(
        record_id=record_id,
        meta={"subject": "a1b2c3d4e5f60718", "age": age, "gender": "F", "jaw": "lower",
              "tooth_types": ["mandibular_molar", "mandibular_premolar"], "race": None},
        provenance={"dentdb_version": "0.1.0", "input_hash": "ab" * 32,
                    "parameters": {"read": {"max_voxels": 1000}, "segment": {"n_classes": 4}},
                    "time": "2026-01-01T00:00:00+00:00", "series_uid_hash": record_id,
                    "deidentification": {"profile": "PS3.15 Basic"},
                    "source": {"Modality": "CT"}},
        spacing=(0.2, 0.25, 0.3), origin=(-1.5, 2.0, 10.0), direction=direction, shape=shape,
        volume=rng.normal(size=shape).astype(np.float32),
        labels=labels, instances=(labels > 5).astype(np.uint16),
        segmentation={"means": [0.0, 1000.0], "variances": [10.0, 20.0], "weights": [0.4, 0.6],
                      "class_codes": [0, 7], "log_likelihood": -12.5, "n_iter": 7,
                      "converged": True, "params": {"n_classes": 2}},
        meshes={"structure/enamel": (rng.normal(size=(5, 3)), np.array([[0, 1, 2], [2, 3, 4]])),
                "tooth/1/outer": (rng.normal(size=(4, 3)), np.array([[0, 1, 2], [1, 2, 3]]))},
        teeth=[{"index": 1, "volume_mm3": 12.5, "centroid": [1.0, 2.0, 3.0]}],
        landmarks={"cusp_mb": [1.0, 2.0, 3.5]},
    )


# ---- fake PHI of every kind and how to find it (test_privacy, test_share) ---------------------------

PHI = {
    "PatientName": "Quixotehaven^Zebulon^Marmaduke",
    "PatientID": "PID-73519-XQ",
    "PatientBirthDate": "19790315",
    "PatientAge": "045Y",
    "PatientSex": "M",
    "PatientAddress": "742 Evergreenish Terrace, Springfieldia",
    "PatientTelephoneNumbers": "555-0199-8734",
    "OtherPatientIDs": "MRN-99887766",
    "InstitutionName": "Gloriosa Dental Institute",
    "InstitutionAddress": "1 Molarstrasse, Zahnhausen",
    "OperatorsName": "Operatorovich^Boris",
    "ReferringPhysicianName": "Referrerson^Adalinda",
    "PerformingPhysicianName": "Performanova^Greta",
    "AccessionNumber": "ACC-4455667",
    "StudyID": "STUDY-ZX81",
    "StationName": "CBCT-ROOM-QUIXOTE",
    "DeviceSerialNumber": "SN-00-1337-42",
}
STUDY = {"StudyDescription": "Quixotehaven follow-up", "StudyDate": "20240117",
         "StudyTime": "101530", "AcquisitionDate": "20240117", "EthnicGroup": "white"}
MANIFEST_SUBJECT = "S017-KOWALSKI"


def needles_of(series_dirs) -> set[str]:
    """Every identifying string of the specimens, including each raw UID in their files."""
    needles = {MANIFEST_SUBJECT, "19790315", "1979-03-15", "20240117", "2024-01-17"}
    for key, value in PHI.items():
        if key not in ("PatientAge", "PatientSex"):
            needles.add(value)
            needles.update(part for part in value.replace(",", "^").split("^") if len(part) >= 6)
    needles.add("Quixotehaven")
    for folder in series_dirs:
        for path in sorted(folder.iterdir()):
            ds = pydicom.dcmread(path, stop_before_pixels=True)
            for keyword in ("SOPInstanceUID", "SeriesInstanceUID", "StudyInstanceUID",
                            "FrameOfReferenceUID"):
                needles.add(str(ds[keyword].value))
    return needles


def strings_in_h5(path) -> list[str]:
    """All names, attribute values and string dataset values of an HDF5 file, decoded."""
    out = []

    def add(value):
        if isinstance(value, bytes):
            out.append(value.decode("utf-8", errors="replace"))
        elif isinstance(value, str):
            out.append(value)
        elif isinstance(value, np.ndarray) and value.dtype.kind in "OSU":
            out.extend(str(v.decode("utf-8", "replace") if isinstance(v, bytes) else v)
                       for v in value.ravel())

    with h5py.File(path, "r") as f:
        def visit(name, obj):
            out.append(name)
            for key, value in obj.attrs.items():
                out.append(key)
                add(value)
            if isinstance(obj, h5py.Dataset) and obj.dtype.kind in "OSU":
                add(obj[()])

        for key, value in f.attrs.items():
            out.append(key)
            add(value)
        f.visititems(visit)
    return out




# ---- segmented phantoms, made once per session (test_segment, test_mesh) ---------------------------

@functools.lru_cache(maxsize=None)
def specimen(kind="teeth_on_wax", seed=0, **kw):
    """A phantom specimen, generated once per test session."""
    return make_specimen(kind, seed=seed, **kw)


@functools.lru_cache(maxsize=None)
def segmented(kind="teeth_on_wax", seed=0, regularization="mrf", **kw):
    """The segmentation of :func:`specimen` with its kind given, once per test session."""
    from dentdb.segment import segment_volume

    sp = specimen(kind, seed, **kw)
    return segment_volume(sp.volume, {"specimen_kind": kind, "regularization": regularization})


#: Tests that run FEBio: the ``febio`` marker, and skipped (with the reason) where febio4 is not on PATH.
NEEDS_FEBIO = [pytest.mark.febio,
               pytest.mark.skipif(shutil.which("febio4") is None, reason="FEBio (febio4) is not on PATH")]


def needs_febio(test):
    """Decorator: :data:`NEEDS_FEBIO` on one test."""
    for mark in NEEDS_FEBIO:
        test = mark(test)
    return test
