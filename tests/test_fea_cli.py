"""`fea export` from a stored record (rotated into LPS) and `fea solve --check`."""

import json
import re

import meshio
import numpy as np
import pytest
import trimesh
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from dentdb import store
from dentdb.phantom import tooth_mesh
from dentdb.store import RecordContent
from fea.cli import fea
from fea.febio import read_feb
from fea.model import boundary_facets
from fea.solve import rigid_root_estimate

RECORD = "0123456789abcdef"


def _record_db(path, rotation, shift, pulp_scale=(1.0, 1.0, 1.0)):
    meshes = {}
    for structure, name in (("tooth", "outer"), ("enamel", "enamel"), ("pulp", "pulp")):
        m = tooth_mesh("mandibular_incisor", {}, structure, voxel_mm=0.3)
        if structure == "pulp":  # widened about its axis: a pulp that crosses the root surface
            m.vertices[:] = m.centroid + (m.vertices - m.centroid) * np.asarray(pulp_scale)
        meshes[f"tooth/1/{name}"] = (m.vertices @ rotation.T + shift, m.faces)
    db = store.open(path)
    db.write_record(
        RecordContent(
            record_id=RECORD,
            meta={
                "subject": "a1b2c3d4e5f60718",
                "age": 30.0,
                "gender": "F",
                "jaw": "lower",
                "tooth_types": ["mandibular_incisor"],
            },
            provenance={
                "dentdb_version": "0.1.0",
                "input_hash": "ab" * 32,
                "parameters": {},
                "time": "2026-01-01T00:00:00+00:00",
                "deidentification": {"profile": "PS3.15 Basic"},
                "series_uid_hash": RECORD,
            },
            spacing=(0.2, 0.2, 0.2),
            origin=(0, 0, 0),
            direction=np.eye(3),
            shape=(1, 1, 1),
            meshes=meshes,
            teeth=[{"index": 1, "long_axis": (rotation @ [0, 0, 1.0]).tolist(), "centroid": shift.tolist()}],
        )
    )
    return meshes


def test_export_record_and_check(tmp_path, monkeypatch):
    rotation = Rotation.from_euler("xyz", [20, -30, 50], degrees=True).as_matrix()
    shift = np.array([10.0, -20.0, 35.0])
    meshes = _record_db(tmp_path / "db", rotation, shift)
    out = tmp_path / "inc.feb"
    runner = CliRunner()
    res = runner.invoke(
        fea,
        [
            "export",
            "--db",
            str(tmp_path / "db"),
            RECORD,
            "--load",
            "tipping:1N",
            "--size",
            "1.0",
            "--materials",
            "literature",
            "--out",
            str(out),
            "--vtu",
        ],
    )
    assert res.exit_code == 0, res.output
    model = read_feb(out)
    # the summary line reports the mesh's own quality report, number for number
    q = model.params["quality"]
    m = re.search(
        r"wrote .*: (\d+) nodes, (\d+) tet4 elements \(.*\); min dihedral ([\d.]+) deg, min radius ratio "
        r"([\d.]+), (\d+) layers across the PDL, (\d+) inverted, (\d+) zero-volume",
        res.output,
    )
    assert m, res.output
    assert int(m[1]) == len(model.nodes) == q["nodes"] and int(m[2]) == q["elements"] == len(model.all_elements()[0])
    assert float(m[3]) == pytest.approx(q["min_dihedral_deg"], abs=0.05)
    assert float(m[4]) == pytest.approx(q["min_radius_ratio"], abs=5e-4)
    assert (int(m[5]), int(m[6]), int(m[7])) == (q["layers_pdl"], q["inverted"], q["zero_volume"]) == (2, 0, 0)
    assert {m.name for m in model.materials} == {"enamel", "dentine", "pdl", "bone"}
    assert model.params["materials"]["pdl"]["E_MPa"] == 0.67
    # the model frame maps the crown back onto the record's LPS surface
    frame = np.array(model.params["frame_to_lps"])
    crown = model.nodes[np.unique(model.surfaces["tipping_patch"])]
    lps = crown @ frame[:3, :3].T + frame[:3, 3]
    outer = trimesh.Trimesh(*meshes["tooth/1/outer"])
    assert np.abs(trimesh.proximity.closest_point(outer, lps)[1]).max() < 0.15
    vtu = meshio.read(out.with_suffix(".vtu"))
    assert set(np.unique(vtu.cell_data["region"][0])) == {1, 2, 3, 4}
    assert store.open(tmp_path / "db").list_results("fe_model") == [f"{RECORD}_tooth1_tipping1N"]

    monkeypatch.setenv("PATH", str(tmp_path))  # no febio4: solve says where to get it
    res = runner.invoke(fea, ["solve", str(out)])
    assert res.exit_code == 2 and "febio.org" in res.output
    res = runner.invoke(fea, ["solve", str(out), "--check"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.output[res.output.index("{") : res.output.rindex("}") + 1])
    assert summary["units"] == {"displacement": "mm", "stress": "MPa"}
    # equilibrium: the supports carry exactly the 1 N push of the deck
    force = np.array(model.params["load"]["patches"]["tipping"]["force_N"])
    assert np.linalg.norm(force) == pytest.approx(1.0)
    assert np.allclose(summary["support_reaction_N"], -force, atol=1e-6)
    # the reported maximum displacement against a rigid incisor on a Winkler PDL (see
    # test_fea_tooth.test_tipping_matches_rigid_root_on_pdl_foundation for the 15 %)
    elems, part_of = model.all_elements()
    pdl = elems[model.element_sets["PDL"]]
    tooth_nodes = np.unique(np.concatenate([model.part(n).elements.ravel() for n in ("enamel_part", "dentine_part")]))
    root = boundary_facets(pdl)
    root = root[np.isin(root, tooth_nodes).all(axis=1)]
    q = rigid_root_estimate(model, root, 0.67, 0.45, 0.25)
    estimate = np.linalg.norm(q[:3] + np.cross(q[3:], model.nodes[tooth_nodes]), axis=1).max()
    assert summary["max_displacement_mm"] == pytest.approx(estimate, rel=0.15)
    assert (tmp_path / "inc_check.vtu").exists()
    # a solution is stored beside the FE model in the deck's database (fea solve does so with FEBio's)
    from fea.results import store_results
    from fea.solve import solve_linear, summarize

    sol = solve_linear(model)
    sol.params["solver"] = "FEBio"  # named as fea solve names FEBio's results
    assert store_results(model, out, sol, summarize(model, sol)) == f"fe_result/inc_febio in {tmp_path / 'db'}"
    arrays, attrs = store.open(tmp_path / "db").get_result("fe_result", "inc_febio")
    assert np.array_equal(arrays["displacement"], sol.displacement) and np.array_equal(arrays["elements"], elems)
    assert attrs["parts"] == [p.name for p in model.parts] and attrs["source"]["record"] == RECORD


def test_pulp_fallback_is_printed_stored_and_an_error_with_strict(tmp_path):
    _record_db(tmp_path / "db", np.eye(3), np.zeros(3), pulp_scale=(2.5, 2.5, 1.0))
    runner = CliRunner()
    args = ["export", "--db", str(tmp_path / "db"), RECORD, "--load", "tipping:1N", "--size", "1.0"]
    res = runner.invoke(fea, args + ["--out", str(tmp_path / "filled.feb")])
    assert res.exit_code == 0, res.output
    assert re.search(
        r"warning: pulp 'void' failed \(.*\); meshed with the pulp filled as dentine \(--strict", res.output
    )
    model = read_feb(tmp_path / "filled.feb")
    assert "pulp 'void' failed" in model.params["mesh"]["pulp_fallback"]
    assert {m.name for m in model.materials} == {"enamel", "dentine", "pdl", "bone"}
    res = runner.invoke(fea, args + ["--strict", "--out", str(tmp_path / "strict.feb")])
    assert res.exit_code == 1
    (line,) = [line for line in res.output.splitlines() if line.startswith("Error:")]
    assert re.fullmatch(
        r"Error: meshing with pulp 'void' failed \(gmsh 3D meshing failed: .*\); strict: the pulp is "
        r"not filled as dentine instead",
        line,
    )
    assert not (tmp_path / "strict.feb").exists()


def test_solve_check_refuses_foreign_decks_with_one_line(tmp_path):
    runner = CliRunner()
    foreign = tmp_path / "foreign.feb"
    foreign.write_text(
        '<?xml version="1.0"?>\n<febio_spec version="4.0"><Module type="solid"/>'
        '<Control><time_steps>1</time_steps><solver type="solid"/></Control></febio_spec>\n'
    )
    res = runner.invoke(fea, ["solve", str(foreign), "--check"])
    assert res.exit_code == 2  # bad input, as in every dentdb command
    lines = [line for line in res.output.splitlines() if line.startswith("Error:")]
    assert lines == [f"Error: {foreign}: <febio_spec> has no required <Material>"]
    assert "Traceback" not in res.output
    broken = tmp_path / "broken.feb"
    broken.write_text("<febio_spec version='4.0'><Mesh>")
    res = runner.invoke(fea, ["solve", str(broken), "--check"])
    assert res.exit_code == 2 and f"Error: {broken}: not well-formed XML" in res.output


def test_export_refuses_bad_arguments(tmp_path):
    runner = CliRunner()
    res = runner.invoke(
        fea, ["export", "--phantom", "mandibular_incisor", "--load", "twist:2N", "--out", str(tmp_path / "x.feb")]
    )
    assert res.exit_code == 2 and "tipping:<F>N" in res.output
    res = runner.invoke(fea, ["export", "--load", "tipping:2N", "--out", str(tmp_path / "x.feb")])
    assert res.exit_code == 2 and "--db DB RECORD" in res.output
    assert not (tmp_path / "x.feb").exists()
    for bad, message in (
        (["--size", "fine"], "--size fine: expected a size in mm or auto"),
        (["--size", "-1"], "--size -1.0: expected a positive size"),
        (["--steps", "2", "--linear-check", "0.5"], "needs 0 < fraction < 1/steps"),
    ):
        res = runner.invoke(fea, ["export", "--phantom", "mandibular_incisor", "--load", "tipping:2N", *bad,
                                  "--out", str(tmp_path / "x.feb")])
        assert res.exit_code == 2 and message in res.output, res.output
    assert not (tmp_path / "x.feb").exists()


def test_export_with_a_linear_check_writes_a_small_first_step(tmp_path):
    runner = CliRunner()
    deck = tmp_path / "bite.feb"
    res = runner.invoke(fea, ["export", "--phantom", "mandibular_incisor", "--load", "occlusal:200N", "--size", "1.2",
                              "--linear-check", "0.01", "--out", str(deck)])
    assert res.exit_code == 0, res.output
    model = read_feb(deck)
    assert model.load_fractions == (0.01, 1.0) and model.params["mesh"]["graded"] is True
