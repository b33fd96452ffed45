"""Height maps (Monge patches) against analytic surfaces and a phantom crown."""
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from shapemodel.monge import height_map, height_map_to_mesh, viewing_frame


def ellipsoid_mesh(a, b, c, subdivisions=5):
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return trimesh.Trimesh(sphere.vertices * [a, b, c], sphere.faces, process=False)


def test_ellipsoid_cap_heights_match_the_analytic_surface():
    a, b, c = 5.0, 4.0, 3.0
    hm = height_map(ellipsoid_mesh(a, b, c), shape=(100, 90))
    uv = hm.pixel_uv()
    inside = 1.0 - (uv[..., 0] / a) ** 2 - (uv[..., 1] / b) ** 2
    exact = c * np.sqrt(np.clip(inside, 0.0, None))
    # The grid covers the ellipse's bounding box; only pixels clearly inside the outline must hit.
    assert hm.mask[inside > 0.02].all()
    assert not hm.mask[inside < 0].any()
    error = hm.heights[hm.mask] - exact[hm.mask]
    rms = np.sqrt(np.mean(error ** 2))
    assert rms < 0.05, rms
    assert np.abs(error[inside[hm.mask] > 0.1]).max() < 0.01
    assert hm.pixel_size == pytest.approx(max(2 * a / 90, 2 * b / 100), rel=0.01)


def test_tilted_paraboloid_patch_with_given_grid():
    # z' = k (x'^2 + y'^2) over |x'|,|y'| <= 3 in a frame rotated 30 degrees away from the world.
    k = 0.15
    n = 61
    g = np.linspace(-3.0, 3.0, n)
    x, y = np.meshgrid(g, g)
    local = np.column_stack([x.ravel(), y.ravel(), k * (x.ravel() ** 2 + y.ravel() ** 2)])
    index = np.arange(n * n).reshape(n, n)
    quads = np.column_stack([index[:-1, :-1].ravel(), index[:-1, 1:].ravel(),
                             index[1:, 1:].ravel(), index[1:, :-1].ravel()])
    faces = np.vstack([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    rotation = Rotation.from_euler("xyz", [30.0, -10.0, 20.0], degrees=True).as_matrix()
    offset = np.array([40.0, -25.0, 110.0])  # patient-like coordinates
    mesh = trimesh.Trimesh(local @ rotation.T + offset, faces, process=False)
    axis = rotation[:, 2]
    frame = viewing_frame(axis, u_hint=rotation[:, 0])
    assert np.allclose(frame, rotation, atol=1e-12)
    o = offset @ frame
    hm = height_map(mesh, axis=axis, shape=(50, 50), pixel_size=0.1, origin=o[:2] - 2.45,
                    u_hint=rotation[:, 0])
    assert hm.mask.all()
    uv = hm.pixel_uv() - o[:2]
    exact = o[2] + k * (uv[..., 0] ** 2 + uv[..., 1] ** 2)
    rms = np.sqrt(np.mean((hm.heights - exact) ** 2))
    # The flat-triangle interpolation error of a 0.1 mm grid on curvature 2k is below k h^2 / 4.
    assert rms < 0.05 and rms < 0.15 * 0.1 ** 2, rms


def test_height_map_to_mesh_inverts_the_map():
    hm = height_map(ellipsoid_mesh(5.0, 4.0, 3.0), shape=(40, 40))
    patch = height_map_to_mesh(hm)
    assert len(patch.vertices) == hm.mask.sum()
    assert np.allclose(patch.vertices, hm.points())
    # Normals point up the axis, and re-projecting the patch gives the same heights.
    assert (patch.face_normals[:, 2] > 0).all()
    again = height_map(patch, shape=hm.heights.shape, pixel_size=hm.pixel_size, origin=hm.origin)
    both = again.mask & hm.mask
    assert both.sum() > 0.95 * hm.mask.sum()
    assert np.abs(again.heights[both] - hm.heights[both]).max() < 1e-4


def test_bad_parameters_are_named():
    mesh = ellipsoid_mesh(1.0, 1.0, 1.0, subdivisions=2)
    with pytest.raises(ValueError, match="axis"):
        height_map(mesh, axis=(0, 0, 0))
    with pytest.raises(ValueError, match="shape"):
        height_map(mesh, shape=(1, 10))
    with pytest.raises(ValueError, match="pixel_size"):
        height_map(mesh, pixel_size=-1.0)


def test_phantom_crown_heights_match_the_implicit_surface():
    from dentdb.phantom import sample_tooth_params, tooth_mesh
    from dentdb.phantom.anatomy import tooth_shape

    params = sample_tooth_params("mandibular_molar", np.random.default_rng(3))
    shape = tooth_shape("mandibular_molar", params)
    mesh = tooth_mesh("mandibular_molar", params, voxel_mm=0.25)
    hm = height_map(mesh, shape=(60, 60))
    # Exact heights: first sign change of the implicit surface marching down each pixel's ray
    # (0.05 mm steps), then bisection.
    uv = hm.pixel_uv().reshape(-1, 2)
    def at(z):
        return shape.outer(np.column_stack([uv, np.broadcast_to(z, len(uv))]))
    steps = np.arange(mesh.bounds[1, 2] + 0.5, 0.0, -0.05)
    inside = np.stack([at(z) < 0 for z in steps])
    hit = inside.any(axis=0)
    first = np.argmax(inside, axis=0)
    above, below = steps[np.maximum(first - 1, 0)], steps[first]
    for _ in range(30):
        middle = 0.5 * (above + below)
        outside = at(middle) > 0
        above, below = np.where(outside, middle, above), np.where(outside, below, middle)
    exact = (0.5 * (above + below)).reshape(hm.heights.shape)
    hit = hit.reshape(hm.heights.shape)
    assert (hm.mask != hit).sum() <= 3  # at most a few rim pixels disagree on coverage
    both = hm.mask & hit
    error = hm.heights[both] - exact[both]
    rms = np.sqrt(np.mean(error ** 2))
    assert rms < 0.05, rms
