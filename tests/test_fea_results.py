"""FEBio's results read back (on stored real FEBio runs), compared with our solve, and the
deck options that make FEBio fast (one factorisation, the writer's node order kept).

The stored runs (tests/data/febio_bar/) are a two-material bar written by `bar_model` and
solved by FEBio 4.11 (skyline solver): `bar` at a small load in one step, `bar_ramp` at a load
that strains the soft half by several per cent, in two steps (1 % of the load, then all of it);
regenerate them with ``.venv/bin/python tests/test_fea_results.py`` where febio4 is on PATH.
"""

import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from fea.febio import CONTACT_PLOT_VARIABLES, PLOT_VARIABLES, STRESS_LOG, default_logs, read_feb, write_feb
from fea.loads import ramp
from fea.model import (
    ContactPair,
    FEModel,
    FixedBC,
    InvalidModel,
    Material,
    Part,
    SurfaceLoad,
    bandwidth,
    boundary_facets,
    profile_order,
    rcm_order,
    renumber_nodes,
    skyline_cost,
)
from fea.results import ResultsError, febio_log_facts, linear_check, read_febio_results
from fea.solve import SolverFailed, compare, principal_stresses, run_febio, solve_linear, summarize
from fea.tetmesh import structured_box

from support import needs_febio

DATA = Path(__file__).parent / "data" / "febio_bar"
# the stored run exists once FEBio has been built somewhere; until then its tests say so
needs_stored_run = pytest.mark.skipif(
    not (DATA / "bar_stress.csv").exists(),
    reason="no stored FEBio run in tests/data/febio_bar (generate it where febio4 "
    "exists: .venv/bin/python tests/test_fea_results.py)",
)


def bar_model(stem: str = "bar", cells=(8, 2, 2), load: float = 1.0) -> FEModel:
    """An 8 x 2 x 2 mm bar, stiff half fixed at x = 0, soft half loaded at x = 8 by an oblique
    traction, `load` times a small one (at 1, strains ~1e-4: FEBio's St Venant-Kirchhoff answer
    is the linear one)."""
    nodes, tets = structured_box((8.0, 2.0, 2.0), cells)
    facets = boundary_facets(tets)
    centre = nodes[facets].mean(axis=1)
    x = nodes[tets].mean(axis=1)[:, 0]
    model = FEModel(
        nodes=nodes,
        materials=[Material("stiff", 1000.0, 0.3), Material("soft", 100.0, 0.45)],
        parts=[Part("stiff_part", "stiff", "tet4", tets[x < 4.0]), Part("soft_part", "soft", "tet4", tets[x >= 4.0])],
        node_sets={"base": np.flatnonzero(np.isclose(nodes[:, 0], 0.0))},
        surfaces={"end": facets[np.isclose(centre[:, 0], 8.0)]},
        fixed=[FixedBC("fix", "base")],
        surface_loads=[SurfaceLoad("pull", "end", "traction", load * np.array([0.01, 0.002, -0.003]))],
        title="two-material bar (fixture)",
    )
    model.logs = default_logs(stem)
    return model


def test_deck_asks_febio_for_one_step_in_the_written_node_order_and_the_results_it_reads(tmp_path):
    root = ET.parse(write_feb(bar_model(), tmp_path / "bar.feb")).getroot()
    assert root.findtext("Control/time_steps") == "1" and root.findtext("Control/step_size") == "1"
    solver = root.find("Control/solver")
    # FEBio's own renumbering off: it would replace the writer's cheaper node order
    assert solver.get("type") == "solid" and solver.findtext("optimize_bw") == "0"
    assert [c.tag for c in solver] == ["optimize_bw"]
    assert [pt.text for pt in root.findall("LoadData/load_controller/points/pt")] == ["0,0", "1,1"]
    logs = [(e.tag, e.get("data"), e.get("elem_set")) for e in root.find("Output/logfile")]
    assert logs == [("node_data", "ux;uy;uz", None), ("element_data", STRESS_LOG, None)]
    assert [v.get("type") for v in root.findall("Output/plotfile/var")] == list(PLOT_VARIABLES)
    on = ET.parse(write_feb(bar_model(), tmp_path / "on.feb", optimize_bw=True)).getroot()
    assert on.findtext("Control/solver/optimize_bw") == "1"


def test_ramp_with_a_linear_check_is_written_as_steps_of_the_load_curve_and_read_back(tmp_path):
    assert ramp() == (1.0,) and ramp(4) == (0.25, 0.5, 0.75, 1.0)
    assert ramp(1, linear_check=0.01) == (0.01, 1.0) and ramp(2, linear_check=0.1) == (0.1, 0.5, 1.0)
    for bad in ({"steps": 0}, {"steps": 2, "linear_check": 0.5}, {"linear_check": 0.0}):
        with pytest.raises(ValueError):
            ramp(**bad)
    model = bar_model()
    model.load_fractions = ramp(1, linear_check=0.01)
    root = ET.parse(write_feb(model, tmp_path / "ramp.feb")).getroot()
    # two equal time steps; the load curve reaches 1 % of the load at the first, all at t = 1
    assert root.findtext("Control/time_steps") == "2" and root.findtext("Control/step_size") == "0.5"
    assert [pt.text for pt in root.findall("LoadData/load_controller/points/pt")] == ["0,0", "0.5,0.01", "1,1"]
    # the second step starts from the first step's factorised stiffness
    assert root.findtext("Control/solver/reform_each_time_step") == "0"
    assert read_feb(tmp_path / "ramp.feb").load_fractions == (0.01, 1.0)
    model.load_fractions = (0.5, 0.2, 1.0)
    with pytest.raises(InvalidModel, match="load_fractions"):
        write_feb(model, tmp_path / "bad.feb")


def test_nodes_are_written_in_reverse_cuthill_mckee_order_on_request(tmp_path):
    model = bar_model(cells=(16, 4, 4))
    shuffle = np.random.default_rng(0).permutation(len(model.nodes))
    scrambled = renumber_nodes(model, shuffle)
    back = read_feb(write_feb(scrambled, tmp_path / "bar.feb", node_order="rcm"))
    order = rcm_order(scrambled)
    # the same model in RCM numbering: nodes, elements, sets and surfaces follow the nodes
    assert np.array_equal(back.nodes, scrambled.nodes[order])
    for a, b in zip(back.parts, scrambled.parts):
        assert np.array_equal(order[a.elements], b.elements)
    assert np.array_equal(np.sort(order[back.node_sets["base"]]), np.sort(scrambled.node_sets["base"]))
    assert np.array_equal(order[back.surfaces["end"]], scrambled.surfaces["end"])
    # profile: 15 % of the scrambled numbering's and 33 % of the box's own (x fastest) numbering
    assert bandwidth(back)[1] < 0.2 * bandwidth(scrambled)[1]
    assert bandwidth(back)[1] < 0.5 * bandwidth(model)[1]
    given = read_feb(write_feb(scrambled, tmp_path / "given.feb", node_order="given"))
    assert np.array_equal(given.nodes, scrambled.nodes)
    with pytest.raises(ValueError, match="permutation"):
        renumber_nodes(model, np.zeros(len(model.nodes), int))


def test_default_node_order_is_the_cheapest_skyline_factorisation(tmp_path):
    # the cheapest of RCM and the coordinate sweeps, far below a shuffled numbering
    model = renumber_nodes(bar_model(cells=(16, 4, 4)), np.random.default_rng(1).permutation(17 * 25))
    back = read_feb(write_feb(model, tmp_path / "bar.feb"))
    cost = skyline_cost(back)
    assert cost["equations"] == 3 * (len(model.nodes) - len(model.node_sets["base"]))
    assert cost["factor_madds"] <= skyline_cost(model, rcm_order(model))["factor_madds"]
    assert cost["factor_madds"] < 0.05 * skyline_cost(model)["factor_madds"]  # the shuffled numbering: 1.9 %
    assert np.array_equal(back.nodes, model.nodes[profile_order(model)])
    sweeps = [skyline_cost(model, np.argsort(model.nodes[:, a]))["factor_madds"] for a in range(3)]
    assert cost["factor_madds"] <= min(sweeps) < sweeps[1]  # along the bar, not across it


def test_contact_pair_is_written_as_febio_sliding_elastic_and_read_back(tmp_path):
    model = bar_model()
    facets = boundary_facets(model.all_elements()[0])
    model.surfaces["side_a"] = facets[np.isclose(model.nodes[facets][:, :, 1], 0.0).all(axis=1)][:4]
    model.surfaces["side_b"] = facets[np.isclose(model.nodes[facets][:, :, 1], 2.0).all(axis=1)][:4]
    model.contacts = [ContactPair("touch", "side_a", "side_b", np.array([0.0, 1.0, 0.0]), 0.25, offset_mm=0.004)]
    path = write_feb(model, tmp_path / "contact.feb")
    root = ET.parse(path).getroot()
    assert [c.tag for c in root].index("Contact") == [c.tag for c in root].index("Loads") + 1
    pair = root.find("Mesh/SurfacePair")
    assert (pair.get("name"), pair.findtext("primary"), pair.findtext("secondary")) == ("touch", "side_a", "side_b")
    contact = root.find("Contact/contact")
    assert (contact.get("type"), contact.get("surface_pair")) == ("sliding-elastic", "touch")
    assert contact.findtext("offset") == "0.004" and contact.findtext("laugon") == "PENALTY"
    assert [v.get("type") for v in root.findall("Output/plotfile/var")] == list(PLOT_VARIABLES + CONTACT_PLOT_VARIABLES)
    (back,) = read_feb(path).contacts
    assert (back.name, back.primary, back.secondary, back.check_force_N, back.offset_mm) == (
        "touch",
        "side_a",
        "side_b",
        0.25,
        0.004,
    )
    # our solve stands in for the contact with equal and opposite forces: no net load
    sol = solve_linear(read_feb(path))
    assert np.allclose(sol.params["load_resultant_N"], [0.01 * 4, 0.002 * 4, -0.003 * 4], atol=1e-12)


@needs_stored_run
def test_stored_deck_is_what_the_writer_writes_now():
    stored = read_feb(DATA / "bar.feb")
    fresh = bar_model()
    order = profile_order(fresh)
    assert np.array_equal(stored.nodes, fresh.nodes[order])
    assert [(p.name, p.material, len(p.elements)) for p in stored.parts] == [
        (p.name, p.material, len(p.elements)) for p in fresh.parts
    ]


@pytest.fixture(scope="module")
def stored_run():
    model = read_feb(DATA / "bar.feb")
    return model, read_febio_results(DATA / "bar.feb", model), solve_linear(model)


@needs_stored_run
def test_febio_results_read_back_match_our_solve(stored_run):
    model, febio, ours = stored_run
    assert febio.displacement.shape == (len(model.nodes), 3) and febio.stress.shape == (len(ours.stress), 6)
    assert febio.reaction is None
    umax = np.linalg.norm(ours.displacement, axis=1).max()
    assert 1e-4 < umax < 1e-2  # a small-strain case: mm
    assert np.abs(febio.displacement - ours.displacement).max() < 1e-3 * umax
    assert np.abs(febio.stress - ours.stress).max() < 2e-3 * np.abs(ours.stress).max()
    diff = compare(model, ours, febio)
    # FEBio's isotropic elastic is St Venant-Kirchhoff, solved with large deformation: measured
    # 0.12 % off our linear solve in displacement on this bar (the goal is 1 %)
    assert diff["displacement_difference_rel"] < 5e-3 and diff["largest"]["relative_difference"] < 5e-3
    # the same summary from both solvers
    a, b = summarize(model, febio), summarize(model, ours)
    assert a["parts"].keys() == b["parts"].keys() and a["support_reaction_N"] is None
    for name in a["parts"]:
        assert a["parts"][name]["max_von_mises_MPa"] == pytest.approx(b["parts"][name]["max_von_mises_MPa"], rel=5e-3)
        assert a["parts"][name]["min_principal_MPa"] == pytest.approx(
            b["parts"][name]["min_principal_MPa"], rel=5e-3, abs=1e-6
        )


@needs_stored_run
def test_febio_log_facts_of_the_stored_run_match_the_skyline_cost_we_estimate():
    facts = febio_log_facts(DATA / "bar.log")
    model = read_feb(DATA / "bar.feb")
    assert facts["time_steps"] == 1 and facts["iterations"] >= 1 and facts["linear_solver_s"] >= 0
    assert facts["equations"] == 3 * (len(model.nodes) - len(model.node_sets["base"]))
    # FEBio kept the deck's node order: its skyline is the one we compute
    cost = skyline_cost(model)
    assert (facts["equations"], facts["nonzeroes"]) == (cost["equations"], cost["profile"])


@needs_stored_run
def test_stored_ramp_run_agrees_with_our_solve_at_its_small_first_step_only():
    """FEBio (finite deformation) at 1 % of a load that strains the soft half by per cents,
    scaled to the full load, is our linear answer; its full-load answer is not (flagged)."""
    model = read_feb(DATA / "bar_ramp.feb")
    assert model.load_fractions == (0.01, 1.0) and model.load_fractions == ramp_bar_model().load_fractions
    facts = febio_log_facts(DATA / "bar_ramp.log")
    assert facts["time_steps"] == 2 and facts["reformations"] == 1  # one factorisation for both steps
    ours = solve_linear(model)
    first = read_febio_results(DATA / "bar_ramp.feb", model, time=0.5)
    assert first.params["time"] == 0.5
    checked = linear_check(DATA / "bar_ramp.feb", model, ours)
    assert checked["load_fraction"] == 0.01
    # measured: 0.35 % in displacement, 0.61 % at most in the peak stresses at 1 % of the load;
    # 25 % / 41 % at the full load (the bar bends and stretches by several per cent)
    assert checked["linear"]["displacement_difference_rel"] < 0.01
    assert checked["linear"]["largest"]["relative_difference"] < 0.02
    assert checked["full_load"]["displacement_difference_rel"] > 0.1
    # unscaled, the first step is 1 % of our answer: the scaling is what makes them agree
    assert compare(model, ours, first)["displacement_difference_rel"] > 0.9
    # with contact the response is not linear in the load: compared at the full load only
    facets = boundary_facets(model.all_elements()[0])
    model.surfaces["side_a"], model.surfaces["side_b"] = facets[:2], facets[2:4]
    model.contacts = [ContactPair("touch", "side_a", "side_b", np.array([0.0, 1.0, 0.0]), 0.0)]
    with_contact = linear_check(DATA / "bar_ramp.feb", model, ours)
    assert with_contact["load_fraction"] is None and with_contact["linear"] == with_contact["full_load"]


def test_principal_stresses_are_ordered_eigenvalues():
    stress = np.array([[1.0, 2.0, 3.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0, 0.0, 0.0]])
    assert np.allclose(principal_stresses(stress), [[3, 2, 1], [1, 0, -1]])


def _logs_in_febio_format(tmp_path):
    """The bar deck with logfiles in FEBio's format (a t = 0 block of zeros, then t = 1;
    ``id,v1,...`` rows with 12 significant digits) holding our own solution."""
    deck = write_feb(bar_model(), tmp_path / "bar.feb")
    model = read_feb(deck)
    sol = solve_linear(model)

    def block(step, time, data, values):
        rows = "".join(",".join([str(i + 1)] + [format(v, ".12g") for v in row]) + "\n" for i, row in enumerate(values))
        return f"*Step  = {step}\n*Time  = {time}\n*Data  = {data}\n" + rows

    u, s = sol.displacement, np.hstack([sol.stress, principal_stresses(sol.stress)])
    (tmp_path / "bar_displacement.csv").write_text(block(0, 0, "ux;uy;uz", 0 * u) + block(1, 1, "ux;uy;uz", u))
    (tmp_path / "bar_stress.csv").write_text(block(0, 0, STRESS_LOG, 0 * s) + block(1, 1, STRESS_LOG, s))
    return deck, model, sol


def test_results_reader_takes_the_end_of_the_load_in_node_and_element_order(tmp_path):
    deck, model, sol = _logs_in_febio_format(tmp_path)
    back = read_febio_results(deck, model)
    assert np.allclose(back.displacement, sol.displacement, rtol=1e-11, atol=0)
    assert np.allclose(back.stress, sol.stress, rtol=1e-11, atol=1e-15)
    assert np.allclose(back.von_mises, sol.von_mises, rtol=1e-10)
    assert back.reaction is None and back.params["solver"] == "FEBio"


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda p: p.unlink(), "missing"),
        (lambda p: p.write_text(p.read_text().rsplit("\n", 3)[0] + "\n"), "rows at t=1"),
        (
            lambda p: p.write_text(p.read_text().replace("*Time  = 1\n", "*Time  = 0.5\n")),
            r"no block at t=1 \(blocks at t = 0, 0.5",
        ),
    ],
)
def test_results_reader_refuses_incomplete_output_naming_the_file(tmp_path, edit, message):
    deck, _, _ = _logs_in_febio_format(tmp_path)
    edit(tmp_path / "bar_displacement.csv")
    with pytest.raises(ResultsError, match=message) as err:
        read_febio_results(deck, read_feb(deck))
    assert str(err.value).startswith(str(tmp_path / "bar_displacement.csv")) and "\n" not in str(err.value)


def test_results_reader_checks_principal_columns(tmp_path):
    deck, _, _ = _logs_in_febio_format(tmp_path)
    log = tmp_path / "bar_stress.csv"
    head, last = log.read_text().rsplit("*Step", 1)
    rows = last.splitlines()
    swapped = [",".join(r.split(",")[:7] + r.split(",")[9:6:-1]) if r[:1].isdigit() else r for r in rows]
    log.write_text(head + "*Step" + "\n".join(swapped) + "\n")
    with pytest.raises(ResultsError, match="s1;s2;s3 do not match"):
        read_febio_results(deck, read_feb(deck))


def test_run_febio_requires_normal_termination(tmp_path):
    deck = write_feb(bar_model(), tmp_path / "bar.feb")
    lines = []
    # real programs that are not FEBio: one fails, one succeeds without writing a log
    with pytest.raises(SolverFailed, match="exit 1"):
        run_febio(deck, shutil.which("false"))
    with pytest.raises(SolverFailed, match="no NORMAL TERMINATION in bar.log"):
        run_febio(deck, shutil.which("echo"), echo=lines.append)
    assert lines == ["-i bar.feb -nosplash"]  # the console output is streamed line by line


@needs_febio
def test_febio_solves_the_fixture_deck_as_stored(tmp_path):
    """Re-run FEBio on the stored deck: the same results as the stored run."""
    deck = tmp_path / "bar.feb"
    shutil.copy(DATA / "bar.feb", deck)
    run = run_febio(deck)
    model = read_feb(deck)
    again, stored = read_febio_results(deck, model), read_febio_results(DATA / "bar.feb", model)
    assert np.allclose(again.displacement, stored.displacement, rtol=1e-6, atol=1e-12)
    assert run.wall_s < 30


RAMP_LOAD = 300.0  # x the small load: the soft half strains by a few per cent


def ramp_bar_model() -> FEModel:
    """The stored ramp run's model: the bar at `RAMP_LOAD`, 1 % of it in a first step."""
    model = bar_model("bar_ramp", load=RAMP_LOAD)
    model.load_fractions = ramp(1, linear_check=0.01)
    return model


def regenerate() -> None:
    """Write the fixture decks and solve them with FEBio; keep the decks, logs and logfiles."""
    DATA.mkdir(parents=True, exist_ok=True)
    for model, name in ((bar_model(), "bar.feb"), (ramp_bar_model(), "bar_ramp.feb")):
        deck = write_feb(model, DATA / name)
        subprocess.run(["febio4", "-i", deck.name, "-nosplash"], cwd=DATA, check=True, capture_output=True)
    for extra in DATA.glob("*.xplt"):
        extra.unlink()


if __name__ == "__main__":
    regenerate()
    sys.exit(0)
