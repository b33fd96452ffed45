"""Rigid / similarity ICP with moment start, group alignment and surface distances."""
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from dentdb.phantom import sample_tooth_params, tooth_mesh
from shapemodel.align import (
    align_group,
    moment_frame,
    rigid_register,
    rotation_angle_deg,
    similarity_from_points,
    transform_mesh,
)
from shapemodel.distances import surface_distances

TOOTH = "mandibular_molar"


@pytest.fixture(scope="module")
def molar():
    """One phantom molar meshed twice: the source (0.25 mm grid) and the target (0.2 mm grid)."""
    params = sample_tooth_params(TOOTH, np.random.default_rng(0))
    return tooth_mesh(TOOTH, params, voxel_mm=0.25), tooth_mesh(TOOTH, params, voxel_mm=0.2)


def rigid(rotation, translation):
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = translation
    return transform


def pose_errors(estimate, truth, at):
    """Rotation error (deg) and displacement error (mm) at the point `at` of the source."""
    def rotation(t):
        return t[:3, :3] / np.cbrt(np.linalg.det(t[:3, :3]))
    rotation_error = rotation_angle_deg(rotation(estimate) @ rotation(truth).T)
    def moved(t):
        return t[:3, :3] @ at + t[:3, 3]
    return rotation_error, float(np.linalg.norm(moved(estimate) - moved(truth)))


def test_box_surface_moments_are_exact_and_tessellation_free():
    a, b, c = 6.0, 4.0, 2.0
    coarse = trimesh.creation.box(extents=(a, b, c))
    fine = coarse.subdivide().subdivide()
    area = 2 * (a * b + b * c + c * a)
    # faces normal to x sit at +-a/2; the other four faces spread x uniformly (variance a^2/12)
    var_x = (2 * b * c * a ** 2 / 4 + 2 * (a * b + a * c) * a ** 2 / 12) / area
    for mesh in (coarse, fine):
        frame = moment_frame(mesh)
        assert frame.variances[0] == pytest.approx(var_x, rel=1e-12)
        assert abs(frame.axes[0, 0]) == pytest.approx(1.0, abs=1e-12)
        assert frame.weight == pytest.approx(area)
        assert np.allclose(frame.centroid, 0.0, atol=1e-12)


def test_moment_frame_follows_the_shape(molar):
    source, target = molar
    frame = moment_frame(source)
    assert np.linalg.det(frame.axes) == pytest.approx(1.0)
    # a tooth is skewed along its long axis (crown vs roots): the first sign is well determined
    assert abs(frame.skewness[0]) > 0.2
    # tessellation-independent: the two gridings agree
    other = moment_frame(target)
    assert np.allclose(other.centroid, frame.centroid, atol=0.02)
    assert np.degrees(np.arccos(abs(other.axes[:, 0] @ frame.axes[:, 0]))) < 0.5
    # covariant under rigid motion, signs included (deterministic sign resolution)
    rotation = Rotation.from_euler("zyx", [50, -35, 120], degrees=True).as_matrix()
    moved = moment_frame(transform_mesh(source, rigid(rotation, [10.0, -4.0, 7.0])))
    assert np.allclose(moved.axes, rotation @ frame.axes, atol=1e-9)
    assert np.allclose(moved.centroid, rotation @ frame.centroid + [10.0, -4.0, 7.0], atol=1e-9)


@pytest.mark.parametrize("angle", [20.0, 40.0, 60.0])
def test_icp_recovers_known_rigid_transforms(molar, angle):
    source, target = molar
    rng = np.random.default_rng(int(angle))
    axis = rng.normal(size=3)
    truth = rigid(Rotation.from_rotvec(np.radians(angle) * axis / np.linalg.norm(axis)).as_matrix(),
                  rng.uniform(-5.0, 5.0, 3))
    moved_target = transform_mesh(target, truth)
    centroid = moment_frame(source).centroid
    for method in ("point_to_plane", "point_to_point"):
        registration = rigid_register(source, moved_target, method=method)
        rotation_error, translation_error = pose_errors(registration.transform, truth, centroid)
        assert rotation_error < 0.2, (method, rotation_error)
        assert translation_error < 0.02, (method, translation_error)
        assert registration.scale == pytest.approx(1.0, abs=1e-9)
        assert registration.fitness > 0.99 and registration.mean_distance < 0.02
        assert registration.params["method"] == method


def test_moment_start_is_what_makes_large_angles_work(molar):
    source, target = molar
    truth = rigid(Rotation.from_euler("y", 60.0, degrees=True).as_matrix(), [3.0, -2.0, 1.0])
    moved_target = transform_mesh(target, truth)
    centroid = moment_frame(source).centroid
    plain = rigid_register(source, moved_target, init="identity")
    assert pose_errors(plain.transform, truth, centroid)[0] > 10.0  # stuck in a local minimum
    assert plain.mean_distance > 0.5
    started = rigid_register(source, moved_target, init="moments")
    rotation_error, translation_error = pose_errors(started.transform, truth, centroid)
    assert rotation_error < 0.2 and translation_error < 0.02
    assert started.init_candidate.startswith("moments")


def test_similarity_is_an_explicit_choice(molar):
    source, target = molar
    scale = 1.12
    truth = rigid(Rotation.from_euler("xz", [45.0, -30.0], degrees=True).as_matrix(), [1.0, 2.0, 3.0])
    truth[:3, :3] *= scale
    moved_target = transform_mesh(target, truth)
    similarity = rigid_register(source, moved_target, scaling=True)
    assert similarity.scale == pytest.approx(scale, rel=1e-3)
    rotation_error, translation_error = pose_errors(similarity.transform, truth,
                                                    moment_frame(source).centroid)
    assert rotation_error < 0.2 and translation_error < 0.02
    rigid_only = rigid_register(source, moved_target)
    assert rigid_only.scale == pytest.approx(1.0, abs=1e-9)
    assert rigid_only.mean_distance > 10 * similarity.mean_distance


def test_umeyama_closed_form():
    rng = np.random.default_rng(5)
    points = rng.normal(size=(20, 3))
    truth = rigid(Rotation.random(random_state=3).as_matrix(), [1.0, -2.0, 0.5])
    truth[:3, :3] *= 0.7
    moved = points @ truth[:3, :3].T + truth[:3, 3]
    assert np.allclose(similarity_from_points(points, moved, scaling=True), truth, atol=1e-12)
    with pytest.raises(ValueError, match="source_points"):
        similarity_from_points(points[:2], moved[:2])


def test_surface_distances_on_spheres():
    inner = trimesh.creation.icosphere(subdivisions=4, radius=5.0)
    outer = trimesh.creation.icosphere(subdivisions=4, radius=5.3)
    d = surface_distances(inner, outer)
    # flat triangles sit inside the sphere by at most the sagitta (~0.003 mm here)
    assert d.mean == pytest.approx(0.3, abs=0.005) and d.hausdorff == pytest.approx(0.3, abs=0.01)
    shifted = inner.copy()
    shifted.apply_translation([0.4, 0.0, 0.0])
    d = surface_distances(inner, shifted)
    assert d.hausdorff == pytest.approx(0.4, abs=0.01)  # at the two poles on the x axis
    # the mean distance of two unit-offset spheres is d/2 in each direction (|cos| averaged)
    assert d.mean == pytest.approx(0.2, abs=0.01)
    assert d.rms > d.mean


def test_align_group_to_first_and_to_mean():
    rng = np.random.default_rng(11)
    poses, meshes = [], []
    for k in range(3):
        mesh = tooth_mesh(TOOTH, sample_tooth_params(TOOTH, rng), voxel_mm=0.3)
        axis = rng.normal(size=3)
        pose = rigid(Rotation.from_rotvec(np.radians(50.0) * axis / np.linalg.norm(axis)).as_matrix(),
                     rng.uniform(-20, 20, 3))
        poses.append(pose)
        meshes.append(transform_mesh(mesh, pose))
    kwargs = {"n_points": 1500}
    first = align_group(meshes, reference="first", **kwargs)
    mean = align_group(meshes, reference="mean", max_mean_iterations=3, **kwargs)
    assert first.iterations == 0 and mean.iterations >= 1
    for group in (first, mean):
        assert group.transforms.shape == (3, 4, 4)
        # The tooth frames of the (different) teeth end up within a few degrees of each other
        # (the best surface fit of teeth with other root splay is not exactly frame-to-frame; a
        # wrong axis flip or a local minimum would be tens of degrees off).
        for k in range(3):
            relative = group.transforms[k] @ poses[k] @ np.linalg.inv(poses[0])
            assert rotation_angle_deg(relative[:3, :3]) < 8.0
        assert (group.residuals["mean_mm"] < 0.5).all()
    assert first.residuals["mean_mm"][0] < 0.005  # the reference itself
    # the mean shape is closer to the group on average than any single member
    assert mean.residuals["mean_mm"].mean() < first.residuals["mean_mm"].mean()
    assert mean.params["reference"] == "mean" and "register" in mean.params


def test_near_symmetric_tooth_keeps_its_skewness_resolved_axes():
    # A population molar that fits the mean molar about 4% better turned 180 degrees about its long
    # axis (mesial/distal and buccal/lingual swapped) than in its own tooth frame.
    params = {"crown_width": 10.6589, "crown_depth": 9.7851, "crown_height": 6.9785,
              "cusp_height": 2.0805, "root_length": 14.3228, "root_divergence": 17.2898,
              "enamel_thickness": 1.9979, "pulp_scale": 1.1042}
    mean = tooth_mesh(TOOTH, {}, voxel_mm=0.25)
    pose = rigid(Rotation.from_euler("xyz", [25.0, -30.0, 40.0], degrees=True).as_matrix(),
                 [5.0, -3.0, 8.0])
    member = transform_mesh(tooth_mesh(TOOTH, params, voxel_mm=0.25), pose)
    registration = rigid_register(member, mean)
    tooth_frame_error = rotation_angle_deg((registration.transform @ pose)[:3, :3])
    assert tooth_frame_error < 8.0, (tooth_frame_error, registration.init_candidate)


def test_turns_recover_a_start_a_quarter_turn_off(molar):
    # ICP from a start turned 90 degrees about the long axis stays in that local minimum; with
    # `turns` the start's quarter turns are tried too and the right one fits best.
    source, target = molar
    truth = rigid(Rotation.from_euler("xz", [20.0, 70.0], degrees=True).as_matrix(), [4.0, 1.0, -2.0])
    moved_target = transform_mesh(target, truth)
    frame = moment_frame(moved_target)
    quarter = Rotation.from_rotvec(np.radians(90.0) * frame.axes[:, 0]).as_matrix()
    start = rigid(quarter, frame.centroid - quarter @ frame.centroid) @ truth
    centroid = moment_frame(source).centroid
    plain = rigid_register(source, moved_target, init=start)
    assert pose_errors(plain.transform, truth, centroid)[0] > 45.0
    turned = rigid_register(source, moved_target, init=start, turns=True, flip_margin=0.0)
    rotation_error, translation_error = pose_errors(turned.transform, truth, centroid)
    assert rotation_error < 0.5 and translation_error < 0.05, turned.init_candidate
    assert turned.init_candidate.startswith("given+") and turned.params["turns"] is True


def test_group_turns_are_chosen_against_the_mean():
    # The first member's crown is deeper than wide and its roots splay; a member wider than deep
    # with parallel roots fits it best a quarter turn off. Against the group's mean (five more
    # ordinary molars) its own turn fits best.
    first = {"crown_depth": 10.94, "crown_width": 10.52, "root_divergence": 19.89}
    odd = {"crown_depth": 9.31, "crown_width": 11.3, "root_divergence": 1.79}
    rng = np.random.default_rng(0)
    params = [first, odd] + [sample_tooth_params(TOOTH, rng, spread=0.5) for _ in range(5)]
    meshes, poses = [], []
    for p in params:
        pose = rigid(Rotation.from_euler("zx", [rng.uniform(0, 360), rng.normal(0, 4)], degrees=True).as_matrix(),
                     rng.uniform(-10, 10, 3))
        meshes.append(transform_mesh(tooth_mesh(TOOTH, p, voxel_mm=0.6), pose))
        poses.append(pose)

    def turns_deg(group):
        relative = [np.linalg.inv(poses[0]) @ t @ p for t, p in zip(group.transforms, poses)]
        return np.array([abs(np.degrees(np.arctan2(r[1, 0], r[0, 0]))) for r in relative])

    pairwise = align_group(meshes, n_points=800, choose_turns=False)
    assert turns_deg(pairwise)[1] > 45.0  # the failure the turn choice is there for
    chosen = align_group(meshes, n_points=800)
    assert (turns_deg(chosen) < 10.0).all(), turns_deg(chosen)
    assert chosen.residuals["turned"].tolist() == [False, True] + [False] * 5
    assert chosen.params["choose_turns"] is True


def test_moment_start_swaps_long_axes_of_near_isotropic_teeth():
    # A deciduous molar's splayed roots make its mesiodistal extent rival its long axis: here the
    # long axis is the source's first principal axis and the target's second.
    source_params = {"crown_depth": 7.53, "crown_height": 5.33, "crown_width": 8.74, "cusp_height": 1.75,
                     "enamel_thickness": 0.88, "pulp_scale": 1.09, "root_divergence": 26.64, "root_length": 10.45}
    target_params = {"crown_depth": 8.9, "crown_height": 5.15, "crown_width": 9.91, "cusp_height": 1.33,
                     "enamel_thickness": 0.82, "pulp_scale": 1.32, "root_divergence": 24.33, "root_length": 9.17}
    target = tooth_mesh("deciduous_molar", target_params, voxel_mm=0.4)
    pose = rigid(Rotation.from_euler("xz", [90.0, 40.0], degrees=True).as_matrix(), [3.0, -2.0, 5.0])
    source = transform_mesh(tooth_mesh("deciduous_molar", source_params, voxel_mm=0.4), pose)
    assert abs(moment_frame(source).axes[:, 0] @ pose[:3, 2]) > 0.9
    assert abs(moment_frame(target).axes[2, 1]) > 0.9
    registration = rigid_register(source, target, n_points=1500)
    tooth_frame_error = rotation_angle_deg((registration.transform @ pose)[:3, :3])
    assert tooth_frame_error < 10.0, (tooth_frame_error, registration.init_candidate)
    assert "+swap" in registration.init_candidate
