"""A database built from specimens carrying fake PHI holds none of it: every string, attribute and
byte of every file is scanned for the names, IDs, dates, addresses and raw UIDs."""
from __future__ import annotations

import json

from pydicom.uid import generate_uid

import dentdb.store as store
from dentdb.dicom_write import write_ct_series
from dentdb.pipeline import ingest

from support import (
    MANIFEST_SUBJECT,
    PHI,
    STUDY,
    needles_of,
    small_volume,
    strings_in_h5,
    tooth_specimen,
)


def test_no_phi_anywhere_in_the_database(tmp_path):
    scans = tmp_path / "scans"
    study_uid = generate_uid()
    dirs = []
    for s, volume in enumerate([small_volume(seed=1), small_volume(seed=2), tooth_specimen().volume]):
        folder = scans / f"{PHI['PatientID']}_case{s}" / "ct"  # folders named after the patient
        write_ct_series(volume, folder, patient=PHI, study=STUDY, study_uid=study_uid,
                        series_uid=generate_uid(), series_description=f"Quixotehaven {s}",
                        enhanced=s == 1)
        dirs.append(folder)
    manifest = tmp_path / "manifest.csv"
    manifest.write_text(f"folder,subject,jaw,specimen_kind\n{PHI['PatientID']}_case2,{MANIFEST_SUBJECT},lower,"
                        "teeth_on_wax\n")
    db = store.open(tmp_path / "db")
    summary = ingest(scans, db, manifest=manifest, segment=False, progress=False)
    assert summary.ok and len(summary.stored) == 3
    # The segmented record adds labels, meshes, teeth and every stage's parameters to scan.
    # (the manifest's folder keys are relative to the ingest root, here the case2 folder)
    manifest2 = tmp_path / "manifest2.json"
    manifest2.write_text(json.dumps([{"folder": "ct", "subject": MANIFEST_SUBJECT, "jaw": "lower",
                                      "specimen_kind": "teeth_on_wax"}]))
    assert ingest(dirs[2].parent, db, manifest=manifest2, force=True, progress=False).ok
    segmented = [r for r in db if r.segmentation is not None]
    assert len(segmented) == 1 and segmented[0].mesh_names() and segmented[0].meta["jaw"] == "lower"
    db.refresh_catalog()

    needles = needles_of(dirs)
    assert sum(n.startswith("1.2.826.") for n in needles) >= 10 + 1 + 24 + 3 + 1  # raw UIDs
    files = [p for p in db.root.rglob("*") if p.is_file()]
    assert {p.name for p in files} >= {"catalog.h5", "salt", "dentdb.json"}
    strings = []
    for path in files:
        data = path.read_bytes()
        for needle in needles:
            assert needle.encode() not in data, f"{needle!r} in the bytes of {path.name}"
            assert needle.encode("utf-16-le") not in data, f"{needle!r} (UTF-16) in {path.name}"
        if path.suffix == ".h5":
            strings += strings_in_h5(path)
    assert len(strings) > 100
    # JSON attributes hold nested values: scan their decoded text too, case-insensitively.
    text = "\n".join(strings).lower()
    for s in strings:
        if s[:1] in "[{":
            try:
                text += "\n" + json.dumps(json.loads(s)).lower()
            except ValueError:
                pass  # text that merely starts with a bracket is scanned as it is
    for needle in needles:
        assert needle.lower() not in text, f"{needle!r} found in the database's strings"
    # What is kept is de-identified and recorded as such.
    rec = db.record(summary.stored[0][1])
    assert rec.meta["age"] == 45.0 and rec.meta["gender"] == "M" and rec.meta["race"] == "white"
    assert len(rec.meta["subject"]) == 16
    assert rec.provenance["deidentification"]["options"] == ["Retain Patient Characteristics Option"]
    # One PatientID -> one pseudonym; the manifest's subject code gives its own.
    subjects = [db.record(rid).meta["subject"] for _, rid in sorted(summary.stored)]
    assert subjects[0] == subjects[1] != subjects[2]
