"""fea: multi-material tetrahedral tooth models (enamel, dentine, PDL, bone) for FEBio 4.0.

Surfaces (``fea.surfaces``) -> conforming tets by gmsh (``fea.tetmesh``, gmsh calls in
``fea.gmshmesh``) with a prism-layer PDL, checked (``fea.quality``) -> materials
(``fea.materials``, presets in ``fea/presets``) and load cases (``fea.loads``) on one
``fea.model.FEModel`` -> ``.feb`` (``fea.febio``), solved by FEBio when it is installed, or
checked by the independent linear-elastic solver (``fea.solve``). Units: mm, N, MPa.

The names below are loaded on first use (PEP 562): ``import fea`` imports no numerical
package, so the CLI starts quickly; gmsh, scikit-fem, pyamg, trimesh and meshio are imported by
the functions that need them.
"""
from __future__ import annotations

import importlib

_WHERE = {
    "FEBioNotInstalled": "solve", "run_febio": "solve", "solve_linear": "solve",
    "FEModel": "model", "InvalidModel": "model", "validate": "model",
    "build_model": "loads", "parse_load": "loads",
    "load_materials": "materials", "preset_names": "materials",
    "quality_report": "quality",
    "read_feb": "febio", "write_feb": "febio", "write_vtu": "febio",
    "phantom_surfaces": "surfaces", "record_surfaces": "surfaces",
    "tooth_model_mesh": "tetmesh",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module 'fea' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
