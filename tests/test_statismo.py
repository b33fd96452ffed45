"""statismo interop: read the real mandibles.h5 written by statismo, reproduce its mean, sample from it;
dentdb-exported mesh models use statismo's exact layout and read back with identical numbers."""
from pathlib import Path

import h5py
import numpy as np
import pytest
import trimesh

from shapemodel.pca import PCAShapeModel
from shapemodel.statismo import read_statismo, write_statismo, write_statismo_model

MANDIBLES = Path(__file__).resolve().parents[2] / "shared/data/statismo/mandibles.h5"


@pytest.fixture(scope="module")
def mandibles():
    return read_statismo(MANDIBLES)


def test_reads_the_statismo_mandible_model(mandibles):
    m = mandibles
    assert m.mean.shape == (7516, 3) and m.cells.shape == (15052, 3) and m.basis.shape == (22548, 14)
    assert m.version == (0, 9) and m.noise_variance == 0.0
    assert m.model_info["builder_name"] == "RvtkStatismo" and len(m.model_info["data_uris"]) == 15
    assert m.representer_attrs["name"] == "vtkStandardMeshRepresenter"
    # README facts: the mean equals the representer points, the basis is orthonormal,
    # the stored scores have unit variance
    np.testing.assert_array_equal(m.mean, m.points)
    basis = m.basis.astype(np.float64)
    assert np.abs(basis.T @ basis - np.eye(14)).max() < 1e-5
    assert np.all(np.diff(m.variance) < 0) and m.variance.min() > 0
    np.testing.assert_allclose(m.scores.std(axis=1, ddof=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(m.scores.mean(axis=1), 0.0, atol=1e-5)
    # the zero-coefficient instance is the mean; a mesh with the representer's cells
    np.testing.assert_allclose(m.instance(np.zeros(14)), m.mean, atol=0)
    mesh = trimesh.Trimesh(m.mean, m.cells, process=False)
    assert 4000 < mesh.area < 40000 and 60 < np.ptp(m.mean, axis=0).max() < 150  # an adult mandible, mm


def test_samples_from_the_mandible_model(mandibles):
    m = mandibles
    rng = np.random.default_rng(0)
    alphas = rng.standard_normal((200, m.n_components))
    samples = np.stack([m.sample(alpha) for alpha in alphas])
    # coefficients of a sample are recovered exactly (in float32 precision)
    np.testing.assert_allclose(m.coefficients(samples[0]), alphas[0], atol=1e-3)
    # sample covariance along the basis matches pcaVariance: instance = mean + U (sqrt(var) * alpha)
    projections = (samples - m.mean).reshape(200, -1) @ m.basis.astype(np.float64)
    np.testing.assert_allclose(projections.var(axis=0) / m.variance, 1.0, atol=0.3)
    total = ((samples - m.mean) ** 2).sum(axis=(1, 2)).mean()
    assert total == pytest.approx(m.variance.sum(), rel=0.15)
    # a random sample is a plausible mandible: same connectivity, area within 20 % of the mean's
    area = trimesh.Trimesh(m.sample(rng=1), m.cells, process=False).area
    assert area == pytest.approx(trimesh.Trimesh(m.mean, m.cells, process=False).area, rel=0.2)
    # the training scores give instances whose coefficients are those scores
    first = m.instance(m.scores[:, 0])
    np.testing.assert_allclose(m.coefficients(first), m.scores[:, 0], atol=1e-3)


def test_mandibles_as_a_dentdb_shape_model(tmp_path, mandibles):
    model = mandibles.to_shape_model()
    alpha = np.array([1.0, -2.0, 0.5, 0.0, 3.0])
    np.testing.assert_allclose(model.inverse_transform(alpha), mandibles.instance(alpha), atol=1e-9)
    np.testing.assert_allclose(model.transform(mandibles.instance(alpha))[:5], alpha, atol=1e-3)
    # a dentdb prior file of it exports back to statismo with the same numbers
    faces = mandibles.cells.astype(np.int64)
    back = read_statismo(write_statismo_model(tmp_path / "again.h5", model, faces,
                                              data_uris=mandibles.model_info["data_uris"]))
    for name in ("mean", "basis", "variance", "cells", "scores"):
        np.testing.assert_array_equal(getattr(back, name), getattr(mandibles, name))


def test_rewritten_mandibles_are_identical(tmp_path, mandibles):
    copy = read_statismo(mandibles.save(tmp_path / "copy.h5"))
    for name in ("mean", "basis", "variance", "points", "cells", "scores"):
        np.testing.assert_array_equal(getattr(copy, name), getattr(mandibles, name))
    assert copy.model_info["data_uris"] == mandibles.model_info["data_uris"]
    assert copy.model_info["parameters"] == mandibles.model_info["parameters"]


def _layout(path):
    """Every object: kind, dtype, rank, string type details, attributes (values for representer)."""
    entries = {}
    with h5py.File(path, "r") as f:
        def visit(name, obj):
            if "dataInfo/" in name or "parameters/" in name:
                return  # names depend on the data sets and builder
            attrs = {key: (obj.attrs.get_id(key).get_type().get_size(), bytes(value))
                     for key, value in obj.attrs.items()}
            if isinstance(obj, h5py.Dataset):
                kind = obj.id.get_type()
                string = (kind.get_strpad(), kind.get_cset(), kind.is_variable_str()) if obj.dtype.kind == "S" else None
                entries[name] = ("dataset", obj.dtype.str if string is None else "S", obj.ndim, string, attrs)
            else:
                entries[name] = ("group", attrs)

        f.visititems(visit)
    return entries


def _sphere_population(n_shapes=12, seed=0):
    """Icosphere meshes scaled along x, y, z by random known factors (3 modes)."""
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=10.0)
    rng = np.random.default_rng(seed)
    scales = 1.0 + rng.standard_normal((n_shapes, 3)) * (0.10, 0.05, 0.02)
    return scales[:, None, :] * sphere.vertices[None], sphere.faces


def test_dentdb_export_matches_statismo_layout_and_reads_back(tmp_path):
    points, faces = _sphere_population()
    model = PCAShapeModel().fit(points)
    path = write_statismo_model(tmp_path / "spheres.h5", model, faces)
    assert _layout(path) == _layout(MANDIBLES)
    with h5py.File(path, "r") as f:
        for name in ("modelinfo/build-time", "modelinfo/modelBuilder-0/builderName"):
            text = f[name][()]
            assert f[name].id.get_type().get_size() == len(text) + 1  # NUL-terminated, as statismo
    back = read_statismo(path)
    np.testing.assert_array_equal(back.mean, model.mean_shape_.astype(np.float32))
    np.testing.assert_array_equal(back.points, back.mean)
    np.testing.assert_array_equal(back.basis, model.components_.T.astype(np.float32))
    np.testing.assert_array_equal(back.variance, model.explained_variance_.astype(np.float32))
    np.testing.assert_array_equal(back.scores, model.training_coefficients_.T.astype(np.float32))
    np.testing.assert_array_equal(back.cells, faces)
    # same instances through both: statismo's mean + U sqrt(var) alpha == our inverse_transform
    alpha = np.array([2.0, -1.0, 0.5])
    np.testing.assert_allclose(back.instance(alpha), model.inverse_transform(alpha), atol=1e-4)
    np.testing.assert_allclose(back.coefficients(points[3])[:3], model.transform(points[3])[:3], atol=1e-3)
    # statismo writes variance as eigenvalues of the 1/(n-1) covariance: so do we
    centred = (points - points.mean(axis=0)).reshape(len(points), -1)
    eigenvalues = np.linalg.eigvalsh(centred @ centred.T / (len(points) - 1))[::-1]
    np.testing.assert_allclose(model.explained_variance_, eigenvalues[:model.n_components_], rtol=1e-8)


def test_bad_statismo_input(tmp_path):
    points, faces = _sphere_population()
    model = PCAShapeModel().fit(points)
    with pytest.raises(ValueError, match="cells"):
        write_statismo(tmp_path / "x.h5", model.mean_shape_, model.components_.T, model.explained_variance_,
                       faces + len(points[0]))
    with h5py.File(tmp_path / "empty.h5", "w") as f:
        f["model/mean"] = np.zeros(3)
    with pytest.raises(ValueError, match="empty.h5: not a statismo model"):
        read_statismo(tmp_path / "empty.h5")
    with pytest.raises(ValueError, match="point model"):
        write_statismo_model(tmp_path / "y.h5", PCAShapeModel().fit(np.random.default_rng(0).random((5, 8))), faces)


def test_noise_variance_shrinks_coefficients_the_same_way_everywhere(tmp_path):
    """With noise s^2 the coefficients are the posterior mean var / (var + s^2) * alpha, whether
    computed by the statismo model or by the dentdb model it converts to."""
    points, faces = _sphere_population()
    path = write_statismo_model(tmp_path / "spheres.h5", PCAShapeModel().fit(points), faces)
    exact = read_statismo(path)
    noisy = read_statismo(path)
    noisy.noise_variance = 0.5
    alpha = np.array([1.0, -1.0, 0.5])
    shape = exact.instance(alpha)
    k = len(alpha)
    variance = noisy.variance[:k].astype(np.float64)
    np.testing.assert_allclose(exact.coefficients(shape)[:k], alpha, atol=1e-4)
    np.testing.assert_allclose(noisy.coefficients(shape)[:k], alpha * variance / (variance + 0.5), atol=1e-4)
    np.testing.assert_allclose(noisy.to_shape_model().transform(shape), noisy.coefficients(shape), atol=1e-9)
