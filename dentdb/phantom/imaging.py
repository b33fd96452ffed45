"""CBCT image formation from truth labels: intensities, partial volume, PSF, artifacts, noise.

Gray values are those of an uncalibrated CBCT reconstruction (air about -1000), not HU.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from .. import labels as L

__all__ = ["INTENSITY_RANGES", "draw_intensities", "intensity_table", "subvoxel_offsets", "apply_scanner"]

# Uniform ranges each class intensity is drawn from, per specimen (issue 7).
INTENSITY_RANGES = {
    "background": (-1020.0, -980.0),
    "base": (-140.0, -60.0),
    "soft_tissue": (20.0, 70.0),
    "trabecular_bone": (320.0, 480.0),
    "cortical_bone": (1200.0, 1900.0),
    "pulp": (20.0, 70.0),
    "dentine": (1500.0, 2000.0),
    "enamel": (2600.0, 3200.0),
    "metal": (7000.0, 9000.0),
}


def draw_intensities(rng: np.random.Generator) -> dict[str, float]:
    """Class mean gray values for one specimen; stone lies 150-400 below the specimen's enamel."""
    out = {name: float(rng.uniform(*INTENSITY_RANGES[name])) for name in L.CODES if name in INTENSITY_RANGES}
    out["stone"] = out["enamel"] - float(rng.uniform(150.0, 400.0))
    return out


def intensity_table(intensities: dict[str, float]) -> np.ndarray:
    """Gray value per label code (index = code)."""
    table = np.zeros(max(L.NAMES) + 1, dtype=np.float32)
    for code, name in L.NAMES.items():
        table[code] = intensities[name]
    return table


def subvoxel_offsets(n: int) -> np.ndarray:
    """``n^3`` sample offsets (in voxel units) at the centres of an ``n x n x n`` split of a voxel."""
    c = (np.arange(n) + 0.5) / n - 0.5
    return np.stack(np.meshgrid(c, c, c, indexing="ij"), axis=-1).reshape(-1, 3)


def _smooth_noise(rng, shape, sigma_vox) -> np.ndarray:
    field = ndimage.gaussian_filter(rng.standard_normal(shape, dtype=np.float32), sigma_vox)
    return field / max(float(field.std()), 1e-6)


def apply_scanner(image: np.ndarray, spacing_kji, rng: np.random.Generator, *,
                  psf_fwhm_mm: float, noise_sigma: float, cupping: float, ring: bool,
                  trabecular_fraction: np.ndarray, trabecular_value: float,
                  trabecular_contrast: float = 0.35, noise_corr_mm: float = 0.1,
                  metal_mask: np.ndarray | None = None, streak_amplitude: float = 500.0) -> np.ndarray:
    """Turn a partial-volume class image into a CBCT-like reconstruction (in place, float32).

    Parameters
    ----------
    image : ndarray (nk, nj, ni), float32
        Partial-volume mixture of class intensities.
    spacing_kji : tuple
        Voxel size along the array axes (k, j, i) in mm.
    rng : numpy.random.Generator
    psf_fwhm_mm : float
        Full width at half maximum of the Gaussian point-spread function.
    noise_sigma : float
        Standard deviation of the (slightly correlated) Gaussian noise, gray values.
    cupping : float
        Relative attenuation deficit at the rotation axis (0.05 = 5 % darker centre).
    ring : bool
        Add ring artifacts centred on the rotation axis (the k axis through the grid centre).
    trabecular_fraction : ndarray
        Fraction of each voxel that is trabecular bone (texture is applied there).
    trabecular_value : float
        Mean trabecular gray value; the texture modulates it by ``trabecular_contrast``.
    noise_corr_mm : float
        Gaussian correlation length of the noise.
    metal_mask : ndarray of bool, optional
        Metal voxels; each axial slice through metal gets streaks radiating from it.
    streak_amplitude : float
        Peak gray-value swing of the streaks next to a large metal cross-section.
    """
    spacing = np.asarray(spacing_kji, dtype=float)
    if trabecular_fraction is not None and trabecular_fraction.any():
        texture = _smooth_noise(rng, image.shape, 0.25 / spacing)
        image += trabecular_fraction * (trabecular_contrast * trabecular_value) * texture
    if psf_fwhm_mm > 0:
        ndimage.gaussian_filter(image, psf_fwhm_mm / 2.3548 / spacing, output=image)
    nk, nj, ni = image.shape
    yy = (np.arange(nj) - (nj - 1) / 2) * spacing[1]
    xx = (np.arange(ni) - (ni - 1) / 2) * spacing[2]
    r = np.hypot(yy[:, None], xx[None, :])
    r_max = float(r.max()) or 1.0
    if cupping:
        factor = (1.0 - cupping * (1.0 - (r / r_max) ** 2)).astype(np.float32)
        image += 1000.0
        image *= factor[None]
        image -= 1000.0
    if ring:
        rings = np.zeros_like(r)
        for radius in rng.uniform(0.1, 0.9, 6) * r_max:
            rings += rng.normal(0.0, 40.0) * np.exp(-0.5 * ((r - radius) / 0.15) ** 2)
        image += rings.astype(np.float32)[None]
    if metal_mask is not None and metal_mask.any():
        _metal_streaks(image, metal_mask, spacing, rng, amplitude=streak_amplitude)
    noise = rng.standard_normal(image.shape, dtype=np.float32)
    if noise_corr_mm > 0:
        ndimage.gaussian_filter(noise, noise_corr_mm / spacing, output=noise)
        noise *= 1.0 / max(float(noise.std()), 1e-6)
    image += noise_sigma * noise
    return image


def _metal_streaks(image, metal_mask, spacing, rng, n_streaks: int = 12, amplitude: float = 500.0):
    """Bright/dark streaks radiating from the metal in each axial slice (beam hardening, photon starvation)."""
    nk, nj, ni = image.shape
    angles = rng.uniform(0, np.pi, n_streaks)
    signs = np.where(np.arange(n_streaks) % 2 == 0, 1.0, -1.0) * rng.uniform(0.6, 1.0, n_streaks)
    jj, ii = np.mgrid[0:nj, 0:ni]
    for k in np.nonzero(metal_mask.any(axis=(1, 2)))[0]:
        mj, mi = np.nonzero(metal_mask[k])
        cj, ci = mj.mean(), mi.mean()
        dy, dx = (jj - cj) * spacing[1], (ii - ci) * spacing[2]
        rho = np.hypot(dx, dy)
        theta = np.arctan2(dy, dx)
        streak = np.zeros_like(rho)
        for a, s in zip(angles, signs):
            # distance (radians) to the line through the metal at angle a, both directions
            dtheta = np.angle(np.exp(2j * (theta - a))) / 2
            streak += s * np.exp(-0.5 * (dtheta / 0.02) ** 2)
        weight = amplitude * min(1.0, len(mj) / 50.0) / (1.0 + rho / 5.0)
        image[k] += (streak * weight).astype(np.float32)
