"""Benchmark: aligning and corresponding a group of phantom molars.

A population of mandibular molars with known shape parameters is meshed (not timed) and each but
the first is put in a random pose (rotation up to ``--max-angle`` degrees, translation up to 20 mm).
Timed stages, per shape:

* ``align``: `shapemodel.align.align_group` to the first molar (moment-started ICP);
* ``landmarks``: `shapemodel.landmarks.detect_landmarks` on the aligned meshes;
* ``correspond``: `shapemodel.correspond.correspond_group` (TPS + projection + refinement).

Times are printed per shape and as ratios to a reference measured in the same run on the same
meshes: one closest-point query of all of a mesh's vertices against another mesh (RaycastingScene
build + query), the elementary operation of every stage. Accuracy against the known shapes is
printed alongside: pose error of the alignment, distance of the corresponded points to the true
surface, and landmark transfer error.

Usage: ``python scripts/bench/bench_correspond.py [--n 50] [--voxel 0.25] [--max-angle 60]``
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial.transform import Rotation

from dentdb.phantom import PARAM_TABLE, sample_tooth_params, tooth_landmarks, tooth_mesh
from dentdb.phantom.anatomy import tooth_shape
from shapemodel.align import align_group, apply_transform, rotation_angle_deg, transform_mesh
from shapemodel.correspond import correspond_group, transfer_points
from shapemodel.distances import MeshQuery
from shapemodel.landmarks import detect_landmarks

TOOTH = "mandibular_molar"


def timed(function):
    start = time.perf_counter()
    value = function()
    return value, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=50, help="molars in the group")
    parser.add_argument("--voxel", type=float, default=0.25, help="phantom meshing grid (mm)")
    parser.add_argument("--max-angle", type=float, default=60.0, help="largest initial rotation (deg)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    rng = np.random.default_rng(args.seed)
    mean = {name: m for name, (m, _) in PARAM_TABLE[TOOTH].items()}
    params = [mean] + [sample_tooth_params(TOOTH, rng) for _ in range(args.n - 1)]
    tooth_frame = [tooth_mesh(TOOTH, p, voxel_mm=args.voxel) for p in params]
    poses = [np.eye(4)]
    for _ in range(args.n - 1):
        axis = rng.normal(size=3)
        angle = np.radians(rng.uniform(0.0, args.max_angle))
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_rotvec(angle * axis / np.linalg.norm(axis)).as_matrix()
        pose[:3, 3] = rng.uniform(-20.0, 20.0, 3)
        poses.append(pose)
    meshes = [transform_mesh(m, p) for m, p in zip(tooth_frame, poses)]
    n_vertices = np.mean([len(m.vertices) for m in meshes])
    print(f"{args.n} {TOOTH} meshes at {args.voxel} mm: {n_vertices:.0f} vertices on average")

    def reference_query():
        """Per-mesh time of the reference operation (best of the group: least disturbed)."""
        return min(timed(lambda: MeshQuery(meshes[0]).closest_points(m.vertices))[1]
                   for m in meshes[1:])
    t_before = reference_query()

    group, t_align = timed(lambda: align_group(meshes, reference="first"))
    aligned = group.aligned(meshes)
    landmarks, t_landmarks = timed(lambda: [detect_landmarks(m, TOOTH) for m in aligned])
    result, t_correspond = timed(lambda: correspond_group(aligned[0], landmarks[0], aligned[1:],
                                                          landmarks[1:]))
    per_shape = {"align": t_align / args.n, "landmarks": t_landmarks / args.n,
                 "correspond": t_correspond / (args.n - 1)}
    per_shape["total"] = sum(per_shape.values())
    # measured before and after the stages: a busy machine shows as a difference between the two
    t_after = reference_query()
    t_reference = 0.5 * (t_before + t_after)
    print(f"reference: one closest-point query of a mesh's vertices: {1e3 * t_reference:.1f} ms "
          f"(before {1e3 * t_before:.1f}, after {1e3 * t_after:.1f})")
    for stage, seconds in per_shape.items():
        print(f"  {stage:<11s} {1e3 * seconds:8.1f} ms per shape  = {seconds / t_reference:6.1f} x reference")

    # accuracy against the known shapes (the alignment is between different teeth: the pose error
    # is the tooth-frame disagreement of the best surface fit, not an ICP failure)
    rotation_errors, surface, transfer = [], [], []
    reference_truth = tooth_landmarks(TOOTH, params[0])
    names = list(reference_truth)
    for k in range(1, args.n):
        to_tooth = np.linalg.inv(group.transforms[k] @ poses[k])
        rotation_errors.append(rotation_angle_deg(to_tooth[:3, :3]))
        points = apply_transform(to_tooth, result.vertices[k - 1])
        surface.append(np.abs(tooth_shape(TOOTH, params[k]).outer_distance(points)).max())
        carried = transfer_points(aligned[0], result.mesh(k - 1),
                                  np.array([reference_truth[n] for n in names]))
        truth = tooth_landmarks(TOOTH, params[k])
        errors = np.linalg.norm(apply_transform(to_tooth, carried)
                                - np.array([truth[n] for n in names]), axis=1)
        transfer.append(errors)
    print(f"tooth-frame rotation after alignment: median {np.median(rotation_errors):.2f} deg, "
          f"max {np.max(rotation_errors):.2f} deg")
    print(f"corresponded points to the true surface: max over shapes {np.max(surface):.3f} mm")
    transfer = np.array(transfer)
    print("true landmarks carried by the correspondence (auto landmarks detected in the aligned "
          "frame), median / max over shapes (mm):")
    for name, column in zip(names, transfer.T):
        print(f"  {name:<20s} {np.median(column):.3f} / {column.max():.3f}")


if __name__ == "__main__":
    main()
