"""Solving a model: FEBio when it is installed, and an independent linear-elastic check.

`solve_linear(model)` reads the same `FEModel` the `.feb` deck is written from (or the deck read
back with `fea.febio.read_feb`) and solves small-strain linear elasticity with scikit-fem:
tet4 with the one-point rule (exact for the constant strain of a linear tet), tet10 with a
4-point rule, materials per part (E, v as linear isotropic; FEBio's "isotropic elastic" is St
Venant-Kirchhoff and neo-Hookean is hyperelastic, both agreeing with the linear answer at small
strain), zero-displacement BCs per dof, traction and pressure loads integrated over their
facets, nodal forces. The system is solved by conjugate gradients preconditioned with pyamg
smoothed aggregation given the six rigid-body modes (default pyamg settings take minutes on the
same systems). Stresses are recovered per element at its centroid from our own shape-function
derivatives.

`run_febio(path)` runs `febio4 -i path` when it is on PATH (or a given executable), streaming its
console output; otherwise it raises `FEBioNotInstalled` saying where to get FEBio. Its results
are read back by `fea.results.read_febio_results` into the same `Solution`; `compare` measures
how far they are from ours.
"""

from __future__ import annotations

import shutil
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .model import TET10_EDGES, FEModel, tet10_shape_derivatives, validate

FEBIO_URL = "https://febio.org (FEBio Studio bundles the febio4 solver; put febio4 on PATH)"


class FEBioNotInstalled(RuntimeError):
    pass


class SolverFailed(RuntimeError):
    pass


@dataclass
class Solution:
    """Displacement (n, 3) mm per node; per element (at its centroid in our solve, FEBio's
    element average in its results): stress (M, 6) MPa in FEBio's order sx, sy, sz, sxy, syz,
    sxz, von Mises (M,) MPa; reaction (n, 3) N, the force the supports exert on each node (zero
    where the node is free; None when the solver did not report it); solver facts in `params`."""

    displacement: np.ndarray
    stress: np.ndarray
    von_mises: np.ndarray
    reaction: np.ndarray | None
    params: dict = field(default_factory=dict)

    @property
    def principal(self) -> np.ndarray:
        """Principal stresses (M, 3) MPa, largest first (FEBio's s1 >= s2 >= s3)."""
        return principal_stresses(self.stress)


def scaled(solution: Solution, factor: float) -> Solution:
    """`solution` with displacements, stresses and reactions multiplied by `factor`: the linear
    answer at `factor` times the load (used to bring a small-load state to the full load)."""
    return Solution(factor * solution.displacement, factor * solution.stress, abs(factor) * solution.von_mises,
                    None if solution.reaction is None else factor * solution.reaction,
                    params={**solution.params, "scaled_by": factor})


def lame(E: float, v: float) -> tuple[float, float]:
    """Lamé parameters (lambda, mu) in MPa."""
    return E * v / ((1 + v) * (1 - 2 * v)), E / (2 * (1 + v))


def von_mises(stress: np.ndarray) -> np.ndarray:
    sx, sy, sz, sxy, syz, sxz = stress.T
    return np.sqrt(0.5 * ((sx - sy) ** 2 + (sy - sz) ** 2 + (sz - sx) ** 2) + 3 * (sxy**2 + syz**2 + sxz**2))


def stress_tensors(stress: np.ndarray) -> np.ndarray:
    """(M, 3, 3) symmetric tensors from Voigt rows sx, sy, sz, sxy, syz, sxz."""
    sx, sy, sz, sxy, syz, sxz = np.asarray(stress, float).T
    return np.stack([np.stack([sx, sxy, sxz], -1), np.stack([sxy, sy, syz], -1), np.stack([sxz, syz, sz], -1)], -2)


def principal_stresses(stress: np.ndarray) -> np.ndarray:
    """Principal stresses (M, 3) MPa of Voigt rows, largest first."""
    return np.linalg.eigvalsh(stress_tensors(stress))[:, ::-1]


def _shape_gradients_at_centroid(nodes: np.ndarray, elems: np.ndarray) -> np.ndarray:
    """dN/dx (M, k, 3) at the element centroid for tet4 or tet10 (FEBio node order)."""
    if elems.shape[1] == 4:
        d = np.array([[-1, 1, 0, 0], [-1, 0, 1, 0], [-1, 0, 0, 1]], float)
    else:
        d = tet10_shape_derivatives((0.25, 0.25, 0.25))
    jt = np.einsum("ak,mkc->mac", d, nodes[elems])  # J^T: jt[m, a, c] = dx_c / dxi_a
    return np.einsum("mca,ak->mkc", np.linalg.inv(jt), d)


def element_stress(model: FEModel, displacement: np.ndarray) -> np.ndarray:
    """Linear-elastic stress (M, 6) at element centroids (order sx, sy, sz, sxy, syz, sxz)."""
    elems, part_of = model.all_elements()
    grads = _shape_gradients_at_centroid(np.asarray(model.nodes, float), elems)
    du = np.einsum("mkc,mkd->mdc", grads, displacement[elems])  # du[m, d, c] = d u_d / d x_c
    eps = 0.5 * (du + du.transpose(0, 2, 1))
    lam_mu = np.array([lame(model.material(p.material).E, model.material(p.material).v) for p in model.parts])
    lam, mu = lam_mu[part_of, 0], lam_mu[part_of, 1]
    tr = np.trace(eps, axis1=1, axis2=2)
    sig = 2 * mu[:, None, None] * eps + (lam * tr)[:, None, None] * np.eye(3)
    return np.column_stack([sig[:, 0, 0], sig[:, 1, 1], sig[:, 2, 2], sig[:, 0, 1], sig[:, 1, 2], sig[:, 0, 2]])


def _rigid_body_modes(coords: np.ndarray, comp: np.ndarray) -> np.ndarray:
    """(ndof, 6) translations and rotations evaluated at dof locations."""
    x, y, z = coords.T
    modes = np.zeros((len(comp), 6))
    for c in range(3):
        modes[comp == c, c] = 1.0
    # Rotations about x, y, z: (0, -z, y), (z, 0, -x), (-y, x, 0).
    rot = [(np.zeros_like(x), -z, y), (z, np.zeros_like(x), -x), (-y, x, np.zeros_like(x))]
    for r, field_ in enumerate(rot):
        for c in range(3):
            modes[comp == c, 3 + r] = field_[c][comp == c]
    return modes


def solve_linear(model: FEModel, tol: float = 1e-10, maxiter: int = 2000, progress=None) -> Solution:
    """Small-strain linear elastic solution of `model` (see the module docstring).

    `progress`, when given, is called after each conjugate-gradient iteration with the count so
    far. Raises `SolverFailed` when the model has no constraint, no load, or CG does not converge.
    """
    import pyamg
    from scipy.sparse.linalg import cg
    from skfem import (
        Basis,
        BilinearForm,
        ElementTetP0,
        ElementTetP1,
        ElementTetP2,
        ElementVector,
        FacetBasis,
        LinearForm,
        MeshTet,
        asm,
    )
    from skfem.helpers import ddot, dot, sym_grad, trace

    validate(model)
    t0 = time.perf_counter()
    nodes = np.asarray(model.nodes, float)
    elems, part_of = model.all_elements()
    etype = model.element_type
    corners = np.unique(elems[:, :4])
    vertex_of = np.full(len(nodes), -1)
    vertex_of[corners] = np.arange(len(corners))
    mesh = MeshTet(nodes[corners].T.copy(), vertex_of[elems[:, :4]].T.copy())
    element = ElementVector(ElementTetP1() if etype == "tet4" else ElementTetP2())
    basis = Basis(mesh, element, intorder=0 if etype == "tet4" else 2)
    # dofs (3 per node) of every model node: vertices from nodal dofs, tet10 edge nodes from the
    # skfem edge with the same two corner vertices.
    node_dofs = np.full((len(nodes), 3), -1)
    node_dofs[corners] = basis.nodal_dofs.T
    if etype == "tet10":
        edge_key = {tuple(e): i for i, e in enumerate(np.sort(mesh.edges, axis=0).T.tolist())}
        for j, (a, b) in enumerate(TET10_EDGES):
            pairs = np.sort(vertex_of[elems[:, [a, b]]], axis=1)
            idx = np.array([edge_key[tuple(p)] for p in pairs.tolist()])
            node_dofs[elems[:, 4 + j]] = basis.edge_dofs[:, idx].T
    # Element-wise Lamé parameters; skfem may reorder elements' vertices but not elements.
    p0 = Basis(mesh, ElementTetP0(), quadrature=basis.quadrature)
    lam_mu = np.array([lame(model.material(p.material).E, model.material(p.material).v) for p in model.parts])

    @BilinearForm
    def stiffness(u, v, w):
        eu, ev = sym_grad(u), sym_grad(v)
        return 2.0 * w["mu"] * ddot(eu, ev) + w["lam"] * trace(eu) * trace(ev)

    K = asm(stiffness, basis, lam=p0.interpolate(lam_mu[part_of, 0]), mu=p0.interpolate(lam_mu[part_of, 1]))
    f = np.zeros(basis.N)
    facet_key = {tuple(fc): i for i, fc in enumerate(np.sort(mesh.facets, axis=0).T.tolist())}
    for load in model.surface_loads:
        fac = np.asarray(model.surfaces[load.surface])[:, :3]
        ids = np.array([facet_key[tuple(sorted(vertex_of[fc].tolist()))] for fc in fac])
        fb = FacetBasis(mesh, element, facets=ids, intorder=2)
        if load.kind == "traction":
            tr = np.asarray(load.value, float)

            @LinearForm
            def traction(v, w, tr=tr):
                return tr[0] * v[0] + tr[1] * v[1] + tr[2] * v[2]
        else:
            p = float(load.value)

            @LinearForm
            def traction(v, w, p=p):
                return -p * dot(w.n, v)  # positive pressure pushes inward (FEBio convention)

        f += asm(traction, fb)
    for c in model.contacts:  # no contact here: its linear-complementarity force (see fea.loads)
        for surface, sign in ((c.primary, -1.0), (c.secondary, 1.0)):
            fac = np.asarray(model.surfaces[surface])[:, :3]
            ids = np.array([facet_key[tuple(sorted(vertex_of[fc].tolist()))] for fc in fac])
            area = (
                np.linalg.norm(
                    np.cross(nodes[fac[:, 1]] - nodes[fac[:, 0]], nodes[fac[:, 2]] - nodes[fac[:, 0]]), axis=1
                ).sum()
                / 2
            )
            tr = sign * c.check_force_N * np.asarray(c.direction, float) / area

            @LinearForm
            def contact_traction(v, w, tr=tr):
                return tr[0] * v[0] + tr[1] * v[1] + tr[2] * v[2]

            f += asm(contact_traction, FacetBasis(mesh, element, facets=ids, intorder=2))
    for load in model.nodal_loads:
        for c in range(3):
            np.add.at(f, node_dofs[model.node_sets[load.node_set], c], load.value[c])
    fixed = np.zeros(basis.N, bool)
    for bc in model.fixed:
        for c, d in enumerate("xyz"):
            if d in bc.dofs:
                fixed[node_dofs[model.node_sets[bc.node_set], c]] = True
    if not fixed.any():
        raise SolverFailed("model has no fixed dof: the stiffness is singular (rigid-body motion)")
    if not np.abs(f).max() > 0 and not model.contacts:
        raise SolverFailed("model has no load: the solution is zero")
    free = np.flatnonzero(~fixed)
    A = K[free][:, free].tocsr()
    b = f[free]
    comp, coords = np.empty(basis.N, int), np.empty((basis.N, 3))
    for c in range(3):
        comp[node_dofs[:, c]] = c
        coords[node_dofs[:, c]] = nodes
    t_asm = time.perf_counter() - t0
    ml = pyamg.smoothed_aggregation_solver(
        A,
        B=_rigid_body_modes(coords[free], comp[free]),
        symmetry="symmetric",
        strength="symmetric",
        max_coarse=500,
        coarse_solver="splu",
    )
    iterations = []

    def step(xk):
        iterations.append(1)
        if progress is not None:
            progress(len(iterations))

    x, info = cg(A, b, rtol=tol, maxiter=maxiter, M=ml.aspreconditioner(), callback=step)
    residual = float(np.linalg.norm(A @ x - b) / np.linalg.norm(b))
    if info != 0 or residual > 1e3 * tol:
        raise SolverFailed(
            f"CG did not converge: info={info}, relative residual {residual:.2e} after {len(iterations)} iterations"
        )
    u = np.zeros(basis.N)
    u[free] = x
    displacement = u[node_dofs]
    reaction = np.where(fixed, K @ u - f, 0.0)[node_dofs]
    stress = element_stress(model, displacement)
    return Solution(
        displacement,
        stress,
        von_mises(stress),
        reaction,
        params={
            "solver": "scikit-fem + pyamg smoothed aggregation (rigid-body modes) + CG",
            "element_type": etype,
            "quadrature_points": 1 if etype == "tet4" else 4,
            "dofs": int(basis.N),
            "free_dofs": int(len(free)),
            "cg_iterations": len(iterations),
            "relative_residual": residual,
            "tol": tol,
            "assembly_s": round(t_asm, 3),
            "total_s": round(time.perf_counter() - t0, 3),
            "load_resultant_N": [float(f[node_dofs[:, c]].sum()) for c in range(3)],
        },
    )


def _skew(c: np.ndarray) -> np.ndarray:
    """(..., 3, 3) matrices with skew(c) @ w = c x w."""
    z = np.zeros_like(c[..., 0])
    return np.stack(
        [
            np.stack([z, -c[..., 2], c[..., 1]], -1),
            np.stack([c[..., 2], z, -c[..., 0]], -1),
            np.stack([-c[..., 1], c[..., 0], z], -1),
        ],
        -2,
    )


def rigid_root_estimate(
    model: FEModel, root_facets: np.ndarray, pdl_E: float, pdl_v: float, thickness: float
) -> np.ndarray:
    """Rigid-body motion (6,) = (translation mm, rotation rad about the origin) of a rigid tooth
    held by a thin elastic PDL on rigid bone, under the model's loads: an analytic estimate
    independent of the finite-element solution (displacement at x: q[:3] + q[3:] x x).

    The PDL is a Winkler foundation over the root facets: per unit area, normal stiffness
    E (1 - v) / ((1 + v)(1 - 2v)) / thickness (a thin layer under uniaxial strain) and shear
    stiffness G / thickness. Valid when the tooth and the bone are much stiffer than the PDL.
    """
    nodes = np.asarray(model.nodes, float)
    p = nodes[np.asarray(root_facets)[:, :3]]
    cross = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    n = cross / (2 * area[:, None])
    k_n = pdl_E * (1 - pdl_v) / ((1 + pdl_v) * (1 - 2 * pdl_v)) / thickness
    k_s = pdl_E / (2 * (1 + pdl_v)) / thickness
    nn = np.einsum("fi,fj->fij", n, n)
    stiff = k_n * nn + k_s * (np.eye(3) - nn)
    b = np.concatenate([np.broadcast_to(np.eye(3), (len(p), 3, 3)), -_skew(p.mean(axis=1))], axis=2)
    K = np.einsum("f,fia,fij,fjb->ab", area, b, stiff, b)
    load = np.zeros(6)
    for sl in model.surface_loads:
        q = nodes[np.asarray(model.surfaces[sl.surface])[:, :3]]
        c = np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]) / 2  # area-weighted outward normals
        traction = (
            np.broadcast_to(np.asarray(sl.value, float), c.shape) if sl.kind == "traction" else -float(sl.value) * c
        )
        force = traction * (np.linalg.norm(c, axis=1)[:, None] if sl.kind == "traction" else 1.0)
        load += np.concatenate([force.sum(axis=0), np.cross(q.mean(axis=1), force).sum(axis=0)])
    for nl in model.nodal_loads:
        x = nodes[model.node_sets[nl.node_set]]
        load += np.concatenate([len(x) * np.asarray(nl.value, float), np.cross(x, nl.value).sum(axis=0)])
    return np.linalg.solve(K, load)


def summarize(model: FEModel, solution: Solution) -> dict:
    """Per part: element count, max |u| (mm) over its nodes, max and 95th-percentile von Mises
    (MPa), hydrostatic stress mean / min / max and the principal stress extremes (largest s1,
    smallest s3) (MPa, negative = compression); plus the model-wide max |u| and the total
    support reaction (N; equals minus the applied load in equilibrium; None when the solver
    does not report reactions)."""
    out = {"units": {"displacement": "mm", "stress": "MPa"}, "parts": {}}
    offsets = model.part_offsets()
    umag = np.linalg.norm(solution.displacement, axis=1)
    principal = solution.principal
    for p, start, stop in zip(model.parts, offsets[:-1], offsets[1:]):
        vm = solution.von_mises[start:stop]
        hyd = solution.stress[start:stop, :3].mean(axis=1)
        out["parts"][p.name] = {
            "elements": int(stop - start),
            "max_displacement_mm": float(umag[np.unique(p.elements)].max()),
            "max_von_mises_MPa": float(vm.max()),
            "p95_von_mises_MPa": float(np.percentile(vm, 95)),
            "mean_hydrostatic_MPa": float(hyd.mean()),
            "min_hydrostatic_MPa": float(hyd.min()),
            "max_hydrostatic_MPa": float(hyd.max()),
            "max_principal_MPa": float(principal[start:stop, 0].max()),
            "min_principal_MPa": float(principal[start:stop, 2].min()),
        }
    out["max_displacement_mm"] = float(umag.max())
    out["support_reaction_N"] = None if solution.reaction is None else solution.reaction.sum(axis=0).tolist()
    return out


def _relative(reference: float, other: float) -> float:
    return float(abs(other - reference) / max(abs(reference), 1e-300))


def compare(model: FEModel, reference: Solution, other: Solution) -> dict:
    """How far `other` (FEBio) is from `reference` (our solve) on the same model.

    Largest nodal displacement difference relative to the reference's largest displacement;
    per part, the relative difference of the peak von Mises stress and of the principal stress
    extremes (largest s1, smallest s3), and the largest elementwise von Mises difference relative
    to the part's peak. The single largest of the relative figures is `largest`.
    """
    umax = np.linalg.norm(reference.displacement, axis=1).max()
    du = np.linalg.norm(other.displacement - reference.displacement, axis=1).max()
    out = {
        "max_displacement_mm": [float(umax), float(np.linalg.norm(other.displacement, axis=1).max())],
        "displacement_difference_rel": float(du / umax),
        "parts": {},
    }
    offsets = model.part_offsets()
    pr, po = reference.principal, other.principal
    figures = {"displacement": out["displacement_difference_rel"]}
    for p, start, stop in zip(model.parts, offsets[:-1], offsets[1:]):
        vr, vo = reference.von_mises[start:stop], other.von_mises[start:stop]
        part = {
            "peak_von_mises_rel": _relative(vr.max(), vo.max()),
            "max_principal_rel": _relative(pr[start:stop, 0].max(), po[start:stop, 0].max()),
            "min_principal_rel": _relative(pr[start:stop, 2].min(), po[start:stop, 2].min()),
            "von_mises_elementwise_rel": float(np.abs(vo - vr).max() / vr.max()),
        }
        out["parts"][p.name] = part
        figures.update({f"{p.name} {k}": v for k, v in part.items() if k != "von_mises_elementwise_rel"})
    worst = max(figures, key=figures.get)
    out["largest"] = {"what": worst, "relative_difference": figures[worst]}
    return out


def find_febio(executable: str | None = None) -> str:
    """The FEBio executable: `executable` if given (a path or a name on PATH), else febio4 on
    PATH; raises `FEBioNotInstalled` saying where to get it."""
    exe = shutil.which(executable or "febio4")
    if exe is None:
        what = f"{executable} is not an executable" if executable else "FEBio is not installed (no febio4 on PATH)"
        raise FEBioNotInstalled(
            f"{what}; get FEBio from {FEBIO_URL}. `fea solve --check` runs the built-in linear-elastic check instead."
        )
    return exe


@dataclass
class FEBioRun:
    """One finished FEBio run: its .log, wall time (s) and peak resident memory (MB, sampled
    from /proc every 0.2 s; None where /proc is unavailable)."""

    log: Path
    wall_s: float
    peak_memory_mb: float | None


def _peak_memory_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def run_febio(
    path: str | Path,
    executable: str | None = None,
    timeout: float | None = None,
    echo: Callable[[str], None] | None = None,
) -> FEBioRun:
    """Run FEBio (`find_febio`) on the deck, beside it; returns the `FEBioRun`.

    FEBio's console output is passed line by line to `echo` as it runs (its progress). Raises
    `FEBioNotInstalled` when there is no FEBio, and `SolverFailed` (with the tail of FEBio's
    output) on a timeout or unless the log reports NORMAL TERMINATION with exit code 0.
    """
    exe = find_febio(executable)
    path = Path(path).resolve()
    log = path.with_suffix(".log")
    log.unlink(missing_ok=True)  # a previous run's log must not pass for this one
    start = time.perf_counter()
    proc = subprocess.Popen(
        [exe, "-i", path.name, "-nosplash"],
        cwd=path.parent,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        text=True,
        errors="replace",
    )
    peak = [None]

    def watch():  # VmHWM is the peak so far; the last sample before exit is the run's peak
        while proc.poll() is None:
            peak[0] = _peak_memory_mb(proc.pid) or peak[0]
            time.sleep(0.2)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    timer = threading.Timer(timeout, proc.kill) if timeout else None
    if timer:
        timer.start()
    tail: list[str] = []
    try:
        for line in proc.stdout:
            line = line.rstrip("\n")
            tail = (tail + [line])[-15:]
            if echo is not None:
                echo(line)
        code = proc.wait()
    finally:
        if timer:
            timer.cancel()
        watcher.join()
    wall = time.perf_counter() - start
    text = log.read_text(errors="replace") if log.exists() else ""
    if code != 0 or "N O R M A L   T E R M I N A T I O N" not in text:
        why = "killed after the timeout" if timer and code < 0 else f"exit {code}"
        output = "\n".join(line for line in tail if line.strip())
        raise SolverFailed(
            f"FEBio failed on {path} ({why}, no NORMAL TERMINATION in {log.name})"
            + (f"; its last output:\n{output}" if output else "")
        )
    return FEBioRun(log, round(wall, 2), None if peak[0] is None else round(peak[0], 1))
