"""Meshes: sub-voxel accuracy against exact surfaces, patient-space placement, topology checks."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy import ndimage
from scipy.spatial.transform import Rotation

from dentdb import labels as L
from dentdb.mesh import build_meshes, decimate_mesh, mesh_report
from dentdb.volume import Volume


def _oblique_ball_volume(radius=2.0, n=40, spacing=(0.2, 0.25, 0.3), noise=30.0, seed=0):
    """Dentine ball with a pulp ball inside, on an oblique, anisotropic, flipped grid.

    The gray values are the exact partial-volume fractions (4^3 supersampling), blurred and noisy,
    so the true surfaces are the two spheres in LPS.
    """
    rng = np.random.default_rng(seed)
    direction = Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix() @ np.diag([1, -1, 1])
    origin = np.array([-31.0, 12.0, 140.0])
    vol = Volume(np.zeros((n, n, n), np.float32), spacing, origin, direction)
    centre = vol.index_to_lps(np.array([(n - 1) / 2 + 0.3] * 3))
    ss = 4
    sub = (np.arange(n * ss) + 0.5) / ss - 0.5
    k, j, i = np.meshgrid(sub, sub, sub, indexing="ij")
    pts = vol.index_to_lps(np.stack([i, j, k], -1).reshape(-1, 3))
    r = np.linalg.norm(pts - centre, axis=1).reshape(k.shape)
    gray = np.where(r < radius, 1500.0, -1000.0)
    gray = np.where(r < 0.45 * radius, 40.0, gray)
    gray = gray.reshape(n, ss, n, ss, n, ss).mean((1, 3, 5))
    gray = ndimage.gaussian_filter(gray, 0.7) + rng.normal(0, noise, gray.shape)
    grid = np.stack(np.meshgrid(*(np.arange(n),) * 3, indexing="ij"), -1)  # k, j, i
    rc = np.linalg.norm(vol.index_to_lps(grid[..., ::-1].reshape(-1, 3)) - centre, axis=1).reshape(n, n, n)
    labels = np.where(rc < radius, L.DENTINE, L.BACKGROUND).astype(np.uint8)
    labels[rc < 0.45 * radius] = L.PULP
    return vol.with_array(gray.astype(np.float32)), labels, centre


def test_meshes_on_an_oblique_grid_sit_on_the_exact_spheres():
    vol, labels, centre = _oblique_ball_volume()
    meshes, params = build_meshes(labels, (labels > 0).astype(np.uint16), vol)
    assert set(meshes) == {"structure/dentine", "structure/pulp", "tooth/1/outer", "tooth/1/dentine",
                           "tooth/1/pulp"}
    for name, radius in (("tooth/1/outer", 2.0), ("structure/pulp", 0.9)):
        d = np.abs(np.linalg.norm(meshes[name].vertices - centre, axis=1) - radius)
        # voxels are 0.2-0.3 mm; the blurred image puts the half-intensity level of the small
        # pulp ball ~0.04 mm inside the true sphere (sigma^2 / R), the rest is sub-voxel noise
        assert d.mean() < (0.025 if radius > 1 else 0.05), (name, d.mean())
        assert np.percentile(d, 95) < (0.04 if radius > 1 else 0.07), (name, np.percentile(d, 95))
        rep = params["reports"][name]
        assert rep["watertight"] and rep["edge_manifold"] and rep["vertex_manifold"]
        assert rep["euler_number"] == 2
        assert rep["volume"] == pytest.approx(4 / 3 * np.pi * radius ** 3, rel=0.15 if radius < 1 else 0.04)
    # the dentine shell has its pulp cavity as a second, inward-facing shell
    dentine = params["reports"]["structure/dentine"]
    assert dentine["n_components"] == 2 and dentine["euler_number"] == 4
    assert dentine["volume"] == pytest.approx(4 / 3 * np.pi * (2.0 ** 3 - 0.9 ** 3), rel=0.04)


def test_subvoxel_field_beats_the_binary_mask():
    vol, labels, centre = _oblique_ball_volume(noise=10.0)
    errors = {}
    for subvoxel in (True, False):
        meshes, _ = build_meshes(labels, None, vol, {"subvoxel": subvoxel, "structures": ("dentine",)})
        outer = max(meshes["structure/dentine"].split(), key=lambda m: m.area)
        errors[subvoxel] = np.percentile(np.abs(np.linalg.norm(outer.vertices - centre, axis=1) - 2.0), 95)
    # the binary mask alone leaves staircase errors that smoothing only partly removes
    assert errors[True] < 0.6 * errors[False], errors


def test_decimation_and_reports():
    vol, labels, _ = _oblique_ball_volume()
    meshes, params = build_meshes(labels, None, vol, {"target_faces": 1500, "structures": ("pulp",)})
    pulp = meshes["structure/pulp"]
    rep = params["reports"]["structure/pulp"]
    assert rep["n_faces"] <= 1500 and rep["watertight"] and rep["vertex_manifold"]
    broken = trimesh.Trimesh(pulp.vertices, pulp.faces[1:], process=False)
    bad = mesh_report(broken)
    assert not bad["watertight"] and bad["euler_number"] == 1
    small = decimate_mesh(pulp, 400)
    assert len(small.faces) <= 400


def test_bad_inputs_name_the_problem():
    vol, labels, _ = _oblique_ball_volume(n=12)
    with pytest.raises(ValueError, match="labels shape"):
        build_meshes(labels[:-1], None, vol)
    with pytest.raises(ValueError, match="unknown structure"):
        build_meshes(labels, None, vol, {"structures": ("cementum",)})
