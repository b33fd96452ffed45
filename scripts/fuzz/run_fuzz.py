"""Long fuzz run of dentdb's readers: the properties of tests/test_fuzz.py with many examples.

Runs the filter language, manifest, DICOM (mutated headers, truncated pixel data) and .feb
properties with ``--examples`` examples each and a random seed (the default test run uses 40,
derandomized), then prints, per reader, how many inputs were tried and which distinct documented
errors they produced. Any input that gives another kind of error, a message that is not one line,
or runs past the deadline fails the run, and pytest prints the shrunk failing input.

Usage: python scripts/fuzz/run_fuzz.py [--examples 2000] [-k dicom]
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=2000)
    parser.add_argument("-k", default="", help="pytest -k expression to run some readers only")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "outcomes.jsonl"
        env = dict(os.environ, DENTDB_FUZZ_EXAMPLES=str(args.examples), DENTDB_FUZZ_LOG=str(log),
                   DENTDB_FUZZ_SEED="1")
        command = [sys.executable, "-m", "pytest", "-q", "-p", "no:warnings",
                   str(ROOT / "tests" / "test_fuzz.py")] + (["-k", args.k] if args.k else [])
        result = subprocess.run(command, cwd=ROOT, env=env)
        outcomes = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
    by_reader = collections.defaultdict(collections.Counter)
    for o in outcomes:
        by_reader[o["reader"]][(o["kind"], o["message"])] += 1
    for reader, counts in sorted(by_reader.items()):
        tried = sum(counts.values())
        errors = {k: n for k, n in counts.items() if k[0] != "ok"}
        print(f"\n{reader}: {tried} inputs, {tried - sum(errors.values())} read, "
              f"{len(errors)} distinct documented errors")
        for (kind, message), n in sorted(errors.items(), key=lambda kv: -kv[1])[:15]:
            print(f"  {n:6d}  {kind}: {message}")
    print(f"\npytest exit status {result.returncode} (0: no undocumented error, no hang)")
    return result.returncode


if __name__ == "__main__":
    sys.exit(main())
