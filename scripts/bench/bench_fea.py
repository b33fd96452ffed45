"""Benchmark: mesh and export one phantom molar with PDL and bone, then check it.

Timed stages for a mandibular molar at the default resolution (``--size`` 0.6 mm on the tooth,
0.25 mm PDL in 2 layers, bone block 2.5 mm around the roots):

* ``surfaces``: the phantom's input surfaces (marching cubes, not part of the FE pipeline);
* ``mesh``: `fea.tetmesh.tooth_model_mesh` (gmsh remeshing, PDL prism layers, gmsh 3D);
* ``export``: `fea.loads.build_model` + `fea.febio.write_feb` (validation included);
* ``solve``: `fea.solve.solve_linear` for tipping 2 N (both material presets).

Reference measured in the same run: gmsh meshing (Delaunay 3D + the same optimisation) of a plain
box with about the same number of tets; the mesh time is printed as a ratio to it. Reported:
element counts per region, quality figures, .feb size, and the validation numbers (crown and
apex displacement, PDL von Mises and hydrostatic stress) in mm / um and MPa / kPa; with
``--tet10`` also the tet10 solve of the same mesh (slower).

Usage: ``python scripts/bench/bench_fea.py [--tooth mandibular_molar] [--size 0.6] [--tet10]``
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from fea.febio import write_feb
from fea.gmshmesh import gmsh_session
from fea.loads import build_model
from fea.materials import load_materials
from fea.solve import solve_linear, summarize
from fea.tetmesh import phantom_surfaces, tooth_model_mesh


def timed(function):
    start = time.perf_counter()
    value = function()
    return value, time.perf_counter() - start


def box_reference(n_target: int) -> tuple[int, float]:
    """Seconds for gmsh to mesh a 10 mm cube with ~n_target tets (same 3D options)."""

    def mesh(size):
        gmsh = gmsh_session()
        try:
            gmsh.model.occ.addBox(0, 0, 0, 10, 10, 10)
            gmsh.model.occ.synchronize()
            for name, value in (
                ("Mesh.MeshSizeMax", size),
                ("Mesh.MeshSizeMin", size),
                ("Mesh.Algorithm3D", 1),
                ("Mesh.Optimize", 1),
                ("Mesh.OptimizeNetgen", 1),
            ):
                gmsh.option.setNumber(name, value)
            start = time.perf_counter()
            gmsh.model.mesh.generate(3)
            seconds = time.perf_counter() - start
            return len(gmsh.model.mesh.getElementsByType(4)[0]), seconds
        finally:
            gmsh.finalize()

    size = 1.0
    n, _ = mesh(size)
    size *= (n / n_target) ** (1 / 3)
    return mesh(size)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tooth", default="mandibular_molar")
    parser.add_argument("--size", type=float, default=0.6)
    parser.add_argument("--tet10", action="store_true", help="also solve the tet10 version")
    args = parser.parse_args()

    surfaces, t_surf = timed(lambda: phantom_surfaces(args.tooth))
    tm, t_mesh = timed(lambda: tooth_model_mesh(surfaces, size=args.size))
    q = tm.quality
    print(
        f"{args.tooth}, size {args.size} mm: surfaces {t_surf:.1f} s, mesh {t_mesh:.1f} s "
        f"({', '.join(f'{k} {v:.1f} s' for k, v in tm.params['timing'].items())})"
    )
    print(
        f"  {q['nodes']} nodes, {q['elements']} tets: "
        + ", ".join(f"{k} {v['elements']}" for k, v in q["regions"].items())
    )
    print(
        f"  quality: inverted {q['inverted']}, zero-volume {q['zero_volume']}, "
        f"min dihedral {q['min_dihedral_deg']:.1f} deg "
        f"(1st percentile of per-element minima {q['p1_min_dihedral_deg']:.1f}), "
        f"radius ratio min {q['min_radius_ratio']:.3f} "
        f"mean {q['mean_radius_ratio']:.3f}, PDL layers {q['layers_pdl']}"
    )
    n_box, t_box = box_reference(q["elements"])
    print(
        f"  reference: gmsh box with {n_box} tets in {t_box:.1f} s -> mesh/box time ratio {t_mesh / t_box:.1f} "
        f"(per tet {t_mesh / q['elements'] / (t_box / n_box):.1f})"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for preset in ("dissertation-2014", "literature"):
            model = build_model(tm, load_materials(preset), "tipping:2N", stem="molar")
            path, t_export = timed(lambda: write_feb(model, Path(tmp) / "molar.feb"))
            sol, t_solve = timed(lambda: solve_linear(model))
            report(preset, "tet4", model, sol, tm, t_export, path.stat().st_size, t_solve, t_mesh)
            if args.tet10:
                model10 = build_model(tm, load_materials(preset), "tipping:2N", order=2, stem="molar")
                path, t_export = timed(lambda: write_feb(model10, Path(tmp) / "molar10.feb"))
                sol10, t_solve = timed(lambda: solve_linear(model10))
                report(preset, "tet10", model10, sol10, tm, t_export, path.stat().st_size, t_solve, t_mesh)


def report(preset, order, model, sol, tm, t_export, size_bytes, t_solve, t_mesh):
    s = summarize(model, sol)
    crown = tm.crown_nodes[0]
    apex = tm.root_nodes[0][np.argmin(tm.nodes[tm.root_nodes[0], 2])]
    u_crown = 1e3 * np.linalg.norm(sol.displacement[crown], axis=1).max()
    u_apex = 1e3 * np.linalg.norm(sol.displacement[apex])
    pdl = s["parts"]["pdl_part"]
    print(
        f"  {preset} {order}: export {t_export:.1f} s ({size_bytes / 1e6:.1f} MB .feb, "
        f"export/mesh {t_export / t_mesh:.2f}), "
        f"solve {t_solve:.1f} s ({sol.params['dofs']} dofs, {sol.params['cg_iterations']} CG iterations)"
    )
    print(
        f"    tipping 2 N: crown max |u| {u_crown:.2f} um, apex |u| {u_apex:.2f} um; PDL von Mises max "
        f"{1e3 * pdl['max_von_mises_MPa']:.1f} kPa (95th pct {1e3 * pdl['p95_von_mises_MPa']:.1f}), hydrostatic "
        f"{1e3 * pdl['min_hydrostatic_MPa']:.1f} .. {1e3 * pdl['max_hydrostatic_MPa']:.1f} kPa"
    )


if __name__ == "__main__":
    main()
