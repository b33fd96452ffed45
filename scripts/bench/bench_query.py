"""Catalog query speed: dentdb's filter (compile + mask) against a plain numpy mask.

A catalog of N synthetic records (default 100,000) with the columns a dentdb catalog has (age with
gaps, gender with gaps, race, repair, jaw, specimen kind, a list of tooth types per record). The
plain numpy mask works on the same columns pre-converted to the fastest numpy form (fixed-width
unicode arrays, tooth types ';'-joined and searched with numpy.strings.find), conversion not timed.

Usage: python scripts/bench/bench_query.py [--n 100000] [--repeat 7]
Prints the best-of-repeat time of each and their ratio (filter / numpy).
"""
import argparse
import time

import numpy as np
import pandas as pd

from dentdb import schemas
from dentdb.query import compile_filter

DEFS = schemas.load("subject")["$defs"]


def synthetic_catalog(n: int, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    age = rng.uniform(5, 80, n).round(1)
    age[rng.random(n) < 0.1] = np.nan
    gender = rng.choice(np.array(DEFS["gender"]["enum"] + [None], dtype=object), n)
    n_teeth = rng.integers(1, 4, n)
    teeth_vocab = np.array(DEFS["tooth_type"]["enum"])
    picks = rng.integers(0, len(teeth_vocab), (n, 3))
    teeth = [list(teeth_vocab[row[:k]]) for row, k in zip(picks, n_teeth)]
    return pd.DataFrame({
        "record_id": [f"{i:016x}" for i in range(n)], "age": age, "gender": gender,
        "race": rng.choice(DEFS["race"]["enum"], n), "repair": rng.choice(DEFS["repair"]["enum"], n),
        "jaw": rng.choice(DEFS["jaw"]["enum"], n),
        "specimen_kind": rng.choice(DEFS["specimen_kind"]["enum"], n),
        "n_teeth": n_teeth, "tooth_types": teeth})


def best_of(fn, repeat: int) -> tuple[float, object]:
    times, result = [], None
    for _ in range(repeat):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return min(times), result


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=100_000, help="records in the synthetic catalog")
    parser.add_argument("--repeat", type=int, default=7, help="timed repetitions (best is kept)")
    args = parser.parse_args()

    df = synthetic_catalog(args.n)
    gender = df.gender.fillna("").to_numpy().astype("U1")
    known_gender = gender != ""
    age = df.age.to_numpy(float)
    repair = df.repair.to_numpy().astype("U4")
    race = df.race.to_numpy().astype("U8")
    teeth = np.array([";" + ";".join(t) + ";" for t in df.tooth_types])

    queries = {
        "scalar": ('gender == "F" and 18 <= age <= 30 and repair == "pre"',
                   lambda: (gender == "F") & (age >= 18) & (age <= 30) & (repair == "pre")),
        "issue example": (
            'gender == "F" and 18 <= age <= 30 and repair == "pre" and tooth_type == "mandibular_molar"',
            lambda: (gender == "F") & (age >= 18) & (age <= 30) & (repair == "pre")
            & (np.strings.find(teeth, ";mandibular_molar;") >= 0)),
        "or/not/in": ('not (race in ["white", "asian"] or gender != "M") or age > 70',
                      lambda: ~(np.isin(race, ["white", "asian"]) | ((gender != "M") & known_gender))
                      | (age > 70)),
    }
    print(f"catalog: {args.n} records, best of {args.repeat}")
    for name, (text, numpy_mask) in queries.items():
        t_filter, mask = best_of(lambda: compile_filter(text).mask(df), args.repeat)
        t_numpy, expected = best_of(numpy_mask, args.repeat)
        assert np.array_equal(mask, expected), f"{name}: filter and numpy masks differ"
        print(f"{name:14s} selects {int(mask.sum()):6d}: filter {t_filter * 1e3:7.2f} ms, "
              f"numpy {t_numpy * 1e3:7.2f} ms, ratio {t_filter / t_numpy:5.1f}")
    t_compile, _ = best_of(lambda: compile_filter(queries["issue example"][0]), args.repeat)
    print(f"compile alone (issue example): {t_compile * 1e3:.3f} ms")


if __name__ == "__main__":
    main()
