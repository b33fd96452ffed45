"""Shape-prior files: dentdb's prior HDF5 layout, NPZ export, and statismo-compatible mesh models.

dentdb prior HDF5 (documented in ``schemas/prior.json``; one file per model)::

    /                       attrs: format="dentdb-prior", format_version, model_type ("pca" | "2dpca" |
                            "2d2pca"), data_kind ("heightmap" | "points" | "vector"), n_components,
                            n_training, total_variance, noise_variance, group_query, source,
                            dentdb_version, created (ISO 8601 UTC), params (JSON), model_params (JSON)
    /mean                   float64 feature_shape, NaN outside the mask (height maps: mm)
    /modes                  float64 (k, *feature_shape), orthonormal as flattened vectors (PCA modes
                            are 0 off-mask; 2D-PCA modes need not be, the mean is NaN there)
    /variances              float64 (k,), mm^2; shape = mean + sum_l w_l sqrt(variances_l) modes_l
    /mask                   uint8 feature_shape, 1 where the model is defined
    /training_coefficients  float64 (M, k), training shapes in SD units
    /record_ids             variable-length UTF-8 strings (M,), the group's member records
    /grid/<key>             height maps (as shapemodel.monge.HeightMap): pixel_size () mm, origin (2,)
                            in-plane (u, v) mm of pixel [0, 0]'s centre, axis (3,) height direction,
                            frame (3, 3) columns u, v, axis; pixel [r, c] is at
                            frame @ (origin + pixel_size * (c, r), height)
    /faces                  int32 (F, 3), point models: the shared triangulation
    /model/<key>            model-specific: 2D-PCA column_basis (m, K), column_eigenvalues (m,),
                            feature_components (k, rows, K); (2D)^2PCA also row_basis (n, K_rows)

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
import os
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from functools import cached_property
from pathlib import Path

import h5py
import numpy as np

from dentdb.params import json_default

PRIOR_FORMAT = "dentdb-prior"
PRIOR_FORMAT_VERSION = "1.0"
GRID_KEYS = ("pixel_size", "origin", "axis", "frame")
STATISMO_VERSION = (0, 9)


# ---- the self-contained reader: needs only numpy and h5py; SSFS code may copy it verbatim ----------
def load_prior(path) -> dict:
    """Read a dentdb prior HDF5 file into a dict (needs only numpy and h5py).

    Keys: every dataset by its path without the leading slash ("mean", "modes", "variances", "mask",
    "training_coefficients", "record_ids", "grid/pixel_size", "model/column_basis", ...) as numpy
    arrays (``mask`` as bool, ``record_ids`` as str), and every root attribute ("model_type",
    "data_kind", "n_training", "created", ...) as a Python value; "params" and "model_params" are
    decoded from JSON. A shape for coefficients w (SD units) is
    ``mean + np.tensordot(w * np.sqrt(variances[:len(w)]), modes[:len(w)], axes=1)``.
    """
    prior = {}
    with h5py.File(path, "r") as f:
        if f.attrs.get("format") != "dentdb-prior":
            raise ValueError(f"{path}: not a dentdb prior file (attribute format={f.attrs.get('format')!r})")
        for key, value in f.attrs.items():
            value = value.decode() if isinstance(value, bytes) else value
            prior[key] = value.item() if isinstance(value, np.generic) else value
        for key in ("params", "model_params"):
            prior[key] = json.loads(prior.get(key, "{}"))

        def read(name, obj):
            if isinstance(obj, h5py.Dataset):
                prior[name] = obj.asstr()[()] if h5py.check_string_dtype(obj.dtype) else obj[()]

        f.visititems(read)
    prior["mask"] = prior["mask"].astype(bool)
    if "record_ids" in prior:
        prior["record_ids"] = np.asarray(prior["record_ids"], dtype=str)
    return prior
# ---- end of the self-contained reader -----------------------------------------------------------------


def _grid_arrays(grid) -> dict:
    """Grid geometry from a dict or a ``shapemodel.monge.HeightMap`` (pixel_size, origin, axis, frame)."""
    if grid is None:
        return {}
    if not isinstance(grid, dict):
        grid = {key: getattr(grid, key) for key in GRID_KEYS if hasattr(grid, key)}
    arrays = {key: np.asarray(value, dtype=np.float64) for key, value in grid.items()}
    if "pixel_size" in arrays and arrays["pixel_size"].ndim != 0:
        raise ValueError(f"grid: pixel_size must be one number (square pixels), got {grid['pixel_size']!r}")
    return arrays


def infer_data_kind(model, grid=None, faces=None) -> str:
    """'heightmap', 'points' or 'vector' for a fitted model."""
    shape = model.feature_shape_
    if model.model_type in ("2dpca", "2d2pca") or grid is not None:
        return "heightmap"
    if faces is not None or (len(shape) == 2 and shape[1] == 3):
        return "points"
    return "heightmap" if len(shape) == 2 else "vector"


def write_prior(path, model, *, grid=None, faces=None, record_ids=None, group_query="", source="",
                params=None, data_kind=None) -> Path:
    """Write a fitted model as a dentdb prior HDF5 file (atomically: temporary name, then rename).

    Parameters
    ----------
    path : output file. model : a fitted :class:`shapemodel.pca.LinearShapeModel`.
    grid : dict or ``shapemodel.monge.HeightMap``, height-map geometry (pixel_size, origin, axis,
        frame), optional.
    faces : (F, 3) int array, triangulation shared by point models, optional.
    record_ids : member record ids of the group (one per training shape), optional.
    group_query : the query text that selected the group. source : e.g. "heightmaps:molars".
    params : extra parameters that shaped the prior (merged with the model's ``params_``).
    data_kind : override of :func:`infer_data_kind`.
    """
    import dentdb

    model._check_fitted()
    path = Path(path)
    record_ids = [] if record_ids is None else [str(r) for r in record_ids]
    if record_ids and len(record_ids) != model.n_samples_:
        raise ValueError(f"record_ids: {len(record_ids)} ids for {model.n_samples_} training shapes")
    data_kind = data_kind or infer_data_kind(model, grid, faces)
    shape = model.feature_shape_
    all_params = {**model.params_, **(params or {})}
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with h5py.File(temporary, "w") as f:
            f.attrs.update({
                "format": PRIOR_FORMAT, "format_version": PRIOR_FORMAT_VERSION,
                "model_type": model.model_type, "data_kind": data_kind,
                "n_components": model.n_components_, "n_training": model.n_samples_,
                "total_variance": model.total_variance_, "noise_variance": model.noise_variance_,
                "group_query": group_query, "source": source, "dentdb_version": dentdb.__version__,
                "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                "params": json.dumps(all_params, default=json_default),
                "model_params": json.dumps(model.get_params(), default=json_default),
            })
            f["mean"] = model.mean_.reshape(shape)
            f["modes"] = model.components_.reshape((model.n_components_,) + shape)
            f["variances"] = model.explained_variance_
            f["mask"] = model.mask_.astype(np.uint8)
            f["training_coefficients"] = model.training_coefficients_
            f.create_dataset("record_ids", data=record_ids, dtype=h5py.string_dtype("utf-8"))
            for key, value in _grid_arrays(grid).items():
                f[f"grid/{key}"] = value
            if faces is not None:
                faces = np.asarray(faces)
                if faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= shape[0]:
                    raise ValueError(f"faces: need (F, 3) indices into {shape[0]} points, got shape "
                                     f"{faces.shape}, range {faces.min()}..{faces.max()}")
                f["faces"] = faces.astype(np.int32)
            for key in ("column_basis", "column_eigenvalues", "feature_components", "row_basis"):
                value = getattr(model, key + "_", None)
                if value is not None:
                    f[f"model/{key}"] = value
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)
    return path


def model_from_prior(prior: dict):
    """A fitted model object from a :func:`load_prior` dict (any model type)."""
    from .pca import PCAShapeModel
    from .pca2d import TwoDPCAShapeModel, TwoSidedTwoDPCAShapeModel

    classes = {cls.model_type: cls for cls in (PCAShapeModel, TwoDPCAShapeModel, TwoSidedTwoDPCAShapeModel)}
    if prior["model_type"] not in classes:
        raise ValueError(f"model_type: unknown prior model type {prior['model_type']!r}")
    model = classes[prior["model_type"]](**prior["model_params"])
    mask = prior["mask"]
    modes = prior["modes"]
    model._set_fitted(mean=prior["mean"], components=modes,
                      variances=prior["variances"], total_variance=prior["total_variance"], mask=mask,
                      feature_shape=prior["mean"].shape, n_samples=prior["n_training"])
    model.params_ = prior["params"]
    model.noise_variance_ = float(prior["noise_variance"])
    model.training_coefficients_ = prior["training_coefficients"]
    if isinstance(model, TwoDPCAShapeModel):
        model.column_basis_ = prior["model/column_basis"]
        model.column_eigenvalues_ = prior["model/column_eigenvalues"]
        model.feature_components_ = prior["model/feature_components"]
        model.row_basis_ = prior.get("model/row_basis")
    return model


def describe_prior(path) -> dict:
    """The layout of a prior file as {"attrs": {...}, "datasets": {name: {"dtype", "shape"}}}.

    This is the object ``schemas/prior.json`` validates.
    """
    description = {"attrs": {}, "datasets": {}}
    with h5py.File(path, "r") as f:
        for key, value in f.attrs.items():
            value = value.decode() if isinstance(value, bytes) else value
            description["attrs"][key] = value.item() if isinstance(value, np.generic) else value

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                dtype = "string" if h5py.check_string_dtype(obj.dtype) else obj.dtype.name
                description["datasets"][name] = {"dtype": dtype, "shape": list(obj.shape)}

        f.visititems(visit)
    return description


def export_npz(prior, out) -> Path:
    """Write a prior (a :func:`load_prior` dict or a prior file path) as compressed NPZ.

    Keys are those of :func:`load_prior` with "/" replaced by "."; dict values are stored as JSON
    strings, so ``np.load(out)`` needs nothing but numpy.
    """
    if not isinstance(prior, dict):
        prior = load_prior(prior)
    arrays = {key.replace("/", "."): np.asarray(json.dumps(value) if isinstance(value, dict) else value)
              for key, value in prior.items()}
    out = Path(out)
    np.savez_compressed(out, **arrays)
    return out


# ---- statismo ------------------------------------------------------------------------------------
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
        from .pca import PCAShapeModel

        n_training = self.scores.shape[1] if self.scores is not None else self.n_components + 1
        model = PCAShapeModel()
        model._set_fitted(mean=self.mean.astype(np.float64).ravel(), components=self.basis.T.astype(np.float64),
                          variances=self.variance.astype(np.float64), total_variance=float(self.variance.sum()),
                          mask=np.ones(self.mean.shape, bool), feature_shape=self.mean.shape, n_samples=n_training,
                          extra_params={"imported_from": "statismo", "statismo_model_info": self.model_info})
        model.noise_variance_ = float(self.noise_variance)
        model.training_coefficients_ = (self.scores.T.astype(np.float64) if self.scores is not None
                                        else np.zeros((0, self.n_components)))
        return model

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
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with h5py.File(temporary, "w") as f:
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
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)
    return path


def write_statismo_model(path, model, faces, *, data_uris=None) -> Path:
    """Export a fitted point model (feature shape (N, 3)) with its shared triangulation as statismo."""
    model._check_fitted()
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
