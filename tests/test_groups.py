"""Group commands on multi-tooth records: teeth chosen by type, members named record/tooth,
exit statuses, progress bars, and landmark detection on randomised phantom teeth."""
import warnings

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from dentdb.phantom import sample_tooth_params, tooth_landmarks, tooth_mesh
from dentdb.phantom.anatomy import tooth_shape
from dentdb.store import RecordContent
from dentdb.store import open as open_database
from shapemodel import cli as group_cli
from shapemodel.align import apply_transform, rigid_register, rotation_angle_deg, transform_mesh
from shapemodel.distances import surface_distances
from shapemodel.landmarks import MissingLandmarksWarning, detect_landmarks, expected_landmarks, match_names

MOLAR, PREMOLAR, INCISOR = "mandibular_molar", "mandibular_premolar", "mandibular_incisor"
#: Teeth of each record, in Record.teeth order: a bone block's row plus an incisor.
ROW = (PREMOLAR, MOLAR, INCISOR, PREMOLAR)
#: Same-type teeth after alignment: mean and Hausdorff surface distance to the reference (mm);
#: phantom molars whose roots splay 10 degrees apart (2.5 SD) differ by 4.4 mm at the apices.
MEAN_LIMIT_MM, HAUSDORFF_LIMIT_MM = 0.6, 5.0


def _pose(rng, angle_deg, shift_mm):
    pose = np.eye(4)
    axis = rng.normal(size=3)
    pose[:3, :3] = Rotation.from_rotvec(np.radians(angle_deg) * axis / np.linalg.norm(axis)).as_matrix()
    pose[:3, 3] = rng.uniform(-shift_mm, shift_mm, 3)
    return pose


def _write_record(db, record_id, types, rng, drop_mesh=None, landmarks_of=None, typed_as=None):
    """A record holding `types` in a row, each tooth posed on its own, catalogued as `typed_as`
    (default: `types`); returns truth per tooth."""
    meshes, teeth, landmarks, truth = {}, [], {}, {}
    for k, tooth_type in enumerate(types, start=1):
        params = sample_tooth_params(tooth_type, rng)
        pose = _pose(rng, 40.0, 5.0)
        pose[0, 3] += 12.0 * k  # a row along x, as in a bone block
        if (record_id, k) != drop_mesh:
            meshes[f"tooth/{k}/outer"] = transform_mesh(tooth_mesh(tooth_type, params, voxel_mm=0.3), pose)
        teeth.append({"index": k, "tooth_type": (typed_as or types)[k - 1]})
        if tooth_type == landmarks_of:
            for name, point in tooth_landmarks(tooth_type, params).items():
                landmarks[f"{k}/{name}"] = apply_transform(pose, point[None])[0]
        truth[k] = (tooth_type, params, pose)
    db.write_record(RecordContent(
        record_id=record_id, meta={"subject": record_id[::-1], "jaw": "lower",
                                   "tooth_types": list(typed_as or types)},
        provenance={"dentdb_version": "0.1.0", "input_hash": "ab" * 32, "parameters": {},
                    "time": "2026-01-01T00:00:00+00:00", "series_uid_hash": record_id,
                    "deidentification": {"profile": "PS3.15 Basic"}, "source": {"Modality": "CT"}},
        spacing=(0.2, 0.2, 0.2), origin=(0, 0, 0), direction=np.eye(3), shape=(4, 4, 4),
        meshes=meshes, teeth=teeth, landmarks=landmarks))
    return truth


def run(command, root, *args):
    return CliRunner().invoke(command, ["--db", str(root), "--n-points", "1500", *args])


@pytest.fixture(scope="module")
def database(tmp_path_factory):
    """Two records of four teeth (premolar, molar, incisor, premolar) and a molar-only record, the
    premolars with their true landmarks as '<k>/<name>'; the molars and the premolars aligned
    (alignment/molars with progress bars shown at once, alignment/premolars)."""
    root = tmp_path_factory.mktemp("groups") / "db"
    db = open_database(root)
    rng = np.random.default_rng(1207)
    truth = {}
    for n in range(2):
        record_id = f"{n + 1:016x}"
        truth[record_id] = _write_record(db, record_id, ROW, rng, landmarks_of=PREMOLAR)
    truth[f"{9:016x}"] = _write_record(db, f"{9:016x}", (MOLAR,), rng)
    db.refresh_catalog()
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(group_cli, "PROGRESS_DELAY_S", 0.0)
        aligned = {"molars": run(group_cli.align_command, root, "--group",
                                 f'tooth_type == "{MOLAR}"', "--name", "molars"),
                   "premolars": run(group_cli.align_command, root, "--group", 'jaw == "lower"',
                                    "--tooth-type", PREMOLAR, "--name", "premolars", "--quiet")}
    return root, db, truth, aligned


def test_a_filter_on_molars_aligns_the_molars_of_multi_tooth_records(database):
    root, db, truth, aligned = database
    result = aligned["molars"]
    assert result.exit_code == 0, result.output
    arrays, attrs = db.get_result("alignment", "molars")
    expected = [f"{r}/{k}" for r in sorted(truth) for k, (t, _, _) in truth[r].items() if t == MOLAR]
    assert list(arrays["members"]) == expected  # tooth 2 of the row records, tooth 1 of the last
    assert list(arrays["teeth"]) == [2, 2, 1] and attrs["tooth_type"] == MOLAR
    assert list(arrays["record_ids"]) == [m.split("/")[0] for m in expected]
    # same-type teeth align closely (an incisor among molars was 10.6 mm off, issue 12)
    assert (arrays["mean_mm"] < MEAN_LIMIT_MM).all() and (arrays["hausdorff_mm"] < HAUSDORFF_LIMIT_MM).all()
    # and in one orientation: each molar's own tooth frame lands within a few degrees of the
    # others' (teeth of other root splay fit best slightly tilted: 5.3 and 9.6 degrees here)
    poses = [truth[m.split("/")[0]][int(m.split("/")[1])][2] for m in expected]
    frames = [t @ p for t, p in zip(arrays["transforms"], poses)]
    for frame in frames[1:]:
        assert rotation_angle_deg(frame[:3, :3] @ frames[0][:3, :3].T) < 12.0
    # what the old selection did: an incisor registered onto the same reference is far off
    incisor = db.record(expected[0].split("/")[0]).mesh("tooth/3/outer")
    reference = trimesh.Trimesh(arrays["reference_vertices"], arrays["reference_faces"])
    moved = transform_mesh(incisor, rigid_register(incisor, reference, n_points=800).transform)
    distances = surface_distances(moved, reference)  # measured: 1.93 mm mean, 7.7 mm Hausdorff
    assert distances.mean > 3 * arrays["mean_mm"].max() and distances.hausdorff > HAUSDORFF_LIMIT_MM
    # a progress bar per member on stderr, none on stdout
    assert "align: 100%" in result.stderr and "3/3" in result.stderr and "tooth" in result.stderr
    assert "%" not in result.stdout and "%" not in aligned["premolars"].stderr  # --quiet


def test_tooth_type_option_takes_every_tooth_of_the_type(database):
    root, db, truth, aligned = database
    assert aligned["premolars"].exit_code == 0, aligned["premolars"].output
    alignment, attrs = db.get_result("alignment", "premolars")
    members = [f"{r}/{k}" for r in sorted(truth)[:2] for k in (1, 4)]
    assert list(alignment["members"]) == members and attrs["tooth_type"] == PREMOLAR
    assert (alignment["mean_mm"] < MEAN_LIMIT_MM).all()
    assert (alignment["hausdorff_mm"] < HAUSDORFF_LIMIT_MM).all()
    result = run(group_cli.heightmaps_command, root, "--group", f'tooth_type == "{PREMOLAR}"',
                 "--alignment", "premolars", "--name", "premolar_crowns", "--min-height", "0",
                 "--shape", "30x30")
    assert result.exit_code == 0, result.output
    arrays, attrs = db.get_result("heightmaps", "premolar_crowns")
    assert list(arrays["members"]) == members and arrays["heights"].shape == (4, 30, 30)
    assert attrs["alignment"] == "premolars"


def test_given_landmarks_per_tooth_and_a_warning_for_the_ones_left_out(database, tmp_path):
    """Premolar landmarks stored as '<k>/<name>' with the records; one premolar's file copy lacks
    a cusp: the correspondence says it uses 6 of 7 and which member lacks the seventh."""
    from shapemodel.landmarks import write_landmarks

    root, db, truth, _ = database
    common = ["--group", f'tooth_type == "{PREMOLAR}"', "--name", "premolars",
              "--alignment", "premolars"]
    result = run(group_cli.correspond_command, root, *common, "--landmarks", "record")
    assert result.exit_code == 0, result.output
    assert "warning" not in result.stderr
    arrays, attrs = db.get_result("correspondence", "premolars")
    assert len(arrays["landmark_names"]) == 7 and attrs["landmark_source"] == "record"
    alignment, _ = db.get_result("alignment", "premolars")
    for k, member in enumerate(arrays["members"]):
        record_id, tooth = member.split("/")
        tooth_type, params, pose = truth[record_id][int(tooth)]
        # back in the tooth frame, the corresponded points lie on the true surface
        points = apply_transform(np.linalg.inv(alignment["transforms"][k] @ pose), arrays["points"][k])
        assert np.abs(tooth_shape(tooth_type, params).outer_distance(points)).max() < 0.15

    first = sorted(truth)[0]
    for record_id in sorted(truth)[:2]:
        marks = dict(db.record(record_id).landmarks)
        if record_id == first:
            del marks["4/cusp_lingual"]
        write_landmarks(tmp_path / f"{record_id}.mrk.json", marks)
    result = run(group_cli.correspond_command, root, *common, "--landmarks", str(tmp_path),
                 "--n-refine", "0")
    assert result.exit_code == 0, result.output
    assert (f"correspondence uses 6 of the 7 landmarks given, those every member has; left out: "
            f"cusp_lingual (missing on {first}/4)") in result.stderr
    assert len(db.get_result("correspondence", "premolars")[0]["landmark_names"]) == 6


def test_bad_input_exits_2_with_one_line(database):
    root, db, _, _ = database
    cases = {
        ("--group", 'jaw == "lower"'): "give --tooth-type",  # records of four types
        ("--group", f'tooth_type in ["{MOLAR}", "{PREMOLAR}"]'): "a group is one tooth type",
        ("--group", 'jaw == "lower"', "--tooth-type", "maxillary_canine"): "none has a maxillary_canine",
        ("--group", 'jaw == "upper"'): "no record matches",
        ("--group", 'jaw = "lower"'): "--group",
        ("--group", 'jaw == "lower"', "--tooth-type", "molar"): "Invalid value for '--tooth-type'",
        ("--group", f'tooth_type == "{INCISOR}"', "--tooth-type", INCISOR,
         "--alignment", "molars"): "aligned mandibular_molar outer surfaces, not mandibular_incisor",
    }
    for args, message in cases.items():
        result = run(group_cli.heightmaps_command, root, *args, "--name", "x")
        assert result.exit_code == 2, (args, result.output)
        assert message in result.output, (args, result.output)
        assert "Traceback" not in result.output and result.output.count("Error") == 1
    assert "x" not in db.list_results("heightmaps")


def test_a_member_without_its_mesh_is_left_out_with_exit_1(tmp_path):
    """Four one-molar records: one without its mesh (left out, exit 1), one whose 'molar' is an
    incisor (a wrong tooth split or type at ingest: aligned, and reported far off)."""
    db = open_database(tmp_path / "db")
    rng = np.random.default_rng(33)
    ids = [f"{n + 1:016x}" for n in range(4)]
    for record_id in ids[:3]:
        _write_record(db, record_id, (MOLAR,), rng, drop_mesh=(ids[1], 1))
    _write_record(db, ids[3], (INCISOR,), rng, typed_as=(MOLAR,))
    db.refresh_catalog()
    result = run(group_cli.align_command, tmp_path / "db", "--group", f'tooth_type == "{MOLAR}"',
                 "--name", "molars")
    assert result.exit_code == 1, result.output
    assert f"warning: {ids[1]}/1: no mesh tooth/1/outer; left out" in result.stderr
    arrays, attrs = db.get_result("alignment", "molars")
    assert list(arrays["members"]) == [f"{ids[0]}/1", f"{ids[2]}/1", f"{ids[3]}/1"]
    assert attrs["left_out"] == [[f"{ids[1]}/1", "no mesh tooth/1/outer"]]
    far = arrays["mean_mm"][2]
    assert far > group_cli.FAR_FROM_REFERENCE_MM > arrays["mean_mm"][1]
    assert (f"1 of 3 members lie more than {group_cli.FAR_FROM_REFERENCE_MM} mm (mean surface "
            f"distance) from the reference {ids[0]}/1: {ids[3]}/1 {far:.2f} mm") in result.stderr


# ------------------------------------------------------------------------------------------------
# Landmark detection on randomised teeth
@pytest.mark.parametrize("tooth_type, seed", [(MOLAR, 5101), (PREMOLAR, 5102),
                                             ("maxillary_premolar", 5103), ("maxillary_molar", 5104)])
def test_detection_never_fails_and_names_what_it_finds_right(tooth_type, seed):
    """Five random teeth per type (seeds never used for tuning), each tilted 4 degrees and turned
    up to 15 degrees about its axis, as in an aligned group: no error, every landmark found is
    the right one (a wrong name is >= 2 mm off: neighbouring cusps are that far apart), and a
    warning names exactly the ones missing."""
    rng = np.random.default_rng(seed)
    found_count, expected_count = 0, 0
    for _ in range(5):
        params = sample_tooth_params(tooth_type, rng)
        towards = rng.uniform(0.0, 2.0 * np.pi)
        tilt = Rotation.from_rotvec(np.radians(4.0) * np.array([np.cos(towards), np.sin(towards), 0.0]))
        pose = np.eye(4)
        pose[:3, :3] = (tilt * Rotation.from_euler("z", rng.uniform(-15, 15), degrees=True)).as_matrix()
        mesh = transform_mesh(tooth_mesh(tooth_type, params, voxel_mm=0.3), pose)
        truth = {n: apply_transform(pose, x[None])[0] for n, x in tooth_landmarks(tooth_type, params).items()}
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            found = detect_landmarks(mesh, tooth_type)
        missing = [n for n in expected_landmarks(tooth_type) if n not in found]
        messages = [str(w.message) for w in caught if w.category is MissingLandmarksWarning]
        assert messages == ([f"{tooth_type}: {len(found)} of {len(truth)} landmarks found; missing "
                             f"{', '.join(missing)}"] if missing else [])
        for name, point in found.items():
            if not name.startswith("cervical"):  # cervical points follow the frame, not the tooth
                assert np.linalg.norm(point - truth[name]) < 0.45, (name, params)  # max 0.37
        found_count += len(found)
        expected_count += len(truth)
    # measured 50/50, 32/35, 35/35, 54/55: the lower lingual cusp of a mandibular premolar and the
    # distolingual one of a maxillary molar can be mere shoulders of a taller neighbour
    assert found_count >= 0.9 * expected_count


def test_group_names_follow_the_reference_not_the_frame():
    """A frame turned 90 degrees about the occlusal axis names every cusp of a molar after its
    neighbour; matching to a reference in that frame gives each cusp its own name back."""
    params = sample_tooth_params(MOLAR, np.random.default_rng(5105))
    mesh = tooth_mesh(MOLAR, params, voxel_mm=0.3)
    truth = tooth_landmarks(MOLAR, params)
    turned = detect_landmarks(mesh, MOLAR, mesial_axis=(0.0, 1.0, 0.0))
    cusps = [n for n in expected_landmarks(MOLAR) if n.startswith("cusp")]
    assert all(np.linalg.norm(turned[n] - truth[n]) > 2.0 for n in cusps)  # all misnamed
    matched = match_names(truth, turned, MOLAR)
    assert list(matched) == list(turned) == expected_landmarks(MOLAR)
    for name in cusps + ["apex_mesial", "apex_distal"]:
        assert np.linalg.norm(matched[name] - truth[name]) < 0.2, name


def test_principal_frame_finds_the_occlusal_axis_of_deciduous_molars():
    """The aligned frame's z is occlusal for every phantom tooth type, deciduous molars included:
    their splayed roots make the mesiodistal extent rival the height (the first principal axis
    lies mesiodistal in about a third of them), but the roots still skew the long axis most."""
    rng = np.random.default_rng(123)
    for tooth_type, n in (("deciduous_molar", 8), ("mandibular_molar", 3), ("mandibular_premolar", 2)):
        for _ in range(n):
            mesh = tooth_mesh(tooth_type, sample_tooth_params(tooth_type, rng), voxel_mm=0.2)
            # the tooth frame's +z (occlusal) seen in the principal frame
            z_in_frame = group_cli.principal_frame(mesh)[:3, :3] @ np.array([0.0, 0.0, 1.0])
            assert np.degrees(np.arccos(np.clip(z_in_frame[2], -1.0, 1.0))) < 25.0, tooth_type
