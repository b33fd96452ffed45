"""Releases against the database folder they come from: size, and `dentdb query` on each.

By default the database is the demo's (scripts/demo.sh: `phantom generate --n 4 --kind
teeth_on_wax --tooth mandibular_molar --seed 0`, ingested with segmentation), built in a temporary
folder; `--db PATH` measures an existing database (or release) instead.

Measured in the same run:

- sizes: the folder (every file under it), a full release, a release without volumes;
- `dentdb share` and `dentdb verify` wall times;
- `dentdb query` as a user runs it (a new process each time, interpreter start-up included) on the
  release and on the folder, best of --repeat, and the ratio;
- the same query in process (`dentdb.open(path).query(filter)`, opening included), best of
  --repeat, and the ratio.

Usage: python scripts/bench/bench_share.py [--db PATH] [--n 4] [--repeat 5]
"""
import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import dentdb

DENTDB = [sys.executable, "-m", "dentdb.cli"]
FILTER = 'repair == "pre" and age >= 18'


def folder_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.is_dir() \
        else path.stat().st_size


def run(*args) -> float:
    """Wall time of one `dentdb` command (it must succeed)."""
    start = time.perf_counter()
    subprocess.run([*DENTDB, *map(str, args)], check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def best_of(repeat: int, fn) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def build_demo_database(root: Path, n: int) -> Path:
    scans, db = root / "scans", root / "db"
    run("phantom", "generate", scans, "--n", n, "--kind", "teeth_on_wax", "--tooth",
        "mandibular_molar", "--seed", 0)
    run("ingest", scans, "--db", db, "--manifest", scans / "manifest.csv", "--jobs", 2, "-q")
    return db


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--db", type=Path, default=None, help="database to share (default: demo)")
    parser.add_argument("--n", type=int, default=4, help="demo specimens when building one")
    parser.add_argument("--repeat", type=int, default=5, help="timed repetitions (best is kept)")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="bench-share-") as scratch:
        scratch = Path(scratch)
        if args.db is None:
            start = time.perf_counter()
            db = build_demo_database(scratch, args.n)
            print(f"demo database: {args.n} specimens, built in {time.perf_counter() - start:.0f} s")
        else:
            db = args.db
        release, light = scratch / "release.zip", scratch / "no-volumes.zip"
        t_share = run("share", "--db", db, "--out", release)
        run("share", "--db", db, "--out", light, "--no-volumes")
        t_verify = run("verify", release)
        n_records = len(dentdb.open(release))
        size_db, size_release, size_light = folder_bytes(db), folder_bytes(release), folder_bytes(light)
        print(f"{n_records} records: folder {size_db / 1e6:.2f} MB, release {size_release / 1e6:.2f} MB "
              f"(ratio {size_release / size_db:.3f}), without volumes {size_light / 1e6:.2f} MB "
              f"(ratio {size_light / size_db:.3f}); share {t_share:.2f} s, verify {t_verify:.2f} s")

        cli_release = best_of(args.repeat, lambda: run("query", "--db", release, FILTER))
        cli_folder = best_of(args.repeat, lambda: run("query", "--db", db, FILTER))
        print(f"dentdb query (new process, best of {args.repeat}): release {cli_release * 1e3:.0f} ms, "
              f"folder {cli_folder * 1e3:.0f} ms, ratio {cli_release / cli_folder:.2f}")
        api_release = best_of(args.repeat, lambda: dentdb.open(release).query(FILTER))
        api_folder = best_of(args.repeat, lambda: dentdb.open(db, create=False).query(FILTER))
        print(f"open + query in process (best of {args.repeat}): release {api_release * 1e3:.2f} ms, "
              f"folder {api_folder * 1e3:.2f} ms, ratio {api_release / api_folder:.2f}")


if __name__ == "__main__":
    main()
