"""Benchmark: phantom tooth decks solved by FEBio, side by side with our own solve.

For each phantom tooth (mandibular molar and premolar at the default element size 0.6 mm) and
load (tipping 2 N, occlusal 200 N): the deck as `dentdb fea export` writes it (one step,
``optimize_bw``, nodes in reverse Cuthill-McKee order), run by FEBio (`fea.solve.run_febio`;
with a build without MKL that is its skyline solver), and the same deck read back and solved by
`fea.solve.solve_linear`. Printed per deck: equations, FEBio's wall time and peak memory, our
solve's time, the largest displacement and the PDL peak stresses (von Mises, principal s1 / s3)
of both, and their relative differences (`fea.solve.compare`).

Goal (issue 13): FEBio <= 60 s per deck on 2 cores, displacements within 1 % and PDL peak
stresses within 5 % of our solve. Without FEBio it measures the decks (size, node-graph profile
before and after the RCM numbering) and our solve only.

Usage: ``.venv/bin/python scripts/bench/bench_febio.py [--size 0.6] [--teeth mandibular_molar,...]
[--loads tipping:2N,occlusal:200N] [--febio PATH] [--keep DIR]``
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from fea.febio import read_feb, write_feb
from fea.loads import build_model
from fea.materials import load_materials
from fea.model import bandwidth
from fea.results import febio_log_facts, read_febio_results
from fea.solve import FEBioNotInstalled, compare, find_febio, run_febio, solve_linear, summarize
from fea.tetmesh import phantom_surfaces, tooth_model_mesh


def bench_deck(tm, tooth: str, load: str, preset: str, folder: Path, febio: str | None) -> dict:
    """One deck: written, solved by FEBio (when `febio` is not None) and by us; the numbers."""
    stem = f"{tooth}_{load.split(':')[0]}"
    built = build_model(tm, load_materials(preset), load, stem=stem)
    deck = write_feb(built, folder / f"{stem}.feb")
    model = read_feb(deck)  # both solvers see the deck's numbering
    start = time.perf_counter()
    ours = solve_linear(model)
    row = {"deck": stem, "deck_mb": deck.stat().st_size / 1e6, "profile_given": bandwidth(built)[1],
           "profile_rcm": bandwidth(model)[1], "ours_s": time.perf_counter() - start,
           "u_ours_um": 1e3 * np.linalg.norm(ours.displacement, axis=1).max(), "ours": summarize(model, ours)}
    if febio is None:
        return row
    run = run_febio(deck, febio)
    facts = febio_log_facts(run.log)
    theirs = read_febio_results(deck, model)
    diff = compare(model, ours, theirs)
    return {**row, "equations": facts.get("equations"), "iterations": facts.get("iterations"),
            "febio_s": run.wall_s, "febio_mb": run.peak_memory_mb, "febio": summarize(model, theirs),
            "du_rel": diff["displacement_difference_rel"], "u_febio_um": 1e3 * diff["max_displacement_mm"][1],
            "pdl_rel": max(diff["parts"]["pdl_part"][k] for k in ("peak_von_mises_rel", "max_principal_rel",
                                                                   "min_principal_rel")),
            "largest": diff["largest"]}


def _pdl(summary: dict) -> str:
    p = summary["parts"]["pdl_part"]
    return (f"{1e3 * p['max_von_mises_MPa']:7.2f} {1e3 * p['min_principal_MPa']:8.2f} "
            f"{1e3 * p['max_principal_MPa']:7.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--size", type=float, default=0.6)
    parser.add_argument("--teeth", default="mandibular_molar,mandibular_premolar")
    parser.add_argument("--loads", default="tipping:2N,occlusal:200N")
    parser.add_argument("--materials", default="dissertation-2014")
    parser.add_argument("--febio", default=None, help="FEBio executable (default febio4 on PATH)")
    parser.add_argument("--keep", default=None, help="write the decks and FEBio's output here")
    args = parser.parse_args()
    try:
        febio = find_febio(args.febio)
    except FEBioNotInstalled as exc:
        febio = None
        print(f"{exc}\nOnly our solve and the decks are measured.")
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
                r = bench_deck(tm, tooth, load, args.materials, folder, febio)
                rows.append(r)
                print(f"  {load}: deck {r['deck_mb']:.1f} MB, node-graph profile {r['profile_given']} -> "
                      f"{r['profile_rcm']} (RCM), our solve {r['ours_s']:.1f} s"
                      + (f", FEBio {r['febio_s']:.1f} s {r['febio_mb'] or float('nan'):.0f} MB "
                         f"({r['equations']} equations, {r['iterations']} iterations)" if febio else ""), flush=True)
    print(f"\nmaterials {args.materials}; PDL stresses in kPa: von Mises max, s3 min, s1 max")
    print(f"{'deck':30s} {'solver':6s} {'time s':>7s} {'max|u| um':>10s} {'PDL vM':>7s} {'PDL s3':>8s} {'PDL s1':>7s}")
    for r in rows:
        print(f"{r['deck']:30s} {'ours':6s} {r['ours_s']:7.1f} {r['u_ours_um']:10.4f} {_pdl(r['ours'])}")
        if febio:
            print(f"{'':30s} {'FEBio':6s} {r['febio_s']:7.1f} {r['u_febio_um']:10.4f} {_pdl(r['febio'])}")
    for r in rows:
        if febio:
            ok = r["febio_s"] <= 60 and r["du_rel"] <= 0.01 and r["pdl_rel"] <= 0.05
            print(f"{r['deck']}: {'meets' if ok else 'MISSES'} the goal (<= 60 s, du <= 1 %, PDL <= 5 %): du "
                  f"{100 * r['du_rel']:.3f} %, PDL {100 * r['pdl_rel']:.2f} %; largest difference "
                  f"{100 * r['largest']['relative_difference']:.2f} % ({r['largest']['what']})")


if __name__ == "__main__":
    main()
