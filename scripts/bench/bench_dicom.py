"""Benchmark: dentdb's DICOM reader against bare pydicom on a 256^3 CT series.

For a classic series (one file per slice) and an Enhanced multi-frame file, compares

* bare: ``pydicom.dcmread`` of every file + ``pixel_array`` + ``np.stack`` (no sorting, no checks,
  no rescale), the least any reader must do;
* ``read_series`` alone (files already discovered), and ``discover_series`` + ``read_series``;

and prints the time ratios plus the reader's peak traced memory over the float32 volume size.

Usage: ``python scripts/bench/bench_dicom.py [--size 256] [--repeat 3] [--syntax explicit_le]``
"""
from __future__ import annotations

import argparse
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pydicom

from dentdb.dicom import discover_series, read_series
from dentdb.dicom_write import write_ct_series
from dentdb.volume import Volume


def best_time(function, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return min(times)


def bare_read(paths: list[Path]) -> np.ndarray:
    return np.stack([pydicom.dcmread(p).pixel_array for p in paths])


def peak_memory_ratio(function, volume_bytes: int) -> float:
    tracemalloc.start()
    function()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak / volume_bytes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=256, help="voxels per side")
    parser.add_argument("--repeat", type=int, default=3, help="timed runs (best is kept)")
    parser.add_argument("--syntax", default="explicit_le", choices=["explicit_le", "rle", "jpeg2000"])
    args = parser.parse_args()
    n = args.size
    rng = np.random.default_rng(0)
    array = rng.integers(-1000, 3000, (n, n, n)).astype(np.float32)
    volume = Volume(array, (0.2, 0.2, 0.25), (-25.6, -25.6, 0.0), np.eye(3))
    volume_bytes = array.nbytes
    print(f"volume {n}^3, transfer syntax {args.syntax}, best of {args.repeat}")
    with tempfile.TemporaryDirectory() as tmp:
        for enhanced in (False, True):
            folder = Path(tmp) / ("enhanced" if enhanced else "classic")
            start = time.perf_counter()
            paths = write_ct_series(volume, folder, enhanced=enhanced, transfer_syntax=args.syntax)
            write_time = time.perf_counter() - start
            ref = discover_series(folder)[0]
            t_bare = best_time(lambda: bare_read(paths), args.repeat)
            t_read = best_time(lambda: read_series(ref).volume, args.repeat)
            t_all = best_time(lambda: read_series(discover_series(folder)[0]).volume, args.repeat)
            memory = peak_memory_ratio(lambda: read_series(discover_series(folder)[0]).volume, volume_bytes)
            assert np.array_equal(read_series(ref).volume.array, array)
            kind = "enhanced (1 file)" if enhanced else f"classic ({len(paths)} files)"
            print(f"{kind:22s} write {write_time:6.2f} s | bare pydicom read+stack {t_bare:6.3f} s | "
                  f"read_series {t_read:6.3f} s (x{t_read / t_bare:.2f}) | discover+read {t_all:6.3f} s "
                  f"(x{t_all / t_bare:.2f}) | peak memory / float32 volume {memory:.2f}")


if __name__ == "__main__":
    main()
