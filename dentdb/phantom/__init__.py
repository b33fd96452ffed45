"""Synthetic CBCT specimens with exact ground truth.

* :mod:`.anatomy`: parametric implicit teeth (named shape parameters with known means/SDs),
  meshes, exact distances, landmarks; the population API for shape work without imaging.
* :mod:`.specimen`: :func:`make_specimen` lays teeth out as a specimen (on wax, in a bone block, in
  a jaw, as a stone cast) and images it like a CBCT scanner.
* :mod:`.io`: DICOM series + truth files, populations with an ingest manifest.
* :mod:`.preview`: PNG slices with the truth outlined; :mod:`.cli`: the ``phantom`` commands.
"""

from .anatomy import (
    PARAM_NAMES,
    PARAM_TABLE,
    STRUCTURES,
    TOOTH_TYPES,
    sample_tooth_params,
    tooth_landmarks,
    tooth_mesh,
    tooth_signed_distance,
)
from .io import MANIFEST_COLUMNS, generate_population, load_specimen, load_truth, write_specimen
from .preview import render_preview
from .specimen import (
    ARCH_TYPES,
    GRAY_DTYPES,
    METAL_KINDS,
    SPECIMEN_KINDS,
    Specimen,
    ToothTruth,
    make_specimen,
    random_acquisition,
)

__all__ = [
    "PARAM_NAMES",
    "PARAM_TABLE",
    "STRUCTURES",
    "TOOTH_TYPES",
    "sample_tooth_params",
    "tooth_landmarks",
    "tooth_mesh",
    "tooth_signed_distance",
    "make_specimen",
    "Specimen",
    "ToothTruth",
    "SPECIMEN_KINDS",
    "ARCH_TYPES",
    "METAL_KINDS",
    "GRAY_DTYPES",
    "random_acquisition",
    "write_specimen",
    "generate_population",
    "load_truth",
    "load_specimen",
    "MANIFEST_COLUMNS",
    "render_preview",
]
