"""Tooth models from the phantom: mesh invariants, loads, .feb export and the solved response."""

from dataclasses import replace

import numpy as np
import pytest

from dentdb.phantom import tooth_landmarks, tooth_mesh
from fea.febio import read_feb, write_feb
from fea.loads import build_model, check_contact_closes, detect_cusps, parse_load
from fea.materials import load_materials
from fea.model import boundary_facets
from fea.quality import check_valid
from fea.solve import rigid_root_estimate, solve_linear
from fea.tetmesh import REGIONS, phantom_surfaces, tooth_model_mesh, tooth_size

TOOTH = "mandibular_premolar"


STAGES_SEEN = []  # the meshing stages the module's tooth reported, for a progress bar


@pytest.fixture(scope="module")
def tooth():
    return tooth_model_mesh(phantom_surfaces(TOOTH, voxel_mm=0.3), size=1.0, pdl_thickness=0.25, pdl_layers=2,
                            progress=STAGES_SEEN.append)


def test_meshing_reports_its_stages(tooth):
    assert STAGES_SEEN[-2:] == ["bone block and volume mesh", "quality report"]
    assert STAGES_SEEN[0].endswith(": surfaces and PDL layers") and len(STAGES_SEEN) == 3


@pytest.fixture(scope="module")
def tipping(tooth):
    solutions = {}
    for preset in ("dissertation-2014", "literature"):
        model = build_model(tooth, load_materials(preset), "tipping:2N")
        solutions[preset] = (model, solve_linear(model))
    return solutions


def test_mesh_quality_invariants(tooth):
    q = tooth.quality
    assert q["inverted"] == 0 and q["zero_volume"] == 0
    assert q["min_dihedral_deg"] > 3.0
    assert q["layers_pdl"] >= 2
    assert set(q["regions"]) == {"enamel", "dentine", "pdl", "bone"}
    check_valid(q, min_dihedral_deg=3.0, min_layers=2)
    with pytest.raises(ValueError, match="layers"):
        check_valid(q, min_layers=3)


def test_pdl_is_a_conforming_shell_of_the_given_thickness(tooth):
    nodes, tets = tooth.nodes, tooth.tets
    pdl = tooth.region == REGIONS.index("pdl")
    inner, outer = tooth.root_nodes[0], tooth.pdl_outer_nodes[0]
    # thickness: every bone-side node is 0.25 mm from the root surface (offset along normals)
    from scipy.spatial import cKDTree

    gap = cKDTree(nodes[inner]).query(nodes[outer])[0]
    assert np.median(gap) == pytest.approx(0.25, abs=0.01) and gap.min() > 0.2
    # volume = thickness x root area (to first order in thickness / curvature)
    root_faces = boundary_facets(tets[pdl])
    on_root = np.isin(root_faces, inner).all(axis=1)
    tri = nodes[root_faces[on_root]]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    assert tooth.quality["regions"]["pdl"]["volume_mm3"] == pytest.approx(0.25 * area, rel=0.08)
    # conforming: the only mesh boundary facets on the PDL lie in the crest plane (its free rim)
    outer_faces = boundary_facets(tets)
    on_pdl_sides = np.isin(outer_faces, np.concatenate([inner, outer])).all(axis=1)
    in_crest = np.isclose(nodes[outer_faces][:, :, 2], tooth.params["crest_z_mm"]).all(axis=1)
    assert not (on_pdl_sides & ~in_crest).any()


def test_cusp_detection_matches_phantom_landmarks():
    """Molar cusps as height maxima of the crown surface, against the phantom's cusp tips."""
    surface = tooth_mesh("mandibular_molar", {}, "tooth", voxel_mm=0.3)
    crown = surface.faces[surface.vertices[surface.faces][:, :, 2].min(axis=1) > 0]
    tips = detect_cusps(surface.vertices, crown)
    truth = np.array([v for k, v in tooth_landmarks("mandibular_molar", {}).items() if k.startswith("cusp_")])
    assert len(tips) == len(truth) == 4
    dist = np.linalg.norm(tips[:, None, :] - truth[None], axis=2).min(axis=1)
    assert dist.max() < 0.6  # mm


def test_occlusal_load_split_over_cusps_and_feb_round_trip(tooth, tmp_path):
    model = build_model(tooth, load_materials("dissertation-2014"), parse_load("occlusal:200N"))
    patches = model.params["load"]["patches"]
    assert len(patches) == model.params["load"]["n_cusps"] >= 1
    total = sum(np.array(p["force_N"]) for p in patches.values())
    assert np.allclose(total, [0, 0, -200.0])
    back = read_feb(write_feb(model, tmp_path / "occlusal.feb"))
    assert [p.name for p in back.parts] == [p.name for p in model.parts]
    assert back.element_sets["PDL"].size == tooth.quality["regions"]["pdl"]["elements"]
    for load in back.surface_loads:
        facets = back.surfaces[load.surface]
        tri = back.nodes[facets]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
        assert np.allclose(load.value * area, [0, 0, -200.0 / len(patches)])


def test_tipping_response(tipping, tooth):
    model, sol = tipping["dissertation-2014"]
    assert np.allclose(sol.params["load_resultant_N"], [0, -2.0, 0], atol=1e-9)
    # equilibrium: the fixed bone base carries the whole load
    assert np.allclose(sol.reaction[tooth.base_nodes].sum(axis=0), [0, 2.0, 0], atol=1e-6)
    u = sol.displacement
    assert np.isfinite(u).all()
    crown = tooth.crown_nodes[0]
    tip = crown[np.argmax(tooth.nodes[crown, 2])]
    # the crown moves with the force (-y), the apex much less: tipping about a point in the root
    assert u[tip, 1] < 0
    apex = tooth.root_nodes[0][np.argmin(tooth.nodes[tooth.root_nodes[0], 2])]
    assert abs(u[apex, 1]) < 0.5 * abs(u[tip, 1])
    # moment equilibrium about the origin: reactions balance the moment of the patch traction
    facets = model.surfaces["tipping_patch"]
    tri = model.nodes[facets]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    moment = np.cross((area[:, None] * tri.mean(axis=1)).sum(axis=0), model.surface_loads[0].value)
    reaction_moment = np.cross(model.nodes, sol.reaction).sum(axis=0)
    assert np.allclose(reaction_moment + moment, 0, atol=1e-6 * np.abs(moment).max())
    # pressure side (lingual, -y) of the cervical PDL is compressed, the buccal side in tension
    start = model.part_offsets()[[p.name for p in model.parts].index("pdl_part")]
    elems = model.part("pdl_part").elements
    centre = model.nodes[elems].mean(axis=1)
    cervical = centre[:, 2] > tooth.params["crest_z_mm"] - 2.0
    hydro = sol.stress[start : start + len(elems), :3].mean(axis=1)
    assert hydro[cervical & (centre[:, 1] < 0)].mean() < 0 < hydro[cervical & (centre[:, 1] > 0)].mean()


def test_tipping_is_linear(tipping, tooth):
    """Doubling the load doubles every displacement and stress (a linear model, exact traction
    scaling): u(4 N) = 2 u(2 N) to 1e-9 relative."""
    model2, sol2 = tipping["dissertation-2014"]
    sol4 = solve_linear(build_model(tooth, load_materials("dissertation-2014"), "tipping:4N"))
    scale = np.abs(sol2.displacement).max()
    assert np.abs(sol4.displacement - 2 * sol2.displacement).max() < 1e-9 * scale
    assert np.abs(sol4.von_mises - 2 * sol2.von_mises).max() < 1e-9 * sol2.von_mises.max()


def _root_facets(tooth):
    pdl = tooth.region == REGIONS.index("pdl")
    facets = boundary_facets(tooth.tets[pdl])
    return facets[np.isin(facets, tooth.root_nodes[0]).all(axis=1)]


def test_tipping_matches_rigid_root_on_pdl_foundation(tipping, tooth):
    """Literature PDL (0.67 MPa) between a tooth and bone >= 2000x stiffer: the tooth moves as
    a rigid body on a thin elastic layer (Winkler foundation, `rigid_root_estimate`). The
    estimate leaves out the bone's and the tooth's compliance (+, ~1 % at 2000x), the layer's
    lateral squeeze (+) and tet4's stiffening of the v = 0.45 layer (-); 15 % covers these
    (measured: crown tip 1.7 %, rotation 5 %, PDL normal stress 2 %), while a wrong modulus,
    thickness or load (confined vs unconfined layer alone is 2.7x) fails."""
    model, sol = tipping["literature"]
    pdl = load_materials("literature")["pdl"]
    root = _root_facets(tooth)
    q = rigid_root_estimate(model, root, pdl.E, pdl.v, tooth.params["pdl_thickness_mm"])
    crown = tooth.crown_nodes[0]
    tip = crown[np.argmax(tooth.nodes[crown, 2])]
    estimate_tip = q[:3] + np.cross(q[3:], tooth.nodes[tip])
    assert np.linalg.norm(sol.displacement[tip]) == pytest.approx(np.linalg.norm(estimate_tip), rel=0.15)
    # the crown's rigid rotation (least-squares fit of the crown nodes' displacement)
    x = tooth.nodes[crown]
    design = np.concatenate(
        [np.broadcast_to(np.eye(3), (len(x), 3, 3)), -np.cross(x[:, None, :], np.eye(3)[None]).transpose(0, 2, 1)],
        axis=2,
    )
    fit = np.linalg.lstsq(design.reshape(-1, 6), sol.displacement[crown].ravel(), rcond=None)[0]
    assert np.linalg.norm(fit[3:]) == pytest.approx(np.linalg.norm(q[3:]), rel=0.15)
    assert np.dot(fit[3:], q[3:]) / (np.linalg.norm(fit[3:]) * np.linalg.norm(q[3:])) > 0.98
    # PDL normal stress on the root: element next to each root facet against k_n x normal motion
    start = model.part_offsets()[[p.name for p in model.parts].index("pdl_part")]
    facets, owners = boundary_facets(model.part("pdl_part").elements, return_owner=True)
    owner_of = {tuple(sorted(f)): o for f, o in zip(facets.tolist(), owners.tolist())}
    owner = np.array([owner_of[tuple(sorted(f))] for f in root.tolist()])
    tri = tooth.nodes[root]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    n = cross / (2 * area[:, None])  # out of the PDL, into the tooth
    sx, sy, sz, sxy, syz, sxz = sol.stress[start + owner].T
    sigma = np.array([[sx, sxy, sxz], [sxy, sy, syz], [sxz, syz, sz]]).transpose(2, 0, 1)
    fe_normal = np.einsum("fi,fij,fj->f", n, sigma, n)
    k_n = pdl.E * (1 - pdl.v) / ((1 + pdl.v) * (1 - 2 * pdl.v)) / tooth.params["pdl_thickness_mm"]
    motion = q[:3] + np.cross(q[3:], tri.mean(axis=1))
    estimate_normal = k_n * np.einsum("fi,fi->f", motion, n)  # tooth moving into the PDL compresses it
    rms = lambda s: np.sqrt((area * s**2).sum() / area.sum())  # noqa: E731
    assert rms(fe_normal) == pytest.approx(rms(estimate_normal), rel=0.15)
    assert np.corrcoef(fe_normal, estimate_normal)[0, 1] > 0.9


def test_softer_literature_pdl_moves_tooth_more(tipping, tooth):
    crown = tooth.crown_nodes[0]
    u_diss = np.linalg.norm(tipping["dissertation-2014"][1].displacement[crown], axis=1).max()
    u_lit = np.linalg.norm(tipping["literature"][1].displacement[crown], axis=1).max()
    # 100x softer PDL (68.9 -> 0.67 MPa): the crown moves several times more (not 100x: the bone
    # and the tooth carry part of the compliance with the stiff PDL, and tet4 stiffens the thin
    # v = 0.45 layer)
    assert u_lit / u_diss > 5


@pytest.mark.slow
def test_tet10_is_more_compliant_than_tet4(tooth, tipping):
    """tet4 locks in the near-incompressible PDL (v = 0.45) and in bending: the quadratic model
    of the same mesh moves more, by a few per cent at v = 0.45 (measured +6.9 %; bound 15 %),
    and stays within 15 % of the rigid-root estimate (measured +5 %)."""
    model4, sol4 = tipping["literature"]
    model10 = build_model(tooth, load_materials("literature"), "tipping:2N", order=2)
    sol10 = solve_linear(model10)
    crown = tooth.crown_nodes[0]
    u4 = np.linalg.norm(sol4.displacement[crown], axis=1).max()
    u10 = np.linalg.norm(sol10.displacement[crown], axis=1).max()
    assert 1.0 < u10 / u4 < 1.15
    pdl = load_materials("literature")["pdl"]
    q = rigid_root_estimate(model4, _root_facets(tooth), pdl.E, pdl.v, tooth.params["pdl_thickness_mm"])
    tip = crown[np.argmax(tooth.nodes[crown, 2])]
    estimate = np.linalg.norm(q[:3] + np.cross(q[3:], tooth.nodes[tip]))
    assert np.linalg.norm(sol10.displacement[tip]) == pytest.approx(estimate, rel=0.15)


@pytest.fixture(scope="module")
def touching_pair():
    from fea.tetmesh import phantom_pair

    return tooth_model_mesh(phantom_pair(TOOTH, TOOTH, gap=0.0, voxel_mm=0.3), size=1.2)


def test_contact_gap_the_push_cannot_close_is_refused_unless_allowed(touching_pair, tmp_path):
    """0.301 mm between the teeth; 3 N moves the pushed crown a few micrometres: the teeth never
    touch, which is an error unless allowed; the allowed deck says so and keeps the contact."""
    model = build_model(
        touching_pair, load_materials("dissertation-2014"), parse_load("contact:3N,gap=0.301mm", allow_gap=True)
    )
    info = model.params["load"]
    # the check build_model makes on this load case without --allow-gap
    with pytest.raises(ValueError, match=r"closes .* um of the 301 um gap.*--allow-gap"):
        check_contact_closes(parse_load("contact:3N,gap=0.301mm"), info)
    assert info["initial_gap_mm"] == 0.301 and info["initial_gap_source"] == "given"
    assert 0 < info["closing_without_contact_mm"] < 0.01
    assert info["contact_force_N"] == 0.0
    assert info["gap_after_loading_mm"] == pytest.approx(0.301 - info["closing_without_contact_mm"])
    assert set(model.surfaces) == {"push_patch", "contact_a_patch", "contact_b_patch"}
    back = read_feb(write_feb(model, tmp_path / "open.feb"))
    assert "contact force 0 N" in back.title
    (contact,) = back.contacts
    # FEBio sees the declared gap: its gap function is offset by (measured - declared)
    assert contact.offset_mm == pytest.approx(info["measured_gap_mm"] - 0.301)
    assert contact.check_force_N == 0.0 and np.allclose(contact.direction, info["direction"])


def test_contact_force_closes_the_measured_gap(touching_pair):
    """Touching phantom crowns: the mesh keeps a gap of a few micrometres (straight-edged
    facets), 10 N closes it; the contact force makes the gap after loading zero, checked on a
    separate solve of the written load case, and the fixed base carries exactly the push."""
    pair = touching_pair
    assert pair.quality["inverted"] == 0 and pair.quality["layers_pdl"] >= 2
    model = build_model(pair, load_materials("dissertation-2014"), "contact:10N")
    info = model.params["load"]
    gap0 = info["initial_gap_mm"]
    assert info["initial_gap_source"] == "measured on the mesh" and 0 <= gap0 < 0.02
    # the pushed tooth alone would close more than the gap, so the neighbour is loaded
    assert info["closing_without_contact_mm"] > gap0
    force = info["contact_force_N"]
    # identical teeth share a closed contact's push about equally; the gap takes some of it
    assert 0.05 * 10.0 < force < 0.6 * 10.0
    (contact,) = model.contacts
    assert contact.check_force_N == force and contact.offset_mm == pytest.approx(info["measured_gap_mm"] - gap0)
    sol = solve_linear(model)
    d = np.array(info["direction"])
    move_a = (sol.displacement[np.unique(model.surfaces["contact_a_patch"])] @ d).mean()
    move_b = (sol.displacement[np.unique(model.surfaces["contact_b_patch"])] @ d).mean()
    assert move_a > move_b > 0  # both teeth move with the push, the gap closes
    assert gap0 - (move_a - move_b) == pytest.approx(0.0, abs=1e-6 * gap0 + 1e-9)
    # equilibrium: the contact pair is internal, the base reaction balances the push alone
    assert np.allclose(sol.reaction[pair.base_nodes].sum(axis=0), -10.0 * d, atol=1e-6)
    # our solve puts the contact force R on the two contact patches; without it the gap overlaps
    free = solve_linear(replace(model, contacts=[]))
    overlap = (free.displacement[np.unique(model.surfaces["contact_a_patch"])] @ d).mean() - (
        free.displacement[np.unique(model.surfaces["contact_b_patch"])] @ d
    ).mean()
    assert overlap > gap0 + 1e-6


def test_region_volumes_match_the_phantom(tooth):
    """Enamel by element centroids and the remeshed tooth keep the true volumes within a few %."""
    from dentdb.phantom import tooth_mesh

    truth = {s: tooth_mesh(TOOTH, {}, s, voxel_mm=0.2).volume for s in ("enamel", "dentine")}
    got = {k: v["volume_mm3"] for k, v in tooth.quality["regions"].items()}
    assert got["enamel"] == pytest.approx(truth["enamel"], rel=0.08)
    # dentine (pulp is a void) plus enamel: the tooth minus its pulp, within the chordal error
    assert got["enamel"] + got["dentine"] == pytest.approx(truth["enamel"] + truth["dentine"], rel=0.06)


def test_pulp_region_and_cortical_shell_options():
    from dentdb.phantom import tooth_mesh

    mesh = tooth_model_mesh(
        phantom_surfaces("mandibular_incisor", voxel_mm=0.3), size=1.0, pulp="region", cortical_thickness=1.0
    )
    regions = mesh.quality["regions"]
    assert set(regions) == {"enamel", "dentine", "pulp", "pdl", "cortical_bone", "trabecular_bone"}
    assert "pulp_fallback" not in mesh.params
    truth = tooth_mesh("mandibular_incisor", {}, "pulp", voxel_mm=0.2).volume
    assert regions["pulp"]["volume_mm3"] == pytest.approx(truth, rel=0.1)
    # cortical shell: every cortical element centroid lies within 1 mm of the block's outer faces
    lo, hi = (np.array(v) for v in mesh.params["bone_box_mm"])
    cortical = mesh.region == REGIONS.index("cortical_bone")
    c = mesh.nodes[mesh.tets[cortical]].mean(axis=1)
    depth = np.minimum(np.min(c - lo, axis=1), np.min(hi - c, axis=1))
    assert depth.max() < 1.0
    model = build_model(mesh, load_materials("literature"), "occlusal:200N")
    assert {m.name: m.E for m in model.materials}["cortical_bone"] == 13700.0


def test_pdl_stress_png_and_results_vtu(tipping, tooth, tmp_path):
    """The root surface under the PDL, coloured by PDL hydrostatic stress: tipping compresses
    one side (blue) and stretches the other (red); the VTU carries the solution as solved."""
    import matplotlib.image
    import meshio

    from fea.results import root_facets, write_pdl_png, write_results_vtu

    model, sol = tipping["literature"]
    facets, owner = root_facets(model)
    assert np.array_equal(np.unique(facets), np.sort(tooth.root_nodes[0]))
    assert np.all(np.isin(owner, model.element_sets["PDL"]))
    img = matplotlib.image.imread(write_pdl_png(model, sol, tmp_path / "pdl.png"))
    assert img.shape[1] > 2 * img.shape[0] > 600
    red = (img[..., 0] > 0.6) & (img[..., 2] < 0.45)
    blue = (img[..., 2] > 0.6) & (img[..., 0] < 0.45)
    assert red.sum() > 500 and blue.sum() > 500
    vtu = meshio.read(write_results_vtu(model, sol, tmp_path / "tipping.vtu"))
    assert np.allclose(vtu.point_data["displacement"], sol.displacement)
    assert np.allclose(vtu.cell_data["hydrostatic"][0], sol.stress[:, :3].mean(axis=1))
    assert np.allclose(vtu.cell_data["principal"][0], sol.principal)


def test_element_size_scales_with_the_tooth():
    # the same number of surface triangles for every tooth: 0.6 mm premolar, 0.8 mm molar
    assert tooth_size(phantom_surfaces("mandibular_premolar")) == pytest.approx(0.6)
    assert tooth_size(phantom_surfaces("mandibular_molar")) == pytest.approx(0.8)
    pair = [phantom_surfaces("mandibular_premolar")] * 2
    assert tooth_size(pair) == pytest.approx(0.85)  # twice the area: sqrt(2) x 0.6


def test_graded_interior_keeps_the_surfaces_and_the_pdl_and_drops_interior_nodes(tooth):
    uniform = tooth_model_mesh(phantom_surfaces(TOOTH, voxel_mm=0.3), size=1.0, graded=False)
    assert tooth.params["graded"] and not uniform.params["graded"]
    pdl = REGIONS.index("pdl")
    # the surfaces are meshed before the volumes: the same root surface and PDL prisms
    assert np.array_equal(tooth.tets[tooth.region == pdl], uniform.tets[uniform.region == pdl])
    assert [len(n) for n in tooth.root_nodes] == [len(n) for n in uniform.root_nodes]
    tooth_regions = np.isin(tooth.region, [REGIONS.index("enamel"), REGIONS.index("dentine")])
    uniform_regions = np.isin(uniform.region, [REGIONS.index("enamel"), REGIONS.index("dentine")])
    assert tooth_regions.sum() < 0.8 * uniform_regions.sum()
    check_valid(tooth.quality, min_dihedral_deg=3.0, min_layers=2)
