"""``dentdb phantom ...``: generate synthetic CBCT populations and preview specimens."""
from __future__ import annotations

from pathlib import Path

import click

from .anatomy import TOOTH_TYPES
from .specimen import METAL_KINDS, SPECIMEN_KINDS

__all__ = ["phantom"]


def _spacing(value: str | None):
    if value is None:
        return None
    parts = [float(v) for v in value.split(",")]
    if len(parts) == 1:
        parts *= 3
    if len(parts) != 3 or min(parts) <= 0:
        raise click.BadParameter(f"expected one or three positive mm values, got {value!r}")
    return tuple(parts)


def _metal(value: str):
    return False if value == "none" else value


METAL_CHOICES = click.Choice(["none", *METAL_KINDS])


def _spacing_range(value: str | None):
    if value is None:
        return None
    try:
        low, high = (float(v) for v in value.split(","))
    except ValueError:
        raise click.BadParameter(f"expected MIN,MAX in mm, got {value!r}") from None
    if not 0 < low <= high:
        raise click.BadParameter(f"expected 0 < MIN <= MAX, got {value!r}")
    return low, high


@click.group("phantom")
def phantom():
    """Synthetic CBCT specimens with exact ground truth."""


@phantom.command("generate")
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option("--n", "n", default=4, show_default=True, type=click.IntRange(min=1), help="Number of subjects.")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--kind", "kinds", multiple=True, type=click.Choice(SPECIMEN_KINDS),
              help="Specimen kinds to cycle through (repeatable; default all).")
@click.option("--tooth", "teeth", multiple=True, type=click.Choice(TOOTH_TYPES),
              help="The same teeth in every specimen (repeatable; default kind-dependent random).")
@click.option("--spacing", default=None, help="Voxel size mm, 'd' or 'di,dj,dk' (default 0.2; 0.4 for arches).")
@click.option("--noise-sigma", default=None, type=float, help="Noise SD (default: drawn from 40-80 per series).")
@click.option("--ring", is_flag=True, help="Add ring artifacts.")
@click.option("--metal", default="none", type=METAL_CHOICES, show_default=True)
@click.option("--random-scanner", "random_scanner", default=None, metavar="MIN,MAX",
              help="Each series with its own drawn scanner and specimen (gain/offset far from HU, "
                   "12/16-bit storage, noise 20-150, cupping, metal of several kinds, a cut field of "
                   "view, anisotropic voxels of MIN-MAX mm); overrides --spacing, --noise-sigma, --metal.")
@click.option("--enhanced", is_flag=True, help="Enhanced CT multi-frame files.")
@click.option("--transfer-syntax", default="explicit_le", show_default=True,
              type=click.Choice(["explicit_le", "rle", "jpeg2000"]))
@click.option("--no-pairs", is_flag=True, help="One series per jaw/cast subject instead of a pre/post pair.")
def generate(out, n, seed, kinds, teeth, spacing, noise_sigma, ring, metal, random_scanner, enhanced, transfer_syntax,
             no_pairs):
    """Write a population of DICOM series, truth files and OUT/manifest.csv (a manifest already in
    OUT keeps its rows: populations written into one folder share it)."""
    from dentdb.cli import BadInput

    from .io import generate_population

    extra = {} if noise_sigma is None else {"noise_sigma": noise_sigma}
    try:
        manifest = generate_population(out, n, seed=seed, kinds=kinds or SPECIMEN_KINDS,
                                       spacing=_spacing(spacing), enhanced=enhanced,
                                       transfer_syntax=transfer_syntax, pairs=not no_pairs,
                                       tooth_types=teeth or None, metal=_metal(metal), ring=ring,
                                       random_scanner=_spacing_range(random_scanner), **extra)
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    click.echo(f"wrote {manifest}")


@phantom.command("preview")
@click.argument("specimen_dir", required=False, type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--out", "out_png", default="preview.png", show_default=True, type=click.Path(path_type=Path))
@click.option("--kind", default="teeth_on_wax", show_default=True, type=click.Choice(SPECIMEN_KINDS))
@click.option("--tooth", "teeth", multiple=True, type=click.Choice(TOOTH_TYPES), help="Repeatable.")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--spacing", default="0.2", show_default=True)
@click.option("--metal", default="none", type=METAL_CHOICES, show_default=True)
@click.option("--ring", is_flag=True, help="Add ring artifacts.")
def preview(specimen_dir, out_png, kind, teeth, seed, spacing, metal, ring):
    """PNG of an axial and a sagittal slice with the truth labels outlined.

    SPECIMEN_DIR is a written series folder (its truth is found in ../truth/<name>) or a truth
    folder; the specimen is regenerated bit-identically from its truth.json. Without it, a specimen
    is generated from the options.
    """
    from .io import load_specimen
    from .preview import render_preview
    from .specimen import make_specimen

    if specimen_dir is not None:
        truth_dir = specimen_dir
        if not (truth_dir / "truth.json").is_file():
            truth_dir = specimen_dir.parent / "truth" / specimen_dir.name
        if not (truth_dir / "truth.json").is_file():
            raise click.UsageError(f"{specimen_dir}: neither a truth folder nor a series folder with "
                                   f"{truth_dir}/truth.json")
        specimen = load_specimen(truth_dir)
        title = specimen_dir.name
    else:
        specimen = make_specimen(kind, teeth or None, seed=seed, spacing=_spacing(spacing),
                                 metal=_metal(metal), ring=ring)
        title = f"{kind} seed {seed}"
    # through the first tooth, 4 mm below its CEJ: root, PDL and bone in the axial slice
    first = specimen.teeth[0]
    point = first.pose[:3, :3] @ [0.0, 0.0, -4.0] + first.pose[:3, 3]
    path = render_preview(specimen.volume, specimen.labels, out_png, point_lps=point, title=title)
    click.echo(f"wrote {path}")
