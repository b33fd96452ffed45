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

`run_febio(path)` runs `febio4 -i path` when it is on PATH; otherwise it raises
`FEBioNotInstalled` saying where to get FEBio.
"""
from __future__ import annotations

import shutil
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .model import FEModel, TET10_EDGES, tet10_shape_derivatives, validate

FEBIO_URL = "https://febio.org (FEBio Studio bundles the febio4 solver; put febio4 on PATH)"


class FEBioNotInstalled(RuntimeError):
    pass


class SolverFailed(RuntimeError):
    pass


@dataclass
class Solution:
    """Displacement (n, 3) mm per node; per element at its centroid: stress (M, 6) MPa in
    FEBio's order sx, sy, sz, sxy, syz, sxz, von Mises (M,) MPa; reaction (n, 3) N, the force
    the supports exert on each node (zero where the node is free); solver facts in `params`."""

    displacement: np.ndarray
    stress: np.ndarray
    von_mises: np.ndarray
    reaction: np.ndarray
    params: dict = field(default_factory=dict)


def lame(E: float, v: float) -> tuple[float, float]:
    """Lamé parameters (lambda, mu) in MPa."""
    return E * v / ((1 + v) * (1 - 2 * v)), E / (2 * (1 + v))


def von_mises(stress: np.ndarray) -> np.ndarray:
    sx, sy, sz, sxy, syz, sxz = stress.T
    return np.sqrt(0.5 * ((sx - sy) ** 2 + (sy - sz) ** 2 + (sz - sx) ** 2) + 3 * (sxy ** 2 + syz ** 2 + sxz ** 2))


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


def solve_linear(model: FEModel, tol: float = 1e-10, maxiter: int = 2000) -> Solution:
    """Small-strain linear elastic solution of `model` (see the module docstring).

    Raises `SolverFailed` when the model has no constraint, no load, or CG does not converge.
    """
    from scipy.sparse.linalg import cg
    import pyamg
    from skfem import Basis, BilinearForm, ElementTetP0, ElementTetP1, ElementTetP2, ElementVector, FacetBasis, LinearForm, MeshTet, asm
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
    if not np.abs(f).max() > 0:
        raise SolverFailed("model has no load: the solution is zero")
    free = np.flatnonzero(~fixed)
    A = K[free][:, free].tocsr()
    b = f[free]
    comp, coords = np.empty(basis.N, int), np.empty((basis.N, 3))
    for c in range(3):
        comp[node_dofs[:, c]] = c
        coords[node_dofs[:, c]] = nodes
    t_asm = time.perf_counter() - t0
    ml = pyamg.smoothed_aggregation_solver(A, B=_rigid_body_modes(coords[free], comp[free]), symmetry="symmetric",
                                           strength="symmetric", max_coarse=500, coarse_solver="splu")
    iterations = []
    x, info = cg(A, b, rtol=tol, maxiter=maxiter, M=ml.aspreconditioner(), callback=lambda xk: iterations.append(1))
    residual = float(np.linalg.norm(A @ x - b) / np.linalg.norm(b))
    if info != 0 or residual > 1e3 * tol:
        raise SolverFailed(f"CG did not converge: info={info}, relative residual {residual:.2e} after {len(iterations)} iterations")
    u = np.zeros(basis.N)
    u[free] = x
    displacement = u[node_dofs]
    reaction = np.where(fixed, K @ u - f, 0.0)[node_dofs]
    stress = element_stress(model, displacement)
    return Solution(displacement, stress, von_mises(stress), reaction, params={
        "solver": "scikit-fem + pyamg smoothed aggregation (rigid-body modes) + CG",
        "element_type": etype, "quadrature_points": 1 if etype == "tet4" else 4, "dofs": int(basis.N),
        "free_dofs": int(len(free)), "cg_iterations": len(iterations), "relative_residual": residual,
        "tol": tol, "assembly_s": round(t_asm, 3), "total_s": round(time.perf_counter() - t0, 3),
        "load_resultant_N": [float(f[node_dofs[:, c]].sum()) for c in range(3)],
    })


def _skew(c: np.ndarray) -> np.ndarray:
    """(..., 3, 3) matrices with skew(c) @ w = c x w."""
    z = np.zeros_like(c[..., 0])
    return np.stack([np.stack([z, -c[..., 2], c[..., 1]], -1), np.stack([c[..., 2], z, -c[..., 0]], -1),
                     np.stack([-c[..., 1], c[..., 0], z], -1)], -2)


def rigid_root_estimate(model: FEModel, root_facets: np.ndarray, pdl_E: float, pdl_v: float,
                        thickness: float) -> np.ndarray:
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
        traction = np.broadcast_to(np.asarray(sl.value, float), c.shape) if sl.kind == "traction" else -float(sl.value) * c
        force = traction * (np.linalg.norm(c, axis=1)[:, None] if sl.kind == "traction" else 1.0)
        load += np.concatenate([force.sum(axis=0), np.cross(q.mean(axis=1), force).sum(axis=0)])
    for nl in model.nodal_loads:
        x = nodes[model.node_sets[nl.node_set]]
        load += np.concatenate([len(x) * np.asarray(nl.value, float), np.cross(x, nl.value).sum(axis=0)])
    return np.linalg.solve(K, load)


def summarize(model: FEModel, solution: Solution) -> dict:
    """Per part: element count, max |u| (mm) over its nodes, max and 95th-percentile von Mises
    (MPa), mean hydrostatic stress (MPa, negative = compression); plus the model-wide max |u|
    and the total support reaction (N; equals minus the applied load in equilibrium)."""
    out = {"units": {"displacement": "mm", "stress": "MPa"}, "parts": {}}
    offsets = model.part_offsets()
    umag = np.linalg.norm(solution.displacement, axis=1)
    for p, start, stop in zip(model.parts, offsets[:-1], offsets[1:]):
        vm = solution.von_mises[start:stop]
        hyd = solution.stress[start:stop, :3].mean(axis=1)
        out["parts"][p.name] = {
            "elements": int(stop - start), "max_displacement_mm": float(umag[np.unique(p.elements)].max()),
            "max_von_mises_MPa": float(vm.max()), "p95_von_mises_MPa": float(np.percentile(vm, 95)),
            "mean_hydrostatic_MPa": float(hyd.mean()), "min_hydrostatic_MPa": float(hyd.min()),
            "max_hydrostatic_MPa": float(hyd.max()),
        }
    out["max_displacement_mm"] = float(umag.max())
    out["support_reaction_N"] = solution.reaction.sum(axis=0).tolist()
    return out


def run_febio(path: str | Path, timeout: float | None = None) -> Path:
    """Run `febio4 -i path -nosplash` beside the deck; return the .log path.

    Raises `FEBioNotInstalled` when febio4 is not on PATH and `SolverFailed` unless the log
    reports NORMAL TERMINATION (FEBio's exit code alone is not reliable).
    """
    exe = shutil.which("febio4")
    if exe is None:
        raise FEBioNotInstalled(f"FEBio is not installed (no febio4 on PATH); get it from {FEBIO_URL}. "
                                "`fea solve --check` runs the built-in linear-elastic check instead.")
    path = Path(path).resolve()
    proc = subprocess.run([exe, "-i", path.name, "-nosplash"], cwd=path.parent, capture_output=True, text=True, timeout=timeout)
    log = path.with_suffix(".log")
    text = (log.read_text(errors="replace") if log.exists() else "") + proc.stdout
    if proc.returncode != 0 or "N O R M A L   T E R M I N A T I O N" not in text:
        tail = "\n".join((proc.stdout + proc.stderr).splitlines()[-15:])
        raise SolverFailed(f"FEBio failed on {path} (exit {proc.returncode}):\n{tail}")
    return log
