"""Benchmark: dentdb segmentation (histogram EM + HMRF) and meshing on a 256^3 specimen against
scikit-learn's GaussianMixture fitted on all voxels with the same classes.

scikit-learn runs twice: as shipped (k-means initialisation) and started from our fitted means.
All label maps are named the same way (class order -> dentdb codes, pulp by topology) and scored
with Dice against the phantom truth; the meshing time (same ``build_meshes``) is added to both.

    .venv/bin/python scripts/bench/bench_segment.py [--size 256] [--seed 0]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from sklearn.mixture import GaussianMixture

from dentdb import labels as L
from dentdb.mesh import build_meshes
from dentdb.phantom import make_specimen
from dentdb.segment import dice, labels_from_classes, segment_volume
from dentdb.teeth import split_teeth

STRUCTURES = {"enamel": (L.ENAMEL,), "dentine": (L.DENTINE,), "pulp": (L.PULP,), "base": (L.BASE,)}


def cubic_specimen(size: int, seed: int):
    """A one-molar teeth-on-wax specimen resampled finer and cropped to ``size``^3 voxels."""
    probe = make_specimen("teeth_on_wax", seed=seed, spacing=(0.4, 0.4, 0.4))
    extent = np.asarray(probe.volume.shape) * 0.4  # mm along k, j, i
    step = float(extent.max()) / size * 0.98
    spec = make_specimen("teeth_on_wax", seed=seed, spacing=(step, step, step),
                         margin_mm=1.5 + 0.5 * float(size * step - extent.min()) + 4 * step)
    shape = np.asarray(spec.volume.shape)
    if np.any(shape < size):
        raise RuntimeError(f"specimen {tuple(shape)} smaller than {size}^3; raise the margin")
    start = (shape - size) // 2
    box = tuple(slice(int(a), int(a) + size) for a in start)
    vol = spec.volume
    origin = vol.index_to_lps(np.asarray(start[::-1], float))
    cropped = type(vol)(np.ascontiguousarray(vol.array[box]), vol.spacing, origin, vol.direction,
                        dict(vol.header))
    return cropped, np.ascontiguousarray(spec.labels[box]), step


def scores(labels, truth) -> dict:
    return {name: dice(np.isin(labels, codes), np.isin(truth, codes))
            for name, codes in STRUCTURES.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    vol, truth, step = cubic_specimen(args.size, args.seed)
    print(f"specimen {vol.shape} voxels of {step:.3f} mm ({vol.array.size / 1e6:.1f} M voxels)")

    t0 = time.perf_counter()
    seg = segment_volume(vol, {"specimen_kind": "teeth_on_wax"})
    t_ours = time.perf_counter() - t0
    names = seg.params["class_names"]

    x = vol.array.reshape(-1, 1).astype(np.float64)

    def sklearn_labels(**kw):
        """GaussianMixture on every voxel, labels named exactly like ours; (labels, means, s)."""
        t0 = time.perf_counter()
        gmm = GaussianMixture(n_components=len(names), random_state=0, **kw).fit(x)
        order = np.argsort(gmm.means_.ravel())
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        classes = rank[gmm.predict(x)].reshape(vol.shape).astype(np.uint8)
        labels, _, _ = labels_from_classes(classes, vol.array, gmm.means_.ravel()[order],
                                           gmm.covariances_.ravel()[order], names,
                                           spacing_kji=vol.spacing[::-1])
        return labels, gmm.means_.ravel()[order], time.perf_counter() - t0

    # scikit-learn as shipped (k-means initialisation), and started from our fitted means
    sk_labels, sk_means, t_sk = sklearn_labels()
    sk2_labels, sk2_means, t_sk2 = sklearn_labels(means_init=seg.means.reshape(-1, 1))

    t0 = time.perf_counter()
    inst, _, _ = split_teeth(seg.labels, vol)
    meshes, _ = build_meshes(seg.labels, inst, vol)
    t_mesh = time.perf_counter() - t0

    ours, theirs, theirs2 = scores(seg.labels, truth), scores(sk_labels, truth), scores(sk2_labels, truth)
    print(f"{'':24s}{'time s':>9s}" + "".join(f"{n:>10s}" for n in STRUCTURES) + "   class means")
    for label, t, sc, mu in (("dentdb", t_ours, ours, seg.means), ("sklearn GMM", t_sk, theirs, sk_means),
                             ("sklearn GMM, our init", t_sk2, theirs2, sk2_means)):
        print(f"{label:24s}{t:9.2f}" + "".join(f"{sc[n]:10.4f}" for n in STRUCTURES)
              + "   " + ", ".join(f"{m:.0f}" for m in mu))
    print(f"meshing (split_teeth + build_meshes, {len(meshes)} meshes): {t_mesh:.2f} s")
    for label, t in (("sklearn GMM", t_sk), ("sklearn GMM, our init", t_sk2)):
        print(f"speed-up vs {label:22s} segmentation only {t / t_ours:6.1f} x, "
              f"segmentation + meshing {(t + t_mesh) / (t_ours + t_mesh):6.1f} x")
    print("Dice difference (dentdb - sklearn): "
          + ", ".join(f"{n} {ours[n] - theirs[n]:+.4f}" for n in STRUCTURES))
    print("Dice difference (dentdb - sklearn, our init): "
          + ", ".join(f"{n} {ours[n] - theirs2[n]:+.4f}" for n in STRUCTURES))


if __name__ == "__main__":
    main()
