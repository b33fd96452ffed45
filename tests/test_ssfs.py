"""SSFS solvers (AAA, DD, B), the pose by mutual information, and the ``ssfs`` command line."""
import json

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from shapemodel.camera import Camera, Pose, in_plane_deg, occlusal_pose
from shapemodel.monge import HeightMap, height_map_to_mesh
from shapemodel.pca import PCAShapeModel
from shapemodel.pca2d import TwoDPCAShapeModel
from shapemodel.reflectance import OrenNayar, OrenNayarWolff
from shapemodel.render import read_grayscale, render, write_png16
from shapemodel.sfs import sfs_without_prior
from shapemodel.ssfs import (
    SILHOUETTE_DISTANCE_SD,
    ReconstructionInputError,
    ShapePrior,
    _GridImageModel,
    _levenberg_marquardt,
    estimate_pose,
    fit_prior,
    pose_margin,
    reconstruct,
    surface_disagreement_mm,
    turned_alternatives,
)
from shapemodel.ssfs_cli import ssfs

CAMERA = Camera(fx=500.0, fy=500.0, cx=95.5, cy=95.5, width=192, height=192)
DISTANCE = 35.0
GRID_SHAPE, PIXEL = (36, 36), 0.28


def _crowns(n, rng):
    """Crown-like height maps: an elliptic dome with four cusps and a fissure, parameters drawn."""
    rows, cols = np.mgrid[0:GRID_SHAPE[0], 0:GRID_SHAPE[1]]
    u, v = (cols - 17.5) * PIXEL, (rows - 17.5) * PIXEL
    maps = []
    for _ in range(n):
        width, depth = 5.4 + 0.3 * rng.standard_normal(2)
        height = 6.0 + 0.8 * (1 - (u / width) ** 2 - (v / depth) ** 2)
        # the cusps differ in size (mesial ones larger), as a molar's do: no symmetry of the crown
        for cu, cv, size in ((-1.9, -1.7, 0.9), (1.9, -1.7, 0.6), (-1.9, 1.7, 0.7), (1.9, 1.7, 0.45)):
            a, du, dv = size + 0.15 * rng.standard_normal(), *(0.3 * rng.standard_normal(2))
            height += a * np.exp(-((u - cu - du) ** 2 + (v - cv - dv) ** 2) / 1.2)
        height -= (0.4 + 0.1 * rng.standard_normal()) * np.exp(-(u - 0.3 * rng.standard_normal()) ** 2 / 0.3)
        maps.append(height)
    return np.array(maps)


def _grid(heights):
    return HeightMap(heights=heights, mask=np.ones(GRID_SHAPE, bool), pixel_size=PIXEL,
                     origin=np.array([-17.5 * PIXEL] * 2), axis=np.array([0.0, 0.0, 1.0]), frame=np.eye(3))


@pytest.fixture(scope="module")
def priors():
    training = _crowns(16, np.random.default_rng(0))
    grid = _grid(training[0])
    return {"2dpca": ShapePrior.from_model(TwoDPCAShapeModel(k=10, n_components=6).fit(training), grid),
            "pca": ShapePrior.from_model(PCAShapeModel(n_components=6).fit(training), grid)}


def test_in_plane_deg_inverts_occlusal_pose():
    for angle in (-170.0, -35.0, 0.0, 90.0, 130.0, 180.0):
        assert in_plane_deg(occlusal_pose(DISTANCE, in_plane_deg=angle)) == pytest.approx(angle)
        # a small tilt moves the turn little
        tilted = occlusal_pose(DISTANCE, in_plane_deg=angle, tilt_deg=(4.0, -3.0))
        assert abs((in_plane_deg(tilted) - angle + 180) % 360 - 180) < 0.5


def test_pose_margin_compares_only_turned_finalists():
    chosen = {"energy": 40.0, "in_plane_deg": 170.0}
    near = {"energy": 40.5, "in_plane_deg": -175.0}  # 15 deg away: the same answer
    turned = {"energy": 42.0, "in_plane_deg": 80.0}
    assert pose_margin(chosen, [chosen, near, turned]) == pytest.approx(0.05)
    assert pose_margin(chosen, [chosen, near]) is None


def test_turned_alternatives_measure_how_far_their_surfaces_lie():
    rng = np.random.default_rng(0)
    surface = rng.uniform(-4.0, 4.0, (400, 3))
    assert surface_disagreement_mm(surface, surface) == 0.0
    assert surface_disagreement_mm(surface, surface + [0.0, 0.0, 0.3]) == pytest.approx(0.3, abs=0.05)
    chosen = {"candidate": 0, "energy": 40.0, "in_plane_deg": 10.0, "points": surface}
    same_turned = {"candidate": 1, "energy": 40.8, "in_plane_deg": 100.0, "points": surface[::-1]}
    other = {"candidate": 2, "energy": 41.6, "in_plane_deg": -170.0, "points": surface + [0.0, 0.0, 0.5]}
    far = {"candidate": 3, "energy": 44.0, "in_plane_deg": 190.0, "points": surface + 1.0}  # 10 % worse
    near = {"candidate": 4, "energy": 40.1, "in_plane_deg": 30.0, "points": surface + 1.0}  # not turned
    found = turned_alternatives(chosen, [chosen, same_turned, other, far, near])
    assert [a["candidate"] for a in found] == [1, 2]
    assert found[0]["surface_disagreement_mm"] == 0.0 and found[0]["turn_deg"] == pytest.approx(90.0)
    assert found[1]["surface_disagreement_mm"] > 0.2 and found[1]["energy_gap"] == pytest.approx(0.04)


def test_pose_alignment_recovers_in_plane_rotation_and_shift(priors):
    prior = priors["2dpca"]
    true = occlusal_pose(DISTANCE, in_plane_deg=130.0, shift_mm=(1.2, -0.8), target=prior.reference_point)
    image = render(prior.height_map(), CAMERA, true, OrenNayarWolff(albedo=1000.0), supersample=2).image
    pose, _ = estimate_pose(image / image.max(), CAMERA, prior, DISTANCE, OrenNayarWolff())[0]
    assert abs((in_plane_deg(pose) - 130.0 + 180) % 360 - 180) < 3.0
    np.testing.assert_allclose(pose.apply(prior.reference_point)[:2], [1.2, -0.8], atol=0.15)


@pytest.mark.parametrize("model_type, reflectance", [("2dpca", OrenNayarWolff(sigma=0.3, albedo=1000.0)),
                                                     ("pca", OrenNayar(sigma=0.3, albedo=1000.0))])
def test_ssfs_recovers_known_coefficients(priors, model_type, reflectance):
    prior = priors[model_type]
    true_coefficients = np.array([1.2, -0.8, 0.6, 0.4, -0.5, 0.3])
    truth = prior.height_map(true_coefficients)
    pose = occlusal_pose(DISTANCE, in_plane_deg=-35.0, tilt_deg=(3.0, -2.0), shift_mm=(0.8, 0.5),
                         target=prior.reference_point)
    image = render(truth, CAMERA, pose, reflectance, supersample=2).image
    coefficients, found, albedo, params = fit_prior(image, CAMERA, prior, 1.06 * DISTANCE, reflectance,
                                                    prior_weight=0.01)
    # measured, told a distance 6 % long: coefficients within 0.10 SD, reference point within 0.02 mm
    # sideways and 0.12 mm in depth (the image, not the told distance, settles it)
    assert np.max(np.abs(coefficients - true_coefficients)) < 0.15
    assert np.max(np.abs(prior.heights(coefficients) - truth.heights)) < 0.04
    assert albedo == pytest.approx(1000.0, rel=0.02)
    offset = found.apply(prior.reference_point) - pose.apply(prior.reference_point)
    assert np.max(np.abs(offset[:2])) < 0.05 and abs(offset[2]) < 0.3
    # 6 % is within what a told distance may be off: no contradiction
    assert params["distance_departure"] == pytest.approx(offset[2] / (1.06 * DISTANCE) - 0.06 / 1.06, abs=1e-9)
    assert not params["distance_outside_told"]
    assert params["history"][-1]["level"] == 2 and params["prior_weight"] == 0.01
    assert len(params["robust_scale"]) == 3 and params["n_finalists"] == len(params["finalists"])
    assert not params["pose_ambiguous"]
    with pytest.raises(ValueError, match=r"robust_scale: one value or one per level \(3\), got 2"):
        fit_prior(image, CAMERA, prior, DISTANCE, reflectance, robust_scale=(2.0, 1.0))


@pytest.mark.parametrize("model_type", ["pca", "2dpca"])
def test_coefficient_jacobian_by_the_chain_rule_equals_differences(priors, model_type):
    """The coefficients' Jacobian columns from three pointwise differences and the chain rule are
    those of differencing each coefficient, on a tilted, shifted tooth."""
    prior = priors[model_type]
    truth = prior.height_map(np.array([0.9, -0.5, 0.4]))
    pose = occlusal_pose(DISTANCE, in_plane_deg=20.0, tilt_deg=(4.0, -3.0), shift_mm=(0.5, -0.4),
                         target=prior.reference_point)
    image = render(truth, CAMERA, pose, OrenNayar(sigma=0.3), supersample=2).image
    image = np.asarray(image / image.max(), dtype=np.float64)
    model = _GridImageModel(prior, CAMERA, OrenNayar(sigma=0.3), prior.model.n_components_)
    coefficients = np.array([0.5, -0.2, 0.1, 0.3, 0.0, -0.4])
    gain = 1200.0
    chain = model.coefficient_jacobian(coefficients, pose, gain, image, 6)
    step = 1e-5
    base = model.differences(coefficients, pose, gain, image)
    direct = np.column_stack([(model.differences(coefficients + step * np.eye(6)[j], pose, gain, image) - base) / step
                              for j in range(6)])
    # measured: RMS 3e-4 of the columns' RMS, at most 2.6e-3 of their largest entry (a height step
    # that crosses a pixel's edge of the bilinear sampling)
    error, scale = np.sqrt(np.mean((chain - direct) ** 2)), np.sqrt(np.mean(direct**2))
    assert scale > 0 and error < 1e-3 * scale
    assert np.abs(chain - direct).max() < 1e-2 * np.abs(direct).max()


def test_a_result_contradicting_the_told_distance_is_flagged(priors):
    prior = priors["2dpca"]
    pose = occlusal_pose(DISTANCE, in_plane_deg=-35.0, shift_mm=(0.8, 0.5), target=prior.reference_point)
    image = render(prior.height_map(np.array([1.2, -0.8, 0.6])), CAMERA, pose, OrenNayarWolff(albedo=1000.0),
                   supersample=2).image
    # told 20 % long: the image puts the tooth where it is (measured 0.11 mm off in depth), 17 % short
    # of the told distance, beyond the 10 % it may be off
    _, found, _, params = fit_prior(image, CAMERA, prior, 1.2 * DISTANCE, OrenNayarWolff())
    assert abs(found.apply(prior.reference_point)[2] - DISTANCE) < 0.5
    assert params["distance_departure"] < -0.1 and params["distance_outside_told"]


def test_a_told_distance_is_a_prior_not_an_outlier():
    # an "image" residual wanting x = 0 (saturated beyond 0.1 at robust scale 0.5) and a told x = 5: the
    # plain prior moves x there; counted robustly, it pulls no harder than the image and x stays at 0
    def residuals(x):
        return np.array([4.0 * x[0], x[0] - 5.0])

    args = (residuals, np.zeros(1), np.full(1, -10.0), np.full(1, 10.0), np.full(1, 1e-4), np.zeros(1), 0.5, 50)
    assert _levenberg_marquardt(*args, n_plain=1)[0][0] == pytest.approx(5.0, abs=0.01)
    assert abs(_levenberg_marquardt(*args)[0][0]) < 0.01


def test_ssfs_rejects_a_specular_highlight(priors):
    prior = priors["2dpca"]
    truth = prior.height_map(np.array([1.2, -0.8, 0.6, 0.4, -0.5, 0.3]))
    pose = occlusal_pose(DISTANCE, in_plane_deg=-35.0, tilt_deg=(3.0, -2.0), shift_mm=(0.8, 0.5),
                         target=prior.reference_point)
    image = render(truth, CAMERA, pose, OrenNayarWolff(albedo=1000.0), supersample=2,
                   specular={"strength": 300.0, "exponent": 40.0}).image
    coefficients, _, albedo, _ = fit_prior(image, CAMERA, prior, DISTANCE, OrenNayarWolff(), prior_weight=0.01)
    # measured: heights 0.007 mm RMS, albedo 2 % low, with the scale shrinking 2 -> 1 -> 0.5 noise
    # levels; 0.018 mm and 4 % with the coarse level's scale kept throughout
    assert np.sqrt(np.nanmean((prior.heights(coefficients) - truth.heights) ** 2)) < 0.011
    assert albedo == pytest.approx(1000.0, rel=0.03)


def test_a_crown_symmetric_under_a_quarter_turn_is_flagged_ambiguous():
    rows, cols = np.mgrid[0:GRID_SHAPE[0], 0:GRID_SHAPE[1]]
    u, v = (cols - 17.5) * PIXEL, (rows - 17.5) * PIXEL
    rng = np.random.default_rng(3)
    # domes with four equal cusps: every quarter turn of one is the same surface
    domes = [6.0 + a * (1 - (u**2 + v**2) / 30.0) + b * sum(np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / 1.2)
                                                             for cu in (-1.9, 1.9) for cv in (-1.9, 1.9))
             for a, b in zip(0.8 + 0.1 * rng.standard_normal(12), 0.7 + 0.1 * rng.standard_normal(12))]
    prior = ShapePrior.from_model(PCAShapeModel(n_components=2).fit(np.array(domes)), _grid(domes[0]))
    pose = occlusal_pose(DISTANCE, in_plane_deg=20.0, target=prior.reference_point)
    image = render(prior.height_map(np.array([0.5, -0.5])), CAMERA, pose, OrenNayar(albedo=1000.0), supersample=2).image
    _, _, _, params = fit_prior(image, CAMERA, prior, DISTANCE, OrenNayar())
    assert params["pose_ambiguous"] and params["pose_margin"] < 0.05
    # ... but every quarter turn of it is the same surface: that is settled
    assert params["alternatives"] and not params["surface_ambiguous"]
    assert max(a["surface_disagreement_mm"] for a in params["alternatives"]) < 0.05


def test_b_recovers_a_sphere_cap():
    camera = Camera(fx=600.0, fy=600.0, cx=79.5, cy=79.5, width=160, height=160)
    centre, radius = np.array([0.5, -0.3, 40.0]), 6.0
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    reflectance = OrenNayar(sigma=0.3, albedo=1000.0)
    result = render(sphere, camera, Pose(np.eye(3), centre), reflectance, supersample=2)
    cos_theta = -np.einsum("ijk,ijk->ij", result.normals, camera.rays())
    cap = result.mask & (cos_theta > 0.5)
    mean_z = float(np.mean(result.depth[cap]))
    solved = sfs_without_prior(result.image, camera, cap, mean_z, OrenNayar(sigma=0.3))
    errors = np.linalg.norm(solved.depth.points() - centre, axis=1) - radius
    # measured 0.39 mm RMS (6.5 % of the radius) from a start 1.1 mm RMS away
    assert np.sqrt(np.mean(errors**2)) < 0.5
    assert solved.params["level_pixels"] == [100, 400, 1600]


def test_reconstruct_refuses_bad_input(priors):
    prior = priors["2dpca"]
    image = render(prior.height_map(), CAMERA, occlusal_pose(DISTANCE, target=prior.reference_point),
                   OrenNayarWolff(albedo=1000.0)).image
    with pytest.raises(ReconstructionInputError, match="mask is empty"):
        reconstruct(image, CAMERA, prior, "aaa", DISTANCE, mask=np.zeros(CAMERA.shape, bool))
    low, high = prior.distance_range(CAMERA)
    with pytest.raises(ReconstructionInputError, match=f"distance 500 mm is outside the prior's range {low:.1f}"):
        reconstruct(image, CAMERA, prior, "aaa", 500.0)
    with pytest.raises(ReconstructionInputError, match="method dd: needs a pca prior, the prior is 2dpca"):
        reconstruct(image, CAMERA, prior, "dd", DISTANCE)
    # a "tooth" filling four times the area of the prior's grid at the told distance
    big = render(trimesh.creation.icosphere(subdivisions=4, radius=9.0), CAMERA,
                 Pose(np.eye(3), np.array([0.0, 0.0, 45.0])), OrenNayarWolff(albedo=1000.0)).image
    with pytest.raises(ReconstructionInputError, match="grid covers only"):
        reconstruct(big, CAMERA, prior, "aaa", 60.0)


def _camera_file(path, **change):
    fields = {**CAMERA.to_dict(), **change}
    path.write_text(json.dumps({k: v for k, v in fields.items() if v is not None}))
    return str(path)


def _rendered_by_the_cli(tmp_path, prior):
    """A tooth of the prior rendered by ``dentdb ssfs render``: (camera file, truth, its mesh)."""
    prior.model.save(tmp_path / "p.prior.h5", grid=prior.grid)
    camera = _camera_file(tmp_path / "cam.json")
    (tmp_path / "pose.json").write_text(json.dumps({"distance_mm": DISTANCE, "in_plane_deg": 20,
                                                    "target": prior.reference_point.tolist()}))
    truth = prior.height_map(np.array([0.8, -0.5]))
    mesh = trimesh.Trimesh(truth.points(), height_map_to_mesh(truth).faces)
    mesh.export(tmp_path / "tooth.stl")
    rendered = CliRunner().invoke(ssfs, ["render", str(tmp_path / "tooth.stl"), "--camera", camera, "--pose",
                                         str(tmp_path / "pose.json"), "--out", str(tmp_path / "image.png")])
    assert rendered.exit_code == 0, rendered.output
    return camera, truth, mesh


def test_cli_render_and_reconstruct(tmp_path, priors):
    camera, truth, mesh = _rendered_by_the_cli(tmp_path, priors["2dpca"])
    counts = read_grayscale(tmp_path / "image.png")
    assert counts.max() == 60000 and counts.shape == CAMERA.shape

    runner = CliRunner()
    result = runner.invoke(ssfs, ["reconstruct", str(tmp_path / "image.png"), "--camera", camera, "--prior",
                                  str(tmp_path / "p.prior.h5"), "--method", "aaa", "--distance-mm", "36",
                                  "--out", str(tmp_path / "recon.stl")])
    assert result.exit_code == 0, result.output
    for name in ("recon.stl", "recon.tooth.stl", "recon.npz", "recon.json", "recon.png"):
        assert (tmp_path / name).stat().st_size > 0
    outputs = np.load(tmp_path / "recon.npz")
    assert np.nanmax(np.abs(outputs["heights"] - truth.heights)) < 0.1
    summary = json.loads((tmp_path / "recon.json").read_text())
    assert summary["params"]["method"] == "aaa" and len(summary["coefficients_sd"]) == 6
    tooth = trimesh.load(tmp_path / "recon.tooth.stl")
    assert np.max(np.abs(tooth.bounds - mesh.bounds)) < 0.2


def test_cli_reconstruct_without_a_distance_starts_from_the_silhouette(tmp_path, priors):
    camera, truth, _ = _rendered_by_the_cli(tmp_path, priors["2dpca"])
    result = CliRunner().invoke(ssfs, ["reconstruct", str(tmp_path / "image.png"), "--camera", camera, "--prior",
                                       str(tmp_path / "p.prior.h5"), "--method", "aaa",
                                       "--out", str(tmp_path / "recon.stl")])
    assert result.exit_code == 0, result.output
    params = json.loads((tmp_path / "recon.json").read_text())["params"]
    # the silhouette's distance only starts the depth: a loose prior the coarse level may move
    assert params["distance_sd"] == SILHOUETTE_DISTANCE_SD and params["hold_distance_levels"] == 0, params
    # measured: started at 35.09 mm, solved 34.87 mm (truth 35), heights within 0.016 mm
    assert abs(params["solved_distance_mm"] - DISTANCE) < 0.03 * DISTANCE, params
    heights = np.load(tmp_path / "recon.npz")["heights"]
    assert np.nanmax(np.abs(heights - truth.heights)) < 0.1


def test_cli_bad_input_is_one_line_and_exit_2(tmp_path, priors):
    from PIL import Image

    prior = priors["2dpca"]
    prior.model.save(tmp_path / "p.prior.h5", grid=prior.grid)
    camera = _camera_file(tmp_path / "cam.json")
    image = render(prior.height_map(), CAMERA, occlusal_pose(DISTANCE, target=prior.reference_point),
                   OrenNayarWolff(albedo=1000.0)).image
    write_png16(tmp_path / "image.png", image)
    Image.fromarray(np.zeros(CAMERA.shape + (3,), np.uint8)).save(tmp_path / "rgb.png")
    Image.fromarray(np.zeros(CAMERA.shape, np.uint8)).save(tmp_path / "empty.png")
    no_fx = _camera_file(tmp_path / "no_fx.json", fx=None)
    common = ["--prior", str(tmp_path / "p.prior.h5"), "--out", str(tmp_path / "r.stl")]
    cases = [
        (["rgb.png", "--camera", camera], "rgb.png: not a grayscale image"),
        (["image.png", "--camera", no_fx], "no_fx.json: missing field fx"),
        (["image.png", "--camera", camera, "--mask", str(tmp_path / "empty.png")], "empty.png: the mask is empty"),
        (["image.png", "--camera", camera, "--distance-mm", "2"], "distance 2 mm is outside the prior's range"),
    ]
    runner = CliRunner()
    for arguments, message in cases:
        arguments = [str(tmp_path / arguments[0])] + arguments[1:]
        result = runner.invoke(ssfs, ["reconstruct", *arguments, *common])
        assert result.exit_code == 2, result.output
        assert message in result.output and result.output.strip().count("\n") == 0, result.output
    assert not list(tmp_path.glob("r.*"))
