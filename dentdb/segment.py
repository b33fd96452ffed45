"""Tissue segmentation of a CBCT volume: a Gaussian mixture of intensities fitted by EM per scan,
with a hidden-Markov-random-field (Potts) prior on the labels.

Pipeline of :func:`segment_volume`:

1. EM on the intensity *histogram* (each bin weighted by its count): the mixture of a whole scan is
   fitted in milliseconds, independent of the number of voxels. Initialised by the exact optimal
   1-D k-means of the histogram (dynamic programming), so small bright classes (enamel) are not
   swallowed by the huge air class. The number of classes comes from the specimen kind, is given,
   or is chosen by BIC. Metal is found first (the outlier far above every tissue, or a small class
   well above the enamel) and the tissues are fitted to the gray values below it.
2. Labels: maximum likelihood per voxel (``regularization="none"``) or HMRF-EM
   (``"mrf"``): ICM under a Potts prior on the 26-neighbourhood, alternated with re-estimation of
   the mixture from the MRF posteriors. Only voxels whose label *can* change (data margin below the
   largest possible prior gain) are visited, so the cost scales with the boundary, not the volume.
3. Partial-volume correction: a voxel whose class lies strictly between the darkest and brightest
   class around it (e.g. a "dentine" rim on the enamel-air edge) is a mixture of those two and is
   given the one that dominates its intensity.
4. Naming by intensity order and context: darkest = air, brightest tissue = enamel, next = dentine,
   metal = extreme outlier class; dentine vs cortical bone (overlapping gray values) by a watershed
   from the enamel and from the trabecular bone that stops at the dark PDL gap; tissue darker than
   dentine enclosed by the tooth = pulp.
5. Pulp at sub-blur scale: canals and horns thinner than the point-spread function are found with
   a model of the blurred image (edge spread measured on the scan, pulp contrast measured in the
   chamber, the wall level of a blurred tube along thin canals); see :func:`_name_pulp`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage, special
from scipy.spatial import cKDTree
from scipy.stats import ncx2

from dentdb import labels as L
from dentdb.arrays import bincount, bounding_box, label, min_or_max_filter_in_place, slabs, slabs_with_halo, watershed
from dentdb.memory import release_freed_memory
from dentdb.params import json_safe, stage_params
from dentdb.volume import Volume

__all__ = [
    "Segmentation",
    "segment_volume",
    "infer_specimen_kind",
    "KindInference",
    "KIND_RULES",
    "fit_histogram_mixture",
    "labels_from_classes",
    "dice",
    "edge_blur_sigma",
    "DEFAULT_PARAMS",
    "CLASS_SETS",
]

# Intensity classes of each specimen kind, darkest first. Pulp is not an intensity class: it has the
# gray value of soft tissue and is found by topology (enclosed by the tooth).
CLASS_SETS = {
    "teeth_on_wax": ("background", "base", "dentine", "enamel"),
    # the PDL (0.2-0.3 mm) is too thin to be a histogram class; it shows as a dark gap at the root
    "bone_block": ("background", "base", "trabecular_bone", "cortical_bone", "dentine", "enamel"),
    "jaw": ("background", "soft_tissue", "trabecular_bone", "cortical_bone", "dentine", "enamel"),
    "mold": ("background", "stone"),
    # clinical CT: air, fat/soft tissue, trabecular and cortical bone; teeth are a small share and
    # are named by the same rules (dentine under enamel)
    "head_ct": ("background", "soft_tissue", "trabecular_bone", "cortical_bone", "dentine", "enamel"),
}

#: A mixture class with fewer voxels than this share is no tissue (e.g. the blurred edge of metal).
EDGE_CLASS_SHARE = 5e-4
#: A dentine class with fewer voxels than this share of the cortical class's is partial-volume
#: voxels between root and enamel, not the roots (jaw 1052000: 0.6 %; real roots hold far more).
SPURIOUS_ROOT_CLASS_SHARE = 0.05
#: Voxels above a metal candidate's threshold that enclose darker voxels amounting to this share of
#: their own are a tooth round its pulp (pulps are 2-10 % of a tooth), not metal: a filling, crown
#: or post is solid and sits on or in a tooth. A small bright tooth on wax passes the histogram's
#: outlier test as metal would (teeth on wax only).
METAL_MAX_ENCLOSED_SHARE = 0.005

#: A class between air and the wax is their partial volume (named background) while it holds less
#: than this share of the wax's voxels.
WAX_EDGE_CLASS_SHARE = 0.25

#: Specimen kinds whose scan is mostly teeth (and their bone): enamel is one of the big classes.
DENTAL_KINDS = ("teeth_on_wax", "bone_block", "jaw")

DEFAULT_PARAMS = {
    "specimen_kind": "auto",  # picks the class set; "auto": inferred from the image
    # (infer_specimen_kind) unless class_names or n_classes are given; None: n_classes or BIC
    "class_names": None,  # explicit intensity classes, darkest first (overrides specimen_kind)
    "n_classes": None,  # with no kind/names: fixed count, or None for BIC over bic_range
    "bic_range": (2, 8),
    "bic_tolerance": 1e-3,  # relative BIC margin within which fewer classes are preferred
    "extra_air_classes": 2,  # with a kind: classes added when the fit puts a tissue class on air
    "metal": "auto",  # True, False or "auto" (a metal class when the tests below find one)
    "metal_gap_ratio": 0.85,  # metal: top gap over the gray-value range of the tissues below it (enamel
    # stands up to ~0.7 of it above dentine; amalgam and gold 1-3)
    "metal_outlier_ratio": 2.0,  # ... and over the largest gap between neighbouring tissues
    "metal_share_ratio": 0.05,  # or metal: a top class this small against the class below it ...
    "metal_separation_sd": 6.0,  # ... and this many of that class's SDs above it
    "fit_tail_voxels": 25,  # the brightest voxels, left out of the mixture fit
    "enamel_dentine_ratio": (1.1, 2.0),  # with metal: enamel over dentine gray level above air; out
    # of this range there is no enamel class (a gold crown left none) and the fit is redone without
    "min_tissue_share": 0.02,  # dental kinds: a fit whose inner class holds less of the specimen
    # (the voxels above air) is passed over for one whose classes all hold tissue
    "n_bins": 2048,
    "max_iter": 300,
    "tol": 1e-7,  # relative change of the histogram log-likelihood
    "regularization": "mrf",  # "mrf" (HMRF-EM, Potts prior) or "none" (plain EM, ML labels)
    "beta": 1.5,  # Potts interaction per unit neighbour weight (log-likelihood units)
    "neighbourhood": 6,  # 6, 18 or 26 (neighbour weight 1/distance); 6 is as good here and faster
    "icm_max_sweeps": 10,
    "icm_stop_fraction": 1e-3,  # stop ICM when fewer candidates than this fraction change
    "hmrf_em_iter": 2,  # mixture re-estimations from MRF posteriors
    "partial_volume": True,  # mixel components in the EM and the boundary rule on the labels
    "partial_volume_passes": 2,
    "partial_volume_smoothing": "auto",  # Gaussian sigma (voxels) of the image the boundary rule reads
    "pulp_closing_voxels": 2,  # closing radius that seals the apical foramen before hole filling
    "psf_sigma_mm": "auto",  # Gaussian edge spread of the scan (auto: measured on its edges;
    # None: pulp by topology alone, no blurred-image model)
    "pulp_ridge_voxels": 5,  # window in which a canal's axis value is looked for
}


@dataclass
class Segmentation:
    """Result of :func:`segment_volume`.

    Attributes
    ----------
    labels : ndarray of uint8, same shape as the volume
        ``dentdb.labels`` codes.
    means, variances, weights : ndarray, shape (n_classes,)
        Gaussian mixture of intensities (pure classes), sorted by mean: the histogram EM fit,
        re-estimated by HMRF-EM when ``regularization="mrf"``.
    class_codes : ndarray of uint8, shape (n_classes,)
        ``dentdb.labels`` code each mixture class was named as.
    log_likelihood : float
        Log-likelihood of all voxels under the histogram EM fit (pure and partial-volume
        components, bins at their centres).
    n_iter : int
        EM iterations of the histogram fit.
    converged : bool
        Whether the histogram EM reached ``tol``.
    params : dict
        Every parameter that shaped the result, plus fit diagnostics (BIC, ICM sweeps, ...).
    """

    labels: np.ndarray
    means: np.ndarray
    variances: np.ndarray
    weights: np.ndarray
    class_codes: np.ndarray
    log_likelihood: float
    n_iter: int
    converged: bool
    params: dict = field(default_factory=dict)

    def to_record(self) -> dict:
        """The fit as a record stores it (``/segmentation`` attributes): everything but the labels,
        as plain JSON values."""
        return {
            "means": np.asarray(self.means, float).tolist(),
            "variances": np.asarray(self.variances, float).tolist(),
            "weights": np.asarray(self.weights, float).tolist(),
            "class_codes": np.asarray(self.class_codes, int).tolist(),
            "log_likelihood": float(self.log_likelihood),
            "n_iter": int(self.n_iter),
            "converged": bool(self.converged),
            "params": json_safe(self.params),
        }


def dice(a: np.ndarray, b: np.ndarray) -> float:
    """Dice overlap ``2|A&B| / (|A|+|B|)`` of two boolean masks (1.0 when both are empty)."""
    a = np.asarray(a, bool)
    b = np.asarray(b, bool)
    total = int(a.sum()) + int(b.sum())
    return 1.0 if total == 0 else 2.0 * int(np.logical_and(a, b).sum()) / total


# --------------------------------------------------------------------------------------------------
# Histogram EM


def _kmeans_1d_optimal(x: np.ndarray, w: np.ndarray, k: int) -> np.ndarray:
    """Globally optimal weighted 1-D k-means of sorted points ``x`` (dynamic programming).

    Returns the k cluster means. Cost O(k n^2) on n points, used on a coarse histogram.
    """
    n = len(x)
    cw = np.concatenate([[0.0], np.cumsum(w)])
    cwx = np.concatenate([[0.0], np.cumsum(w * x)])
    cwxx = np.concatenate([[0.0], np.cumsum(w * x * x)])
    # sse[i, j]: within-cluster sum of squares of points i..j (inclusive), i <= j
    i_idx, j_idx = np.triu_indices(n)
    sw = cw[j_idx + 1] - cw[i_idx]
    swx = cwx[j_idx + 1] - cwx[i_idx]
    swxx = cwxx[j_idx + 1] - cwxx[i_idx]
    sse = np.full((n, n), np.inf)
    with np.errstate(invalid="ignore", divide="ignore"):
        sse[i_idx, j_idx] = np.where(sw > 0, swxx - swx * swx / np.maximum(sw, 1e-300), 0.0)
    cost = sse[0].copy()  # best cost of points 0..j in one cluster
    splits = []
    for _ in range(1, k):
        # new_cost[j] = min_i cost[i-1] + sse[i, j] over i >= 1
        cand = cost[:-1, None] + sse[1:, :]
        arg = np.argmin(cand, axis=0)
        cost = cand[arg, np.arange(n)]
        splits.append(arg + 1)
    bounds = [n]
    j = n - 1
    for arg in reversed(splits):
        start = int(arg[j])
        bounds.append(start)
        j = start - 1
    bounds.append(0)
    bounds = sorted(set(bounds))
    means = []
    for s, e in zip(bounds[:-1], bounds[1:]):
        ws = cw[e] - cw[s]
        means.append((cwx[e] - cwx[s]) / ws if ws > 0 else x[s:e].mean())
    return np.asarray(means)


def _log_gauss(x: np.ndarray, means, variances, weights) -> np.ndarray:
    """``log(w_c N(x; mu_c, var_c))`` for every class (rows) and point (columns)."""
    var = np.asarray(variances)[:, None]
    return (
        np.log(np.maximum(np.asarray(weights, float), 1e-300))[:, None]  # an emptied class: no log(0)
        - 0.5 * np.log(2 * np.pi * var)
        - 0.5 * (x[None, :] - np.asarray(means)[:, None]) ** 2 / var
    )


def _log_pv(x: np.ndarray, means, variances, pairs) -> np.ndarray:
    """Log density of partial-volume mixes: a uniform fraction of class a in class b, i.e.
    ``U(mu_a, mu_b)`` convolved with a Gaussian of the pair's mean variance (rows = pairs)."""
    out = np.empty((len(pairs), len(x)))
    for row, (a, b) in enumerate(pairs):
        s = np.sqrt(0.5 * (variances[a] + variances[b]))
        lo, hi = sorted((means[a], means[b]))
        mass = special.ndtr((x - lo) / s) - special.ndtr((x - hi) / s)
        out[row] = np.log(np.maximum(mass, 1e-300)) - np.log(max(hi - lo, 1e-9))
    return out


def fit_histogram_mixture(
    centres: np.ndarray,
    counts: np.ndarray,
    n_classes: int,
    *,
    init_means: np.ndarray | None = None,
    partial_volume: bool = True,
    max_iter: int = 300,
    tol: float = 1e-7,
    min_variance: float | None = None,
    min_inner_share: float = 0.0,
) -> dict:
    """EM for a 1-D Gaussian mixture on a histogram (bins weighted by their counts).

    With ``partial_volume`` every pair of classes also has a mixel component (a voxel holding a
    uniform fraction of each, Santago & Gage style), so the many boundary voxels of small objects
    such as teeth do not drag the class means and inflate the variances. The pure-class means and
    variances are updated from the pure responsibilities (generalised EM).

    Parameters
    ----------
    centres, counts : ndarray, shape (n_bins,)
        Bin centres and voxel counts.
    n_classes : int
        Number of Gaussians (pure classes).
    init_means : ndarray, optional
        Starting means; default: the best of three starts, the optimal 1-D k-means of a 256-bin
        rebinning weighted by the counts, their square roots and their logarithms.
    partial_volume : bool
        Model the mixels between every pair of classes.
    max_iter, tol : int, float
        Stop after ``max_iter`` iterations or when the relative log-likelihood gain < ``tol``.
    min_variance : float, optional
        Variance floor (default: the squared bin width), keeps a class from collapsing on a bin.
    min_inner_share : float
        Of the multi-start fits, those whose classes between the lowest and the top one all hold at
        least this share of the voxels above the lowest class are preferred (where every tissue is
        known to be a big class).

    Returns
    -------
    dict with means, variances, weights (pure classes, sorted by mean; weights sum to 1 over the
    pure classes), pv_fraction (share of voxels that are mixels), log_likelihood, n_iter,
    converged, bic.
    """
    centres = np.asarray(centres, float)
    counts = np.asarray(counts, float)
    n = counts.sum()
    width = float(centres[1] - centres[0]) if len(centres) > 1 else 1.0
    floor = width**2 if min_variance is None else float(min_variance)
    if init_means is None:
        # multi-start: k-means on counts favours splitting the huge air class; on damped counts
        # (sqrt, log) small classes such as enamel or pulp get their own centre. Keep the best fit.
        coarse = max(1, len(centres) // 256)
        m = len(centres) // coarse * coarse
        cx = centres[:m].reshape(-1, coarse).mean(1)
        cc = counts[:m].reshape(-1, coarse).sum(1)
        keep = cc > 0
        kk = min(n_classes, int(keep.sum()))
        fits = [
            fit_histogram_mixture(
                centres,
                counts,
                n_classes,
                partial_volume=partial_volume,
                init_means=_kmeans_1d_optimal(cx[keep], damp(cc[keep]), kk),
                max_iter=max_iter,
                tol=tol,
                min_variance=min_variance,
            )
            for damp in (lambda c: c, np.sqrt, np.log1p)
        ]
        # a start that spends an inner class on a few stray voxels (a spike, the blurred edge of
        # metal, the streaked lower end of the enamel) loses to one whose classes all hold tissue,
        # whatever their likelihoods; a small top class may be metal (a titanium post)
        w = [f["weights"] for f in fits]
        tissue = [f for f, wf in zip(fits, w) if len(wf) < 3 or (wf[1:-1] / wf[1:].sum()).min() >= min_inner_share]
        return max(tissue or fits, key=lambda f: f["log_likelihood"])
    means = np.sort(np.asarray(init_means, float))
    if len(means) != n_classes:
        raise ValueError(f"n_classes={n_classes}: the histogram supports only {len(means)} classes")
    k = n_classes
    pairs = [(a, b) for a in range(k) for b in range(a + 1, k)] if partial_volume else []
    # start: hard assignment to the nearest mean gives the pure classes' first moments
    nearest = np.argmin(np.abs(centres[None, :] - means[:, None]), axis=0)
    resp_pure = np.zeros((k, len(centres)))
    resp_pure[nearest, np.arange(len(centres))] = 1.0
    gaps = np.diff(means) if k > 1 else np.array([np.ptp(centres)])
    variances = np.full(k, max((gaps.min() / 6.0) ** 2, floor))
    weights_all = np.concatenate([np.full(k, 0.9 / k), np.full(len(pairs), 0.1 / max(len(pairs), 1))])
    if not pairs:
        weights_all = np.full(k, 1.0 / k)
    prev = -np.inf
    converged = False
    it = 0
    ll = -np.inf
    for it in range(1, max_iter + 1):
        if it > 1:
            nk = resp_pure @ counts + 1e-12
            means = (resp_pure @ (counts * centres)) / nk
            variances = np.maximum((resp_pure @ (counts * centres**2)) / nk - means**2, floor)
        logp = _log_gauss(centres, means, variances, weights_all[:k])
        if pairs:
            logp = np.vstack(
                [logp, np.log(np.maximum(weights_all[k:], 1e-300))[:, None] + _log_pv(centres, means, variances, pairs)]
            )
        top = logp.max(0)
        lse = top + np.log(np.exp(logp - top).sum(0))
        ll = float(counts @ lse)
        resp = np.exp(logp - lse)
        weights_all = (resp @ counts) / n
        resp_pure = resp[:k]
        if np.isfinite(prev) and abs(ll - prev) <= tol * abs(ll):
            converged = True
            break
        prev = ll
    order = np.argsort(means)
    pure_w = weights_all[:k] / weights_all[:k].sum()
    n_free = 3 * k - 1 + len(pairs)
    return {
        "means": means[order],
        "variances": variances[order],
        "weights": pure_w[order],
        "pv_fraction": float(weights_all[k:].sum()),
        "log_likelihood": ll,
        "n_iter": it,
        "converged": converged,
        "bic": -2.0 * ll + n_free * np.log(n),
    }


# --------------------------------------------------------------------------------------------------
# Model selection and class naming


def _middle_names(m: int) -> list[str]:
    """Names of classes between air and dentine when only their count is known (darkest first)."""
    pool = ["base", "soft_tissue", "trabecular_bone", "cortical_bone"]
    return pool[:m] if m <= len(pool) else pool + [f"extra_{i}" for i in range(m - len(pool))]


def _names_for_count(k: int) -> list[str]:
    if k == 2:
        return ["background", "dentine"]
    return ["background"] + _middle_names(k - 3) + ["dentine", "enamel"]


def _checked_kind(kind: str) -> str:
    if kind not in CLASS_SETS:
        raise ValueError(f"params['specimen_kind']={kind!r}: expected one of {sorted(CLASS_SETS)}")
    return kind


def _select_mixture(centres, counts, p: dict, air_level=None, enclosed_share=None) -> tuple[dict, list[str], dict]:
    """Fit the mixture with the class set implied by ``p``; returns (fit, names, diagnostics).

    With ``air_level`` (gray value of the field-of-view border) and a specimen kind, a fit that
    spends a second class on air (cupping, an uneven air level) is refitted with one more class, up
    to ``extra_air_classes`` times, and the classes at air level are all named background: naming
    by rank alone would shift every tissue name by one. ``enclosed_share(level)`` (the scan's
    darker voxels enclosed by those above ``level``, as a share of the latter) lets a metal
    candidate of teeth on wax that holds a pulp be told for the tooth it is
    (:data:`METAL_MAX_ENCLOSED_SHARE`).
    """
    diag: dict = {}
    # a handful of extreme voxels (saturated detector pixels, streak peaks) would take a class of
    # their own: the brightest ``fit_tail_voxels`` are left out of every fit (labelled all the same)
    cum_top = np.cumsum(counts[::-1])[::-1]
    counts = np.where(cum_top > p["fit_tail_voxels"], counts, 0.0)

    # in a dental specimen every tissue is a good part of the specimen; in a head CT the teeth are
    # a few voxels
    min_inner = p["min_tissue_share"] if p["specimen_kind"] in DENTAL_KINDS else 0.0

    whole_scan_fits: dict = {}  # the metal tests' fits of the whole histogram, reused when no metal

    def fitted(k, used):
        if used is counts and k in whole_scan_fits:
            return whole_scan_fits[k]
        fit = fit_histogram_mixture(
            centres, used, k, partial_volume=p["partial_volume"], max_iter=p["max_iter"], tol=p["tol"],
            min_inner_share=min_inner,
        )
        if used is counts:
            whole_scan_fits[k] = fit
        return fit

    absorb_air = p["specimen_kind"] is not None and p["class_names"] is None and air_level is not None

    def with_air_classes(names, used):
        """Fit ``names`` to the histogram ``used``; while the fit spends more classes on air than
        the names have, refit with as many more (the tissues keep a class each)."""
        n_air = 1
        fit = fitted(len(names), used)
        bright = _bright_level(centres, used, air_level) if absorb_air else None
        for _ in range(int(p["extra_air_classes"]) if absorb_air else 0):
            level = (fit["means"] - air_level) / max(bright - air_level, 1e-9)
            at_air = max(1, int(np.sum(level < KIND_RULES["foreground_level"])))
            if p["specimen_kind"] == "teeth_on_wax":
                at_air = max(at_air, _below_the_wax(fit["weights"], level))
            if at_air <= n_air:
                break
            n_air = at_air
            fit = fitted(len(names) - 1 + n_air, used)
        return fit, ["background"] * n_air + names[1:]

    if p["class_names"] is not None:
        names = list(p["class_names"])
    elif p["specimen_kind"] is not None:
        names = list(CLASS_SETS[_checked_kind(p["specimen_kind"])])
    elif p["n_classes"] is not None:
        names = _names_for_count(int(p["n_classes"]))
    else:
        lo, hi = p["bic_range"]
        fits = {
            k: fit_histogram_mixture(
                centres, counts, k, partial_volume=p["partial_volume"], max_iter=p["max_iter"], tol=p["tol"]
            )
            for k in range(int(lo), int(hi) + 1)
        }
        diag["bic"] = {int(k): float(f["bic"]) for k, f in fits.items()}
        # the fewest classes within a small relative margin of the best BIC: with millions of
        # voxels, cupping and texture, the raw criterion keeps splitting air and wax
        best = min(f["bic"] for f in fits.values())
        chosen = min(k for k, f in fits.items() if f["bic"] <= best + p["bic_tolerance"] * abs(best))
        diag["bic_chosen"] = int(chosen)
        names = _names_for_count(chosen)
    for name in names:
        if name not in L.CODES and not name.startswith("extra_"):
            raise ValueError(f"params['class_names']: unknown class {name!r}; use dentdb.labels names")
    if "metal" in names:
        raise ValueError("params['class_names']: leave 'metal' out; it is controlled by params['metal']")
    # with fewer than three tissues there is no gap pattern to call an outlier against
    metal = p["metal"] is True or (p["metal"] == "auto" and len(names) >= 3)
    found = _found_metal(fitted(len(names), counts), fitted(len(names) + 1, counts), p, diag) if metal else None
    # only on wax: with bone or gingiva round the teeth, a threshold that took the enamel with a
    # crown's metal encloses the dentine too (a gold-crowned jaw: 4 %)
    if found is not None and p["metal"] == "auto" and p["specimen_kind"] == "teeth_on_wax" and enclosed_share:
        above = centres >= found
        candidate_mean = float(centres[above] @ counts[above] / max(counts[above].sum(), 1.0))
        share = max(float(enclosed_share(level)) for level in (found, 0.5 * (found + candidate_mean)))
        diag["metal_enclosed_share"] = share
        if share >= METAL_MAX_ENCLOSED_SHARE:
            # the "metal" holds a pulp: it is the tooth, brighter than the wax by more than the
            # tissues below it differ (no tooth tissue was left under the threshold)
            found = None
            diag.update(metal_found=False, metal_rejected="encloses darker voxels: a tooth round its pulp")
            for key in ("metal_source", "metal_threshold"):
                diag.pop(key, None)
    used = counts if found is None else np.where(centres < found, counts, 0.0)
    tissue_fit, tissue_names = with_air_classes(names, used)
    for _ in range(3 if found is not None else 0):
        # a top class this small is the metal's blurred edge left under the threshold: cut below it
        if tissue_fit["weights"][-1] >= EDGE_CLASS_SHARE:
            break
        found = float(0.5 * (tissue_fit["means"][-2] + tissue_fit["means"][-1]))
        diag["metal_threshold"] = found
        used = np.where(centres < found, counts, 0.0)
        tissue_fit, tissue_names = with_air_classes(names, used)
    if found is not None and p["specimen_kind"] in DENTAL_KINDS and {"dentine", "enamel"} <= set(names):
        # a gold crown replaces the enamel: with no enamel left the fit splits another tissue and
        # the names above it shift. Enamel stands 1.2-1.7 times as far above air as dentine does;
        # a "pair" outside the ratio range is one tissue split, or dentine over a split wax:
        # fit without enamel, unless the split tissue is the enamel itself (below)
        ratio = _level_ratio(tissue_fit["means"], tissue_names, "enamel", "dentine")
        diag["enamel_dentine_ratio"] = ratio
        low, high = p["enamel_dentine_ratio"]
        if not low <= ratio <= high:
            without_dentine = [n for n in names if n != "dentine"]
            refit = None
            if ratio < low and "cortical_bone" in names:
                # or the two are halves of the enamel, the root dentine as dense as the cortical
                # bone (an amalgam block): then without a dentine class the enamel stands as far
                # above the cortical class, which holds the dentine, as enamel does above dentine.
                # A gold crown whose dentine the fit split would pass too where the dentine stands
                # that far above the cortical bone (in 14 gold-crowned blocks and jaws the ratio
                # was always within range: this branch never ran on them)
                refit = with_air_classes(without_dentine, used)
                diag["enamel_cortical_ratio"] = _level_ratio(refit[0]["means"], refit[1], "enamel", "cortical_bone")
                refit = refit if low <= diag["enamel_cortical_ratio"] <= high else None
            if refit is not None:
                names, (tissue_fit, tissue_names) = without_dentine, refit
                diag["dentine_in_cortical_class"] = True
            else:
                names = [n for n in names if n != "enamel"]
                tissue_fit, tissue_names = with_air_classes(names, used)
                diag["enamel_absent"] = True
    if "cortical_bone" in names and {"dentine", "enamel"} <= set(tissue_names):
        # root dentine can have the cortical bone's gray value; then a class to spare goes to the
        # enamel (or a composite filling just above it) and "dentine" and "enamel" split one
        # tissue (their levels above air closer than enamel and dentine ever are): the cortical
        # class holds the dentine, which the context split names later
        if _level_ratio(tissue_fit["means"], tissue_names, "enamel", "dentine") < p["enamel_dentine_ratio"][0]:
            names = [n for n in names if n != "dentine"]
            tissue_fit, tissue_names = with_air_classes(names, used)
            diag["dentine_in_cortical_class"] = True
    diag["air_classes"] = int(sum(n == "background" for n in tissue_names))
    if found is None:
        return tissue_fit, tissue_names, diag
    return _with_metal_class(tissue_fit, centres, counts, centres < found), tissue_names + ["metal"], diag


def _below_the_wax(weights, level) -> int:
    """Classes of a teeth-on-wax fit below its wax, the heaviest class above air (classes sorted by
    mean, ``level`` their place from air 0 to the brightest tissue 1): between air and wax lies
    only their partial volume, which coarse voxels can make a class of its own. Counted only while
    each is small against the wax (a few teeth on little wax could outweigh it)."""
    weights = np.asarray(weights)
    above_air = np.flatnonzero(np.asarray(level) >= KIND_RULES["foreground_level"])
    if not above_air.size:
        return 0
    wax = int(above_air[np.argmax(weights[above_air])])
    # the classes at air level (cupping can split the air) count with the air anyway
    between = above_air[above_air < wax]
    return wax if np.all(weights[between] < WAX_EDGE_CLASS_SHARE * weights[wax]) else 0


def _level_ratio(means, names: list[str], upper: str, lower: str) -> float:
    """How many times as far above air (the first class) class ``upper`` stands as ``lower``."""
    air = means[0]
    return float((means[names.index(upper)] - air) / max(means[names.index(lower)] - air, 1e-9))


def _found_metal(tissue_fit: dict, extra_fit: dict, p: dict, diag: dict) -> float | None:
    """Gray value above which voxels are metal, or None when the scan has none.

    Metal shows as the top class of a fit with one class more than the tissues or, when it took a
    tissue's class, as the top class of the tissue fit itself (a gold crown or amalgam takes the
    enamel's, and enamel and dentine share one). That class is metal when it is an outlier far
    above every tissue, or when it is small and well separated: a titanium post is no outlier in
    gray value (a third above enamel) but a small class many SDs above the one under it (this test
    only where the teeth are the specimen, :data:`DENTAL_KINDS`). The tissues are then fitted to
    the gray values below the returned level, so neither the metal nor its blurred edge costs them
    a class, and the air/bright scale is measured without it.
    """
    tests = {"metal_gap": [], "metal_outlier": [], "metal_share": [], "metal_separation": []}
    # where teeth are the specimen, enamel is a big class; in a head CT the teeth themselves are a
    # small bright class over the skull and would pass for a post
    dental = p["specimen_kind"] in DENTAL_KINDS
    found = None
    for source, fit in (("extra class", extra_fit), ("tissue fit", tissue_fit)):
        mu, sd, w = _without_edge_classes(fit)
        steps = np.diff(mu)
        gap = float(steps[-1] / max(mu[-2] - mu[0], 1e-9)) if len(steps) > 1 else 0.0
        outlier = float(steps[-1] / max(steps[:-1].max(), 1e-9)) if len(steps) > 1 else 0.0
        share, separation = float(w[-1] / max(w[-2], 1e-12)), float(steps[-1] / sd[-2])
        for key, value in zip(tests, (gap, outlier, share, separation)):
            tests[key].append(value)
        is_outlier = gap > p["metal_gap_ratio"] and outlier > p["metal_outlier_ratio"]
        is_small = dental and share < p["metal_share_ratio"] and separation > p["metal_separation_sd"]
        if found is None and (is_outlier or is_small or (p["metal"] is True and source == "extra class")):
            # 4 SD above the brightest tissue, and at most half-way up to the metal
            found = source, float(min(mu[-2] + 4.0 * sd[-2], 0.5 * (mu[-2] + mu[-1])))
    # per fit tested (extra class, tissue fit)
    diag.update(tests)
    diag["metal_found"] = found is not None
    if found is None:
        return None
    diag["metal_source"], diag["metal_threshold"] = found
    return found[1]


def _without_edge_classes(fit: dict, min_share: float = EDGE_CLASS_SHARE):
    """Means, SDs and weights of a fit without its tiny inner classes: those with fewer than
    ``min_share`` of the voxels sit on the metal's blurred edge and are no tissue."""
    mu, sd, w = fit["means"], np.sqrt(fit["variances"]), fit["weights"]
    keep = w >= min_share
    keep[[0, -1]] = True
    return mu[keep], sd[keep], w[keep]


def _with_metal_class(tissue_fit: dict, centres, counts, below) -> dict:
    """The tissue mixture (fitted below the metal threshold) plus one Gaussian class for the voxels
    above it, as one fit: weights over all voxels, log-likelihood and BIC of the joined model."""
    n_tissue, n_metal = float(counts[below].sum()), float(counts[~below].sum())
    c, x = counts[~below], centres[~below]
    mean = float(c @ x / n_metal)
    variance = max(float(c @ (x - mean) ** 2 / n_metal), float(centres[1] - centres[0]) ** 2)
    share = n_metal / (n_tissue + n_metal)
    ll_metal = float(c @ _log_gauss(x, [mean], [variance], [1.0])[0])
    ll = tissue_fit["log_likelihood"] + ll_metal + n_tissue * np.log1p(-share) + n_metal * np.log(share)
    k = len(tissue_fit["means"]) + 1
    n_free = 3 * k - 1 + (k - 1) * (k - 2) // 2
    return {
        **tissue_fit,
        "means": np.append(tissue_fit["means"], mean),
        "variances": np.append(tissue_fit["variances"], variance),
        "weights": np.append(tissue_fit["weights"] * (1.0 - share), share),
        "log_likelihood": float(ll),
        "bic": -2.0 * ll + n_free * np.log(n_tissue + n_metal),
        "floors": np.append(np.full(k - 1, -np.inf), centres[~below].min()),
    }


# --------------------------------------------------------------------------------------------------
# Potts / HMRF labelling


def _neighbour_offsets(shape_padded, neighbourhood: int):
    """Flat index offsets and 1/distance weights of the 6-, 18- or 26-neighbourhood."""
    if neighbourhood not in (6, 18, 26):
        raise ValueError(f"params['neighbourhood']={neighbourhood}: expected 6, 18 or 26")
    nk, nj, ni = shape_padded
    offs, wts = [], []
    for dk in (-1, 0, 1):
        for dj in (-1, 0, 1):
            for di in (-1, 0, 1):
                order = abs(dk) + abs(dj) + abs(di)
                if order == 0 or (neighbourhood == 6 and order > 1) or (neighbourhood == 18 and order > 2):
                    continue
                offs.append((dk * nj + dj) * ni + di)
                wts.append(1.0 / np.sqrt(order))
    return np.asarray(offs, np.int64), np.asarray(wts, np.float32)


def _parity_colour(flat_index: np.ndarray, shape) -> np.ndarray:
    """Colour 0..7 = parities of (k, j, i); voxels of one colour are never 26-neighbours."""
    k, rem = np.divmod(flat_index, shape[1] * shape[2])
    j, i = np.divmod(rem, shape[2])
    return ((k & 1) * 4 + (j & 1) * 2 + (i & 1)).astype(np.uint8)


def _cost_table(centres, means, variances, weights, floors=None) -> np.ndarray:
    """Data cost ``-log(w_c N(y; mu_c, var_c))`` per class and histogram bin, float32.

    ``floors`` (per class, optional): gray value below which a class cannot hold a voxel (cost
    infinite). The metal class is the voxels above its threshold: its broad Gaussian would
    otherwise take the partial-volume skin of enamel, many of the narrow tissue classes' SDs from
    either side."""
    cost = (-_log_gauss(centres, means, variances, weights)).astype(np.float32)
    if floors is not None:
        cost[np.asarray(centres)[None, :] < np.asarray(floors, float)[:, None]] = np.inf
    return cost


def _weighted_class_counts(
    flat: np.ndarray, voxels: np.ndarray, offs: np.ndarray, wts: np.ndarray, n_classes: int, chunk: int = 1 << 18
) -> np.ndarray:
    """Neighbour-weight sum per class, shape (n_classes, len(voxels)); padding (255) is ignored."""
    out = np.empty((n_classes, voxels.size), np.float32)
    # in chunks: the (voxels x neighbours) int64 index arrays would otherwise outweigh the volume
    for start in range(0, voxels.size, chunk):
        part = voxels[start : start + chunk]
        nb = flat[part[:, None] + offs[None, :]].astype(np.int64)
        nb[nb == 255] = n_classes
        nb += np.arange(part.size, dtype=np.int64)[:, None] * (n_classes + 1)
        counts = np.bincount(
            nb.reshape(-1),
            weights=np.broadcast_to(wts, nb.shape).reshape(-1),
            minlength=part.size * (n_classes + 1),
        )
        out[:, start : start + part.size] = counts.reshape(part.size, n_classes + 1)[:, :n_classes].T
    return out


def _icm(
    label_pad: np.ndarray,
    bin_pad: np.ndarray,
    cost: np.ndarray,
    candidates: np.ndarray,
    colours: np.ndarray,
    offs: np.ndarray,
    wts: np.ndarray,
    beta: float,
    max_sweeps: int,
    stop_fraction: float,
) -> int:
    """Iterated conditional modes on the candidate voxels, in place, one colour class at a time.

    Voxels of one colour (parity of k, j, i) are never neighbours, so each colour update is an
    exact coordinate-descent step of the Potts energy and the sweeps cannot oscillate.
    Stops when fewer than ``stop_fraction`` of the candidates change. Returns the sweeps done.
    """
    flat = label_pad.reshape(-1)
    bins_flat = bin_pad.reshape(-1)
    n_classes = cost.shape[0]
    groups = [candidates[colours == c] for c in range(8)]
    del colours
    # bins (uint16) rather than the (classes x voxels) float32 data costs: looked up each sweep
    group_bins = [bins_flat[g] for g in groups]
    sweeps = 0
    for sweeps in range(1, max_sweeps + 1):
        changed = 0
        for g, b in zip(groups, group_bins):
            if g.size == 0:
                continue
            energy = cost[:, b] - beta * _weighted_class_counts(flat, g, offs, wts, n_classes)
            new = np.argmin(energy, axis=0).astype(np.uint8)
            changed += int(np.count_nonzero(new != flat[g]))
            flat[g] = new
        if changed <= stop_fraction * candidates.size:
            break
    return sweeps


def _interior_mixture(label_pad: np.ndarray, bin_pad: np.ndarray, n_classes: int, centres, floor):
    """Class means, variances and weights from the MRF labels: robust statistics (median, MAD) over
    interior voxels only.

    Boundary voxels are partial-volume mixes and would inflate the variances; inside a region the
    MRF has already absorbed the noisy voxels, so interior statistics are not truncated.
    """
    inner = label_pad[1:-1, 1:-1, 1:-1]
    inner_bins = bin_pad[1:-1, 1:-1, 1:-1]
    interior = ~_face_boundary_mask(inner)
    n_bins = len(centres)
    hist = np.zeros(n_classes * n_bins, np.int64)
    for slab in slabs(inner.shape):  # no int64 copy of the whole volume
        sel = interior[slab]
        hist += np.bincount(inner[slab][sel].astype(np.int64) * n_bins + inner_bins[slab][sel],
                            minlength=n_classes * n_bins)
    hist = hist.reshape(n_classes, n_bins).astype(float)
    # median and MAD: unresolved thin structures (a canal labelled dentine) must not widen a class
    cdf = np.cumsum(hist, axis=1)
    total = np.maximum(cdf[:, -1:], 1e-12)
    median_bin = np.argmax(cdf >= 0.5 * total, axis=1)
    means = centres[median_bin]
    variances = np.empty(n_classes)
    for c in range(n_classes):
        dev = np.abs(centres - means[c])
        order = np.argsort(dev)
        mad = dev[order][np.searchsorted(np.cumsum(hist[c][order]), 0.5 * total[c, 0]).clip(0, n_bins - 1)]
        variances[c] = max((1.4826 * mad) ** 2, floor)
    weights = bincount(inner, n_classes + 1)[:n_classes].astype(float)
    return means, variances, np.maximum(weights, 1.0) / max(weights.sum(), 1.0)


# --------------------------------------------------------------------------------------------------
# Partial volume and topology


def _face_boundary_mask(cls: np.ndarray) -> np.ndarray:
    """Voxels with a face neighbour of another class, as a boolean array (cheaper than 3x3x3 filters)."""
    edge = np.zeros(cls.shape, bool)
    for axis in range(3):
        head = [slice(None)] * 3
        tail = [slice(None)] * 3
        head[axis], tail[axis] = slice(1, None), slice(None, -1)
        diff = cls[tuple(head)] != cls[tuple(tail)]
        edge[tuple(head)] |= diff
        edge[tuple(tail)] |= diff
    return edge


def _boundary_by_mixing(
    cls: np.ndarray,
    y: np.ndarray,
    means: np.ndarray,
    passes: int,
    smoothing: float = 0.0,
    smooth_pairs: np.ndarray | None = None,
) -> int:
    """Re-decide every voxel on a class boundary by its mixing fraction, in place.

    A boundary voxel whose 3x3x3 neighbourhood holds classes ``lo`` (darkest) to ``hi``
    (brightest) is a partial-volume mix of those two: it takes ``hi`` when its intensity is past
    their mid-point, else ``lo``. This puts two-class boundaries at the half-intensity level of the
    blurred edge (not where unequal class variances would put them) and removes the rim of
    intermediate classes on high-contrast edges (a "dentine" skin on enamel-air). A voxel of an
    intermediate class next to a body of that class (a voxel in its 3x3x3 neighbourhood whose own
    3x3x3 neighbourhood is all that class) is no such skin but a tissue meeting two others (dentine where
    the enamel ends at the air, the PDL or the gingiva): it takes the nearest of the three by
    mid-points, so root dentine is not read as a mix of enamel and air. ``cls`` holds
    class indices sorted by mean (index order is intensity order). With ``smoothing`` (> 0), the
    pairs marked in the boolean class-by-class table ``smooth_pairs`` (low contrast to the noise)
    read the image denoised by a Gaussian of that sigma (voxels) instead. Returns the voxels changed.
    """
    if not cls.flags.c_contiguous:
        raise ValueError("_boundary_by_mixing: cls must be C-contiguous (it is changed in place)")
    flat = cls.reshape(-1)
    on_rim = _face_boundary_mask(cls)
    rim = np.flatnonzero(on_rim)
    y_rim = _gray(y.reshape(-1)[rim])
    ys_rim = _gaussian_at(y, on_rim, smoothing) if smoothing else None
    del on_rim
    mid_table = 0.5 * (means[:, None] + means[None, :])
    total = 0
    for _ in range(passes):
        # lowest and highest class of the 3x3x3 neighbourhood (edge-replicated at the border),
        # uint8 filters of the whole array: far less memory than gathering 26 neighbours per voxel
        uniform = ndimage.minimum_filter(cls, size=3, mode="nearest")
        lo = uniform.reshape(-1)[rim]
        hi_all = ndimage.maximum_filter(cls, size=3, mode="nearest")
        hi = hi_all.reshape(-1)[rim]
        # voxels whose neighbourhood is all one class, written over the minimum's bytes
        uniform = np.equal(uniform, hi_all, out=uniform.view(bool))
        del hi_all
        y_read = y_rim if ys_rim is None else np.where(smooth_pairs[lo, hi], ys_rim, y_rim)
        new = np.where(y_read >= mid_table[lo, hi], hi, lo).astype(cls.dtype)
        own = flat[rim]
        between = np.flatnonzero((own > lo) & (own < hi))
        bodied = between[_next_to_own_body(cls, uniform, rim[between], own[between])]
        del uniform
        if bodied.size:
            c, lo_b, hi_b, y_b = own[bodied], lo[bodied], hi[bodied], y_read[bodied]
            new[bodied] = np.where(
                y_b >= mid_table[c, hi_b], hi_b, np.where(y_b < mid_table[lo_b, c], lo_b, c)
            )
        changed = new != flat[rim]
        total += int(changed.sum())
        flat[rim] = new
        if not changed.any():
            break
    return total


def _gaussian_at(y: np.ndarray, mask: np.ndarray, sigma, order=0) -> np.ndarray:
    """``ndimage.gaussian_filter(_gray(y), sigma, order=order)[mask]`` bit for bit, without a float32
    volume: slab by slab, each slab filtered with the planes the kernel reaches around it
    (:func:`dentdb.arrays.slabs_with_halo`). scipy filters along the first axis first, so a slab's
    own planes get the values the whole volume gives them; the later axes stay within a plane."""
    radius = int(4.0 * float(np.broadcast_to(sigma, (y.ndim,))[0]) + 0.5)  # scipy's, at truncate 4
    parts = []
    for slab, reach, own in slabs_with_halo(y.shape, radius):
        inside = mask[slab]
        if inside.any():
            parts.append(ndimage.gaussian_filter(_gray(y[reach]), sigma, order=order, truncate=4.0)[own][inside])
    return np.concatenate(parts) if parts else np.zeros(0, np.float32)


def _next_to_own_body(cls: np.ndarray, uniform: np.ndarray, index: np.ndarray, own: np.ndarray) -> np.ndarray:
    """For voxels ``index`` (flat) of classes ``own``: does their 3x3x3 neighbourhood hold a voxel
    of the same class whose own neighbourhood is all that class (``uniform``)? Read at the 26
    neighbours of those voxels only."""
    at = np.unravel_index(index, cls.shape)
    out = np.zeros(index.size, bool)
    for offset in np.ndindex(3, 3, 3):
        where = [a + d - 1 for a, d in zip(at, offset)]
        inside = np.all([(w >= 0) & (w < n) for w, n in zip(where, cls.shape)], axis=0)
        where = tuple(w[inside] for w in where)
        out[inside] |= uniform[where] & (cls[where] == own[inside])
    return out


def _farther_than(mask: np.ndarray, query: np.ndarray, spacing_kji, distance_mm: float) -> np.ndarray:
    """The ``query`` voxels farther than ``distance_mm`` from every voxel of ``mask``, as a mask.

    Distances between voxel centres, computed as ``scipy.ndimage.distance_transform_edt`` computes
    them, but from a k-d tree of the mask's face-boundary voxels (the nearest mask voxel to a voxel
    outside the mask always is one) queried at the query voxels only: no float64 distances and
    int32 feature indices over the whole volume.
    """
    out = np.zeros(mask.shape, bool)
    surface = mask & ~ndimage.binary_erosion(mask, border_value=1)
    if not surface.any():
        out[query] = True
        return out
    q = np.argwhere(query & ~mask)  # mask voxels themselves are at distance 0
    if q.size == 0:
        return out
    h = np.asarray(spacing_kji, float)
    points = np.argwhere(surface)
    tree = cKDTree(points * h)
    _, nearest = tree.query(q * h, distance_upper_bound=distance_mm * (1 + 1e-9) + 1e-9)
    far = nearest == len(points)
    near = ~far
    # the exact distance the way the distance transform rounds it (the tree's differs in the last
    # bit, which decides voxels at exactly distance_mm: on a grid there are many)
    delta = ((points[nearest[near]] - q[near]) * h) ** 2
    far[near] = np.sqrt((delta[:, 0] + delta[:, 1]) + delta[:, 2]) > distance_mm
    out[tuple(q[far].T)] = True
    return out


def _split_hard_tissue(
    codes: np.ndarray,
    y: np.ndarray,
    spacing_kji=(1.0, 1.0, 1.0),
    gap_mm: float = 1.0,
    gap_weight: float = 4.0,
    cortex_crown_mm: float = 3.0,
    pdl_level: float | None = None,
) -> int:
    """Give dentine and cortical bone by context, in place; returns the voxels that changed.

    Their gray values overlap from scanner to scanner (they can be equal), so intensity order
    alone cannot tell them apart. Every bright (dentine- or cortical-class) voxel is flooded by a
    marker-controlled watershed from the enamel or metal (tooth) and from the bone: the deep trabecular
    bone and the cortex where it faces the outside more than ``cortex_crown_mm`` from enamel. The
    elevation is the inverted, lightly smoothed image plus ``gap_weight`` times the depth of narrow
    dark gaps (black top-hat: grey closing minus image over a box ``gap_mm`` wide). The inverted
    image lets the crown fill its root before the flood from the darker trabecular bone moves
    (a root facing marrow across a faint PDL stays tooth); the gap term stops the crown's flood at
    the PDL where the socket wall is as bright as the root (cortical bone of dentine's gray value),
    which the inverted image alone would let it cross. Tooth-flooded cortical-class voxels darker
    than ``pdl_level`` (half-way from dentine to the marrow) become PDL.
    """
    # the masks are built on the box of the hard tissue and bone only
    in_region = np.zeros(256, bool)  # a lookup table by code
    in_region[[L.DENTINE, L.CORTICAL_BONE, L.ENAMEL, L.METAL, L.TRABECULAR_BONE]] = True
    box = bounding_box(in_region[codes], margin=1)
    if box is None:
        return 0
    sub_codes = codes[box]
    sub_hard = np.isin(sub_codes, (L.DENTINE, L.CORTICAL_BONE))
    # the crown: enamel, or metal on or in a tooth (a gold crown has no enamel left to flood from)
    enamel = np.isin(sub_codes, (L.ENAMEL, L.METAL))
    trabecular = sub_codes == L.TRABECULAR_BONE
    if not (sub_hard.any() and enamel.any() and trabecular.any()):
        return 0
    region = sub_hard | enamel | trabecular
    markers = np.zeros(sub_codes.shape, np.uint8)
    markers[ndimage.binary_erosion(enamel)] = 1
    # thin "trabecular" rims (partial volume in the PDL, around the pulp) are no bone markers
    # nor are pulp chambers labelled trabecular: keep only the big pieces of bone core
    core, n_core = label(ndimage.binary_erosion(trabecular, iterations=2))
    del trabecular
    if n_core:
        sizes = bincount(core, n_core + 1)[1:]
        big = np.zeros(n_core + 1, bool)  # a lookup table: np.isin would sort int64 copies
        big[1:] = sizes >= 0.2 * sizes.max()
        markers[big[core]] = 2
    del core
    # and the cortex where it faces the outside far from any crown: a root never does, and then
    # the bone's own flood reaches the cortex as early as the crown's (one weak spot of the PDL no
    # longer hands the whole cortex to the tooth)
    # the outside's pieces (face neighbours) that reach the box's border: what filling the
    # region's holes leaves out (no int32 map of the pieces)
    exterior = ~ndimage.binary_fill_holes(region)
    exterior = ndimage.binary_opening(exterior, iterations=2)  # not the thin PDL opening at the crest
    facing_out = sub_hard & ndimage.binary_dilation(exterior, iterations=2)
    del exterior, sub_hard  # read again from the codes after the watershed's peak
    markers[_farther_than(enamel, facing_out & (markers == 0), spacing_kji, cortex_crown_mm)] = 2
    del facing_out, enamel
    if not ((markers == 1).any() and (markers == 2).any()):
        return 0
    release_freed_memory()  # what the masks and the k-d tree freed, before the float32 elevation
    width = np.maximum(3, 2 * np.round(0.5 * gap_mm / np.asarray(spacing_kji, float)).astype(int) + 1)
    # the elevation gap_weight * (closing - smooth) - smooth in one float32 array, slab by slab:
    # the smoothing, and the closing's dilation and erosion after it, each reach a few planes
    elevation = np.empty(sub_codes.shape, np.float32)
    below_pdl_bits = []  # kept as bits through the watershed's peak, row by row and slab by slab
    for slab, reach, own in slabs_with_halo(sub_codes.shape, int(4.0 * 0.5 + 0.5) + 2 * (int(width[0]) // 2)):
        smooth = ndimage.gaussian_filter(_gray(y[box][reach]), 0.5, truncate=4.0)
        # the grey closing, its erosion in place (grey_closing holds the dilation and the closing)
        part = min_or_max_filter_in_place(ndimage.grey_dilation(smooth, size=tuple(int(w) for w in width)),
                                          width, minimum=True)[own]
        smooth = smooth[own]
        part -= smooth
        part *= gap_weight
        part -= smooth
        elevation[slab] = part
        below_pdl_bits.append((slab, None if pdl_level is None else np.packbits(smooth < pdl_level, axis=-1)))
    del smooth, part
    # handed over with no other reference: the watershed frees each once it has its own copy
    handed_over = [region, markers, elevation]
    del region, markers, elevation
    flood = watershed(handed_over.pop(), handed_over.pop(), handed_over.pop())
    changed = 0
    for slab, bits in below_pdl_bits:  # no box-sized temporaries
        flood_part, codes_part = flood[slab], sub_codes[slab]
        new = np.where(flood_part == 1, L.DENTINE, np.where(flood_part == 2, L.CORTICAL_BONE, codes_part))
        if bits is not None:
            # the crown's flood also takes the blurred PDL next to the root where the fit spent the
            # cortical class on it (it is brighter than the marrow): there the root surface is where
            # the image crosses half-way to the dark side (dentine-class voxels were decided so)
            below_pdl = np.unpackbits(bits, axis=-1, count=codes_part.shape[-1]).view(bool)
            new[(flood_part == 1) & (codes_part == L.CORTICAL_BONE) & below_pdl] = L.SOFT_TISSUE
        here = np.isin(codes_part, (L.DENTINE, L.CORTICAL_BONE)) & (new != codes_part)
        codes_part[here] = new[here]
        changed += int(here.sum())
    return changed


def _ball(radius: int) -> np.ndarray:
    r = int(radius)
    g = np.mgrid[-r : r + 1, -r : r + 1, -r : r + 1]
    return (g**2).sum(0) <= r * r


def edge_blur_sigma(
    codes: np.ndarray, y: np.ndarray, spacing_kji, derivative_mm: float | None = None, min_voxels: int = 500
) -> float | None:
    """Standard deviation (mm) of the scan's Gaussian edge spread, measured on the image itself.

    Across a planar edge between two tissues of means ``mu_a > mu_b``, the contrast fraction
    ``f = (y - mu_b) / (mu_a - mu_b)`` of the image smoothed by a Gaussian derivative filter of
    scale ``s_d`` is ``Phi(d / s)`` with ``s^2 = sigma^2 + s_d^2``, and its gradient is
    ``phi(d / s) / s``: so every edge voxel gives ``s = phi(Phi^-1(f)) / |grad f|`` whatever its
    distance ``d`` to the edge. The median over the voxels of the highest-contrast two-tissue edge
    (at least ``min_voxels`` with ``0.3 < f < 0.7``) gives ``sigma`` (point-spread function and
    voxel partial volume together). ``codes`` are labels on the grid of ``y``; ``derivative_mm``
    defaults to the largest voxel size. Returns None when no edge qualifies. Computed in float32,
    the filtered image only at the edge voxels and slab by slab (no float volumes).
    """
    spacing_kji = np.asarray(spacing_kji, float)
    s_d = float(spacing_kji.max() if derivative_mm is None else derivative_mm)
    lo = ndimage.minimum_filter(codes, size=3)
    hi = ndimage.maximum_filter(codes, size=3)
    interior = lo == hi
    means = {int(c): float(np.median(_gray(y[interior & (codes == c)]))) for c in np.unique(codes[interior])}
    sig = s_d / spacing_kji
    # edge voxels between two tissues only, as far as the 5x5x5 neighbourhood reaches (its lowest
    # and highest codes are those of the 3x3x3 one)
    edge = (lo != hi) & (ndimage.minimum_filter(codes, size=5) == lo) & (ndimage.maximum_filter(codes, size=5) == hi)
    lo_edge, hi_edge = lo[edge], hi[edge]
    del lo, hi
    # the filtered image and its gradient magnitude only at the edge voxels
    smooth_edge = _gaussian_at(y, edge, sig)
    grad_edge = np.zeros(smooth_edge.size)
    for order, h in zip(((1, 0, 0), (0, 1, 0), (0, 0, 1)), spacing_kji):
        grad_edge += (_gaussian_at(y, edge, sig, order) / h) ** 2
    grad_edge = np.sqrt(grad_edge)
    best = None
    for a, b in sorted({(int(u), int(v)) for u, v in zip(lo_edge, hi_edge)}):
        # metal edges are distorted by streaks and beam hardening
        if a not in means or b not in means or L.METAL in (a, b):
            continue
        mu_a, mu_b = max(means[a], means[b]), min(means[a], means[b])
        contrast = mu_a - mu_b
        if contrast <= 0 or (best is not None and contrast <= best[0]):
            continue
        sel = (lo_edge == a) & (hi_edge == b)
        f = (smooth_edge[sel] - mu_b) / contrast
        ok = (f > 0.3) & (f < 0.7)
        if ok.sum() < min_voxels:
            continue
        density = np.exp(-0.5 * special.ndtri(f[ok]) ** 2) / np.sqrt(2 * np.pi)
        s_tot = np.median(density / (grad_edge[sel][ok] / contrast))
        best = (contrast, float(np.sqrt(max(s_tot**2 - s_d**2, 0.0))))
    return None if best is None else best[1]


def _tooth_crop(codes: np.ndarray, y: np.ndarray, margin: int = 4):
    """Labels and gray values cut to the tooth (enamel, dentine, metal) plus ``margin`` voxels."""
    box = bounding_box(np.isin(codes, (L.DENTINE, L.ENAMEL, L.METAL)), margin)
    if box is None:
        return codes, y
    return codes[box], y[box]


def _tube_edge_level(peak: np.ndarray) -> np.ndarray:
    """Contrast fraction at the wall of a blurred tube whose axis reaches the fraction ``peak``.

    A tube of radius R blurred by a Gaussian of sigma s has ``peak = 1 - exp(-R^2 / 2 s^2)`` on
    its axis and, at its wall, the chance that a 2-D Gaussian centred on the wall falls inside
    the disk (a non-central chi-square). Wide structures (peak -> 1) give 1/2, thin canals less.
    """
    r2 = -2.0 * np.log1p(-np.clip(peak, 1e-4, 1.0 - 1e-6))
    return ncx2.cdf(r2, 2, r2)


def _name_pulp(
    codes: np.ndarray, y: np.ndarray, closing_voxels: int, sigma_mm: float | None, spacing_kji, ridge_voxels: int
) -> tuple[int, dict]:
    """Tissue darker than dentine that is enclosed by the tooth (after sealing the apical foramen
    with a small closing) becomes pulp, in place. Returns the number of pulp voxels and diagnostics.

    Root canals and pulp horns are often thinner than the blur: their centre never gets down to
    the dentine-pulp mid-point, and near the enamel the bright neighbour fills them in. So the
    enclosed pulp is refined by a model of the blurred image: ``y = G * x_bg - C * (G * chi)``
    with ``x_bg`` the scan without pulp (tissue means of the labels, pulp as dentine), ``G`` the
    Gaussian edge spread measured on the scan (:func:`edge_blur_sigma`), ``chi`` the pulp and
    ``C`` the dentine-pulp contrast, measured where the pulp is deep enough not to be blurred.
    The pulp signal ``(G * x_bg - y) / C`` is then cut at the level of the wall of a blurred tube
    (:func:`_tube_edge_level`) whose axis value is the signal's maximum within ``ridge_voxels``:
    1/2 at the walls of the chamber, lower along thin canals.
    """
    tooth_codes = (L.DENTINE, L.ENAMEL, L.METAL)  # a filling is part of the crown
    diag: dict = {}
    box = bounding_box(np.isin(codes, tooth_codes), margin=closing_voxels + 2)
    if box is None:
        return 0, diag
    sub_codes = codes[box]
    sub_tooth = np.isin(sub_codes, tooth_codes)
    # pulp has the gray value of soft tissue; whatever class it fell into, nothing else lies inside
    # (air is not: crown concavities closed by the sealing would let the pulp leak out)
    dark = np.isin(sub_codes, (L.BASE, L.SOFT_TISSUE, L.TRABECULAR_BONE))
    sealed = sub_tooth
    if closing_voxels > 0:
        # pad so the closing does not stick to the crop border
        sealed = ndimage.binary_closing(np.pad(sub_tooth, closing_voxels + 1), structure=_ball(closing_voxels))
        sealed = sealed[(slice(closing_voxels + 1, -closing_voxels - 1),) * 3] | sub_tooth
    inside = ndimage.binary_fill_holes(sealed)
    # a closed pulp needs no sealing (and a narrow one would be closed away by it)
    core = (ndimage.binary_fill_holes(sub_tooth) & ~sub_tooth & dark) | (inside & ~sealed & dark)
    # the sealed foramen itself: dark voxels inside the hull connected to the enclosed core
    if not core.any():
        return 0, diag
    pulp = ndimage.binary_propagation(core, mask=inside & dark)
    del core, inside, sealed
    if sigma_mm is not None and sigma_mm > 0 and pulp.sum() >= 20:
        release_freed_memory()  # what the closing and hole filling freed, before the model's float32 crops
        refined = _refine_pulp(
            pulp,
            sub_codes,
            y[box],
            dark,
            sub_tooth,
            sigma_mm / np.asarray(spacing_kji, float),
            ridge_voxels,
            diag,
        )
        # dark voxels the tooth itself encloses that the model does not call pulp are the blurred
        # skin of its wall (those only the sealing encloses keep their class: PDL, bone)
        sub_codes[pulp & ~refined & ndimage.binary_fill_holes(sub_tooth)] = L.DENTINE
        pulp = refined
    sub_codes[pulp] = L.PULP
    return int(pulp.sum()), diag


def _refine_pulp(pulp, codes, y, dark, tooth, sigma_vox, ridge_voxels, diag, rounds: int = 2):
    """Pulp from the blurred-image model of :func:`_name_pulp` (crop arrays, ``y`` the gray values in
    any type; returns the mask). The deficit, the blurred pulp and the ridge filter are made slab by
    slab where they are read (:func:`dentdb.arrays.slabs_with_halo`): no float32 crop is held."""
    lo = ndimage.minimum_filter(codes, size=3)
    hi = ndimage.maximum_filter(codes, size=3)
    interior = lo == hi
    table = np.zeros(256, np.float32)
    for c in np.unique(codes):
        m = interior & (codes == c)
        table[c] = np.median(_gray(y[m])) if m.any() else np.median(_gray(y[codes == c]))
    dentine = interior & (codes == L.DENTINE)
    if not dentine.any():
        return pulp
    noise = 1.4826 * float(np.median(np.abs(_gray(y[dentine]) - table[L.DENTINE])))
    del lo, hi, interior, dentine
    background = codes.copy()
    background[pulp | dark] = L.DENTINE  # the scan without pulp: tissue means, the pulp as dentine
    blur_reach = int(4.0 * float(np.broadcast_to(sigma_vox, (3,))[0]) + 0.5)  # scipy's radius, truncate 4

    def deficit(start, stop):
        """How much darker the scan is than it would be without pulp (the background's means blurred,
        less the scan) on the planes ``start:stop``, float32."""
        first, last = max(0, start - blur_reach), min(background.shape[0], stop + blur_reach)
        part = ndimage.gaussian_filter(table[background[first:last]], sigma_vox, truncate=4.0)
        part = part[start - first : stop - first]
        part -= _gray(y[start:stop])
        return part

    # not within two voxels of the outside: the partial-volume skin of a root is dark too
    allowed = ~ndimage.binary_dilation(~ndimage.binary_fill_holes(tooth | pulp), iterations=2)
    allowed &= dark | (codes == L.DENTINE)
    seed = pulp  # the pulp found by topology (never changed in place: each round makes a new mask)

    def blurred(mask):
        """(slab, the mask Gaussian-blurred there, float32) slab by slab."""
        for slab, reach, own in slabs_with_halo(mask.shape, blur_reach):
            yield slab, ndimage.gaussian_filter(mask[reach], sigma_vox, output=np.float32, truncate=4.0)[own]

    for _ in range(rounds):
        release_freed_memory()  # the last round's masks and propagation, before this one's
        ratios = [deficit(slab.start, slab.stop)[b >= 0.95] / b[b >= 0.95] for slab, b in blurred(pulp)
                  if (b >= 0.95).any()]
        if sum(r.size for r in ratios) >= 20:
            contrast = float(np.median(np.concatenate(ratios)))
        else:  # no unblurred pulp voxel: least squares over the whole pulp neighbourhood
            near = [(b[b > 0.05], deficit(slab.start, slab.stop)[b > 0.05]) for slab, b in blurred(pulp)]
            b_near, d_near = (np.concatenate(values) for values in zip(*near))
            contrast = float((b_near * d_near).sum() / (b_near**2).sum())
            del near, b_near, d_near
        del ratios
        if not contrast > 0:
            break
        # the pulp signal deficit / contrast, 0 where not allowed: its peak is the peak of the
        # deficit over the contrast (dividing by a positive number keeps the order of floats)
        candidate = np.empty(pulp.shape, bool)
        # the deficit reaches the blur's planes beyond the ridge filter's: slabs sized for both
        for slab, reach, own in slabs_with_halo(pulp.shape, int(ridge_voxels) // 2,
                                                4 * (int(ridge_voxels) // 2 + blur_reach)):
            around = deficit(reach.start, reach.stop)
            peak = min_or_max_filter_in_place(np.where(allowed[reach], around, np.float32(0)), ridge_voxels)
            peak = peak[own] / contrast
            # a ridge must stand clear of the noise to count as a canal; the tube level (float64,
            # costly) only where that holds
            here = allowed[slab] & (peak >= 4.0 * noise / contrast)
            here[here] = around[own][here] / contrast >= _tube_edge_level(peak[here])
            candidate[slab] = here
        del around, peak, here
        grown = ndimage.binary_propagation(seed & candidate, mask=candidate)
        if not grown.any():
            break
        pulp = grown
        diag["pulp_contrast"] = contrast
    diag["pulp_noise_sigma"] = noise
    return pulp


# --------------------------------------------------------------------------------------------------


def _root_class(names: list[str], counts) -> int:
    """Index of the mixture class that holds the roots (its mean is their gray level): the dentine
    class, unless there is none or it holds fewer than :data:`SPURIOUS_ROOT_CLASS_SHARE` of the
    cortical class's voxels (a narrow class of partial-volume voxels between the roots' and the
    enamel's gray values, the roots in the cortical class); then the cortical class."""
    cortical = names.index("cortical_bone")
    if "dentine" not in names:
        return cortical
    dentine = names.index("dentine")
    return cortical if counts[dentine] < SPURIOUS_ROOT_CLASS_SHARE * counts[cortical] else dentine


def labels_from_classes(
    classes: np.ndarray,
    y: np.ndarray,
    means,
    variances,
    names: list[str],
    params: dict | None = None,
    spacing_kji=(1.0, 1.0, 1.0),
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Name mixture classes: ``dentdb.labels`` codes per voxel, with pulp found by topology.

    Parameters
    ----------
    classes : ndarray of int
        Mixture class per voxel, classes sorted by mean.
    y : ndarray
        Gray values (for the pulp canals).
    means, variances : sequence of float
        Class means (sorted) and variances.
    names : list of str
        Class names (``dentdb.labels`` names), darkest first.
    params : dict, optional
        ``pulp_closing_voxels``, ``psf_sigma_mm``, ``pulp_ridge_voxels``
        (defaults from DEFAULT_PARAMS).
    spacing_kji : sequence of 3 floats
        Voxel size (mm) along the array axes; needed with ``psf_sigma_mm="auto"`` or a number.

    Returns
    -------
    codes (uint8, same shape), class_codes (uint8 per class), and diagnostics (``root_class``,
    the class whose mean set the PDL level (:func:`_root_class`), ``pulp_voxels``,
    ``psf_sigma_mm_used``, the pulp contrast and noise).
    """
    p = dict(DEFAULT_PARAMS, **(params or {}))
    class_codes = np.array([L.CODES.get(n, L.SOFT_TISSUE) for n in names], np.uint8)
    codes = class_codes[classes]
    split_by_context = "cortical_bone" in names and ("dentine" in names or "enamel" in names)
    counts = bincount(classes, len(names)) if split_by_context else None
    del classes  # a caller that hands over its only reference has it freed here
    diag = {}
    if split_by_context:
        # context, not gray value, tells root from socket: their means can coincide, and then the
        # fit spends the cortical class on partial-volume voxels (a narrow spurious class) or the
        # cortical class holds both (no dentine class)
        dark = names.index("trabecular_bone") if "trabecular_bone" in names else 0
        root = _root_class(names, counts)
        diag["root_class"] = names[root]
        _split_hard_tissue(codes, y, spacing_kji, pdl_level=0.5 * (means[root] + means[dark]))
        # the PDL: the dark rim between a root and its socket falls in the trabecular class
        codes[ndimage.binary_dilation(codes == L.DENTINE) & (codes == L.TRABECULAR_BONE)] = L.SOFT_TISSUE
    sigma = p["psf_sigma_mm"]
    if sigma == "auto":
        sigma = edge_blur_sigma(*_tooth_crop(codes, y), spacing_kji)
    elif sigma is not None:
        sigma = float(sigma)
    release_freed_memory()  # what the watershed and the edge measurement freed, before the pulp's crops
    n_pulp, pulp_diag = _name_pulp(codes, y, int(p["pulp_closing_voxels"]), sigma, spacing_kji,
                                   int(p["pulp_ridge_voxels"]))
    diag.update(pulp_diag, pulp_voxels=n_pulp, psf_sigma_mm_used=sigma)
    return codes, class_codes, diag


def _bin_index(y: np.ndarray, lo: float, width: float, n_bins: int) -> np.ndarray:
    """Histogram bin (uint16) of every voxel, padded by one voxel of bin 0 on every side (the MRF
    reads neighbours across the border: no padded copy), computed slab by slab (no float copies
    of the volume)."""
    out = np.zeros(tuple(n + 2 for n in y.shape), np.uint16)
    inner = out[1:-1, 1:-1, 1:-1]
    for slab in slabs(y.shape):
        inner[slab] = np.minimum(((_gray(y[slab]) - lo) / width).astype(np.int32), n_bins - 1)
    return out


def _potts_labels(bin_pad: np.ndarray, mixture, centres, width: float, p: dict, diag: dict, floors=None):
    """HMRF-EM: ICM labels under the Potts prior alternated with re-estimation of the mixture.

    ``bin_pad`` is :func:`_bin_index`'s padded map; ``floors`` as in :func:`_cost_table`. Returns
    the labels (uint8, class indices, not padded) and the final (means, variances, weights).
    """
    means, variances, weights = mixture
    n_classes = len(means)
    cost = _cost_table(centres, means, variances, weights, floors)
    beta = float(p["beta"])
    inner = (slice(1, -1),) * 3
    inner_bins = bin_pad[inner]
    label_pad = np.full(bin_pad.shape, 255, np.uint8)
    inner_labels = label_pad[inner]
    offs, wts = _neighbour_offsets(label_pad.shape, int(p["neighbourhood"]))
    # int32 flat indices where they fit: the candidate lists are the MRF's largest arrays
    index_dtype = np.int32 if label_pad.size < np.iinfo(np.int32).max else np.int64
    sweeps_done = []
    max_gain = beta * float(wts.sum())
    for em_round in range(int(p["hmrf_em_iter"]) + 1):
        # a voxel whose best class beats the second by more than any prior gain cannot change
        srt = np.sort(cost, axis=0)
        free_bin = (srt[1] - srt[0]) < max_gain
        free = free_bin[bin_pad]
        free[0], free[-1], free[:, 0], free[:, -1], free[:, :, 0], free[:, :, -1] = (False,) * 6
        candidates = np.flatnonzero(free).astype(index_dtype)
        # fixed voxels take their maximum-likelihood class; candidates start from the last ICM (in
        # the first round from their maximum-likelihood class too)
        ml_class = np.argmin(cost, axis=0).astype(np.uint8)
        inner_free = free[inner]
        for slab in slabs(inner_bins.shape):  # no volume-sized temporary
            np.copyto(inner_labels[slab], ml_class[inner_bins[slab]], where=~inner_free[slab] if em_round else True)
        del free, inner_free
        sweeps_done.append(
            _icm(
                label_pad,
                bin_pad,
                cost,
                candidates,
                _parity_colour(candidates, label_pad.shape),
                offs,
                wts,
                beta,
                int(p["icm_max_sweeps"]),
                float(p["icm_stop_fraction"]),
            )
        )
        if em_round == int(p["hmrf_em_iter"]):
            break
        new_means, new_variances, new_weights = _interior_mixture(label_pad, bin_pad, n_classes, centres, width**2)
        if np.any(np.diff(new_means) <= 0):
            # two classes swapped (a spare class with no interior of its own): keep the fit
            diag["hmrf_em_stopped"] = "class order changed"
            break
        means, variances, weights = new_means, new_variances, new_weights
        cost = _cost_table(centres, means, variances, weights, floors)
    diag["icm_sweeps"] = sweeps_done
    diag["mrf_candidates_last"] = int(candidates.size)
    return np.ascontiguousarray(label_pad[inner]), (means, variances, weights)


def _partial_volume_boundaries(cls: np.ndarray, y: np.ndarray, means, variances, p: dict, diag: dict) -> None:
    """The boundary rule of :func:`_boundary_by_mixing` on the labels, in place, with its diagnostics.

    Boundary voxels are decided on a lightly denoised image where noise rivals the contrast: with
    "auto" only between such classes (dentine / cortical bone), since smoothing moves the mid-level
    of a sharp edge (bone / air) by the blur of the curved profile.
    """
    release_freed_memory()  # the MRF's freed temporaries, before the boundary rule's filters
    sigma = p["partial_volume_smoothing"]
    mu = np.asarray(means, float)
    smooth_pairs = np.ones((len(mu), len(mu)), bool)
    if sigma == "auto":
        noise = float(np.sqrt(np.min(variances)))
        smooth_pairs = np.abs(mu[:, None] - mu[None, :]) <= 8.0 * noise
        sigma = 0.7 if smooth_pairs[~np.eye(len(mu), dtype=bool)].any() else 0.0
    diag["partial_volume_smoothing_used"] = float(sigma)
    diag["partial_volume_smoothed_pairs"] = int(np.triu(smooth_pairs, 1).sum()) if sigma else 0
    diag["partial_volume_changed"] = _boundary_by_mixing(
        cls, y, np.asarray(means, np.float32), int(p["partial_volume_passes"]), float(sigma), smooth_pairs
    )


def _volume_array(volume) -> np.ndarray:
    """The gray values in their own type (an int16 scan is not copied as float32: every step reads
    them through :func:`_gray`)."""
    arr = volume.array if isinstance(volume, Volume) else np.asarray(volume)
    if arr.ndim != 3:
        raise ValueError(f"segment_volume: volume must be 3-D, got shape {arr.shape}")
    if arr.dtype.kind == "f" and not all(np.isfinite(arr[slab]).all() for slab in slabs(arr.shape)):
        raise ValueError("segment_volume: volume contains NaN or infinite values")
    return arr


def _gray(values: np.ndarray) -> np.ndarray:
    """Gray values as float32, the type segmentation computes in (no copy when they are float32):
    applied to a slab or crop of the volume as it is read, which gives the values a float32 copy
    of the whole volume would."""
    return np.asarray(values, np.float32)


def segment_volume(volume: Volume, params: dict | None = None) -> Segmentation:
    """Label every voxel with a tissue class by EM on a Gaussian mixture of intensities.

    Parameters
    ----------
    volume : Volume
        The scan (gray values in any calibration: the mixture is fitted per scan).
    params : dict, optional
        Overrides of :data:`DEFAULT_PARAMS`; unknown keys are an error.

    Returns
    -------
    Segmentation
        Labels in ``dentdb.labels`` codes and the fitted mixture, with all parameters.
    """
    p = stage_params(DEFAULT_PARAMS, params, "segment_volume")
    if p["regularization"] not in ("mrf", "none"):
        raise ValueError(f"params['regularization']={p['regularization']!r}: expected 'mrf' or 'none'")
    y = _volume_array(volume)

    # histogram of the whole scan; bin index per voxel is reused by every later step
    n_bins = int(p["n_bins"])
    lo, hi = (float(_gray(v)) for v in (y.min(), y.max()))  # rounding to float32 keeps the order
    if hi <= lo:
        raise ValueError("segment_volume: the volume is constant, nothing to segment")
    width = (hi - lo) / n_bins
    bin_pad = _bin_index(y, lo, width, n_bins)
    bin_idx = bin_pad[1:-1, 1:-1, 1:-1]
    counts = bincount(bin_idx, n_bins).astype(float)
    centres = lo + (np.arange(n_bins) + 0.5) * width

    if p["specimen_kind"] == "auto":
        inferred = None
        if p["class_names"] is None and p["n_classes"] is None:
            inferred = infer_specimen_kind(volume)
        p["specimen_kind"] = None if inferred is None else inferred.kind
        # how the kind was chosen shapes every label: recorded with the evidence
        p["specimen_kind_inferred"] = None if inferred is None else {"kind": inferred.kind, **inferred.evidence}
    fit, names, diag = _select_mixture(centres, counts, p, _air_level(y), lambda level: _enclosed_share(y, level))
    means, variances, weights = fit["means"], fit["variances"], fit["weights"]
    if p["regularization"] == "mrf":
        cls, (means, variances, weights) = _potts_labels(bin_pad, (means, variances, weights), centres, width, p, diag,
                                                         fit.get("floors"))
    else:
        cost = _cost_table(centres, means, variances, weights, fit.get("floors"))
        cls = np.argmin(cost, axis=0).astype(np.uint8)[bin_idx]
    del bin_pad, bin_idx
    if p["partial_volume"]:
        _partial_volume_boundaries(cls, y, means, variances, p, diag)

    spacing_kji = tuple(volume.spacing[::-1]) if isinstance(volume, Volume) else (1.0, 1.0, 1.0)
    handed_over = [cls]  # freed once named, not held through the naming's peaks
    del cls
    codes, class_codes, pulp_diag = labels_from_classes(handed_over.pop(), y, means, variances, names, p, spacing_kji)
    diag.update(pulp_diag)
    release_freed_memory()  # the next stage would carry what the naming freed as resident memory

    diag["pv_fraction"] = float(fit["pv_fraction"])
    p_out = dict(p)
    p_out.update(
        {"class_names": names, "bic_range": list(p["bic_range"]), "histogram_range": [lo, hi], "diagnostics": diag}
    )
    return Segmentation(
        labels=codes,
        means=np.asarray(means, float),
        variances=np.asarray(variances, float),
        weights=np.asarray(weights, float),
        class_codes=class_codes,
        log_likelihood=float(fit["log_likelihood"]),
        n_iter=int(fit["n_iter"]),
        converged=bool(fit["converged"]),
        params=p_out,
    )


# --------------------------------------------------------------------------------------------------
# Specimen kind from the image


@dataclass
class KindInference:
    """Result of :func:`infer_specimen_kind`.

    Attributes
    ----------
    kind : str
        One of :data:`CLASS_SETS`' kinds.
    evidence : dict
        The measured values the decision read (JSON-able), and ``rule``: the test that decided.
    """

    kind: str
    evidence: dict = field(default_factory=dict)


#: Thresholds of :func:`infer_specimen_kind`, on the scan's own air-to-tooth gray scale
#: (0 = air, 1 = the brightest tissue, i.e. the 97th percentile of the foreground).
KIND_RULES = {
    "inference_voxel_mm": 0.5,  # the decision reads a grid about this coarse (fast, noise averaged)
    "foreground_level": 0.12,  # above air by more than air's noise
    "dense_level": 0.55,  # dentine, enamel, cortical bone, stone
    "mold_dense_share": 0.75,  # a cast: nearly all of the specimen is the one dense material
    "mold_dense_spread": 0.12,  # ... with no enamel/dentine contrast (10th-90th percentile span)
    "head_soft_share": 0.5,  # clinical CT: soft tissue (-250..150 HU) is most of the body
    "head_dense_share": 0.25,  # ... and dense tissue (bone, teeth) a small part
    "head_min_extent_mm": 100.0,  # ... and a head is big: teeth on wax (wax is soft-tissue dense)
    # or a bone block in a calibrated CT span a few centimetres (the middle of the three extents)
    "bone_mid_share": 0.2,  # bone: tissue clearly above the mounting medium around the teeth
    "texture_mm": 0.6,  # Gaussian averaging of the gray values the bone test reads
    "bone_mid_step": 0.06,  # ... at least this far above the low material (10th percentile)
    "bone_enclosed_ratio": 0.3,  # or: non-dense tissue enclosed by a dense shell, per dense voxel
    # ... the shell read at the dense level and at this lower one too: a jaw's cortex can stand
    # little more than half-way from air to enamel (0.53, below the dense level, in two jaws)
    "cortex_level": 0.45,
    "arch_solidity": 0.75,  # projected on its main plane, an arch fills little of its convex hull
}


def _enclosed_per_shell(dense: np.ndarray) -> float:
    """Voxels outside ``dense`` that its (closed) shells enclose, per ``dense`` voxel."""
    shell = ndimage.binary_closing(dense, iterations=1)
    # enclosed within a section along any axis: a field of view that cuts the bone opens its
    # shell to the border in 3-D, not in the sections across the cut
    enclosed = np.zeros(shell.shape, bool)
    for axis in range(3):
        enclosed |= np.stack([ndimage.binary_fill_holes(sec) for sec in np.moveaxis(shell, axis, 0)], axis)
    enclosed &= ~dense
    return float(enclosed.sum()) / max(int(dense.sum()), 1)


def _coarse(volume) -> tuple[np.ndarray, np.ndarray]:
    """Gray values on a grid of about ``inference_voxel_mm`` (block means) and its spacing (k, j, i)."""
    y = _volume_array(volume)
    spacing = np.asarray(volume.spacing[::-1] if isinstance(volume, Volume) else (1.0, 1.0, 1.0), float)
    step = np.maximum(1, np.round(KIND_RULES["inference_voxel_mm"] / spacing)).astype(int)
    shape = np.asarray(y.shape) // step
    if np.all(step == 1) or np.any(shape < 4):
        return _gray(y), spacing
    coarse = np.empty(tuple(shape), np.float32)
    # a slab of whole blocks at a time (each block mean is its own: the same as on the whole cut)
    for rows in slabs((int(shape[0]), int(np.prod(step * [1, shape[1], shape[2]])))):
        cut = _gray(y[rows.start * step[0] : rows.stop * step[0], : shape[1] * step[1], : shape[2] * step[2]])
        blocks = cut.reshape(rows.stop - rows.start, step[0], shape[1], step[1], shape[2], step[2])
        coarse[rows] = blocks.mean(axis=(1, 3, 5))
    return coarse, spacing * step


def _enclosed_share(y: np.ndarray, level: float) -> float:
    """Voxels at or below ``level`` enclosed by those above it (face neighbours: what filling the
    holes of the bright mask adds), as a share of the bright voxels; on the bright voxels' box."""
    bright = np.zeros(y.shape, bool)
    for slab in slabs(y.shape):
        bright[slab] = _gray(y[slab]) > level
    box = bounding_box(bright)
    if box is None:
        return 0.0
    bright = bright[box]
    n_bright = int(np.count_nonzero(bright))
    return (int(np.count_nonzero(ndimage.binary_fill_holes(bright))) - n_bright) / n_bright


def _air_level(y: np.ndarray) -> float:
    """Gray value of air: the median of the field-of-view border."""
    border = np.concatenate([y[[0, -1]].ravel(), y[:, [0, -1]].ravel(), y[:, :, [0, -1]].ravel()])
    return float(np.median(_gray(border)))


def _bright_level(centres: np.ndarray, counts: np.ndarray, air: float) -> float:
    """The brightest tissue's gray value from a histogram: the 97th percentile of what is clearly
    above air (a tenth of the way up to the 99.9th percentile)."""
    cum = np.cumsum(counts)
    top = float(centres[np.searchsorted(cum, 0.999 * cum[-1])])
    rough = np.where(centres > air + 0.1 * (top - air), counts, 0.0)
    if top <= air or not rough.any():
        return top
    cum = np.cumsum(rough)
    return float(centres[np.searchsorted(cum, 0.97 * cum[-1])])


def _air_and_bright(y: np.ndarray) -> tuple[float, float]:
    """Air (median of the field-of-view border) and brightest tissue (97th percentile of what is
    clearly above air, metal left out) gray values of a scan."""
    air = _air_level(y)
    sample = y[::2, ::2, ::2] if y.size > 8_000_000 else y
    n_bins = DEFAULT_PARAMS["n_bins"]
    counts, edges = np.histogram(sample, bins=n_bins)
    centres = 0.5 * (edges[1:] + edges[:-1])
    # a gold crown can be most of what is bright in a one-tooth specimen: the level is read below it
    fits = [fit_histogram_mixture(centres, counts.astype(float), k) for k in (4, 5)]
    metal = _found_metal(fits[0], fits[1], {**DEFAULT_PARAMS, "specimen_kind": None}, {})
    if metal is not None:
        counts = np.where(centres < metal, counts, 0)
    if centres[np.searchsorted(np.cumsum(counts), 0.999 * counts.sum())] <= air:
        raise ValueError("nothing in the scan is brighter than the field-of-view border")
    return air, _bright_level(centres, counts.astype(float), air)


def _hu_calibrated(header: dict) -> bool:
    """Whether the header says the gray values are Hounsfield units (a calibrated CT)."""
    h = {str(k).lower(): v for k, v in (header or {}).items()}
    return str(h.get("rescaletype", "")).upper() == "HU" and str(h.get("modality", "CT")).upper() == "CT"


def _main_plane_solidity(mask: np.ndarray, spacing, pixel_mm: float = 1.0) -> float:
    """Area over convex-hull area of the mask projected on its two main axes (1 = convex)."""
    from skimage.morphology import convex_hull_image

    pts = np.argwhere(mask) * np.asarray(spacing, float)
    if len(pts) < 10:
        return 1.0
    pts = pts - pts.mean(0)
    _, _, vt = np.linalg.svd(pts[:: max(1, len(pts) // 20000)], full_matrices=False)
    uv = pts @ vt[:2].T
    ij = np.floor((uv - uv.min(0)) / pixel_mm).astype(int)
    image = np.zeros(ij.max(0) + 1, bool)
    image[ij[:, 0], ij[:, 1]] = True
    image = ndimage.binary_fill_holes(ndimage.binary_closing(image, iterations=2))
    hull = convex_hull_image(image)
    return float(image.sum()) / max(float(hull.sum()), 1.0)


def _extents_mm(mask: np.ndarray, spacing) -> list[float]:
    """The mask's extents (mm) along the grid axes, smallest first: the 0.5th to 99.5th percentile
    of its voxel positions (a few stray voxels at the border do not stretch them)."""
    extents = []
    for axis in range(3):
        counts = mask.sum(axis=tuple(a for a in range(3) if a != axis))
        cumulative = np.cumsum(counts) / max(int(counts.sum()), 1)
        first, last = np.searchsorted(cumulative, [0.005, 0.995])
        extents.append(round(float((last - first + 1) * spacing[axis]), 1))
    return sorted(extents)


def infer_specimen_kind(volume: Volume) -> KindInference:
    """The specimen kind a scan shows, from its gray values and their layout alone.

    Gray values are read relative to the scan itself (scanners differ by gain and offset): air is
    the median of the field-of-view border, and the scale runs from air (0) to the brightest tissue
    (1, the 97th percentile of the foreground, robust to a small metal outlier). Then, in order:

    * ``head_ct``: HU-calibrated CT (header RescaleType HU) whose foreground is mostly soft
      tissue (-250 to 150 HU), in which dense tissue is a small share, and whose foreground spans
      a head (at least 100 mm along two axes; wax has soft tissue's density);
    * ``mold``: nearly all of the foreground is one dense material with no enamel/dentine contrast
      (a narrow spread of the dense gray values);
    * bone (``bone_block`` or ``jaw``): a substantial share of the non-dense tissue lies clearly
      above the mode of the low material (wax, soft tissue), or dense shells (read at the dense
      level and at the lower ``cortex_level``) enclose non-dense tissue (a cortex around marrow)
      far beyond what pulp chambers give; otherwise
      ``teeth_on_wax``;
    * ``jaw`` against ``bone_block``: the dense tissue projected on its main plane is an arch
      (it fills little of its convex hull); a block is compact.

    Parameters
    ----------
    volume : Volume
        The scan; its ``header`` is read for RescaleType and Modality only.

    Returns
    -------
    KindInference
        The kind and the evidence (the measured values, ``rule`` naming the deciding test,
        ``margin``: the smallest log ratio of a deciding value to its threshold, and the
        thresholds of :data:`KIND_RULES`).
    """
    r = KIND_RULES
    y, spacing = _coarse(volume)
    air, bright = _air_and_bright(y)
    z = (y - air) / max(bright - air, 1e-6)
    fg = z > r["foreground_level"]
    dense = z > r["dense_level"]
    n_fg = max(int(fg.sum()), 1)
    dense_share = float(dense.sum()) / n_fg
    dz = z[dense]
    dense_spread = float(np.subtract(*np.percentile(dz, [90, 10]))) if dz.size else 0.0
    calibrated = _hu_calibrated(volume.header if isinstance(volume, Volume) else {})
    soft = fg & (y >= -250.0) & (y <= 150.0) if calibrated else None
    evidence = {
        "air_level": round(air, 1),
        "bright_level": round(bright, 1),
        "hu_calibrated": calibrated,
        "foreground_share": round(float(fg.mean()), 4),
        "dense_share": round(dense_share, 4),
        "dense_spread": round(dense_spread, 4),
        "inference_spacing_mm": [round(float(s), 3) for s in spacing[::-1]],
        "rules": dict(r),
    }
    if soft is not None:
        evidence["soft_tissue_share"] = round(float(soft.sum()) / n_fg, 4)
        evidence["foreground_extent_mm"] = _extents_mm(fg, spacing)

    def decided(kind, rule, margin):
        # margin: how far (log ratio) the deciding values lie from their thresholds; QC warns
        # when it is small, since a kind decided by a hair may be the wrong one
        evidence["rule"] = rule
        evidence["margin"] = round(float(margin), 4)
        return KindInference(kind, evidence)

    def log_ratio(value, threshold):
        return abs(float(np.log(max(value, 1e-6) / threshold)))

    if (calibrated and evidence["soft_tissue_share"] > r["head_soft_share"]
            and dense_share < r["head_dense_share"]
            and evidence["foreground_extent_mm"][1] > r["head_min_extent_mm"]):
        return decided(
            "head_ct",
            "HU-calibrated CT whose head-sized foreground is mostly soft tissue",
            min(
                log_ratio(evidence["soft_tissue_share"], r["head_soft_share"]),
                log_ratio(dense_share, r["head_dense_share"]),
                log_ratio(evidence["foreground_extent_mm"][1], r["head_min_extent_mm"]),
            ),
        )
    if dense_share > r["mold_dense_share"] and dense_spread < r["mold_dense_spread"]:
        return decided(
            "mold",
            "one dense material without enamel/dentine contrast",
            min(log_ratio(dense_share, r["mold_dense_share"]), log_ratio(dense_spread, r["mold_dense_spread"])),
        )
    # tissue away from edges (partial volume at tooth and air surfaces is neither wax nor bone),
    # gray values averaged over about a millimetre so that noise cannot fake a mid-level tissue
    # (two averaging radii from air: at the edge of the specimen the average mixes in air)
    margin = int(np.ceil(2.0 * r["texture_mm"] / spacing.min()))
    inner = fg & ~dense & ~ndimage.binary_dilation(dense) & ~ndimage.binary_dilation(~fg, iterations=margin)
    z_mean = ndimage.gaussian_filter(z, r["texture_mm"] / spacing)
    # the low material (wax, soft tissue) is the lower end of that tissue; bone stands above it
    low_level = float(np.percentile(z_mean[inner], 10)) if inner.any() else 0.0
    mid = inner & (z_mean > low_level + r["bone_mid_step"])
    mid_share = float(mid.sum()) / max(int((fg & ~dense).sum()), 1)
    enclosed_at = {level: _enclosed_per_shell(z > level) for level in (r["dense_level"], r["cortex_level"])}
    enclosed_ratio = max(enclosed_at.values())
    evidence.update(
        {
            "low_material_level": round(low_level, 4),
            "mid_share": round(mid_share, 4),
            "enclosed_per_dense": round(enclosed_at[r["dense_level"]], 4),
            "enclosed_per_cortex": round(enclosed_at[r["cortex_level"]], 4),
        }
    )
    has_bone = mid_share > r["bone_mid_share"] or enclosed_ratio > r["bone_enclosed_ratio"]
    bone_margins = (log_ratio(mid_share, r["bone_mid_share"]), log_ratio(enclosed_ratio, r["bone_enclosed_ratio"]))
    if not has_bone:
        return decided("teeth_on_wax", "no tissue between the mounting medium and the teeth", min(bone_margins))
    # bone: either test may have decided; the clearer one says how sure it is
    bone_margin = max(
        m
        for m, passed in zip(bone_margins, (mid_share > r["bone_mid_share"], enclosed_ratio > r["bone_enclosed_ratio"]))
        if passed
    )
    solidity = _main_plane_solidity(dense, spacing)
    evidence["main_plane_solidity"] = round(solidity, 4)
    margin = min(bone_margin, log_ratio(solidity, r["arch_solidity"]))
    if solidity < r["arch_solidity"]:
        return decided("jaw", "bone around teeth, arch-shaped", margin)
    return decided("bone_block", "bone around teeth, a compact block", margin)
