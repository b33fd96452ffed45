"""Reflectance of a surface lit by a point source at the camera's optical centre.

With the light at the optical centre (an intra-oral camera's LED ring) the incidence and viewing
directions coincide, so a surface point's brightness depends on one angle theta (between its normal
and the ray to the camera) and its distance r to the camera:

- Lambert: ``albedo cos(theta) / r^2``;
- Oren-Nayar with roughness sigma (rad), retro-reflection form of the source's eq. 11-12 (alpha =
  beta = theta, equal azimuths): ``albedo (A cos(theta) + B sin^2(theta)) / r^2`` with
  ``A = 1 - 0.5 sigma^2 / (sigma^2 + 0.33)``, ``B = 0.45 sigma^2 / (sigma^2 + 0.09)``;
- Oren-Nayar-Wolff: the Oren-Nayar diffuse term attenuated twice by Fresnel transmission at the
  boundary between the medium (saliva, n ~ 1.33) and the surface (enamel, n ~ 1.62), once on the
  way in and once on the way out: ``albedo (A (1 - F(theta))^2 cos(theta) + B sin^2(theta)) / r^2``.

The constant 1/pi and the source power are folded into the albedo. ``shading(cos_theta)`` is the
bracket (albedo 1, r = 1); ``radiance(cos_theta, r)`` the full expression.
"""
from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

SALIVA_INDEX = 1.33
ENAMEL_INDEX = 1.62


def fresnel_reflectance(cos_incidence, n_outside=SALIVA_INDEX, n_inside=ENAMEL_INDEX) -> np.ndarray:
    """Unpolarised Fresnel reflectance (mean of s and p) for light going from ``n_outside`` into ``n_inside``.

    At normal incidence it is ``((n_inside - n_outside) / (n_inside + n_outside))^2``; it rises to 1
    at grazing incidence (and beyond the critical angle when ``n_inside < n_outside``).
    """
    cos_i = np.clip(np.asarray(cos_incidence, dtype=np.float64), 0.0, 1.0)
    ratio = n_outside / n_inside
    sin_t2 = ratio**2 * (1.0 - cos_i**2)
    total = sin_t2 >= 1.0
    cos_t = np.sqrt(np.clip(1.0 - sin_t2, 0.0, 1.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        r_s = (n_outside * cos_i - n_inside * cos_t) / (n_outside * cos_i + n_inside * cos_t)
        r_p = (n_outside * cos_t - n_inside * cos_i) / (n_outside * cos_t + n_inside * cos_i)
    reflectance = 0.5 * (r_s**2 + r_p**2)
    return np.where(total | ~np.isfinite(reflectance), 1.0, reflectance)


def oren_nayar_coefficients(sigma) -> tuple[float, float]:
    """Oren-Nayar A and B for roughness ``sigma`` (standard deviation of facet slopes, rad)."""
    s2 = float(sigma) ** 2
    return 1.0 - 0.5 * s2 / (s2 + 0.33), 0.45 * s2 / (s2 + 0.09)


@dataclass(frozen=True)
class Reflectance(abc.ABC):
    """Base: a reflectance model with an albedo (a scalar, or an image of the rendered image's shape)."""

    albedo: float | np.ndarray = 1.0
    name = "reflectance"

    @abc.abstractmethod
    def shading(self, cos_theta) -> np.ndarray:
        """Radiance per unit albedo and irradiance at incidence cosine ``cos_theta`` (in [0, 1])."""

    def radiance(self, cos_theta, distance) -> np.ndarray:
        """``albedo * shading(cos_theta) / distance^2``; zero facing away (cos <= 0)."""
        cos_theta = np.asarray(cos_theta, dtype=np.float64)
        value = self.albedo * self.shading(np.clip(cos_theta, 0.0, 1.0)) / np.asarray(distance, dtype=np.float64) ** 2
        return np.where(cos_theta > 0, value, 0.0)

    def params(self) -> dict:
        albedo = self.albedo
        return {"model": self.name, "albedo": float(albedo) if np.ndim(albedo) == 0 else "image"}


@dataclass(frozen=True)
class Lambert(Reflectance):
    name = "lambert"

    def shading(self, cos_theta):
        return np.asarray(cos_theta, dtype=np.float64)


@dataclass(frozen=True)
class OrenNayar(Reflectance):
    """Oren-Nayar, retro-reflection (light at the camera); ``sigma`` in radians."""

    sigma: float = 0.3
    name = "oren_nayar"

    def shading(self, cos_theta):
        cos_theta = np.asarray(cos_theta, dtype=np.float64)
        a, b = oren_nayar_coefficients(self.sigma)
        return a * cos_theta + b * (1.0 - cos_theta**2)

    def params(self):
        return {**super().params(), "sigma_rad": float(self.sigma)}


@dataclass(frozen=True)
class OrenNayarWolff(Reflectance):
    """Oren-Nayar with Wolff's Fresnel attenuation for a wet surface (indices as parameters)."""

    sigma: float = 0.3
    n_outside: float = SALIVA_INDEX
    n_inside: float = ENAMEL_INDEX
    name = "oren_nayar_wolff"

    def shading(self, cos_theta):
        cos_theta = np.asarray(cos_theta, dtype=np.float64)
        a, b = oren_nayar_coefficients(self.sigma)
        transmitted = 1.0 - fresnel_reflectance(cos_theta, self.n_outside, self.n_inside)
        return a * transmitted**2 * cos_theta + b * (1.0 - cos_theta**2)

    def params(self):
        return {**super().params(), "sigma_rad": float(self.sigma), "n_outside": float(self.n_outside),
                "n_inside": float(self.n_inside)}


REFLECTANCE_MODELS = {model.name: model for model in (Lambert, OrenNayar, OrenNayarWolff)}


def make_reflectance(name: str, **params) -> Reflectance:
    """A reflectance model by name (``lambert``, ``oren_nayar``, ``oren_nayar_wolff``) and its parameters."""
    if name not in REFLECTANCE_MODELS:
        raise ValueError(f"reflectance: {name!r} is not one of {', '.join(REFLECTANCE_MODELS)}")
    model = REFLECTANCE_MODELS[name]
    unknown = sorted(set(params) - set(model.__dataclass_fields__))
    if unknown:
        raise ValueError(f"reflectance: {name} has no parameter {unknown[0]} "
                         f"(it has {', '.join(model.__dataclass_fields__)})")
    return model(**params)
