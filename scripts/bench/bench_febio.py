"""Benchmark: phantom tooth decks solved by FEBio, side by side with our own solve.

For each phantom tooth (mandibular molar and premolar at the default element size 0.6 mm) and
load (tipping 2 N, occlusal 200 N): the deck as `dentdb fea export` writes it (one step,
``optimize_bw``, nodes in reverse Cuthill-McKee order), run by FEBio (`fea.solve.run_febio`;
with a build without MKL that is its skyline solver), and the same deck read back and solved by
`fea.solve.solve_linear`. Printed per deck: equations, FEBio's wall time and peak memory, our
solve's time, the largest displacement and the PDL peak stresses (von Mises, principal s1 / s3)
of both, and their relative differences (`fea.solve.compare`).

Goal (issue 13): FEBio <= 60 s per deck on 2 cores, displacements within 1 % and PDL peak
stresses within 5 % of our solve.

Usage: ``.venv/bin/python scripts/bench/bench_febio.py [--size 0.6] [--teeth mandibular_molar,...]
[--loads tipping:2N,occlusal:200N] [--febio PATH] [--keep DIR]``
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from fea.febio import read_feb, write_feb
from fea.loads import build_model
from fea.materials import load_materials
from fea.results import febio_log_facts, read_febio_results
from fea.solve import compare, run_febio, solve_linear, summarize
from fea.tetmesh import phantom_surfaces, tooth_model_mesh


def bench_deck(tm, tooth: str, load: str, preset: str, folder: Path, febio: str | None) -> dict:
    stem = f"{tooth}_{load.split(':')[0]}"
    model = build_model(tm, load_materials(preset), load, stem=stem)
    deck = write_feb(model, folder / f"{stem}.feb")
    model = read_feb(deck)  # both solvers see the deck's numbering
    run = run_febio(deck, febio)
    facts = febio_log_facts(run.log)
    theirs = read_febio_results(deck, model)
    start = time.perf_counter()
    ours = solve_linear(model)
    t_ours = time.perf_counter() - start
    diff = compare(model, ours, theirs)
    a, b = summarize(model, theirs)["parts"]["pdl_part"], summarize(model, ours)["parts"]["pdl_part"]
    return {"deck": stem, "equations": facts.get("equations"), "iterations": facts.get("iterations"),
            "febio_s": run.wall_s, "febio_mb": run.peak_memory_mb, "ours_s": t_ours,
            "u_febio_um": 1e3 * diff["max_displacement_mm"][1], "u_ours_um": 1e3 * diff["max_displacement_mm"][0],
            "du_rel": diff["displacement_difference_rel"],
            "pdl_vm_febio_kPa": 1e3 * a["max_von_mises_MPa"], "pdl_vm_ours_kPa": 1e3 * b["max_von_mises_MPa"],
            "pdl_s3_febio_kPa": 1e3 * a["min_principal_MPa"], "pdl_s3_ours_kPa": 1e3 * b["min_principal_MPa"],
            "pdl_s1_febio_kPa": 1e3 * a["max_principal_MPa"], "pdl_s1_ours_kPa": 1e3 * b["max_principal_MPa"],
            "pdl_rel": max(diff["parts"]["pdl_part"][k] for k in ("peak_von_mises_rel", "max_principal_rel",
                                                                   "min_principal_rel")),
            "largest": diff["largest"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--size", type=float, default=0.6)
    parser.add_argument("--teeth", default="mandibular_molar,mandibular_premolar")
    parser.add_argument("--loads", default="tipping:2N,occlusal:200N")
    parser.add_argument("--materials", default="dissertation-2014")
    parser.add_argument("--febio", default=None, help="FEBio executable (default febio4 on PATH)")
    parser.add_argument("--keep", default=None, help="write the decks and FEBio's output here")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(args.keep or tmp)
        folder.mkdir(parents=True, exist_ok=True)
        for tooth in args.teeth.split(","):
            start = time.perf_counter()
            tm = tooth_model_mesh(phantom_surfaces(tooth), size=args.size)
            q = tm.quality
            pulp = tm.params.get("pulp_fallback", f"pulp {tm.params['pulp']} meshed")
            print(f"{tooth}, size {args.size} mm: {q['nodes']} nodes, {q['elements']} tet4 "
                  f"(meshed in {time.perf_counter() - start:.0f} s; {pulp})", flush=True)
            for load in args.loads.split(","):
                row = bench_deck(tm, tooth, load, args.materials, folder, args.febio)
                rows.append(row)
                print(f"  {load}: {row['equations']} equations, FEBio {row['febio_s']:.1f} s "
                      f"{row['febio_mb']:.0f} MB ({row['iterations']} iterations), ours {row['ours_s']:.1f} s", flush=True)
    print(f"\nmaterials {args.materials}; FEBio vs our solve (relative differences; PDL: worst of "
          "von Mises peak, s1 max, s3 min)")
    print(f"{'deck':32s} {'FEBio s':>8s} {'MB':>6s} {'max|u| um':>19s} {'du':>8s} {'PDL vM max kPa':>17s} "
          f"{'PDL s3 min kPa':>17s} {'PDL s1 max kPa':>17s} {'PDL':>7s}")
    for r in rows:
        print(f"{r['deck']:32s} {r['febio_s']:8.1f} {r['febio_mb']:6.0f} {r['u_febio_um']:9.4f}/{r['u_ours_um']:<9.4f} "
              f"{100 * r['du_rel']:7.3f}% {r['pdl_vm_febio_kPa']:8.2f}/{r['pdl_vm_ours_kPa']:<8.2f} "
              f"{r['pdl_s3_febio_kPa']:8.2f}/{r['pdl_s3_ours_kPa']:<8.2f} {r['pdl_s1_febio_kPa']:8.2f}/{r['pdl_s1_ours_kPa']:<8.2f} "
              f"{100 * r['pdl_rel']:6.2f}%")
    for r in rows:
        ok = r["febio_s"] <= 60 and r["du_rel"] <= 0.01 and r["pdl_rel"] <= 0.05
        print(f"{r['deck']}: {'meets' if ok else 'MISSES'} the goal (<= 60 s, du <= 1 %, PDL <= 5 %); largest "
              f"difference {100 * r['largest']['relative_difference']:.2f} % ({r['largest']['what']})")


if __name__ == "__main__":
    main()
