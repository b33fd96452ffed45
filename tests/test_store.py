"""The database folder: atomic record files, catalog rebuilt from records, layout schema, results, lock."""
import threading
import time

import h5py
import numpy as np
import pytest

import dentdb.store as store
from dentdb.store import DatabaseBusy

from support import make_content


def test_record_roundtrip_and_layout(tmp_path):
    db = store.open(tmp_path / "db")
    content = make_content()
    assert db.write_record(content)
    rec = db.record(content.record_id)
    store.check_record_file(rec.path)
    assert rec.meta == {"subject": "a1b2c3d4e5f60718", "age": 23.0, "gender": "F", "jaw": "lower",
                        "tooth_types": ["mandibular_molar", "mandibular_premolar"]}
    assert rec.provenance["parameters"] == {"read": {"max_voxels": 1000}, "segment": {"n_classes": 4}}
    vol = rec.volume()
    np.testing.assert_array_equal(vol.array, content.volume)
    assert vol.spacing == (0.2, 0.25, 0.3) and vol.origin == (-1.5, 2.0, 10.0)
    np.testing.assert_array_equal(vol.direction, content.direction)
    np.testing.assert_array_equal(rec.labels(), content.labels)
    np.testing.assert_array_equal(rec.instances(), content.instances)
    assert rec.mesh_names() == ["structure/enamel", "tooth/1/outer"]
    mesh = rec.mesh("tooth/1/outer")
    np.testing.assert_allclose(mesh.vertices, content.meshes["tooth/1/outer"][0], atol=1e-6)
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [1, 2, 3]])
    assert rec.teeth == content.teeth
    np.testing.assert_array_equal(rec.landmarks["cusp_mb"], [1.0, 2.0, 3.5])
    assert rec.segmentation["converged"] is True and rec.segmentation["params"] == {"n_classes": 2}
    with pytest.raises(KeyError, match="no mesh 'tooth/2/outer'"):
        rec.mesh("tooth/2/outer")
    # A second write of the same id is skipped unless forced.
    assert not db.write_record(make_content(age=40.0))
    assert db.record(content.record_id).meta["age"] == 23.0
    assert db.write_record(make_content(age=40.0), force=True)
    assert db.record(content.record_id).meta["age"] == 40.0


def test_layout_check_rejects_a_wrong_file(tmp_path):
    db = store.open(tmp_path / "db")
    content = make_content()
    db.write_record(content)
    path = db.record_path(content.record_id)
    with h5py.File(path, "a") as f:
        del f["labels"]
        f.create_dataset("labels", data=np.zeros(content.shape, dtype=np.int32))
    with pytest.raises(ValueError, match="labels"):
        store.check_record_file(path)
    with h5py.File(path, "a") as f:
        del f["labels"]
        del f["provenance"]
    with pytest.raises(ValueError, match="provenance"):
        store.check_record_file(path)


def test_volume_less_record(tmp_path):
    db = store.open(tmp_path / "db")
    content = make_content()
    content.volume = None
    db.write_record(content)
    rec = db.record(content.record_id)
    store.check_record_file(rec.path)
    with pytest.raises(LookupError, match="without its volume"):
        rec.volume()
    assert not db.catalog()["has_volume"].iloc[0]


def test_failed_write_leaves_old_record_and_no_temp(tmp_path):
    db = store.open(tmp_path / "db")
    db.write_record(make_content())
    broken = make_content(age=99.0)
    broken.labels = np.zeros((2, 2, 2), np.uint8)  # wrong grid: fails halfway through the file
    with pytest.raises(ValueError, match="labels has shape"):
        db.write_record(broken, force=True)
    assert db.record(broken.record_id).meta["age"] == 23.0
    assert list(db.records_dir.iterdir()) == [db.record_path(broken.record_id)]


def test_catalog_rebuilt_from_records(tmp_path):
    db = store.open(tmp_path / "db")
    for i, age in enumerate([20.0, 30.0, 40.0]):
        db.write_record(make_content(record_id=f"{i:016x}", age=age, seed=i))
    frame = db.refresh_catalog()
    assert list(frame["record_id"]) == [f"{i:016x}" for i in range(3)]
    assert list(frame["age"]) == [20.0, 30.0, 40.0]
    assert frame["tooth_types"].iloc[0] == ("mandibular_molar", "mandibular_premolar")
    assert list(frame["n_teeth"]) == [1, 1, 1]
    # Missing catalog: a new Database object rebuilds the same table.
    db.catalog_path.unlink()
    rebuilt = store.open(db.root).catalog()
    assert rebuilt.equals(frame)
    assert db.catalog_path.exists()  # written back since no writer held the lock
    # Garbage catalog: ignored and rebuilt.
    db.catalog_path.write_bytes(b"not hdf5")
    assert store.open(db.root).catalog().equals(frame)
    # A record replaced behind the catalog's back (force re-ingest) is noticed by its fingerprint.
    db.write_record(make_content(record_id=f"{1:016x}", age=35.0, seed=1), force=True)
    assert list(store.open(db.root).catalog()["age"]) == [20.0, 35.0, 40.0]
    # Stray temp files of a killed writer are never records; the lock holder removes them.
    stray = db.records_dir / f".{2:016x}.h5.999.deadbeef.tmp"
    stray.write_bytes(b"half a record")
    reopened = store.open(db.root)
    assert len(reopened) == 3 and len(reopened.catalog()) == 3
    with reopened.lock():
        pass
    assert not stray.exists()


def test_catalog_file_keeps_every_cell(tmp_path):
    """Text columns are dictionary-encoded on disk: read back, every cell is what the rows held
    (missing text missing, tuples for lists, non-ASCII text), with and without compression."""
    from dentdb.catalog import CatalogTable, read_catalog, write_catalog

    for n in (0, 3, 1500):
        rows = [{"record_id": f"{i:016x}", "race": [None, "hispanic", "Zoë"][i % 3],
                 "tooth_types": [("mandibular_molar",), (), ("third_molar", "mandibular_molar")][i % 3],
                 "age": [12.5, None, 70.0][i % 3], "n_meshes": i, "has_volume": bool(i % 2),
                 "mixed": [True, None, "x"][i % 3]} for i in range(n)]
        path = tmp_path / f"catalog_{n}.h5"
        write_catalog(path, rows, {row["record_id"]: (i, 1, 2) for i, row in enumerate(rows)})
        ids, table, fingerprints = read_catalog(path)
        assert ids == [row["record_id"] for row in rows]
        assert table.n_rows == n and table.rows() == CatalogTable.from_rows(rows).rows()
        frame = table.to_frame()
        assert frame.equals(CatalogTable.from_rows(rows).to_frame())
        assert fingerprints.shape == (n, 3)
        if n:
            assert frame["race"].isna()[0] and list(frame["race"][1:3]) == ["hispanic", "Zoë"]
            assert list(frame["tooth_types"][:3]) == [("mandibular_molar",), (), ("third_molar", "mandibular_molar")]
            assert list(frame["mixed"][:3]) == [True, None, "x"]
            assert np.isnan(frame["age"][1]) and frame["n_meshes"].iloc[-1] == n - 1
            assert table.rows()[1]["age"] is None and table.rows()[0]["race"] is None


def test_results_roundtrip(tmp_path):
    db = store.open(tmp_path / "db")
    arrays = {"mean": np.linspace(0, 1, 5000).reshape(50, 100), "modes/0": np.arange(3),
              "members": np.array(["0123456789abcdef", "fedcba9876543210"])}
    path = db.put_result("prior", "mandibular_molar", arrays, {"n_modes": 3, "query": 'jaw == "lower"'})
    assert path == db.results_dir / "prior" / "mandibular_molar.h5"
    got, attrs = db.get_result("prior", "mandibular_molar")
    assert set(got) == set(arrays)
    for key in arrays:
        np.testing.assert_array_equal(got[key], arrays[key])
    assert attrs["n_modes"] == 3 and attrs["query"] == 'jaw == "lower"'
    assert attrs["dentdb_version"] and attrs["time"]
    assert db.list_results("prior") == ["mandibular_molar"]
    assert db.list_results("fe_model") == []
    with pytest.raises(ValueError, match="result name '../x'"):
        db.put_result("prior", "../x", {}, {})
    with pytest.raises(TypeError, match="not JSON-serialisable"):
        db.put_result("prior", "bad", {}, {"f": object()})
    with pytest.raises(KeyError, match="no prior result 'absent'"):
        db.get_result("prior", "absent")


def test_lock_excludes_a_second_writer(tmp_path):
    db = store.open(tmp_path / "db")
    other = store.open(tmp_path / "db")
    with db.lock():
        with pytest.raises(DatabaseBusy, match=r"another process \(pid \d+\) is writing"):
            with other.lock():
                pass
        # A reader still gets the catalog (without writing it) while the writer holds the lock.
        assert len(other.catalog()) == 0

    # With a timeout the second writer waits for the first to finish.
    order = []

    def first():
        with db.lock():
            order.append("first in")
            time.sleep(0.5)
            order.append("first out")

    t = threading.Thread(target=first)
    t.start()
    while not order:
        time.sleep(0.01)
    with other.lock(timeout=10):
        order.append("second in")
    t.join()
    assert order == ["first in", "first out", "second in"]


def test_salt_and_folder_checks(tmp_path):
    db = store.open(tmp_path / "db")
    assert len(db.salt) == 32
    assert store.open(tmp_path / "db").salt == db.salt
    assert store.open(tmp_path / "db2").salt != db.salt
    with pytest.raises(FileNotFoundError, match="no dentdb database"):
        store.open(tmp_path / "absent", create=False)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="not empty and is not a dentdb database"):
        store.open(tmp_path / "busy")


def test_a_record_breaking_the_layout_is_never_renamed_into_place(tmp_path):
    db = store.open(tmp_path / "db")
    content = make_content()
    del content.provenance["input_hash"]
    with pytest.raises(ValueError, match="'input_hash' is a required property"):
        db.write_record(content)
    assert list(db.records_dir.iterdir()) == [] and len(db.catalog()) == 0


def test_set_landmarks_rewrites_the_record_atomically(tmp_path):
    db = store.open(tmp_path / "db")
    content = make_content()
    db.write_record(content)
    inode = db.record_path(content.record_id).stat().st_ino
    db.set_landmarks(content.record_id, {"apex": (0.5, -1.0, 2.0), "cusp_db": [1, 1, 1]})
    rec = db.record(content.record_id)
    assert db.record_path(content.record_id).stat().st_ino != inode
    assert sorted(rec.landmarks) == ["apex", "cusp_db"]
    np.testing.assert_array_equal(rec.landmarks["apex"], [0.5, -1.0, 2.0])
    np.testing.assert_array_equal(rec.labels(), content.labels)
    assert rec.mesh_names() == ["structure/enamel", "tooth/1/outer"]
    assert rec.segmentation["n_iter"] == 7 and rec.meta["age"] == 23.0
    with pytest.raises(KeyError, match="no record"):
        db.set_landmarks("fedcba9876543210", {})


def test_metadata_outside_the_vocabulary_is_refused(tmp_path):
    db = store.open(tmp_path / "db")
    content = make_content()
    content.meta["jaw"] = "middle"
    with pytest.raises(ValueError, match="jaw"):
        db.write_record(content)
    assert len(db) == 0


@pytest.mark.parametrize("values", ["integers", "fractions", "one fraction in the last slab"])
def test_volume_roundtrip_with_partial_edge_chunks(tmp_path, values):
    """int16 on disk only when every value is an integer: the check goes slab by slab (no
    volume-sized copy), so one fraction in the last slices still keeps float32."""
    db = store.open(tmp_path / "db")
    shape = (37, 130, 20)  # chunks (8, 128, 128): partial chunks along k and j
    content = make_content(shape=shape)
    rng = np.random.default_rng(3)
    volume = rng.integers(-1024, 3000, size=shape).astype(np.float32)
    if values == "fractions":
        volume += 0.25
    elif values == "one fraction in the last slab":
        volume[-1, -1, -1] += 0.5
    content.volume = volume
    db.write_record(content)
    with h5py.File(db.record_path(content.record_id)) as f:
        assert f["volume"].dtype == (np.int16 if values == "integers" else np.float32)
        assert f["volume"].chunks == (8, 128, 20) and f["volume"].compression == "gzip"
    back = db.record(content.record_id).volume().array
    assert back.dtype == np.float32
    np.testing.assert_array_equal(back, volume)
    np.testing.assert_array_equal(db.record(content.record_id).labels(), content.labels)


def test_set_meshes_rewrites_a_record_keeping_everything_else(tmp_path):
    import trimesh

    db = store.open(tmp_path / "db")
    db.write_record(make_content())
    before = db.record("0123456789abcdef")
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    db.set_meshes("0123456789abcdef", {"tooth/36/outer": box},
                  teeth=[{"index": 36, "tooth_type": "mandibular_molar"}])
    after = db.record("0123456789abcdef")
    assert set(after.mesh_names()) == set(before.mesh_names()) | {"tooth/36/outer"}
    np.testing.assert_allclose(after.mesh("tooth/36/outer").vertices, box.vertices, atol=1e-6)
    np.testing.assert_array_equal(after.volume().array, before.volume().array)
    np.testing.assert_array_equal(after.labels(), before.labels())
    assert after.teeth == [{"index": 36, "tooth_type": "mandibular_molar"}] and after.meta["n_teeth"] == 1
    assert {k: v for k, v in after.meta.items() if k != "n_teeth"} == before.meta
    assert after.provenance == before.provenance and after.segmentation == before.segmentation
    assert db.query("n_teeth == 1")["record_id"].tolist() == ["0123456789abcdef"]
