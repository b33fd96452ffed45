"""FEBio's results read back, and the files a user opens: VTU for ParaView, PNG of the PDL stress.

`read_febio_results(deck, model)` reads the logfiles the deck asks for (`fea.febio.default_logs`:
``ux;uy;uz`` of every node, ``sx;sy;sz;sxy;syz;sxz;s1;s2;s3`` of every element; FEBio writes
them beside the deck as ``*Step/*Time/*Data`` blocks of ``id,v1,v2,...`` rows, a t = 0 block
first, then one per time step) and returns the state at the end of the load (t = 1, or another
step's time) as a `fea.solve.Solution`, so `fea.solve.summarize` and `fea.solve.compare` treat
FEBio's answer and ours alike. FEBio's ``s1;s2;s3`` are checked against the principal stresses
of its own stress tensor. Reactions are not read: FEBio reports none for nodes held by ``zero
displacement``. `linear_check` compares FEBio with our linear solve at a ramp's small first
step and reports how far FEBio's full-load answer departs from linear.

`write_pdl_png` draws the root surface (the PDL's tooth side) coloured by the stress of the PDL
element on it, seen from the four horizontal sides; matplotlib is imported on first use.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .febio import STRESS_LOG, read_logfile
from .model import FEModel, boundary_facets
from .solve import Solution, principal_stresses, von_mises


class ResultsError(ValueError):
    """FEBio's output files are missing, incomplete or do not belong to the deck."""


def _block_at(path: Path, time: float, count: int, what: str) -> np.ndarray:
    """The rows (count, 1 + values) of a logfile's block at `time`, ordered by id 1..count."""
    if not path.exists():
        raise ResultsError(f"{path}: missing (FEBio writes it beside the deck when the run finishes)")
    try:
        blocks = read_logfile(path)
    except (ValueError, IndexError) as exc:
        raise ResultsError(f"{path}: not an FEBio logfile ({exc})") from None
    if not blocks:
        raise ResultsError(f"{path}: holds no *Time block")
    at = [rows for t, rows in blocks if np.isclose(t, time)]
    if not at:
        raise ResultsError(f"{path}: no block at t={time:g} (blocks at t = "
                           f"{', '.join(f'{t:g}' for t, _ in blocks)}; did FEBio finish the load?)")
    rows = at[-1]
    if rows.ndim != 2 or len(rows) != count:
        raise ResultsError(f"{path}: {len(rows)} rows at t={time:g}, the deck has {count} {what}")
    rows = rows[np.argsort(rows[:, 0], kind="stable")]
    if not np.array_equal(rows[:, 0], np.arange(1, count + 1)):
        raise ResultsError(f"{path}: {what} ids do not run 1..{count}")
    return rows


def read_febio_results(deck: str | Path, model: FEModel, time: float = 1.0) -> Solution:
    """FEBio's displacement and element stresses at pseudo-time `time` (default t = 1, the end
    of the load; a ramp's time step k ends at t = k / steps) for `model` (read from `deck`)."""
    deck = Path(deck)
    node_log = next((log for log in model.logs if log.kind == "node" and log.data == "ux;uy;uz"
                     and log.element_set is None), None)
    stress_log = next((log for log in model.logs if log.kind == "element" and log.data == STRESS_LOG
                       and log.element_set is None), None)
    if node_log is None or stress_log is None:
        raise ResultsError(f"{deck}: the deck's logfiles do not record ux;uy;uz of all nodes and "
                           f"{STRESS_LOG} of all elements (re-export it with dentdb fea export)")
    n_elements = len(model.all_elements()[0])
    u = _block_at(deck.with_name(node_log.file), time, len(model.nodes), "nodes")
    s = _block_at(deck.with_name(stress_log.file), time, n_elements, "elements")
    if u.shape[1] != 4 or s.shape[1] != 10:
        raise ResultsError(f"{deck}: logfile rows have {u.shape[1] - 1} / {s.shape[1] - 1} values, "
                           "expected 3 (ux;uy;uz) and 9 (sx..sxz, s1..s3)")
    stress = s[:, 1:7]
    # FEBio's principal stresses must be those of its own tensor (a check on the column order)
    scale = max(np.abs(stress).max(), 1e-300)
    mismatch = np.abs(principal_stresses(stress) - s[:, 7:10]).max() / scale
    if mismatch > 1e-6:
        raise ResultsError(f"{deck.with_name(stress_log.file)}: s1;s2;s3 do not match the stress tensor "
                           f"(relative {mismatch:.2g}); columns are not {STRESS_LOG}")
    return Solution(u[:, 1:4], stress, von_mises(stress), None,
                    params={"solver": "FEBio", "logfiles": [node_log.file, stress_log.file], "time": time})


def linear_check(deck: str | Path, model: FEModel, ours: Solution) -> dict:
    """FEBio against our linear small-strain solve where linear theory holds, and how far FEBio's
    finite-deformation answer at the full load departs from it.

    FEBio's solid module is always finite-deformation; our solve is linear. When the deck's
    first time step ends at a load fraction f < 1 (`fea.loads.ramp`, small with a linear check),
    FEBio's state there, scaled by 1 / f, is compared with ours (`linear`: the check of the two
    solvers); otherwise, and with contact (not linear in the load: a gap closes), the full load
    is all there is, and `linear` is that comparison, which includes any large-deformation
    effect. `full_load` compares FEBio's end state with ours
    (the departure from linear theory, not a solver disagreement, when `linear` agrees).
    Returns {"load_fraction": f or None, "linear": compare(...), "full_load": compare(...)}.
    """
    from .solve import compare, scaled

    final = read_febio_results(deck, model)
    out = {"load_fraction": None, "full_load": compare(model, ours, final)}
    f = float(model.load_fractions[0])
    if f < 1.0 and not model.contacts:
        first = read_febio_results(deck, model, time=1.0 / model.time_steps)
        out.update(load_fraction=f, linear=compare(model, ours, scaled(first, 1.0 / f)))
    else:
        out["linear"] = out["full_load"]
    return out


def febio_log_facts(log: str | Path) -> dict:
    """Facts from FEBio's .log: version, equations, nonzeroes of the stiffness matrix (the
    skyline solver's profile), time steps completed, equilibrium iterations, stiffness
    reformations, FEBio's own total elapsed time and time in the linear solver (s); a key is
    present only when the log states it."""
    labels = {"nr of equations": "equations", "nr of nonzeroes in stiffness matrix": "nonzeroes",
              "number of time steps completed": "time_steps",
              "total number of equilibrium iterations": "iterations",
              "total number of stiffness reformations": "reformations"}
    facts = {}
    for line in Path(log).read_text(errors="replace").splitlines():
        text = line.strip()
        low = text.lower()
        if low.startswith("version ") and "version" not in facts:
            facts["version"] = text.split()[1]
        elif low.startswith(("total elapsed time", "time in linear solver .")) and "(" in text:
            key = "elapsed_s" if low.startswith("total") else "linear_solver_s"
            facts[key] = float(text.rsplit("(", 1)[1].split()[0])
        else:
            for label, key in labels.items():
                if low.startswith(label) and key not in facts:
                    facts[key] = int(text.rsplit(":", 1)[1].split()[0])
    return facts


def store_results(model: FEModel, deck: str | Path, solution: Solution, summary: dict) -> str | None:
    """Store a solution beside the FE model in the database the deck was exported from
    (``params["source"]["db"]``) as result ``fe_result/<deck stem>_<solver>``: nodes, elements,
    part per element, displacement, stress, principal and von Mises stresses, with the summary.
    Returns "<kind>/<name> in <db>", or None for a deck not exported from a database."""
    source = model.params.get("source") or {}
    if "db" not in source or not Path(source["db"]).is_dir():
        return None
    from dentdb import store

    deck = Path(deck)
    name = f"{deck.stem}_{str(solution.params.get('solver', 'solution')).split()[0].lower()}"
    elems, part_of = model.all_elements()
    store.open(source["db"], create=False).put_result("fe_result", name, {
        "nodes": np.asarray(model.nodes, np.float64), "elements": elems.astype(np.int64),
        "part": part_of.astype(np.int16), "displacement": solution.displacement, "stress": solution.stress,
        "principal": solution.principal, "von_mises": solution.von_mises},
        {"feb": str(deck.resolve()), "parts": [p.name for p in model.parts], "summary": summary,
         "units": "mm, N, MPa", "source": source})
    return f"fe_result/{name} in {source['db']}"


def write_results_vtu(model: FEModel, solution: Solution, path: str | Path) -> Path:
    """VTU (ParaView) of `solution`: displacement per node; stress (6), von Mises, principal
    (3) and hydrostatic stress per element; region and material ids."""
    from .febio import write_vtu

    return write_vtu(model, path, point_data={"displacement": solution.displacement},
                     cell_data={"stress": solution.stress, "von_mises": solution.von_mises,
                                "principal": solution.principal,
                                "hydrostatic": solution.stress[:, :3].mean(axis=1)})


def root_facets(model: FEModel, pdl_set: str = "PDL") -> tuple[np.ndarray, np.ndarray]:
    """The root surface: facets of the PDL elements that lie on tooth elements, with the index
    (into all elements) of the PDL element owning each."""
    elems, part_of = model.all_elements()
    pdl = np.asarray(model.element_sets[pdl_set])
    in_pdl = np.zeros(len(elems), bool)
    in_pdl[pdl] = True
    tooth_parts = [i for i, p in enumerate(model.parts) if p.material in ("enamel", "dentine", "pulp")]
    tooth_nodes = np.zeros(len(model.nodes), bool)
    tooth_nodes[elems[np.isin(part_of, tooth_parts)][:, :4].ravel()] = True
    facets, owner = boundary_facets(elems[pdl][:, :4], return_owner=True)
    on_root = tooth_nodes[facets].all(axis=1)
    return facets[on_root], pdl[owner[on_root]]


def write_pdl_png(model: FEModel, solution: Solution, path: str | Path, quantity: str = "hydrostatic",
                  title: str = "") -> Path:
    """PNG of a PDL stress on the root surface, four views around the tooth (kPa).

    quantity: "hydrostatic" (mean normal stress; blue compression, red tension), "s1", "s3"
    (largest / smallest principal stress) or "von_mises".
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from dentdb.atomic import atomic_path

    facets, owner = root_facets(model)
    values = {"hydrostatic": solution.stress[:, :3].mean(axis=1), "s1": solution.principal[:, 0],
              "s3": solution.principal[:, 2], "von_mises": solution.von_mises}[quantity][owner] * 1e3
    tri = np.asarray(model.nodes, float)[facets]
    signed = quantity != "von_mises"
    limit = float(np.percentile(np.abs(values), 99)) or 1.0
    norm = matplotlib.colors.Normalize(-limit if signed else 0.0, limit)
    cmap = plt.get_cmap("coolwarm" if signed else "viridis")
    fig = plt.figure(figsize=(12, 4.6))
    lo, hi = tri.reshape(-1, 3).min(axis=0), tri.reshape(-1, 3).max(axis=0)
    for k, (azim, side) in enumerate(((-90, "-y"), (0, "+x"), (90, "+y"), (180, "-x"))):
        ax = fig.add_subplot(1, 4, k + 1, projection="3d")
        ax.add_collection3d(Poly3DCollection(tri, facecolors=cmap(norm(values)), edgecolor="none"))
        for axis, a, b in zip("xyz", lo, hi):
            getattr(ax, f"set_{axis}lim")(a, b)
        ax.set_box_aspect(hi - lo, zoom=1.15)  # true proportions, filling the panel
        ax.view_init(elev=10, azim=azim)
        ax.set_axis_off()
        ax.set_title(f"seen from {side}", fontsize=9)
    bar = fig.colorbar(matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap), ax=fig.axes, shrink=0.7)
    bar.set_label(f"PDL {quantity.replace('_', ' ')} stress (kPa)")
    fig.suptitle((title or f"PDL {quantity.replace('_', ' ')} stress on the root surface")
                 + "\n(colour scale ends at the 99th percentile of |stress|)", fontsize=10)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return Path(path)
