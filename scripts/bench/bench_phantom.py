"""Benchmark: one 0.2 mm bone-block specimen with three teeth, against a same-grid reference.

The reference, measured in the same run on the same grid, is one standard-normal fill plus one
Gaussian filter (sigma 1 voxel): the cost floor of imaging any volume of that size. The ratio is
what to compare across machines; seconds are printed for orientation.

    .venv/bin/python scripts/bench/bench_phantom.py [--repeat 2]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from scipy import ndimage

from dentdb.phantom import make_specimen
from dentdb.phantom.anatomy import _tooth_shape_cached

TEETH = ("mandibular_premolar", "mandibular_premolar", "mandibular_molar")


def reference(shape) -> float:
    t0 = time.perf_counter()
    a = np.random.default_rng(0).standard_normal(shape, dtype=np.float32)
    ndimage.gaussian_filter(a, 1.0, output=a)
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--kind", default="bone_block")
    args = parser.parse_args()
    rows = []
    for r in range(args.repeat):
        _tooth_shape_cached.cache_clear()  # include building the tooth fields every time
        t0 = time.perf_counter()
        sp = make_specimen(args.kind, TEETH, seed=r, spacing=(0.2, 0.2, 0.2))
        t_specimen = time.perf_counter() - t0
        t_ref = reference(sp.volume.shape)
        rows.append((t_specimen, t_ref))
        print(f"run {r}: grid {sp.volume.shape} ({np.prod(sp.volume.shape) / 1e6:.1f} M voxels) "
              f"specimen {t_specimen:.2f} s, reference {t_ref:.2f} s, ratio {t_specimen / t_ref:.1f}")
    best = min(rows, key=lambda x: x[0] / x[1])
    print(f"best ratio specimen / (normal fill + gaussian_filter): {best[0] / best[1]:.1f} "
          f"({best[0]:.2f} s vs {best[1]:.2f} s)")


if __name__ == "__main__":
    main()
