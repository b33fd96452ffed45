"""Prior HDF5 files: round trip through the numpy+h5py loader, schema, NPZ export, HeightMap grid,
and the `prior` command group on a real store."""
import inspect
import json
import subprocess
import sys

import h5py
import jsonschema
import numpy as np
import pytest
from click.testing import CliRunner

from dentdb.schemas import load as load_schema
from dentdb.store import RecordContent
from dentdb.store import open as open_database
from shapemodel import io as prior_io
from shapemodel.io import describe_prior, export_npz, load_prior, write_prior
from shapemodel.metrics import crown_population
from shapemodel.monge import HeightMap, viewing_frame
from shapemodel.pca import PCAShapeModel
from shapemodel.pca2d import TwoDPCAShapeModel, TwoSidedTwoDPCAShapeModel
from shapemodel.prior_cli import prior
from shapemodel.statismo import read_statismo


@pytest.fixture(scope="module")
def population():
    return crown_population(n_shapes=16, shape=(24, 28), n_fields=3, outline_sd=0.05, rng=7)


def _grid():
    frame = viewing_frame((0.0, 0.0, 1.0))
    return HeightMap(heights=np.zeros((24, 28)), mask=np.ones((24, 28), bool), pixel_size=0.15,
                     origin=np.array([-2.0, -1.8]), axis=frame[:, 2], frame=frame)


@pytest.mark.parametrize("model", [PCAShapeModel(n_components=5), TwoDPCAShapeModel(k=6),
                                   TwoSidedTwoDPCAShapeModel(k=6, k_rows=5, n_components=0.99)],
                         ids=lambda m: m.model_type)
def test_round_trip_through_the_plain_loader(tmp_path, population, model):
    model.fit(population.heights, masks=population.masks)
    ids = [f"rec{i:02d}" for i in range(16)]
    path = model.save(tmp_path / "prior.h5", grid=_grid(), record_ids=ids, group_query='jaw == "lower"',
                      source="heightmaps:test", params={"note": "unit test"})
    jsonschema.validate(describe_prior(path), load_schema("prior"))
    prior = load_prior(path)
    assert prior["model_type"] == model.model_type and prior["data_kind"] == "heightmap"
    assert prior["record_ids"].tolist() == ids and prior["group_query"] == 'jaw == "lower"'
    assert prior["params"]["note"] == "unit test" and prior["params"]["n_training"] == 16
    assert prior["grid/pixel_size"] == 0.15 and prior["grid/frame"].shape == (3, 3)
    np.testing.assert_array_equal(prior["mask"], model.mask_)
    np.testing.assert_array_equal(prior["variances"], model.explained_variance_)
    np.testing.assert_array_equal(prior["modes"].reshape(model.n_components_, -1), model.components_)
    # the documented formula gives the model's shapes
    w = np.array([1.0, -2.0, 0.5])
    formula = prior["mean"] + np.tensordot(w * np.sqrt(prior["variances"][:3]), prior["modes"][:3], axes=1)
    np.testing.assert_array_equal(np.isnan(formula), ~model.mask_)
    np.testing.assert_allclose(formula, model.inverse_transform(w), atol=1e-12, equal_nan=True)
    # the loaded model behaves identically
    loaded = type(model).load(path)
    np.testing.assert_array_equal(loaded.transform(population.heights), model.transform(population.heights))
    np.testing.assert_array_equal(loaded.training_coefficients_, model.training_coefficients_)
    if model.model_type != "pca":
        np.testing.assert_array_equal(loaded.features(population.heights), model.features(population.heights))
    with pytest.raises(TypeError, match="not a"):
        (PCAShapeModel if model.model_type != "pca" else TwoDPCAShapeModel).load(path)


@pytest.mark.parametrize("model", [TwoDPCAShapeModel(k=6), TwoSidedTwoDPCAShapeModel(k=6, k_rows=5)],
                         ids=lambda m: m.model_type)
def test_2d_pca_prior_loads_in_a_fresh_process(tmp_path, population, model):
    """A process that never imported shapemodel.pca2d (``dentdb ssfs reconstruct --method aaa`` on a
    ``dentdb prior build --method 2dpca`` file) loads the 2D-PCA model, not only PCA ones."""
    path = model.fit(population.heights, masks=population.masks).save(tmp_path / "p.h5", grid=_grid())
    code = ("import sys; from shapemodel.pca import LinearShapeModel; "
            "print(LinearShapeModel.load(sys.argv[1]).model_type)")
    done = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == model.model_type


def test_loader_runs_with_numpy_and_h5py_only(tmp_path, population):
    """The loader's source, executed with nothing but numpy, h5py and json, reads the same dict."""
    path = PCAShapeModel().fit(population.heights, masks=population.masks).save(tmp_path / "p.h5", grid=_grid())
    namespace = {"np": np, "h5py": h5py, "json": json}
    exec(inspect.getsource(prior_io.load_prior), namespace)  # noqa: S102 - our own code, by design
    copied, original = namespace["load_prior"](path), load_prior(path)
    assert copied.keys() == original.keys()
    for key, value in original.items():
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(copied[key], value)
        else:
            assert copied[key] == value
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["x"] = 1
    with pytest.raises(ValueError, match="other.h5: not a dentdb prior"):
        load_prior(tmp_path / "other.h5")


def test_npz_export(tmp_path, population):
    model = TwoDPCAShapeModel(k=5).fit(population.heights, masks=population.masks)
    path = model.save(tmp_path / "p.h5", grid=_grid())
    npz = np.load(export_npz(path, tmp_path / "p.npz"))
    prior = load_prior(path)
    np.testing.assert_array_equal(npz["modes"], prior["modes"])
    np.testing.assert_array_equal(npz["model.column_basis"], prior["model/column_basis"])
    np.testing.assert_array_equal(npz["grid.origin"], prior["grid/origin"])
    assert str(npz["model_type"]) == "2dpca" and json.loads(str(npz["params"]))["k"] == 5


def test_bad_prior_input(tmp_path, population):
    model = PCAShapeModel().fit(population.heights, masks=population.masks)
    with pytest.raises(ValueError, match="record_ids: 2 ids for 16"):
        write_prior(tmp_path / "p.h5", model, record_ids=["a", "b"])
    with pytest.raises(ValueError, match="pixel_size"):
        write_prior(tmp_path / "p.h5", model, grid={"pixel_size": [0.1, 0.2]})
    assert not list(tmp_path.iterdir())  # nothing half-written


def _record(record_id, jaw):
    return RecordContent(record_id=record_id, meta={"subject": record_id[::-1], "jaw": jaw,
                                                    "tooth_types": ["mandibular_molar"]},
                         provenance={"dentdb_version": "0.1.0", "input_hash": "ab" * 32, "parameters": {},
                                     "time": "2026-01-01T00:00:00+00:00", "series_uid_hash": record_id,
                                     "deidentification": {"profile": "PS3.15 Basic"}, "source": {"Modality": "CT"}},
                         spacing=(0.2, 0.2, 0.2), origin=(0, 0, 0),
                         direction=np.eye(3), shape=(4, 4, 4))


def test_prior_commands_on_a_store(tmp_path):
    db = open_database(tmp_path / "db")
    population = crown_population(n_shapes=10, shape=(20, 24), n_fields=3, rng=8)
    ids = [f"{i:016x}" for i in range(10)]
    for i, record_id in enumerate(ids):
        db.write_record(_record(record_id, "lower" if i < 7 else "upper"))
    db.refresh_catalog()
    db.put_result("heightmaps", "molars", {"heights": population.heights, "masks": population.masks,
                                           "record_ids": np.array(ids), "pixel_size": np.array(0.15),
                                           "origin": np.zeros(2), "axis": np.array([0.0, 0.0, 1.0])},
                  {"params": {"shape": [20, 24]}})
    sphere_points = np.random.default_rng(0).normal(size=(10, 12, 3)) * 0.05 + np.arange(36).reshape(12, 3)
    db.put_result("correspondence", "molars", {"points": sphere_points, "faces": np.array([[0, 1, 2], [2, 3, 4]]),
                                               "record_ids": np.array(ids)}, {})
    runner = CliRunner()
    out = tmp_path / "lower.h5"
    result = runner.invoke(prior, ["build", "--db", str(tmp_path / "db"), "--group", 'jaw == "lower"',
                                   "--method", "2dpca", "--k", "8", "--source", "heightmaps:molars",
                                   "--out", str(out), "--figures", str(tmp_path / "fig")])
    assert result.exit_code == 0, result.output
    built = load_prior(out)
    assert built["n_training"] == 7 and built["record_ids"].tolist() == ids[:7]
    assert built["grid/pixel_size"] == 0.15 and built["source"] == "heightmaps:molars"
    expected = TwoDPCAShapeModel(k=8).fit(population.heights[:7], masks=population.masks[:7])
    np.testing.assert_allclose(built["variances"], expected.explained_variance_, rtol=1e-12)
    assert (tmp_path / "fig" / "modes.png").stat().st_size > 5000

    evaluated = runner.invoke(prior, ["evaluate", "--db", str(tmp_path / "db"), "--source", "heightmaps:molars",
                                      "--methods", "pca,2dpca", "--max-modes", "3", "--samples", "40",
                                      "--k", "8", "--out", str(tmp_path / "eval")])
    assert evaluated.exit_code == 0, evaluated.output
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert metrics["n_training"] == 10 and set(metrics["measures"]) == {"pca", "2dpca"}
    for method in ("pca", "2dpca"):
        assert np.all(np.diff(metrics["measures"][method]["generalisation"]["value"]) < 0)
        assert np.all(np.diff(metrics["measures"][method]["compactness"]["value"]) > 0)
    assert (tmp_path / "eval" / "specificity.png").stat().st_size > 5000

    info = runner.invoke(prior, ["info", str(out)])
    assert info.exit_code == 0 and "2dpca" in info.output and "7 records" in info.output

    points_prior = tmp_path / "points.h5"
    assert runner.invoke(prior, ["build", "--db", str(tmp_path / "db"), "--source", "points:molars",
                                 "--out", str(points_prior)]).exit_code == 0
    statismo = tmp_path / "points_statismo.h5"
    exported = runner.invoke(prior, ["export", str(points_prior), "--format", "statismo", "--out", str(statismo)])
    assert exported.exit_code == 0, exported.output
    model = read_statismo(statismo)
    assert model.model_info["data_uris"] == ids and model.cells.tolist() == [[0, 1, 2], [2, 3, 4]]
    np.testing.assert_allclose(model.mean, sphere_points.mean(axis=0), atol=1e-5)
    assert "statismo 0.9" in runner.invoke(prior, ["info", str(statismo)]).output

    refused = runner.invoke(prior, ["export", str(out), "--format", "statismo", "--out", str(tmp_path / "x.h5")])
    assert refused.exit_code != 0 and "needs a point model" in refused.output
    too_few = runner.invoke(prior, ["build", "--db", str(tmp_path / "db"),
                                    "--group", 'jaw == "upper" and jaw == "lower"',
                                    "--out", str(tmp_path / "y.h5")])
    assert too_few.exit_code != 0 and "at least 3" in too_few.output
