"""PCA shape model: subspace recovery on a population with known generating fields, compactness /
generalisation / specificity, SD-unit coefficients, masks, point sets."""
import numpy as np
import pytest
from sklearn.decomposition import PCA

from shapemodel.metrics import (
    compactness,
    crown_population,
    generalisation,
    principal_angles,
    shape_distances,
    specificity,
)
from shapemodel.pca import PCAShapeModel
from shapemodel.plots import plot_mode_curves, plot_prior_figures
from shapemodel.training import prepare_training_data

NOISE_SD = 0.01  # mm, iid pixel noise of the generated population


@pytest.fixture(scope="module")
def population():
    return crown_population(n_shapes=40, shape=(48, 48), n_fields=4, noise_sd=NOISE_SD, rng=1)


@pytest.fixture(scope="module")
def model(population):
    return PCAShapeModel().fit(population.heights, masks=population.masks)


def test_leading_modes_recover_the_generating_subspace(population, model):
    inside = model.mask_.ravel()
    fields = population.basis_fields.reshape(4, -1)[:, inside]
    angles = principal_angles(model.components_[:4, inside], fields)
    print("principal angles PCA (deg):", np.round(angles, 3))
    assert angles[:3].max() < 1.5 and angles[3] < 4.0
    # beyond the generating fields only noise is left: 4 modes explain all but the noise variance
    noise_fraction = NOISE_SD**2 * inside.sum() / model.total_variance_
    assert model.explained_variance_ratio_[:4].sum() == pytest.approx(1 - noise_fraction, abs=2e-3)
    # the sample covariance of the noise (trace D sigma^2) spreads over the M - 1 data directions;
    # the 4 signal modes take their share of it
    n_free = len(population.heights) - 1
    assert model.explained_variance_[4:].sum() == pytest.approx(
        NOISE_SD**2 * inside.sum() * (n_free - 4) / n_free, rel=0.05)


def test_matches_an_independent_pca(population, model):
    data = population.heights[:, model.mask_]
    reference = PCA(svd_solver="full").fit(data)
    k = model.n_components_
    np.testing.assert_allclose(model.explained_variance_, reference.explained_variance_[:k], rtol=1e-8)
    overlap = np.abs(np.sum(model.components_[:, model.mask_.ravel()] * reference.components_[:k], axis=1))
    np.testing.assert_allclose(overlap[:4], 1.0, atol=1e-8)
    assert k == len(population.heights) - 1  # rank of centred data


def test_coefficients_are_in_standard_deviations(population, model):
    coefficients = model.training_coefficients_
    np.testing.assert_allclose(coefficients.mean(axis=0), 0.0, atol=1e-10)
    np.testing.assert_allclose(coefficients.std(axis=0, ddof=1), 1.0, rtol=1e-8)
    # full model reconstructs the training shapes exactly
    np.testing.assert_allclose(model.inverse_transform(coefficients), population.heights, atol=1e-9)
    # random samples have the model's variances along the modes
    samples = model.sample(4000, rng=3, n_modes=4)
    sample_coefficients = model.transform(samples, n_modes=4)
    np.testing.assert_allclose(sample_coefficients.std(axis=0), 1.0, atol=0.05)
    offsets = samples[:, model.mask_] - model.mean_shape_[model.mask_]
    deviations = offsets @ model.components_[:4, model.mask_.ravel()].T
    np.testing.assert_allclose(deviations.var(axis=0), model.explained_variance_[:4], rtol=0.08)
    limited = model.sample_coefficients(2000, rng=4, n_modes=3, sd_limit=2.0)
    assert np.abs(limited).max() <= 2.0 and limited.std() > 0.7


def test_n_components_by_count_and_variance_fraction(population):
    assert PCAShapeModel(n_components=3).fit(population.heights).n_components_ == 3
    by_fraction = PCAShapeModel(n_components=0.99).fit(population.heights)
    ratio = np.cumsum(by_fraction.explained_variance_ratio_)
    assert ratio[-1] >= 0.99 and (by_fraction.n_components_ == 1 or ratio[-2] < 0.99)
    with pytest.raises(ValueError, match="n_components"):
        PCAShapeModel(n_components=1.5).fit(population.heights)
    with pytest.raises(ValueError, match="masks"):
        PCAShapeModel().fit(population.heights, masks=population.masks[:, :10])


def test_generalisation_falls_and_specificity_follows_theory(population, model):
    """G(k) falls to the noise floor at the true dimension (4); S(k) rises."""
    heights, masks = population.heights[:30], population.masks[:30]
    small = PCAShapeModel().fit(heights, masks=masks)
    general = generalisation(PCAShapeModel(), heights, masks, max_modes=6)
    specific = specificity(small, heights, masks, n_samples=300, max_modes=6, rng=2)
    print("generalisation (mm):", np.round(general.value, 4))
    print("specificity (mm):", np.round(specific.value, 4))
    assert np.all(np.diff(general.value[:4]) < 0)
    # at k = 4 only noise is left: mean |residual| of Gaussian noise is sqrt(2/pi) sigma
    assert general.value[3] == pytest.approx(np.sqrt(2 / np.pi) * NOISE_SD, rel=0.2)
    assert general.value[0] > 10 * general.value[3]
    assert np.all(np.diff(specific.value[:4]) > 0)
    # the 4-mode model estimates the generating distribution: its specificity equals that of noise-free
    # samples drawn with the known fields and the training coefficients' mean and covariance
    coefficients = population.coefficients[:30]
    drawn = np.random.default_rng(5).multivariate_normal(coefficients.mean(0), np.cov(coefficients.T), 300)
    exact = population.mean_field + np.einsum("ij,jnm->inm", drawn, population.basis_fields)
    exact_specificity = np.mean(np.min([shape_distances(exact, h) for h in heights], axis=0))
    assert specific.value[3] == pytest.approx(exact_specificity, rel=0.1)
    curve = compactness(model)
    np.testing.assert_allclose(curve.value[-1], model.total_variance_, rtol=1e-10)


def test_masks_intersection_and_partial_observations():
    population = crown_population(n_shapes=30, shape=(40, 40), n_fields=3, noise_sd=NOISE_SD,
                                  outline_sd=0.08, rng=2)
    masks = population.masks
    model = PCAShapeModel(n_components=3).fit(population.heights, masks=masks)
    np.testing.assert_array_equal(model.mask_, masks.all(axis=0))
    assert np.isnan(model.mean_shape_[~model.mask_]).all() and np.isfinite(model.mean_shape_[model.mask_]).all()
    reconstruction = model.reconstruct(population.heights)
    assert np.isnan(reconstruction[:, ~model.mask_]).all()
    fields = population.basis_fields.reshape(3, -1)[:, model.mask_.ravel()]
    assert principal_angles(model.components_[:, model.mask_.ravel()], fields).max() < 2.0

    # a shape seen only on its left half still gets the coefficients of the whole shape
    full = model.transform(population.heights[0])
    half = population.heights[0].copy()
    half[:, 20:] = np.nan
    np.testing.assert_allclose(model.transform(half), full, atol=0.05)
    visible = np.ones_like(masks[0])
    visible[:20] = False
    np.testing.assert_allclose(model.transform(population.heights[0], masks=visible), full, atol=0.05)

    # union: every pixel valid in any shape is modelled; the iterative PCA fill recovers the generating
    # subspace and predicts the pixels a shape never saw, the one-step mean fill distorts both
    clean = population.mean_field + np.einsum("ij,jnm->inm", population.coefficients, population.basis_fields)
    union_fields = population.basis_fields.reshape(3, -1)[:, masks.any(axis=0).ravel()]
    errors = {}
    for fill in ("pca", "mean", "nearest"):
        union = PCAShapeModel(n_components=3, min_valid_fraction=1 / 30, fill=fill).fit(population.heights,
                                                                                         masks=masks)
        np.testing.assert_array_equal(union.mask_, masks.any(axis=0))
        angles = principal_angles(union.components_[:, union.mask_.ravel()], union_fields)
        errors[fill] = np.mean(np.abs(union.reconstruct(population.heights) - clean)[:, union.mask_])
        print(f"union mask, fill={fill}: angles {np.round(angles, 2)} deg, error vs truth {errors[fill]:.4f} mm")
        if fill == "pca":
            assert angles.max() < 2.0
    assert errors["pca"] < 0.5 * NOISE_SD and errors["mean"] > 5 * errors["pca"]
    filled, _ = prepare_training_data(population.heights, masks, min_valid_fraction=1 / 30, fill="mean")
    np.testing.assert_allclose(filled[:, union.mask_].mean(axis=0),
                               np.nanmean(population.heights[:, union.mask_], axis=0), atol=1e-12)
    with pytest.raises(ValueError, match="fill"):
        prepare_training_data(population.heights, masks, fill="zero")


def test_point_sets_of_a_deforming_sphere():
    rng = np.random.default_rng(0)
    theta, phi = np.meshgrid(np.linspace(0.2, np.pi - 0.2, 12), np.linspace(0, 2 * np.pi, 16, endpoint=False))
    sphere = np.column_stack([np.sin(theta.ravel()) * np.cos(phi.ravel()),
                              np.sin(theta.ravel()) * np.sin(phi.ravel()), np.cos(theta.ravel())])
    scales = 5.0 + rng.standard_normal((25, 3)) * (0.8, 0.4, 0.2)  # anisotropic scaling: 3 modes
    points = scales[:, None, :] * sphere[None] + 0.001 * rng.standard_normal((25, len(sphere), 3))
    model = PCAShapeModel(n_components=0.999).fit(points)
    assert model.n_components_ == 3 and model.feature_shape_ == (len(sphere), 3)
    truth = np.stack([sphere * np.eye(3)[axis] for axis in range(3)])  # d points / d scale_axis
    assert principal_angles(model.components_, truth).max() < 0.5
    assert shape_distances(model.reconstruct(points), points).max() < 0.003  # mean point distance, mm


def test_prior_figures(tmp_path, model, population):
    paths = plot_prior_figures(model, tmp_path, n_modes=2, pixel_size=population.pixel_size)
    curve = generalisation(PCAShapeModel(), population.heights[:8], max_modes=3)
    paths.append(plot_mode_curves({"PCA": curve}, tmp_path / "generalisation.png", title="G(k)"))
    for path in paths:
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 5000


def test_phantom_molar_crowns_are_explained_by_their_four_crown_parameters():
    """Occlusal height maps of dentdb.phantom molars: only crown width, depth, height and cusp height
    shape them, so 4 modes carry >99% of the variance, 5 predict the parameters and 4 explain unseen
    crowns."""
    from dentdb.phantom import sample_tooth_params, tooth_mesh
    from shapemodel.monge import height_map
    from shapemodel.pca2d import TwoDPCAShapeModel

    rng = np.random.default_rng(0)
    names = ("crown_width", "crown_depth", "crown_height", "cusp_height")
    maps, truth = [], []
    for _ in range(20):
        params = sample_tooth_params("mandibular_molar", rng)
        mesh = tooth_mesh("mandibular_molar", params, voxel_mm=0.3)
        maps.append(height_map(mesh, axis=(0, 0, 1), shape=(40, 40), pixel_size=0.33, origin=(-6.6, -6.6),
                               min_height=0.0).heights)  # the crown, above the cervical line
        truth.append([params[name] for name in names])
    heights, truth = np.array(maps), np.array(truth)
    train, test = slice(0, 16), slice(16, 20)
    for model in (PCAShapeModel(), TwoDPCAShapeModel(k=10)):
        model.fit(heights[train], masks=np.isfinite(heights[train]))
        # The cusps are spheres whose reach grows with their height: the crown is a slightly
        # curved 4-parameter family, so a fifth, small mode finishes what the first four carry.
        assert model.explained_variance_ratio_[:4].sum() > 0.99, model.model_type
        design = np.column_stack([model.training_coefficients_[:, :5], np.ones(16)])
        fitted = design @ np.linalg.lstsq(design, truth[train], rcond=None)[0]
        r_squared = 1 - ((truth[train] - fitted) ** 2).sum(0) / ((truth[train] - truth[train].mean(0)) ** 2).sum(0)
        unseen = heights[test]
        error = np.nanmean(np.abs(model.reconstruct(unseen, n_modes=4) - unseen)[:, model.mask_])
        mean_only = np.nanmean(np.abs(model.mean_shape_ - unseen)[:, model.mask_])
        print(f"phantom {model.model_type}: R^2 {np.round(r_squared, 3)}, held-out error 4 modes {error:.4f} mm, "
              f"mean only {mean_only:.4f} mm")
        assert r_squared.min() > 0.95, model.model_type
        assert error < 0.05 and error < 0.1 * mean_only, model.model_type


def test_truncated_sampling_rejects_a_limit_that_cannot_be_met(population):
    model = PCAShapeModel(n_components=3).fit(population.heights, masks=population.masks)
    samples = model.sample_coefficients(200, rng=0, sd_limit=1.5)
    assert np.abs(samples).max() <= 1.5 and np.abs(samples).max() > 1.0
    for bad in (0.0, -1.0):
        with pytest.raises(ValueError, match="sd_limit"):
            model.sample_coefficients(3, rng=0, sd_limit=bad)
