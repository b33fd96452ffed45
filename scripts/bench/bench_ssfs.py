"""Table 6 of the source, measured: RMS surface error (mm) of SSFS per tooth type and method.

For each tooth type, phantom teeth (``dentdb.phantom.anatomy``) are drawn from the type's parameter
distribution. The first ``--n-train`` become the priors, built DIRECTLY from the phantom meshes:
tooth-frame meshes -> Monge height maps of the crown (``shapemodel.monge.height_map`` on one
``covering_grid``, the part above ``CROWN_FRACTION`` of the mean crown height) -> ``PCAShapeModel``
(DD) and ``TwoDPCAShapeModel`` (AAA). This skips the ingest -> align -> correspond -> heightmaps
pipeline (too slow here); the phantom's tooth frame already is the aligned frame. The next
``--n-test`` teeth, which no prior saw, are imaged:

- each held-out MESH is ray-cast at twice the resolution and block-averaged (``render(...,
  supersample=2)``), never through the solvers' grid image model;
- Oren-Nayar-Wolff reflectance (sigma 0.3 rad, saliva 1.33 / enamel 1.62), random in-plane turn,
  tilt up to 5 degrees per axis, shift up to 1.5 mm, working distance 35 mm; the solvers are told the
  distance with an error of up to 5 %;
- clean column: that image; perturbed column: plus 1 % Gaussian noise, a specular lobe
  (0.3 x the albedo at normal incidence, exponent 40), an albedo patch (radius 8 px, albedo x 0.7) on the tooth, 10 %
  vignetting, and the solver is told focal lengths 1 % too long.

The error is the RMS distance from the reconstructed surface's points to the true tooth mesh after
rigid ICP registration (``shapemodel.align.rigid_register``, from the solver's pose for DD and AAA
and from the true pose for B), over the points at or above the crown level. Time is wall time per
tooth and method, pose estimation included. A second block gives the perturbed column's min /
median / max over the held-out teeth and, for DD and AAA, how many poses were turned more than
``WRONG_TURN_DEG`` from the truth and how many results the solver flagged as ambiguous
(``params["pose_ambiguous"]``, see :mod:`shapemodel.ssfs`). The JSON (``--json``) holds every row
with the solver's parameters and the bench's.

Run: ``.venv/bin/python scripts/bench/bench_ssfs.py --n-test 10 --jobs 1`` (the source's training
counts; ``--n-train N`` for N per type).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

TOOTH_TYPES = {"premolar": "mandibular_premolar", "mandibular molar": "mandibular_molar",
               "mandibular third molar": "third_molar", "maxillary molar": "maxillary_molar",
               "maxillary deciduous molar": "deciduous_molar"}
# training teeth per type in the source (Table 6)
SEED_TRAINING = {"premolar": 30, "mandibular molar": 30, "mandibular third molar": 100, "maxillary molar": 40,
                 "maxillary deciduous molar": 30}
CROWN_FRACTION = 0.55
GRID = (48, 48)
DISTANCE_MM = 35.0
VOXEL_MM = 0.25
# modes kept by both priors (a fraction of the training variance) and the 2D-PCA column count K
N_COMPONENTS, TWO_D_K = 0.98, 10
# the perturbed image: what real images have and the solvers do not model
PERTURBATIONS = {"noise_sd": 0.01, "specular": {"strength": 300.0, "exponent": 40.0}, "vignetting": 0.1}
PATCH = {"radius_px": 8, "factor": 0.7}
FOCAL_SCALE = 1.01  # the focal lengths the solvers are told, over the true ones
# a pose turned this far from the truth counts as a wrong turn in the report
WRONG_TURN_DEG = 45.0


def camera():
    from shapemodel.camera import Camera

    return Camera(fx=500.0, fy=500.0, cx=127.5, cy=127.5, width=256, height=256, k1=0.0, k2=0.0)


def build_priors(meshes, min_height, n_components=N_COMPONENTS):
    """PCA and 2D-PCA priors (ShapePrior) from tooth-frame meshes on one covering grid."""
    from shapemodel.monge import covering_grid, height_map, viewing_frame
    from shapemodel.pca import PCAShapeModel
    from shapemodel.pca2d import TwoDPCAShapeModel
    from shapemodel.ssfs import ShapePrior

    frame = viewing_frame((0.0, 0.0, 1.0))
    pixel_size, origin = covering_grid(meshes, frame, GRID, min_height=min_height)
    maps = [height_map(m, shape=GRID, pixel_size=pixel_size, origin=origin, min_height=min_height) for m in meshes]
    heights = np.array([hm.heights for hm in maps])
    masks = np.array([hm.mask for hm in maps])
    pca = PCAShapeModel(n_components=n_components).fit(heights, masks=masks)
    two_d = TwoDPCAShapeModel(k=TWO_D_K, n_components=n_components).fit(heights, masks=masks)
    return ShapePrior.from_model(pca, maps[0]), ShapePrior.from_model(two_d, maps[0])


def surface_error(points_mesh, truth, min_height, init):
    """RMS (mm) from the reconstruction's points to the true mesh after rigid ICP, crown points only."""
    from shapemodel.align import rigid_register
    from shapemodel.distances import MeshQuery

    registration = rigid_register(points_mesh, truth, init=init, max_iterations=30)
    points = np.asarray(points_mesh.vertices) @ registration.transform[:3, :3].T + registration.transform[:3, 3]
    points = points[points[:, 2] >= min_height]
    distances = MeshQuery(truth).distance(points)
    return float(np.sqrt(np.mean(distances**2)))


def in_plane_error(found, true) -> float:
    """|difference| (degrees, 0-180) of the turns about the optical axis of two occlusal poses."""
    from shapemodel.camera import in_plane_deg

    return float(abs((in_plane_deg(found) - in_plane_deg(true) + 180.0) % 360.0 - 180.0))


def bench_type(label, tooth_type, n_train, n_test, seed):
    import trimesh

    from dentdb.phantom.anatomy import PARAM_TABLE, sample_tooth_params, tooth_mesh
    from shapemodel.camera import occlusal_pose
    from shapemodel.reflectance import OrenNayarWolff
    from shapemodel.render import render
    from shapemodel.ssfs import ReconstructionInputError, reconstruct

    rng = np.random.default_rng(seed)
    meshes = [tooth_mesh(tooth_type, sample_tooth_params(tooth_type, rng), voxel_mm=VOXEL_MM)
              for _ in range(n_train + n_test)]
    min_height = CROWN_FRACTION * PARAM_TABLE[tooth_type]["crown_height"][0]
    pca_prior, two_d_prior = build_priors(meshes[:n_train], min_height)
    cam = camera()
    rows = []
    for truth in meshes[n_train:]:
        pose = occlusal_pose(DISTANCE_MM, in_plane_deg=rng.uniform(0, 360), tilt_deg=rng.uniform(-5, 5, 2),
                             shift_mm=rng.uniform(-1.5, 1.5, 2), target=two_d_prior.reference_point)
        told_distance = DISTANCE_MM * (1 + rng.uniform(-0.05, 0.05))
        truth_image = render(truth, cam, pose, OrenNayarWolff(sigma=0.3, albedo=1000.0), supersample=2)
        tooth_pixels = np.argwhere(truth_image.mask)
        patch_centre = tooth_pixels[rng.integers(len(tooth_pixels))][::-1]
        perturbed = render(truth, cam, pose, OrenNayarWolff(sigma=0.3, albedo=1000.0), supersample=2,
                           albedo_patch={"centre_px": patch_centre, **PATCH}, rng=rng, **PERTURBATIONS)
        for condition, image, told_camera in (("clean", truth_image.image, cam),
                                              ("perturbed", perturbed.image, cam.with_focal_scale(FOCAL_SCALE))):
            for method, prior in (("aaa", two_d_prior), ("dd", pca_prior), ("b", two_d_prior)):
                started = time.perf_counter()
                try:
                    result = reconstruct(image, told_camera, prior if method != "b" else None, method,
                                         told_distance)
                except ReconstructionInputError as exc:  # counted and reported, not averaged
                    rows.append({"type": label, "condition": condition, "method": method, "rms_mm": None,
                                 "seconds": time.perf_counter() - started, "refused": str(exc)})
                    print(f"{label}: {condition} {method} refused: {exc}", file=sys.stderr, flush=True)
                    continue
                seconds = time.perf_counter() - started
                if method == "b":
                    mesh = trimesh.Trimesh(pose.apply_inverse(result.mesh_camera.vertices), result.mesh_camera.faces,
                                           process=False)
                else:
                    mesh = result.mesh_tooth
                row = {"type": label, "condition": condition, "method": method,
                       "rms_mm": surface_error(mesh, truth, min_height, "identity"), "seconds": seconds}
                if method != "b":
                    row.update(in_plane_error_deg=in_plane_error(result.pose, pose),
                               pose_margin=result.params["pose_margin"],
                               pose_ambiguous=result.params["pose_ambiguous"])
                row["params"] = result.params
                rows.append(row)
                print(f"{label}: tooth {(len(rows) - 1) // 6 + 1}/{n_test} {condition} {method} "
                      f"{rows[-1]['rms_mm']:.3f} mm {seconds:.1f} s", file=sys.stderr, flush=True)
    return {"type": label, "rows": rows, "n_train": n_train, "n_test": n_test, "seed": seed,
            "modes": {"pca": int(pca_prior.model.n_components_), "2dpca": int(two_d_prior.model.n_components_)},
            "bench_params": {"crown_fraction": CROWN_FRACTION, "min_height_mm": min_height, "grid": list(GRID),
                             "n_components": N_COMPONENTS, "two_d_k": TWO_D_K, "distance_mm": DISTANCE_MM,
                             "voxel_mm": VOXEL_MM, "camera": cam.to_dict(), "perturbations": PERTURBATIONS,
                             "albedo_patch": PATCH, "focal_scale_told": FOCAL_SCALE,
                             "reflectance": OrenNayarWolff(sigma=0.3, albedo=1000.0).params()}}


def print_spread_and_poses(results):
    """Per type: min / median / max of the perturbed RMS, and for AAA and DD (clean + perturbed) the
    turns found more than 45 degrees off the true one and the results flagged ambiguous."""
    print("\nperturbed RMS (mm) min / median / max; poses (clean + perturbed): turned > 45 deg off the truth, "
          "flagged ambiguous, both")
    for result in results:
        rows = [r for r in result["rows"] if r["rms_mm"] is not None]
        cells = []
        for method in ("aaa", "dd", "b"):
            values = [r["rms_mm"] for r in rows if r["condition"] == "perturbed" and r["method"] == method]
            cells.append(f"{method.upper()} {np.min(values):.3f} / {np.median(values):.3f} / {np.max(values):.3f}")
        poses = []
        for method in ("aaa", "dd"):
            fitted = [r for r in rows if r["method"] == method]
            wrong = [r["in_plane_error_deg"] > WRONG_TURN_DEG for r in fitted]
            flagged = [r["pose_ambiguous"] for r in fitted]
            poses.append(f"{method.upper()} {sum(wrong)}/{sum(flagged)}/{sum(w and f for w, f in zip(wrong, flagged))}"
                         f" of {len(fitted)}")
        print(f"{result['type']:28s} " + "; ".join(cells) + " | " + "; ".join(poses))
    print("\nAAA - DD, paired over the same images: mean +- standard error (mm)")
    for result in results:
        cells = []
        for condition in ("clean", "perturbed"):
            by_image = {}
            for index, r in enumerate(result["rows"]):
                if r["condition"] == condition and r["method"] in ("aaa", "dd") and r["rms_mm"] is not None:
                    by_image.setdefault(index // 6, {})[r["method"]] = r["rms_mm"]
            differences = [pair["aaa"] - pair["dd"] for pair in by_image.values() if len(pair) == 2]
            error = np.std(differences, ddof=1) / np.sqrt(len(differences)) if len(differences) > 1 else np.nan
            cells.append(f"{condition} {np.mean(differences):+.3f} +- {error:.3f}")
        print(f"{result['type']:28s} " + "; ".join(cells))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-train", type=int, default=None,
                        help="training teeth per type (default: the source's 30, 30, 100, 40, 30)")
    parser.add_argument("--n-test", type=int, default=10)
    parser.add_argument("--jobs", type=int, default=1, help="worker processes (one tooth type each)")
    parser.add_argument("--types", nargs="*", default=list(TOOTH_TYPES))
    parser.add_argument("--json", help="also write the rows to this file")
    args = parser.parse_args()
    with ProcessPoolExecutor(args.jobs) as pool:
        results = list(pool.map(bench_type, args.types, [TOOTH_TYPES[t] for t in args.types],
                                [args.n_train or SEED_TRAINING[t] for t in args.types],
                                [args.n_test] * len(args.types),
                                range(len(args.types))))
    print("RMS surface error (mm) after rigid registration, mean over held-out teeth; time per tooth (s)")
    print(f"{'tooth type':28s} {'N':>7s} | {'AAA':>6s} {'DD':>6s} {'B':>6s} (clean) | {'AAA':>6s} {'DD':>6s} "
          f"{'B':>6s} (perturbed) | {'t AAA':>6s} {'t DD':>6s} {'t B':>6s}")
    for result in results:
        rows = result["rows"]

        def mean(condition, method):
            return np.mean([r["rms_mm"] for r in rows if r["condition"] == condition and r["method"] == method
                            and r["rms_mm"] is not None])

        n = f"{result['n_train']}/{result['n_test']}"
        print(f"{result['type']:28s} {n:>7s} | " + " ".join(f"{mean('clean', m):6.3f}" for m in ("aaa", "dd", "b"))
              + "         | " + " ".join(f"{mean('perturbed', m):6.3f}" for m in ("aaa", "dd", "b"))
              + "             | " + " ".join(f"{np.mean([r['seconds'] for r in rows if r['method'] == m]):6.2f}"
                                             for m in ("aaa", "dd", "b")))
        refused = [r for r in rows if r["rms_mm"] is None]
        if refused:
            print(f"  {result['type']}: {len(refused)} reconstructions refused (left out of the means): "
                  + "; ".join(f"{r['condition']} {r['method']}" for r in refused))
    print_spread_and_poses(results)
    if args.json:
        from dentdb.params import json_default

        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(results, f, indent=1, default=json_default)


if __name__ == "__main__":
    main()
