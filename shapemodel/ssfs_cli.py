"""``dentdb ssfs``: render a tooth as an intra-oral camera sees it, and reconstruct a tooth from one image.

    ssfs render MESH --camera CAM.json --pose POSE.json --out image.png
    ssfs reconstruct IMAGE --camera CAM.json --prior P.prior.h5 --method aaa|dd|b [--distance-mm D]
                     [--mask MASK.png] --out recon.stl

Bad input (an image that is not 8/16-bit grayscale, a camera or pose file missing a field, an
empty mask, a distance outside the prior's range, a prior that does not cover the tooth or does
not fit the method) is one line and exit status 2; nothing is written unless everything worked.
"""
from __future__ import annotations

import io
import json
from pathlib import Path

import click
import numpy as np

from dentdb.cli import EXIT_STATUS_HELP, BadInput

from .camera import CameraFileError, load_camera, load_pose
from .reflectance import ENAMEL_INDEX, REFLECTANCE_MODELS, SALIVA_INDEX, make_reflectance
from .render import ImageFileError, read_grayscale, render, write_png16
from .ssfs import (
    DISTINCT_TURN_DEG,
    METHODS,
    SILHOUETTE_DISTANCE_SD,
    ReconstructionInputError,
    ShapePrior,
    distance_from_silhouette,
    reconstruct,
)

INPUT_ERRORS = (CameraFileError, ImageFileError, ReconstructionInputError)


def _reflectance(name, sigma, n_outside, n_inside, albedo=1.0):
    params = {"albedo": albedo}
    if name != "lambert":
        params["sigma"] = sigma
    if name == "oren_nayar_wolff":
        params.update(n_outside=n_outside, n_inside=n_inside)
    return make_reflectance(name, **params)


REFLECTANCE_OPTIONS = [
    click.option("--sigma", type=float, default=0.3, show_default=True, help="Oren-Nayar roughness (rad)."),
    click.option("--n-outside", type=float, default=SALIVA_INDEX, show_default=True,
                 help="Refractive index of the medium on the surface (saliva), Oren-Nayar-Wolff."),
    click.option("--n-inside", type=float, default=ENAMEL_INDEX, show_default=True,
                 help="Refractive index of the surface (enamel), Oren-Nayar-Wolff."),
]


def _with_options(options):
    def decorate(function):
        for option in reversed(options):
            function = option(function)
        return function
    return decorate


@click.group("ssfs", epilog=EXIT_STATUS_HELP)
def ssfs():
    """Statistical shape from shading: a tooth's surface from one intra-oral image and a prior."""


@ssfs.command("render", epilog=EXIT_STATUS_HELP)
@click.argument("mesh", type=click.Path(dir_okay=False))
@click.option("--camera", "camera_path", required=True, type=click.Path(dir_okay=False),
              help="Camera JSON (schemas/camera.json).")
@click.option("--pose", "pose_path", required=True, type=click.Path(dir_okay=False),
              help='Pose JSON: {"rotation": 3x3, "translation_mm": [x, y, z]} (tooth frame -> camera) or '
                   '{"distance_mm": D, "in_plane_deg": a, "tilt_deg": [x, y], "shift_mm": [x, y], '
                   '"target": [x, y, z]}.')
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="16-bit PNG to write.")
@click.option("--reflectance", "reflectance_name", type=click.Choice(sorted(REFLECTANCE_MODELS)),
              default="oren_nayar_wolff", show_default=True)
@_with_options(REFLECTANCE_OPTIONS)
@click.option("--supersample", type=int, default=2, show_default=True,
              help="Render at this multiple of the resolution and average blocks.")
@click.option("--noise", type=float, default=0.0, show_default=True,
              help="Gaussian noise sd as a fraction of the brightest pixel.")
@click.option("--specular", type=(float, float), default=None,
              help="Specular lobe STRENGTH EXPONENT (strength relative to albedo 1).")
@click.option("--vignetting", type=float, default=0.0, show_default=True,
              help="Brightness loss at the farthest image corner (fraction).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the noise.")
def render_command(mesh, camera_path, pose_path, out, reflectance_name, sigma, n_outside, n_inside, supersample,
                   noise, specular, vignetting, seed):
    """Render MESH (STL/PLY/OBJ, tooth frame, mm) as the camera sees it, light at its optical centre.

    The PNG is linear in radiance, its brightest pixel at 60000; the scale is printed.
    """
    import trimesh

    try:
        camera, pose = load_camera(camera_path), load_pose(pose_path)
        try:
            surface = trimesh.load(mesh, force="mesh")
        except (OSError, ValueError) as exc:
            raise ImageFileError(f"{mesh}: not a readable mesh ({exc})") from None
        if len(surface.faces) == 0:
            raise ImageFileError(f"{mesh}: the mesh has no faces")
        reflectance = _reflectance(reflectance_name, sigma, n_outside, n_inside)
        result = render(surface, camera, pose, reflectance, supersample=supersample, noise_sd=noise,
                        specular=None if specular is None else {"strength": specular[0], "exponent": specular[1]},
                        vignetting=vignetting, rng=seed)
        if not result.mask.any():
            raise ReconstructionInputError(f"{mesh}: the tooth is not in the camera's view with this pose")
        scale = write_png16(out, result.image)
    except INPUT_ERRORS as exc:
        raise BadInput(str(exc)) from None
    click.echo(f"wrote {out}: {camera.width} x {camera.height}, {int(result.mask.sum())} tooth pixels, "
               f"counts = {scale:.6g} x radiance")


def _mask_file(path, shape):
    values = read_grayscale(path)
    if values.shape != shape:
        raise ImageFileError(f"{path}: mask is {values.shape[1]} x {values.shape[0]}, the image "
                             f"{shape[1]} x {shape[0]}")
    mask = values > 0
    if not mask.any():
        raise ImageFileError(f"{path}: the mask is empty")
    return mask


def _panel_png(image, result) -> bytes:
    """Input, rendering of the result, residual and depth side by side, as PNG bytes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 4, figsize=(16, 4.4))
    shown = [(image, "input", "gray"), (result.rendering, f"rendering ({result.method.upper()})", "gray"),
             (result.residual, "residual (input - rendering)", "coolwarm"), (result.depth, "depth (mm)", "viridis")]
    for axis, (values, title, cmap) in zip(axes, shown):
        if cmap == "coolwarm":
            limit = float(np.nanpercentile(np.abs(values), 95)) if np.isfinite(values).any() else 1.0
            artist = axis.imshow(values, cmap=cmap, vmin=-limit, vmax=limit)
        else:
            artist = axis.imshow(values, cmap=cmap)
        axis.set_title(title)
        axis.set_axis_off()
        figure.colorbar(artist, ax=axis, fraction=0.046)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=80)
    plt.close(figure)
    return buffer.getvalue()


def output_files(out: Path, image, result) -> dict:
    """Every output file's path and bytes (written only once all are made)."""
    from dentdb.params import json_default

    stem = out.with_suffix("")
    files = {out: result.mesh_camera.export(file_type="stl")}
    arrays = {"coefficients": result.coefficients, "residual": result.residual, "rendering": result.rendering,
              "mask": result.mask}
    if result.mesh_tooth is not None:
        files[stem.with_name(stem.name + ".tooth.stl")] = result.mesh_tooth.export(file_type="stl")
    if result.height_map is not None:
        hm = result.height_map
        arrays.update(heights=hm.heights, heights_mask=hm.mask, pixel_size=np.float64(hm.pixel_size),
                      origin=hm.origin, axis=hm.axis, frame=hm.frame)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    files[stem.with_name(stem.name + ".npz")] = buffer.getvalue()
    summary = {"method": result.method, "coefficients_sd": result.coefficients.tolist(), "albedo": result.albedo,
               "pose": None if result.pose is None else result.pose.to_dict(), "params": result.params}
    files[stem.with_name(stem.name + ".json")] = json.dumps(summary, indent=1, default=json_default).encode()
    files[stem.with_name(stem.name + ".png")] = _panel_png(image, result)
    return files


@ssfs.command("reconstruct", epilog=EXIT_STATUS_HELP)
@click.argument("image_path", metavar="IMAGE", type=click.Path(dir_okay=False))
@click.option("--camera", "camera_path", required=True, type=click.Path(dir_okay=False),
              help="Camera JSON (schemas/camera.json).")
@click.option("--prior", "prior_path", type=click.Path(dir_okay=False),
              help="Height-map prior (dentdb prior build): 2dpca for aaa, pca for dd; for b it only places "
                   "the result in the tooth frame.")
@click.option("--method", type=click.Choice(METHODS), default="aaa", show_default=True,
              help="aaa: 2D-PCA prior, Oren-Nayar-Wolff; dd: PCA prior, Oren-Nayar; b: no prior, Oren-Nayar.")
@click.option("--distance-mm", type=float, default=None,
              help="Working distance: depth of the prior's mean occlusal surface (within 10 %). Default: "
                   "a rough estimate from the tooth's silhouette (needs --prior).")
@click.option("--mask", "mask_path", type=click.Path(dir_okay=False),
              help="Grayscale image, non-zero on the tooth. Default: the bright region.")
@click.option("--out", required=True, type=click.Path(dir_okay=False),
              help="STL of the surface (camera frame, mm); beside it OUT.tooth.stl (tooth frame), OUT.npz "
                   "(height map, coefficients, residual), OUT.json (every parameter), OUT.png (panel).")
@_with_options(REFLECTANCE_OPTIONS)
@click.option("--n-modes", type=int, default=20, show_default=True, help="Leading prior modes solved for.")
@click.option("--sd-limit", type=float, default=3.0, show_default=True, help="Coefficient bound (SD units).")
@click.option("--prior-weight", type=float, default=1.0, show_default=True,
              help="Weight of the Gaussian prior on the coefficients.")
def reconstruct_command(image_path, camera_path, prior_path, method, distance_mm, mask_path, out, sigma,
                        n_outside, n_inside, n_modes, sd_limit, prior_weight):
    """Reconstruct the tooth surface seen in IMAGE (8- or 16-bit grayscale, linear)."""
    from .ssfs import default_reflectance, tooth_mask

    try:
        camera = load_camera(camera_path)
        image = read_grayscale(image_path)
        if image.shape != camera.shape:
            raise ImageFileError(f"{image_path}: {image.shape[1]} x {image.shape[0]} pixels, the camera "
                                 f"{camera_path} is {camera.width} x {camera.height}")
        mask = _mask_file(mask_path, image.shape) if mask_path else tooth_mask(image)
        if not mask.any():
            raise ImageFileError(f"{image_path}: the mask is empty (no tooth pixels)")
        if method != "b" and not prior_path:
            raise ReconstructionInputError(f"method {method}: needs --prior")
        prior = ShapePrior.load(prior_path) if prior_path else None
        reflectance = _reflectance(default_reflectance(method).name, sigma, n_outside, n_inside)
        distance_estimated = distance_mm is None
        if distance_estimated:
            if prior is None:
                raise ReconstructionInputError("method b without --prior: give --distance-mm")
            distance_mm = distance_from_silhouette(mask, camera, prior, reflectance)
        options = {} if method == "b" else {"n_modes": n_modes, "sd_limit": sd_limit, "prior_weight": prior_weight}
        if method != "b" and distance_estimated:
            # the silhouette's estimate errs short: it only starts the depth, which the coarse level moves
            options.update(distance_sd=SILHOUETTE_DISTANCE_SD, hold_distance_levels=0)
        result = reconstruct(image, camera, prior, method, distance_mm, mask=mask, reflectance=reflectance,
                             source=str(image_path), **options)
        files = output_files(Path(out), image, result)
    except INPUT_ERRORS as exc:
        raise BadInput(str(exc)) from None
    from dentdb.atomic import atomic_path

    for path, content in files.items():
        with atomic_path(path) as temporary:
            Path(temporary).write_bytes(content)
    click.echo(f"{method}: {len(result.mesh_camera.vertices)} surface points, residual RMS "
               f"{result.params['residual_rms']:.4g} counts, {result.params['total_seconds']:.1f} s; wrote "
               + ", ".join(str(path) for path in files))
    if result.params.get("surface_ambiguous"):
        worst = max(result.params["alternatives"], key=lambda a: a["surface_disagreement_mm"])
        click.echo(f"warning: the surface may be wrong: a solution turned by {worst['turn_deg']:.0f} degrees "
                   f"explains the image within {100 * worst['energy_gap']:.1f} % of the energy with a "
                   f"surface {worst['surface_disagreement_mm']:.2f} mm away (see "
                   f"{Path(out).with_suffix('.json')}: params.alternatives)", err=True)
    elif result.params.get("pose_ambiguous"):
        click.echo(f"warning: low-confidence pose: a solution turned by more than {DISTINCT_TURN_DEG:g} degrees "
                   f"explains the image within {100 * result.params['pose_margin']:.1f} % of the energy "
                   f"(see {Path(out).with_suffix('.json')}: params.finalists)", err=True)
    if result.params.get("distance_outside_told"):
        click.echo(f"warning: the result places the tooth at {result.params['solved_distance_mm']:.1f} mm, "
                   f"{100 * result.params['distance_departure']:+.0f} % from the "
                   f"{'estimated' if distance_estimated else 'told'} {distance_mm:.1f} mm (more than the "
                   f"{100 * result.params['distance_tolerance']:.0f} % that may be off): the placement or that "
                   "distance is wrong", err=True)
