"""Per-tooth motion between phantom cast pairs against their exact truth (issue 18).

Each pair is one randomised subject (subject seed = 9000 + n, jaw alternating lower/upper, never
tuned on): a pre- and a post-repair phantom cast (the post arch keeps 20 % of the malalignment), the
post cast placed elsewhere in the scanner by a random rigid map (up to 15 deg, 10 mm). The casts
are the phantom's voxel labels (``STONE``), so the errors are those of tooth finding, numbering,
registration and crown fitting, not of the segmentation.

Prints per pair: teeth found and numbered right, reference used, median translation and rotation
error; then the medians over all teeth of all pairs against the goals (<= 0.1 mm, <= 1 deg) and
the number of pairs with every tooth numbered right (goal >= 19 of 20).

    .venv/bin/python scripts/bench/bench_casts.py [--n 20] [--spacing 0.4] [--json out.json]
    # or shared between two processes, then summarised:
    ... --pairs 0:10 --json a.json & ... --pairs 10:20 --json b.json; ... --summarise a.json b.json

Measured with the defaults (20 pairs, 0.4 mm, 280 teeth): median translation error 0.022 mm
(95th percentile 0.058 mm), median rotation error 0.55 deg (95th percentile 1.61 deg; molars 0.33,
premolars 0.78, canines 0.65, incisors 0.64 deg), every tooth numbered right in 20 of 20 pairs;
true motions median 0.48 mm / 6.3 deg (up to 2.3 mm / 25.5 deg); 1-3 min a pair on a loaded
2-core machine.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
from scipy.spatial.transform import Rotation

from dentdb.casts import compare
from dentdb.phantom.cast_motion import make_cast_pair, motion_error, phantom_fdi


def random_placement(rng) -> np.ndarray:
    """A rigid map of up to 15 deg about a random axis and up to 10 mm."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec(np.radians(rng.uniform(0, 15)) * axis).as_matrix()
    m[:3, 3] = rng.uniform(-10, 10, 3)
    return m


def numbered_right(teeth, specimen, placement) -> bool:
    """Every truth tooth found under its own FDI number: the crown centre found as ``fdi``, taken
    back through the cast's ``placement``, is nearest the truth tooth numbered ``fdi``."""
    truth = phantom_fdi(specimen)
    if sorted(teeth.fdi) != sorted(truth.values()):
        return False
    back = np.linalg.inv(placement)
    for f in teeth.fdi:
        centre = teeth.tooth_points(f, 1.0)[0].mean(axis=0) @ back[:3, :3].T + back[:3, 3]
        nearest = min(specimen.teeth, key=lambda t: np.linalg.norm(t.pose[:3, 3] - centre))
        if truth[nearest.index] != f:
            return False
    return True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=20)
    parser.add_argument("--spacing", type=float, default=0.4)
    parser.add_argument("--first", type=int, default=9000, help="subject seed of pair 0")
    parser.add_argument("--pairs", default=None,
                        help="run only pairs START:STOP of the N (to share them between processes)")
    parser.add_argument("--json", default=None, help="write the per-tooth errors here")
    parser.add_argument("--summarise", nargs="+", default=None,
                        help="only print the summary of per-tooth JSON files written with --json")
    args = parser.parse_args()
    if args.summarise:
        rows = [r for path in args.summarise for r in json.load(open(path))]
        summarise(rows, len({r["pair"] for r in rows}), args.spacing)
        return
    start, stop = (int(v) for v in args.pairs.split(":")) if args.pairs else (0, args.n)
    rows = []
    print(f"{args.n} phantom cast pairs, {args.spacing} mm voxels")
    print("pair  subject jaw    teeth numbered reference  med_trans_mm  med_rot_deg  max_trans_mm"
          "  max_rot_deg  true_motion_mm  s")
    for n in range(start, stop):
        t0 = time.time()
        subject_seed = args.first + n
        jaw = ("lower", "upper")[n % 2]
        placement = random_placement(np.random.default_rng(np.random.SeedSequence([args.first, 18, n])))
        pair = make_cast_pair(subject_seed, jaw=jaw, spacing=args.spacing, placement=placement)
        result = compare(pair.pre, pair.post)
        # the post cast's teeth are the same phantom teeth moved: numbered right when each found
        # crown, moved back by its true motion, lands on the pre truth tooth of its number
        ok = numbered_right(result.pre_teeth, pair.pre_specimen, np.eye(4)) and \
            numbered_right(result.post_teeth, pair.post_specimen, placement)
        errs = []
        fdi = phantom_fdi(pair.pre_specimen)
        truth_centre = {fdi[t.index]: t for t in pair.pre_specimen.teeth}
        for m in result.motions:
            if m.fdi not in pair.motions:
                continue
            e_t, e_r = motion_error(m.transform, pair.motions[m.fdi], m.centre)
            size = motion_error(np.eye(4), pair.motions[m.fdi], m.centre)
            errs.append((e_t, e_r, size[0], size[1]))
            rows.append({"pair": n, "subject_seed": subject_seed, "jaw": jaw, "fdi": m.fdi,
                         "tooth_type": truth_centre[m.fdi].tooth_type, "translation_error_mm": e_t,
                         "rotation_error_deg": e_r, "true_translation_mm": size[0],
                         "true_rotation_deg": size[1], "numbered_right": bool(ok)})
        e = np.array(errs)
        print(f"{n:4d}  {subject_seed:7d} {jaw:6s} {len(result.motions):5d} {str(ok):8s} {result.reference:9s}"
              f"  {np.median(e[:, 0]):12.3f} {np.median(e[:, 1]):12.2f} {e[:, 0].max():13.3f} {e[:, 1].max():12.2f}"
              f"  {np.median(e[:, 2]):14.2f} {time.time() - t0:4.0f}", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    summarise(rows, stop - start, args.spacing)


def summarise(rows: list, n_pairs: int, spacing: float) -> None:
    trans = np.array([r["translation_error_mm"] for r in rows])
    rots = np.array([r["rotation_error_deg"] for r in rows])
    right = len({r["pair"] for r in rows if r["numbered_right"]})
    print(f"\nover {len(rows)} teeth of {n_pairs} pairs at {spacing} mm:")
    print(f"  median translation error {np.median(trans):.3f} mm (goal <= 0.1), 95th percentile "
          f"{np.percentile(trans, 95):.3f} mm")
    print(f"  median rotation error    {np.median(rots):.2f} deg (goal <= 1), 95th percentile "
          f"{np.percentile(rots, 95):.2f} deg")
    print(f"  every tooth numbered right in {right} of {n_pairs} pairs (goal >= 19 of 20)")


if __name__ == "__main__":
    main()
