"""kill -9 an ingest at several points; the database must open with every reported record intact,
no half-written record visible and no temp file taken as a record, and a re-run must complete it."""
from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

import dentdb.store as store
from dentdb.dicom_write import write_ct_series
from dentdb.pipeline import input_hash
from dentdb.volume import Volume

N_SERIES = 6

CHILD = """
import sys
from dentdb.pipeline import ingest
from dentdb.store import DatabaseBusy

def report(status, series, detail):
    print(status, detail, flush=True)

try:
    ingest(sys.argv[1], sys.argv[2], segment=False, progress=False, on_outcome=report,
           force=sys.argv[3] == "force")
except DatabaseBusy:
    print("busy", flush=True)
else:
    print("done", flush=True)
"""


@pytest.fixture()
def scans(tmp_path):
    """Series large enough (random voxels, ~1.5 MB each) that a record write takes a while."""
    root = tmp_path / "scans"
    hashes = {}
    for s in range(N_SERIES):
        rng = np.random.default_rng(s)
        volume = Volume(rng.integers(-1000, 3000, size=(24, 96, 96)).astype(np.float32),
                        (0.2, 0.2, 0.3), (0.0, 0.0, 10.0 * s))
        write_ct_series(volume, root / f"s{s}", patient={"PatientID": f"P{s}"})
        hashes[voxel_hash(volume)] = s
    return root, hashes


def voxel_hash(volume) -> str:
    return hashlib.sha256(np.ascontiguousarray(volume.array, np.float32).tobytes()).hexdigest()


class Child:
    """An ingest subprocess whose reported outcomes are collected as they arrive."""

    def __init__(self, tmp_path, scans_dir, db_dir, force=False):
        script = tmp_path / "child.py"
        script.write_text(CHILD)
        self.proc = subprocess.Popen(
            [sys.executable, str(script), str(scans_dir), str(db_dir), "force" if force else "-"],
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        self.lines: list[str] = []
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line.split())

    def stored(self) -> list[str]:
        return [parts[1] for parts in list(self.lines) if parts[0] == "stored"]

    def kill_when(self, condition, timeout=120.0) -> bool:
        """SIGKILL the child as soon as condition() holds; False if it finished first."""
        deadline = time.monotonic() + timeout
        while self.proc.poll() is None and time.monotonic() < deadline:
            if condition():
                self.proc.send_signal(signal.SIGKILL)
                break
            time.sleep(0.001)  # poll often enough to land inside a file write, leave the CPU to it
        self.proc.wait()
        self.reader.join(timeout=10)
        return self.proc.returncode == -signal.SIGKILL


def temp_files(folder) -> list[str]:
    return [n for n in os.listdir(folder) if n.endswith(".tmp")]


def check_invariants(db_dir, reported: list[str], hashes: dict) -> list[str]:
    """The database opens; every listed record is complete and holds its series' voxels."""
    db = store.open(db_dir, create=False)
    ids = db.record_ids()
    assert set(reported) <= set(ids), "a record reported stored is missing"
    assert not any(i.startswith(".") or i.endswith(".tmp") for i in ids)
    for rid in ids:
        rec = db.record(rid)
        store.check_record_file(rec.path)
        volume = rec.volume()
        assert input_hash(volume) == rec.provenance["input_hash"], f"record {rid} was altered"
        assert voxel_hash(volume) in hashes, f"record {rid} matches no input series"
    assert sorted(db.catalog()["record_id"]) == ids
    return ids


def test_kill_at_several_points_then_resume(tmp_path, scans):
    """Kill points: after reported records, mid record write, mid catalog write, mid forced
    re-ingest; after each the invariants hold, and a run to the end completes the database."""
    scans_dir, hashes = scans
    db_dir = tmp_path / "db"
    store.open(db_dir)
    records_dir = db_dir / "records"
    reported: list[str] = []
    seen_temp_files = []

    def temp_record():
        found = temp_files(records_dir)
        seen_temp_files.extend(found)
        return bool(found)

    points = [
        ("after the first reported record", lambda c: len(c.stored()) >= 1),
        ("while a record file is being written", lambda c: temp_record()),
        ("after three more reported records", lambda c: len(c.stored()) >= 3),
        ("while the catalog is being written", lambda c: bool(temp_files(db_dir))),
    ]
    for what, condition in points:
        child = Child(tmp_path, scans_dir, db_dir)
        killed = child.kill_when(lambda: condition(child))
        reported += child.stored()
        ids = check_invariants(db_dir, reported, hashes)
        if killed:
            assert len(ids) < N_SERIES or what.startswith("while the catalog"), what
        else:  # finished before the point came: nothing left to interrupt
            assert len(ids) == N_SERIES, what
    assert seen_temp_files, "no kill landed during a record write"

    # A run to the end completes the database and clears the dead writers' temp files.
    child = Child(tmp_path, scans_dir, db_dir)
    assert not child.kill_when(lambda: False)
    assert child.lines[-1] == ["done"]
    ids = check_invariants(db_dir, reported + child.stored(), hashes)
    assert len(ids) == N_SERIES
    assert not temp_files(records_dir) and not temp_files(db_dir)


    # Killed during a forced re-ingest: every record is still there, each either its old or its
    # new (identical) version, never a mix.
    child = Child(tmp_path, scans_dir, db_dir, force=True)
    assert child.kill_when(lambda: len(child.stored()) >= 2 and bool(temp_files(records_dir)))
    assert check_invariants(db_dir, child.stored(), hashes) == ids


def test_two_concurrent_ingests_serialise_or_one_fails(tmp_path, scans):
    scans_dir, hashes = scans
    db_dir = tmp_path / "db"
    store.open(db_dir)
    first = Child(tmp_path, scans_dir, db_dir)
    while not first.lines and first.proc.poll() is None:  # the first holds the lock
        time.sleep(0.01)
    second = Child(tmp_path, scans_dir, db_dir)
    for child in (first, second):
        child.proc.wait()
        child.reader.join(timeout=10)
    assert first.lines[-1] == ["done"]
    # The second either waited for the first (and found everything stored) or gave up cleanly.
    assert second.lines[-1] in (["done"], ["busy"])
    assert second.stored() == []
    assert len(first.stored()) == N_SERIES
    assert len(check_invariants(db_dir, first.stored(), hashes)) == N_SERIES
