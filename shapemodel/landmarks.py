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
#: Cusp tips kept per tooth type, and the names of the molar quadrants (angle sectors around the
#: occlusal axis measured from the mesial towards the buccal direction).
CUSP_COUNT = {"molar": 4, "premolar": 2, "canine": 1, "incisor": 0}
MOLAR_SECTORS = (("cusp_mesiobuccal", 45.0), ("cusp_distobuccal", 135.0),
                 ("cusp_distolingual", 225.0), ("cusp_mesiolingual", 315.0))
#: Root apices per tooth type, named by their direction from the long axis (mesial, buccal) or "apex".
ROOTS = {"mandibular_molar": (("apex_mesial", (1, 0)), ("apex_distal", (-1, 0))),
         "third_molar": (("apex_mesial", (1, 0)), ("apex_distal", (-1, 0))),
         "deciduous_molar": (("apex_mesial", (1, 0)), ("apex_distal", (-1, 0))),
         "maxillary_molar": (("apex_mesiobuccal", (1, 0.6)), ("apex_distobuccal", (-1, 0.6)),
                             ("apex_palatal", (0, -1)))}
FAMILIES = {"molar": ("mandibular_molar", "maxillary_molar", "third_molar", "deciduous_molar"),
            "premolar": ("mandibular_premolar", "maxillary_premolar"),
            "canine": ("maxillary_canine", "mandibular_canine"),
            "incisor": ("maxillary_incisor", "mandibular_incisor")}


def _family(tooth_type: str) -> str:
    for family, members in FAMILIES.items():
        if tooth_type in members:
            return family
    known = ", ".join(t for members in FAMILIES.values() for t in members)
    raise ValueError(f"tooth_type: {tooth_type!r} is not one of {known}")


def _fit_sphere(points: np.ndarray):
    """Algebraic least-squares sphere: (centre, radius)."""
    a = np.column_stack([2.0 * points, np.ones(len(points))])
    b = (points ** 2).sum(axis=1)
    solution, *_ = np.linalg.lstsq(a, b, rcond=None)
    centre = solution[:3]
    return centre, float(np.sqrt(max(solution[3] + centre @ centre, 0.0)))


def _extreme_point(vertices, seed_index, direction, radius):
    """Sub-voxel extreme of a rounded tip along `direction` near vertex `seed_index`.

    A sphere fitted to the vertices within `radius` of the seed gives the tip as
    centre + r * direction (exact for spherical cusps and apices, a local cap fit otherwise).
    """
    near = vertices[np.linalg.norm(vertices - vertices[seed_index], axis=1) < radius]
    if len(near) < 10:
        return vertices[seed_index].copy()
    centre, r = _fit_sphere(near)
    tip = centre + r * direction
    # A poor fit (flat or saddle-shaped tip) must not move the point further than the patch.
    return tip if np.linalg.norm(tip - vertices[seed_index]) < radius else vertices[seed_index].copy()


def _local_maxima(mesh: trimesh.Trimesh, height: np.ndarray, radius: float) -> list[int]:
    """Vertices highest within `radius` (euclidean), highest first (non-maximum suppression)."""
    neighbours = mesh.vertex_neighbors
    candidates = [i for i in np.argsort(height)[::-1]
                  if all(height[i] >= height[j] for j in neighbours[i])]
    kept: list[int] = []
    vertices = np.asarray(mesh.vertices)
    for i in candidates:
        if all(np.linalg.norm(vertices[i] - vertices[k]) > radius for k in kept):
            kept.append(int(i))
    return kept


def detect_landmarks(mesh: trimesh.Trimesh, tooth_type: str, occlusal_axis=(0.0, 0.0, 1.0),
                     mesial_axis=(1.0, 0.0, 0.0), centre=(0.0, 0.0, 0.0),
                     cervical_height: float = 0.0, refine_radius: float = 0.6) -> dict:
    """Detect cusp tips, incisal edge points, root apices and cervical points on a tooth surface.

    The mesh must be roughly in a tooth frame: `occlusal_axis` points to the crown, `mesial_axis`
    mesially, buccal is occlusal x mesial (the dentdb tooth frame: +z, +x, +y), and `centre` lies
    on the long axis. Names follow `dentdb.phantom.tooth_landmarks`.

    - Cusp tips (molars 4, premolars 2, canines 1): vertices highest along the occlusal axis within
      a radius of 0.25 x the crown's mesiodistal extent, the tallest kept, named by angle around
      the axis (molars: mesiobuccal, distobuccal, distolingual, mesiolingual sectors; premolars:
      buccal / lingual; canines: tip).
    - Incisal edge (incisors): the mesial and distal ends are the tops of the rounded blade corners
      (sphere fitted around the vertex extreme along occlusal +- mesial), the midpoint their mean
      moved onto the surface.
    - Root apices: the mesh below the middle of the root length splits into one component per
      root; its PCA axis points apically and the apex is the extreme point along it.
    - Cervical points: rays from ``centre + cervical_height * occlusal`` along +-mesial and
      +-buccal hit the surface (the CEJ level is not visible on an outer surface, so it is given).

    Tips are refined below the vertex spacing with a sphere fitted to the vertices within
    `refine_radius` mm.

    Returns
    -------
    dict
        Name -> (3,) ndarray in the mesh's coordinates (the call's arguments are its parameters).
    """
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
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    local = (vertices - centre) @ np.column_stack([x, y, z])
    height = local[:, 2]
    marks: dict[str, np.ndarray] = {}

    # Cusp tips / incisal edge
    crown = height > cervical_height
    width = np.ptp(local[crown, 0]) if crown.any() else np.ptp(local[:, 0])
    n_cusps = CUSP_COUNT[family]
    if n_cusps:
        tips = _local_maxima(mesh, height, 0.25 * width)[:n_cusps]
        tips = [_extreme_point(vertices, i, z, refine_radius) for i in tips]
        angles = [np.degrees(np.arctan2((t - centre) @ y, (t - centre) @ x)) % 360 for t in tips]
        if family == "molar":
            for tip, angle in zip(tips, angles):
                sector = min(MOLAR_SECTORS, key=lambda s: abs((angle - s[1] + 180) % 360 - 180))
                _add(marks, sector[0], tip, "detect_landmarks")
        elif family == "premolar":
            for tip in tips:
                side = "cusp_buccal" if (tip - centre) @ y > 0 else "cusp_lingual"
                _add(marks, side, tip, "detect_landmarks")
        else:
            marks["cusp_tip"] = tips[0]
        order = [name for name, _ in MOLAR_SECTORS] + ["cusp_buccal", "cusp_lingual", "cusp_tip"]
        marks = {name: marks[name] for name in order if name in marks}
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
    roots = ROOTS.get(tooth_type, (("apex", None),))
    level = 0.5 * (height.min() + cervical_height)
    below = np.all(height[np.asarray(mesh.faces)] < level, axis=1)
    parts = trimesh.Trimesh(vertices, np.asarray(mesh.faces)[below], process=False).split(
        only_watertight=False) if below.any() else []
    parts = sorted(parts, key=lambda p: len(p.vertices), reverse=True)[:len(roots)]
    found = []
    for part in parts:
        points = np.asarray(part.vertices)
        _, _, vt = np.linalg.svd(points - points.mean(axis=0), full_matrices=False)
        axis = vt[0] if vt[0] @ z < 0 else -vt[0]
        seed = int(np.argmin(np.linalg.norm(vertices - points[np.argmax(points @ axis)], axis=1)))
        found.append(_extreme_point(vertices, seed, axis, refine_radius))
    if len(found) != len(roots):
        raise ValueError(f"mesh: found {len(found)} root(s) below {level:.2f} mm, expected "
                         f"{len(roots)} for {tooth_type}")
    if len(roots) == 1:
        marks["apex"] = found[0]
    else:
        # Assign roots to names by the direction of their apex around the long axis.
        remaining = list(found)
        for name, direction in roots:
            d = np.asarray(direction, float) / np.linalg.norm(direction)
            scores = [(((a - centre) @ x) * d[0] + ((a - centre) @ y) * d[1]) for a in remaining]
            marks[name] = remaining.pop(int(np.argmax(scores)))

    # Cervical points
    query = MeshQuery(mesh)
    start = centre + cervical_height * z
    for name, direction in (("cervical_mesial", x), ("cervical_distal", -x),
                            ("cervical_buccal", y), ("cervical_lingual", -y)):
        t_hit, face = query.cast_rays(start[None], direction[None])
        if face[0] < 0:
            raise ValueError(f"mesh: no surface {name.split('_')[1]} of the axis at the cervical "
                             f"height {cervical_height} mm (is the mesh in a tooth frame?)")
        marks[name] = start + t_hit[0] * direction
    return marks
