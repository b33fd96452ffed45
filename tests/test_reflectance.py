"""Reflectance models against closed forms (light at the optical centre)."""
import numpy as np
import pytest
import trimesh

from shapemodel.camera import Camera, Pose
from shapemodel.reflectance import (
    Lambert,
    OrenNayar,
    OrenNayarWolff,
    fresnel_reflectance,
    make_reflectance,
    oren_nayar_coefficients,
)
from shapemodel.render import render

COS = np.linspace(0.05, 1.0, 40)


def test_lambert_sphere_is_albedo_cos_over_r_squared_everywhere():
    camera = Camera(fx=400, fy=400, cx=79.5, cy=59.5, width=160, height=120)
    centre, radius = np.array([1.0, -0.5, 30.0]), 5.0
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    result = render(sphere, camera, Pose(np.eye(3), centre), Lambert(albedo=2.0))
    rays = camera.rays()
    # the exact ray-sphere intersection and normal, independent of the renderer's geometry
    b = rays @ centre
    distance = b - np.sqrt(np.clip(b**2 - (centre @ centre - radius**2), 0, None))
    normals = (distance[..., None] * rays - centre) / radius
    cos_theta = -np.einsum("ijk,ijk->ij", normals, rays)
    seen = result.mask & (cos_theta > 0.2)
    assert seen.sum() > 5000
    expected = 2.0 * cos_theta / distance**2
    assert np.max(np.abs(result.image[seen] / expected[seen] - 1)) < 0.01


def test_oren_nayar_with_zero_roughness_is_lambert():
    assert np.array_equal(OrenNayar(sigma=0.0, albedo=3.0).radiance(COS, 7.0), Lambert(albedo=3.0).radiance(COS, 7.0))


def test_oren_nayar_retro_reflection_closed_form():
    a, b = oren_nayar_coefficients(0.4)
    assert a == pytest.approx(1 - 0.5 * 0.16 / 0.49) and b == pytest.approx(0.45 * 0.16 / 0.25)
    model = OrenNayar(sigma=0.4)
    np.testing.assert_allclose(model.shading(COS), a * COS + b * (1 - COS**2))
    # rougher surfaces are brighter towards grazing angles than Lambert predicts
    assert model.shading(0.2) / model.shading(1.0) > 0.2


def test_fresnel_at_normal_incidence_and_limits():
    n1, n2 = 1.33, 1.62
    assert fresnel_reflectance(1.0, n1, n2) == pytest.approx(((n2 - n1) / (n2 + n1)) ** 2, rel=1e-12)
    assert fresnel_reflectance(0.0, n1, n2) == pytest.approx(1.0)
    # at Brewster's angle the p wave is not reflected: F = r_s^2 / 2
    brewster = np.arctan(n2 / n1)
    cos_t = np.cos(np.arcsin(n1 / n2 * np.sin(brewster)))
    r_s = (n1 * np.cos(brewster) - n2 * cos_t) / (n1 * np.cos(brewster) + n2 * cos_t)
    assert fresnel_reflectance(np.cos(brewster), n1, n2) == pytest.approx(0.5 * r_s**2, rel=1e-9)
    # out of the denser medium: total internal reflection beyond the critical angle
    assert fresnel_reflectance(np.cos(np.arcsin(n1 / n2) + 0.01), n2, n1) == 1.0


def test_oren_nayar_wolff_is_oren_nayar_attenuated_by_two_fresnel_transmissions():
    a, b = oren_nayar_coefficients(0.3)
    onw = OrenNayarWolff(sigma=0.3, n_outside=1.33, n_inside=1.62)
    f0 = ((1.62 - 1.33) / (1.62 + 1.33)) ** 2
    assert onw.shading(1.0) == pytest.approx(a * (1 - f0) ** 2)
    transmitted = 1 - fresnel_reflectance(COS, 1.33, 1.62)
    np.testing.assert_allclose(onw.shading(COS), a * transmitted**2 * COS + b * (1 - COS**2))
    # equal indices: no boundary, Oren-Nayar itself
    np.testing.assert_allclose(OrenNayarWolff(sigma=0.3, n_outside=1.5, n_inside=1.5).shading(COS),
                               OrenNayar(sigma=0.3).shading(COS))


def test_facing_away_is_black_and_unknown_parameters_are_refused():
    assert Lambert().radiance(-0.3, 1.0) == 0.0
    with pytest.raises(ValueError, match="lambert has no parameter sigma"):
        make_reflectance("lambert", sigma=0.3)
    with pytest.raises(ValueError, match="not one of"):
        make_reflectance("phong")
