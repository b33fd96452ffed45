"""FEBio 4.0 `.feb` writer and reader for `fea.model.FEModel`, logfile reader, VTU export.

The writer produces `<febio_spec version="4.0">` with the sections in the order FEBio Studio
writes them: Module (solid), Control (static, one time step per load fraction, `<solver
type="solid">` with `<optimize_bw>0</optimize_bw>` and, for a ramp without contact,
`<reform_each_time_step>0</reform_each_time_step>`), Material, Mesh (Nodes in the order of
`fea.model.profile_order`, one Elements block per part, NodeSet, ElementSet, Surface,
SurfacePair), MeshDomains (one SolidDomain per part, `mat=` the material's name), Boundary
(`zero displacement`), Loads (`surface_load` traction / pressure, `nodal_load` nodal_force, all
scaled by load controller 1), Contact (`sliding-elastic`), LoadData (the ramp: 0 at t = 0, the
model's `load_fractions` at the end of the steps, t = 1 at the last), Output (plotfile
variables and the logfiles `fea.results` reads). The FEBio 4 reader is strict (an unknown tag or
attribute is an error) and checks no connectivity, so `write_feb` calls `fea.model.validate`
first and refuses an inconsistent model.

The node order and one factorisation per run keep FEBio fast with its skyline solver (every
build without MKL): its cost grows with the square of the stiffness matrix's column heights, and
a tooth deck in the mesher's node order may not finish its first factorisation for many minutes.

Units are mm, N, MPa (written into the header comment). Lists are comma-separated (FEBio
silently drops space-separated set members). The parameters that produced the model are kept in
a second comment (`dentdb-params: {json}`), which FEBio ignores and `read_feb` restores; the
contact force our own solver applies instead of a contact is a comment inside the contact
(`dentdb-check: {json}`).

`read_feb` reads back what `write_feb` writes (and refuses tags it does not know), so tests can
check the structure of a deck without FEBio.
"""

from __future__ import annotations

import json
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from dentdb.atomic import atomic_path, write_text

from .model import (
    ELEMENT_NODES,
    FACET_FOR_ELEMENT,
    ContactPair,
    FEModel,
    FixedBC,
    InvalidModel,
    LogEntry,
    Material,
    NodalLoad,
    Part,
    SurfaceLoad,
    profile_order,
    rcm_order,
    renumber_nodes,
    validate,
)

UNITS_COMMENT = "units: length mm, force N, stress and modulus MPa, time s (static: pseudo-time 0..1)"
_PARAMS_PREFIX = "dentdb-params: "
_CHECK_PREFIX = "dentdb-check: "


def _num(x: float) -> str:
    # float() first: a numpy scalar's repr ("np.float64(1.0)") is rejected by FEBio.
    return format(float(x), ".10g")


def _vec(v) -> str:
    return ",".join(_num(x) for x in v)


def _ids(idx) -> str:
    return ",".join(str(int(i) + 1) for i in idx)


def _comment_safe(text: str) -> str:
    """`text` made legal inside an XML comment: no run of two or more '-', no trailing '-'."""
    return re.sub("-{2,}", "-", text).rstrip("-")


STRESS_LOG = "sx;sy;sz;sxy;syz;sxz;s1;s2;s3"
# plotfile variables FEBio Studio shows for a solid model (contact ones only with contact)
PLOT_VARIABLES = ("displacement", "stress", "Lagrange strain", "reaction forces")
CONTACT_PLOT_VARIABLES = ("contact pressure", "contact gap")


def default_logs(stem: str) -> list[LogEntry]:
    """The logfiles `fea.results` reads back: node displacement of every node and the stress
    tensor with principal stresses of every element (files beside the .feb, named after `stem`)."""
    return [
        LogEntry("node", "ux;uy;uz", f"{stem}_displacement.csv"),
        LogEntry("element", STRESS_LOG, f"{stem}_stress.csv"),
    ]


def feb_text(model: FEModel, node_order: str = "profile", optimize_bw: bool = False) -> str:
    """The .feb document for a validated model (see `write_feb`)."""
    validate(model)
    orders = {"profile": profile_order, "rcm": rcm_order}
    if node_order in orders:
        model = renumber_nodes(model, orders[node_order](model))
    elif node_order != "given":
        raise ValueError(f"node_order={node_order!r}: expected 'profile', 'rcm' or 'given'")
    from dentdb import __version__

    params = json.dumps(model.params, sort_keys=True, default=str).replace("--", "\\u002d\\u002d")
    out = [
        '<?xml version="1.0" encoding="ISO-8859-1"?>',
        f"<!-- {_comment_safe(model.title)}: written by dentdb {__version__} (fea.febio); {UNITS_COMMENT} -->",
        f"<!-- {_PARAMS_PREFIX}{params} -->",
        '<febio_spec version="4.0">',
        '\t<Module type="solid"/>',
    ]
    out += _control(model, optimize_bw) + _materials(model) + _mesh(model)
    out += ["\t<MeshDomains>"]
    out += [f'\t\t<SolidDomain name="{p.name}" mat="{p.material}"/>' for p in model.parts]
    out += ["\t</MeshDomains>"] + _boundary(model) + _loads(model) + _contact(model)
    out += [
        "\t<LoadData>",
        '\t\t<load_controller id="1" name="ramp" type="loadcurve">',
        "\t\t\t<interpolate>LINEAR</interpolate>",
        "\t\t\t<extend>CONSTANT</extend>",
        "\t\t\t<points>" + "".join(f"<pt>{_num(t)},{_num(f)}</pt>" for t, f in _load_points(model)) + "</points>",
        "\t\t</load_controller>",
        "\t</LoadData>",
    ]
    out += _output(model) + ["</febio_spec>", ""]
    return "\n".join(out)


def _load_points(model: FEModel) -> list[tuple[float, float]]:
    """(time, load factor) of the ramp: 0 at t = 0, `load_fractions[k]` at the end of step k."""
    n = model.time_steps
    return [(0.0, 0.0)] + [((k + 1) / n, float(f)) for k, f in enumerate(model.load_fractions)]


def _control(model: FEModel, optimize_bw: bool) -> list[str]:
    # optimize_bw off by default: FEBio's own renumbering would replace the writer's node order,
    # which gives its skyline solver a smaller profile (fea.model.profile_order).
    solver = ['\t\t<solver type="solid">', f"\t\t\t<optimize_bw>{int(optimize_bw)}</optimize_bw>"]
    if model.time_steps > 1 and not model.contacts:
        # a factorisation is nearly all of a skyline run's time: later steps start from the
        # first step's stiffness and FEBio's quasi-Newton updates (it refactorises when they
        # stop converging); with contact the stiffness changes as crowns touch, so each step
        # reforms it (FEBio's default)
        solver.append("\t\t\t<reform_each_time_step>0</reform_each_time_step>")
    solver.append("\t\t</solver>")
    return (
        [
            "\t<Control>",
            "\t\t<analysis>STATIC</analysis>",
            f"\t\t<time_steps>{int(model.time_steps)}</time_steps>",
            f"\t\t<step_size>{_num(1.0 / int(model.time_steps))}</step_size>",
        ]
        + solver
        + ["\t</Control>"]
    )


def _materials(model: FEModel) -> list[str]:
    out = ["\t<Material>"]
    for i, m in enumerate(model.materials, start=1):
        out += [
            f'\t\t<material id="{i}" name="{m.name}" type="{m.type}">',
            f"\t\t\t<density>{_num(m.density)}</density>",
            f"\t\t\t<E>{_num(m.E)}</E>",
            f"\t\t\t<v>{_num(m.v)}</v>",
            "\t\t</material>",
        ]
    return out + ["\t</Material>"]


def _mesh(model: FEModel) -> list[str]:
    out = ["\t<Mesh>", '\t\t<Nodes name="nodes">']
    out += [f'\t\t\t<node id="{i + 1}">{_vec(p)}</node>' for i, p in enumerate(np.asarray(model.nodes, float))]
    out.append("\t\t</Nodes>")
    for p, start in zip(model.parts, model.part_offsets()):
        out.append(f'\t\t<Elements type="{p.element_type}" name="{p.name}">')
        out += [f'\t\t\t<elem id="{start + j + 1}">{_ids(e)}</elem>' for j, e in enumerate(np.asarray(p.elements))]
        out.append("\t\t</Elements>")
    for name, idx in model.node_sets.items():
        out.append(f'\t\t<NodeSet name="{name}">{_ids(idx)}</NodeSet>')
    for name, idx in model.element_sets.items():
        out.append(f'\t\t<ElementSet name="{name}">{_ids(idx)}</ElementSet>')
    ftype = FACET_FOR_ELEMENT[model.element_type]
    for name, fac in model.surfaces.items():
        out.append(f'\t\t<Surface name="{name}">')
        out += [f'\t\t\t<{ftype} id="{j + 1}">{_ids(f)}</{ftype}>' for j, f in enumerate(np.asarray(fac))]
        out.append("\t\t</Surface>")
    for c in model.contacts:
        out += [
            f'\t\t<SurfacePair name="{c.name}">',
            f"\t\t\t<primary>{c.primary}</primary>",
            f"\t\t\t<secondary>{c.secondary}</secondary>",
            "\t\t</SurfacePair>",
        ]
    return out + ["\t</Mesh>"]


def _boundary(model: FEModel) -> list[str]:
    out = ["\t<Boundary>"]
    for bc in model.fixed:
        out += [
            f'\t\t<bc name="{bc.name}" type="zero displacement" node_set="{bc.node_set}">',
            "\t\t\t" + "".join(f"<{d}_dof>{int(d in bc.dofs)}</{d}_dof>" for d in "xyz"),
            "\t\t</bc>",
        ]
    return out + ["\t</Boundary>"]


def _loads(model: FEModel) -> list[str]:
    out = ["\t<Loads>"]
    for load in model.surface_loads:
        out.append(f'\t\t<surface_load name="{load.name}" type="{load.kind}" surface="{load.surface}">')
        if load.kind == "traction":
            out.append(f'\t\t\t<scale lc="{load.load_controller}">1</scale>')
            out.append(f"\t\t\t<traction>{_vec(load.value)}</traction>")
        else:
            out.append(f'\t\t\t<pressure lc="{load.load_controller}">{_num(load.value)}</pressure>')
        out.append("\t\t</surface_load>")
    for load in model.nodal_loads:
        out += [
            f'\t\t<nodal_load name="{load.name}" type="nodal_force" node_set="{load.node_set}">',
            f'\t\t\t<value lc="{load.load_controller}">{_vec(load.value)}</value>',
            "\t\t</nodal_load>",
        ]
    return out + ["\t</Loads>"]


# Contact parameters written besides the ones a ContactPair sets: frictionless penalty contact
# with automatic penalty scaling, two-pass (neither crown is the primary one), search radius
# 0.1 mm, symmetric stiffness (the skyline solver of builds without MKL is symmetric only).
_CONTACT_FIXED = (
    ("laugon", "PENALTY"),
    ("auto_penalty", "1"),
    ("two_pass", "1"),
    ("search_radius", "0.1"),
    ("symmetric_stiffness", "1"),
)


def _contact(model: FEModel) -> list[str]:
    if not model.contacts:
        return []
    out = ["\t<Contact>"]
    for c in model.contacts:
        out.append(f'\t\t<contact name="{c.name}" type="sliding-elastic" surface_pair="{c.name}">')
        out += [f"\t\t\t<{k}>{v}</{k}>" for k, v in _CONTACT_FIXED]
        out += [f"\t\t\t<penalty>{_num(c.penalty)}</penalty>", f"\t\t\t<offset>{_num(c.offset_mm)}</offset>"]
        # our own solve's stand-in for the contact (FEBio has no such parameter: kept in a comment)
        check = {"force_N": float(c.check_force_N), "direction": [float(x) for x in c.direction]}
        out.append(f"\t\t\t<!-- {_CHECK_PREFIX}{json.dumps(check)} -->")
        out.append("\t\t</contact>")
    return out + ["\t</Contact>"]


def _output(model: FEModel) -> list[str]:
    variables = PLOT_VARIABLES + (CONTACT_PLOT_VARIABLES if model.contacts else ())
    out = ["\t<Output>", '\t\t<plotfile type="febio">']
    out += [f'\t\t\t<var type="{v}"/>' for v in variables]
    out.append("\t\t</plotfile>")
    if model.logs:
        out.append("\t\t<logfile>")
        for log in model.logs:
            where = f' elem_set="{log.element_set}"' if log.element_set else ""
            out.append(f'\t\t\t<{log.kind}_data data="{log.data}" delim="," file="{log.file}"{where}/>')
        out.append("\t\t</logfile>")
    return out + ["\t</Output>"]


def write_feb(model: FEModel, path: str | Path, node_order: str = "profile", optimize_bw: bool = False) -> Path:
    """Validate `model` and write it as an FEBio 4.0 deck; returns the path.

    Parameters
    ----------
    node_order : "profile" (default) writes the nodes in the order that makes FEBio's skyline
        factorisation cheapest (`fea.model.profile_order`), "rcm" in reverse Cuthill-McKee
        order, "given" in the model's order. The deck read back with `read_feb` has the
        written numbering.
    optimize_bw : write FEBio's ``<optimize_bw>1</optimize_bw>``, so that FEBio renumbers the
        equations itself (by its level-structure algorithm) instead of keeping the deck's order.

    Raises `fea.model.InvalidModel` (naming the offending set, element or facet) and writes
    nothing when the model is inconsistent.
    """
    return write_text(path, feb_text(model, node_order, optimize_bw), encoding="ISO-8859-1")


class FebFormatError(ValueError):
    """A .feb file that `read_feb` does not understand (not written by `write_feb`)."""


def _ints(text: str | None, where: str) -> np.ndarray:
    try:
        return np.array([int(x) for x in (text or "").split(",") if x.strip()], dtype=np.int64)
    except ValueError as exc:
        raise FebFormatError(f"{where}: non-integer list entry ({exc})") from None


def _floats(text: str | None, where: str) -> np.ndarray:
    try:
        return np.array([float(x) for x in (text or "").split(",")], dtype=float)
    except ValueError as exc:
        raise FebFormatError(f"{where}: non-numeric value ({exc})") from None


def _expect(el: ET.Element, allowed: set[str], where: str) -> None:
    for child in el:
        if not isinstance(child.tag, str):
            continue  # comment
        if child.tag not in allowed:
            raise FebFormatError(f"{where}: unknown tag <{child.tag}>")


def _child(parent: ET.Element, tag: str, where: str) -> ET.Element:
    el = parent.find(tag)
    if el is None:
        raise FebFormatError(f"<{where}> has no required <{tag}>")
    return el


def _attr(el: ET.Element, name: str, where: str) -> str:
    value = el.get(name)
    if value is None:
        raise FebFormatError(f"<{where}> has no required attribute {name}=")
    return value


def _number(text: str | None, where: str, kind=float):
    try:
        return kind(text)
    except (TypeError, ValueError):
        raise FebFormatError(f"<{where}>: expected a number, got {text!r}") from None


def read_feb(path: str | Path) -> FEModel:
    """Read a `.feb` written by `write_feb` back into an `FEModel` (0-based indices).

    Strict like FEBio: a missing required section, tag or attribute, or an unknown one, raises
    `FebFormatError` with a one-line message naming the file and the tag; a deck whose model is
    inconsistent raises `fea.model.InvalidModel` naming the file.
    """
    path = Path(path)
    parser = ET.XMLParser(target=ET.TreeBuilder(insert_comments=True))
    try:
        root = ET.parse(path, parser=parser).getroot()
    except ET.ParseError as exc:
        raise FebFormatError(f"{path}: not well-formed XML ({exc})") from None
    except OSError as exc:
        raise FebFormatError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        model = _model_from_root(root, path)
    except FebFormatError as exc:
        raise FebFormatError(f"{path}: {exc}") from None
    try:
        validate(model)
    except InvalidModel as exc:
        raise InvalidModel(f"{path}: {exc}") from None
    return model


def _model_from_root(root: ET.Element, path: Path) -> FEModel:
    if root.tag != "febio_spec" or root.get("version") != "4.0":
        raise FebFormatError(f"root is <{root.tag} version={root.get('version')!r}>, expected febio_spec version 4.0")
    params, title = _read_comments(path)
    _expect(
        root,
        {"Module", "Control", "Material", "Mesh", "MeshDomains", "Boundary", "Loads", "Contact", "LoadData", "Output"},
        "febio_spec",
    )
    if _child(root, "Module", "febio_spec").get("type") != "solid":
        raise FebFormatError("Module type must be 'solid'")
    time_steps = _read_control(_child(root, "Control", "febio_spec"))
    materials = _read_materials(_child(root, "Material", "febio_spec"))
    mesh = _child(root, "Mesh", "febio_spec")
    nodes, parts, node_sets, element_sets, surfaces = _read_mesh(mesh)
    _read_domains(_child(root, "MeshDomains", "febio_spec"), parts)
    surface_loads, nodal_loads = _read_loads(root.find("Loads"))
    load_fractions = _read_load_fractions(_child(root, "LoadData", "febio_spec"), time_steps)
    return FEModel(
        nodes=nodes,
        materials=materials,
        parts=parts,
        node_sets=node_sets,
        surfaces=surfaces,
        element_sets=element_sets,
        fixed=_read_boundary(root.find("Boundary")),
        surface_loads=surface_loads,
        nodal_loads=nodal_loads,
        logs=_read_logs(root.find("Output")),
        contacts=_read_contacts(root.find("Contact"), mesh),
        load_fractions=load_fractions,
        title=title,
        params=params,
    )


def _read_comments(path: Path) -> tuple[dict, str]:
    """The model's parameters and title from the two header comments `feb_text` writes."""
    params, title = {}, ""
    with open(path, encoding="ISO-8859-1") as fh:
        head = fh.read(200000)
    for chunk in head.split("<!--")[1:3]:
        body = chunk.split("-->", 1)[0].strip()
        if body.startswith(_PARAMS_PREFIX):
            try:
                params = json.loads(body[len(_PARAMS_PREFIX) :])
            except ValueError:
                raise FebFormatError("dentdb-params comment is not valid JSON") from None
        elif ": written by dentdb" in body:
            title = body.split(": written by dentdb", 1)[0]
    return params, title


def _read_control(control: ET.Element) -> int:
    _expect(control, {"analysis", "time_steps", "step_size", "solver"}, "Control")
    solver = _child(control, "solver", "Control")
    if solver.get("type") != "solid":
        raise FebFormatError('Control needs <solver type="solid"/>')
    _expect(solver, {"optimize_bw", "reform_each_time_step"}, "solver")
    return _number(_child(control, "time_steps", "Control").text, "time_steps", int)


def _read_load_fractions(load_data: ET.Element, time_steps: int) -> tuple[float, ...]:
    """The load factor at the end of each time step, from the ramp `feb_text` writes."""
    _expect(load_data, {"load_controller"}, "LoadData")
    curve = _child(load_data, "load_controller", "LoadData")
    _expect(curve, {"interpolate", "extend", "points"}, "load_controller")
    points = [_floats(pt.text, "load_controller pt") for pt in _child(curve, "points", "load_controller")]
    times = [(k + 1) / time_steps for k in range(time_steps)]
    if (len(points) != time_steps + 1 or any(len(p) != 2 for p in points) or not np.allclose(points[0], 0)
            or not np.allclose([p[0] for p in points[1:]], times)):
        raise FebFormatError(f"load_controller: expected the points (0,0) and one per time step at t = k/{time_steps}")
    return tuple(float(p[1]) for p in points[1:])


def _read_materials(section: ET.Element) -> list[Material]:
    materials = []
    _expect(section, {"material"}, "Material")
    for i, m in enumerate(section.findall("material"), start=1):
        where = f"material {m.get('name')}"
        if _number(_attr(m, "id", where), f"{where} id", int) != i:
            raise FebFormatError(f"Material: ids must run 1..N, got {m.get('id')} at position {i}")
        _expect(m, {"density", "E", "v"}, where)
        materials.append(
            Material(
                _attr(m, "name", where),
                _number(_child(m, "E", where).text, f"{where} E"),
                _number(_child(m, "v", where).text, f"{where} v"),
                _attr(m, "type", where),
                _number(m.findtext("density", "1"), f"{where} density"),
            )
        )
    return materials


def _read_nodes(mesh: ET.Element) -> np.ndarray:
    node_blocks = mesh.findall("Nodes")
    if len(node_blocks) != 1:
        raise FebFormatError(f"Mesh: expected one <Nodes> block, got {len(node_blocks)}")
    node_els = node_blocks[0].findall("node")
    ids = np.array([_number(_attr(n, "id", "node"), "node id", int) for n in node_els])
    if not np.array_equal(ids, np.arange(1, len(ids) + 1)):
        raise FebFormatError("Nodes: ids must run 1..n in increasing order")
    coords = [_floats(n.text, f"node {n.get('id')}") for n in node_els]
    bad = next((i for i, c in enumerate(coords) if len(c) != 3), None)
    if bad is not None or not coords:
        where = f" (node {bad + 1} has {len(coords[bad])})" if bad is not None else ""
        raise FebFormatError(f"Nodes: every <node> needs three coordinates x,y,z{where}")
    return np.array(coords)


def _read_parts(mesh: ET.Element) -> list[Part]:
    """Element blocks (material filled in from MeshDomains later), ids consecutive across blocks."""
    parts, next_id = [], 1
    for block in mesh.findall("Elements"):
        name = _attr(block, "name", "Elements")
        etype = _attr(block, "type", f"Elements {name}")
        if etype not in ELEMENT_NODES:
            raise FebFormatError(f"Elements {name}: type {etype!r} not supported")
        els = block.findall("elem")
        eids = np.array([_number(_attr(e, "id", f"Elements {name} elem"), "elem id", int) for e in els])
        if not np.array_equal(eids, np.arange(next_id, next_id + len(eids))):
            raise FebFormatError(f"Elements {name}: element ids must continue consecutively from {next_id}")
        next_id += len(eids)
        conn = [_ints(e.text, f"elem {e.get('id')}") for e in els]
        if any(len(c) != ELEMENT_NODES[etype] for c in conn):
            raise FebFormatError(f"Elements {name}: every {etype} <elem> needs {ELEMENT_NODES[etype]} node ids")
        parts.append(Part(name, "", etype, np.array(conn).reshape(len(conn), ELEMENT_NODES[etype]) - 1))
    if not parts:
        raise FebFormatError("<Mesh> has no required <Elements>")
    return parts


def _read_mesh(mesh: ET.Element):
    """(nodes, parts, node sets, element sets, surfaces), 0-based."""
    _expect(mesh, {"Nodes", "Elements", "NodeSet", "ElementSet", "Surface", "SurfacePair"}, "Mesh")
    nodes, parts = _read_nodes(mesh), _read_parts(mesh)
    node_sets = {
        _attr(s, "name", "NodeSet"): _ints(s.text, f"NodeSet {s.get('name')}") - 1 for s in mesh.findall("NodeSet")
    }
    element_sets = {
        _attr(s, "name", "ElementSet"): _ints(s.text, f"ElementSet {s.get('name')}") - 1
        for s in mesh.findall("ElementSet")
    }
    surfaces = {}
    for s in mesh.findall("Surface"):
        name = _attr(s, "name", "Surface")
        facets = [f for f in s if isinstance(f.tag, str)]
        if any(f.tag not in ("tri3", "tri6") for f in facets):
            raise FebFormatError(f"Surface {name}: only tri3/tri6 facets are supported")
        rows = [_ints(f.text, f"Surface {name}") for f in facets]
        if len({len(r) for r in rows}) > 1:
            raise FebFormatError(f"Surface {name}: facets with different node counts")
        surfaces[name] = np.array(rows) - 1
    return nodes, parts, node_sets, element_sets, surfaces


def _read_domains(domains: ET.Element, parts: list[Part]) -> None:
    """Set each part's material from its SolidDomain."""
    _expect(domains, {"SolidDomain"}, "MeshDomains")
    by_name = {p.name: p for p in parts}
    for d in domains.findall("SolidDomain"):
        name = _attr(d, "name", "SolidDomain")
        if name not in by_name:
            raise FebFormatError(f"SolidDomain {name!r} names no Elements block")
        by_name[name].material = _attr(d, "mat", f"SolidDomain {name}")
    for p in parts:
        if not p.material:
            raise FebFormatError(f"<MeshDomains> has no <SolidDomain> for Elements {p.name!r}")


def _read_boundary(boundary: ET.Element | None) -> list[FixedBC]:
    fixed = []
    if boundary is None:
        return fixed
    _expect(boundary, {"bc"}, "Boundary")
    for bc in boundary.findall("bc"):
        name = _attr(bc, "name", "bc")
        if bc.get("type") != "zero displacement":
            raise FebFormatError(f"bc {name}: type {bc.get('type')!r} not supported")
        _expect(bc, {"x_dof", "y_dof", "z_dof"}, f"bc {name}")
        dofs = tuple(d for d in "xyz" if (bc.findtext(f"{d}_dof") or "0").strip() == "1")
        fixed.append(FixedBC(name, _attr(bc, "node_set", f"bc {name}"), dofs))
    return fixed


def _read_surface_load(sl: ET.Element) -> SurfaceLoad:
    name = _attr(sl, "name", "surface_load")
    where = f"surface_load {name}"
    kind = sl.get("type")
    if kind == "traction":
        _expect(sl, {"scale", "traction"}, where)
        scale = _child(sl, "scale", where)
        value = _number(scale.text, f"{where} scale") * _floats(_child(sl, "traction", where).text, where)
        lc = _number(scale.get("lc", "1"), f"{where} lc", int)
    elif kind == "pressure":
        _expect(sl, {"pressure"}, where)
        pressure = _child(sl, "pressure", where)
        value = _number(pressure.text, f"{where} pressure")
        lc = _number(pressure.get("lc", "1"), f"{where} lc", int)
    else:
        raise FebFormatError(f"{where}: type {kind!r} not supported")
    return SurfaceLoad(name, _attr(sl, "surface", where), kind, value, lc)


def _read_loads(loads: ET.Element | None) -> tuple[list[SurfaceLoad], list[NodalLoad]]:
    if loads is None:
        return [], []
    _expect(loads, {"surface_load", "nodal_load"}, "Loads")
    surface_loads = [_read_surface_load(sl) for sl in loads.findall("surface_load")]
    nodal_loads = []
    for nl in loads.findall("nodal_load"):
        name = _attr(nl, "name", "nodal_load")
        where = f"nodal_load {name}"
        if nl.get("type") != "nodal_force":
            raise FebFormatError(f"{where}: type {nl.get('type')!r} not supported")
        _expect(nl, {"value"}, where)
        value = _child(nl, "value", where)
        nodal_loads.append(
            NodalLoad(
                name,
                _attr(nl, "node_set", where),
                _floats(value.text, where),
                _number(value.get("lc", "1"), f"{where} lc", int),
            )
        )
    return surface_loads, nodal_loads


def _read_contacts(contact: ET.Element | None, mesh: ET.Element) -> list[ContactPair]:
    if contact is None:
        return []
    pairs = {}
    for sp in mesh.findall("SurfacePair"):
        name = _attr(sp, "name", "SurfacePair")
        _expect(sp, {"primary", "secondary"}, f"SurfacePair {name}")
        pairs[name] = (
            _child(sp, "primary", f"SurfacePair {name}").text,
            _child(sp, "secondary", f"SurfacePair {name}").text,
        )
    _expect(contact, {"contact"}, "Contact")
    contacts = []
    for c in contact.findall("contact"):
        name = _attr(c, "name", "contact")
        where = f"contact {name}"
        if c.get("type") != "sliding-elastic":
            raise FebFormatError(f"{where}: type {c.get('type')!r} not supported")
        pair = _attr(c, "surface_pair", where)
        if pair not in pairs:
            raise FebFormatError(f"{where}: surface_pair {pair!r} names no <SurfacePair>")
        _expect(c, {k for k, _ in _CONTACT_FIXED} | {"penalty", "offset"}, where)
        check = [
            x.text.strip()[len(_CHECK_PREFIX) :]
            for x in c
            if not isinstance(x.tag, str) and x.text.strip().startswith(_CHECK_PREFIX)
        ]
        if len(check) != 1:
            raise FebFormatError(f"{where}: no '{_CHECK_PREFIX.strip()}' comment (not written by dentdb)")
        try:
            info = json.loads(check[0])
            force, direction = float(info["force_N"]), np.array(info["direction"], float)
        except (ValueError, KeyError, TypeError):
            raise FebFormatError(f"{where}: the '{_CHECK_PREFIX.strip()}' comment is not valid") from None
        contacts.append(
            ContactPair(
                name,
                *pairs[pair],
                direction,
                force,
                _number(c.findtext("offset", "0"), f"{where} offset"),
                _number(c.findtext("penalty", "1"), f"{where} penalty"),
            )
        )
    return contacts


def _read_logs(output: ET.Element | None) -> list[LogEntry]:
    logs = []
    if output is None:
        return logs
    _expect(output, {"plotfile", "logfile"}, "Output")
    logfile = output.find("logfile")
    if logfile is not None:
        _expect(logfile, {"node_data", "element_data"}, "logfile")
        for entry in logfile:
            if isinstance(entry.tag, str):
                logs.append(
                    LogEntry(
                        entry.tag.split("_")[0],
                        _attr(entry, "data", entry.tag),
                        _attr(entry, "file", entry.tag),
                        entry.get("elem_set"),
                    )
                )
    return logs


def read_logfile(path: str | Path) -> list[tuple[float, np.ndarray]]:
    """Parse an FEBio logfile (`*Step`/`*Time`/`*Data` blocks of `id,v1,v2,...` rows).

    Returns [(time, array (rows, 1 + n_values))] in file order; the first column is the 1-based
    node or element id.
    """
    blocks, time, rows = [], None, []
    for line in Path(path).read_text().splitlines():
        line = line.strip()
        if line.startswith("*Time"):
            if time is not None:
                blocks.append((time, np.array(rows, float)))
            time, rows = float(line.split("=")[1]), []
        elif line and not line.startswith("*"):
            rows.append([float(x) for x in line.replace(",", " ").split()])
    if time is not None:
        blocks.append((time, np.array(rows, float)))
    return blocks


def write_vtu(model: FEModel, path: str | Path, point_data: dict | None = None, cell_data: dict | None = None) -> Path:
    """Write the mesh as VTU (ParaView) with `region` (part index + 1) and `material` ids per
    cell, plus any solved fields (point arrays (n, ...) and cell arrays (M, ...))."""
    import meshio

    elems, part_of = model.all_elements()
    cell_type = "tetra" if model.element_type == "tet4" else "tetra10"
    mat_index = {m.name: i + 1 for i, m in enumerate(model.materials)}
    cells = {"region": [part_of + 1], "material": [np.array([mat_index[model.parts[i].material] for i in part_of])]}
    for k, v in (cell_data or {}).items():
        cells[k] = [np.asarray(v)]
    mesh = meshio.Mesh(
        np.asarray(model.nodes, float),
        [(cell_type, elems)],
        point_data={k: np.asarray(v) for k, v in (point_data or {}).items()},
        cell_data=cells,
    )
    with atomic_path(path) as tmp:
        mesh.write(str(tmp), file_format="vtu")  # the temporary name has no .vtu suffix
    return Path(path)
