"""Independent linear-elastic solver against analytic solutions (mm, N, MPa)."""

import numpy as np
import pytest

from fea.febio import read_feb, write_feb
from fea.model import FEModel, FixedBC, Material, Part, SurfaceLoad, boundary_facets
from fea.solve import FEBioNotInstalled, run_febio, solve_linear
from fea.tetmesh import elevate_to_tet10, structured_box


def _node_at(nodes, point):
    return np.flatnonzero(np.all(np.isclose(nodes, point), axis=1))


def _face(nodes, facets, axis, value):
    return facets[np.isclose(nodes[facets].mean(axis=1)[:, axis], value)]


def _bar(length, width, shape, materials, split=None, traction=(1.0, 0.0, 0.0)):
    """A bar along x, x=0 face on rollers (3-2-1 so that lateral contraction is free), traction
    on the x=length face; two parts when `split` (x of the interface) is given."""
    nodes, tets = structured_box((length, width, width), shape)
    facets = boundary_facets(tets)
    x_c = nodes[tets].mean(axis=1)[:, 0]
    if split is None:
        parts = [Part("bar", materials[0].name, "tet4", tets)]
    else:
        parts = [
            Part("near", materials[0].name, "tet4", tets[x_c < split]),
            Part("far", materials[1].name, "tet4", tets[x_c >= split]),
        ]
    return FEModel(
        nodes=nodes,
        materials=list(materials),
        parts=parts,
        node_sets={
            "x0": np.flatnonzero(np.isclose(nodes[:, 0], 0.0)),
            "origin": _node_at(nodes, (0, 0, 0)),
            "y_end": _node_at(nodes, (0, width, 0)),
            "z_end": _node_at(nodes, (0, 0, width)),
        },
        surfaces={"end": _face(nodes, facets, 0, length)},
        fixed=[
            FixedBC("roll", "x0", ("x",)),
            FixedBC("pin", "origin", ("y", "z")),
            FixedBC("no_spin_z", "y_end", ("z",)),
            FixedBC("no_spin_y", "z_end", ("y",)),
        ],
        surface_loads=[SurfaceLoad("pull", "end", "traction", np.array(traction))],
    )


@pytest.mark.parametrize("order", [1, 2])
def test_axial_bar_stress_and_strain(order, tmp_path):
    E, v, F, A, L = 2000.0, 0.3, 12.0, 4.0, 10.0
    model = _bar(L, 2.0, (10, 2, 2), [Material("m", E, v)], traction=(F / A, 0, 0))
    if order == 2:
        model = elevate_to_tet10(model)
    model = read_feb(write_feb(model, tmp_path / "bar.feb"))  # solve what the deck says
    sol = solve_linear(model)
    assert np.allclose(sol.stress[:, 0], F / A, rtol=1e-6)
    assert np.abs(sol.stress[:, 1:]).max() < 1e-6 * F / A
    tip = np.isclose(model.nodes[:, 0], L)
    assert np.allclose(sol.displacement[tip, 0], F * L / (A * E), rtol=1e-6)
    # lateral contraction -v F/(AE) y
    strain_y = np.polyfit(model.nodes[:, 1], sol.displacement[:, 1], 1)[0]
    assert strain_y == pytest.approx(-v * F / (A * E), rel=1e-6)
    assert sum(sol.params["load_resultant_N"]) == pytest.approx(F)


def test_two_material_bar_in_series():
    E1, E2, F, A = 18600.0, 1370.0, 5.0, 1.0
    model = _bar(
        8.0, 1.0, (16, 2, 2), [Material("stiff", E1, 0.0), Material("soft", E2, 0.0)], split=3.0, traction=(F / A, 0, 0)
    )
    counted = []
    sol = solve_linear(model, progress=counted.append)  # told each CG iteration, for a progress bar
    assert counted == list(range(1, sol.params["cg_iterations"] + 1)) and counted
    tip = np.isclose(model.nodes[:, 0], 8.0)
    expected = F * 3.0 / (A * E1) + F * 5.0 / (A * E2)
    assert np.allclose(sol.displacement[tip, 0], expected, rtol=1e-6)
    interface = np.isclose(model.nodes[:, 0], 3.0)
    assert np.allclose(sol.displacement[interface, 0], F * 3.0 / (A * E1), rtol=1e-6)


def test_patch_test_reproduces_constant_stress_on_distorted_mesh():
    """Tractions sigma.n on all six faces of a box with randomly moved interior nodes: the exact
    solution is a linear displacement field with constant stress sigma, which tet4 must match."""
    rng = np.random.default_rng(3)
    nodes, tets = structured_box((2.0, 1.5, 1.0), (4, 3, 3))
    interior = np.all((nodes > 1e-9) & (nodes < np.array([2.0, 1.5, 1.0]) - 1e-9), axis=1)
    nodes[interior] += rng.uniform(-0.08, 0.08, (interior.sum(), 3))
    facets = boundary_facets(tets)
    sigma = np.array([[3.0, 0.5, -0.2], [0.5, -1.0, 0.7], [-0.2, 0.7, 2.0]])
    surfaces, loads = {}, []
    for axis, value, normal in [(0, 0.0, -1), (0, 2.0, 1), (1, 0.0, -1), (1, 1.5, 1), (2, 0.0, -1), (2, 1.0, 1)]:
        n = np.zeros(3)
        n[axis] = normal
        name = f"face{axis}{'p' if normal > 0 else 'm'}"
        surfaces[name] = _face(nodes, facets, axis, value)
        loads.append(SurfaceLoad(name, name, "traction", sigma @ n))
    model = FEModel(
        nodes=nodes,
        materials=[Material("m", 1000.0, 0.25)],
        parts=[Part("box", "m", "tet4", tets)],
        node_sets={"a": _node_at(nodes, (0, 0, 0)), "b": _node_at(nodes, (2, 0, 0)), "c": _node_at(nodes, (0, 1.5, 0))},
        surfaces=surfaces,
        surface_loads=loads,
        fixed=[FixedBC("a", "a"), FixedBC("b", "b", ("y", "z")), FixedBC("c", "c", ("z",))],
    )
    sol = solve_linear(model)
    expected = np.array([sigma[0, 0], sigma[1, 1], sigma[2, 2], sigma[0, 1], sigma[1, 2], sigma[0, 2]])
    assert np.abs(sol.stress - expected).max() < 1e-6
    # the displacement is exactly linear in x
    X = np.column_stack([nodes, np.ones(len(nodes))])
    coef, *_ = np.linalg.lstsq(X, sol.displacement, rcond=None)
    assert np.abs(X @ coef - sol.displacement).max() < 1e-9


def _cantilever_tip(shape, order):
    E, v, P, L, h = 1000.0, 0.3, 0.01, 10.0, 1.0
    nodes, tets = structured_box((L, h, h), shape)
    facets = boundary_facets(tets)
    model = FEModel(
        nodes=nodes,
        materials=[Material("m", E, v)],
        parts=[Part("beam", "m", "tet4", tets)],
        node_sets={"clamp": np.flatnonzero(np.isclose(nodes[:, 0], 0.0))},
        surfaces={"tip": _face(nodes, facets, 0, L)},
        fixed=[FixedBC("clamp", "clamp")],
        surface_loads=[SurfaceLoad("shear", "tip", "traction", np.array([0.0, 0.0, -P / h**2]))],
    )
    if order == 2:
        model = elevate_to_tet10(model)
    sol = solve_linear(model)
    tip = np.isclose(model.nodes[:, 0], L)
    G, second_moment, A = E / (2 * (1 + v)), h**4 / 12, h**2
    timoshenko = P * L**3 / (3 * E * second_moment) + P * L / (5 / 6 * G * A)
    return -sol.displacement[tip, 2].mean() / timoshenko


def test_cantilever_refinement_converges_to_timoshenko():
    tet4 = [_cantilever_tip((10 * k, k, k), 1) for k in (1, 2, 4)]
    errors = [abs(1 - r) for r in tet4]
    assert errors[0] > errors[1] > errors[2]  # monotone convergence (tet4 is stiff in bending)
    assert errors[1] / errors[2] > 2.0  # at least first order in h
    tet10 = _cantilever_tip((20, 2, 2), 2)
    assert abs(1 - tet10) < 0.02  # quadratic tets: within 2 % of Timoshenko beam theory


def test_run_febio_says_how_to_get_it(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(FEBioNotInstalled, match="febio.org"):
        run_febio(tmp_path / "x.feb")


def test_boundary_facets_owners_and_surface_edges():
    nodes, tets = structured_box((2.0, 1.0, 1.0), (2, 1, 1))
    facets, owner = boundary_facets(tets, return_owner=True)
    assert len(facets) == 2 * (2 + 4 * 2)  # 2 x 1 x 1 cells: 10 boundary squares, two triangles each
    for f, o in zip(facets, owner):
        assert set(f) <= set(tets[o])
    # outward: facet normals point away from the owning tet's centroid
    normal = np.cross(nodes[facets[:, 1]] - nodes[facets[:, 0]], nodes[facets[:, 2]] - nodes[facets[:, 0]])
    assert (np.einsum("ij,ij->i", normal, nodes[facets].mean(axis=1) - nodes[tets[owner]].mean(axis=1)) > 0).all()
    # a closed surface has no boundary edge; one triangle off leaves its three edges, reversed by no neighbour
    from fea.model import TRI6_EDGES

    assert len(boundary_facets(facets, TRI6_EDGES)) == 0
    open_edges = boundary_facets(facets[1:], TRI6_EDGES)
    assert {frozenset(e) for e in open_edges.tolist()} == {
        frozenset(e) for e in facets[0][[[0, 1], [1, 2], [2, 0]]].tolist()
    }
