"""Releases (dentdb share) and key custody: a release holds no salt and no PHI, equals the source
for its filter, is read by every read command and refused by writing ones, fails verify when
tampered with, and its pseudonyms cannot be recomputed from what it contains."""
from __future__ import annotations

import base64
import hashlib
import os
import shutil
import stat
import types
import zipfile

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from pydicom.uid import generate_uid

import dentdb.store as store
from dentdb.cli import cli
from dentdb.dicom_write import write_ct_series
from dentdb.metadata import hash_uid, pseudonym
from dentdb.phantom.specimen import make_specimen
from dentdb.pipeline import ingest
from dentdb.share import Release, verify_release, write_release

from support import PHI, STUDY, needles_of, small_volume, strings_in_h5

LOWER = 'jaw == "lower"'


def patient(n: int) -> dict:
    return dict(PHI, PatientID=f"{PHI['PatientID']}-{n}")


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    """A database of two unsegmented series (upper jaw) and three segmented phantom molars (lower
    jaw), all with fake PHI in their DICOM, and three releases of it."""
    root = tmp_path_factory.mktemp("share")
    scans, dirs, series_uids = root / "scans", [], []
    db = store.open(root / "db")
    for jaw, cases in (("upper", (0, 1)), ("lower", (2, 3, 4))):
        for n in cases:
            volume = (small_volume(seed=n) if jaw == "upper" else
                      make_specimen("teeth_on_wax", tooth_types=("mandibular_molar",), seed=10 + n,
                                    spacing=(0.5, 0.5, 0.5)).volume)
            folder = scans / jaw / f"{PHI['PatientID']}_case{n}" / "ct"  # named after the patient
            series_uids.append(generate_uid())
            write_ct_series(volume, folder, patient=patient(n), study=STUDY, study_uid=generate_uid(),
                            series_uid=series_uids[-1], series_description=f"Quixotehaven {n}")
            dirs.append(folder)
        manifest = root / f"{jaw}.csv"
        manifest.write_text("folder,jaw,specimen_kind,tooth_types\n" + "".join(
            f"{PHI['PatientID']}_case{n},{jaw},teeth_on_wax,{'mandibular_molar' if n >= 2 else ''}\n"
            for n in cases))
        assert ingest(scans / jaw, db, manifest=manifest, segment=jaw == "lower", progress=False).ok
    assert len(db) == 5 and len(db.query(LOWER)) == 3
    releases = {"all": write_release(db, root / "all.zip"),
                "lower": write_release(db, root / "lower.zip", LOWER),
                "meta": write_release(db, root / "meta.zip", volumes=False, meshes=False)}
    return types.SimpleNamespace(root=root, db=db, dirs=dirs, releases=releases,
                                 series_uids=series_uids)


def members(path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as zf:
        return {name: zf.read(name) for name in zf.namelist()}


def test_release_holds_no_salt_and_no_phi(shared, tmp_path):
    salt = shared.db.salt
    salt_forms = [salt, salt.hex().encode(), salt.hex().upper().encode(), base64.b64encode(salt),
                  base64.urlsafe_b64encode(salt)]
    needles = needles_of(shared.dirs)
    assert sum(n.startswith("1.2.826.") for n in needles) > 10  # the raw UIDs are searched for
    for summary in shared.releases.values():
        # The raw bytes of the file and of every member, decompressed.
        blobs = [summary.path.read_bytes(), *members(summary.path).values()]
        for data in blobs:
            for form in salt_forms:
                assert form not in data, f"salt in {summary.path.name}"
            for needle in needles:
                assert needle.encode() not in data, f"{needle!r} in {summary.path.name}"
                assert needle.encode("utf-16-le") not in data, f"{needle!r} (UTF-16) in {summary.path.name}"
        # Strings inside the record files (compressed datasets included), as the privacy test does.
        with Release(summary.path) as release:
            text = "\n".join(s for rec in release for s in strings_in_h5(rec.path)).lower()
        assert "dentdb-record" in text
        for needle in needles:
            assert needle.lower() not in text, f"{needle!r} in the records of {summary.path.name}"


def test_release_equals_the_source_for_its_filter(shared):
    db, summary = shared.db, shared.releases["lower"]
    selected = db.query(LOWER)
    with store.open(summary.path) as release:
        assert isinstance(release, Release) and release.read_only
        assert release.record_ids() == sorted(selected["record_id"]) and len(release) == 3
        frame = release.catalog()
        expected = selected.set_index("record_id").loc[frame["record_id"]].reset_index()
        assert list(frame.columns) == list(selected.columns)
        # (dtypes may differ: n_teeth is int when every selected record has it, float otherwise)
        pd.testing.assert_frame_equal(frame.dropna(axis=1, how="all"),
                                      expected.dropna(axis=1, how="all"), check_dtype=False)
        pd.testing.assert_frame_equal(release.query("n_meshes > 0"), frame)
        for rid in release.record_ids():
            ours, theirs = release.record(rid), db.record(rid)
            # The record files are byte for byte those of the database.
            assert ours.path.read_bytes() == theirs.path.read_bytes()
            assert ours.meta == theirs.meta and ours.provenance == theirs.provenance
            assert ours.mesh_names() == theirs.mesh_names() and "tooth/1/outer" in ours.mesh_names()
            np.testing.assert_array_equal(ours.volume().array, theirs.volume().array)
        assert release.record(rid[:6]).record_id == rid  # prefixes, as for a database
        manifest = release.manifest
        assert manifest["dentdb_version"] and manifest["filter"] == LOWER
        assert len(manifest["release_id"]) == 32 and manifest["release_id"] == summary.release_id
    # Without volumes and meshes: everything else is kept, and the catalogue says so.
    with store.open(shared.releases["meta"].path) as release:
        assert release.record_ids() == db.record_ids()
        frame = release.catalog()
        assert not frame["has_volume"].any() and (frame["n_meshes"] == 0).all()
        for rec in release:
            source = db.record(rec.record_id)
            assert rec.meta == source.meta and rec.provenance == source.provenance
            assert rec.teeth == source.teeth and rec.mesh_names() == []
            labels = source.labels()
            assert (rec.labels() is None) == (labels is None)
            if labels is not None:
                np.testing.assert_array_equal(rec.labels(), labels)
            with pytest.raises(LookupError, match="without its volume"):
                rec.volume()


def test_read_commands_work_on_a_release_and_writes_are_refused(shared, tmp_path):
    path = tmp_path / "lower.zip"
    shutil.copy(shared.releases["lower"].path, path)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    runner = CliRunner()

    def run(*args):
        result = runner.invoke(cli, [str(a) for a in args])
        assert "Traceback" not in result.output, result.output
        return result

    result = run("query", "--db", path, "--format", "csv")
    folder = run("query", "--db", shared.db.root, LOWER, "--format", "csv")
    assert result.exit_code == 0 and result.stdout == folder.stdout and result.stdout.count("\n") == 4
    result = run("info", "--db", path)
    assert result.exit_code == 0 and "3 records" in result.stdout
    assert shared.releases["lower"].release_id in result.stdout
    rid = store.open(path).record_ids()[0]
    assert run("info", "--db", path, rid[:5]).exit_code == 0
    result = run("render", "--db", path, rid[:5], "--out", tmp_path / "r.png")
    assert result.exit_code == 0 and (tmp_path / "r.png").stat().st_size > 10_000
    result = run("export", "--db", path, rid, "--out", tmp_path / "export")
    assert result.exit_code == 0 and (tmp_path / "export" / "labels.ctbl").exists()
    result = run("align", "--db", path, "--group", "", "--name", "molars", "--n-points", 500)
    assert result.exit_code == 0, result.output
    result = run("heightmaps", "--db", path, "--group", "", "--name", "crowns",
                 "--alignment", "molars", "--shape", "24x24", "--min-height", 0)
    assert result.exit_code == 0, result.output
    result = run("prior", "build", "--db", path, "--source", "heightmaps:crowns",
                 "--out", tmp_path / "crowns.prior.h5")
    assert result.exit_code == 0 and (tmp_path / "crowns.prior.h5").exists(), result.output
    # Results computed from the release live beside it; the release file is never written.
    assert sorted(p.name for p in (tmp_path / "lower.zip.results").iterdir()) == ["alignment", "heightmaps"]
    assert hashlib.sha256(path.read_bytes()).hexdigest() == digest
    result = run("info", "--db", path)
    assert "results/alignment: 1" in result.stdout

    # Writing commands: one line, exit 2, nothing written.
    for args, what in ((("ingest", shared.root / "scans", "--db", path), "ingest writes"),
                       (("key", "export", "--db", path, "--out", tmp_path / "k"), "key export writes"),
                       (("key", "import", "--db", path, path), "key import writes")):
        result = run(*args)
        assert result.exit_code == 2 and what in result.stderr, result.output
        assert len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "k").exists()
    assert hashlib.sha256(path.read_bytes()).hexdigest() == digest
    release = store.open(path)
    for write in (lambda: release.write_record(None), lambda: release.set_landmarks(rid, {}),
                  lambda: release.lock(), lambda: release.salt,
                  lambda: release.refresh_catalog(write=True)):
        with pytest.raises(store.ReadOnlyError, match="read-only"):
            write()


def test_a_tampered_release_fails_verify(shared, tmp_path):
    original = shared.releases["all"].path
    runner = CliRunner()
    result = runner.invoke(cli, ["verify", str(original)])
    assert result.exit_code == 0 and "ok" in result.stdout and verify_release(original).ok

    # One flipped byte in the middle of a record file.
    flipped = tmp_path / "flipped.zip"
    shutil.copy(original, flipped)
    with zipfile.ZipFile(flipped) as zf:
        info = next(i for i in zf.infolist() if i.filename.startswith("records/"))
    data = bytearray(flipped.read_bytes())
    offset = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra) + info.file_size // 2
    data[offset] ^= 0xFF
    flipped.write_bytes(bytes(data))
    result = runner.invoke(cli, ["verify", str(flipped)])
    assert result.exit_code == 1 and info.filename in result.stderr
    with pytest.raises(ValueError, match="does not match its checksum"):
        Release(flipped).record(info.filename[len("records/"):-len(".h5")])

    # A member edited and the zip rewritten whole (valid zip CRCs), and a member added.
    for name, change in (("edited", lambda m: m.update(
                             {"catalog.json": m["catalog.json"].replace(b"lower", b"upper")})),
                         ("added", lambda m: m.update({"records/extra.h5": b"not a record"}))):
        content = members(original)
        change(content)
        path = tmp_path / f"{name}.zip"
        with zipfile.ZipFile(path, "w") as zf:
            for member, blob in content.items():
                zf.writestr(member, blob)
        result = runner.invoke(cli, ["verify", str(path)])
        assert result.exit_code == 1, result.output
        problems = verify_release(path).problems
        assert problems and any("catalog.json" in p or "extra.h5" in p for p in problems), problems
        if name == "edited":  # the catalogue is checked whenever a release is opened
            with pytest.raises(ValueError, match="catalog.json does not match its checksum"):
                store.open(path)

    not_a_release = tmp_path / "notes.txt"
    not_a_release.write_text("hello")
    result = runner.invoke(cli, ["verify", str(not_a_release)])
    assert result.exit_code == 2 and "not a dentdb release" in result.stderr


def test_pseudonyms_cannot_be_recomputed_from_the_release(shared):
    db, path = shared.db, shared.releases["meta"].path
    with Release(path) as release:
        subjects = set(release.catalog()["subject"])
        record_ids = set(release.record_ids())
        texts = {str(v) for row in release.catalog().to_dict("records") for v in row.values()}
        texts |= {release.release_id, *release.manifest["files"], *(
            f["sha256"] for f in release.manifest["files"].values())}
    identifiers = [patient(n)["PatientID"] for n in range(5)]
    # With the database's salt the release's pseudonyms and record ids are what they are ...
    assert {pseudonym(i, db.salt) for i in identifiers} == subjects
    assert {hash_uid(u, db.salt) for u in shared.series_uids} == record_ids
    # ... with anything the release holds as the key, they come out different: every 32-byte
    # window of its raw bytes and of its members, and each text it holds (dentdb takes no key
    # shorter than 16 bytes).
    blobs = [path.read_bytes(), *members(path).values()]
    candidates = {blob[i:i + 32] for blob in blobs for i in range(len(blob) - 31)}
    candidates |= {t.encode() for t in texts if len(t.encode()) >= 16} | {bytes(32)}
    assert len(candidates) > 10_000
    for key in candidates:
        for identifier in identifiers:
            assert pseudonym(identifier, key) not in subjects
        assert hash_uid(shared.series_uids[0], key) not in record_ids


def test_share_bad_input_is_one_line(shared, tmp_path):
    runner = CliRunner()
    existing = shared.releases["meta"].path
    for args, message in (((existing,), "exists"),
                          ((tmp_path / "x.zip", "gender == 'Q'"), "gender"),
                          ((tmp_path / "x.zip", 'age > 200'), "selects no record"),
                          ((shared.db.root / "inside.zip",), "inside the database folder")):
        result = runner.invoke(cli, ["share", "--db", str(shared.db.root), "--out", str(args[0]),
                                     *[str(a) for a in args[1:]]])
        assert result.exit_code == 2 and message in result.stderr, result.output
        assert len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x.zip").exists() and not (shared.db.root / "inside.zip").exists()


# --------------------------------------------------------------------------------------------
# key custody


def test_key_file_keeps_the_salt_outside_the_database(tmp_path, monkeypatch):
    scans = tmp_path / "scans"
    for n in range(2):
        write_ct_series(small_volume(seed=n), scans / f"s{n}", patient=patient(n))
    key_file = tmp_path / "keys" / "teeth.key"
    runner = CliRunner()
    result = runner.invoke(cli, ["ingest", str(scans), "--db", str(tmp_path / "db"), "-q", "--no-segment",
                                 "--key-file", str(key_file)])
    assert result.exit_code == 0, result.output
    assert not (tmp_path / "db" / "salt").exists() and len(key_file.read_bytes()) == 32
    assert stat.S_IMODE(key_file.stat().st_mode) == 0o600
    db = store.open(tmp_path / "db", key_file=key_file)
    subjects = set(db.catalog()["subject"])
    assert subjects == {pseudonym(patient(n)["PatientID"], key_file.read_bytes()) for n in range(2)}
    # Reading needs no key; ingesting without it, or with another key, is refused up front.
    assert runner.invoke(cli, ["query", "--db", str(tmp_path / "db")]).exit_code == 0
    result = runner.invoke(cli, ["ingest", str(scans), "--db", str(tmp_path / "db"), "-q", "--no-segment"])
    assert result.exit_code == 2 and "kept outside" in result.stderr
    other = tmp_path / "other.key"
    other.write_bytes(os.urandom(32))
    result = runner.invoke(cli, ["ingest", str(scans), "--db", str(tmp_path / "db"), "-q", "--no-segment",
                                 "--key-file", str(other)])
    assert result.exit_code == 2 and "not the key of" in result.stderr
    # The environment variable names it as well: the same series are recognised (skipped).
    monkeypatch.setenv("DENTDB_KEY_FILE", str(key_file))
    result = runner.invoke(cli, ["ingest", str(scans), "--db", str(tmp_path / "db"), "-q", "--no-segment", "--json"])
    assert result.exit_code == 0 and '"skipped"' in result.stdout
    assert len(store.open(tmp_path / "db").catalog()) == 2


def test_key_export_and_import_move_the_key_with_a_warning(tmp_path):
    scans = tmp_path / "scans"
    write_ct_series(small_volume(seed=3), scans / "s", patient=patient(3))
    runner = CliRunner()
    db_path = tmp_path / "db"
    assert runner.invoke(cli, ["ingest", str(scans), "--db", str(db_path), "-q", "--no-segment"]).exit_code == 0
    salt = (db_path / "salt").read_bytes()
    key_file = tmp_path / "away.key"
    result = runner.invoke(cli, ["key", "export", "--db", str(db_path), "--out", str(key_file)])
    assert result.exit_code == 0 and "warning" in result.stderr and "re-identify" in result.stderr
    assert not (db_path / "salt").exists() and key_file.read_bytes() == salt
    assert stat.S_IMODE(key_file.stat().st_mode) == 0o600
    # Never over another file; an ingest without the key is refused; with it, the record is known.
    result = runner.invoke(cli, ["key", "export", "--db", str(db_path), "--out", str(key_file)])
    assert result.exit_code == 2
    assert runner.invoke(cli, ["ingest", str(scans), "--db", str(db_path), "-q", "--no-segment"]).exit_code == 2
    assert store.open(db_path, key_file=key_file).salt == salt
    wrong = tmp_path / "wrong.key"
    wrong.write_bytes(os.urandom(32))
    result = runner.invoke(cli, ["key", "import", "--db", str(db_path), str(wrong)])
    assert result.exit_code == 2 and "not the key of" in result.stderr
    result = runner.invoke(cli, ["key", "import", "--db", str(db_path), str(key_file)])
    assert result.exit_code == 0 and "warning" in result.stderr
    assert (db_path / "salt").read_bytes() == salt and store.open(db_path).salt == salt
    # Busy: another writer holds the lock.
    with store.open(db_path).lock():
        result = runner.invoke(cli, ["key", "export", "--db", str(db_path), "--out",
                                     str(tmp_path / "busy.key"), "--keep"])
    assert result.exit_code == 3 and "another process" in result.stderr
