"""Benchmark: phantom tooth decks solved by FEBio, side by side with our own solve.

For each phantom tooth (mandibular molar and premolar, element size `fea.tetmesh.tooth_size`
unless ``--size``, graded inside unless ``--uniform``) and load (tipping 2 N, occlusal 200 N):
the deck as `dentdb fea export` writes it (nodes in `fea.model.profile_order`, FEBio's own
renumbering off), run by FEBio (`fea.solve.run_febio`; with a build without MKL that is its
skyline solver), and the same deck read back and solved by `fea.solve.solve_linear`. Loads
named in ``--ramped`` (default occlusal) get a first step at ``--linear-check`` (1 %) of the
load: FEBio's solid is always finite-deformation, so FEBio and our linear solve are compared
there, scaled to the full load (`fea.results.linear_check`), and FEBio's full-load answer is
reported as its departure from linear theory, flagged when above 1 %.

Printed per deck: the skyline cost (`fea.model.skyline_cost`: equations, profile, multiply-adds)
in the mesher's node order, RCM and the written order; FEBio's equations and profile from its
log, wall time, time in its linear solver and peak memory; our solve's time; the largest
displacement and the PDL peak stresses (von Mises, principal s1 / s3) of both, and their
relative differences (`fea.solve.compare`).

Goal (issue 13): FEBio <= 60 s per deck on 2 cores, displacements within 1 % and PDL peak
stresses within 5 % of our solve. Without FEBio it measures the decks and our solve only.

Usage: ``.venv/bin/python scripts/bench/bench_febio.py [--size MM] [--uniform]
[--teeth mandibular_molar,...] [--loads tipping:2N,occlusal:200N] [--ramped occlusal]
[--linear-check 0.01] [--febio PATH] [--keep DIR]``
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from fea.febio import read_feb, write_feb
from fea.loads import build_model, ramp
from fea.materials import load_materials
from fea.model import rcm_order, skyline_cost
from fea.results import febio_log_facts, linear_check, read_febio_results
from fea.solve import FEBioNotInstalled, find_febio, run_febio, solve_linear, summarize
from fea.tetmesh import phantom_surfaces, tooth_model_mesh, tooth_size

PDL_FIGURES = ("peak_von_mises_rel", "max_principal_rel", "min_principal_rel")


def _pdl_rel(diff: dict) -> float:
    return max(diff["parts"]["pdl_part"][k] for k in PDL_FIGURES)


def bench_deck(tm, tooth: str, load: str, fractions: tuple, preset: str, folder: Path, febio: str | None) -> dict:
    """One deck: written, solved by FEBio (when `febio` is not None) and by us; the numbers."""
    stem = f"{tooth}_{load.split(':')[0]}"
    built = build_model(tm, load_materials(preset), load, stem=stem, load_fractions=fractions)
    deck = write_feb(built, folder / f"{stem}.feb")
    model = read_feb(deck)  # both solvers see the deck's numbering
    start = time.perf_counter()
    ours = solve_linear(model)
    row = {"deck": stem, "deck_mb": deck.stat().st_size / 1e6, "steps": model.time_steps,
           "cost_given": skyline_cost(built), "cost_rcm": skyline_cost(built, rcm_order(built)),
           "cost": skyline_cost(model), "ours_s": time.perf_counter() - start,
           "u_ours_um": 1e3 * np.linalg.norm(ours.displacement, axis=1).max(), "ours": summarize(model, ours)}
    if febio is None:
        return row
    run = run_febio(deck, febio)
    facts = febio_log_facts(run.log)
    checked = linear_check(deck, model, ours)
    linear, full = checked["linear"], checked["full_load"]
    return {**row, "facts": facts, "febio_s": run.wall_s, "febio_mb": run.peak_memory_mb,
            "febio": summarize(model, read_febio_results(deck, model)), "fraction": checked["load_fraction"],
            "du_rel": linear["displacement_difference_rel"], "pdl_rel": _pdl_rel(linear), "largest": linear["largest"],
            "u_febio_um": 1e3 * full["max_displacement_mm"][1], "du_full": full["displacement_difference_rel"],
            "pdl_full": _pdl_rel(full)}


def _pdl(summary: dict) -> str:
    p = summary["parts"]["pdl_part"]
    return (f"{1e3 * p['max_von_mises_MPa']:8.2f} {1e3 * p['min_principal_MPa']:9.2f} "
            f"{1e3 * p['max_principal_MPa']:8.2f}")


def _cost(c: dict) -> str:
    return f"{c['profile'] / 1e6:.1f}M / {c['factor_madds'] / 1e9:.0f}G"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--size", type=float, default=None, help="element size (mm; default tooth_size per tooth)")
    parser.add_argument("--uniform", action="store_true", help="surface size throughout the tooth (no grading)")
    parser.add_argument("--teeth", default="mandibular_molar,mandibular_premolar")
    parser.add_argument("--loads", default="tipping:2N,occlusal:200N")
    parser.add_argument("--ramped", default="occlusal", help="load kinds given a linear-check first step")
    parser.add_argument("--linear-check", type=float, default=0.01, help="load fraction of that first step")
    parser.add_argument("--materials", default="dissertation-2014")
    parser.add_argument("--febio", default=None, help="FEBio executable (default febio4 on PATH)")
    parser.add_argument("--keep", default=None, help="write the decks and FEBio's output here")
    args = parser.parse_args()
    try:
        febio = find_febio(args.febio)
    except FEBioNotInstalled as exc:
        febio = None
        print(f"{exc}\nOnly our solve and the decks are measured.")
    ramped = set(args.ramped.split(",")) if args.ramped else set()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(args.keep or tmp)
        folder.mkdir(parents=True, exist_ok=True)
        for tooth in args.teeth.split(","):
            start = time.perf_counter()
            surfaces = phantom_surfaces(tooth)
            size = args.size or tooth_size(surfaces)
            tm = tooth_model_mesh(surfaces, size=size, graded=not args.uniform)
            q = tm.quality
            pulp = tm.params.get("pulp_fallback", f"pulp {tm.params['pulp']} meshed")
            regions = ", ".join(f"{k} {v['elements']}" for k, v in q["regions"].items())
            print(f"{tooth}, size {size:g} mm{'' if args.uniform else ' graded'}: {q['nodes']} nodes, "
                  f"{q['elements']} tet4 ({regions}); "
                  f"meshed in {time.perf_counter() - start:.0f} s; {pulp}", flush=True)
            for load in args.loads.split(","):
                fractions = ramp(1, args.linear_check if load.split(":")[0] in ramped else None)
                r = bench_deck(tm, tooth, load, fractions, args.materials, folder, febio)
                rows.append(r)
                print(f"  {load}: {r['steps']} step(s), deck {r['deck_mb']:.1f} MB, {r['cost']['equations']} "
                      f"equations; skyline profile / multiply-adds: mesher's order {_cost(r['cost_given'])}, "
                      f"RCM {_cost(r['cost_rcm'])}, written {_cost(r['cost'])}; our solve {r['ours_s']:.1f} s",
                      flush=True)
                if febio:
                    f = r["facts"]
                    solver_s = f.get("linear_solver_s", float("nan"))
                    print(f"    FEBio {r['febio_s']:.1f} s (linear solver {solver_s:.1f} s)"
                          f", {r['febio_mb'] or float('nan'):.0f} MB; {f.get('equations')} equations, profile "
                          f"{f.get('nonzeroes', 0) / 1e6:.1f}M; {f.get('iterations')} iterations, "
                          f"{f.get('reformations')} factorisation(s)", flush=True)
    print(f"\nmaterials {args.materials}; PDL stresses in kPa: von Mises max, s3 min, s1 max (at the full load)")
    print(f"{'deck':28s} {'solver':6s} {'time s':>7s} {'MB':>6s} {'max|u| um':>10s} {'PDL vM':>8s} "
          f"{'PDL s3':>9s} {'PDL s1':>8s}")
    for r in rows:
        print(f"{r['deck']:28s} {'ours':6s} {r['ours_s']:7.1f} {'':>6s} {r['u_ours_um']:10.4f} {_pdl(r['ours'])}")
        if febio:
            print(f"{'':28s} {'FEBio':6s} {r['febio_s']:7.1f} {r['febio_mb'] or float('nan'):6.0f} "
                  f"{r['u_febio_um']:10.4f} {_pdl(r['febio'])}")
    if not febio:
        return
    print("\nFEBio vs our linear solve where linear theory holds (goal: <= 60 s, du <= 1 %, PDL <= 5 %), and "
          "FEBio's finite-deformation departure from linear at the full load")
    for r in rows:
        ok = r["febio_s"] <= 60 and r["du_rel"] <= 0.01 and r["pdl_rel"] <= 0.05
        where = f"at {100 * r['fraction']:g} % of the load x {1 / r['fraction']:g}" if r["fraction"] else "full load"
        line = (f"{r['deck']}: {'meets' if ok else 'MISSES'} the goal ({where}): {r['febio_s']:.1f} s, du "
                f"{100 * r['du_rel']:.3f} %, PDL {100 * r['pdl_rel']:.2f} %; largest "
                f"{100 * r['largest']['relative_difference']:.2f} % ({r['largest']['what']})")
        if r["fraction"]:
            flag = "NONLINEAR: over 1 %" if max(r["du_full"], r["pdl_full"]) > 0.01 else "within 1 %"
            line += (f"; full load: du {100 * r['du_full']:.2f} %, PDL {100 * r['pdl_full']:.1f} % from linear "
                     f"({flag})")
        print(line)


if __name__ == "__main__":
    main()
