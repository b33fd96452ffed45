"""Material presets (data in `fea/presets/*.json`) and user overrides.

Presets (units MPa):

- ``dissertation-2014``: Table 9 of the source dissertation (enamel 80 GPa / 0.33, dentine
  18.6 GPa / 0.31, PDL 0.0689 GPa / 0.45, bone 1.37 GPa / 0.30).
- ``literature``: values widely used in dental FE: enamel 84.1 GPa, dentine 18.6 GPa (Craig and
  Peyton), cortical bone 13.7 GPa and trabecular bone 1.37 GPa (tabulated by Geng, Tan and Liu,
  J Prosthet Dent 2001;85:585-598), PDL 0.67 MPa (Tanne, Sakuda and Burstone, Am J Orthod
  Dentofacial Orthop 1987;92:499-505).

Published PDL moduli differ by orders of magnitude (Fill, Carey, Toogood and Major, J Biomech
2012;45:9-16, review values from about 0.01 MPa to 1.75 GPa): the two presets differ by a factor
of 100 in the PDL, and tooth displacement scales roughly inversely with it. Every material
carries a `source` string that is written into the model's parameters.

A user file (JSON or TOML) overrides any value: either ``{"pdl": {"E": 0.5}}`` or the preset
layout ``{"base": "literature", "materials": {"pdl": {"E": 0.5, "v": 0.45}}}``.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import tomllib

from .model import MATERIAL_TYPES, Material

PRESET_DIR = Path(__file__).parent / "presets"
REGIONS = ("enamel", "dentine", "pulp", "pdl", "bone", "cortical_bone", "trabecular_bone")


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.json"))


def _read_table(path: Path) -> dict:
    try:
        if path.suffix.lower() == ".toml":
            return tomllib.loads(path.read_text())
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"materials file {path}: cannot read ({exc})") from None


def _materials_from(table: dict, where: str, base: dict[str, Material] | None = None) -> dict[str, Material]:
    out = dict(base or {})
    entries = table.get("materials", {k: v for k, v in table.items() if k != "base"})
    for region, values in entries.items():
        if region not in REGIONS:
            raise ValueError(f"{where}: unknown region {region!r} (known: {', '.join(REGIONS)})")
        if not isinstance(values, dict) or set(values) - {"E", "v", "type", "source", "density"}:
            raise ValueError(f"{where}: region {region!r} needs a table of E, v, type, source, density")
        old = out.get(region)
        if old is None and not {"E", "v"} <= set(values):
            raise ValueError(f"{where}: new region {region!r} needs both E and v")
        mat = old or Material(region, 1.0, 0.0)
        mat = replace(mat, **{k: (float(v) if k in ("E", "v", "density") else v) for k, v in values.items()})
        if "source" not in values and old is not None:
            mat = replace(mat, source=f"{old.source}; overridden by {where}")
        if not mat.E > 0 or not -1.0 < mat.v < 0.5:
            raise ValueError(f"{where}: region {region!r} has E={mat.E} MPa, v={mat.v}; need E > 0 and -1 < v < 0.5")
        if mat.type not in MATERIAL_TYPES:
            raise ValueError(f"{where}: region {region!r} type {mat.type!r} not one of {MATERIAL_TYPES}")
        out[region] = mat
    return out


def load_materials(
    preset: str | Path = "dissertation-2014", overrides: str | Path | dict | None = None
) -> dict[str, Material]:
    """Materials per region (name -> `Material`, E in MPa).

    `preset` is a preset name (see `preset_names()`) or a JSON/TOML file in the preset layout
    (which may name a ``base`` preset); `overrides` is a file or a dict changing any value.
    """
    if str(preset) in preset_names():
        path = PRESET_DIR / f"{preset}.json"
    else:
        path = Path(preset)
        if not path.is_file():
            raise ValueError(f"materials: {preset!r} is neither a preset ({', '.join(preset_names())}) nor a file")
    table = _read_table(path)
    base = load_materials(table["base"]) if "base" in table else None
    mats = _materials_from(table, str(path), base)
    if overrides is not None:
        if isinstance(overrides, dict):
            mats = _materials_from(overrides, "overrides", mats)
        else:
            mats = _materials_from(_read_table(Path(overrides)), str(overrides), mats)
    return mats
