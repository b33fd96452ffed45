"""Benchmark: full ingest (segmentation, teeth, meshes) of phantom jaws from ~16 M to >= 200 M voxels.

Each size is one phantom jaw (``dentdb.phantom.make_specimen("jaw")``, 14 teeth in bone with
gingiva, seed ``--seed``) scanned at a finer voxel size, written as a CT series. Per size, in
fresh subprocesses (so each peak RSS is the work's own, see ``bench_ingest.py``):

* bare: pydicom read + stack + rescale of the same files (the least any reader must do);
* ingest: ``dentdb.pipeline.ingest`` with segmentation and meshing, as ``dentdb ingest`` runs it.

Printed per size: voxels, time and peak resident memory above the imports, as ratios to the
volume's bytes as stored (int16, 2 bytes a voxel) and to the bare read; the record's own per-stage
costs (read, segment, teeth, mesh, qc, write: wall and CPU time, peak above the imports and above
the stage's own start) and the stages' CPU time against the 15-minute goal; Dice of enamel, dentine,
pulp and bone against the phantom's truth. Then the fitted exponent ``b`` of ``time ~ voxels^b`` (least
squares on the logs), total and per stage. Goals (issue 15): peak RSS <= 4x the volume bytes,
``b <= 1.1``, a 200 M-voxel scan ingested within 15 minutes on 2 cores, Dice unchanged.

Series are generated once into ``--work`` (default a folder in the system temp) and reused.

    .venv/bin/python scripts/bench/bench_scale.py [--spacings 0.22 0.15 0.12 0.095] [--work DIR]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_ingest import measure  # noqa: E402  (the subprocess measurement of bench_ingest)

MB = 1024 ** 2
STAGES = ("read", "segment", "teeth", "mesh", "qc", "write")


def generate(folder: Path, spacing: float, seed: int) -> dict:
    """The jaw as a CT series in ``folder/series`` and its truth labels in ``folder/truth.npy``."""
    from dentdb.dicom_write import write_ct_series
    from dentdb.phantom import make_specimen

    specimen = make_specimen("jaw", seed=seed, spacing=(spacing,) * 3)
    write_ct_series(specimen.volume, folder / "series", patient={"PatientID": f"SCALE{seed}"})
    np.save(folder / "truth.npy", specimen.labels)
    info = {"shape": list(specimen.volume.array.shape), "spacing": spacing, "seed": seed}
    (folder / "specimen.json").write_text(json.dumps(info))
    return info


def dice_scores(db: Path, truth_file: Path) -> dict:
    """Dice per class of the stored labels against the truth (bench_segment_population's classes)."""
    from bench_segment_population import score

    import dentdb

    catalog = dentdb.open(db)
    record = catalog.record(catalog.catalog().iloc[0]["record_id"])
    return score(record.labels(), np.load(truth_file), composite=False)


def fitted_exponent(voxels, seconds) -> float:
    """``b`` of ``seconds ~ voxels^b`` by least squares on the logs."""
    return float(np.polyfit(np.log(voxels), np.log(seconds), 1)[0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spacings", type=float, nargs="+", default=[0.22, 0.15, 0.12, 0.095],
                        help="voxel sizes in mm, one jaw each (default 0.22 0.15 0.12 0.095: ~17-215 M voxels)")
    parser.add_argument("--seed", type=int, default=7, help="phantom jaw seed (default 7)")
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "dentdb-bench-scale",
                        help="folder for the generated series (kept and reused)")
    parser.add_argument("--generate-only", type=float, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.generate_only:
        folder = args.work / f"jaw-{args.generate_only:g}mm-seed{args.seed}"
        folder.mkdir(parents=True, exist_ok=True)
        print(json.dumps(generate(folder, args.generate_only, args.seed)))
        return

    rows = []
    for spacing in sorted(args.spacings, reverse=True):
        folder = args.work / f"jaw-{spacing:g}mm-seed{args.seed}"
        if not (folder / "specimen.json").exists():
            # its own process: the phantom's memory is not the benchmark's
            subprocess.run([sys.executable, __file__, "--generate-only", str(spacing), "--seed", str(args.seed),
                            "--work", str(args.work)], check=True)
        info = json.loads((folder / "specimen.json").read_text())
        voxels = int(np.prod(info["shape"]))
        volume_bytes = 2 * voxels
        db = folder / "db"
        bare = measure("bare", folder / "series", db, 1)
        ingest = measure("segment", folder / "series", db, 1)
        import dentdb

        catalog = dentdb.open(db)
        record_id = catalog.catalog().iloc[0]["record_id"]
        costs = catalog.record(record_id).provenance["costs"]
        row = {"spacing": spacing, "shape": info["shape"], "voxels": voxels, "volume_bytes": volume_bytes,
               "bare": bare, "ingest": ingest, "costs": costs, "dice": dice_scores(db, folder / "truth.npy")}
        rows.append(row)
        dice = ", ".join(f"{k} {v:.3f}" for k, v in row["dice"].items())
        print(f"{spacing:g} mm {'x'.join(map(str, info['shape']))} = {voxels / 1e6:.1f} M voxels "
              f"({volume_bytes / MB:.0f} MB int16): ingest {ingest['seconds']:.1f} s = "
              f"{ingest['seconds'] / bare['seconds']:.1f} x bare read ({bare['seconds']:.1f} s); peak above "
              f"imports {ingest['above'] / MB:.0f} MB = {ingest['above'] / volume_bytes:.1f} x volume "
              f"(bare read {bare['above'] / volume_bytes:.1f} x); Dice {dice}", flush=True)
        for stage in STAGES:
            if stage in costs:
                c = costs[stage]
                above = c["peak_memory_mb"] * MB - ingest["rss_before"]
                # what the stage itself added: the rest it inherited from the stages before it
                own = (f" ({(c['peak_memory_mb'] - c['start_memory_mb']) * MB / volume_bytes:4.1f} x above its start)"
                       if "start_memory_mb" in c else "")
                print(f"    {stage:8s} {c['wall_s']:8.1f} s  CPU {c['cpu_s']:8.1f} s  peak above imports "
                      f"{above / MB:7.0f} MB = {above / volume_bytes:5.1f} x volume{own}")
        # the 15-minute goal in CPU time: on a shared machine the wall time also counts the others'
        cpu = sum(c["cpu_s"] for c in costs.values())
        print(f"    stages' CPU {cpu:.1f} s = {cpu / 60:.1f} min ({'within' if cpu <= 900 else 'over'} 15 min), "
              f"wall {sum(c['wall_s'] for c in costs.values()) / 60:.1f} min", flush=True)
    if len(rows) >= 2:
        # CPU time as well as wall time: on a shared machine the wall time also measures the others
        voxels = [r["voxels"] for r in rows]
        for clock in ("wall_s", "cpu_s"):
            parts = [f"total {fitted_exponent(voxels, [sum(c[clock] for c in r['costs'].values()) for r in rows]):.2f}"]
            for stage in STAGES:
                if all(stage in r["costs"] and r["costs"][stage][clock] > 0 for r in rows):
                    parts.append(f"{stage} {fitted_exponent(voxels, [r['costs'][stage][clock] for r in rows]):.2f}")
            print(f"{clock.split('_')[0]} time ~ voxels^b, fitted b: " + ", ".join(parts))
    (args.work / "bench_scale.json").write_text(json.dumps(rows, indent=1, default=float))


if __name__ == "__main__":
    main()
