"""The shape models as scikit-learn estimators: sklearn's own estimator checks, parameters, cloning,
fitted state, model selection of the number of modes by generalisation, and light imports."""
import ast
import doctest
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.exceptions import NotFittedError
from sklearn.model_selection import GridSearchCV, KFold
from sklearn.utils import estimator_checks
from sklearn.utils.estimator_checks import parametrize_with_checks
from sklearn.utils.validation import check_is_fitted

import shapemodel.pca
from shapemodel.metrics import crown_population, neg_reconstruction_error, reconstruction_errors
from shapemodel.pca import PCAShapeModel
from shapemodel.pca2d import TwoDPCAShapeModel, TwoSidedTwoDPCAShapeModel

SHAPEMODEL = Path(shapemodel.pca.__file__).parent


def _known_failures(estimator):
    """sklearn checks that do not apply to shape data, with the reason (run strictly: they must fail)."""
    failures = {
        # a 1-D array with the feature shape of a vector model is one shape (documented convenience:
        # transform(shape) returns its k coefficients), not a malformed data matrix
        "check_fit2d_predict1d": "a 1-D array is one shape of a vector model",
    }
    if estimator.min_valid_fraction == 1.0:
        # the check sets 10 random values to NaN (allow_nan tag: NaN is a missing value); with the
        # default intersection mask no feature of its small X is then valid in every shape
        failures["check_estimators_pickle"] = "scattered NaN leave no feature in the intersection mask"
    return failures


# the second configuration keeps every feature valid in half the shapes, and one mode, so that a
# shape of the checks' small X with a NaN still has as many observed values as modes
@parametrize_with_checks([PCAShapeModel(), PCAShapeModel(n_components=1, min_valid_fraction=0.5)],
                         expected_failed_checks=_known_failures, xfail_strict=True)
def test_sklearn_estimator_checks(estimator, check):
    check(estimator)


# 2D-PCA models take stacks of height maps (M, n, m) and say so (tags two_d_array False), so sklearn
# yields none of its checks, all of which fit on data matrices (M, D); the checks of the estimator
# API that need no data still apply. Fitted behaviour is tested below on height maps.
API_CHECKS = ("check_estimator_cloneable", "check_estimator_tags_renamed", "check_valid_tag_types",
              "check_estimator_repr", "check_no_attributes_set_in_init", "check_get_params_invariance",
              "check_set_params", "check_do_not_raise_errors_in_init_or_set_params", "check_mixin_order",
              "check_parameters_default_constructible")


@pytest.mark.parametrize("check_name", API_CHECKS)
@pytest.mark.parametrize("estimator", [TwoDPCAShapeModel(k=4), TwoSidedTwoDPCAShapeModel(k=4, k_rows=3)],
                         ids=lambda estimator: type(estimator).__name__)
def test_sklearn_api_checks_of_height_map_models(estimator, check_name):
    getattr(estimator_checks, check_name)(type(estimator).__name__, estimator)


@pytest.fixture(scope="module")
def population():
    return crown_population(n_shapes=30, shape=(24, 24), n_fields=4, noise_sd=0.01, outline_sd=0.04, rng=0)


@pytest.mark.parametrize("model", [PCAShapeModel(n_components=3, fill="pca"), TwoDPCAShapeModel(k=5, n_components=3),
                                   TwoSidedTwoDPCAShapeModel(k=5, k_rows=6, n_components=3)],
                         ids=lambda model: model.model_type)
def test_parameters_cloning_and_fitted_state(population, model):
    heights, masks = population.heights, population.masks
    params = model.get_params(deep=False)
    assert params == model.get_params() and params["n_components"] == 3
    assert not hasattr(model, "components_") and not hasattr(model, "mean_shape_")
    with pytest.raises(NotFittedError):
        check_is_fitted(model)
    for unfitted_call in (lambda: model.transform(heights), lambda: model.inverse_transform([1.0]),
                          lambda: model.sample(2, rng=0)):
        with pytest.raises(NotFittedError, match="not fitted"):
            unfitted_call()

    fitted = clone(model).fit(heights, masks=masks)
    check_is_fitted(fitted)
    assert fitted.n_components_ == 3 and fitted.n_features_in_ == 24 * 24 and not hasattr(model, "mean_")
    assert fitted.params_["n_training"] == 30 and fitted.params_["n_components"] == 3
    # y is ignored; masks given positionally (the call before masks became keyword-only) are refused
    np.testing.assert_array_equal(clone(model).fit(heights, np.zeros(30), masks=masks).components_,
                                  fitted.components_)
    with pytest.raises(TypeError, match="masks=masks"):
        clone(model).fit(heights, masks)
    np.testing.assert_array_equal(clone(model).fit_transform(heights, masks=masks),
                                  fitted.transform(heights, masks=masks))

    # set_params changes what the next fit does, as any constructor parameter would
    two = clone(model).set_params(n_components=2).fit(heights, masks=masks)
    assert two.n_components_ == 2 and two.get_params()["n_components"] == 2
    np.testing.assert_allclose(np.abs(np.sum(two.components_ * fitted.components_[:2], axis=1)), 1.0, atol=1e-9)
    with pytest.raises(ValueError, match="Invalid parameter 'modes'"):
        model.set_params(modes=2)


@pytest.mark.parametrize("model", [PCAShapeModel(n_components=4), TwoSidedTwoDPCAShapeModel(k=6, k_rows=6)],
                         ids=lambda model: model.model_type)
def test_from_arrays_rebuilds_the_fitted_model(population, model):
    fitted = model.fit(population.heights, masks=population.masks)
    own_arrays = {key: getattr(fitted, key + "_") for key in ("column_basis", "column_eigenvalues",
                                                               "feature_components", "row_basis")
                  if hasattr(fitted, key + "_")}
    rebuilt = type(model).from_arrays(
        fitted.mean_shape_, fitted.components_, fitted.explained_variance_,
        total_variance=fitted.total_variance_, n_samples=fitted.n_samples_, mask=fitted.mask_,
        training_coefficients=fitted.training_coefficients_, model_params=fitted.get_params(), **own_arrays)
    check_is_fitted(rebuilt)
    assert rebuilt.get_params() == fitted.get_params() and rebuilt.params_["n_components_kept"] == fitted.n_components_
    np.testing.assert_array_equal(rebuilt.transform(population.heights), fitted.transform(population.heights))
    np.testing.assert_array_equal(rebuilt.sample(3, rng=2), fitted.sample(3, rng=2))
    np.testing.assert_array_equal(rebuilt.explained_variance_ratio_, fitted.explained_variance_ratio_)


def test_grid_search_picks_the_generating_dimension_by_generalisation(population):
    """Held-out reconstruction error (mm) falls until the 4 generating fields are in, then stays at
    the noise floor; the fewest modes within one standard error of the best is the true 4."""
    folds = KFold(5, shuffle=True, random_state=1)
    results = {}
    for model in (PCAShapeModel(), TwoDPCAShapeModel(k=8)):
        search = GridSearchCV(model, {"n_components": [2, 3, 4, 5, 6]}, scoring=neg_reconstruction_error, cv=folds)
        search.fit(population.heights, masks=population.masks)  # masks are split with the folds
        errors = -search.cv_results_["mean_test_score"]
        standard_error = search.cv_results_["std_test_score"] / np.sqrt(folds.get_n_splits() - 1)
        within = np.flatnonzero(errors <= errors.min() + standard_error[np.argmin(errors)])
        results[model.model_type] = errors
        print(f"{model.model_type}: held-out error (mm) by n_components 2..6: {np.round(errors, 5)}")
        assert search.cv_results_["param_n_components"][within[0]] == 4, model.model_type
        assert np.all(np.diff(errors[:3]) < 0) and errors[0] > 5 * errors[2]
    # the scorer is minus the mean held-out error of the shapes of a fold, refitted by hand
    train, test = next(folds.split(population.heights))
    by_hand = PCAShapeModel(n_components=2).fit(population.heights[train], masks=population.masks[train])
    held_out = reconstruction_errors(by_hand, population.heights[test], population.masks[test])
    assert results["pca"][0] == pytest.approx(
        np.mean([-neg_reconstruction_error(PCAShapeModel(n_components=2).fit(population.heights[tr],
                                                                             masks=population.masks[tr]),
                                           population.heights[te]) for tr, te in folds.split(population.heights)]))
    assert held_out.mean() == pytest.approx(-neg_reconstruction_error(by_hand, population.heights[test]))
    # at the true dimension only noise is left: mean |N(0, 0.01^2)| = 0.008 mm, about
    assert 0.006 < results["pca"][2] < 0.012


def test_module_example_runs():
    failures, tried = doctest.testmod(shapemodel.pca)
    assert tried >= 7 and failures == 0


def test_importing_shapemodel_and_reading_priors_stays_light():
    """open3d, trimesh and scikit-learn take seconds to import; `dentdb prior info` needs none."""
    code = ("import sys, shapemodel, shapemodel.io, shapemodel.statismo, shapemodel.prior_cli\n"
            "print(sorted(m for m in ('open3d', 'trimesh', 'sklearn') if m in sys.modules))\n"
            "shapemodel.PCAShapeModel\n"
            "print('sklearn' in sys.modules, 'open3d' in sys.modules)")
    output = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert output.split("\n")[:2] == ["[]", "True False"]


def _shapemodel_imports(path):
    """Names of the shapemodel modules a source file imports, anywhere in it."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level == 1:
            names.add(node.module)
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("shapemodel."):
            names.add(node.module.split(".", 1)[1])
    return names


def test_prior_files_and_models_import_one_way():
    """The models import the prior format (save / load); the format imports no model."""
    assert "io" in _shapemodel_imports(SHAPEMODEL / "pca.py")
    assert not _shapemodel_imports(SHAPEMODEL / "io.py") & {"pca", "pca2d", "statismo"}
    assert "statismo" not in _shapemodel_imports(SHAPEMODEL / "pca.py") | _shapemodel_imports(SHAPEMODEL / "pca2d.py")
