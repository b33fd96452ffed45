"""Anatomical landmarks: 3D Slicer markup files and automatic detection on tooth meshes.

Landmarks are ``dict[str, ndarray(3)]`` (label -> LPS mm), in file order. Slicer stores points in
LPS or RAS; RAS files are converted on reading (x and y change sign), so everything in dentdb is
LPS, and files are written in the coordinate system asked for.
"""
from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np
import trimesh

from .distances import MeshQuery, as_trimesh

MARKUPS_SCHEMA = ("https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/"
                  "Markups/Resources/Schema/markups-schema-v1.0.3.json#")
FCSV_COLUMNS = "id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID"
#: RAS <-> LPS is the same sign flip of x and y in both directions.
RAS_LPS = np.array([-1.0, -1.0, 1.0])


def _coordinate_flip(system: str, path) -> np.ndarray:
    """Multiplier that converts coordinates given in `system` to LPS (and back)."""
    key = str(system).strip().upper()
    if key in ("LPS", "1"):
        return np.ones(3)
    if key in ("RAS", "0"):
        return RAS_LPS
    raise ValueError(f"{path}: unknown coordinate system {system!r} (expected LPS or RAS)")


def _add(landmarks: dict, label: str, position, path) -> None:
    if label in landmarks:
        raise ValueError(f"{path}: duplicate landmark label {label!r}")
    position = np.asarray(position, dtype=np.float64)
    if position.shape != (3,) or not np.isfinite(position).all():
        raise ValueError(f"{path}: landmark {label!r} has no finite 3D position: {position!r}")
    landmarks[label] = position


def read_markups_json(path) -> dict[str, np.ndarray]:
    """Control points of a Slicer ``.mrk.json`` file (all markups in it), in LPS mm.

    Points whose ``positionStatus`` is not ``defined`` (placeholders never placed) are skipped; a
    markup without ``coordinateSystem`` is taken as LPS, Slicer's storage default.
    """
    path = Path(path)
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: not a readable markups JSON file ({error})") from None
    if not isinstance(document, dict) or not isinstance(document.get("markups"), list):
        raise ValueError(f"{path}: no 'markups' list; not a Slicer markups file")
    landmarks: dict[str, np.ndarray] = {}
    for m, markup in enumerate(document["markups"]):
        flip = _coordinate_flip(markup.get("coordinateSystem", "LPS"), path)
        units = markup.get("coordinateUnits", "mm")
        if units != "mm":
            raise ValueError(f"{path}: coordinateUnits {units!r} not supported (expected mm)")
        for k, point in enumerate(markup.get("controlPoints", [])):
            if point.get("positionStatus", "defined") != "defined":
                continue
            label = point.get("label") or point.get("id") or f"{markup.get('type', 'M')}-{m}-{k}"
            if "position" not in point:
                raise ValueError(f"{path}: control point {label!r} has no position")
            _add(landmarks, str(label), np.asarray(point["position"], dtype=float) * flip, path)
    return landmarks


def write_markups_json(path, landmarks: dict, coordinate_system: str = "LPS") -> Path:
    """Write LPS landmarks as one Slicer point list (``.mrk.json``) in LPS or RAS."""
    path = Path(path)
    flip = _coordinate_flip(coordinate_system, path)
    points = [{"id": str(i + 1), "label": str(label),
               "position": (np.asarray(xyz, dtype=float) * flip).tolist(),
               "positionStatus": "defined"}
              for i, (label, xyz) in enumerate(landmarks.items())]
    document = {"@schema": MARKUPS_SCHEMA,
                "markups": [{"type": "Fiducial", "coordinateSystem": coordinate_system.upper(),
                             "coordinateUnits": "mm", "controlPoints": points}]}
    path.write_text(json.dumps(document, indent=2), encoding="utf-8")
    return path


def read_fcsv(path) -> dict[str, np.ndarray]:
    """Points of a Slicer ``.fcsv`` file, in LPS mm.

    The ``# CoordinateSystem`` header may say LPS, RAS or the old numeric codes (0 = RAS,
    1 = LPS); files without it predate LPS storage and are RAS. Columns are located by the
    ``# columns`` header when present (Slicer 5 appends unnamed status columns, ignored here).
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as error:
        raise ValueError(f"{path}: cannot read ({error})") from None
    system, columns = "RAS", FCSV_COLUMNS.split(",")
    rows = []
    for line in lines:
        if line.startswith("#"):
            key, _, value = line[1:].partition("=")
            if key.strip().lower() == "coordinatesystem":
                system = value.strip()
            elif key.strip().lower() == "columns":
                columns = [c.strip() for c in value.split(",")]
        elif line.strip():
            rows.append(line)
    try:
        ix, iy, iz = (columns.index(c) for c in ("x", "y", "z"))
    except ValueError:
        raise ValueError(f"{path}: '# columns' header lacks x, y or z") from None
    label_column = columns.index("label") if "label" in columns else None
    flip = _coordinate_flip(system, path)
    landmarks: dict[str, np.ndarray] = {}
    for n, fields in enumerate(csv.reader(rows)):
        try:
            xyz = np.array([float(fields[ix]), float(fields[iy]), float(fields[iz])])
        except (IndexError, ValueError):
            raise ValueError(f"{path}: point row {n + 1} has no numeric x, y, z") from None
        label = fields[label_column] if label_column is not None and label_column < len(fields) else ""
        _add(landmarks, label or fields[0] or f"F-{n + 1}", xyz * flip, path)
    return landmarks


def write_fcsv(path, landmarks: dict, coordinate_system: str = "LPS") -> Path:
    """Write LPS landmarks as a Slicer ``.fcsv`` file in LPS or RAS."""
    path = Path(path)
    flip = _coordinate_flip(coordinate_system, path)
    buffer = io.StringIO()
    buffer.write("# Markups fiducial file version = 4.11\n")
    buffer.write(f"# CoordinateSystem = {coordinate_system.upper()}\n")
    buffer.write(f"# columns = {FCSV_COLUMNS}\n")
    writer = csv.writer(buffer, lineterminator="\n")
    for i, (label, xyz) in enumerate(landmarks.items()):
        x, y, z = np.asarray(xyz, dtype=float) * flip
        writer.writerow([i, repr(float(x)), repr(float(y)), repr(float(z)), 0, 0, 0, 1, 1, 1, 0,
                         label, "", ""])
    path.write_text(buffer.getvalue(), encoding="utf-8")
    return path


def _is_markups_json(path: Path) -> bool:
    return path.name.lower().endswith(".json")


def read_landmarks(path) -> dict[str, np.ndarray]:
    """Read ``.mrk.json`` or ``.fcsv`` landmarks into LPS (chosen by file name)."""
    path = Path(path)
    if _is_markups_json(path):
        return read_markups_json(path)
    if path.suffix.lower() == ".fcsv":
        return read_fcsv(path)
    raise ValueError(f"{path}: unknown landmark file type (expected .mrk.json or .fcsv)")


def write_landmarks(path, landmarks: dict, coordinate_system: str = "LPS") -> Path:
    """Write landmarks as ``.mrk.json`` or ``.fcsv`` (chosen by file name)."""
    path = Path(path)
    if _is_markups_json(path):
        return write_markups_json(path, landmarks, coordinate_system)
    if path.suffix.lower() == ".fcsv":
        return write_fcsv(path, landmarks, coordinate_system)
    raise ValueError(f"{path}: unknown landmark file type (expected .mrk.json or .fcsv)")


def landmark_array(landmarks, names=None, what: str = "landmarks") -> np.ndarray:
    """(L, 3) array of landmarks: a dict taken in `names` order (default: its own), or an array."""
    if isinstance(landmarks, dict):
        names = list(landmarks) if names is None else list(names)
        missing = [n for n in names if n not in landmarks]
        if missing:
            raise ValueError(f"{what}: missing landmark(s) {missing}")
        points = np.array([landmarks[n] for n in names], dtype=np.float64).reshape(-1, 3)
    else:
        points = np.asarray(landmarks, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"{what}: expected an (L, 3) array or a dict, got shape {points.shape}")
    return points


def shared_names(*landmark_dicts) -> list[str]:
    """Landmark names present in every dict, in the first dict's order."""
    first = landmark_dicts[0]
    return [n for n in first if all(n in d for d in landmark_dicts[1:])]

# ----------------------------------------------------------------------------------------------
# Automatic detection
#: Cusp tips per tooth family, each with its direction from the crown centre as an angle (degrees)
#: around the occlusal axis measured from mesial towards buccal; detected tips are named by a
#: one-to-one assignment to these directions.
CUSPS = {"molar": (("cusp_mesiobuccal", 45.0), ("cusp_distobuccal", 135.0),
                   ("cusp_distolingual", 225.0), ("cusp_mesiolingual", 315.0)),
         "premolar": (("cusp_buccal", 90.0), ("cusp_lingual", 270.0)),
         "canine": (("cusp_tip", 90.0),),
         "incisor": ()}
INCISAL = ("incisal_mesial", "incisal_distal", "incisal_mid")
#: Root apices per tooth type, named by their direction from the long axis (mesial, buccal) or "apex".
ROOTS = {"mandibular_molar": (("apex_mesial", (1, 0)), ("apex_distal", (-1, 0))),
         "third_molar": (("apex_mesial", (1, 0)), ("apex_distal", (-1, 0))),
         "deciduous_molar": (("apex_mesial", (1, 0)), ("apex_distal", (-1, 0))),
         "maxillary_molar": (("apex_mesiobuccal", (1, 0.6)), ("apex_distobuccal", (-1, 0.6)),
                             ("apex_palatal", (0, -1)))}
SINGLE_ROOT = (("apex", (0, 0)),)
CERVICAL = ("cervical_mesial", "cervical_distal", "cervical_buccal", "cervical_lingual")
FAMILIES = {"molar": ("mandibular_molar", "maxillary_molar", "third_molar", "deciduous_molar"),
            "premolar": ("mandibular_premolar", "maxillary_premolar"),
            "canine": ("maxillary_canine", "mandibular_canine"),
            "incisor": ("maxillary_incisor", "mandibular_incisor")}
#: Least distance of two cusp tips as a fraction of the crown's larger extent: the tips of a
#: crown with wide cusps (thick enamel) sit as little as ~0.2 x its extent apart.
CUSP_SEPARATION = 0.15
#: Cusp tips lie in this top fraction of the crown's height above the cervical level.
CUSP_ZONE = 0.4
#: Crown vertices whose normal is within this cosine of the occlusal axis make the occlusal plane.
OCCLUSAL_NORMAL_COS = 0.7


class MissingLandmarksWarning(UserWarning):
    """`detect_landmarks` found fewer landmarks than the tooth type has."""


def _family(tooth_type: str) -> str:
    for family, members in FAMILIES.items():
        if tooth_type in members:
            return family
    known = ", ".join(t for members in FAMILIES.values() for t in members)
    raise ValueError(f"tooth_type: {tooth_type!r} is not one of {known}")


def expected_landmarks(tooth_type: str) -> list[str]:
    """Names of every landmark `detect_landmarks` places on a tooth of this type, in its order."""
    family = _family(tooth_type)
    crown = [name for name, _ in CUSPS[family]] if CUSPS[family] else list(INCISAL)
    return crown + [name for name, _ in ROOTS.get(tooth_type, SINGLE_ROOT)] + list(CERVICAL)


def _fit_sphere(points: np.ndarray):
    """Algebraic least-squares sphere: (centre, radius)."""
    a = np.column_stack([2.0 * points, np.ones(len(points))])
    b = (points ** 2).sum(axis=1)
    solution, *_ = np.linalg.lstsq(a, b, rcond=None)
    centre = solution[:3]
    return centre, float(np.sqrt(max(solution[3] + centre @ centre, 0.0)))


def _extreme_point(vertices, seed_index, direction, radius, max_shift=None):
    """Sub-voxel extreme of a rounded tip along `direction` near vertex `seed_index`.

    A sphere fitted to the vertices within `radius` of the seed gives the tip as
    centre + r * direction (exact for spherical cusps and apices, a local cap fit otherwise).
    The tip may lie up to `max_shift` (default `radius`) from the seed: a cusp found by its
    prominence above a tilted occlusal plane sits beside its top along the occlusal axis.
    """
    near = vertices[np.linalg.norm(vertices - vertices[seed_index], axis=1) < radius]
    if len(near) < 10:
        return vertices[seed_index].copy()
    centre, r = _fit_sphere(near)
    tip = centre + r * direction
    # A poor fit (flat or saddle-shaped tip) must not move the point far from the seed.
    limit = radius if max_shift is None else max_shift
    return tip if np.linalg.norm(tip - vertices[seed_index]) < limit else vertices[seed_index].copy()


def _local_maxima(mesh: trimesh.Trimesh, value: np.ndarray, radius: float, allowed) -> list[int]:
    """Allowed vertices whose `value` no edge neighbour exceeds, at least `radius` (euclidean)
    apart, largest value first (non-maximum suppression)."""
    edges = np.asarray(mesh.edges_unique)
    beaten = np.zeros(len(value), dtype=bool)
    a, b = edges[:, 0], edges[:, 1]
    beaten[a[value[a] < value[b]]] = True
    beaten[b[value[b] < value[a]]] = True
    candidates = np.flatnonzero(allowed & ~beaten)
    vertices = np.asarray(mesh.vertices)
    kept: list[int] = []
    for i in candidates[np.argsort(value[candidates])[::-1]]:
        if all(np.linalg.norm(vertices[i] - vertices[k]) > radius for k in kept):
            kept.append(int(i))
    return kept


def _cusp_seeds(mesh, local, normals_z, crown, count, separation) -> list[int]:
    """Vertices of up to `count` cusp tips, at least `separation` apart.

    The tips are the highest local maxima of height on the crown. A crown tilted a few degrees off
    the axis, or with one side's cusps lower, can have cusps that are no local maximum of height
    (shoulders on the slope of a taller cusp); when tips are missing, the local maxima of the
    height above the least-squares occlusal plane (through the occlusal-facing crown vertices),
    out of which every such cusp stands, fill them in.
    """
    height = local[:, 2]
    occlusal = crown & (normals_z > OCCLUSAL_NORMAL_COS)
    if not occlusal.any():
        return []
    # Tips face occlusally and stand in the top part of the crown (not a bulge of its wall).
    top, cervical = height[occlusal].max(), height[crown].min()
    allowed = occlusal & (height >= top - CUSP_ZONE * (top - cervical))
    tips = _local_maxima(mesh, height, separation, allowed)[:count]
    if len(tips) < count and occlusal.sum() >= 3:
        design = np.column_stack([np.ones(occlusal.sum()), local[occlusal, :2]])
        coefficients, *_ = np.linalg.lstsq(design, height[occlusal], rcond=None)
        prominence = height - np.column_stack([np.ones(len(local)), local[:, :2]]) @ coefficients
        vertices = np.asarray(mesh.vertices)
        for i in _local_maxima(mesh, prominence, separation, allowed):
            if len(tips) == count:
                break
            if all(np.linalg.norm(vertices[i] - vertices[k]) > separation for k in tips):
                tips.append(i)
    return tips


def _assign(cost: np.ndarray) -> list[tuple[int, int]]:
    """(row, column) pairs of the one-to-one assignment with the least total cost."""
    from scipy.optimize import linear_sum_assignment

    rows, columns = linear_sum_assignment(cost)
    return list(zip(rows.tolist(), columns.tolist()))


def detect_landmarks(mesh: trimesh.Trimesh, tooth_type: str, occlusal_axis=(0.0, 0.0, 1.0),
                     mesial_axis=(1.0, 0.0, 0.0), centre=(0.0, 0.0, 0.0),
                     cervical_height: float = 0.0, refine_radius: float = 0.6) -> dict:
    """Detect cusp tips, incisal edge points, root apices and cervical points on a tooth surface.

    The mesh must be roughly in a tooth frame: `occlusal_axis` points to the crown, `mesial_axis`
    mesially, buccal is occlusal x mesial (the dentdb tooth frame: +z, +x, +y), and `centre` lies
    on the long axis. Names follow `dentdb.phantom.tooth_landmarks`; `expected_landmarks` lists
    them per type.

    - Cusp tips (molars 4, premolars 2, canines 1): the highest vertices within a radius of
      `CUSP_SEPARATION` x the crown's larger extent (cusps that are only shoulders in this
      frame: the vertices standing highest above the occlusal plane, see `_cusp_seeds`) among
      the occlusal-facing vertices of the crown's top `CUSP_ZONE`, named by a one-to-one
      assignment of their directions around the crown centre to the type's cusp directions (molars:
      mesiobuccal, distobuccal, distolingual, mesiolingual; premolars: buccal, lingual; canines:
      tip), so two tips never get one name.
    - Incisal edge (incisors): the mesial and distal ends are the tops of the rounded blade corners
      (sphere fitted around the vertex extreme along occlusal +- mesial), the midpoint their mean
      moved onto the surface.
    - Root apices: the mesh below the middle of the root length splits into one component per
      root; its PCA axis points apically and the apex is the extreme point along it; apices are
      named by a one-to-one assignment of their directions from the axis to the type's roots.
    - Cervical points: rays from ``centre + cervical_height * occlusal`` along +-mesial and
      +-buccal hit the surface (the CEJ level is not visible on an outer surface, so it is given).

    Tips are refined below the vertex spacing with a sphere fitted to the vertices within
    `refine_radius` mm. A landmark that is not there (cusps worn flat, fused roots, a cervical ray
    that misses) is left out with a `MissingLandmarksWarning` naming it; the call fails only on
    arguments that are not a tooth type or a frame.

    Returns
    -------
    dict
        Name -> (3,) ndarray in the mesh's coordinates, in `expected_landmarks` order (the call's
        arguments are its parameters).
    """
    import warnings

    mesh = as_trimesh(mesh)
    family = _family(tooth_type)
    z = np.asarray(occlusal_axis, dtype=float)
    x = np.asarray(mesial_axis, dtype=float)
    if not (np.linalg.norm(z) > 0 and np.linalg.norm(x) > 0):
        raise ValueError("occlusal_axis/mesial_axis: must be non-zero 3-vectors")
    z /= np.linalg.norm(z)
    x = x - (x @ z) * z
    if not np.linalg.norm(x) > 1e-6:
        raise ValueError("mesial_axis: must not be parallel to occlusal_axis")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    centre = np.asarray(centre, dtype=float)
    basis = np.column_stack([x, y, z])
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    local = (vertices - centre) @ basis
    height = local[:, 2]
    marks: dict[str, np.ndarray] = {}

    # Cusp tips / incisal edge
    crown = height > cervical_height
    crown_xy = local[crown, :2] if crown.any() else local[:, :2]
    crown_centre = 0.5 * (crown_xy.min(axis=0) + crown_xy.max(axis=0))
    if CUSPS[family]:
        normals_z = np.asarray(mesh.vertex_normals) @ z
        separation = CUSP_SEPARATION * np.ptp(crown_xy, axis=0).max()
        seeds = _cusp_seeds(mesh, local, normals_z, crown, len(CUSPS[family]), separation)
        tips = [_extreme_point(vertices, i, z, refine_radius, separation) for i in seeds]
        offsets = [((t - centre) @ basis)[:2] - crown_centre for t in tips]
        angles = np.degrees([np.arctan2(o[1], o[0]) for o in offsets])
        cost = np.array([[abs((a - direction + 180.0) % 360.0 - 180.0)
                          for _, direction in CUSPS[family]] for a in angles]).reshape(len(tips), -1)
        for tip, slot in _assign(cost):
            marks[CUSPS[family][slot][0]] = tips[tip]
    else:
        # The edge ends are the tops of the rounded mesial and distal corners of the blade.
        ends = []
        for sign in (1.0, -1.0):
            seed = int(np.argmax(sign * local[:, 0] + local[:, 2]))
            corner = vertices[np.linalg.norm(vertices - vertices[seed], axis=1) < refine_radius]
            centre_c, r = _fit_sphere(corner) if len(corner) >= 10 else (vertices[seed], 0.0)
            ends.append(centre_c + r * z)
        marks["incisal_mesial"], marks["incisal_distal"] = ends
        mid, _ = MeshQuery(mesh).closest_points((0.5 * (ends[0] + ends[1]))[None])
        marks["incisal_mid"] = mid[0]

    # Root apices
    roots = ROOTS.get(tooth_type, SINGLE_ROOT)
    level = 0.5 * (height.min() + cervical_height)
    below = np.all(height[np.asarray(mesh.faces)] < level, axis=1)
    parts = trimesh.Trimesh(vertices, np.asarray(mesh.faces)[below], process=False).split(
        only_watertight=False) if below.any() else []
    parts = sorted(parts, key=lambda p: len(p.vertices), reverse=True)[:len(roots)]
    apices = []
    for part in parts:
        points = np.asarray(part.vertices)
        _, _, vt = np.linalg.svd(points - points.mean(axis=0), full_matrices=False)
        axis = vt[0] if vt[0] @ z < 0 else -vt[0]
        seed = int(np.argmin(np.linalg.norm(vertices - points[np.argmax(points @ axis)], axis=1)))
        apices.append(_extreme_point(vertices, seed, axis, refine_radius))
    # Apex directions around the long axis against each root's direction (a single root: any).
    cost = np.array([[-(((a - centre) @ x) * d[0] + ((a - centre) @ y) * d[1])
                      / max(np.hypot(*d), 1e-12) for _, d in roots] for a in apices])
    for apex, slot in _assign(cost.reshape(len(apices), len(roots))):
        marks[roots[slot][0]] = apices[apex]

    # Cervical points
    query = MeshQuery(mesh)
    start = centre + cervical_height * z
    for name, direction in zip(CERVICAL, (x, -x, y, -y)):
        t_hit, face = query.cast_rays(start[None], direction[None])
        if face[0] >= 0:
            marks[name] = start + t_hit[0] * direction

    expected = expected_landmarks(tooth_type)
    missing = [name for name in expected if name not in marks]
    if missing:
        warnings.warn(MissingLandmarksWarning(
            f"{tooth_type}: {len(expected) - len(missing)} of {len(expected)} landmarks found; "
            f"missing {', '.join(missing)}"), stacklevel=2)
    return {name: marks[name] for name in expected if name in marks}


def match_names(reference: dict, landmarks: dict, tooth_type: str) -> dict:
    """Rename a tooth's cusp tips and root apices after the nearest ones of a reference tooth.

    Both landmark sets must be in one frame (an aligned group). Within each kind (cusp tips, root
    apices) the tooth's points are matched one-to-one to the reference's by least total distance
    and take their names, so a group's names agree even where the frame's mesial axis lies far
    from the teeth's own (a principal frame) and `detect_landmarks` named each tooth by angle.
    Other landmarks keep their names.
    """
    family = _family(tooth_type)
    renamed = dict(landmarks)
    for kind in ([name for name, _ in CUSPS[family]],
                 [name for name, _ in ROOTS.get(tooth_type, SINGLE_ROOT)]):
        own = [name for name in kind if name in landmarks]
        theirs = [name for name in kind if name in reference]
        if not own or not theirs:
            continue
        distance = np.linalg.norm(np.array([landmarks[n] for n in own])[:, None]
                                  - np.array([reference[n] for n in theirs])[None], axis=2)
        for name in own:
            del renamed[name]
        for i, j in _assign(distance):
            renamed[theirs[j]] = landmarks[own[i]]
    order = expected_landmarks(tooth_type)
    return {name: renamed[name] for name in sorted(renamed, key=lambda n: (
        order.index(n) if n in order else len(order)))}
