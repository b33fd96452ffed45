"""Meshes: sub-voxel accuracy against exact surfaces, patient-space placement, topology checks."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy import ndimage
from scipy.spatial.transform import Rotation

from dentdb import labels as L
from dentdb import mesh as mesh_module
from dentdb.mesh import build_meshes, class_means_from_labels, decimate_mesh, fraction_field, mesh_report, taubin_smooth
from dentdb.phantom import make_specimen
from dentdb.volume import Volume

from support import segmented, specimen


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


def test_a_vertex_where_two_surfaces_touch_is_no_manifold_vertex():
    """Two closed boxes sharing one corner: every edge in two faces, yet the shared vertex has two
    fans of faces; split, each box alone is manifold everywhere."""
    first = trimesh.creation.box()
    second = trimesh.creation.box()
    second.apply_translation([1.0, 1.0, 1.0])  # its corner (-0.5, -0.5, -0.5) onto (0.5, 0.5, 0.5)
    touching = trimesh.util.concatenate([first, second])
    touching.merge_vertices()
    assert len(touching.vertices) == 15
    rep = mesh_report(touching)
    assert rep["watertight"] and rep["edge_manifold"] and not rep["vertex_manifold"]
    assert rep["n_components"] == 2
    assert mesh_report(first)["vertex_manifold"]


def test_taubin_smoothing_is_trimeshs_filter():
    """dentdb's Taubin smoothing (an int32-indexed matrix of neighbour means) moves every vertex as
    trimesh's filter_taubin with its equal-weight Laplacian, to rounding."""
    rng = np.random.default_rng(4)
    sphere = trimesh.creation.icosphere(subdivisions=3)
    sphere.vertices = sphere.vertices + rng.normal(0, 0.02, sphere.vertices.shape)
    ours, theirs = sphere.copy(), sphere.copy()
    taubin_smooth(ours, 0.5, 0.52, 10)
    trimesh.smoothing.filter_taubin(theirs, lamb=0.5, nu=0.52, iterations=10)
    assert np.abs(ours.vertices - sphere.vertices).max() > 0.01  # it did smooth
    np.testing.assert_allclose(ours.vertices, theirs.vertices, atol=1e-12)


def test_class_means_sample_a_large_class_evenly(monkeypatch):
    """A class with more interior voxels than CLASS_SAMPLE_VOXELS has its median taken from every
    n-th voxel: within a small share of the noise of the exact median; classes under it exact."""
    sp = make_specimen("bone_block", seed=21, spacing=(0.5, 0.5, 0.5))
    array = sp.volume.array.astype(np.float32)
    exact, exact_sigma = class_means_from_labels(sp.labels, array)
    counts = np.bincount(sp.labels.ravel(), minlength=256)
    monkeypatch.setattr(mesh_module, "CLASS_SAMPLE_VOXELS", int(np.sort(counts)[-3]) // 4)
    sampled, sigma = class_means_from_labels(sp.labels, array)
    present = np.isfinite(exact)
    np.testing.assert_array_equal(np.isfinite(sampled), present)
    assert not np.array_equal(sampled[present], exact[present])  # the large classes were sampled
    assert np.abs(sampled[present] - exact[present]).max() <= 0.05 * exact_sigma
    assert abs(sigma - exact_sigma) <= 0.05 * exact_sigma
    small = counts < mesh_module.CLASS_SAMPLE_VOXELS
    np.testing.assert_array_equal(sampled[small & present], exact[small & present])


def test_bad_inputs_name_the_problem():
    vol, labels, _ = _oblique_ball_volume(n=12)
    with pytest.raises(ValueError, match="labels shape"):
        build_meshes(labels[:-1], None, vol)
    with pytest.raises(ValueError, match="unknown structure"):
        build_meshes(labels, None, vol, {"structures": ("cementum",)})


# ---- on the phantom: meshes of the segmentation against the exact surfaces -------------------

def _surface_errors(meshes, sp, instances, n_samples=10000):
    """Mean and 95th percentile |signed distance| (mm) of every mesh to its exact surface.

    Measured on points spread uniformly over the mesh area (a fixed-seed sample), not on its
    vertices: decimation concentrates vertices where the surface bends, which would weight the
    mean towards those places.
    """
    out, seen = {}, {}
    for name, mesh in meshes.items():
        parts = name.split("/")
        key = (parts[-1], mesh.vertices.tobytes())  # a one-tooth structure is its tooth's part
        if key in seen:
            out[name] = out[seen[key]]
            continue
        seen[key] = name
        structure = "tooth" if parts[-1] == "outer" else parts[-1]
        truth = sp
        if parts[0] == "tooth":
            ids, overlap = np.unique(sp.instances[instances == int(parts[1])], return_counts=True)
            truth = sp.teeth[ids[np.argmax(overlap)] - 1]
        points, _ = trimesh.sample.sample_surface(mesh, n_samples, seed=0)
        d = truth.signed_distance(structure, points)
        out[name] = (float(np.abs(d).mean()), float(np.percentile(np.abs(d), 95)))
    return out


def _check_topology(params, names):
    for name in names:
        rep = params["reports"][name]
        assert rep["watertight"] and rep["edge_manifold"] and rep["vertex_manifold"], (name, rep)
        assert rep["winding_consistent"] and rep["volume"] > 0, (name, rep)


def test_meshes_of_the_default_specimen():

    from dentdb.teeth import split_teeth

    sp, seg = specimen(seed=0), segmented(seed=0)
    instances, teeth, _ = split_teeth(seg.labels, sp.volume)
    meshes, params = build_meshes(seg.labels, instances, sp.volume)
    assert set(meshes) == {f"{g}/{s}" for g in ("structure", "tooth/1")
                           for s in ("enamel", "dentine", "pulp")} | {"tooth/1/outer"}
    _check_topology(params, meshes)
    assert params["reports"]["tooth/1/outer"]["euler_number"] == 2  # a sphere: no holes, no handles
    err = _surface_errors(meshes, sp, instances)
    # measured (mean, p95): outer 0.014/0.037, enamel 0.016/0.047, dentine 0.028/0.065,
    # pulp 0.033/0.083
    limits = {"tooth/1/outer": (0.02, 0.045), "structure/enamel": (0.022, 0.06),
              "structure/dentine": (0.035, 0.08), "structure/pulp": (0.042, 0.1)}
    for name, (mean_max, p95_max) in limits.items():
        assert err[name][0] <= mean_max and err[name][1] <= p95_max, (name, err[name])
    assert params["reports"]["tooth/1/outer"]["volume"] == pytest.approx(
        np.sum(sp.instances == 1) * sp.volume.voxel_volume, rel=0.02)


def test_meshes_of_two_teeth_in_a_bone_block():

    from dentdb.teeth import split_teeth

    kw = {"contact": True, "tooth_types": ("mandibular_premolar", "mandibular_premolar")}
    sp, seg = specimen("bone_block", 0, **kw), segmented("bone_block", 0, **kw)
    instances, _, _ = split_teeth(seg.labels, sp.volume)
    meshes, params = build_meshes(seg.labels, instances, sp.volume,
                                  {"structures": ("bone",), "target_faces": 20000})
    assert sorted(meshes) == ["structure/bone"] + [f"tooth/{k}/{s}" for k in (1, 2)
                                                   for s in ("dentine", "enamel", "outer", "pulp")]
    _check_topology(params, meshes)
    assert all(r["n_faces"] <= 20000 for r in params["reports"].values())
    err = _surface_errors(meshes, sp, instances)
    # measured after decimation to 20k faces (mean): outer 0.024/0.025, enamel 0.019/0.017,
    # pulp 0.036/0.040, bone 0.042 (p95 0.15: its socket walls sit ~0.1 mm into the 0.25 mm PDL)
    for k in (1, 2):
        assert err[f"tooth/{k}/outer"][0] <= 0.03, err
        assert err[f"tooth/{k}/enamel"][0] <= 0.025, err
        assert err[f"tooth/{k}/pulp"][0] <= 0.045, err
    assert err["structure/bone"][0] <= 0.05 and err["structure/bone"][1] <= 0.18, err


def test_render_png(tmp_path):
    import matplotlib.image as mpimg

    from dentdb.render import render_record_png

    sp, seg = specimen(seed=0), segmented(seed=0)
    meshes, _ = build_meshes(seg.labels, sp.instances, sp.volume,
                             {"structures": (), "target_faces": 3000})
    out = render_record_png(sp.volume, seg.labels, meshes, tmp_path / "record.png")
    img = mpimg.imread(out)
    assert img.shape[0] > 300 and img.shape[1] > 900
    rgb = img[..., :3]
    # the overlay colours (enamel green, dentine blue) and the shaded mesh are there
    assert np.sum((rgb[..., 1] > 0.6) & (rgb[..., 0] < 0.5)) > 200
    assert np.sum((rgb[..., 2] > 0.6) & (rgb[..., 0] < 0.5)) > 200


def test_render_command_reads_a_stored_record(tmp_path):
    from click.testing import CliRunner

    from dentdb import store
    from dentdb.render import render_command

    vol, labels, _ = _oblique_ball_volume(n=24)
    instances = (labels > 0).astype(np.uint16)
    meshes, _ = build_meshes(labels, instances, vol)
    db = store.open(tmp_path / "db")
    provenance = {"dentdb_version": "test", "input_hash": "0" * 64, "parameters": {}, "deidentification": {},
                  "time": "2026-01-01T00:00:00+00:00", "series_uid_hash": "r1"}
    db.write_record(store.RecordContent(
        record_id="r1", meta={"subject": "0123456789abcdef"}, provenance=provenance,
        spacing=vol.spacing, origin=vol.origin,
        direction=vol.direction, shape=vol.shape, volume=vol.array, labels=labels,
        instances=instances, meshes=meshes))
    out = tmp_path / "r1.png"
    result = CliRunner().invoke(render_command, ["--db", str(tmp_path / "db"), "r1", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert out.stat().st_size > 10_000


def test_fraction_field_partners_are_the_distance_transforms_nearest_voxels():
    """The sub-voxel field's band and mix partners come from k-d trees of the boundary voxels
    (memory grows with the surface): the band is exactly that of whole-grid distance transforms,
    and every partner across and back is exactly as near as theirs."""
    from dentdb.mesh import _band_partners

    sp = make_specimen("bone_block", seed=21, spacing=(0.5, 0.5, 0.5))
    array = sp.volume.array.astype(np.float32)
    means, sigma = class_means_from_labels(sp.labels, array)
    for codes in (L.BONE_CLASSES, (L.ENAMEL,), (L.PULP,)):
        mask = np.isin(sp.labels, codes)
        dist_in = ndimage.distance_transform_edt(mask)
        dist_out = ndimage.distance_transform_edt(~mask)
        edt_band = np.maximum(dist_in, dist_out) <= 2
        blocks = list(_band_partners(mask, 2))
        b, across, back = (tuple(np.concatenate([block[i][axis] for block in blocks]) for axis in range(3))
                           for i in range(3))
        band = np.zeros(mask.shape, bool)
        band[b] = True
        np.testing.assert_array_equal(band, edt_band)
        d_across = np.sqrt(((np.array(across) - np.array(b)) ** 2).sum(axis=0))
        np.testing.assert_allclose(d_across, np.maximum(dist_in, dist_out)[b])
        assert (mask[across] != mask[b]).all() and (mask[back] == mask[b]).all()
        d_back = np.sqrt(((np.array(back) - np.array(across)) ** 2).sum(axis=0))
        np.testing.assert_allclose(d_back, np.maximum(dist_in, dist_out)[across])
        field = fraction_field(mask, sp.labels, array, means, sigma, band_voxels=2)
        partial = (field > 0) & (field < 1)
        assert partial.any() and band[partial].all()  # a real partial-volume band, and only there


def test_meshes_built_slab_by_slab_are_the_whole_fields_meshes(monkeypatch):
    """The band's fractions are found on the whole mask (its candidates slab by slab, partners by
    k-d trees, ties decided by direction), the field and marching cubes run slab by slab from the
    packed mask and those fractions: slabs of a few planes give the meshes of one slab, the same
    faces and the same vertices in the same order (to float32 rounding of the slabs' offsets)."""
    from dentdb import arrays

    sp = make_specimen("bone_block", seed=21, spacing=(0.5, 0.5, 0.5))
    plane = int(np.prod(sp.labels.shape[1:]))
    for params in ({"per_tooth": False}, {"per_tooth": False, "subvoxel": False}):  # binary: smoothed mask
        with monkeypatch.context() as patch:
            patch.setattr(arrays, "_SLAB_VOXELS", 10 ** 9)  # one slab: the whole field
            whole, whole_params = build_meshes(sp.labels, None, sp.volume, params)
        for planes in (5, 1):  # the binary field's Gaussian reaches 3 planes past a slab of one
            with monkeypatch.context() as patch:
                patch.setattr(arrays, "_SLAB_VOXELS", planes * plane)
                slabs, slab_params = build_meshes(sp.labels, None, sp.volume, params)
            assert sorted(slabs) == sorted(whole) and len(whole) == 4
            for name, mesh in whole.items():
                np.testing.assert_array_equal(slabs[name].faces, mesh.faces)
                np.testing.assert_allclose(slabs[name].vertices, mesh.vertices, atol=1e-5)
                assert slab_params["reports"][name] == pytest.approx(whole_params["reports"][name], rel=1e-7)
                assert slab_params["reports"][name]["watertight"] and slab_params["reports"][name]["vertex_manifold"]


def test_fraction_field_is_the_mask_with_the_bands_fractions_written_in():
    """The band's fractions kept on their own (memory with the surface) and written into slabs of
    the mask give fraction_field's field bit for bit, computed here as it was: every band voxel
    whose mix is usable takes its fraction, every other voxel the mask's value."""
    from dentdb.mesh import _band_fractions, _band_partners

    sp = make_specimen("bone_block", seed=21, spacing=(0.5, 0.5, 0.5))
    array = sp.volume.array.astype(np.float32)
    means, sigma = class_means_from_labels(sp.labels, array)
    for codes in (L.BONE_CLASSES, (L.ENAMEL,), (L.PULP,)):
        mask = np.isin(sp.labels, codes)
        expected = mask.astype(np.float32)
        for b, across, back in _band_partners(mask, 2):
            inside = mask[b]
            consistent = sp.labels[b] == sp.labels[back]
            mu_own, mu_across = means[sp.labels[b]], means[sp.labels[across]]
            mu_in, mu_out = np.where(inside, mu_own, mu_across), np.where(inside, mu_across, mu_own)
            y, contrast = array[b], mu_in - mu_out
            usable = (consistent & np.isfinite(contrast) & (np.abs(contrast) > 4 * sigma)
                      & (y >= np.minimum(mu_in, mu_out) - 3 * sigma) & (y <= np.maximum(mu_in, mu_out) + 3 * sigma))
            frac = (y - mu_out) / np.where(usable, contrast, 1.0)
            frac = np.where(inside, np.clip(frac, 0.55, 1.0), np.clip(frac, 0.0, 0.45))
            expected[b] = np.where(usable, frac, expected[b])
        field = fraction_field(mask, sp.labels, array, means, sigma, band_voxels=2)
        np.testing.assert_array_equal(field, expected)
        band = _band_fractions(mask, sp.labels, array, means, sigma, 2)
        flat = np.concatenate([run[0] for run in band])
        assert len(np.unique(flat)) == len(flat) and all(np.all(np.diff(run[0]) > 0) for run in band)
        assert ((expected.reshape(-1) != mask.reshape(-1)).sum() <= len(flat)
                and np.array_equal(expected.reshape(-1)[flat], np.concatenate([run[1] for run in band])))


def test_structures_meshed_largest_first_come_back_in_the_order_asked_for():
    """Structures are meshed largest first (the biggest one's temporaries then meet no other
    mesh), yet come back in the order asked for, each the mesh it is when meshed on its own."""
    sp = make_specimen("bone_block", seed=21, spacing=(0.5, 0.5, 0.5))
    structures = ("pulp", "enamel", "bone", "dentine")
    meshes, params = build_meshes(sp.labels, None, sp.volume, {"per_tooth": False, "structures": structures})
    assert list(meshes) == list(params["reports"]) == [f"structure/{s}" for s in structures]
    for s in structures:
        alone, _ = build_meshes(sp.labels, None, sp.volume, {"per_tooth": False, "structures": (s,)})
        np.testing.assert_array_equal(meshes[f"structure/{s}"].vertices, alone[f"structure/{s}"].vertices)
        np.testing.assert_array_equal(meshes[f"structure/{s}"].faces, alone[f"structure/{s}"].faces)


def test_debris_labelled_in_either_type_gives_the_same_meshes(monkeypatch):
    """The debris filter labels a mask as uint16 while the pieces are sure to fit
    (``dentdb.arrays.label``), else as int32: the int32 labelling gives the same meshes."""
    from scipy import ndimage

    sp = make_specimen("bone_block", seed=21, spacing=(0.5, 0.5, 0.5))
    params = {"per_tooth": False}
    as_uint16, _ = build_meshes(sp.labels, None, sp.volume, params)
    with monkeypatch.context() as patch:
        patch.setattr(mesh_module, "label", lambda mask: ndimage.label(mask))  # scipy's int32
        as_int32, _ = build_meshes(sp.labels, None, sp.volume, params)
    assert sorted(as_int32) == sorted(as_uint16) and len(as_uint16) == 4
    for name, mesh in as_uint16.items():
        np.testing.assert_array_equal(as_int32[name].vertices, mesh.vertices)
        np.testing.assert_array_equal(as_int32[name].faces, mesh.faces)


def test_a_structure_of_only_degenerate_slivers_is_left_out(tmp_path):
    """A teeth-on-wax specimen through DICOM whose segmentation leaves a pulp piece that marching
    cubes turns into degenerate faces only: that mesh is left out, the others are built (it used
    to stop the whole meshing stage: 'zero-size array to reduction operation maximum')."""
    from dentdb.dicom import discover_series, read_series
    from dentdb.dicom_write import write_ct_series
    from dentdb.segment import segment_volume
    from dentdb.teeth import split_teeth

    sp = make_specimen("teeth_on_wax", seed=9102, spacing=(0.4, 0.4, 0.4))
    write_ct_series(sp.volume, tmp_path / "series")
    volume = read_series(discover_series(tmp_path / "series")[0]).volume
    seg = segment_volume(volume, {})
    instances, _, _ = split_teeth(seg.labels, volume)
    meshes, params = build_meshes(seg.labels, instances, volume)
    assert {"structure/enamel", "structure/dentine", "tooth/1/outer"} <= set(meshes)
    assert all(len(m.faces) > 0 for m in meshes.values())
    _check_topology(params, [n for n in meshes if n.endswith(("outer", "enamel", "dentine"))])


def test_tooth_components_are_scipys_numbering_in_the_smallest_type():
    """split_teeth labels its components as uint16 while their count fits (half the memory of
    scipy's int32 map) and falls back to int32 past 65535 specks; the numbering is scipy's."""
    from dentdb.teeth import _label26

    rng = np.random.default_rng(3)
    few = rng.random((20, 30, 40)) < 0.05
    specks = np.zeros((2, 600, 600), bool)
    specks[0, ::2, ::2] = True  # 90000 isolated voxels
    for tooth, dtype in ((few, np.uint16), (specks, np.int32)):
        comp, _ = _label26(tooth)
        assert comp.dtype == dtype
        np.testing.assert_array_equal(comp, ndimage.label(tooth, structure=np.ones((3, 3, 3)))[0])


def _fused_pair(radius_mm: float, centres_mm: float, pulp_radius_mm: float, spacing: float = 0.2):
    """Two dentine balls whose centres lie ``centres_mm`` apart (fused at a broad neck), each with
    a pulp ball at its centre when ``pulp_radius_mm`` > 0."""
    n, m = (int(np.ceil((extent + 4.0) / spacing)) for extent in (2 * radius_mm + centres_mm, 2 * radius_mm))
    k, j, i = np.meshgrid(*(np.arange(s) * spacing for s in (m, m, n)), indexing="ij")
    labels = np.zeros((m, m, n), np.uint8)
    centres = [n * spacing / 2 + d for d in (-centres_mm / 2, centres_mm / 2)]
    r = [np.sqrt((k - m * spacing / 2) ** 2 + (j - m * spacing / 2) ** 2 + (i - x) ** 2) for x in centres]
    labels[(r[0] < radius_mm) | (r[1] < radius_mm)] = L.DENTINE
    labels[(r[0] < pulp_radius_mm) | (r[1] < pulp_radius_mm)] = L.PULP
    return labels, Volume(np.zeros(labels.shape, np.float32), (spacing,) * 3)


def test_two_teeth_fused_at_a_shallow_saddle_split_at_their_pulp_chambers():
    """Once: two incisors fused at the midline were one tooth (their saddle is shallower than the
    1 mm the distance maxima need); each tooth has its own pulp chamber."""
    from dentdb.teeth import split_teeth

    labels, volume = _fused_pair(3.0, 4.2, 1.0)
    _, teeth, _ = split_teeth(labels, volume)
    assert len(teeth) == 2 and abs(teeth[0]["volume_mm3"] - teeth[1]["volume_mm3"]) < 2.0
    # without the chambers the same shape stays one tooth: the chambers did the split
    labels_without_pulp, _ = _fused_pair(3.0, 4.2, 0.0)
    assert len(split_teeth(labels_without_pulp, volume)[1]) == 1
