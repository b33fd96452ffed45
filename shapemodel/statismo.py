"""statismo-compatible HDF5 shape models (read and written; numpy and h5py only).

statismo (version 0.9, as statismo writes it, e.g. ``mandibles.h5``)::

    /model/mean (3N,) float32, /model/pcaBasis (3N, k) float32 orthonormal columns,
    /model/pcaVariance (k,) float32, /model/noiseVariance () float32,
    /modelinfo/build-time, /modelinfo/scores (k, M) float32,
    /modelinfo/modelBuilder-0/{buildTime, builderName, dataInfo/URI_i, parameters/<name>},
    /representer attrs name="vtkStandardMeshRepresenter", datasetType="POLYGON_MESH", version="1.0";
    /representer/points (3, N) float32, /representer/cells (3, F) uint32, pointData/, cellData/,
    /version/majorVersion = 0, /version/minorVersion = 9 (int32 scalars).

Strings are scalar, fixed-length, NUL-terminated ASCII, as statismo's HDF5Utils writes them.
A statismo instance is mean + pcaBasis @ (sqrt(pcaVariance) * alpha), alpha in SD units.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import h5py
import numpy as np

from dentdb.atomic import atomic_path
from dentdb.params import json_default

STATISMO_VERSION = (0, 9)


@dataclass
class StatismoModel:
    """A statismo point-distribution model of a triangle mesh (arrays as stored, float32).

    mean (N, 3), basis (3N, k) orthonormal, variance (k,), noise_variance, points (N, 3) representer
    (reference) points, cells (F, 3), scores (k, M) or None, model_info (build time, builder, data URIs,
    parameters), representer_attrs, version (major, minor).
    """

    mean: np.ndarray
    basis: np.ndarray
    variance: np.ndarray
    noise_variance: float
    points: np.ndarray
    cells: np.ndarray
    scores: np.ndarray | None = None
    model_info: dict = field(default_factory=dict)
    representer_attrs: dict = field(default_factory=dict)
    version: tuple = STATISMO_VERSION

    @property
    def n_components(self) -> int:
        return len(self.variance)

    @cached_property
    def shape_model(self):
        """This model as a fitted :class:`shapemodel.pca.PCAShapeModel` (see :meth:`to_shape_model`),
        built once: instances, sampling and coefficients are computed by it."""
        return self.to_shape_model()

    def instance(self, coefficients) -> np.ndarray:
        """mean + basis @ (sqrt(variance) * alpha) as (N, 3); fewer coefficients than modes allowed."""
        alpha = np.asarray(coefficients, dtype=np.float64)
        if alpha.ndim != 1 or not 0 <= len(alpha) <= self.n_components:
            raise ValueError(f"coefficients: expected (k <= {self.n_components},), got shape {alpha.shape}")
        if len(alpha) == 0:
            return self.mean.astype(np.float64)
        return self.shape_model.inverse_transform(alpha)

    def sample(self, coefficients=None, rng=None, add_noise=False) -> np.ndarray:
        """An instance for ``coefficients``, or a random one (alpha ~ N(0, I)) if None, as (N, 3).

        ``add_noise`` adds the model's isotropic noise (statismo's DrawSample(addNoise=true)).
        """
        rng = np.random.default_rng(rng)
        if coefficients is None:
            coefficients = rng.standard_normal(self.n_components)
        shape = self.instance(coefficients)
        if add_noise and self.noise_variance > 0:
            shape = shape + np.sqrt(self.noise_variance) * rng.standard_normal(shape.shape)
        return shape

    def coefficients(self, points) -> np.ndarray:
        """Coefficients (SD units) of a shape (N, 3): (W^T W + s^2 I)^-1 W^T (x - mean), W = U sqrt(D)."""
        points = np.asarray(points, dtype=np.float64)
        if points.shape != self.mean.shape:
            raise ValueError(f"points: expected shape {self.mean.shape}, got {points.shape}")
        return self.shape_model.transform(points)

    def to_shape_model(self):
        """This model as a fitted :class:`shapemodel.pca.PCAShapeModel` on points (N, 3), in float64.

        Transform, reconstruction, sampling, metrics and the prior file then work on it. The total
        variance of the original training data is unknown: the sum of pcaVariance stands in for it.
        """
        # scikit-learn (under the model classes) is slow to import: reading a file does not need it
        from .pca import PCAShapeModel

        n_training = self.scores.shape[1] if self.scores is not None else self.n_components + 1
        return PCAShapeModel.from_arrays(
            self.mean, self.basis.T, self.variance, total_variance=float(self.variance.sum()),
            n_samples=n_training, noise_variance=self.noise_variance,
            training_coefficients=None if self.scores is None else self.scores.T,
            params={"imported_from": "statismo", "statismo_model_info": self.model_info})

    def save(self, path) -> Path:
        """Write this model as a statismo 0.9 HDF5 file."""
        info = self.model_info
        return write_statismo(path, self.mean, self.basis, self.variance, self.cells,
                              noise_variance=self.noise_variance, scores=self.scores,
                              data_uris=info.get("data_uris", ()), parameters=info.get("parameters"),
                              builder_name=info.get("builder_name", "dentdb"), points=self.points)


def _write_string(parent, name, text, attribute=False):
    """A scalar fixed-length NUL-terminated ASCII string, as statismo's HDF5Utils writes it."""
    data = str(text).encode("ascii")
    string_type = h5py.h5t.C_S1.copy()
    string_type.set_size(len(data) + 1)
    string_type.set_strpad(h5py.h5t.STR_NULLTERM)
    space = h5py.h5s.create(h5py.h5s.SCALAR)
    value = np.array(data, dtype=f"S{len(data) + 1}")
    if attribute:
        h5py.h5a.create(parent.id, name.encode(), string_type, space).write(value)
    else:
        h5py.h5d.create(parent.id, name.encode(), string_type, space).write(h5py.h5s.ALL, h5py.h5s.ALL, value)


def write_statismo(path, mean, basis, variance, cells, *, noise_variance=0.0, scores=None, data_uris=(),
                   parameters=None, builder_name="dentdb", points=None) -> Path:
    """Write a mesh point-distribution model as a statismo 0.9 HDF5 file (float32, as statismo does).

    Parameters
    ----------
    mean : (N, 3) mean points (mm). basis : (3N, k) orthonormal columns. variance : (k,).
    cells : (F, 3) triangle indices. scores : (k, M) training coefficients, optional.
    data_uris : names of the training datasets (modelinfo dataInfo URI_i).
    parameters : builder parameters {name: value}; default statismo's {"NoiseVariance ": noise}.
    points : representer points (N, 3); default the mean (our reference is the mean shape).
    """
    mean = np.asarray(mean, dtype=np.float32)
    basis = np.asarray(basis, dtype=np.float32)
    variance = np.asarray(variance, dtype=np.float32)
    cells = np.asarray(cells)
    points = mean if points is None else np.asarray(points, dtype=np.float32)
    n_points = len(mean)
    if mean.ndim != 2 or mean.shape[1] != 3:
        raise ValueError(f"mean: expected (N, 3) points, got shape {mean.shape}")
    if basis.shape != (3 * n_points, len(variance)):
        raise ValueError(f"basis: expected shape ({3 * n_points}, {len(variance)}), got {basis.shape}")
    if points.shape != mean.shape:
        raise ValueError(f"points: expected shape {mean.shape}, got {points.shape}")
    if cells.ndim != 2 or cells.shape[1] != 3 or cells.min() < 0 or cells.max() >= n_points:
        raise ValueError(f"cells: need (F, 3) indices into {n_points} points, got shape {cells.shape}")
    if parameters is None:
        # statismo's PCAModelBuilder records this key with a trailing space
        parameters = {"NoiseVariance ": f"{float(noise_variance):g}"}
    build_time = time.asctime() + "\n"
    path = Path(path)
    with atomic_path(path) as temporary, h5py.File(temporary, "w") as f:
        model = f.create_group("model")
        model["mean"] = mean.ravel()
        model["pcaBasis"] = basis
        model["pcaVariance"] = variance
        model["noiseVariance"] = np.float32(noise_variance)
        info = f.create_group("modelinfo")
        _write_string(info, "build-time", build_time)
        if scores is not None:
            info["scores"] = np.asarray(scores, dtype=np.float32)
        builder = info.create_group("modelBuilder-0")
        _write_string(builder, "buildTime", build_time)
        _write_string(builder, "builderName", builder_name)
        data_info = builder.create_group("dataInfo")
        for i, uri in enumerate(data_uris):
            _write_string(data_info, f"URI_{i}", uri)
        builder_parameters = builder.create_group("parameters")
        for name, value in parameters.items():
            _write_string(builder_parameters, name, value)
        representer = f.create_group("representer")
        for name, value in (("datasetType", "POLYGON_MESH"), ("name", "vtkStandardMeshRepresenter"),
                            ("version", "1.0")):
            _write_string(representer, name, value, attribute=True)
        representer.create_group("cellData")
        representer["cells"] = cells.T.astype(np.uint32)
        representer.create_group("pointData")
        representer["points"] = points.T
        version = f.create_group("version")
        version["majorVersion"] = np.int32(STATISMO_VERSION[0])
        version["minorVersion"] = np.int32(STATISMO_VERSION[1])
    return path


def write_statismo_model(path, model, faces, *, data_uris=None) -> Path:
    """Export a fitted point model (feature shape (N, 3)) with its shared triangulation as statismo."""
    # the model's class imported scikit-learn already; this module itself stays free of it
    from sklearn.utils.validation import check_is_fitted

    check_is_fitted(model)
    if len(model.feature_shape_) != 2 or model.feature_shape_[1] != 3:
        raise ValueError(f"model: statismo export needs a point model (N, 3), got {model.feature_shape_}")
    if not model.mask_.all():
        raise ValueError("model: statismo mesh models need every point defined (the mask is not full)")
    uris = [f"shape_{i}" for i in range(model.n_samples_)] if data_uris is None else list(data_uris)
    return write_statismo(path, model.mean_shape_, model.components_.T, model.explained_variance_, faces,
                          noise_variance=model.noise_variance_, scores=model.training_coefficients_.T,
                          data_uris=uris, parameters={"NoiseVariance ": f"{model.noise_variance_:g}",
                                                      "dentdb_params": json.dumps(model.params_, default=json_default)})


def read_statismo(path) -> StatismoModel:
    """Read a statismo (0.9 or later 0.x) mesh model written by statismo, Scalismo or dentdb."""
    with h5py.File(path, "r") as f:
        for name in ("model/mean", "model/pcaBasis", "model/pcaVariance", "representer/points",
                     "representer/cells", "version/majorVersion", "version/minorVersion"):
            if name not in f:
                raise ValueError(f"{path}: not a statismo mesh model (missing /{name})")
        version = (int(f["version/majorVersion"][()]), int(f["version/minorVersion"][()]))
        if version[0] != 0 or version[1] < 9:
            raise ValueError(f"{path}: statismo version {version[0]}.{version[1]} is not supported (need 0.9+)")
        points = f["representer/points"][()]
        cells = f["representer/cells"][()]
        if points.shape[0] != 3 or cells.shape[0] != 3:
            raise ValueError(f"{path}: representer points/cells must be (3, N)/(3, F), got "
                             f"{points.shape}/{cells.shape}")
        mean = f["model/mean"][()].reshape(-1, 3)
        noise = f["model/noiseVariance"][()] if "model/noiseVariance" in f else np.float32(0.0)
        scores = f["modelinfo/scores"][()] if "modelinfo/scores" in f else None
        info = {}
        builder = f.get("modelinfo/modelBuilder-0")
        if builder is not None:
            text = {name: builder[name][()].decode().rstrip("\n") for name in ("builderName", "buildTime")
                    if name in builder}
            info.update(builder_name=text.get("builderName", ""), build_time=text.get("buildTime", ""))
            uris = builder.get("dataInfo", {})
            info["data_uris"] = [uris[f"URI_{i}"][()].decode() for i in range(len(uris))]
            info["parameters"] = {name: value[()].decode() for name, value in builder.get("parameters", {}).items()}
        representer_attrs = {key: value.decode() if isinstance(value, bytes) else value
                             for key, value in f["representer"].attrs.items()}
        basis = f["model/pcaBasis"][()]
        variance = f["model/pcaVariance"][()]
    if basis.shape != (mean.size, len(variance)) or mean.shape != points.T.shape:
        raise ValueError(f"{path}: inconsistent shapes mean {mean.shape}, pcaBasis {basis.shape}, "
                         f"pcaVariance {variance.shape}, points {points.shape}")
    return StatismoModel(mean=mean, basis=basis, variance=variance, noise_variance=float(noise),
                         points=np.ascontiguousarray(points.T), cells=np.ascontiguousarray(cells.T),
                         scores=scores, model_info=info, representer_attrs=representer_attrs, version=version)
