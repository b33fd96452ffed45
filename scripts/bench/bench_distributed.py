"""Benchmark: ingest on a Dask LocalCluster against local processes, and a 10,000-record catalogue.

Part 1 (``--specimens``, default 8): phantom specimens (``--kind``, default teeth on wax, about
2.5 s of work each at the default ``--spacing`` of 0.4 mm; bone blocks at 0.25-0.3 mm take 10-20 s,
against which the workers' and the cluster's start weigh less) ingested with segmentation and
meshing three ways, each into a fresh database with the same salt and in a fresh process (imports
before the clock starts): ``jobs=1``, ``jobs=2`` and ``cluster="local:2"`` (a LocalCluster of two
single-threaded worker processes, its start included in the time). Prints each wall time and the
ratios; goal: LocalCluster(2) within 10 % of jobs=2, both at least 1.7x faster than jobs=1. It also
prints each coordinating process's resident memory after its imports and its peak (sampled every
20 ms): during the LocalCluster ingest the workers write the records, and the coordinator's growth
should stay below the size of one volume (float32). With ``--rounds R`` the three run R times, the
order turned each round (on a shared host the machine's speed drifts over minutes), and the
ratios are the medians of the rounds'.

Part 2 (``--records``, default 10,000): a catalogue of that many real record files (written by
``dentdb.record.write_record_file`` with geometry, metadata and provenance but no volume, the way
``--no-volume`` ingests store them; subjects drawn at random from the schema's vocabularies).
Prints the time of: the first catalogue build, ``dentdb query`` with a three-term filter,
``dentdb info`` and ``dentdb info RECORD`` (each a fresh CLI process: wall and CPU time), and
opening one record. Goal: query, info and opening a record each under 1 s.

Usage: python scripts/bench/bench_distributed.py [--specimens 8] [--kind teeth_on_wax] [--spacing 0.4] [--rounds 1]
       [--records 10000] [--skip-ingest] [--skip-catalogue] [--keep-catalogue DIR]
"""
from __future__ import annotations

import argparse
import resource
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


def write_population(folder: Path, n: int, spacing: float, kind: str) -> int:
    from dentdb.dicom_write import write_ct_series
    from dentdb.phantom import make_specimen

    voxels = 0
    for s in range(n):
        sp = make_specimen(kind, seed=9100 + s, spacing=(spacing,) * 3)
        write_ct_series(sp.volume, folder / f"specimen_{s:02d}")
        voxels = max(voxels, sp.volume.array.size)
    return voxels


class PeakMemory:
    """Samples this process's resident memory every 20 ms while running."""

    def __init__(self):
        self.peak, self._stop = 0, threading.Event()

    def _sample(self):
        while not self._stop.is_set():
            with open("/proc/self/statm") as fh:
                self.peak = max(self.peak, int(fh.read().split()[1]) * resource.getpagesize())
            time.sleep(0.02)

    def __enter__(self):
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


MODES = {"jobs=1": {"jobs": 1}, "jobs=2": {"jobs": 2}, "LocalCluster(2)": {"cluster": "local:2"}}


def child(mode: str, scans: Path, db: Path) -> None:
    """One ingest in this fresh process; prints its wall time and the coordinator's resident memory
    after the imports and at its peak (sampled), as JSON."""
    # everything the coordinator imports, before the baseline: its growth is then its data
    import importlib
    import json

    import distributed  # noqa: F401
    import distributed.deploy  # noqa: F401
    import tqdm  # noqa: F401

    from dentdb.metadata import _validator
    from dentdb.pipeline import ingest

    for module in ("dentdb.dicom", "dentdb.deid", "dentdb.store", "dentdb.execution", "dentdb.catalog"):
        importlib.import_module(module)
    _validator("subject")

    with open("/proc/self/statm") as fh:
        before = int(fh.read().split()[1]) * resource.getpagesize()
    with PeakMemory() as memory:
        start = time.perf_counter()
        summary = ingest(scans, db, progress=False, **MODES[mode])
        seconds = time.perf_counter() - start
    print(json.dumps({"seconds": seconds, "before": before, "peak": memory.peak, "stored": len(summary.stored),
                      "line": summary.line()}))


def bench_ingest(n: int, spacing: float, kind: str, rounds: int = 1) -> None:
    import json

    import dentdb

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        max_voxels = write_population(tmp / "scans", n, spacing, kind)
        print(f"{n} {kind} specimens at {spacing} mm, the largest {max_voxels / 1e6:.1f} M voxels", flush=True)
        salt = dentdb.open(tmp / "salt_source").root / "salt"
        names = list(MODES)
        times: dict = {name: [] for name in names}
        for r in range(rounds):
            # the order turns round by round: a machine that speeds up or slows down over the
            # run (a shared host) then weighs on every mode alike
            for name in names[r % len(names):] + names[:r % len(names)]:
                db = tmp / f"db_{name}_{r}"
                db.mkdir()
                shutil.copy(salt, db / "salt")
                # each mode in a fresh process: what one ingest leaves in its process does not
                # count towards the next one's memory
                done = subprocess.run([sys.executable, __file__, "--child", name, str(tmp / "scans"), str(db)],
                                      capture_output=True, text=True)
                if done.returncode:
                    raise RuntimeError(f"{name} failed:\n{done.stderr[-3000:]}")
                result = json.loads(done.stdout.strip().splitlines()[-1])
                assert result["stored"] == n, result["line"]
                times[name].append(result["seconds"])
                print(f"round {r + 1} {name:16s} {result['seconds']:7.1f} s   {result['line']}   coordinator "
                      f"RSS after imports {result['before'] / 2**20:5.0f} MB, peak {result['peak'] / 2**20:5.0f} MB "
                      f"(+{(result['peak'] - result['before']) / 2**20:.0f} MB)", flush=True)
                shutil.rmtree(db)
        ratios = {key: [a / b for a, b in zip(times[x], times[y])] for key, x, y in (
            ("LocalCluster(2) / jobs=2", "LocalCluster(2)", "jobs=2"), ("jobs=1 / jobs=2", "jobs=1", "jobs=2"),
            ("jobs=1 / LocalCluster(2)", "jobs=1", "LocalCluster(2)"))}
        for key, values in ratios.items():
            print(f"{key} = {float(np.median(values)):.2f} (median of {len(values)} rounds: "
                  f"{', '.join(f'{v:.2f}' for v in values)})")
        volume_mb = max_voxels * 4 / 2**20
        print(f"goals: LocalCluster(2) / jobs=2 <= 1.10; jobs=1 / jobs=2 and jobs=1 / LocalCluster(2) >= 1.7; "
              f"the LocalCluster coordinator's growth above its imports below one volume = {volume_mb:.1f} MB "
              "float32")


def write_catalogue(db, n: int, seed: int = 0) -> None:
    from dentdb import schemas
    from dentdb.record import RecordContent, write_record_file

    defs = schemas.load("subject")["$defs"]
    rng = np.random.default_rng(seed)
    teeth = defs["tooth_type"]["enum"]
    for i in range(n):
        record_id = f"{i:016x}"
        meta = {"record_id": record_id, "subject": f"{rng.integers(2**60):016x}",
                "age": round(float(rng.uniform(12, 70)), 1),
                "gender": str(rng.choice(defs["gender"]["enum"])),
                "race": str(rng.choice(defs["race"]["enum"])),
                "repair": str(rng.choice(defs["repair"]["enum"])),
                "jaw": str(rng.choice(defs["jaw"]["enum"])),
                "specimen_kind": str(rng.choice(defs["specimen_kind"]["enum"])),
                "tooth_types": [str(t) for t in rng.choice(teeth, size=int(rng.integers(1, 4)))],
                "modality": "CT", "spacing_mm": [0.2, 0.2, 0.2], "voxel_mm": 0.2,
                "shape": [200, 200, 200]}
        provenance = {"dentdb_version": "bench", "input_hash": f"{i:064x}", "parameters": {},
                      "time": "2026-01-01T00:00:00+00:00", "deidentification": {},
                      "series_uid_hash": record_id}
        write_record_file(db.record_path(record_id), RecordContent(
            record_id=record_id, meta=meta, provenance=provenance, spacing=(0.2, 0.2, 0.2),
            origin=(0.0, 0.0, 0.0), direction=np.eye(3), shape=(200, 200, 200)))
        if (i + 1) % 1000 == 0:
            print(f"  {i + 1} records written", flush=True)


def cli_time(*args) -> tuple[float, float]:
    """(wall, CPU) seconds of one ``dentdb ARGS`` process: on a shared machine the CPU time (user +
    system) is what the command costs, the wall time what other work left of it."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    dentdb_command = Path(sys.executable).with_name("dentdb")  # the console script of this venv
    done = subprocess.run([str(dentdb_command), *args], capture_output=True, text=True)
    elapsed = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    assert done.returncode == 0, done.stderr
    return elapsed, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def time_catalogue(db, n: int) -> None:
    """The three CLI commands and one record's opening on the database folder ``db``."""
    import dentdb

    query = 'gender == "F" and 18 <= age <= 40 and tooth_type == "mandibular_molar"'
    record_id = sorted(dentdb.open(db).record_ids())[n // 2]
    t_query = cli_time("query", "--db", str(db), query)
    t_info = cli_time("info", "--db", str(db))
    t_record = cli_time("info", "--db", str(db), record_id)
    start = time.perf_counter()
    record = dentdb.open(db).record(record_id)
    _ = record.meta
    t_open = time.perf_counter() - start
    print(f"dentdb query (3 terms) {t_query[0]:.2f} s (CPU {t_query[1]:.2f} s) | dentdb info "
          f"{t_info[0]:.2f} s (CPU {t_info[1]:.2f} s) | dentdb info RECORD {t_record[0]:.2f} s (CPU "
          f"{t_record[1]:.2f} s) (each a fresh process, imports included) | open one record in Python "
          f"{t_open * 1000:.0f} ms   (goal: each < 1 s)")


def bench_catalogue(n: int, kept: Path | None) -> None:
    import dentdb

    if kept is not None and (kept / "records").is_dir():
        print(f"{kept}: the catalogue written by an earlier run ({len(dentdb.open(kept))} records)")
        dentdb.open(kept).refresh_catalog(write=True)
        time_catalogue(kept, len(dentdb.open(kept)))
        return
    with tempfile.TemporaryDirectory() as tmp:
        db = dentdb.open(kept if kept is not None else Path(tmp) / "db")
        start = time.perf_counter()
        write_catalogue(db, n)
        print(f"{n} record files written in {time.perf_counter() - start:.1f} s")
        start = time.perf_counter()
        dentdb.open(db.root).refresh_catalog(write=True)
        print(f"first catalogue build: {time.perf_counter() - start:.2f} s")
        time_catalogue(db.root, n)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--specimens", type=int, default=8)
    parser.add_argument("--spacing", type=float, default=0.4, help="voxel size of the specimens (mm)")
    parser.add_argument("--kind", default="teeth_on_wax", help="phantom specimen kind")
    parser.add_argument("--records", type=int, default=10_000)
    parser.add_argument("--rounds", type=int, default=1,
                        help="rounds of the three ingests (order turned each round); median ratios")
    parser.add_argument("--skip-ingest", action="store_true")
    parser.add_argument("--skip-catalogue", action="store_true")
    parser.add_argument("--child", nargs=3, metavar=("MODE", "SCANS", "DB"), help=argparse.SUPPRESS)
    parser.add_argument("--keep-catalogue", type=Path, default=None,
                        help="write the catalogue's records into this folder and keep it; a folder an "
                             "earlier run filled is timed as it is (writing 10,000 records takes minutes)")
    args = parser.parse_args()
    if args.child:
        child(args.child[0], Path(args.child[1]), Path(args.child[2]))
        return
    if not args.skip_ingest:
        bench_ingest(args.specimens, args.spacing, args.kind, args.rounds)
    if not args.skip_catalogue:
        bench_catalogue(args.records, args.keep_catalogue)


if __name__ == "__main__":
    main()
