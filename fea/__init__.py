"""fea: multi-material tetrahedral tooth models (enamel, dentine, PDL, bone) for FEBio 4.0.

Surfaces (``fea.tetmesh``) -> conforming tets by gmsh with a prism-layer PDL, checked
(``fea.quality``) -> materials (``fea.materials``, presets in ``fea/presets``) and load cases
(``fea.loads``) on one ``fea.model.FEModel`` -> ``.feb`` (``fea.febio``), solved by FEBio when it is
installed, or checked by the independent linear-elastic solver (``fea.solve``). Units: mm, N, MPa.
"""
from .febio import read_feb, write_feb, write_vtu
from .loads import build_model, parse_load
from .materials import load_materials, preset_names
from .model import FEModel, InvalidModel, validate
from .quality import quality_report
from .solve import FEBioNotInstalled, run_febio, solve_linear
from .tetmesh import phantom_surfaces, record_surfaces, tooth_model_mesh

__all__ = [
    "FEBioNotInstalled",
    "FEModel",
    "InvalidModel",
    "build_model",
    "load_materials",
    "parse_load",
    "phantom_surfaces",
    "preset_names",
    "quality_report",
    "read_feb",
    "record_surfaces",
    "run_febio",
    "solve_linear",
    "tooth_model_mesh",
    "validate",
    "write_feb",
    "write_vtu",
]
