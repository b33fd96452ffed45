"""Ingest through the pipeline and the CLI: geometry, idempotency, --force, --jobs, rejections,
manifest, lock, query/info/export, and the segmentation stage stored with its parameters."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys

import click
import numpy as np
import pytest
import SimpleITK as sitk
import trimesh
from click.testing import CliRunner

import dentdb.store as store
from dentdb.cli import cli
from dentdb.dicom_write import write_ct_series
from dentdb.pipeline import IngestFailed, ingest, reanalyse_record
from dentdb.segment import dice
from dentdb.volume import Volume

from support import INGEST_PHI as PHI
from support import (
    TOOTH_TYPES,
    record_content,
    small_volume,
    tooth_specimen,
    write_specimens,
)


def assert_same_grid(rec: store.Record, truth: Volume):
    vol = rec.volume()
    np.testing.assert_array_equal(vol.array, truth.array)
    np.testing.assert_allclose(vol.spacing, truth.spacing, rtol=0, atol=1e-9)
    np.testing.assert_allclose(vol.origin, truth.origin, rtol=0, atol=1e-9)
    np.testing.assert_allclose(vol.direction, truth.direction, rtol=0, atol=1e-9)


def test_ingest_stores_exact_geometry_and_is_idempotent(tmp_path):
    truths = write_specimens(tmp_path / "scans")
    runner = CliRunner()
    db_path = tmp_path / "db"
    result = runner.invoke(cli, ["ingest", str(tmp_path / "scans"), "--db", str(db_path),
                                 "--no-segment", "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert (summary["stored"], summary["skipped"], summary["rejected"]) == (3, 0, 0)
    assert [r["series"] for r in summary["records"]["stored"]] == [f"{n}/ct" for n in truths]

    db = store.open(db_path)
    ids = {r["series"].split("/")[0]: r["record_id"] for r in summary["records"]["stored"]}
    for name, truth in truths.items():
        rec = db.record(ids[name])
        store.check_record_file(rec.path)
        assert_same_grid(rec, truth)
        assert rec.meta["age"] == 31.0 and rec.meta["gender"] == "F" and rec.meta["race"] == "white"
        assert rec.meta["shape"] == list(truth.shape)
        assert rec.labels() is None and rec.mesh_names() == []
        assert rec.provenance["deidentification"]["profile"] == \
            "Basic Application Level Confidentiality Profile"
        assert rec.provenance["parameters"]["read"]["max_voxels"] > 0
    assert len({db.record(i).meta["subject"] for i in ids.values()}) == 3
    # The same series again: all skipped, files untouched.
    before = {p.name: p.stat().st_mtime_ns for p in db.records_dir.iterdir()}
    result = runner.invoke(cli, ["ingest", str(tmp_path / "scans"), "--db", str(db_path),
                                 "--no-segment", "--quiet"])
    assert result.exit_code == 0 and result.stdout.strip() == "0 stored, 3 skipped, 0 rejected"
    assert {p.name: p.stat().st_mtime_ns for p in db.records_dir.iterdir()} == before
    # --force re-ingests: new files, same content except the time.
    old = {i: record_content(db.record_path(i)) for i in ids.values()}
    inodes = {i: db.record_path(i).stat().st_ino for i in ids.values()}
    result = runner.invoke(cli, ["ingest", str(tmp_path / "scans"), "--db", str(db_path),
                                 "--no-segment", "--force", "--quiet"])
    assert result.exit_code == 0 and result.stdout.strip() == "3 stored, 0 skipped, 0 rejected"
    for i in ids.values():
        assert db.record_path(i).stat().st_ino != inodes[i]
        assert record_content(db.record_path(i)) == old[i]
    assert sorted(db.catalog()["record_id"]) == sorted(ids.values())


def test_parallel_ingest_identical_to_serial(tmp_path):
    write_specimens(tmp_path / "scans", n=3)
    serial = store.open(tmp_path / "serial")
    (tmp_path / "parallel").mkdir()
    shutil.copy(serial.root / "salt", tmp_path / "parallel" / "salt")  # same salt -> same ids
    s1 = ingest(tmp_path / "scans", serial, jobs=1, segment=False, progress=False)
    s2 = ingest(tmp_path / "scans", tmp_path / "parallel", jobs=2, segment=False, progress=False)
    assert s1.stored == s2.stored and len(s1.stored) == 3
    parallel = store.open(tmp_path / "parallel")
    assert serial.record_ids() == parallel.record_ids()
    for rid in serial.record_ids():
        assert record_content(serial.record_path(rid)) == record_content(parallel.record_path(rid))
    drop = ["ingested"]
    assert serial.catalog().drop(columns=drop).equals(parallel.catalog().drop(columns=drop))


def test_parallel_ingest_starts_the_largest_series_first(tmp_path, monkeypatch):
    import dentdb.execution as execution

    for name, shape in (("a_small", (6, 8, 8)), ("b_large", (12, 16, 16)), ("c_middle", (8, 12, 12))):
        write_ct_series(small_volume(shape=shape), tmp_path / "scans" / name, series_description=name)
    handed = []
    real = execution.run_tasks

    def recording(function, items, execution_, announce=None):
        handed.append([task.series for task in items])
        yield from real(function, items, execution_, announce)

    monkeypatch.setattr(execution, "run_tasks", recording)
    ingest(tmp_path / "scans", tmp_path / "one", jobs=1, segment=False, progress=False)
    ingest(tmp_path / "scans", tmp_path / "two", jobs=2, segment=False, progress=False)
    # one process keeps the order found (the folders'); workers get the longest work first
    assert [n.split("/")[0] for n in handed[0]] == ["a_small", "b_large", "c_middle"]
    assert [n.split("/")[0] for n in handed[1]] == ["b_large", "c_middle", "a_small"]


def test_rejections_are_reported_and_the_rest_is_stored(tmp_path):
    scans = tmp_path / "scans"
    truth = small_volume(seed=5)
    write_ct_series(truth, scans / "good", patient=PHI)
    write_ct_series(truth, scans / "mr", patient=PHI, study={"Modality": "MR"})
    write_ct_series(truth, scans / "missing", patient=PHI)[4].unlink()
    path = write_ct_series(truth, scans / "truncated", patient=PHI)[3]
    path.write_bytes(path.read_bytes()[:-200])
    write_ct_series(small_volume(seed=6, shape=(30, 40, 40)), scans / "big", patient=PHI)
    (scans / "broken").mkdir()
    (scans / "broken" / "x").write_bytes(b"\0" * 128 + b"DICM" + b"\xff" * 64)

    result = CliRunner().invoke(cli, ["ingest", str(scans), "--db", str(tmp_path / "db"),
                                      "--no-segment", "--max-voxels", "20000", "--json"])
    assert result.exit_code == 1, result.output
    summary = json.loads(result.stdout)
    assert (summary["stored"], summary["rejected"]) == (1, 5)
    assert [r["series"] for r in summary["records"]["stored"]] == ["good"]
    reasons = {r["series"]: r["reason"] for r in summary["records"]["rejected"]}
    assert "modality MR is not CT" in reasons["mr"]
    assert "missing slices" in reasons["missing"]
    assert "truncated or unreadable file" in reasons["truncated"]
    assert "too large" in reasons["big"] and "limit 20,000" in reasons["big"]
    assert "unreadable DICOM header" in next(v for k, v in reasons.items() if k.endswith("broken/x"))
    assert all("\n" not in r for r in reasons.values())
    db = store.open(tmp_path / "db")
    assert len(db) == 1 and len(db.catalog()) == 1
    assert_same_grid(next(iter(db)), truth)
    # The human-readable form names each rejected series on stderr, the summary on stdout.
    result = CliRunner().invoke(cli, ["ingest", str(scans), "--db", str(tmp_path / "db"),
                                      "--no-segment", "--max-voxels", "20000", "--quiet"])
    assert result.exit_code == 1
    assert result.stdout.strip() == "0 stored, 1 skipped, 5 rejected"


def test_manifest_fields_win_and_bad_rows_are_named(tmp_path):
    write_specimens(tmp_path / "scans", n=2)
    manifest = tmp_path / "manifest.csv"
    manifest.write_text("folder,subject,age,jaw,specimen_kind,repair,tooth_types\n"
                        "specimen_000,S017,40,lower,teeth_on_wax,pre,mandibular_molar;mandibular_premolar\n"
                        "specimen_001,S018,,upper,jaw,post,maxillary_molar\n")
    runner = CliRunner()
    result = runner.invoke(cli, ["ingest", str(tmp_path / "scans"), "--db", str(tmp_path / "db"),
                                 "--manifest", str(manifest), "--no-segment", "--quiet"])
    assert result.exit_code == 0, result.output
    db = store.open(tmp_path / "db")
    frame = db.query('jaw == "lower"')
    assert len(frame) == 1 and frame["age"].iloc[0] == 40.0  # manifest beats PatientAge 031Y
    assert frame["tooth_types"].iloc[0] == ("mandibular_molar", "mandibular_premolar")
    upper = db.query('tooth_type == "maxillary_molar" and repair == "post"')
    assert list(upper["specimen_kind"]) == ["jaw"] and list(upper["age"]) == [31.0]
    assert db.query('specimen_kind == "jaw" and age > 35').empty

    # A corrected manifest: re-ingest says the stored fields differ; --update-metadata rewrites
    # them (subject pseudonym included) without re-reading anything.
    corrected = tmp_path / "corrected.csv"
    corrected.write_text("folder,subject,age,jaw\nspecimen_000,S017,41,lower\n"
                         "specimen_001,S099,,upper\n")
    again = ingest(tmp_path / "scans", tmp_path / "db", manifest=corrected, segment=False,
                   progress=False)
    assert len(again.skipped) == 2 and not again.updated
    assert [w for s, w in again.warnings if "--update-metadata" in w], again.warnings
    assert not [w for s, w in again.warnings if "matched no series" in w]
    subject_018 = db.query('jaw == "upper"')["subject"].iloc[0]
    updated = ingest(tmp_path / "scans", tmp_path / "db", manifest=corrected, segment=False,
                     progress=False, update_metadata=True)
    assert sorted(fields for _, _, fields in updated.updated) == [["age"], ["subject"]]
    db = store.open(tmp_path / "db")
    assert db.query('jaw == "lower"')["age"].iloc[0] == 41.0
    assert db.query('jaw == "upper"')["subject"].iloc[0] != subject_018
    assert db.query('tooth_type == "maxillary_molar"')["specimen_kind"].tolist() == ["jaw"]  # kept
    assert "metadata of 2 updated from the manifest" in updated.line()

    bad = tmp_path / "bad.csv"
    bad.write_text("folder,gender\nspecimen_000,F\nspecimen_001,X\n")
    result = runner.invoke(cli, ["ingest", str(tmp_path / "scans"), "--db", str(tmp_path / "db2"),
                                 "--manifest", str(bad), "--no-segment"])
    assert result.exit_code == 2
    assert "bad.csv row 3, field 'gender'" in result.stderr and "Traceback" not in result.output
    assert len(store.open(tmp_path / "db2")) == 0


def test_query_info_and_errors_through_the_cli(tmp_path):
    write_specimens(tmp_path / "scans", n=3)
    db_path = str(tmp_path / "db")
    runner = CliRunner()
    assert runner.invoke(cli, ["ingest", str(tmp_path / "scans"), "--db", db_path,
                               "--no-segment", "--quiet"]).exit_code == 0
    result = runner.invoke(cli, ["query", "--db", db_path, 'gender == "F" and 30 <= age <= 32',
                                 "--format", "json"])
    assert result.exit_code == 0
    rows = json.loads(result.stdout)
    assert len(rows) == 3 and all(r["age"] == 31.0 and len(r["spacing_mm"]) == 3 for r in rows)
    result = runner.invoke(cli, ["query", "--db", db_path, "--format", "csv",
                                 "--columns", "record_id,gender"])
    assert result.stdout.splitlines()[0] == "record_id,gender" and len(result.stdout.splitlines()) == 4
    for bad, message in [('gendr == "F"', "unknown field 'gendr'"),
                         ('gender == "X"', "not a valid gender value"),
                         ('age >= ', "filter")]:
        result = runner.invoke(cli, ["query", "--db", db_path, bad])
        assert result.exit_code == 2 and message in result.stderr, result.output
        assert "Traceback" not in result.output and len(result.stderr.strip().splitlines()) == 1
    result = runner.invoke(cli, ["query", "--db", db_path, "__import__('os').system('true')"])
    assert result.exit_code == 2 and "Traceback" not in result.output
    result = runner.invoke(cli, ["info", "--db", db_path])
    assert result.exit_code == 0 and "3 records" in result.stdout and "gender: F 3" in result.stdout
    rid = store.open(db_path).record_ids()[0]
    result = runner.invoke(cli, ["info", "--db", db_path, rid[:6]])
    assert result.exit_code == 0 and f"record {rid}" in result.stdout
    assert "Basic Application Level Confidentiality Profile" in result.stdout
    result = runner.invoke(cli, ["info", "--db", db_path, "zzz"])
    assert result.exit_code != 0 and "no record 'zzz'" in result.output
    result = runner.invoke(cli, ["query", "--db", str(tmp_path / "nowhere")])
    assert result.exit_code != 0 and "no dentdb database" in result.output


def test_ingest_query_and_info_never_load_pandas(tmp_path):
    """The coordinator of a batch and the catalogue commands work on numpy alone: importing pandas
    costs ~30 MB and ~0.3 s a command (it was the coordinator's whole growth over a batch). Run in a
    fresh interpreter, whose modules are then looked at."""
    write_specimens(tmp_path / "scans", n=2)
    db = str(tmp_path / "db")
    script = "\n".join([
        "import sys",
        "from click.testing import CliRunner",
        "from dentdb.cli import cli",
        f"for args in (['ingest', {str(tmp_path / 'scans')!r}, '--db', {db!r}, '--no-segment', '--quiet', "
        "'--jobs', '2'], ['query', '--db', " + repr(db) + ", 'gender == \"F\"'], ['info', '--db', " + repr(db) + "]):",
        "    result = CliRunner().invoke(cli, args)",
        "    assert result.exit_code == 0, result.output",
        "print('pandas loaded' if 'pandas' in sys.modules else 'no pandas')",
    ])
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "no pandas"
    assert len(store.open(db).record_ids()) == 2


def test_second_writer_fails_clearly(tmp_path):
    write_specimens(tmp_path / "scans", n=1)
    db = store.open(tmp_path / "db")
    with db.lock():
        result = CliRunner().invoke(cli, ["ingest", str(tmp_path / "scans"), "--db",
                                          str(tmp_path / "db"), "--no-segment", "--wait", "0"])
    assert result.exit_code == 3
    assert "another process" in result.stderr and "is writing to this database" in result.stderr
    assert len(db) == 0


def test_segmented_ingest_stores_labels_meshes_and_parameters(tmp_path):
    specimen = tooth_specimen()
    truth = specimen.volume
    write_ct_series(truth, tmp_path / "scans" / "teeth", patient=PHI)
    manifest = tmp_path / "m.json"
    manifest.write_text(json.dumps([{"folder": "teeth", "specimen_kind": "teeth_on_wax",
                                     "tooth_types": list(TOOTH_TYPES)}]))
    summary = ingest(tmp_path / "scans", tmp_path / "db", manifest=manifest, progress=False,
                     params={"mesh": {"taubin_iterations": 6}})
    assert summary.ok and len(summary.stored) == 1, summary.rejected
    db = store.open(tmp_path / "db")
    rec = db.record(summary.stored[0][1])
    store.check_record_file(rec.path)
    # Stored labels match the phantom's truth; the stage parameters are in the record.
    labels = rec.labels()
    for code in (6, 7):  # dentine, enamel
        assert dice(labels == code, specimen.labels == code) > 0.85
    assert rec.segmentation["params"]["specimen_kind"] == "teeth_on_wax"
    assert rec.meta["specimen_kind_source"] == "manifest"
    assert rec.segmentation["converged"] and len(rec.segmentation["means"]) >= 4
    parameters = rec.provenance["parameters"]
    assert parameters["segmented"] and parameters["mesh"]["taubin_iterations"] == 6
    assert parameters["teeth"]["tooth_types"] == list(TOOTH_TYPES)
    assert len(rec.teeth) == 2 and rec.meta["n_teeth"] == 2
    assert sorted(t["tooth_type"] for t in rec.teeth) == sorted(TOOTH_TYPES)
    assert set(np.unique(rec.instances())) == {0, 1, 2}
    assert {"structure/enamel", "tooth/1/outer", "tooth/2/outer"} <= set(rec.mesh_names())
    # Meshes come back in LPS mm on the phantom's true tooth surface.
    outer = rec.mesh("tooth/1/outer")
    distance = np.abs(specimen.signed_distance("tooth", outer.vertices))
    assert np.median(distance) < 0.25
    assert db.query("n_teeth == 2 and has_labels")["record_id"].tolist() == [rec.record_id]
    # The quality checks ran, are stored with their measures, and are catalogued.
    assert rec.meta["qc"] == "pass", rec.meta.get("qc_reasons")
    assert len(rec.provenance["qc"]["teeth"]) == 2
    assert db.query('qc == "pass"')["record_id"].tolist() == [rec.record_id]
    assert set(rec.provenance["costs"]) == {"read", "segment", "teeth", "mesh", "qc", "write"}
    assert all(c["wall_s"] >= 0 and c["peak_memory_mb"] >= c["start_memory_mb"] > 0
               for c in rec.provenance["costs"].values())

    out = tmp_path / "export"
    result = CliRunner().invoke(cli, ["export", "--db", str(tmp_path / "db"), rec.record_id,
                                      "--out", str(out), "--meshes", "ply"])
    assert result.exit_code == 0, result.output
    image = sitk.ReadImage(str(out / "volume.nrrd"))
    np.testing.assert_array_equal(sitk.GetArrayFromImage(image), rec.volume().array)
    assert np.allclose(image.GetOrigin(), truth.origin) and np.allclose(image.GetSpacing(), truth.spacing)
    exported = sitk.ReadImage(str(out / "labels.nrrd"))
    np.testing.assert_array_equal(sitk.GetArrayFromImage(exported), labels)
    # Voxel (i, j, k) of the exported image is where the record says it is in LPS.
    ijk = (3, 5, 7)
    assert np.allclose(exported.TransformIndexToPhysicalPoint(ijk), rec.volume().index_to_lps(ijk))
    ply = trimesh.load(out / "meshes" / "tooth_1_outer.ply", process=False)
    np.testing.assert_allclose(ply.vertices, outer.vertices, atol=1e-5)


def test_compacted_gray_values_give_the_same_analysis():
    """Ingest holds the gray values as the record stores them (int16 when they are integers) once
    segmentation is done: tooth separation, meshes and quality checks come out exactly as from the
    float32 volume; fractional gray values stay float32."""
    from dentdb.pipeline import analyse_volume

    truth = tooth_specimen().volume
    integral = Volume(np.round(truth.array).astype(np.float32) + 0.0, truth.spacing, truth.origin, truth.direction)
    results = {}
    for compact in (False, True):
        volume = Volume(integral.array.copy(), integral.spacing, integral.origin, integral.direction)
        results[compact] = analyse_volume(volume, {}, {}, compact_volume=compact)
        assert volume.array.dtype == (np.int16 if compact else np.float32)
    plain, compacted = results[False], results[True]
    np.testing.assert_array_equal(plain.labels, compacted.labels)
    np.testing.assert_array_equal(plain.instances, compacted.instances)
    assert sorted(plain.meshes) == sorted(compacted.meshes) and plain.meshes
    for name, mesh in plain.meshes.items():
        np.testing.assert_array_equal(mesh.vertices, compacted.meshes[name].vertices)
        np.testing.assert_array_equal(mesh.faces, compacted.meshes[name].faces)
    assert plain.quality.verdict == compacted.quality.verdict
    fractional = Volume(integral.array + 0.25, truth.spacing, truth.origin, truth.direction)
    analyse_volume(fractional, {}, {"mesh": {"per_tooth": False}}, compact_volume=True)
    assert fractional.array.dtype == np.float32


def test_compacted_meshes_are_the_meshes_as_stored():
    """Ingest holds each mesh as the record stores it (float32 vertices, int32 faces) once made."""
    from dentdb.pipeline import analyse_volume

    truth = tooth_specimen().volume
    plain = analyse_volume(truth, {}, {}).meshes
    compacted = analyse_volume(truth, {}, {}, compact_meshes=True).meshes
    assert list(plain) == list(compacted) and len(plain) > 4
    for name, mesh in plain.items():
        vertices, faces = compacted[name]
        assert vertices.dtype == np.float32 and faces.dtype == np.int32
        np.testing.assert_array_equal(vertices, np.asarray(mesh.vertices, np.float32))
        np.testing.assert_array_equal(faces, mesh.faces)


def test_a_failed_analysis_stage_keeps_the_scan(tmp_path):
    """Meshing fails (an impossible structure list): the record is stored with its volume and
    metadata, the failed stage and reason are in it, it is catalogued as qc fail, and the batch
    reports it as incomplete (not ok) rather than as a success or a lost scan."""
    specimen = tooth_specimen()
    write_ct_series(specimen.volume, tmp_path / "scans" / "teeth", patient=PHI)
    summary = ingest(tmp_path / "scans", tmp_path / "db", progress=False,
                     params={"mesh": {"structures": ["enamel", "gums"]}})
    assert not summary.ok and not summary.rejected
    [(series, record_id, reason)] = summary.incomplete
    assert summary.stored == [(series, record_id)]
    assert reason.startswith("meshing failed: ") and "'gums'" in reason
    assert "stored with a failed stage" in summary.line()
    rec = store.open(tmp_path / "db").record(record_id)
    assert rec.provenance["failed_stage"]["stage"] == "meshing"
    assert rec.has_volume and rec.labels() is None and rec.mesh_names() == []
    np.testing.assert_allclose(rec.volume().array, specimen.volume.array, atol=0.5)  # DICOM integers
    assert rec.meta["qc"] == "fail" and rec.meta["qc_reasons"] == [f"fail: {reason}"]
    assert "specimen_kind" not in rec.meta  # inferred by a failed analysis: not catalogued
    assert rec.provenance["parameters"]["mesh"] == {"structures": ["enamel", "gums"]}
    # The analysis re-run on the stored record (defaults) completes it in place.
    result = CliRunner().invoke(cli, ["segment", "--db", str(tmp_path / "db"), "--failed"])
    assert result.exit_code == 0, result.output
    assert result.output.startswith(f"{record_id}: qc ")
    db = store.open(tmp_path / "db")
    again = db.record(record_id)
    assert "failed_stage" not in again.provenance
    assert again.meta["specimen_kind_source"] == "image"  # no manifest: inferred, and said so
    assert again.meta["specimen_kind"] == again.segmentation["params"]["specimen_kind"]
    assert result.output.split()[2] == again.meta["qc"]
    assert again.meta["subject"] == rec.meta["subject"] and again.provenance["input_hash"] == \
        rec.provenance["input_hash"]
    assert again.labels() is not None and "tooth/1/outer" in again.mesh_names()
    assert dice(np.isin(again.labels(), (6, 7)), np.isin(specimen.labels, (6, 7))) > 0.85
    assert again.provenance["parameters"]["mesh"]["structures"] == ["enamel", "dentine", "pulp", "bone"]
    assert db.query(f"n_teeth == {len(again.teeth)}")["record_id"].tolist() == [record_id]
    with pytest.raises(ValueError, match="reading is not re-run"):
        reanalyse_record(db, record_id, {"read": {"max_voxels": 10}})
    with pytest.raises(IngestFailed, match="stored with a failed stage"):
        ingest(tmp_path / "scans", tmp_path / "db2", progress=False, strict=True,
               params={"mesh": {"structures": ["gums"]}})


def test_parameter_names_are_checked_before_any_work(tmp_path):
    write_specimens(tmp_path / "scans", n=1)
    for params, message in [({"segment": {"betta": 1}}, "unknown segment parameter 'betta'"),
                            ({"segmentation": {}}, "unknown stage 'segmentation'"),
                            ({"read": {"max_voxel": 5}}, "unknown read parameter 'max_voxel'")]:
        with pytest.raises(ValueError, match=message):
            ingest(tmp_path / "scans", tmp_path / "db", progress=False, params=params)
    assert not (tmp_path / "db").exists()  # refused before the database was even created


def test_no_volume_keeps_geometry_and_labels(tmp_path):
    truth = tooth_specimen().volume
    write_ct_series(truth, tmp_path / "scans" / "t", patient=PHI)
    manifest = tmp_path / "m.csv"
    manifest.write_text("folder,specimen_kind\nt,teeth_on_wax\n")
    result = CliRunner().invoke(cli, ["ingest", str(tmp_path / "scans"), "--db", str(tmp_path / "db"),
                                      "--manifest", str(manifest), "--no-volume", "--quiet"])
    assert result.exit_code == 0, result.output
    rec = next(iter(store.open(tmp_path / "db")))
    assert not rec.has_volume and rec.labels() is not None and rec.mesh_names()
    assert rec.geometry["shape"] == truth.shape
    np.testing.assert_allclose(rec.geometry["spacing"], truth.spacing, atol=1e-9)
    np.testing.assert_allclose(rec.geometry["origin"], truth.origin, atol=1e-9)


def test_every_option_is_explained():
    runner = CliRunner()
    result = runner.invoke(cli, ["--help"])
    assert result.exit_code == 0
    for name in ("ingest", "query", "info", "export"):
        assert name in result.stdout
        command = cli.get_command(None, name)
        assert command.help and len(command.help) > 40
        for param in command.params:
            if isinstance(param, click.Option) and param.name != "help":
                assert param.help, f"dentdb {name} {param.opts[0]} has no help text"
        assert runner.invoke(cli, [name, "--help"]).exit_code == 0


def test_symbolic_links_to_series_folders_are_followed_once(tmp_path):
    """A study folder that links its series from elsewhere: the linked series are ingested under
    their names in the study folder; a link back up the tree is no loop; a series reached twice
    is one series."""
    truths = write_specimens(tmp_path / "archive", n=2)
    study = tmp_path / "study"
    study.mkdir()
    for name in truths:
        (study / name).symlink_to(tmp_path / "archive" / name, target_is_directory=True)
    (study / "specimen_000" / "ct" / "up").symlink_to(study, target_is_directory=True)  # a loop
    (study / "again").symlink_to(tmp_path / "archive" / "specimen_001", target_is_directory=True)
    summary = ingest(study, tmp_path / "db", segment=False, progress=False)
    # folders are walked in name order: specimen_001 is reached through "again" first
    assert [s for s, _ in summary.stored] == ["again/ct", "specimen_000/ct"], summary.stored
    assert not summary.rejected
    db = store.open(tmp_path / "db")
    assert sorted(db.record(r).geometry["shape"] for _, r in summary.stored) == \
        sorted(v.shape for v in truths.values())
