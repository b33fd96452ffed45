"""2D-PCA (eq. 46-50) and (2D)^2PCA: direct formula checks, the K = m limit equals PCA, masks,
subspace recovery and metrics side by side with PCA."""
import numpy as np
import pytest
from sklearn.exceptions import NotFittedError

from shapemodel.metrics import crown_population, generalisation, principal_angles, specificity
from shapemodel.pca import PCAShapeModel
from shapemodel.pca2d import TwoDPCAShapeModel, TwoSidedTwoDPCAShapeModel


@pytest.fixture(scope="module")
def population():
    return crown_population(n_shapes=30, shape=(36, 44), n_fields=4, noise_sd=0.01, rng=3)


def test_follows_equations_46_to_50(population):
    heights = population.heights
    model = TwoDPCAShapeModel(k=6).fit(heights, masks=population.masks)
    inside = model.mask_
    mean = np.nanmean(heights, axis=0)
    offsets = np.where(inside, heights - mean, 0.0)
    # eq. 46, G = (1/M) sum_i Uhat_i^T Uhat_i, by an explicit loop
    G = sum(U.T @ U for U in offsets) / len(offsets)
    eigenvalues, eigenvectors = np.linalg.eigh(G)
    B = eigenvectors[:, ::-1][:, :6]
    np.testing.assert_allclose(model.column_eigenvalues_, eigenvalues[::-1], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(model.column_basis_ @ model.column_basis_.T, B @ B.T, atol=1e-9)
    # Y_i = Uhat_i B (n x K); conventional PCA of vec(Y_i) through the covariance (small here)
    Y = np.stack([U @ model.column_basis_ for U in offsets])
    np.testing.assert_allclose(model.features(heights), Y, atol=1e-9)
    covariance = np.cov(Y.reshape(len(Y), -1).T)
    lam, D = np.linalg.eigh(covariance)
    lam, D = lam[::-1], D[:, ::-1]
    L = model.n_components_
    np.testing.assert_allclose(model.explained_variance_, lam[:L], rtol=1e-7)
    feature_modes = model.feature_components_.reshape(L, -1)
    np.testing.assert_allclose(np.abs(np.sum(feature_modes[:4] * D[:, :4].T, axis=1)), 1.0, atol=1e-8)
    # eq. 47-48: Y~ = D e with e = h sqrt(lambda); eq. 49-50: u = Ubar + Y~ B^T
    h = np.array([1.5, -0.7, 0.3])
    Y_tilde = np.tensordot(h * np.sqrt(lam[:3]), model.feature_components_[:3], axes=1)
    expected = np.where(inside, mean + Y_tilde @ model.column_basis_.T, np.nan)
    np.testing.assert_allclose(model.inverse_transform(h), expected, atol=1e-9, equal_nan=True)
    np.testing.assert_allclose(model.height_maps_from_features(Y_tilde), expected, atol=1e-9, equal_nan=True)
    # height-map modes D_l B^T are orthonormal
    np.testing.assert_allclose(model.components_ @ model.components_.T, np.eye(L), atol=1e-9)


def test_all_columns_kept_is_exactly_pca(population):
    heights = population.heights
    n, m = heights.shape[1:]
    pca = PCAShapeModel().fit(heights)
    for model in (TwoDPCAShapeModel(k=m).fit(heights), TwoSidedTwoDPCAShapeModel(k=m, k_rows=n).fit(heights)):
        np.testing.assert_allclose(model.explained_variance_, pca.explained_variance_, rtol=1e-7)
        assert principal_angles(model.components_[:10], pca.components_[:10]).max() < 1e-4
        # every training map is reconstructed exactly (all information retained)
        np.testing.assert_allclose(model.reconstruct(heights), heights, atol=1e-9, equal_nan=True)
        assert model.total_variance_ == pytest.approx(pca.total_variance_, rel=1e-12)


def test_two_sided_projection_formula(population):
    heights = population.heights
    model = TwoSidedTwoDPCAShapeModel(k=5, k_rows=7).fit(heights)
    A, B = model.row_basis_, model.column_basis_
    assert A.shape == (heights.shape[1], 7) and B.shape == (heights.shape[2], 5)
    np.testing.assert_allclose(A.T @ A, np.eye(7), atol=1e-10)
    offsets = np.where(model.mask_, heights - model.mean_shape_, 0.0)
    rows = sum(U @ U.T for U in offsets) / len(offsets)  # (1/M) sum Uhat Uhat^T
    top = np.linalg.eigh(rows)[1][:, ::-1][:, :7]
    np.testing.assert_allclose(A @ A.T, top @ top.T, atol=1e-9)
    C = model.features(heights)
    np.testing.assert_allclose(C, np.einsum("nr,inm,mk->irk", A, offsets, B), atol=1e-9)
    projected = model.mean_shape_ + np.einsum("nr,irk,mk->inm", A, C, B)
    np.testing.assert_allclose(model.height_maps_from_features(C), projected, atol=1e-9, equal_nan=True)
    # with all final modes, reconstruction IS the A A^T Uhat B B^T projection
    np.testing.assert_allclose(model.reconstruct(heights), projected, atol=1e-8, equal_nan=True)


def test_subspace_recovery_and_metrics_side_by_side(population):
    heights, masks = population.heights, population.masks
    results = {}
    for name, model in (("pca", PCAShapeModel()), ("2dpca K=10", TwoDPCAShapeModel(k=10)),
                        ("2d2pca 10x10", TwoSidedTwoDPCAShapeModel(k=10, k_rows=10))):
        model.fit(heights, masks=masks)
        inside = model.mask_.ravel()
        angles = principal_angles(model.components_[:4, inside], population.basis_fields.reshape(4, -1)[:, inside])
        general = generalisation(model, heights, masks, max_modes=5)
        specific = specificity(model, heights, masks, n_samples=150, max_modes=5, rng=1)
        results[name] = (angles, general.value, specific.value)
        print(f"{name}: angles {np.round(angles, 2)} G {np.round(general.value, 4)} S {np.round(specific.value, 4)}")
        assert np.all(np.diff(general.value[:4]) < 0), name
        assert np.all(np.diff(specific.value[:4]) > 0), name
    assert results["pca"][0].max() < 4.0
    # K = 10 of 44 columns keeps the dominant subspace within a few degrees, at some cost in G(4)
    assert results["2dpca K=10"][0][:3].max() < 6.0
    assert results["2dpca K=10"][1][3] < 3 * results["pca"][1][3]
    assert results["2dpca K=10"][1][3] >= results["pca"][1][3] * 0.95


def test_masks_and_bad_input():
    population = crown_population(n_shapes=20, shape=(30, 30), n_fields=3, outline_sd=0.08, rng=4)
    model = TwoDPCAShapeModel(k=8, n_components=3).fit(population.heights, masks=population.masks)
    np.testing.assert_array_equal(model.mask_, population.masks.all(axis=0))
    reconstruction = model.reconstruct(population.heights)
    assert np.isnan(reconstruction[:, ~model.mask_]).all() and np.isfinite(reconstruction[:, model.mask_]).all()
    np.testing.assert_allclose(model.components_ @ model.components_.T, np.eye(3), atol=1e-9)
    with pytest.raises(ValueError, match="X: 2D-PCA needs height maps"):
        TwoDPCAShapeModel().fit(population.heights.reshape(20, -1))
    with pytest.raises(ValueError, match="k_rows"):
        TwoSidedTwoDPCAShapeModel(k_rows=0).fit(population.heights)
    with pytest.raises(NotFittedError, match="not fitted"):
        TwoDPCAShapeModel().transform(population.heights)
