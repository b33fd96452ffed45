"""Shape-prior files: dentdb's prior HDF5 layout and NPZ export (numpy and h5py only).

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

The models read and write these files through ``save`` / ``load``
(:class:`shapemodel.pca.LinearShapeModel`); statismo files are in :mod:`shapemodel.statismo`.
"""
from __future__ import annotations

import json
from datetime import datetime, timezone
from pathlib import Path

import h5py
import numpy as np

from dentdb import __version__ as dentdb_version
from dentdb.atomic import atomic_path
from dentdb.params import json_default

PRIOR_FORMAT = "dentdb-prior"
PRIOR_FORMAT_VERSION = "1.0"
GRID_KEYS = ("pixel_size", "origin", "axis", "frame")
# fitted arrays of 2D-PCA models stored under /model/<key> (attributes <key>_ of the model)
MODEL_ARRAYS = ("column_basis", "column_eigenvalues", "feature_components", "row_basis")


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
    """Write a fitted model as a dentdb prior HDF5 file (atomically, see :func:`dentdb.atomic.atomic_path`).

    Parameters
    ----------
    path : output file. model : a fitted :class:`shapemodel.pca.LinearShapeModel` (any estimator
        with its fitted attributes).
    grid : dict or ``shapemodel.monge.HeightMap``, height-map geometry (pixel_size, origin, axis,
        frame), optional.
    faces : (F, 3) int array, triangulation shared by point models, optional.
    record_ids : member record ids of the group (one per training shape), optional.
    group_query : the query text that selected the group. source : e.g. "heightmaps:molars".
    params : extra parameters that shaped the prior (merged with the model's ``params_``).
    data_kind : override of :func:`infer_data_kind`.
    """
    # the model's class imported scikit-learn already; this module itself stays free of it
    from sklearn.utils.validation import check_is_fitted

    check_is_fitted(model)
    path = Path(path)
    record_ids = [] if record_ids is None else [str(r) for r in record_ids]
    if record_ids and len(record_ids) != model.n_samples_:
        raise ValueError(f"record_ids: {len(record_ids)} ids for {model.n_samples_} training shapes")
    data_kind = data_kind or infer_data_kind(model, grid, faces)
    shape = model.feature_shape_
    grid_arrays = _grid_arrays(grid)
    if faces is not None:
        faces = np.asarray(faces)
        if faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= shape[0]:
            raise ValueError(f"faces: need (F, 3) indices into {shape[0]} points, got shape "
                             f"{faces.shape}, range {faces.min()}..{faces.max()}")
    all_params = {**model.params_, **(params or {})}
    with atomic_path(path) as temporary, h5py.File(temporary, "w") as f:
        f.attrs.update({
            "format": PRIOR_FORMAT, "format_version": PRIOR_FORMAT_VERSION,
            "model_type": model.model_type, "data_kind": data_kind,
            "n_components": model.n_components_, "n_training": model.n_samples_,
            "total_variance": model.total_variance_, "noise_variance": model.noise_variance_,
            "group_query": group_query, "source": source, "dentdb_version": dentdb_version,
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
        for key, value in grid_arrays.items():
            f[f"grid/{key}"] = value
        if faces is not None:
            f["faces"] = faces.astype(np.int32)
        for key in MODEL_ARRAYS:
            value = getattr(model, key + "_", None)
            if value is not None:
                f[f"model/{key}"] = value
    return path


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
