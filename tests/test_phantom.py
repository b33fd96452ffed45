"""Checks of the synthetic CBCT generator against its own exact geometry (dentdb.phantom)."""
from __future__ import annotations

import csv

import numpy as np
import pytest
from scipy import ndimage

from dentdb import labels as L
from dentdb.dicom import discover_series, read_series
from dentdb.phantom import (
    GRAY_DTYPES,
    PARAM_NAMES,
    PARAM_TABLE,
    generate_population,
    load_truth,
    make_specimen,
    sample_tooth_params,
    tooth_landmarks,
    tooth_mesh,
    tooth_signed_distance,
    write_specimen,
)
from dentdb.phantom.anatomy import tooth_shape

FINE = 0.05  # mm, truth grid for thickness measurements


def _frame_grid(tooth, lo, hi, step=FINE):
    """LPS points of a regular grid laid out in a tooth's frame, shape (nx, ny, nz, 3)."""
    axes = [np.arange(a, b + step / 2, step) for a, b in zip(lo, hi)]
    q = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    return q @ tooth.pose[:3, :3].T + tooth.pose[:3, 3]


@pytest.fixture(scope="module")
def bone_block():
    # coarse voxels: the imaging is not under test here, the truth geometry is
    return make_specimen("bone_block", ("mandibular_premolar",), seed=1, spacing=(0.5, 0.5, 0.5))


@pytest.fixture(scope="module")
def molar_on_wax():
    return make_specimen("teeth_on_wax", ("mandibular_molar",), seed=2, spacing=(0.4, 0.4, 0.4))


def test_pdl_is_quarter_millimetre_in_fine_truth_labels(bone_block):
    tooth = bone_block.teeth[0]
    # a 2 mm slab across the root, well below the alveolar crest, labelled on a 0.05 mm grid
    grid = _frame_grid(tooth, (-4.0, -5.5, -8.0), (4.0, 5.5, -6.0))
    lab, _ = bone_block.truth_labels(grid)
    pdl, bone = lab == L.SOFT_TISSUE, np.isin(lab, L.BONE_CLASSES)
    assert pdl.sum() > 1000
    # the PDL/bone interface lies between face-neighbour voxel pairs; its exact distance from the
    # root surface is the PDL thickness
    inner, outer = [], []
    for axis in range(3):
        a = [slice(None)] * 3
        b = [slice(None)] * 3
        a[axis], b[axis] = slice(0, -1), slice(1, None)
        for p_sl, b_sl in ((a, b), (b, a)):
            hit = pdl[tuple(p_sl)] & bone[tuple(b_sl)]
            inner.append(grid[tuple(p_sl)][hit])
            outer.append(grid[tuple(b_sl)][hit])
    inner, outer = np.concatenate(inner), np.concatenate(outer)
    thickness = 0.5 * (tooth.signed_distance("tooth", inner) + tooth.signed_distance("tooth", outer))
    assert len(thickness) > 1000
    assert np.median(thickness) == pytest.approx(0.25, abs=0.01)
    assert np.percentile(thickness, 5) > 0.22 and np.percentile(thickness, 95) < 0.28
    # every PDL voxel lies between the root surface and 0.25 mm (+ half a voxel) from it
    d = tooth.signed_distance("tooth", grid[pdl])
    assert d.min() > -FINE and d.max() < 0.25 + FINE
    # the specimen's bone distance agrees with the bone labels (sockets cut 0.25 mm around roots)
    rng = np.random.default_rng(0)
    bone_pts = grid[bone][rng.choice(bone.sum(), 2000)]
    assert bone_block.signed_distance("bone", bone_pts).max() < FINE
    d_bone = bone_block.signed_distance("bone", grid[pdl][::20])
    assert d_bone.min() > -FINE and d_bone.max() < 0.25 + FINE


def _enamel_thickness_at(specimen, tooth, point_frame, half=1.2, depth=3.2):
    """Local enamel thickness (mm) at an outer-surface point, from fine truth labels."""
    x, y, z = point_frame
    lo, hi = (x - half, y - half, z - depth), (x + half, y + half, z + 0.3)
    grid = _frame_grid(tooth, lo, hi)
    lab, _ = specimen.truth_labels(grid)
    to_dentine = ndimage.distance_transform_edt(~np.isin(lab, (L.DENTINE, L.PULP)), sampling=FINE)
    enamel = lab == L.ENAMEL
    q = np.stack(np.meshgrid(*[np.arange(a, b + FINE / 2, FINE) for a, b in zip(lo, hi)], indexing="ij"), -1)
    near = enamel & (np.linalg.norm(q - np.asarray(point_frame), axis=-1) < 0.15)
    assert near.any(), "no enamel at the surface point"
    return float(to_dentine[near].max())


@pytest.mark.parametrize("tooth_type,n_cusps", [("mandibular_molar", 4), ("maxillary_premolar", 2),
                                                 ("mandibular_canine", 1)])
def test_enamel_thick_at_cusps_thin_at_cervical_line(molar_on_wax, tooth_type, n_cusps):
    if tooth_type == "mandibular_molar":
        specimen = molar_on_wax
    else:
        specimen = make_specimen("teeth_on_wax", (tooth_type,), seed=7, spacing=(0.6, 0.6, 0.6))
    tooth = specimen.teeth[0]
    marks = tooth_landmarks(tooth.tooth_type, tooth.params)
    cusps = [_enamel_thickness_at(specimen, tooth, marks[n]) for n in marks if n.startswith("cusp_")]
    assert len(cusps) == n_cusps
    assert all(1.5 <= t <= 2.5 for t in cusps), cusps
    # the highest cusp carries the nominal enamel thickness
    assert max(cusps) == pytest.approx(tooth.params["enamel_thickness"], abs=0.1)
    shape = tooth_shape(tooth.tooth_type, tooth.params)
    from dentdb.phantom.anatomy import _surface_along
    cervical = _surface_along(shape.outer, np.array([0.0, 0.0, 0.4]), (0, 1, 0))
    assert _enamel_thickness_at(specimen, tooth, cervical, depth=1.0) < 0.6


def test_population_parameters_have_the_requested_spread():
    rng = np.random.default_rng(11)
    for tooth_type, spread in (("mandibular_molar", 1.0), ("maxillary_incisor", 0.5)):
        draws = [sample_tooth_params(tooth_type, rng, spread) for _ in range(4000)]
        for name in PARAM_NAMES:
            values = np.array([d[name] for d in draws])
            mean, sd = PARAM_TABLE[tooth_type][name]
            assert values.mean() == pytest.approx(mean, abs=4 * spread * sd / np.sqrt(len(values)))
            assert values.std() == pytest.approx(spread * sd, rel=0.06)


def test_named_parameters_are_the_measured_geometry():
    rng = np.random.default_rng(5)
    for tooth_type in ("mandibular_molar", "maxillary_premolar", "mandibular_incisor"):
        params = sample_tooth_params(tooth_type, rng)
        mesh = tooth_mesh(tooth_type, params, voxel_mm=0.15)
        assert mesh.is_watertight
        # above the cervical third, where neck and root no longer widen the outline
        crown = mesh.vertices[mesh.vertices[:, 2] > 0.35 * params["crown_height"]]
        width, depth = np.ptp(crown[:, 0]), np.ptp(crown[:, 1])
        assert width == pytest.approx(params["crown_width"], abs=0.3)
        assert depth == pytest.approx(params["crown_depth"], abs=0.3)
        assert mesh.vertices[:, 2].max() == pytest.approx(params["crown_height"], abs=0.05)
        marks = tooth_landmarks(tooth_type, params)
        apices = [v for n, v in marks.items() if n.startswith("apex")]
        assert min(a[2] for a in apices) == pytest.approx(-params["root_length"], abs=0.1)
        # landmarks lie on the surface
        d = tooth_signed_distance(tooth_type, params, "tooth", np.array(list(marks.values())))
        assert np.abs(d).max() < 0.02


def test_surface_detail_moves_only_the_upper_crown_by_its_sd():
    """Individual surface detail is drawn only when asked (the named parameters' stream is the
    same), moves the surface only above the occlusal table's fade, by about its SD, and the tooth
    stays watertight with its enamel and dentine layers."""
    plain = sample_tooth_params("mandibular_molar", np.random.default_rng(8))
    detailed = sample_tooth_params("mandibular_molar", np.random.default_rng(8), surface_detail_mm=0.1)
    assert {k: detailed[k] for k in PARAM_NAMES} == plain
    assert tooth_shape("mandibular_molar", plain).detail is None
    smooth = tooth_mesh("mandibular_molar", plain, voxel_mm=0.2)
    rough = tooth_mesh("mandibular_molar", detailed, voxel_mm=0.2)
    assert rough.is_watertight and tooth_mesh("mandibular_molar", detailed, "enamel", voxel_mm=0.2).is_watertight
    moved = np.abs(tooth_signed_distance("mandibular_molar", plain, "tooth", rough.vertices, method="implicit"))
    fade_start = plain["crown_height"] - plain["cusp_height"] - 1.0
    below = rough.vertices[:, 2] < fade_start - 0.2
    assert moved[below].max() < 0.03  # measured 0.017 mm: the 0.2 mm marching-cubes grid's own error
    upper = rough.vertices[:, 2] > fade_start + 1.0
    # 24 bumps of SD 0.1 mm over the crown: measured RMS 0.080 mm
    assert 0.03 < np.sqrt(np.mean(moved[upper] ** 2)) < 0.12
    assert abs(rough.volume - smooth.volume) < 0.01 * smooth.volume
    with pytest.raises(ValueError, match="surface_detail_mm"):
        tooth_shape("mandibular_molar", {**plain, "surface_detail_mm": 0.8})


def test_mesh_distance_is_euclidean_where_the_implicit_is_exact():
    params = sample_tooth_params("mandibular_molar", np.random.default_rng(3), spread=0.0)
    tip = tooth_landmarks("mandibular_molar", params)["cusp_mesiolingual"]
    # straight above a cusp tip the nearest surface point is the tip itself
    pts = tip + np.array([[0, 0, 0.3], [0, 0, 1.0], [0, 0, 2.5]])
    d = tooth_signed_distance("mandibular_molar", params, "tooth", pts)
    np.testing.assert_allclose(d, [0.3, 1.0, 2.5], atol=0.01)
    # and below it, inside the enamel, the dentine core is enamel_thickness down
    d = tooth_signed_distance("mandibular_molar", params, "dentine_core", tip[None])
    assert d[0] == pytest.approx(params["enamel_thickness"], abs=0.02)


def test_same_seed_same_bytes_other_seed_other_intensities():
    kw = dict(spacing=(0.5, 0.5, 0.5))
    a = make_specimen(seed=4, **kw)
    b = make_specimen(seed=4, **kw)
    c = make_specimen(seed=5, subject_seed=4, **kw)
    assert a.volume.array.tobytes() == b.volume.array.tobytes()
    assert a.labels.tobytes() == b.labels.tobytes()
    # same subject (teeth), other specimen seed: other class intensities and noise
    assert a.teeth[0].params == c.teeth[0].params
    assert all(a.intensities[k] != c.intensities[k] for k in ("enamel", "dentine", "base"))
    assert not np.array_equal(a.volume.array, c.volume.array)


def test_imaging_levels_and_noise(molar_on_wax):
    v, lab = molar_on_wax.volume.array, molar_on_wax.labels
    inner = ndimage.binary_erosion(lab == L.DENTINE, iterations=2)
    air = ndimage.binary_erosion(lab == L.BACKGROUND, iterations=3)
    assert inner.sum() > 500
    # cupping shifts levels by a few percent; the noise SD stays close to the requested 60
    assert np.median(v[inner]) == pytest.approx(molar_on_wax.intensities["dentine"], rel=0.1)
    assert 45 < np.std(v[air] - ndimage.uniform_filter(v, 5)[air]) < 75
    assert v[lab == L.ENAMEL].mean() > v[inner].mean() > v[lab == L.BASE].mean() > v[air].mean()


def test_dicom_round_trip_geometry(tmp_path):
    import pydicom
    import SimpleITK as sitk

    rot = np.array([[0.8, -0.6, 0.0], [0.6, 0.8, 0.0], [0.0, 0.0, 1.0]])
    sp = make_specimen(seed=6, spacing=(0.5, 0.4, 0.6), direction=rot, noise_sigma=40.0)
    written = write_specimen(sp, tmp_path)
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(reader.GetGDCMSeriesFileNames(str(written["series_dir"])))
    img = reader.Execute()
    np.testing.assert_allclose(img.GetOrigin(), sp.volume.origin, atol=1e-6)
    np.testing.assert_allclose(img.GetSpacing(), sp.volume.spacing, atol=1e-6)
    np.testing.assert_allclose(np.reshape(img.GetDirection(), (3, 3)), rot, atol=1e-6)
    assert np.abs(sitk.GetArrayFromImage(img) - sp.volume.array).max() <= 0.5 + 1e-3
    ds = pydicom.dcmread(written["files"][0])
    assert ds.SOPClassUID == "1.2.840.10008.5.1.4.1.1.2"
    assert str(ds.PatientName) == sp.subject["PatientName"] and ds.PatientID == sp.subject["PatientID"]
    assert ds.PatientSex == sp.subject["gender"] and ds.SeriesInstanceUID == written["series_uid"]
    truth = load_truth(written["truth_dir"])
    assert truth["labels"].shape == sp.volume.shape
    np.testing.assert_allclose(truth["affine"], sp.volume.affine)
    lm = np.array(truth["teeth"][0]["landmarks"]["cusp_mesiolingual"])
    np.testing.assert_allclose(lm, sp.teeth[0].landmarks["cusp_mesiolingual"])
    # no truth file inside the series folder
    assert all(p.parent == written["series_dir"] for p in written["files"])
    assert sorted(p.name for p in written["series_dir"].iterdir()) == sorted(p.name for p in written["files"])


def test_population_manifest(tmp_path):
    manifest = generate_population(tmp_path, 2, seed=3, kinds=("teeth_on_wax", "mold"),
                                   tooth_types=("mandibular_premolar", "mandibular_molar"),
                                   spacing=(0.6, 0.6, 0.6), progress=False, noise_sigma=50.0)
    rows = list(csv.DictReader(open(manifest)))
    assert [r["specimen_kind"] for r in rows] == ["teeth_on_wax", "mold", "mold"]
    assert rows[1]["subject"] == rows[2]["subject"] and {rows[1]["repair"], rows[2]["repair"]} == {"pre", "post"}
    for r in rows:
        assert (tmp_path / r["folder"]).is_dir() and len(r["series_uid"]) > 10
        assert all(t for t in r["tooth_types"].split(";"))
    pre, post = (load_truth(tmp_path / "truth" / r["folder"]) for r in rows[1:])
    assert pre["teeth"][0]["params"] == post["teeth"][0]["params"]


def test_mold_pre_post_alignment_and_stone_only():
    kw = dict(tooth_types=("mandibular_premolar", "mandibular_molar", "mandibular_molar"), subject_seed=9,
              spacing=(0.6, 0.6, 0.6))
    pre = make_specimen("mold", seed=1, repair="pre", **kw)
    post = make_specimen("mold", seed=2, repair="post", **kw)
    assert set(np.unique(pre.labels)) == {L.BACKGROUND, L.STONE}
    assert set(np.unique(pre.instances)) == {0, 1, 2, 3}
    # post-repair teeth keep a fifth of the pre-repair offsets from the ideal arch curve
    def offsets(sp):
        return sp.scene.arch.coordinates(np.array([t.pose[:3, 3] for t in sp.teeth]))[0]
    assert np.abs(offsets(pre)).max() > 0.2
    np.testing.assert_allclose(offsets(post), 0.2 * offsets(pre), atol=0.01)
    assert abs(pre.intensities["enamel"] - pre.intensities["stone"]) < 400


def test_contact_and_metal():
    sp = make_specimen("bone_block", ("mandibular_molar", "mandibular_molar"), seed=3, contact=True,
                       metal="bracket", spacing=(0.4, 0.4, 0.4))
    a = sp.instances == 1
    b = sp.instances == 2
    # touching crowns: instance 1 has face neighbours in instance 2
    assert (ndimage.binary_dilation(a) & b).sum() >= 10
    metal = sp.labels == L.METAL
    assert metal.sum() > 100
    assert sp.volume.array[metal].mean() > 5000
    # gap between the two surfaces from exact distances: the crowns overlap by 0.15 mm
    verts = sp.teeth[1].mesh("tooth", voxel_mm=0.3).vertices
    assert sp.teeth[0].signed_distance("tooth", verts).min() == pytest.approx(-0.15, abs=0.04)


def test_bad_input_messages():
    with pytest.raises(ValueError, match="kind"):
        make_specimen("skull")
    with pytest.raises(ValueError, match="tooth type"):
        make_specimen(tooth_types=("wisdom",))
    with pytest.raises(ValueError, match="spacing"):
        make_specimen(spacing=(0.2, 0, 0.2))
    with pytest.raises(ValueError, match="right-handed"):
        make_specimen(direction=np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="crown_wdth"):
        tooth_mesh("mandibular_molar", {"crown_wdth": 3.0})


def test_cli_generate_and_preview(tmp_path):
    from click.testing import CliRunner

    from dentdb.phantom.cli import phantom

    runner = CliRunner()
    out = tmp_path / "pop"
    result = runner.invoke(phantom, ["generate", str(out), "--n", "1", "--kind", "teeth_on_wax",
                                     "--tooth", "mandibular_incisor", "--spacing", "0.6"])
    assert result.exit_code == 0, result.output
    row = next(csv.DictReader(open(out / "manifest.csv")))
    png = tmp_path / "p.png"
    result = runner.invoke(phantom, ["preview", str(out / row["folder"]), "--out", str(png)])
    assert result.exit_code == 0, result.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    result = runner.invoke(phantom, ["preview", str(tmp_path)])
    assert result.exit_code != 0 and "truth" in result.output


def test_scanner_cupping_rings_streaks_psf():
    from dentdb.phantom.imaging import apply_scanner

    shape, spacing = (8, 101, 101), (0.2, 0.2, 0.2)
    kw = dict(psf_fwhm_mm=0.0, noise_sigma=0.0, trabecular_fraction=None, trabecular_value=400.0)
    flat = apply_scanner(np.full(shape, 1000.0, np.float32), spacing, np.random.default_rng(0),
                         cupping=0.05, ring=False, **kw)
    # attenuation (gray + 1000) 5 % low on the rotation axis, untouched at the field's corners
    assert flat[4, 50, 50] == pytest.approx(900.0, abs=0.5)
    assert flat[4, 0, 0] == pytest.approx(1000.0, abs=0.5)
    rings = apply_scanner(np.zeros(shape, np.float32), spacing, np.random.default_rng(1),
                          cupping=0.0, ring=True, **kw)
    assert np.ptp(rings) > 10 and np.allclose(rings[0], rings[-1])  # same rings in every slice
    metal = np.zeros(shape, bool)
    metal[:, 48:53, 48:53] = True
    streaks = apply_scanner(np.zeros(shape, np.float32), spacing, np.random.default_rng(2), cupping=0.0,
                            ring=False, metal_mask=metal, **kw)
    assert np.abs(streaks[:, 50, 80]).max() > 0 and np.percentile(np.abs(streaks), 99) > 50
    point = np.zeros(shape, np.float32)
    point[4, 50, 50] = 1.0
    blurred = apply_scanner(point, spacing, np.random.default_rng(3), cupping=0.0, ring=False,
                            **{**kw, "psf_fwhm_mm": 0.4})
    # half maximum 0.2 mm (one voxel) from the centre along a row
    profile = blurred[4, 50] / blurred[4, 50, 50]
    assert 0.3 < profile[51] < 0.7 and profile[52] < 0.15


def test_populations_written_into_one_folder_share_its_manifest(tmp_path):
    import csv

    first = generate_population(tmp_path, 1, seed=5, kinds=("teeth_on_wax",), spacing=(0.6,) * 3)
    second = generate_population(tmp_path, 1, seed=6, kinds=("teeth_on_wax",), spacing=(0.6,) * 3)
    assert first == second
    rows = list(csv.DictReader(open(second, newline="")))
    folders = sorted(p.name for p in tmp_path.iterdir() if p.is_dir() and p.name != "truth")
    assert sorted(r["folder"] for r in rows) == folders and len(folders) == 2
    again = generate_population(tmp_path, 1, seed=6, kinds=("teeth_on_wax",), spacing=(0.6,) * 3)
    assert len(list(csv.DictReader(open(again, newline="")))) == 2  # rewritten, not repeated
    foreign = tmp_path / "other"
    foreign.mkdir()
    (foreign / "manifest.csv").write_text("folder,notes\nx,y\n")
    with pytest.raises(ValueError, match="other columns than a phantom manifest"):
        generate_population(foreign, 1, seed=7, kinds=("teeth_on_wax",), spacing=(0.6,) * 3)


def test_population_with_random_scanners(tmp_path):
    """Each series its own scanner (gain/offset, storage, noise, voxels, metal), recorded in its truth."""
    generate_population(tmp_path, 2, seed=4, kinds=("teeth_on_wax",), random_scanner=(0.5, 0.6),
                        progress=False)
    args = [load_truth(d)["params"]["arguments"] for d in sorted((tmp_path / "truth").iterdir())]
    assert len(args) == 2 and len({a["gain"] for a in args}) == 2 and len({a["offset"] for a in args}) == 2
    for a in args:
        assert 0.3 <= a["gain"] <= 3.0 and 20.0 <= a["noise_sigma"] <= 150.0
        assert all(0.5 <= s <= 0.6 for s in a["spacing"]) and a["gray_dtype"] in GRAY_DTYPES
    # the series is written with the drawn gray scale: its air is far from -1000 HU unless the draw says so
    first = sorted(p for p in tmp_path.iterdir() if p.is_dir() and p.name != "truth")[0]
    volume = read_series(discover_series(first)[0]).volume
    air = float(np.median(volume.array[0]))
    assert abs(air - (args[0]["gain"] * -1000.0 + args[0]["offset"])) < 0.1 * args[0]["gain"] * 1000.0 + 50.0
