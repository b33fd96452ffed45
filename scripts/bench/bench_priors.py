"""Benchmark: 2D-PCA vs PCA on the same height maps (fit time, peak memory, reconstruction error).

The source dissertation (chapter VII) argues that 2D-PCA is faster because its covariance G (m x m)
is much smaller than a PCA covariance. This script measures it on 200 crown-like height maps of
100 x 100 pixels (shapemodel.metrics.crown_population: 5 known smooth fields plus 0.01 mm noise)
and compares reconstruction errors of training and 50 held-out maps at equal numbers of final
coefficients. Our PCA never forms the D x D covariance (thin SVD of the M x D data); ``--naive``
also times the textbook D x D covariance eigendecomposition on a smaller grid for reference.

Run: .venv/bin/python scripts/bench/bench_priors.py [--repeats 3] [--naive]
"""
from __future__ import annotations

import argparse
import time
import tracemalloc

import numpy as np
from threadpoolctl import threadpool_limits

from shapemodel.metrics import crown_population
from shapemodel.pca import PCAShapeModel, principal_modes
from shapemodel.pca2d import TwoDPCAShapeModel, TwoSidedTwoDPCAShapeModel, leading_eigenvectors

COEFFICIENT_COUNTS = (1, 2, 3, 5, 10, 20, 50)


def time_and_memory(fit, repeats):
    """Best wall time (s) of ``repeats`` fits (the least disturbed by other load) and the peak traced
    allocation (MB) of one fit (numpy buffers; BLAS-internal buffers are not traced)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        model = fit()
        times.append(time.perf_counter() - start)
    tracemalloc.start()
    fit()
    peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    return model, float(np.min(times)), peak


def reconstruction_errors(model, heights):
    """Mean absolute reconstruction error (mm) of ``heights`` for each coefficient count."""
    errors = {}
    for count in COEFFICIENT_COUNTS:
        if count <= model.n_components_:
            reconstruction = model.reconstruct(heights, n_modes=count)
            errors[count] = float(np.nanmean(np.abs(reconstruction - heights)))
    return errors


def decomposition_only(offsets, mask, k=10):
    """The eigen-problems alone on prepared mean-offset maps: PCA's thin SVD vs 2D-PCA's G + feature PCA."""
    pixels = offsets.reshape(len(offsets), -1)[:, mask.ravel()]

    def two_d_pca():
        stacked = offsets.reshape(-1, offsets.shape[2])
        _, basis = leading_eigenvectors(stacked.T @ stacked / len(offsets), k)
        features = (offsets @ basis).reshape(len(offsets), -1)
        return principal_modes(features - features.mean(axis=0))

    return {"PCA thin SVD (M x D)": lambda: principal_modes(pixels),
            f"2D-PCA G (m x m) + PCA of M x n{k}": two_d_pca}


def naive_covariance_pca_seconds(heights):
    """Textbook PCA: form the D x D covariance and eigendecompose it (for reference only)."""
    data = heights.reshape(len(heights), -1)
    start = time.perf_counter()
    centred = data - data.mean(axis=0)
    covariance = centred.T @ centred / (len(data) - 1)
    np.linalg.eigh(covariance)
    return time.perf_counter() - start, covariance.nbytes / 2**20


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1, help="BLAS threads (1: reproducible on shared machines)")
    parser.add_argument("--naive", action="store_true", help="also time a D x D covariance PCA on 50 x 50 maps")
    args = parser.parse_args()

    population = crown_population(n_shapes=250, shape=(100, 100), n_fields=5, noise_sd=0.01, rng=0)
    train, test = population.heights[:200], population.heights[200:]
    masks = population.masks[:200]
    print(f"data: {train.shape[0]} training + {test.shape[0]} held-out height maps of {train.shape[1]} x "
          f"{train.shape[2]} ({int(masks[0].sum())} valid pixels each), {args.threads} BLAS thread(s)")
    candidates = {
        "PCA (thin SVD)": lambda: PCAShapeModel().fit(train, masks=masks),
        "2D-PCA K=10": lambda: TwoDPCAShapeModel(k=10).fit(train, masks=masks),
        "2D-PCA K=20": lambda: TwoDPCAShapeModel(k=20).fit(train, masks=masks),
        "(2D)^2PCA 10x10": lambda: TwoSidedTwoDPCAShapeModel(k=10, k_rows=10).fit(train, masks=masks),
    }
    results = {}
    with threadpool_limits(limits=args.threads, user_api="blas"):
        for name, fit in candidates.items():
            model, seconds, peak = time_and_memory(fit, args.repeats)
            results[name] = (model, seconds, peak, reconstruction_errors(model, train),
                             reconstruction_errors(model, test))
        mean = train.mean(axis=0)
        offsets = np.where(masks[0], train - mean, 0.0)
        cores = {name: time_and_memory(run, args.repeats)[1:] for name, run in
                 decomposition_only(offsets, masks[0]).items()}
        naive = naive_covariance_pca_seconds(train[:, ::2, ::2]) if args.naive else None

    reference_seconds, reference_peak = results["PCA (thin SVD)"][1:3]
    print(f"\nbest of {args.repeats} fits (fit includes mask handling and the training coefficients)")
    print(f"{'model':18s} {'fit s':>8s} {'peak MB':>8s} {'time/PCA':>9s} {'mem/PCA':>8s} {'modes':>6s}")
    for name, (model, seconds, peak, _, _) in results.items():
        print(f"{name:18s} {seconds:8.3f} {peak:8.1f} {seconds / reference_seconds:9.2f} "
              f"{peak / reference_peak:8.2f} {model.n_components_:6d}")
    core_reference = next(iter(cores.values()))
    print("\ndecomposition only (data already prepared):")
    for name, (seconds, peak) in cores.items():
        print(f"  {name:36s} {seconds:8.3f} s {peak:8.1f} MB   time ratio {seconds / core_reference[0]:.2f}, "
              f"memory ratio {peak / core_reference[1]:.2f}")
    d = train.shape[1] * train.shape[2]
    print(f"\ncovariance sizes: PCA data {train.shape[0]} x {d} (Gram {train.shape[0]}^2), 2D-PCA G "
          f"{train.shape[2]} x {train.shape[2]}, textbook PCA covariance {d} x {d} = {d * d * 8 / 2**20:.0f} MB")
    if naive is not None:
        print(f"textbook D x D covariance PCA on 50 x 50 maps: {naive[0]:.2f} s, covariance {naive[1]:.0f} MB")

    for split, index in (("training", 3), ("held-out", 4)):
        print(f"\nmean |reconstruction error| (mm), {split} maps, by number of coefficients")
        print(f"{'model':18s} " + " ".join(f"{c:>8d}" for c in COEFFICIENT_COUNTS))
        for name, result in results.items():
            errors = result[index]
            print(f"{name:18s} " + " ".join(f"{errors[c]:8.4f}" if c in errors else f"{'-':>8s}"
                                           for c in COEFFICIENT_COUNTS))
        pca_errors = results["PCA (thin SVD)"][index]
        for name in ("2D-PCA K=10", "(2D)^2PCA 10x10"):
            ratios = [results[name][index][c] / pca_errors[c] for c in (5, 10, 20)]
            print(f"error ratio {name} / PCA at 5, 10, 20 coefficients: " + ", ".join(f"{r:.2f}" for r in ratios))


if __name__ == "__main__":
    main()
