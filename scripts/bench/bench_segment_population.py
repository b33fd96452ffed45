"""Benchmark: segmentation of randomised phantom specimens from the image alone.

N specimens per kind (teeth on wax, bone block, jaw), each with randomised scanner and specimen
options (``dentdb.phantom.random_acquisition``: gain/offset far from HU, 12/16-bit signed or
unsigned storage, noise 20-150, cupping, metal of several kinds, a field of view that cuts the
specimen, anisotropic voxels). Every specimen is segmented with default parameters and no
specimen kind (it is inferred from the image), its teeth split and its quality checked as ingest
does. Printed: one line per specimen, then per kind the min / median Dice per class, the kind
inference and tooth-count hits, the QC verdicts, the specimens under a Dice minimum that QC did
not flag and those whose tooth count is wrong that QC passed (a wrong segmentation that passes QC
is a bug).

Seeds: specimen k of kind number j (in KINDS order) uses seed ``BENCH_SEED_BASE + 1000 j + k``.
No test and no tuning used these seeds (tuning used seeds below 1000, the tests use 500-599 and
one spent jaw, 962008).
Earlier bases were used up: 920000 by a preliminary run; 930000, whose failures (a gold crown,
merged molars and incisors) were examined to fix them, so its specimens are no longer unseen; and
940000 and 950000, run before the last changes (metal gap, stray-voxel classes, a crown with no
enamel left), some of whose failures were examined; 960000, whose jaws (merged and wrongly split
teeth, an amalgam jaw with one tooth) were examined to fix the tooth separation and its check;
970000, whose jaws 972001 and 972017 (two incisors as one instance) were examined to make the pulp
chamber check and split; 990000 and 1010000 (and upper jaws from 995000), on which those checks'
false positives were counted; 1040000, run once after them (jaws only) and its failures only
reported, until its two metal jaws (1042000, 1042010: dentine as dense as cortical bone, the
enamel split in two classes) were examined to name such fits; 1060000, run once with
``--calibrated`` after the head CT rule learnt that a head is big
(every teeth-on-wax specimen in a calibrated CT had been inferred a head: wax is as dense as soft
tissue), its failures only reported, and again uncalibrated (``--n 4``) before and after the
watersheds moved to ITK, to check that the rows stay the same; 1070000-1070004 made specimens for
an identity check of tooth separation (not scored); 1050000 (specimens 0-19 of each kind), run once
after the boundary rule learnt about tissues where three meet and the fit about dentine as dense as
cortical bone, its results reported and its one wrongly passed jaw (1052004) examined; 1080000,
1090000 and 1100000, each run once and reported, then their failures examined (a tooth on wax
taken for metal, the metal class taking the enamel's skin, an enamel split in two, jaws whose
cortex lies under the kind test's dense level, a coarse wax specimen) and all their metal and wax
specimens re-run to check the fixes; 1110000, run once after those fixes.

Scoring: Dice of enamel, dentine, pulp and bone (cortical + trabecular) against the truth at the
voxel centres; voxels of a composite filling (truth ``metal``, gray value within the enamel
range) count for neither side of the enamel score. A truth tooth counts when at least 80 mm^3 of it
lies in the field of view.

    .venv/bin/python scripts/bench/bench_segment_population.py [--n 30] [--spacing 0.2 0.4] [--jobs 2]
        [--kinds jaw] [--seed-base 1120000] [--start 0] [--calibrated] [--json rows.json]
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from dentdb import labels as L
from dentdb.execution import Execution, run_tasks
from dentdb.phantom import make_specimen, random_acquisition
from dentdb.qc import check_segmentation
from dentdb.segment import dice, segment_volume
from dentdb.teeth import split_teeth

KINDS = ("teeth_on_wax", "bone_block", "jaw")
BENCH_SEED_BASE = 1_120_000
CLASSES = {"enamel": (L.ENAMEL,), "dentine": (L.DENTINE,), "pulp": (L.PULP,), "bone": L.BONE_CLASSES}
#: Goals of issue 11: median and minimum Dice per class.
MEDIAN_GOAL = {"enamel": 0.97, "dentine": 0.97, "pulp": 0.92, "bone": 0.95}
MIN_GOAL = {"enamel": 0.90, "dentine": 0.90, "pulp": 0.80, "bone": 0.85}
MIN_TOOTH_MM3 = 80.0


def score(labels: np.ndarray, truth: np.ndarray, composite: bool) -> dict:
    """Dice per class present in the truth; a composite filling is left out of the enamel score."""
    out = {}
    ignore = (truth == L.METAL) if composite else np.zeros(truth.shape, bool)
    for name, codes in CLASSES.items():
        t = np.isin(truth, codes)
        if not t.any():
            continue
        s = np.isin(labels, codes)
        if name == "enamel":
            t, s = t & ~ignore, s & ~ignore
        out[name] = dice(s, t)
    return out


def run_item(item: tuple) -> dict:
    """One (kind, seed, spacing range) work item; module level, so it pickles to workers."""
    return run_one(*item)


def run_one(kind: str, seed: int, spacing_range, calibrated: bool = False) -> dict:
    options = random_acquisition(np.random.default_rng(seed), kind, spacing_range)
    if calibrated:  # a CT calibrated to Hounsfield units: the phantom's own gray scale
        options.update(gain=1.0, offset=0.0)
    t0 = time.perf_counter()
    sp = make_specimen(kind, seed=seed, **options)
    # the header `dentdb phantom generate` writes: RescaleType HU unless gain or offset moved the scale
    sp.volume.header.update(Modality="CT", RescaleType="HU" if calibrated else "US")
    t_make = time.perf_counter() - t0
    t0 = time.perf_counter()
    seg = segment_volume(sp.volume)
    instances, teeth, _ = split_teeth(seg.labels, sp.volume, {})
    inferred = seg.params["specimen_kind"]
    report = check_segmentation(seg.labels, instances, teeth, sp.volume, segmentation=seg.to_record(),
                                specimen_kind=inferred)
    t_seg = time.perf_counter() - t0
    ids, counts = np.unique(sp.instances[sp.instances > 0], return_counts=True)
    n_truth = int(np.sum(counts * sp.volume.voxel_volume >= MIN_TOOTH_MM3))
    dices = score(seg.labels, sp.labels, options["metal"] == "composite")
    under = [n for n, d in dices.items() if d < MIN_GOAL[n]]
    return {"kind": kind, "seed": seed, "options": options, "inferred": inferred, "dice": dices,
            "n_teeth": len(teeth), "n_truth": n_truth, "qc": report.verdict,
            "reasons": report.reasons, "under": under, "t_make": t_make, "t_seg": t_seg}


def describe(options: dict) -> str:
    sp = options["spacing"]
    return (f"gain {options['gain']:.2f} off {options['offset']:+.0f} {options['gray_dtype']} "
            f"noise {options['noise_sigma']:.0f} cup {options['cupping']:.2f} "
            f"vox {sp[0]:.2f}x{sp[1]:.2f}x{sp[2]:.2f} metal {options['metal'] or '-'} "
            f"fov_cut {options['fov_cut']:.2f}")


def summarise(rows: list) -> None:
    print()
    header = f"{'kind':14s}{'N':>4s}" + "".join(f"{n + ' min/med':>17s}" for n in CLASSES)
    print(header + f"{'kind ok':>9s}{'teeth ok':>10s}{'qc pass/warn/fail':>19s}{'under min, unflagged':>22s}"
          + f"{'count off, passed':>19s}")
    for kind in KINDS:
        mine = [r for r in rows if r["kind"] == kind]
        if not mine:
            continue
        cells = []
        for name in CLASSES:
            values = [r["dice"][name] for r in mine if name in r["dice"]]
            cells.append(f"{min(values):.3f}/{np.median(values):.3f}" if values else "-")
        verdicts = [sum(r["qc"] == v for r in mine) for v in ("pass", "warn", "fail")]
        unflagged = sum(bool(r["under"]) and r["qc"] == "pass" for r in mine)
        miscounted = sum(r["n_teeth"] != r["n_truth"] and r["qc"] == "pass" for r in mine)
        print(f"{kind:14s}{len(mine):4d}" + "".join(f"{c:>17s}" for c in cells)
              + f"{sum(r['inferred'] == kind for r in mine):>6d}/{len(mine):<2d}"
              + f"{sum(r['n_teeth'] == r['n_truth'] for r in mine):>7d}/{len(mine):<2d}"
              + f"{'/'.join(map(str, verdicts)):>19s}{unflagged:>22d}{miscounted:>19d}")
    print("goals: median " + ", ".join(f"{n} {v}" for n, v in MEDIAN_GOAL.items())
          + "; min " + ", ".join(f"{n} {v}" for n, v in MIN_GOAL.items()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=30, help="specimens per kind")
    ap.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    ap.add_argument("--spacing", nargs=2, type=float, default=(0.2, 0.4), metavar=("MIN", "MAX"),
                    help="range of the voxel sizes drawn (mm)")
    ap.add_argument("--jobs", type=int, default=1, help="specimens run at once (worker processes)")
    ap.add_argument("--seed-base", type=int, default=BENCH_SEED_BASE,
                    help="seed of specimen 0 of the first kind (a base nobody has looked at yet)")
    ap.add_argument("--start", type=int, default=0,
                    help="first specimen number k (to extend an earlier run of the same base)")
    ap.add_argument("--json", help="write the per-specimen rows to this file")
    ap.add_argument("--calibrated", action="store_true",
                    help="scanners calibrated to Hounsfield units (gain 1, offset 0, header RescaleType HU)")
    args = ap.parse_args()
    print(f"{args.n} specimens per kind, seeds {args.seed_base} + 1000 * kind + k (k from {args.start}), voxels "
          f"{args.spacing[0]}-{args.spacing[1]} mm, segmented with no specimen kind given"
          + (", scanners calibrated to HU" if args.calibrated else ""))
    items = [(kind, args.seed_base + 1000 * KINDS.index(kind) + k, tuple(args.spacing), args.calibrated)
             for kind in args.kinds for k in range(args.start, args.start + args.n)]
    rows = []
    for _, row in run_tasks(run_item, items, Execution(jobs=args.jobs)):
        if isinstance(row, BaseException):
            raise row
        rows.append(row)
        flag = " UNDER MIN: " + ",".join(row["under"]) if row["under"] else ""
        print(f"{row['kind']:13s} {row['seed']} {describe(row['options'])} -> {row['inferred']}, "
              + " ".join(f"{n} {d:.3f}" for n, d in row["dice"].items())
              + f", teeth {row['n_teeth']}/{row['n_truth']}, qc {row['qc']}{flag}"
              + f" ({row['t_make']:.0f}+{row['t_seg']:.0f} s)", flush=True)
        if row["qc"] != "pass":
            print("    " + "; ".join(row["reasons"][:4]), flush=True)
    summarise(rows)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(sorted(rows, key=lambda r: r["seed"]), f, indent=1, default=float)


if __name__ == "__main__":
    main()
