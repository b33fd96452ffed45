"""Exported tooth decks run by a real FEBio (skipped where febio4 is not on PATH).

The behaviours checked here are also covered without FEBio: the deck's solver options, node
numbering and contact (tests/test_fea_results.py, tests/test_fea_febio.py), the results reader
on a stored FEBio run (tests/test_fea_results.py) and the PNG / VTU writers
(tests/test_fea_tooth.py).
"""
import json

import meshio
import numpy as np
import pytest
from click.testing import CliRunner

from fea.cli import fea
from fea.febio import read_feb, write_feb
from fea.loads import build_model
from fea.materials import load_materials
from fea.results import read_febio_results
from fea.solve import compare, run_febio, solve_linear
from fea.tetmesh import phantom_pair, tooth_model_mesh

from support import NEEDS_FEBIO

pytestmark = NEEDS_FEBIO


def _json(output: str) -> dict:
    return json.loads(output[output.index("\n{") + 1:output.rindex("}") + 1])


def test_fea_solve_runs_febio_and_matches_our_solve(tmp_path):
    runner = CliRunner()
    deck = tmp_path / "premolar.feb"
    res = runner.invoke(fea, ["export", "--phantom", "mandibular_premolar", "--load", "tipping:2N", "--size", "1.0",
                              "--out", str(deck)])
    assert res.exit_code == 0, res.output
    res = runner.invoke(fea, ["solve", str(deck), "--check"])
    assert res.exit_code == 0, res.output
    assert "febio | " in res.output and "N O R M A L   T E R M I N A T I O N" in res.output  # streamed
    report = _json(res.output)
    diff = report["difference"]
    assert diff["displacement_difference_rel"] < 0.01
    assert diff["parts"]["pdl_part"]["peak_von_mises_rel"] < 0.05
    assert report["febio"]["solver"]["time_steps"] == 1 and report["febio"]["support_reaction_N"] is None
    assert "largest difference" in res.output
    vtu = meshio.read(tmp_path / "premolar_febio.vtu")
    model = read_feb(deck)
    assert vtu.point_data["displacement"].shape == (len(model.nodes), 3)
    assert (tmp_path / "premolar_pdl_stress.png").stat().st_size > 10_000


def test_fea_solve_check_compares_a_bite_where_linear_theory_holds_and_flags_large_deformation(tmp_path):
    """200 N on a premolar strains its PDL by per cents: FEBio (finite deformation) and our linear
    solve agree at the deck's 1 % first step scaled to the full load, not at the full load."""
    runner = CliRunner()
    deck = tmp_path / "bite.feb"
    res = runner.invoke(fea, ["export", "--phantom", "mandibular_premolar", "--load", "occlusal:200N", "--size", "1.0",
                              "--linear-check", "0.01", "--out", str(deck)])
    assert res.exit_code == 0, res.output
    res = runner.invoke(fea, ["solve", str(deck), "--check", "--quiet"])
    assert res.exit_code == 0, res.output
    report = _json(res.output)
    linear, full = report["difference"], report["finite_deformation_departure"]
    assert linear["load_fraction"] == 0.01 and report["febio"]["solver"]["time_steps"] == 2
    assert report["febio"]["solver"]["reformations"] == 1  # one factorisation for both steps
    assert linear["displacement_difference_rel"] < 0.01 and linear["parts"]["pdl_part"]["peak_von_mises_rel"] < 0.05
    assert full["largest"]["relative_difference"] > 0.05
    assert "FEBio vs our solve at 1 % of the load, scaled to the full load" in res.output
    assert "NONLINEAR: FEBio's finite-deformation answer at the full load departs" in res.output


def test_febio_contact_between_crowns_transmits_the_push(tmp_path):
    """Two touching phantom premolars, 10 N push: FEBio's sliding-elastic contact loads the
    neighbour as our linear-complementarity stand-in does (same direction, similar size)."""
    tm = tooth_model_mesh(phantom_pair("mandibular_premolar", "mandibular_premolar", gap=0.0, voxel_mm=0.3), size=1.2)
    model = build_model(tm, load_materials("dissertation-2014"), "contact:10N,gap=0mm", stem="pair")
    deck = write_feb(model, tmp_path / "pair.feb")
    model = read_feb(deck)
    run_febio(deck)
    febio, ours = read_febio_results(deck, model), solve_linear(model)
    (contact,) = model.contacts
    d = np.asarray(contact.direction)
    neighbour = np.unique(model.surfaces["contact_b_patch"])
    moved_febio = (febio.displacement[neighbour] @ d).mean()
    moved_ours = (ours.displacement[neighbour] @ d).mean()
    assert moved_febio > 0 and moved_ours > 0
    assert moved_febio == pytest.approx(moved_ours, rel=0.5)
    assert compare(model, ours, febio)["displacement_difference_rel"] < 0.5
