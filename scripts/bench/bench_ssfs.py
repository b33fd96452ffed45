"""Table 6 of the source, measured: RMS surface error (mm) of SSFS per tooth type and method.

For each tooth type, phantom teeth (``dentdb.phantom.anatomy``) are drawn from the type's parameter
distribution. The priors come from one of two sources (``--priors``):

- ``direct`` (default): the first ``--n-train`` teeth become the priors, built DIRECTLY from the
  phantom meshes: tooth-frame meshes -> Monge height maps of the crown (``shapemodel.monge.height_map``
  on one ``covering_grid``, the part above ``CROWN_FRACTION`` of the mean crown height) ->
  ``PCAShapeModel`` (DD) and ``TwoDPCAShapeModel`` (AAA). This skips the ingest -> align ->
  correspond -> heightmaps pipeline; the phantom's tooth frame already is the aligned frame.
- ``pipeline``: the priors are built by dentdb's own commands, as a user would, in a temporary
  database folder: ``dentdb phantom generate --kind teeth_on_wax --tooth T`` (``--n-train``
  specimens, default ``PIPELINE_MAX_TRAINING`` or the source's count if smaller) -> ``dentdb
  ingest`` (segmentation, tooth separation, meshing) -> ``dentdb align`` -> ``dentdb correspond``
  -> ``dentdb heightmaps`` -> ``dentdb prior build`` (``pca`` and ``2dpca``), the group being the
  type's teeth whose segmentation did not fail its quality checks. The priors then live in the
  group's aligned frame (origin at the reference tooth's centroid, z occlusal): each held-out tooth
  is rigidly registered to the alignment's reference mesh (``rigid_register``, moment start) to be
  imaged in that frame, and the crown level for ``heightmaps --min-height`` is that of the mean
  phantom tooth of the type registered the same way. The held-out teeth and their poses are the
  ones ``direct`` draws with the source's training count, so the two modes see the same teeth.

The next ``--n-test`` teeth, which no prior saw, are imaged:

- each held-out MESH is ray-cast at twice the resolution and block-averaged (``render(...,
  supersample=2)``), never through the solvers' grid image model;
- Oren-Nayar-Wolff reflectance (sigma 0.3 rad, saliva 1.33 / enamel 1.62), random in-plane turn,
  tilt up to 5 degrees per axis, shift up to 1.5 mm, working distance 35 mm; the solvers are told the
  distance with an error of up to 5 %;
- clean column: that image; perturbed column: plus 1 % Gaussian noise, a specular lobe
  (0.3 x the albedo at normal incidence, exponent 40), an albedo patch (radius 8 px, albedo x 0.7) on the tooth, 10 %
  vignetting, and the solver is told focal lengths 1 % too long.

The error is the RMS distance from the reconstructed surface's points to the true tooth mesh after
rigid ICP registration (``shapemodel.align.rigid_register``), over the points at or above the crown
level of the tooth frame. The registration is the better of two ICP starts (the row's
``registration_start``): the surface each method puts in front of the camera (``mesh_camera``) moved
by the TRUE pose into the tooth's frame, and, for DD and AAA, the surface in the prior's frame
(``mesh_tooth``) moved there as the held-out tooth was moved into the prior's frame. Either start
alone would let a rigid misplacement decide the error: a surface a few mm off along the optical axis
(a wrong working distance) is beyond ICP's reach from the first, a held-out tooth registered into
the prior's frame a quarter turn off puts the second a quarter turn off. Time is wall time per
tooth and method, pose estimation included. A second block gives the perturbed column's min /
median / max over the held-out teeth and, for DD and AAA, how many poses were turned more than
``WRONG_TURN_DEG`` from the truth and how many results the solver flagged as ambiguous
(``params["pose_ambiguous"]``, see :mod:`shapemodel.ssfs`). Each DD and AAA result is also placed
against the truth where the solver put it, in the camera frame with nothing registered (printed per
result: the RMS distance, that distance once the surface is moved along the lines of sight to the
right depth, and the pose's errors), and a last block counts how many of the results misplaced in
three senses the solver's flags (:data:`FLAGS`) caught and how many others they flagged. The JSON
(``--json``) holds every row with the solver's parameters and the bench's.

Run: ``.venv/bin/python scripts/bench/bench_ssfs.py --n-test 10 --jobs 1`` (the source's training
counts; ``--n-train N`` for N per type; ``--surface-detail 0.1`` gives every tooth individual
surface detail that no prior spans, see :mod:`dentdb.phantom.anatomy`); ``--priors pipeline`` for
priors built by dentdb's commands, ``--cache DIR`` to keep their specimens and ingested databases
for the next run.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

TOOTH_TYPES = {"premolar": "mandibular_premolar", "mandibular molar": "mandibular_molar",
               "mandibular third molar": "third_molar", "maxillary molar": "maxillary_molar",
               "maxillary deciduous molar": "deciduous_molar"}
# training teeth per type in the source (Table 6)
SEED_TRAINING = {"premolar": 30, "mandibular molar": 30, "mandibular third molar": 100, "maxillary molar": 40,
                 "maxillary deciduous molar": 30}
# --priors pipeline: phantom generate + ingest take ~5 s per training tooth (on 2 cores), so the
# source's 100 third molars alone would take ~8 min; at most this many per type
PIPELINE_MAX_TRAINING = 30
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
SURFACE_OFF_MM = 0.2  # the RMS goal: a surface placed farther off than this by the solver's own pose
DEPTH_OFF = 0.05  # a surface's depth off by more than this fraction of the distance: more than the told error
# the solver's flags of a result that may be wrong (params); a result with any of them is flagged
FLAGS = ("pose_ambiguous", "surface_ambiguous", "distance_outside_told")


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


def dentdb_command(args, log):
    """Run ``dentdb ARGS`` as a user would and append what it did to `log`.

    Exit 1 (a series rejected or a member left out, the rest used) is recorded with its warnings;
    a worse exit raises.
    """
    started = time.perf_counter()
    done = subprocess.run([str(Path(sys.executable).with_name("dentdb")), *map(str, args)], capture_output=True,
                          text=True)
    log.append({"command": ["dentdb", *map(str, args)], "exit": done.returncode,
                "seconds": time.perf_counter() - started, "stdout": done.stdout.strip(),
                "warnings": [line for line in done.stderr.splitlines() if line.startswith("warning")]})
    if done.returncode not in (0, 1):
        raise RuntimeError(f"dentdb {args[0]} exited {done.returncode}: {done.stderr.strip()}")
    return done.stdout


def into_aligned_frame(mesh, reference):
    """Rigid registration (moment start) of a tooth-frame mesh onto the alignment's reference mesh; the
    best-fitting turn or flip wins (a near-square crown fits a quarter turn almost as well, and the
    skewness-resolved start is no better a guess for a tooth than the fit)."""
    from shapemodel.align import rigid_register

    return rigid_register(mesh, reference, init="moments", flip_margin=0.0)


def pipeline_priors(tooth_type, n_train, seed, min_height, folder):
    """PCA and 2D-PCA priors built by dentdb's commands from `n_train` phantom specimens in `folder`.

    Parameters
    ----------
    tooth_type : str
        Phantom tooth type of every specimen (one tooth on wax each).
    n_train : int
        Specimens generated; the group is those of the type whose segmentation did not fail QC.
    seed : int
        ``phantom generate --seed`` (its shape streams are not the bench's ``default_rng(seed)``).
    min_height : float
        Crown level (mm) in the tooth frame; mapped into the aligned frame with the mean tooth.
    folder : Path
        Folder for the specimens, the database and the prior files: empty, or one this function filled
        before with the same `n_train` and `seed` (its specimens and ingested database are reused).

    Returns
    -------
    (pca_prior, two_d_prior, reference, info)
        ``reference``: the alignment's reference mesh (aligned frame); ``info``: the commands run,
        the crown level in the aligned frame, the mean tooth's registration and the group's size.
    """
    import trimesh

    import dentdb
    from dentdb.phantom.anatomy import PARAM_TABLE, tooth_mesh
    from shapemodel.ssfs import ShapePrior

    scans, db_path = folder / "scans", folder / "train.db"
    group = f'tooth_type == "{tooth_type}" and qc != "fail"'
    log = []
    # generate + ingest take most of the build; a kept folder (--cache) reuses them for the same specimens
    ingested = folder / "ingested.json"
    if ingested.exists():
        cached = json.loads(ingested.read_text())
        if (cached["n_train"], cached["seed"]) != (n_train, seed):
            raise RuntimeError(f"{folder}: cached specimens are n_train={cached['n_train']} seed={cached['seed']}, "
                               f"not {n_train} / {seed}; use another --cache folder")
        log.extend(cached["commands"])
    else:
        dentdb_command(["phantom", "generate", scans, "--n", n_train, "--kind", "teeth_on_wax", "--tooth",
                        tooth_type, "--seed", seed], log)
        dentdb_command(["ingest", scans, "--db", db_path, "--manifest", scans / "manifest.csv", "--quiet"], log)
        ingested.write_text(json.dumps({"n_train": n_train, "seed": seed, "commands": log}))
    dentdb_command(["align", "--db", db_path, "--group", group, "--name", "train", "--quiet"], log)
    dentdb_command(["correspond", "--db", db_path, "--group", group, "--name", "train", "--alignment", "train",
                    "--quiet"], log)
    arrays, _ = dentdb.open(db_path).get_result("alignment", "train")
    reference = trimesh.Trimesh(arrays["reference_vertices"], arrays["reference_faces"], process=False)
    # the crown level of the mean tooth's axis, moved into the aligned frame like a held-out tooth
    mean_params = {name: mean for name, (mean, _) in PARAM_TABLE[tooth_type].items()}
    mean_tooth = tooth_mesh(tooth_type, mean_params, voxel_mm=VOXEL_MM)
    registration = into_aligned_frame(mean_tooth, reference)
    level = float((registration.transform @ [0.0, 0.0, min_height, 1.0])[2])
    dentdb_command(["heightmaps", "--db", db_path, "--group", group, "--name", "crowns", "--alignment", "train",
                    "--shape", f"{GRID[0]}x{GRID[1]}", "--min-height", f"{level:.4f}", "--quiet"], log)
    priors = {}
    for method in ("pca", "2dpca"):
        out = folder / f"{method}.prior.h5"
        dentdb_command(["prior", "build", "--db", db_path, "--source", "heightmaps:crowns", "--method", method,
                        "--n-components", N_COMPONENTS, "--k", TWO_D_K, "--out", out], log)
        priors[method] = ShapePrior.load(out)
    info = {"commands": log, "min_height_aligned_mm": level, "n_group": int(priors["pca"].model.n_samples_),
            "mean_tooth_registration_mm": registration.mean_distance,
            "mean_tooth_candidate": registration.init_candidate}
    return priors["pca"], priors["2dpca"], reference, info


def surface_error(placements, truth, min_height):
    """RMS (mm) from the reconstruction's points to the true mesh after rigid ICP, crown points only, the
    placement the best registration started from, and the RMS from every start; the best is (None, None)
    when no point lies at or above the crown level from any start (a surface ICP moved wholly below it).

    ``placements`` maps a name to the reconstructed surface placed in the tooth's frame one way; each is
    the same surface moved rigidly, and the registration is the best ICP over those starts (ICP from one
    start alone misses a surface placed a few mm off, or a quarter turn off, by a pose the error should
    not judge: the table is the shape's error after rigid registration).
    """
    from shapemodel.align import rigid_register
    from shapemodel.distances import MeshQuery

    query = MeshQuery(truth)
    by_start = {}
    for name, mesh in placements.items():
        registration = rigid_register(mesh, truth, init="identity", max_iterations=30)
        points = np.asarray(mesh.vertices) @ registration.transform[:3, :3].T + registration.transform[:3, 3]
        points = points[points[:, 2] >= min_height]
        by_start[name] = float(np.sqrt(np.mean(query.distance(points) ** 2))) if len(points) else None
    found = {name: rms for name, rms in by_start.items() if rms is not None}
    best = min(found, key=found.get) if found else None
    return (found[best] if best else None), best, by_start


def prior_floor(prior, seen, back, truth, min_height):
    """The error (as :func:`surface_error`) of the prior's own best account of a held-out tooth: its
    height map on the prior's grid projected onto the modes (what no image can improve on), and of
    that height map itself (the grid's floor); ``seen`` is the tooth in the prior's frame, ``back``
    the transform to the tooth's own frame."""
    from shapemodel.align import transform_mesh
    from shapemodel.monge import height_map, height_map_to_mesh

    grid = prior.grid
    # no crown level here (the pipeline's frame has its own): the grid's mask bounds the map, and the
    # error counts only points at or above the tooth frame's crown level
    observed = height_map(seen, axis=grid.frame[:, 2], shape=grid.heights.shape, pixel_size=grid.pixel_size,
                          origin=grid.origin, u_hint=grid.frame[:, 0])
    valid = observed.mask & grid.mask
    coefficients = prior.model.transform(np.where(valid, observed.heights, np.nan)[None], masks=valid[None])[0]
    projected = transform_mesh(height_map_to_mesh(prior.height_map(coefficients)), back)
    return {"projection_mm": surface_error({"prior": projected}, truth, min_height)[0],
            "height_map_mm": surface_error({"map": transform_mesh(height_map_to_mesh(observed), back)}, truth,
                                           min_height)[0]}


def placement_error(mesh_camera, crown_points, truth_camera) -> dict:
    """How far off the solver put a surface in the camera frame, nothing registered.

    ``crown_points`` is a mask of the reconstructed surface's vertices, ``truth_camera`` a MeshQuery
    of the true surface where it is in the camera frame. Returns ``placement_mm``, the RMS distance
    from the crown points to the true surface (the shape's error included); ``depth_offset_mm``,
    the median distance along the lines of sight from the true surface to the crown points (+
    farther: the working-distance error, which the image fixes only through the prior's sizes);
    and ``placement_at_depth_mm``, the RMS distance once each point is moved along its line of
    sight by that offset (what is left: shift, tilt, turn and shape). All None without a crown point on
    a line of sight to the true surface.
    """
    points = np.asarray(mesh_camera.vertices)[crown_points]
    if not len(points):
        return {"placement_mm": None, "depth_offset_mm": None, "placement_at_depth_mm": None}
    reach = np.linalg.norm(points, axis=1)
    hit, _ = truth_camera.cast_rays(np.zeros_like(points), points)
    seen = np.isfinite(hit)
    if not seen.any():
        return {"placement_mm": None, "depth_offset_mm": None, "placement_at_depth_mm": None}
    offset = float(np.median(reach[seen] - hit[seen]))
    moved = points * ((reach - offset) / reach)[:, None]

    def rms(values):
        return float(np.sqrt(np.mean(truth_camera.distance(values) ** 2)))

    return {"placement_mm": rms(points), "depth_offset_mm": offset, "placement_at_depth_mm": rms(moved)}


def pose_error(found, true, reference_point) -> dict:
    """A found pose against the true one at the prior's reference point (camera frame): depth error
    (mm, along the optical axis, + farther), lateral shift (mm), tilt between the occlusal axes and
    in-plane turn (degrees, 0-180)."""
    from shapemodel.camera import in_plane_deg, turn_between_deg

    offset = found.apply(reference_point) - true.apply(reference_point)
    tilt = np.rad2deg(np.arccos(np.clip(found.rotation[:, 2] @ true.rotation[:, 2], -1.0, 1.0)))
    return {"depth_mm": float(offset[2]), "lateral_mm": float(np.hypot(offset[0], offset[1])),
            "tilt_deg": float(tilt), "turn_deg": turn_between_deg(in_plane_deg(found), in_plane_deg(true))}


def bench_type(label, tooth_type, n_train, n_test, seed, priors="direct", cache=None, surface_detail_mm=0.0):
    import trimesh

    from dentdb.phantom.anatomy import PARAM_TABLE, sample_tooth_params, tooth_mesh
    from shapemodel.align import transform_mesh
    from shapemodel.camera import occlusal_pose
    from shapemodel.distances import MeshQuery
    from shapemodel.reflectance import OrenNayarWolff
    from shapemodel.render import render
    from shapemodel.ssfs import ReconstructionInputError, reconstruct

    rng = np.random.default_rng(seed)
    min_height = CROWN_FRACTION * PARAM_TABLE[tooth_type]["crown_height"][0]
    pipeline = None
    if priors == "direct":
        meshes = [tooth_mesh(tooth_type, sample_tooth_params(tooth_type, rng, surface_detail_mm=surface_detail_mm),
                             voxel_mm=VOXEL_MM) for _ in range(n_train + n_test)]
        tests = meshes[n_train:]
        pca_prior, two_d_prior = build_priors(meshes[:n_train], min_height)
        to_prior = [np.eye(4)] * n_test
    else:
        # the held-out teeth (and, the stream being the same, the poses) of direct mode at the source's count
        for _ in range(SEED_TRAINING[label]):
            sample_tooth_params(tooth_type, rng)
        tests = [tooth_mesh(tooth_type, sample_tooth_params(tooth_type, rng), voxel_mm=VOXEL_MM) for _ in range(n_test)]
        started = time.perf_counter()
        if cache is None:
            with tempfile.TemporaryDirectory(prefix="bench-ssfs-") as folder:
                pca_prior, two_d_prior, reference, pipeline = pipeline_priors(tooth_type, n_train, seed, min_height,
                                                                              Path(folder))
        else:
            folder = Path(cache) / tooth_type
            folder.mkdir(parents=True, exist_ok=True)
            pca_prior, two_d_prior, reference, pipeline = pipeline_priors(tooth_type, n_train, seed, min_height,
                                                                          folder)
        pipeline["seconds"] = time.perf_counter() - started
        registrations = [into_aligned_frame(truth, reference) for truth in tests]
        to_prior = [r.transform for r in registrations]
        pipeline["test_registration_mm"] = [r.mean_distance for r in registrations]
        print(f"{label}: pipeline priors from {pipeline['n_group']} of {n_train} specimens in "
              f"{pipeline['seconds']:.0f} s; crown level {pipeline['min_height_aligned_mm']:.2f} mm in the aligned "
              f"frame; held-out teeth registered within {np.max(pipeline['test_registration_mm']):.3f} mm (max mean "
              f"distance)", file=sys.stderr, flush=True)
    cam = camera()
    rows, floors = [], []
    for truth, transform in zip(tests, to_prior):
        seen = transform_mesh(truth, transform)  # the tooth in the prior's frame
        back = np.linalg.inv(transform)
        floors.append({method: prior_floor(prior, seen, back, truth, min_height)
                       for method, prior in (("aaa", two_d_prior), ("dd", pca_prior))})
        pose = occlusal_pose(DISTANCE_MM, in_plane_deg=rng.uniform(0, 360), tilt_deg=rng.uniform(-5, 5, 2),
                             shift_mm=rng.uniform(-1.5, 1.5, 2), target=two_d_prior.reference_point)
        truth_camera = MeshQuery(trimesh.Trimesh(pose.apply(seen.vertices), seen.faces, process=False))
        told_distance = DISTANCE_MM * (1 + rng.uniform(-0.05, 0.05))
        truth_image = render(seen, cam, pose, OrenNayarWolff(sigma=0.3, albedo=1000.0), supersample=2)
        tooth_pixels = np.argwhere(truth_image.mask)
        patch_centre = tooth_pixels[rng.integers(len(tooth_pixels))][::-1]
        perturbed = render(seen, cam, pose, OrenNayarWolff(sigma=0.3, albedo=1000.0), supersample=2,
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
                # into the tooth's own frame (where the crown level is): the surface the solver puts in front
                # of the camera moved by the TRUE pose and, with a prior, its surface in the prior's frame
                # (placed by the solver's own pose)
                placements = {"true pose": transform_mesh(trimesh.Trimesh(
                    pose.apply_inverse(result.mesh_camera.vertices), result.mesh_camera.faces, process=False), back)}
                if method != "b":
                    placements["solver pose"] = transform_mesh(result.mesh_tooth, back)
                rms, start, by_start = surface_error(placements, truth, min_height)
                row = {"type": label, "condition": condition, "method": method, "rms_mm": rms,
                       "registration_start": start, "rms_mm_by_start": by_start, "seconds": seconds}
                if row["rms_mm"] is None:  # counted and reported like a refusal, not averaged
                    row["refused"] = "no reconstructed point at or above the crown level after ICP"
                placed = ""
                if method != "b":
                    # the crown points as the solver's own surface in the tooth's frame has them
                    crown_points = placements["solver pose"].vertices[:, 2] >= min_height
                    error = pose_error(result.pose, pose, prior.reference_point)
                    row.update(**placement_error(result.mesh_camera, crown_points, truth_camera),
                               pose_error=error, in_plane_error_deg=error["turn_deg"],
                               pose_margin=result.params["pose_margin"],
                               **{flag: result.params[flag] for flag in FLAGS})
                    placed = "; no crown point on a line of sight to the true surface" if row[
                        "placement_mm"] is None else (
                              f"; placed {row['placement_mm']:.3f} mm off, {row['placement_at_depth_mm']:.3f} mm at "
                              f"the right depth (surface depth {row['depth_offset_mm']:+.2f} mm; pose at the "
                              f"reference point: depth {error['depth_mm']:+.2f} mm, lateral {error['lateral_mm']:.2f} "
                              f"mm, tilt {error['tilt_deg']:.1f} deg, turn {error['turn_deg']:.0f} deg); told "
                              f"{told_distance / DISTANCE_MM - 1:+.1%}; flagged: "
                              f"{', '.join(flag for flag in FLAGS if row[flag]) or 'none'}")
                row["params"] = result.params
                rows.append(row)
                print(f"{label}: tooth {(len(rows) - 1) // 6 + 1}/{n_test} {condition} {method} "
                      f"{row['rms_mm'] if row['rms_mm'] is None else round(row['rms_mm'], 3)} mm {seconds:.1f} s"
                      f"{placed}", file=sys.stderr, flush=True)
    return {"type": label, "rows": rows, "floors": floors, "n_train": n_train, "n_test": n_test, "seed": seed,
            "priors": priors, "pipeline": pipeline,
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
          f"flagged ambiguous, both; surfaces: placed by the solver's pose > {SURFACE_OFF_MM} mm off, flagged "
          "surface-ambiguous, both")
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
            # the result as the solver places it: off when its own pose puts it farther than the goal
            off = [r["rms_mm_by_start"].get("solver pose", 0.0) > SURFACE_OFF_MM for r in fitted]
            doubted = [r.get("surface_ambiguous", False) for r in fitted]
            poses.append(f"surfaces {sum(off)}/{sum(doubted)}/{sum(o and d for o, d in zip(off, doubted))}")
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


def print_floors(results):
    """Per type, the mean error of each prior's own best account of the held-out teeth (their height
    maps projected onto the modes) beside the solver's, and of the height maps themselves."""
    print("\nwhat the priors allow: held-out height maps projected onto the modes (AAA's 2D-PCA / DD's PCA) and the "
          "height maps themselves, mean RMS (mm); the solvers' clean and perturbed means for comparison")
    def mean(values):  # a surface ICP moved wholly below the crown level has no error (None)
        values = [v for v in values if v is not None]
        return np.mean(values) if values else np.nan

    for result in results:
        floors = result["floors"]
        cells = [f"{method.upper()} {mean([f[method]['projection_mm'] for f in floors]):.3f}"
                 for method in ("aaa", "dd")]
        solved = [f"{method.upper()} " + " / ".join(
            f"{mean([r['rms_mm'] for r in result['rows'] if r['method'] == method and r['condition'] == c]):.3f}"
            for c in ("clean", "perturbed")) for method in ("aaa", "dd")]
        print(f"{result['type']:28s} projection {', '.join(cells)}; height map "
              f"{mean([f['dd']['height_map_mm'] for f in floors]):.3f} | solved {', '.join(solved)}")


def print_flags(results):
    """What the solver's flags (:data:`FLAGS`, each and any of them) caught over every AAA and DD
    result, for three meanings of a misplaced surface (camera frame, nothing registered): more than
    :data:`SURFACE_OFF_MM` off; more than that once moved to the right depth along the lines of
    sight (turn, shift, tilt or shape wrong); its depth off by more than :data:`DEPTH_OFF` of the
    working distance (what the told distance's error allows)."""
    fitted = [r for result in results for r in result["rows"] if r["method"] in ("aaa", "dd") and "placement_mm" in r]
    criteria = {
        f"placed > {SURFACE_OFF_MM} mm off": [r["placement_mm"] is None or r["placement_mm"] > SURFACE_OFF_MM
                                              for r in fitted],
        f"> {SURFACE_OFF_MM} mm off at the right depth": [
            r["placement_at_depth_mm"] is None or r["placement_at_depth_mm"] > SURFACE_OFF_MM for r in fitted],
        f"depth > {DEPTH_OFF:.0%} off": [r["depth_offset_mm"] is None
                                         or abs(r["depth_offset_mm"]) > DEPTH_OFF * DISTANCE_MM for r in fitted]}
    flags = {flag: np.array([r[flag] for r in fitted], dtype=bool) for flag in FLAGS}
    flags["any flag"] = np.any(list(flags.values()), axis=0)
    print(f"\nflags over the {len(fitted)} AAA and DD results (camera frame, nothing registered): misplaced caught / "
          "others flagged")
    print(f"{'misplaced when':34s} {'how many':>8s} " + " ".join(f"{name:>20s}" for name in flags))
    for name, off in criteria.items():
        off = np.array(off, dtype=bool)
        print(f"{name:34s} {off.sum():3d}/{len(off):<4d} " + " ".join(
            f"{np.sum(flagged & off):>9d}/{off.sum():<3d}{np.sum(flagged & ~off):>4d}/{(~off).sum():<3d}"
            for flagged in flags.values()))


def print_pipeline(results):
    """Per type: the group the pipeline priors were built from, their modes and the frames' fit."""
    print("\npipeline priors: members (QC not failed) of specimens, modes PCA / 2D-PCA, crown level in the aligned "
          "frame, build time; held-out teeth's registration to the reference (mean distance, max)")
    for result in results:
        info = result["pipeline"]
        print(f"{result['type']:28s} {info['n_group']}/{result['n_train']}, modes {result['modes']['pca']} / "
              f"{result['modes']['2dpca']}, level {info['min_height_aligned_mm']:.2f} mm, {info['seconds']:.0f} s; "
              f"registration {np.mean(info['test_registration_mm']):.3f} mm, max "
              f"{np.max(info['test_registration_mm']):.3f} mm")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--priors", choices=("direct", "pipeline"), default="direct",
                        help="priors from the phantom meshes directly, or built by phantom generate -> ingest -> "
                             "align -> correspond -> heightmaps -> prior build")
    parser.add_argument("--n-train", type=int, default=None,
                        help="training teeth per type (default: the source's 30, 30, 100, 40, 30; with --priors "
                             f"pipeline at most {PIPELINE_MAX_TRAINING})")
    parser.add_argument("--n-test", type=int, default=10)
    parser.add_argument("--jobs", type=int, default=1, help="worker processes (one tooth type each)")
    parser.add_argument("--types", nargs="*", default=list(TOOTH_TYPES))
    parser.add_argument("--cache", default=None,
                        help="with --priors pipeline: keep each type's phantom specimens and ingested database in "
                             "CACHE/<tooth type>/ and reuse them on the next run (align and what follows re-run)")
    parser.add_argument("--surface-detail", type=float, default=0.0, metavar="MM",
                        help="with --priors direct: every tooth (training and held out) gets individual surface "
                             "detail of this SD (dentdb.phantom.anatomy, e.g. 0.1), which no prior's modes span")
    parser.add_argument("--json", help="also write the rows to this file")
    args = parser.parse_args()
    if args.surface_detail and args.priors != "direct":
        parser.error("--surface-detail: only with --priors direct (dentdb phantom generate draws no detail)")
    limit = PIPELINE_MAX_TRAINING if args.priors == "pipeline" else None
    n_train = [args.n_train or min(SEED_TRAINING[t], limit or SEED_TRAINING[t]) for t in args.types]
    with ProcessPoolExecutor(args.jobs) as pool:
        results = list(pool.map(bench_type, args.types, [TOOTH_TYPES[t] for t in args.types], n_train,
                                # a type's seed is its place in TOOTH_TYPES: a --types subset draws the same teeth
                                [args.n_test] * len(args.types), [list(TOOTH_TYPES).index(t) for t in args.types],
                                [args.priors] * len(args.types), [args.cache] * len(args.types),
                                [args.surface_detail] * len(args.types)))
    print(f"RMS surface error (mm) after rigid registration, mean over held-out teeth; time per tooth (s); "
          f"priors: {args.priors}" + (f"; surface detail SD {args.surface_detail} mm" if args.surface_detail else ""))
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
            print(f"  {result['type']}: {len(refused)} reconstructions refused or with no crown point "
                  f"(left out of the means): "
                  + "; ".join(f"{r['condition']} {r['method']}" for r in refused))
    print_spread_and_poses(results)
    print_floors(results)
    print_flags(results)
    if args.priors == "pipeline":
        print_pipeline(results)
    if args.json:
        from dentdb.params import json_default

        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(results, f, indent=1, default=json_default)


if __name__ == "__main__":
    main()
