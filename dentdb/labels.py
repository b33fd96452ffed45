"""Label codes shared by the phantom's ground truth, the segmentation and the meshes.

One code per tissue class. Segmentation may merge classes it cannot tell apart at CBCT resolution
(e.g. cortical and trabecular bone into ``BONE_CLASSES``); comparisons with ground truth use the
groupings below so that "bone" means the same thing on both sides.
"""
from __future__ import annotations

BACKGROUND = 0  # air
BASE = 1  # wax or other low-density mounting material
SOFT_TISSUE = 2  # soft tissue, periodontal ligament (PDL), gingiva
TRABECULAR_BONE = 3
CORTICAL_BONE = 4
PULP = 5
DENTINE = 6
ENAMEL = 7
METAL = 8  # restorations, brackets
STONE = 9  # dental stone (gypsum) of a cast / mold

NAMES = {
    BACKGROUND: "background",
    BASE: "base",
    SOFT_TISSUE: "soft_tissue",
    TRABECULAR_BONE: "trabecular_bone",
    CORTICAL_BONE: "cortical_bone",
    PULP: "pulp",
    DENTINE: "dentine",
    ENAMEL: "enamel",
    METAL: "metal",
    STONE: "stone",
}
CODES = {name: code for code, name in NAMES.items()}

BONE_CLASSES = (TRABECULAR_BONE, CORTICAL_BONE)
TOOTH_CLASSES = (PULP, DENTINE, ENAMEL)
