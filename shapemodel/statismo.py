"""statismo-compatible HDF5 shape models, read and written (numpy and h5py only).

The layout of statismo 0.9 (``mandibles.h5`` was written by RvtkStatismo, which uses statismo)::

    /model/mean (3N,) float32, /model/pcaBasis (3N, k) float32 orthonormal columns,
    /model/pcaVariance (k,) float32, /model/noiseVariance () float32,
    /modelinfo/build-time, /modelinfo/scores (k, M) float32,
    /modelinfo/modelBuilder-0/{buildTime, builderName, dataInfo/URI_i, parameters/<name>},
    /representer attrs name="vtkStandardMeshRepresenter", datasetType="POLYGON_MESH", version="1.0";
    /representer/points (3, N) float32, /representer/cells (3, F) uint32, pointData/, cellData/,
    /version/majorVersion = 0, /version/minorVersion = 9 (int32 scalars).

A statismo instance is mean + pcaBasis @ (sqrt(pcaVariance) * alpha), alpha in SD units; the
representer points are the reference, which need not be the mean.

The writers differ in details that :func:`read_statismo` accepts:

- strings: statismo and RvtkStatismo write scalar fixed-length NUL-terminated ASCII; Scalismo
  (HDF5 era) one-element string arrays, attributes NUL-terminated and datasets unterminated;
  other HDF5 tools plain variable-length strings or byte strings;
- numbers: scalars or one-element arrays (Scalismo writes ``noiseVariance`` as shape (1,));
- ``modelinfo`` with builder groups (``modelBuilder-0``, as statismo writes) or without them, or
  no ``modelinfo`` at all; ``scores`` only when the builder kept them;
- representers by ``datasetType``: ``POINT_SET`` (no cells), ``POLYGON_MESH`` (cells (3, F),
  triangles) and ``VOLUME_MESH`` (cells (4, T), tetrahedra; Scalismo's tetrahedral models). Other
  representers (images, deformation fields, line meshes) raise :class:`UnsupportedRepresenter`;
- extra top-level groups (Scalismo's active shape models add ``/activeShapeModel``: profiles,
  feature extractor, image preprocessor) are ignored and named in ``StatismoModel.ignored_groups``.

Errors: every problem with a file is a :class:`StatismoError` (a ``ValueError``) whose one-line
message names the file and the problem.
"""
from __future__ import annotations

import json
import re
import time
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import h5py
import numpy as np

from dentdb.atomic import atomic_path
from dentdb.params import json_default

STATISMO_VERSION = (0, 9)
# representer datasetType -> point indices per cell (None: a point set has no cells)
CELL_SIZES = {"POINT_SET": None, "POLYGON_MESH": 3, "VOLUME_MESH": 4}
# representers that statismo 0.9 wrote before datasetType existed, by name
MESH_REPRESENTERS = ("vtkStandardMeshRepresenter", "itkStandardMeshRepresenter")
STATISMO_GROUPS = ("model", "modelinfo", "representer", "version")


class StatismoError(ValueError):
    """A file that cannot be read as a statismo shape model; the message names the file and why."""


class UnsupportedRepresenter(StatismoError):
    """A statismo model of something other than points or meshes ("not supported: REPRESENTER")."""


@dataclass
class StatismoModel:
    """A statismo point-distribution model of a point set or mesh (arrays as stored, float32).

    mean (N, 3), basis (3N, k) orthonormal, variance (k,), noise_variance, points (N, 3) representer
    (reference) points, cells (F, 3) triangles, (T, 4) tetrahedra or None (a point set), scores
    (k, M) or None, model_info (build time, builder, data URIs, parameters), representer_attrs,
    version (major, minor), dataset_type (the representer's: POINT_SET, POLYGON_MESH, VOLUME_MESH),
    ignored_groups (top-level groups of the file that are not part of the shape model).
    """

    mean: np.ndarray
    basis: np.ndarray
    variance: np.ndarray
    noise_variance: float
    points: np.ndarray
    cells: np.ndarray | None
    scores: np.ndarray | None = None
    model_info: dict = field(default_factory=dict)
    representer_attrs: dict = field(default_factory=dict)
    version: tuple = STATISMO_VERSION
    dataset_type: str = "POLYGON_MESH"
    ignored_groups: tuple = ()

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


def _representer_kind(cells):
    """(datasetType, representer name) for cells (F, 3), (T, 4) or None."""
    if cells is None:
        return "POINT_SET", "itkStandardMeshRepresenter"
    if cells.shape[1] == 4:
        return "VOLUME_MESH", "itkStandardMeshRepresenter"  # the name Scalismo gives its tetrahedral models
    return "POLYGON_MESH", "vtkStandardMeshRepresenter"


def write_statismo(path, mean, basis, variance, cells, *, noise_variance=0.0, scores=None, data_uris=(),
                   parameters=None, builder_name="dentdb", points=None) -> Path:
    """Write a point-distribution model as a statismo 0.9 HDF5 file (float32, as statismo does).

    Parameters
    ----------
    mean : (N, 3) mean points (mm). basis : (3N, k) orthonormal columns. variance : (k,).
    cells : (F, 3) triangles (a POLYGON_MESH representer, as statismo writes it), (T, 4) tetrahedra
        (VOLUME_MESH, as Scalismo writes it) or None (a POINT_SET, no cells).
    scores : (k, M) training coefficients, optional.
    data_uris : names of the training datasets (modelinfo dataInfo URI_i).
    parameters : builder parameters {name: value}; default statismo's {"NoiseVariance ": noise}.
    points : representer points (N, 3); default the mean (our reference is the mean shape).
    """
    mean = np.asarray(mean, dtype=np.float32)
    basis = np.asarray(basis, dtype=np.float32)
    variance = np.asarray(variance, dtype=np.float32)
    cells = None if cells is None else np.asarray(cells)
    points = mean if points is None else np.asarray(points, dtype=np.float32)
    n_points = len(mean)
    if mean.ndim != 2 or mean.shape[1] != 3:
        raise ValueError(f"mean: expected (N, 3) points, got shape {mean.shape}")
    if basis.shape != (3 * n_points, len(variance)):
        raise ValueError(f"basis: expected shape ({3 * n_points}, {len(variance)}), got {basis.shape}")
    if points.shape != mean.shape:
        raise ValueError(f"points: expected shape {mean.shape}, got {points.shape}")
    if cells is not None and (cells.ndim != 2 or cells.shape[1] not in (3, 4) or cells.size == 0
                              or cells.min() < 0 or cells.max() >= n_points):
        raise ValueError(f"cells: need (F, 3) triangles or (T, 4) tetrahedra indexing {n_points} points, "
                         f"got shape {cells.shape}")
    if parameters is None:
        # statismo's PCAModelBuilder records this key with a trailing space
        parameters = {"NoiseVariance ": f"{float(noise_variance):g}"}
    dataset_type, representer_name = _representer_kind(cells)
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
        for name, value in (("datasetType", dataset_type), ("name", representer_name), ("version", "1.0")):
            _write_string(representer, name, value, attribute=True)
        representer.create_group("cellData")
        if cells is not None:
            representer["cells"] = cells.T.astype(np.uint32)
        representer.create_group("pointData")
        representer["points"] = points.T
        version = f.create_group("version")
        version["majorVersion"] = np.int32(STATISMO_VERSION[0])
        version["minorVersion"] = np.int32(STATISMO_VERSION[1])
    return path


def write_statismo_model(path, model, cells, *, data_uris=None) -> Path:
    """Export a fitted point model (feature shape (N, 3)) with its shared cells as statismo.

    ``cells``: (F, 3) triangles, (T, 4) tetrahedra or None (a point set), see :func:`write_statismo`.
    """
    # the model's class imported scikit-learn already; this module itself stays free of it
    from sklearn.utils.validation import check_is_fitted

    check_is_fitted(model)
    if len(model.feature_shape_) != 2 or model.feature_shape_[1] != 3:
        raise ValueError(f"model: statismo export needs a point model (N, 3), got {model.feature_shape_}")
    if not model.mask_.all():
        raise ValueError("model: statismo mesh models need every point defined (the mask is not full)")
    uris = [f"shape_{i}" for i in range(model.n_samples_)] if data_uris is None else list(data_uris)
    return write_statismo(path, model.mean_shape_, model.components_.T, model.explained_variance_, cells,
                          noise_variance=model.noise_variance_, scores=model.training_coefficients_.T,
                          data_uris=uris, parameters={"NoiseVariance ": f"{model.noise_variance_:g}",
                                                      "dentdb_params": json.dumps(model.params_, default=json_default)})


# ---- reading ---------------------------------------------------------------------------------------
def _value(node):
    """The data of a dataset, or an attribute value as it is."""
    return node[()] if isinstance(node, h5py.Dataset) else node


def _text(node, what) -> str:
    """A statismo string: plain or byte string, scalar or one-element array, NUL-terminated or not."""
    value = _value(node)
    if isinstance(value, np.ndarray):
        if value.size != 1:
            raise StatismoError(f"{what}: expected one string, got an array of shape {value.shape}")
        value = value.reshape(-1)[0]
    if isinstance(value, (bytes, np.bytes_)):
        try:
            value = bytes(value).decode("utf-8")
        except UnicodeDecodeError:
            raise StatismoError(f"{what}: a string that is not UTF-8 text") from None
    if not isinstance(value, str):
        raise StatismoError(f"{what}: expected a string, got {type(value).__name__}")
    return value.rstrip("\x00")


def _number(node, what, kinds="iuf"):
    """A scalar or one-element numeric array as a Python number."""
    value = np.asarray(_value(node))
    if value.size != 1 or value.dtype.kind not in kinds:
        raise StatismoError(f"{what}: expected one {'integer' if kinds == 'iu' else 'number'}, "
                            f"got {value.dtype} of shape {value.shape}")
    return value.reshape(-1)[0].item()


def _array(f, name, ndim, kinds="f"):
    """A numeric dataset /name with ``ndim`` dimensions (a one-element dimension may be added)."""
    node = f.get(name)
    if not isinstance(node, h5py.Dataset):
        raise StatismoError(f"not a statismo model: /{name} {'is missing' if node is None else 'is not a dataset'}")
    kind_names = {"f": "floating-point", "iu": "integer", "iuf": "numeric"}
    if node.dtype.kind not in kinds:
        raise StatismoError(f"/{name}: expected {kind_names[kinds]} values, got {node.dtype}")
    value = node[()]
    if value.ndim == ndim + 1 and 1 in value.shape:  # e.g. a column (3N, 1) for a vector (3N,)
        value = value.reshape([s for s in value.shape if s != 1] or [1])
    if value.ndim != ndim:
        raise StatismoError(f"/{name}: expected {ndim} dimensions, got shape {value.shape}")
    if value.dtype.kind == "f" and not np.isfinite(value).all():
        raise StatismoError(f"/{name}: holds NaN or infinite values")
    return value


def _dataset_type(representer) -> tuple[str, str]:
    """(datasetType, name) of the representer; UnsupportedRepresenter unless points or a mesh."""
    attrs = representer.attrs
    name = _text(attrs["name"], "/representer name") if "name" in attrs else ""
    if "datasetType" in attrs:
        dataset_type = _text(attrs["datasetType"], "/representer datasetType")
    elif name in MESH_REPRESENTERS:
        dataset_type = "POLYGON_MESH"
    else:
        dataset_type = ""
    if dataset_type not in CELL_SIZES:
        described = f"datasetType {dataset_type}" if dataset_type else "no datasetType"
        raise UnsupportedRepresenter(f"not supported: {name or 'unnamed representer'} ({described}); dentdb "
                                     "reads point sets, triangle meshes and tetrahedral meshes")
    return dataset_type, name


def _cells(f, dataset_type, n_points):
    """(F, 3) triangles, (T, 4) tetrahedra or None for a point set, checked against the points."""
    size = CELL_SIZES[dataset_type]
    if size is None:
        return None
    cells = _array(f, "representer/cells", 2, kinds="iu")
    if cells.shape[0] != size:
        raise StatismoError(f"/representer/cells: a {dataset_type} needs ({size}, F) point indices, "
                            f"got shape {cells.shape}")
    if cells.size == 0 or cells.min() < 0 or cells.max() >= n_points:
        raise StatismoError(f"/representer/cells: indices must lie in 0..{n_points - 1}, got "
                            f"{'none' if cells.size == 0 else f'{cells.min()}..{cells.max()}'}")
    return np.ascontiguousarray(cells.T)


def _uri_order(name):
    match = re.fullmatch(r"URI_(\d+)", name)
    return (0, int(match.group(1))) if match else (1, name)


def _model_info(f) -> dict:
    """Build time and the first builder's name, time, data URIs and parameters (all optional)."""
    info = {}
    modelinfo = f.get("modelinfo")
    if not isinstance(modelinfo, h5py.Group):
        return info
    if "build-time" in modelinfo:
        info["build_time"] = _text(modelinfo["build-time"], "/modelinfo/build-time").rstrip("\n")
    builder = modelinfo.get("modelBuilder-0")
    if isinstance(builder, h5py.Group):
        where = "/modelinfo/modelBuilder-0"
        for key, name in (("builder_name", "builderName"), ("build_time", "buildTime")):
            info[key] = _text(builder[name], f"{where}/{name}").rstrip("\n") if name in builder else ""
        uris = builder.get("dataInfo")
        info["data_uris"] = ([_text(uris[name], f"{where}/dataInfo/{name}") for name in sorted(uris, key=_uri_order)]
                             if isinstance(uris, h5py.Group) else [])
        parameters = builder.get("parameters")
        info["parameters"] = ({name: (_text(value, f"{where}/parameters/{name}")
                                      if h5py.check_string_dtype(value.dtype) else _number(value, name))
                               for name, value in parameters.items() if isinstance(value, h5py.Dataset)}
                              if isinstance(parameters, h5py.Group) else {})
    return info


def _read(f) -> StatismoModel:
    for name in ("model", "representer"):
        if not isinstance(f.get(name), h5py.Group):
            raise StatismoError(f"not a statismo model (no /{name} group)")
    dataset_type, _ = _dataset_type(f["representer"])
    if not isinstance(f.get("version"), h5py.Group):
        raise StatismoError("no /version group: a statismo 0.8 or older model, not supported (need 0.9 or later)")
    for name in ("majorVersion", "minorVersion"):
        if name not in f["version"]:
            raise StatismoError(f"/version/{name} is missing")
    version = tuple(_number(f["version"][name], f"/version/{name}", kinds="iu")
                    for name in ("majorVersion", "minorVersion"))
    if not (version[0] == 0 and version[1] >= 9 or version[0] == 1):  # 1.x keeps the 0.9 layout
        raise StatismoError(f"statismo version {version[0]}.{version[1]} is not supported (need 0.9 or later)")
    points = _array(f, "representer/points", 2)
    if points.shape[0] != 3:
        raise StatismoError(f"/representer/points: expected (3, N) coordinates, got shape {points.shape}")
    n_points = points.shape[1]
    cells = _cells(f, dataset_type, n_points)
    mean = _array(f, "model/mean", 1)
    basis = _array(f, "model/pcaBasis", 2)
    variance = _array(f, "model/pcaVariance", 1)
    if mean.size != 3 * n_points or basis.shape != (mean.size, len(variance)):
        raise StatismoError(f"inconsistent shapes: mean {mean.shape}, pcaBasis {basis.shape}, pcaVariance "
                            f"{variance.shape} for {n_points} representer points")
    if (variance < 0).any():
        raise StatismoError("/model/pcaVariance: variances must not be negative")
    noise = _number(f["model/noiseVariance"], "/model/noiseVariance") if "model/noiseVariance" in f else 0.0
    scores = None
    if isinstance(f.get("modelinfo"), h5py.Group) and "scores" in f["modelinfo"]:
        scores = _array(f, "modelinfo/scores", 2)
        if scores.shape[0] != len(variance):
            raise StatismoError(f"/modelinfo/scores: expected ({len(variance)}, M), got shape {scores.shape}")
    representer_attrs = {key: (_text(value, f"/representer {key}")
                               if isinstance(value, (str, bytes)) or np.asarray(value).dtype.kind in "SUO" else value)
                         for key, value in f["representer"].attrs.items()}
    return StatismoModel(mean=mean.reshape(-1, 3), basis=basis, variance=variance, noise_variance=float(noise),
                         points=np.ascontiguousarray(points.T), cells=cells, scores=scores,
                         model_info=_model_info(f), representer_attrs=representer_attrs, version=version,
                         dataset_type=dataset_type,
                         ignored_groups=tuple(sorted(name for name in f if name not in STATISMO_GROUPS)))


def read_statismo(path) -> StatismoModel:
    """Read a statismo model (0.9 or later) of a point set, triangle mesh or tetrahedral mesh.

    Files written by statismo, RvtkStatismo, Scalismo (also its active shape models) and dentdb
    are read; see the module notes for what differs between them.

    Raises
    ------
    UnsupportedRepresenter
        The model is of an image, a deformation field or another representer ("not supported: NAME").
    StatismoError
        Anything else that makes the file unreadable as a statismo model; one line naming the file.
    """
    try:
        with h5py.File(path, "r") as f:
            return _read(f)
    except StatismoError as error:
        raise type(error)(f"{path}: {error}") from None
    except OSError as error:  # not HDF5, truncated, or an object HDF5 itself cannot read
        raise StatismoError(f"{path}: unreadable HDF5 ({' '.join(str(error).split())})") from None
