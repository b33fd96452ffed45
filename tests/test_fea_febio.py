"""FEBio 4.0 deck: writer validation, schema of what is written, and exact round trip."""

import xml.etree.ElementTree as ET

import numpy as np
import pytest

from fea.febio import FebFormatError, default_logs, read_feb, read_logfile, write_feb
from fea.model import (
    FEModel,
    FixedBC,
    InvalidModel,
    LogEntry,
    Material,
    NodalLoad,
    Part,
    SurfaceLoad,
    boundary_facets,
)
from fea.tetmesh import structured_box


def _bar(order_swap=False):
    nodes, tets = structured_box((4.0, 1.0, 1.0), (4, 2, 2))
    facets = boundary_facets(tets)
    centre = nodes[facets].mean(axis=1)
    end = facets[np.isclose(centre[:, 0], 4.0)]
    left = tets[nodes[tets].mean(axis=1)[:, 0] < 2.0]
    right = tets[nodes[tets].mean(axis=1)[:, 0] >= 2.0]
    model = FEModel(
        nodes=nodes,
        materials=[Material("stiff", 1000.0, 0.3), Material("soft", 10.0, 0.45, type="neo-Hookean")],
        parts=[Part("left", "stiff", "tet4", left), Part("right", "soft", "tet4", right)],
        node_sets={"base": np.flatnonzero(np.isclose(nodes[:, 0], 0.0)), "tip": np.array([len(nodes) - 1])},
        surfaces={"end": end},
        element_sets={"soft_set": np.arange(len(left), len(left) + len(right))},
        fixed=[FixedBC("fix", "base")],
        surface_loads=[
            SurfaceLoad("pull", "end", "traction", np.array([0.5, 0.0, 0.0])),
            SurfaceLoad("push", "end", "pressure", 0.25),
        ],
        nodal_loads=[NodalLoad("poke", "tip", np.array([0.0, 0.0, -0.1]))],
        params={"case": "bar", "size_mm": 0.5},
    )
    model.logs = default_logs("bar") + [LogEntry("element", "effective stress", "bar_soft.csv", "soft_set")]
    return model


def test_round_trip_is_exact(tmp_path):
    model = _bar()
    path = write_feb(model, tmp_path / "bar.feb", node_order="given")
    back = read_feb(path)
    assert np.array_equal(back.nodes, model.nodes)
    for a, b in zip(back.parts, model.parts):
        assert (a.name, a.material, a.element_type) == (b.name, b.material, b.element_type)
        assert np.array_equal(a.elements, b.elements)
    assert [vars(m) | {"source": ""} for m in back.materials] == [vars(m) | {"source": ""} for m in model.materials]
    for name in model.node_sets:
        assert np.array_equal(back.node_sets[name], model.node_sets[name])
    assert np.array_equal(back.surfaces["end"], model.surfaces["end"])
    assert np.array_equal(back.element_sets["soft_set"], model.element_sets["soft_set"])
    assert back.fixed == model.fixed
    assert np.allclose(back.surface_loads[0].value, [0.5, 0, 0]) and back.surface_loads[1].value == 0.25
    assert np.allclose(back.nodal_loads[0].value, [0, 0, -0.1])
    assert back.logs == model.logs and back.params == model.params and back.time_steps == model.time_steps


@pytest.mark.parametrize(
    "title, kept", [("molar --- case -- 2", "molar - case - 2"), ("a----b-", "a-b"), ("plain", "plain")]
)
def test_title_with_dashes_gives_valid_xml(tmp_path, title, kept):
    model = _bar()
    model.title = title
    path = write_feb(model, tmp_path / "bar.feb")
    ET.parse(path)  # raises ParseError on '--' inside a comment
    assert read_feb(path).title == kept


def test_schema_of_written_deck(tmp_path):
    root = ET.parse(write_feb(_bar(), tmp_path / "bar.feb")).getroot()
    assert root.tag == "febio_spec" and root.get("version") == "4.0"
    assert [c.tag for c in root] == [
        "Module",
        "Control",
        "Material",
        "Mesh",
        "MeshDomains",
        "Boundary",
        "Loads",
        "LoadData",
        "Output",
    ]
    assert root.find("Module").get("type") == "solid"
    assert root.find("Control/solver").get("type") == "solid"
    mats = root.findall("Material/material")
    assert [m.get("id") for m in mats] == ["1", "2"]
    names = {m.get("name") for m in mats}
    parts = {e.get("name") for e in root.findall("Mesh/Elements")}
    assert {d.get("mat") for d in root.findall("MeshDomains/SolidDomain")} <= names
    assert {d.get("name") for d in root.findall("MeshDomains/SolidDomain")} == parts
    node_ids = [int(n.get("id")) for n in root.findall("Mesh/Nodes/node")]
    assert node_ids == list(range(1, len(node_ids) + 1))
    elem_ids = [int(e.get("id")) for e in root.findall("Mesh/Elements/elem")]
    assert elem_ids == list(range(1, len(elem_ids) + 1))
    referenced = {int(x) for e in root.findall("Mesh/Elements/elem") for x in e.text.split(",")}
    assert referenced == set(node_ids)
    sets = {s.get("name") for s in root.findall("Mesh/NodeSet")}
    assert {bc.get("node_set") for bc in root.findall("Boundary/bc")} <= sets
    surfaces = {s.get("name") for s in root.findall("Mesh/Surface")}
    assert {sl.get("surface") for sl in root.findall("Loads/surface_load")} <= surfaces
    lcs = {lc.get("id") for lc in root.findall("LoadData/load_controller")}
    assert {e.get("lc") for e in root.iter() if e.get("lc")} <= lcs
    eset = {s.get("name") for s in root.findall("Mesh/ElementSet")}
    assert {e.get("elem_set") for e in root.findall("Output/logfile/element_data") if e.get("elem_set")} == eset
    assert root.find("Output/logfile/node_data").get("data") == "ux;uy;uz"


def _interior_facet(model):
    elems = np.concatenate([p.elements for p in model.parts])
    outer = {tuple(sorted(f)) for f in boundary_facets(elems).tolist()}
    return np.array([f for f in elems[:, [0, 1, 2]].tolist() if tuple(sorted(f)) not in outer][:1])


@pytest.mark.parametrize(
    "breaker, message",
    [
        (lambda m: m.surfaces.__setitem__("end", m.surfaces["end"][:, ::-1]), "clockwise"),
        (lambda m: m.parts[0].elements.__setitem__((0, [1, 2]), m.parts[0].elements[0, [2, 1]]), "non-positive volume"),
        (lambda m: m.fixed.append(FixedBC("ghost", "missing")), "not defined"),
        (lambda m: m.parts.__setitem__(1, Part("right", "nothing", "tet4", m.parts[1].elements)), "not defined"),
        (lambda m: m.node_sets.__setitem__("tip", np.array([10**6])), "outside"),
        (lambda m: setattr(m, "nodes", np.vstack([m.nodes, [9.0, 9.0, 9.0]])), "belong to no element"),
        (lambda m: m.materials.__setitem__(1, Material("soft", 10.0, 0.5)), "Poisson"),
        (lambda m: m.surfaces.__setitem__("end", _interior_facet(m)), "boundary facet"),
    ],
)
def test_writer_refuses_inconsistent_models(tmp_path, breaker, message):
    model = _bar()
    breaker(model)
    with pytest.raises(InvalidModel, match=message):
        write_feb(model, tmp_path / "bad.feb")
    assert not (tmp_path / "bad.feb").exists()


def test_reader_is_strict(tmp_path):
    path = write_feb(_bar(), tmp_path / "bar.feb")
    text = path.read_text(encoding="ISO-8859-1").replace("<Boundary>", "<Boundary><rigid_thing/>")
    bad = tmp_path / "bad.feb"
    bad.write_text(text, encoding="ISO-8859-1")
    with pytest.raises(FebFormatError, match="rigid_thing"):
        read_feb(bad)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda t: t[: t.index("\t<Material>")] + t[t.index("\t<Mesh>") :], "no required <Material>"),
        (lambda t: t.replace("<E>1000</E>", ""), "material stiff> has no required <E>"),
        (lambda t: t.replace('<node id="1">', "<node>"), "<node> has no required attribute id="),
        (
            lambda t: t.replace('\t\t<SolidDomain name="right" mat="soft"/>\n', ""),
            "no <SolidDomain> for Elements 'right'",
        ),
        (
            lambda t: t.replace("<time_steps>1</time_steps>", "<time_steps>ten</time_steps>"),
            "time_steps>: expected a number",
        ),
        (lambda t: t[: t.index("\t<Mesh>")] + t[t.index("\t<MeshDomains>") :], "no required <Mesh>"),
        (lambda t: t.replace('<elem id="1">1,', '<elem id="1">'), "tet4 <elem> needs 4 node ids"),
        (lambda t: t.replace('<node id="2">', '<node id="2">7,', 1), r"three coordinates x,y,z \(node 2 has 4\)"),
    ],
)
def test_reader_names_file_and_missing_tag(tmp_path, edit, message):
    text = write_feb(_bar(), tmp_path / "bar.feb", node_order="given").read_text(encoding="ISO-8859-1")
    bad = tmp_path / "bad.feb"
    bad.write_text(edit(text), encoding="ISO-8859-1")
    with pytest.raises(FebFormatError, match=message) as err:
        read_feb(bad)
    assert str(err.value).startswith(f"{bad}: ") and "\n" not in str(err.value)


def test_reader_refuses_inconsistent_deck_naming_the_file(tmp_path):
    text = write_feb(_bar(), tmp_path / "bar.feb").read_text(encoding="ISO-8859-1")
    bad = tmp_path / "bad.feb"
    bad.write_text(text.replace('<NodeSet name="base">', '<NodeSet name="base">999,'), encoding="ISO-8859-1")
    with pytest.raises(InvalidModel, match="node set 'base' refers to index 998") as err:
        read_feb(bad)
    assert str(err.value).startswith(f"{bad}: ")


def test_logfile_reader(tmp_path):
    log = tmp_path / "bar_displacement.csv"
    log.write_text(
        "*Step  = 0\n*Time  = 0\n*Data  = ux;uy;uz\n1,0,0,0\n2,0,0,0\n"
        "*Step  = 1\n*Time  = 1\n*Data  = ux;uy;uz\n1,0.5,0,-1e-3\n2,0.25,0,0\n"
    )
    blocks = read_logfile(log)
    assert [t for t, _ in blocks] == [0.0, 1.0]
    assert np.allclose(blocks[1][1], [[1, 0.5, 0, -1e-3], [2, 0.25, 0, 0]])
