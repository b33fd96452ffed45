"""Benchmark: `dentdb ingest` of one 256^3 CBCT series against bare pydicom reading of the same files.

Each measurement runs in a fresh subprocess so that peak memory (``ru_maxrss``) belongs to it alone:

* bare: ``pydicom.dcmread`` + ``pixel_array`` of every file, ``np.stack``, rescale to float32 (no
  sorting, no checks), the least any reader must do;
* ingest: ``dentdb.pipeline.ingest`` (discover, read, de-identify, write the compressed record
  atomically, catalog), with ``--no-segment`` and, with ``--segment``, the full pipeline.

Prints times, the ratio ingest time / bare time, and the peak resident memory the work adds (peak
RSS minus the RSS after imports, Linux ``/proc/self/clear_refs``) over the float32 volume size. The
ingest resets the high-water mark at each stage it measures, so its peak is the highest of the
stages' peaks (in the record's costs) and the mark left at the end. Per stage: its time, its peak
and what it added to the resident memory it started with.

With ``--segment`` it also times scikit-learn's ``GaussianMixture`` fitted alone on every voxel
with the classes the ingest's segmentation used, and prints the whole ingest's time over it.

Usage: ``python scripts/bench/bench_ingest.py [--size 256] [--repeat 2] [--segment]``
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def make_series(folder: Path, n: int) -> None:
    """A tooth-like specimen (dentine spheres with enamel caps on wax, noise) as a CT series."""
    from dentdb.dicom_write import write_ct_series
    from dentdb.volume import Volume

    rng = np.random.default_rng(0)
    array = np.full((n, n, n), -1000.0, dtype=np.float32)
    array[: n // 4] = 0.0
    k, j, i = np.ogrid[:n, :n, :n]
    for centre in ((0.55, 0.5, 0.3), (0.55, 0.5, 0.72)):
        r2 = (k - centre[0] * n) ** 2 + (j - centre[1] * n) ** 2 + (i - centre[2] * n) ** 2
        array[r2 < (0.2 * n) ** 2] = 2400.0
        array[r2 < (0.16 * n) ** 2] = 1500.0
    array += rng.normal(0, 40, array.shape).astype(np.float32)
    volume = Volume(np.round(array), (0.2, 0.2, 0.2), (0.0, 0.0, 0.0))
    write_ct_series(volume, folder, patient={"PatientID": "BENCH"})


def _status_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field}")


def _reset_peak() -> int:
    """Reset the peak RSS to the current RSS (Linux clear_refs 5); returns the current RSS in bytes.
    (ru_maxrss cannot be used: a subprocess inherits its parent's high-water mark across exec.)"""
    Path("/proc/self/clear_refs").write_text("5")
    return _status_kb("VmRSS") * 1024


def child(mode: str, series: Path, db: Path) -> dict:
    """One measurement in this process: wall time, RSS before the work and peak RSS during it."""
    if mode.startswith("gmm"):
        # scikit-learn's GaussianMixture fitted on every voxel, the classes the ingest used: what a
        # plain EM segmentation costs before any labelling, meshing or storing
        from sklearn.mixture import GaussianMixture

        from dentdb.dicom import discover_series, read_series

        volume = read_series(discover_series([series])[0]).volume
        x = volume.array.reshape(-1, 1).astype(np.float64)
        before = _reset_peak()
        start = time.perf_counter()
        GaussianMixture(n_components=int(mode.split(":")[1]), random_state=0).fit(x)
        elapsed = time.perf_counter() - start
        peak = _status_kb("VmHWM") * 1024
    elif mode == "bare":
        import pydicom

        before = _reset_peak()
        start = time.perf_counter()
        datasets = [pydicom.dcmread(p) for p in sorted(series.iterdir())]
        array = np.stack([ds.pixel_array for ds in datasets]).astype(np.float32)
        array *= float(datasets[0].RescaleSlope)
        array += float(datasets[0].RescaleIntercept)
        elapsed = time.perf_counter() - start
        peak = _status_kb("VmHWM") * 1024
    else:
        # Everything this ingest imports, so the timing is of the work and the baseline holds the
        # code (the analysis modules only when it segments: without, ingest never loads them).
        import importlib

        import tqdm  # noqa: F401

        import dentdb
        from dentdb.metadata import _validator
        from dentdb.pipeline import ingest

        for module in ["dentdb.dicom", "dentdb.deid"] + (
                ["dentdb.segment", "dentdb.teeth", "dentdb.mesh", "dentdb.qc"] if mode == "segment" else []):
            importlib.import_module(module)

        _validator("subject")
        before = _reset_peak()
        start = time.perf_counter()
        summary = ingest(series, db, segment=mode == "segment", progress=False, force=True)
        elapsed = time.perf_counter() - start
        assert summary.ok and len(summary.stored) == 1, summary.rejected
        end_peak = _status_kb("VmHWM") * 1024
        costs = dentdb.open(db).record(summary.stored[0][1]).provenance["costs"]
        peak = max([end_peak] + [c["peak_memory_mb"] * 1024 ** 2 for c in costs.values()])
    return {"seconds": elapsed, "rss_before": before, "peak": peak}


def measure(mode: str, series: Path, db: Path, repeat: int) -> dict:
    """Best time and lowest peak of ``repeat`` fresh subprocesses."""
    runs = []
    for _ in range(repeat):
        out = subprocess.run([sys.executable, __file__, "--child", mode, str(series), str(db)],
                             capture_output=True, text=True)
        if out.returncode:
            raise RuntimeError(f"{mode} measurement of {series} failed:\n{out.stderr[-3000:]}")
        runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
    best = min(runs, key=lambda r: r["peak"] - r["rss_before"])
    return {"seconds": min(r["seconds"] for r in runs), "rss_before": best["rss_before"],
            "peak": best["peak"], "above": best["peak"] - best["rss_before"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=256, help="voxels per side (default 256)")
    parser.add_argument("--repeat", type=int, default=2, help="runs per measurement; best is kept")
    parser.add_argument("--segment", action="store_true", help="also time the full pipeline")
    parser.add_argument("--child", nargs=3, metavar=("MODE", "SERIES", "DB"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        mode, series, db = args.child
        print(json.dumps(child(mode, Path(series), Path(db))))
        return

    work = Path(tempfile.mkdtemp(prefix="dentdb-bench-"))
    try:
        series, db = work / "series", work / "db"
        make_series(series, args.size)
        volume_bytes = args.size ** 3 * 4
        bare = measure("bare", series, db, args.repeat)
        modes = ["no-segment"] + (["segment"] if args.segment else [])
        results = {m: measure(m, series, db, args.repeat if m == "no-segment" else 1) for m in modes}
        record = next((db / "records").glob("*.h5"))
        mb = 1024 ** 2
        print(f"series: {args.size}^3 voxels, {len(list(series.iterdir()))} files, "
              f"float32 volume {volume_bytes / mb:.0f} MB, record file {record.stat().st_size / mb:.1f} MB")
        print(f"bare pydicom read+stack: {bare['seconds']:.2f} s, peak memory above start "
              f"{bare['above'] / mb:.0f} MB = {bare['above'] / volume_bytes:.2f} x volume")
        for mode, r in results.items():
            print(f"ingest {mode}: {r['seconds']:.2f} s = {r['seconds'] / bare['seconds']:.2f} x bare; "
                  f"peak memory above start {r['above'] / mb:.0f} MB = "
                  f"{r['above'] / volume_bytes:.2f} x volume (process peak {r['peak'] / mb:.0f} MB, "
                  f"imports {r['rss_before'] / mb:.0f} MB)")
        # where the time went, as the record itself measured it (the last ingest: the fullest)
        import dentdb

        stored = dentdb.open(db).record(record.stem)
        costs = stored.provenance["costs"]
        if args.segment:
            n_classes = len(stored.provenance["parameters"]["segment"]["class_names"])
            gmm = measure(f"gmm:{n_classes}", series, db, 1)
            print(f"scikit-learn GaussianMixture({n_classes}) fit alone on the same voxels: "
                  f"{gmm['seconds']:.2f} s; ingest with segmentation / that fit = "
                  f"{results['segment']['seconds'] / gmm['seconds']:.2f}")
        total = sum(c["wall_s"] for c in costs.values())
        print("stages of the last ingest (peak resident memory; what the stage added to the memory "
              "it started with):")
        for stage, c in costs.items():
            added = (c["peak_memory_mb"] - c["start_memory_mb"]) * mb
            print(f"  {stage}: {c['wall_s']:.2f} s ({100 * c['wall_s'] / total:.0f} %), CPU "
                  f"{c['cpu_s']:.2f} s, peak {c['peak_memory_mb']:.0f} MB, added {added / mb:.0f} MB "
                  f"= {added / volume_bytes:.1f} x volume")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
