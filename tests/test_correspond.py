"""Landmark files, automatic landmarks, TPS dense correspondence and the 2D image-to-surface warp."""
import json

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from dentdb.phantom import PARAM_TABLE, sample_tooth_params, tooth_landmarks, tooth_mesh
from dentdb.phantom.anatomy import tooth_shape
from shapemodel.align import apply_transform, transform_mesh
from shapemodel.correspond import correspond, correspond_group, thin_plate_spline, tps_image_to_surface, transfer_points
from shapemodel.landmarks import detect_landmarks, read_landmarks, write_landmarks

MOLAR = "mandibular_molar"
VOXEL = 0.25
LANDMARKS_LPS = {"cusp_mesiobuccal": np.array([12.5, -40.25, 101.0]),
                 "apex, mesial": np.array([-3.0, 0.0, -7.125])}  # a comma inside a label


# ------------------------------------------------------------------------------------------------
# Slicer markups
@pytest.mark.parametrize("suffix", [".mrk.json", ".fcsv"])
@pytest.mark.parametrize("system", ["LPS", "RAS"])
def test_landmark_files_round_trip(tmp_path, suffix, system):
    path = write_landmarks(tmp_path / f"points{suffix}", LANDMARKS_LPS, coordinate_system=system)
    back = read_landmarks(path)
    assert list(back) == list(LANDMARKS_LPS)
    for name in LANDMARKS_LPS:
        assert np.array_equal(back[name], LANDMARKS_LPS[name])
    # what is on disk is in the file's own system: RAS negates x and y
    first = LANDMARKS_LPS["cusp_mesiobuccal"]
    on_disk = first * ([-1, -1, 1] if system == "RAS" else [1, 1, 1])
    text = path.read_text()
    if suffix == ".fcsv":
        assert f"# CoordinateSystem = {system}" in text
        row = [line for line in text.splitlines() if "cusp_mesiobuccal" in line][0].split(",")
        assert np.allclose([float(v) for v in row[1:4]], on_disk)
    else:
        markup = json.loads(text)["markups"][0]
        assert markup["coordinateSystem"] == system
        assert np.allclose(markup["controlPoints"][0]["position"], on_disk)


def test_slicer_written_files_are_read(tmp_path):
    # Slicer 4.x numeric header (0 = RAS), Slicer 5 trailing status columns, no-header legacy file
    old = tmp_path / "old.fcsv"
    old.write_text("# Markups fiducial file version = 4.4\n# CoordinateSystem = 0\n"
                   "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n"
                   "vtkMRMLMarkupsFiducialNode_0,1.5,-2,3,0,0,0,1,1,1,0,F-1,,vtkMRMLScalarVolumeNode1,2,0\n")
    assert np.array_equal(read_landmarks(old)["F-1"], [-1.5, 2.0, 3.0])
    bare = tmp_path / "bare.fcsv"
    bare.write_text("0,1,2,3,0,0,0,1,1,1,0,A,,\n")
    assert np.array_equal(read_landmarks(bare)["A"], [-1.0, -2.0, 3.0])
    doc = {"markups": [{"type": "Fiducial", "coordinateSystem": "RAS", "controlPoints": [
        {"label": "tip", "position": [1.0, 2.0, 3.0], "positionStatus": "defined"},
        {"label": "unplaced", "position": [0.0, 0.0, 0.0], "positionStatus": "undefined"}]},
        {"type": "Fiducial", "coordinateSystem": "LPS", "controlPoints": [
            {"label": "apex", "position": [4.0, 5.0, 6.0]}]}]}
    path = tmp_path / "two.mrk.json"
    path.write_text(json.dumps(doc))
    read = read_landmarks(path)
    assert list(read) == ["tip", "apex"]
    assert np.array_equal(read["tip"], [-1.0, -2.0, 3.0]) and np.array_equal(read["apex"], [4, 5, 6])


def test_bad_landmark_files_name_the_problem(tmp_path):
    doubled = tmp_path / "doubled.fcsv"
    doubled.write_text("# CoordinateSystem = LPS\n0,1,2,3,0,0,0,1,1,1,0,A,,\n1,1,2,3,0,0,0,1,1,1,0,A,,\n")
    with pytest.raises(ValueError, match="doubled.fcsv: duplicate landmark label 'A'"):
        read_landmarks(doubled)
    odd = tmp_path / "odd.mrk.json"
    odd.write_text(json.dumps({"markups": [{"coordinateSystem": "XYZ", "controlPoints": []}]}))
    with pytest.raises(ValueError, match="odd.mrk.json: unknown coordinate system"):
        read_landmarks(odd)
    with pytest.raises(ValueError, match="unknown landmark file type"):
        read_landmarks(tmp_path / "points.txt")


# ------------------------------------------------------------------------------------------------
# Automatic landmarks
@pytest.mark.parametrize("tooth_type", ["mandibular_molar", "maxillary_molar", "maxillary_premolar",
                                        "mandibular_canine", "maxillary_incisor"])
def test_detected_landmarks_match_the_phantom(tooth_type):
    params = sample_tooth_params(tooth_type, np.random.default_rng(2))
    truth = tooth_landmarks(tooth_type, params)
    found = detect_landmarks(tooth_mesh(tooth_type, params, voxel_mm=VOXEL), tooth_type)
    assert set(found) == set(truth)
    errors = {name: np.linalg.norm(found[name] - truth[name]) for name in truth}
    # The phantom's cusp landmark is the top of its cusp sphere; where a taller neighbour's smooth
    # union lifts the surface beside a low cusp, the surface's own maximum sits up to ~0.15 mm away.
    assert max(errors.values()) < 0.2, errors
    assert np.median(list(errors.values())) < 0.02, errors


def test_detection_in_a_patient_frame():
    params = sample_tooth_params(MOLAR, np.random.default_rng(4))
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("zyx", [30, 70, -20], degrees=True).as_matrix()
    pose[:3, 3] = [20.0, -60.0, 95.0]
    mesh = transform_mesh(tooth_mesh(MOLAR, params, voxel_mm=VOXEL), pose)
    found = detect_landmarks(mesh, MOLAR, occlusal_axis=pose[:3, 2], mesial_axis=pose[:3, 0],
                             centre=pose[:3, 3])
    truth = tooth_landmarks(MOLAR, params)
    for name, point in truth.items():
        assert np.linalg.norm(found[name] - apply_transform(pose, point[None])[0]) < 0.1, name


# ------------------------------------------------------------------------------------------------
# Dense correspondence
@pytest.fixture(scope="module")
def population():
    """Mean molar as reference and three molars drawn with known parameters, all auto-landmarked.

    The targets are meshed finer (0.2 mm) than the reference: their marching-cubes surfaces are
    what the correspondence projects onto, and they must be within 0.1 mm of the truth themselves.
    """
    rng = np.random.default_rng(7)
    mean_params = {name: mean for name, (mean, _) in PARAM_TABLE[MOLAR].items()}
    params = [mean_params] + [sample_tooth_params(MOLAR, rng) for _ in range(3)]
    meshes = [tooth_mesh(MOLAR, p, voxel_mm=VOXEL if k == 0 else 0.2) for k, p in enumerate(params)]
    detected = [detect_landmarks(m, MOLAR) for m in meshes]
    return params, meshes, detected


def test_correspondence_on_a_known_population(population):
    params, meshes, detected = population
    reference, targets = meshes[0], meshes[1:]
    group = correspond_group(reference, detected[0], targets, detected[1:])
    assert group.vertices.shape == (3, len(reference.vertices), 3)
    assert np.array_equal(group.faces, reference.faces)
    assert len(group.landmarks) == 10
    reference_truth = tooth_landmarks(MOLAR, params[0])
    for k, p in enumerate(params[1:]):
        mesh = group.mesh(k)
        # every corresponded vertex lies on the true (implicit) surface of its tooth
        distance = np.abs(tooth_shape(MOLAR, p).outer_distance(mesh.vertices))
        assert distance.max() < 0.1, distance.max()
        # the reference's true landmarks land on the target's true landmarks
        truth = tooth_landmarks(MOLAR, p)
        carried = transfer_points(reference, mesh, np.array(list(reference_truth.values())))
        errors = np.linalg.norm(carried - np.array([truth[n] for n in reference_truth]), axis=1)
        assert errors.max() < 0.2, dict(zip(reference_truth, errors.round(3)))
        # a consistent mesh: no triangle turned over
        normals_agree = np.einsum("ij,ij->i", mesh.face_normals, reference.face_normals)
        assert (normals_agree > 0).mean() > 0.99


def test_held_out_landmarks_follow_the_warp(population):
    """Landmarks left out of the spline are still carried within 0.2 mm (crown and cervix)."""
    params, meshes, detected = population
    reference_truth = tooth_landmarks(MOLAR, params[0])
    target_truth = tooth_landmarks(MOLAR, params[1])
    for held_out in ("cusp_distolingual", "cervical_buccal", "cervical_mesial"):
        kept = {n: x for n, x in detected[0].items() if n != held_out}
        mesh = correspond(meshes[0], kept, meshes[1], detected[1])
        carried = transfer_points(meshes[0], mesh, reference_truth[held_out][None])[0]
        assert np.linalg.norm(carried - target_truth[held_out]) < 0.2, held_out
        assert held_out not in mesh.metadata["correspondence"]["landmarks"]


def test_identical_shapes_correspond_to_themselves(population):
    _, meshes, detected = population
    pose = np.eye(4)
    pose[:3, 3] = [0.3, -0.2, 0.1]
    shifted = transform_mesh(meshes[1], pose)
    landmarks = {n: apply_transform(pose, x[None])[0] for n, x in detected[1].items()}
    mesh = correspond(meshes[1], detected[1], shifted, landmarks)
    assert np.abs(mesh.vertices - shifted.vertices).max() < 1e-4
    with pytest.raises(ValueError, match="at least 4"):
        correspond(meshes[1], dict(list(detected[1].items())[:3]), shifted, landmarks)


def test_thin_plate_spline_rejects_coplanar_landmarks():
    flat = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [2, 1, 0]], dtype=float)
    with pytest.raises(ValueError, match="degenerate"):
        thin_plate_spline(flat, flat)


def test_image_pixels_warp_onto_a_surface():
    # Surface z = k (x^2 + y^2) over [-5, 5]^2 mm; the image sees it scaled by 20 px/mm and shifted.
    k, px_per_mm, shift = 0.08, 20.0, np.array([100.0, 120.0])
    g = np.linspace(-5.0, 5.0, 81)
    x, y = np.meshgrid(g, g)
    vertices = np.column_stack([x.ravel(), y.ravel(), k * (x.ravel() ** 2 + y.ravel() ** 2)])
    index = np.arange(81 * 81).reshape(81, 81)
    quads = np.column_stack([index[:-1, :-1].ravel(), index[:-1, 1:].ravel(),
                             index[1:, 1:].ravel(), index[1:, :-1].ravel()])
    surface = trimesh.Trimesh(vertices, np.vstack([quads[:, :3], quads[:, [0, 2, 3]]]),
                              process=False)
    def to_image(xy):
        return xy * px_per_mm + shift
    def exact(xy):
        return np.column_stack([xy, k * (xy ** 2).sum(axis=1)])
    ticks = np.linspace(-4.5, 4.5, 7)
    control_xy = np.array([(a, b) for a in ticks for b in ticks])
    rng = np.random.default_rng(0)
    query_xy = rng.uniform(-4.0, 4.0, (500, 2))
    free = tps_image_to_surface(to_image(control_xy), exact(control_xy), to_image(query_xy))
    assert np.abs(free[:, :2] - query_xy).max() < 1e-9  # the in-plane part is affine: exact
    depth_error = free[:, 2] - exact(query_xy)[:, 2]
    assert np.abs(depth_error).max() < 0.1 and np.sqrt(np.mean(depth_error ** 2)) < 0.02
    projected = tps_image_to_surface(to_image(control_xy), exact(control_xy), to_image(query_xy),
                                     surface=surface)
    assert np.linalg.norm(projected - exact(query_xy), axis=1).max() < 0.05


# ------------------------------------------------------------------------------------------------
# Commands on a database
def test_commands_store_group_results(tmp_path):
    from click.testing import CliRunner

    from dentdb.store import RecordContent
    from dentdb.store import open as open_database
    from shapemodel.cli import align_command, correspond_command, heightmaps_command

    db = open_database(tmp_path / "db")
    rng = np.random.default_rng(21)
    ids, params, poses = [], [], []
    for k in range(3):
        record_id = f"{k + 1:016x}"
        p = sample_tooth_params(MOLAR, rng)
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * 0.6).as_matrix()
        pose[:3, 3] = rng.uniform(-30, 30, 3)
        mesh = transform_mesh(tooth_mesh(MOLAR, p, voxel_mm=0.3), pose)
        db.write_record(RecordContent(
            record_id=record_id, meta={"subject": f"a1b2c3d4e5f6071{k}", "jaw": "lower",
                                       "tooth_types": [MOLAR]},
            provenance={"dentdb_version": "0.1.0", "input_hash": "ab" * 32, "parameters": {},
                        "time": "2026-01-01T00:00:00+00:00", "series_uid_hash": record_id,
                        "deidentification": {"profile": "PS3.15 Basic"}, "source": {"Modality": "CT"}},
            spacing=(0.2, 0.2, 0.2), origin=(0, 0, 0), direction=np.eye(3), shape=(4, 4, 4),
            meshes={"tooth/1/outer": mesh}, teeth=[{"index": 1, "tooth_type": MOLAR}]))
        ids.append(record_id), params.append(p), poses.append(pose)
    db.refresh_catalog()
    common = ["--db", str(tmp_path / "db"), "--group", 'jaw == "lower"', "--n-points", "1500"]
    runner = CliRunner()
    result = runner.invoke(align_command, common + ["--name", "molars"])
    assert result.exit_code == 0, result.output
    arrays, attrs = db.get_result("alignment", "molars")
    assert list(arrays["record_ids"]) == ids and arrays["transforms"].shape == (3, 4, 4)
    assert list(arrays["members"]) == [f"{r}/1" for r in ids] and attrs["tooth_type"] == MOLAR
    assert attrs["params"]["register"]["method"] == "point_to_plane" and attrs["frame"] == "principal"
    # principal frame: z is occlusal; each record's tooth-frame +z lands close to it
    for transform, pose in zip(arrays["transforms"], poses):
        occlusal = (transform @ pose)[:3, 2]
        assert occlusal[2] > np.cos(np.radians(8.0))

    result = runner.invoke(correspond_command, common + ["--name", "molars", "--alignment", "molars"])
    assert result.exit_code == 0, result.output
    arrays, attrs = db.get_result("correspondence", "molars")
    assert arrays["points"].shape[0] == 3 and arrays["faces"].shape[1] == 3
    assert len(arrays["landmark_names"]) == 10 and attrs["alignment"] == "molars"
    transforms = db.get_result("alignment", "molars")[0]["transforms"]
    for k in range(3):
        # back in the tooth frame, the corresponded points lie on the true surface
        to_tooth = np.linalg.inv(transforms[k] @ poses[k])
        points = apply_transform(to_tooth, arrays["points"][k])
        distance = tooth_shape(MOLAR, params[k]).outer_distance(points)
        assert np.abs(distance).max() < 0.15  # 0.3 mm meshes in this quick run

    result = runner.invoke(heightmaps_command, common + ["--name", "crowns", "--alignment", "molars",
                                                         "--shape", "40x50"])
    assert result.exit_code == 0, result.output
    arrays, attrs = db.get_result("heightmaps", "crowns")
    assert arrays["heights"].shape == (3, 40, 50) and arrays["masks"].dtype == bool
    assert np.isfinite(arrays["heights"][arrays["masks"]]).all()
    assert np.isnan(arrays["heights"][~arrays["masks"]]).all()
    assert 0.3 < arrays["masks"].mean() < 1.0 and attrs["params"]["shape"] == [40, 50]

    bad = runner.invoke(heightmaps_command, common + ["--name", "x", "--alignment", "nope"])
    assert bad.exit_code != 0 and "nope" in bad.output


def test_projection_keeps_points_on_their_side_of_a_thin_plate():
    from shapemodel.correspond import project_onto_surface
    from shapemodel.distances import MeshQuery

    plate = trimesh.creation.box(extents=(10.0, 10.0, 0.3)).subdivide().subdivide()
    top = plate.vertices[:, 2] > 0.1
    # top-face points pushed 0.35 mm down: just below the bottom face, whose closest point faces -z
    points = plate.vertices[top] - [0.0, 0.0, 0.35]
    points = points[np.abs(points[:, :2]).max(axis=1) < 4.5]
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    projected, fixes = project_onto_surface(points, normals, MeshQuery(plate))
    assert fixes == len(points)
    assert np.allclose(projected[:, 2], 0.15, atol=1e-5) and np.allclose(projected[:, :2], points[:, :2])
