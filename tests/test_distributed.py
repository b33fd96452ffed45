"""Ingest on a Dask cluster: the same records as one process, no lost or half-written work when a
worker dies, clear errors before any work for a cluster that cannot be used."""
from __future__ import annotations

import os
import shutil
import signal
import threading
import time

import pytest

distributed = pytest.importorskip("distributed")

import dentdb.store as store  # noqa: E402
from dentdb.dicom_write import write_ct_series  # noqa: E402
from dentdb.execution import Execution, ExecutionError, run_tasks  # noqa: E402
from dentdb.phantom import make_specimen  # noqa: E402
from dentdb.pipeline import ingest  # noqa: E402

from support import INGEST_PHI as PHI  # noqa: E402
from support import record_content, write_specimens  # noqa: E402


@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None, silence_logs=50) as local:
        yield local


def same_salt_databases(tmp_path, *names):
    first = store.open(tmp_path / names[0])
    for name in names[1:]:
        (tmp_path / name).mkdir()
        shutil.copy(first.root / "salt", tmp_path / name / "salt")  # same salt -> same record ids
    return [tmp_path / n for n in names]


def assert_same_records(a, b):
    a, b = store.open(a), store.open(b)
    assert a.record_ids() == b.record_ids() and a.record_ids()
    for rid in a.record_ids():
        assert record_content(a.record_path(rid)) == record_content(b.record_path(rid))


def test_local_cluster_stores_the_records_one_process_stores(tmp_path):
    write_specimens(tmp_path / "scans", n=3)
    serial, shared, handed = same_salt_databases(tmp_path, "serial", "shared", "handed")
    s1 = ingest(tmp_path / "scans", serial, segment=False, progress=False)
    s2 = ingest(tmp_path / "scans", shared, segment=False, progress=False, cluster="local:2")
    s3 = ingest(tmp_path / "scans", handed, segment=False, progress=False, cluster="local:2",
                shared_storage=False)
    assert s1.stored == s2.stored == s3.stored and len(s1.stored) == 3
    assert_same_records(serial, shared)
    assert_same_records(serial, handed)


def test_a_worker_killed_mid_series_is_retried_and_nothing_is_half_written(tmp_path, cluster):
    specimen = make_specimen("teeth_on_wax", seed=3, spacing=(0.7, 0.7, 0.7))  # seconds a series
    for name in ("a", "b"):
        write_ct_series(specimen.volume, tmp_path / "scans" / name, patient=PHI)
    client = distributed.Client(cluster)
    killed = []

    def kill_a_busy_worker():
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not killed:
            busy = [w for w, keys in client.processing().items() if keys]
            if busy:
                time.sleep(0.3)  # inside the series (reading, segmenting)
                pid = client.run(os.getpid, workers=busy[:1])[busy[0]]
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
            time.sleep(0.05)

    killer = threading.Thread(target=kill_a_busy_worker, daemon=True)
    killer.start()
    try:
        summary = ingest(tmp_path / "scans", tmp_path / "db", progress=False,
                         scheduler=cluster.scheduler_address, params={"mesh": {"per_tooth": False}})
    finally:
        killer.join(timeout=5)
        client.close()
    assert killed, "no worker was busy to be killed"
    assert summary.ok and len(summary.stored) == 2, (summary.rejected, summary.incomplete)
    db = store.open(tmp_path / "db")
    assert len(db.record_ids()) == 2 and len(db.catalog()) == 2
    for rid in db.record_ids():
        store.check_record_file(db.record_path(rid))
    assert not [n for n in os.listdir(db.records_dir) if n.endswith(".tmp")]


def test_workers_that_cannot_see_the_data_are_refused_before_any_work(cluster, tmp_path):
    ran = []
    execution = Execution(scheduler=cluster.scheduler_address,
                          shared_paths=(str(tmp_path), str(tmp_path / "not-shared")))
    with pytest.raises(ExecutionError, match=r"cannot see .*not-shared"):
        for item, _ in run_tasks(ran.append, [1, 2], execution):
            ran.append(item)
    assert ran == []


def test_unusable_clusters_are_one_line_errors(tmp_path):
    write_specimens(tmp_path / "scans", n=1)
    with pytest.raises(ExecutionError, match="no such scheduler file"):
        ingest(tmp_path / "scans", tmp_path / "db", segment=False, progress=False,
               scheduler=str(tmp_path / "scheduler.json"))
    with pytest.raises(ExecutionError, match="expected local:N"):
        ingest(tmp_path / "scans", tmp_path / "db", segment=False, progress=False, cluster="slurm")
    with pytest.raises(ExecutionError, match=r"scheduler tcp://127\.0\.0\.1:9: unreachable"):
        ingest(tmp_path / "scans", tmp_path / "db", segment=False, progress=False,
               scheduler="tcp://127.0.0.1:9")
    assert store.open(tmp_path / "db").record_ids() == []


def test_group_alignment_and_correspondence_on_the_cluster_equal_the_local_ones(cluster):
    """One task per member against the group's reference, gathered in order: the same transforms,
    residuals and corresponded points as in this process."""
    import numpy as np
    import trimesh

    from shapemodel.align import align_group
    from shapemodel.correspond import correspond_group

    rng = np.random.default_rng(0)
    base = trimesh.creation.icosphere(subdivisions=3, radius=5.0)
    base.vertices *= [1.0, 0.8, 0.6]  # an ellipsoid: a definite principal frame
    meshes = []
    for _ in range(3):
        angle = rng.uniform(-0.4, 0.4)
        rotation = trimesh.transformations.rotation_matrix(angle, [0, 0, 1])
        rotation[:3, 3] = rng.uniform(-2, 2, 3)
        member = base.copy()
        member.vertices += rng.normal(scale=0.05, size=member.vertices.shape)
        meshes.append(member.apply_transform(rotation))
    on_cluster = Execution(scheduler=cluster.scheduler_address)
    here, there = align_group(meshes), align_group(meshes, execution=on_cluster)
    np.testing.assert_allclose(there.transforms, here.transforms, atol=1e-9)
    np.testing.assert_allclose(there.residuals["mean_mm"], here.residuals["mean_mm"], atol=1e-9)
    assert here.residuals["mean_mm"].max() < 0.2  # the members really were aligned

    aligned = [m.copy().apply_transform(t) for m, t in zip(meshes, here.transforms)]
    marks = {f"p{i}": v for i, v in enumerate(base.vertices[[0, 1, 2, 3, 4, 5]])}
    local = correspond_group(aligned[0], marks, aligned, [marks] * 3)
    remote = correspond_group(aligned[0], marks, aligned, [marks] * 3, execution=on_cluster)
    np.testing.assert_allclose(remote.vertices, local.vertices, atol=1e-9)
