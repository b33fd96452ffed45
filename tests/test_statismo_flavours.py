"""statismo files as statismo / RvtkStatismo, Scalismo and other HDF5 tools write them: string
flavours, modelinfo with and without builder groups, point-set, triangle and tetrahedral
representers, Scalismo active shape models, unsupported representers and malformed files.

The fixtures are written here from the format's description (shapemodel.statismo) and from how
Scalismo's HDF5 writer stores each item: string attributes as one-element arrays of length + 1,
string datasets as one-element arrays of the string's length, noiseVariance as a (1,) array, int32
cells (3 or 4, F), no cells for a point set, representer attributes name, datasetType and
version/majorVersion, version/minorVersion as strings, an active shape model under /activeShapeModel.
"""
import itertools

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from shapemodel.prior_cli import prior
from shapemodel.statismo import (
    StatismoError,
    UnsupportedRepresenter,
    read_statismo,
    write_statismo,
    write_statismo_model,
)


# ---- fixture writers ----------------------------------------------------------------------------
def _fixed_string(parent, name, text, *, size, shape, attribute):
    """A fixed-length ASCII string of ``size`` bytes, NUL-terminated when there is room, in a
    dataspace of ``shape`` (() scalar, (1,) a one-element array)."""
    data = text.encode()
    string_type = h5py.h5t.C_S1.copy()
    string_type.set_size(size)
    string_type.set_strpad(h5py.h5t.STR_NULLTERM if size > len(data) else h5py.h5t.STR_NULLPAD)
    space = h5py.h5s.create(h5py.h5s.SCALAR) if shape == () else h5py.h5s.create_simple(shape)
    value = np.full(shape, data, dtype=f"S{size}")
    if attribute:
        h5py.h5a.create(parent.id, name.encode(), string_type, space).write(value)
    else:
        h5py.h5d.create(parent.id, name.encode(), string_type, space).write(h5py.h5s.ALL, h5py.h5s.ALL, value)


def _write_text(parent, name, text, strings, attribute=False):
    """One string in the flavour ``strings`` writes it."""
    if strings == "statismo":  # statismo's HDF5Utils, RvtkStatismo: scalar, NUL-terminated
        _fixed_string(parent, name, text, size=len(text) + 1, shape=(), attribute=attribute)
    elif strings == "scalismo":  # one-element arrays; attributes with room for a NUL, datasets without
        _fixed_string(parent, name, text, size=len(text) + int(attribute), shape=(1,), attribute=attribute)
    elif strings == "plain":  # h5py's default for str: variable-length UTF-8
        (parent.attrs.__setitem__ if attribute else parent.__setitem__)(name, text)
    elif strings == "bytes":  # numpy byte strings: fixed length, no terminator
        (parent.attrs.__setitem__ if attribute else parent.__setitem__)(name, np.bytes_(text.encode()))
    else:
        raise ValueError(strings)


def write_flavour(path, mean, basis, variance, points, cells, dataset_type, *, strings="scalismo",
                  builder=True, scores=None, uris=(), representer_name="itkStandardMeshRepresenter"):
    """A statismo 0.9 file as the writer of ``strings`` lays it out (Scalismo: noise as (1,),
    int32 cells, no scores unless given)."""
    with h5py.File(path, "w") as f:
        f["model/mean"] = np.asarray(mean, np.float32).ravel()
        f["model/pcaBasis"] = np.asarray(basis, np.float32)
        f["model/pcaVariance"] = np.asarray(variance, np.float32)
        f["model/noiseVariance"] = (np.zeros(1, np.float32) if strings == "scalismo" else np.float32(0.0))
        info = f.create_group("modelinfo")
        _write_text(info, "build-time", "Mon Jan 05 10:00:00 CET 2026", strings)
        if scores is not None:
            info["scores"] = np.asarray(scores, np.float32)
        if builder:
            group = info.create_group("modelBuilder-0")
            _write_text(group, "buildTime", "Mon Jan 05 10:00:00 CET 2026", strings)
            _write_text(group, "builderName", "scalismo", strings)
            data_info = group.create_group("dataInfo")
            for i, uri in enumerate(uris):
                _write_text(data_info, f"URI_{i}", uri, strings)
            _write_text(group.create_group("parameters"), "NoiseVariance ", "0", strings)
        representer = f.create_group("representer")
        for name, value in (("name", representer_name), ("version/majorVersion", "0"),
                            ("version/minorVersion", "9"), ("datasetType", dataset_type)):
            _write_text(representer, name, value, strings, attribute=True)
        representer["points"] = np.asarray(points, np.float32).T
        if cells is not None:
            representer["cells"] = np.asarray(cells, np.int32).T
        f["version/majorVersion"] = np.int32(0)
        f["version/minorVersion"] = np.int32(9)
    return path


def _model_arrays(points, n_modes=3, seed=0):
    """mean (N, 3), orthonormal basis (3N, k), descending variances, and a reference != mean."""
    rng = np.random.default_rng(seed)
    basis = np.linalg.qr(rng.standard_normal((points.size, n_modes)))[0]
    variance = np.array([4.0, 1.0, 0.25][:n_modes])
    reference = points + 0.5  # Scalismo stores mean and reference separately
    return points, basis, variance, reference


def _sphere_points():
    theta, phi = np.meshgrid(np.linspace(0.3, np.pi - 0.3, 5), np.linspace(0, 2 * np.pi, 8, endpoint=False))
    return 10 * np.column_stack([np.sin(theta.ravel()) * np.cos(phi.ravel()),
                                 np.sin(theta.ravel()) * np.sin(phi.ravel()), np.cos(theta.ravel())])


def _tetrahedral_block():
    """A 4 x 2 x 2 block of 2 mm cubes, each split into 6 tetrahedra along its diagonal (T, 4),
    positively oriented: points (45, 3), tetrahedra (96, 4)."""
    shape = (5, 3, 3)
    points = np.stack(np.meshgrid(*(np.arange(n) * 2.0 for n in shape), indexing="ij"), -1).reshape(-1, 3)
    index = np.arange(points.shape[0]).reshape(shape)
    tets = []
    for corner in np.ndindex(*(n - 1 for n in shape)):
        for order in itertools.permutations(range(3)):
            path = [np.array(corner)]
            for axis in order:
                path.append(path[-1] + np.eye(3, dtype=int)[axis])
            tets.append([index[tuple(vertex)] for vertex in path])
    tets = np.array(tets)
    negative = _tet_volumes(points, tets) < 0
    tets[negative] = tets[negative][:, [0, 2, 1, 3]]
    return points, tets


def _tet_volumes(points, tets):
    a, b, c, d = (points[tets[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0


def _assert_same_model(read, mean, basis, variance, reference, cells):
    np.testing.assert_array_equal(read.mean, np.asarray(mean, np.float32))
    np.testing.assert_array_equal(read.basis, np.asarray(basis, np.float32))
    np.testing.assert_array_equal(read.variance, np.asarray(variance, np.float32))
    np.testing.assert_array_equal(read.points, np.asarray(reference, np.float32))
    if cells is None:
        assert read.cells is None
    else:
        np.testing.assert_array_equal(read.cells, cells)


# ---- flavours that load -------------------------------------------------------------------------
@pytest.mark.parametrize("strings", ["statismo", "scalismo", "plain", "bytes"])
@pytest.mark.parametrize("builder", [True, False], ids=["builder", "no-builder"])
def test_string_flavours_and_modelinfo(tmp_path, strings, builder):
    mean, basis, variance, reference = _model_arrays(_sphere_points())
    faces = np.array([[0, 1, 2], [2, 3, 4], [5, 6, 7]])
    path = write_flavour(tmp_path / "m.h5", mean, basis, variance, reference, faces, "POLYGON_MESH",
                         strings=strings, builder=builder, uris=("a.vtk", "b.vtk"))
    model = read_statismo(path)
    _assert_same_model(model, mean, basis, variance, reference, faces)
    assert model.dataset_type == "POLYGON_MESH" and model.noise_variance == 0.0 and model.version == (0, 9)
    assert model.representer_attrs["name"] == "itkStandardMeshRepresenter"
    assert model.representer_attrs["version/majorVersion"] == "0"
    assert model.model_info["build_time"] == "Mon Jan 05 10:00:00 CET 2026"
    if builder:
        assert model.model_info["builder_name"] == "scalismo"
        assert model.model_info["data_uris"] == ["a.vtk", "b.vtk"]
        assert model.model_info["parameters"] == {"NoiseVariance ": "0"}
    else:
        assert "builder_name" not in model.model_info and "data_uris" not in model.model_info
    # the instance formula: mean + basis (sqrt(variance) alpha), whatever the reference is
    alpha = np.array([1.0, -0.5, 2.0])
    expected = mean + (basis.astype(np.float32) @ (np.sqrt(variance.astype(np.float32)) * alpha)).reshape(-1, 3)
    np.testing.assert_allclose(model.instance(alpha), expected, atol=1e-4)
    np.testing.assert_allclose(model.coefficients(model.instance(alpha)), alpha, atol=1e-4)


def test_scalismo_triangle_mesh_model_round_trips(tmp_path):
    mean, basis, variance, reference = _model_arrays(_sphere_points())
    faces = np.array([[0, 1, 2], [2, 3, 4], [10, 11, 12]])
    scalismo = read_statismo(write_flavour(tmp_path / "scalismo.h5", mean, basis, variance, reference, faces,
                                           "POLYGON_MESH"))
    assert scalismo.scores is None and scalismo.shape_model.training_coefficients_.shape == (0, 3)
    again = read_statismo(scalismo.save(tmp_path / "dentdb.h5"))
    _assert_same_model(again, mean, basis, variance, reference, faces)
    assert again.dataset_type == "POLYGON_MESH" and again.representer_attrs["name"] == "vtkStandardMeshRepresenter"
    assert again.model_info["builder_name"] == "scalismo"


def test_tetrahedral_model_loads_as_points_and_tetrahedra(tmp_path):
    points, tets = _tetrahedral_block()
    mean, basis, variance, reference = _model_arrays(points, seed=2)
    # variances of 0.04 mm^2 and less move points far less than the 2 mm cubes: no element flips
    path = write_flavour(tmp_path / "tetra.h5", mean, basis, 0.01 * variance, reference, tets, "VOLUME_MESH")
    with h5py.File(path) as f:
        assert f["representer/cells"].shape == (4, len(tets))  # 4 x T in the file
    model = read_statismo(path)
    _assert_same_model(model, mean, basis, 0.01 * variance, reference, tets)
    assert model.dataset_type == "VOLUME_MESH" and model.cells.shape == (len(tets), 4)
    # a sample is an FE-ready tetrahedral mesh: nodes (N, 3) and elements (T, 4), all positive
    sample = model.sample(rng=0)
    assert sample.shape == points.shape and _tet_volumes(sample, model.cells).min() > 0
    # written back by dentdb as Scalismo writes tetrahedral models, and read back identically
    again = read_statismo(model.save(tmp_path / "again.h5"))
    _assert_same_model(again, mean, basis, 0.01 * variance, reference, tets)
    assert again.dataset_type == "VOLUME_MESH"
    output = CliRunner().invoke(prior, ["info", str(path)]).output
    assert "VOLUME_MESH" in output and f"{len(tets)} tetrahedra" in output


def test_point_set_model_has_no_cells(tmp_path):
    mean, basis, variance, reference = _model_arrays(_sphere_points(), seed=3)
    model = read_statismo(write_flavour(tmp_path / "points.h5", mean, basis, variance, reference, None,
                                        "POINT_SET"))
    _assert_same_model(model, mean, basis, variance, reference, None)
    assert model.dataset_type == "POINT_SET"
    again = read_statismo(model.save(tmp_path / "again.h5"))
    _assert_same_model(again, mean, basis, variance, reference, None)
    with h5py.File(tmp_path / "again.h5") as f:
        assert "cells" not in f["representer"] and f["representer"].attrs["datasetType"] == b"POINT_SET"
    assert "no cells (a point set)" in CliRunner().invoke(prior, ["info", str(tmp_path / "points.h5")]).output


def test_dentdb_tetrahedral_and_point_models_export(tmp_path):
    from shapemodel.pca import PCAShapeModel

    points, tets = _tetrahedral_block()
    rng = np.random.default_rng(4)
    shapes = points * (1 + 0.02 * rng.standard_normal((8, 1, 3)))
    model = PCAShapeModel().fit(shapes)
    for cells, kind in ((tets, "VOLUME_MESH"), (None, "POINT_SET")):
        read = read_statismo(write_statismo_model(tmp_path / f"{kind}.h5", model, cells))
        assert read.dataset_type == kind
        np.testing.assert_allclose(read.instance([1.0, -1.0]), model.inverse_transform([1.0, -1.0]), atol=1e-4)
    with pytest.raises(ValueError, match="cells: need"):
        write_statismo(tmp_path / "x.h5", points, model.components_.T, model.explained_variance_, tets[:, :2])


def test_scalismo_active_shape_model_loads_as_its_shape_model(tmp_path):
    mean, basis, variance, reference = _model_arrays(_sphere_points())
    faces = np.array([[0, 1, 2], [2, 3, 4]])
    path = write_flavour(tmp_path / "asm.h5", mean, basis, variance, reference, faces, "POLYGON_MESH")
    with h5py.File(path, "a") as f:
        asm = f.create_group("activeShapeModel")
        for name, value in (("majorVersion", 1), ("minorVersion", 0)):
            asm.attrs.create(name, np.array([value], np.int32))
        asm.create_group("featureExtractor").attrs["identifier"] = np.array([b"builtin::NormalDirection"])
        asm.create_group("imagePreprocessor").attrs["identifier"] = np.array([b"builtin::Gaussian"])
        profiles = asm.create_group("profiles")
        profiles.attrs.create("profileLength", np.array([5], np.int32))
        profiles["pointIds"] = np.array([0, 3, 7], np.int32)
        profiles["means"] = np.zeros((3, 5), np.float32)
        profiles["covariances"] = np.tile(np.eye(5, dtype=np.float32), (3, 1))
    model = read_statismo(path)
    _assert_same_model(model, mean, basis, variance, reference, faces)
    assert model.ignored_groups == ("activeShapeModel",)
    result = CliRunner().invoke(prior, ["info", str(path)])
    assert result.exit_code == 0 and "ignored (not part of the shape model): /activeShapeModel" in result.output


# ---- representers that do not load, malformed files ----------------------------------------------
def _image_model(path, representer_name, pixel_dimension):
    """An image (1 value per pixel) or deformation-field (3 per pixel) model, Scalismo's layout."""
    size = np.array([4, 3, 2])
    n = int(np.prod(size)) * pixel_dimension
    with h5py.File(path, "w") as f:
        f["model/mean"] = np.zeros(n, np.float32)
        f["model/pcaBasis"] = np.eye(n, 2, dtype=np.float32)
        f["model/pcaVariance"] = np.ones(2, np.float32)
        representer = f.create_group("representer")
        for name, value in (("name", representer_name), ("version", "0.1"), ("datasetType", "IMAGE")):
            _write_text(representer, name, value, "scalismo", attribute=True)
        representer["origin"] = np.zeros((3, 1), np.float32)
        representer["spacing"] = np.ones((3, 1), np.float32)
        representer["size"] = size.reshape(3, 1).astype(np.int32)
        representer["direction"] = np.eye(3, dtype=np.float32)
        representer["pointData/pixelDimension"] = np.int32(pixel_dimension)
        f["version/majorVersion"] = np.int32(0)
        f["version/minorVersion"] = np.int32(9)
    return path


@pytest.mark.parametrize("representer_name, pixel_dimension", [("itkStandardImageRepresenter", 1),
                                                               ("itkVectorImageRepresenter", 3)],
                         ids=["image", "deformation-field"])
def test_image_and_deformation_field_models_are_refused_in_one_line(tmp_path, representer_name, pixel_dimension):
    path = _image_model(tmp_path / "image.h5", representer_name, pixel_dimension)
    with pytest.raises(UnsupportedRepresenter, match=f"image.h5: not supported: {representer_name} "):
        read_statismo(path)
    result = CliRunner().invoke(prior, ["info", str(path)])
    assert result.exit_code == 2 and result.output.count("\n") == 1
    assert result.output.startswith(f"Error: {path}: not supported: {representer_name} (datasetType IMAGE)")


def _valid_file(tmp_path):
    mean, basis, variance, reference = _model_arrays(_sphere_points())
    return write_flavour(tmp_path / "valid.h5", mean, basis, variance, reference, np.array([[0, 1, 2]]),
                         "POLYGON_MESH", scores=np.ones((3, 4)))


def _replace(name, value):
    def mutate(f):
        del f[name]
        f[name] = value
    return mutate


def _set_attribute(name, value):
    def mutate(f):
        f["representer"].attrs[name] = value
    return mutate


MALFORMED = {
    "missing basis": (lambda f: f.__delitem__("model/pcaBasis"), "/model/pcaBasis is missing"),
    "no representer": (lambda f: f.__delitem__("representer"), "no /representer group"),
    "points in 2-D": (_replace("representer/points", np.zeros((2, 40), np.float32)), "expected (3, N)"),
    "tetrahedra in a triangle mesh": (_replace("representer/cells", np.zeros((4, 2), np.int32)), "needs (3, F)"),
    "cell index out of range": (_replace("representer/cells", np.array([[0], [1], [99]], np.int32)), "0..39"),
    "float cells": (_replace("representer/cells", np.zeros((3, 1), np.float32)), "expected integer"),
    "NaN in the mean": (_replace("model/mean", np.full(120, np.nan, np.float32)), "NaN"),
    "mean of the wrong size": (_replace("model/mean", np.zeros(117, np.float32)), "inconsistent shapes"),
    "negative variance": (_replace("model/pcaVariance", np.array([1, -1, 1], np.float32)), "negative"),
    "scores for other modes": (_replace("modelinfo/scores", np.ones((2, 4), np.float32)), "expected (3, M)"),
    "string noise": (_replace("model/noiseVariance", "zero"), "expected one number"),
    "statismo 0.8": (lambda f: f.__delitem__("version"), "0.8 or older"),
    "version 2.0": (_replace("version/majorVersion", np.int32(2)), "version 2.9 is not supported"),
    "two datasetTypes": (_set_attribute("datasetType", np.array([b"POINT_SET", b"IMAGE"])), "expected one string"),
    "non-UTF-8 name": (_set_attribute("name", np.bytes_(b"\xff\xfe")), "not UTF-8"),
    "line mesh": (_set_attribute("datasetType", "LINE_MESH"), "not supported: itkStandardMeshRepresenter"),
    "representer as a dataset": (_replace("representer", np.zeros(3)), "no /representer group"),
    "builder name as a group": (lambda f: (f.__delitem__("modelinfo/modelBuilder-0/builderName"),
                                           f.create_group("modelinfo/modelBuilder-0/builderName")),
                                "expected a string"),
}


@pytest.mark.parametrize("problem", sorted(MALFORMED))
def test_malformed_files_give_one_documented_line(tmp_path, problem):
    mutate, message = MALFORMED[problem]
    path = _valid_file(tmp_path)
    with h5py.File(path, "a") as f:
        mutate(f)
    with pytest.raises(StatismoError) as raised:
        read_statismo(path)
    text = str(raised.value)
    assert text.startswith(f"{path}: ") and "\n" not in text and message in text, text
    result = CliRunner().invoke(prior, ["info", str(path)])
    assert result.exit_code == 2 and result.output == f"Error: {text}\n"


def test_truncated_and_non_hdf5_files(tmp_path):
    valid = _valid_file(tmp_path).read_bytes()
    for name, content in (("truncated.h5", valid[: len(valid) // 2]), ("text.h5", b"solid cube\n")):
        (tmp_path / name).write_bytes(content)
        with pytest.raises(StatismoError, match=f"{name}: unreadable HDF5 ") as raised:
            read_statismo(tmp_path / name)
        assert "\n" not in str(raised.value)
        result = CliRunner().invoke(prior, ["info", str(tmp_path / name)])
        # bad input: exit 2, one line; a text file is not HDF5 at all, a truncated one is unreadable
        said = "not an HDF5 file" if name == "text.h5" else "unreadable HDF5"
        assert result.exit_code == 2 and result.output.count("\n") == 1 and said in result.output


def test_random_mutations_of_the_tree_load_or_fail_in_one_line(tmp_path):
    """Seeded mutations of every object of a valid file (delete, retype, reshape, emptied): each
    either still reads or raises StatismoError with one line naming the file."""
    reference = _valid_file(tmp_path)
    with h5py.File(reference) as f:
        names = []
        f.visit(names.append)
    replacements = (np.float32(1.5), np.zeros((2, 2, 2), np.float32), "text", np.array([], np.float32),
                    np.array([b"a", b"b"]), np.zeros(5, np.int8))
    rng = np.random.default_rng(0)
    outcomes = {"read": 0, "error": 0}
    for trial in range(60):
        path = tmp_path / f"mutant{trial}.h5"
        path.write_bytes(reference.read_bytes())
        with h5py.File(path, "a") as f:
            for name in rng.choice(names, size=2, replace=False):
                if name not in f:
                    continue
                del f[name]
                if rng.random() < 0.7:
                    f[name] = replacements[rng.integers(len(replacements))]
        try:
            read_statismo(path)
            outcomes["read"] += 1
        except StatismoError as error:
            assert str(error).startswith(f"{path}: ") and "\n" not in str(error)
            outcomes["error"] += 1
    print("random mutations:", outcomes)
    assert outcomes["error"] > 30  # most mutations break the model; the rest touch optional parts
