"""Writing specimens as DICOM CT series with their ground truth, and whole populations.

Layout under ``out_dir``::

    <name>/IM00001.dcm ...        the DICOM series (nothing else in this folder)
    truth/<name>/labels.npz       labels (uint8), instances (uint16), affine (4x4 index -> LPS)
    truth/<name>/truth.json       make_specimen arguments, subject, intensities, teeth (type,
                                  params, pose, landmarks in LPS mm), series UID
    manifest.csv                  (populations) one row per series, the `dentdb ingest` manifest

The series folder name is the manifest's ``folder`` key. :func:`load_specimen` regenerates the
:class:`~dentdb.phantom.specimen.Specimen` (exact distances included) from ``truth.json``.
"""
from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np
from pydicom.uid import generate_uid

from .. import __version__, atomic
from .anatomy import TOOTH_TYPES
from .specimen import ARCH_TYPES, SPECIMEN_KINDS, Specimen, make_specimen, random_acquisition

__all__ = ["write_specimen", "generate_population", "load_truth", "load_specimen", "MANIFEST_COLUMNS"]

MANIFEST_COLUMNS = ("series_uid", "folder", "subject", "age", "gender", "race", "repair", "jaw",
                    "specimen_kind", "tooth_types")
_BODY_PART = {"teeth_on_wax": "TOOTH", "bone_block": "JAW", "jaw": "JAW", "mold": "JAW"}


def _json_ready(value):
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def specimen_name(specimen: Specimen) -> str:
    """Default folder name: subject, kind, repair status, specimen seed."""
    s = specimen.subject
    return f"{s['subject']}_{s['specimen_kind']}_{s['repair']}_seed{specimen.params['arguments']['seed']}"


def _uids(specimen: Specimen) -> tuple[str, str]:
    """Series and study UIDs derived from the specimen's identity, so re-writing is idempotent."""
    args = json.dumps(_json_ready(specimen.params["arguments"]), sort_keys=True)
    s = specimen.subject
    study = generate_uid(entropy_srcs=["dentdb phantom study", s["subject"], s["repair"], s["jaw"]])
    series = generate_uid(entropy_srcs=["dentdb phantom series", args])
    return series, study


def write_specimen(specimen: Specimen, out_dir, enhanced: bool = False, transfer_syntax: str = "explicit_le",
                   file_naming: str = "numbered", name: str | None = None) -> dict:
    """Write a specimen as a DICOM CT series plus truth files outside the series folder.

    Parameters
    ----------
    specimen : Specimen
    out_dir : path
        Root folder; the series goes to ``out_dir/<name>/``, truth to ``out_dir/truth/<name>/``.
    enhanced : bool
        One Enhanced CT multi-frame file instead of single-frame CT Image Storage files.
    transfer_syntax : {"explicit_le", "rle", "jpeg2000"}
    file_naming : {"numbered", "uid", "noext"}
    name : str, optional
        Folder name; default ``<subject>_<kind>_<repair>_seed<seed>``.

    Returns
    -------
    dict
        ``series_dir``, ``truth_dir``, ``files`` (list of Path), ``series_uid``, ``study_uid``,
        ``folder`` (series folder relative to ``out_dir``) and the manifest ``row``.
    """
    from ..dicom_write import write_ct_series

    out_dir = Path(out_dir)
    name = name or specimen_name(specimen)
    series_dir, truth_dir = out_dir / name, out_dir / "truth" / name
    s = specimen.subject
    series_uid, study_uid = _uids(specimen)
    patient = {
        "PatientName": s["PatientName"], "PatientID": s["PatientID"], "PatientBirthDate": s["PatientBirthDate"],
        "PatientAge": f"{int(s['age']):03d}Y", "PatientSex": s["gender"], "EthnicGroup": s["race"],
        "InstitutionName": s["InstitutionName"], "BodyPartExamined": _BODY_PART[s["specimen_kind"]],
    }
    study = {"StudyDescription": f"dentdb phantom {s['specimen_kind']}", "Manufacturer": "dentdb phantom",
             "ManufacturerModelName": "synthetic CBCT"}
    arguments = specimen.params.get("arguments", {})
    if arguments.get("gain", 1.0) != 1.0 or arguments.get("offset", 0.0) != 0.0:
        study["RescaleType"] = "US"  # a scanner's own gray scale: unspecified, not Hounsfield units
    description = f"{s['specimen_kind']} {s['jaw']} {s['repair']}-repair ({', '.join(s['tooth_types'])})"
    files = write_ct_series(specimen.volume, series_dir, patient=patient, study=study,
                            series_description=description[:64], enhanced=enhanced,
                            transfer_syntax=transfer_syntax, file_naming=file_naming,
                            series_uid=series_uid, study_uid=study_uid)
    truth_dir.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(truth_dir / "labels.npz", labels=specimen.labels, instances=specimen.instances,
                        affine=specimen.volume.affine)
    row = manifest_row(specimen, series_uid, name)
    truth = {
        "dentdb_version": __version__,
        "series_uid": series_uid,
        "study_uid": study_uid,
        "folder": name,
        "params": specimen.params,
        "subject": s,
        "intensities": specimen.intensities,
        "volume": {"shape": list(specimen.volume.shape), "spacing": list(specimen.volume.spacing),
                   "origin": list(specimen.volume.origin), "direction": specimen.volume.direction.tolist()},
        "teeth": [{"index": t.index, "tooth_type": t.tooth_type, "params": t.params, "pose": t.pose,
                   "landmarks": t.landmarks} for t in specimen.teeth],
        "manifest_row": row,
    }
    (truth_dir / "truth.json").write_text(json.dumps(_json_ready(truth), indent=1))
    return {"series_dir": series_dir, "truth_dir": truth_dir, "files": files, "series_uid": series_uid,
            "study_uid": study_uid, "folder": name, "row": row}


def manifest_row(specimen: Specimen, series_uid: str, folder: str) -> dict:
    """The manifest row (see ``schemas/manifest.json``) describing one written specimen."""
    s = specimen.subject
    return {"series_uid": series_uid, "folder": folder, "subject": s["subject"], "age": s["age"],
            "gender": s["gender"], "race": s["race"], "repair": s["repair"], "jaw": s["jaw"],
            "specimen_kind": s["specimen_kind"], "tooth_types": ";".join(s["tooth_types"])}


def load_truth(truth_dir) -> dict:
    """Read ``truth.json`` and ``labels.npz`` of a written specimen (arrays under ``labels``,
    ``instances``, ``affine``)."""
    truth_dir = Path(truth_dir)
    path = truth_dir / "truth.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no truth.json (not a dentdb phantom truth folder)")
    truth = json.loads(path.read_text())
    with np.load(truth_dir / "labels.npz") as z:
        truth.update({k: z[k] for k in z.files})
    return truth


def load_specimen(truth_dir) -> Specimen:
    """Regenerate the specimen of a truth folder (bit-identical volume, exact distances)."""
    args = load_truth(truth_dir)["params"]["arguments"]
    return make_specimen(**args)


def _population_teeth(kind: str, jaw: str, rng: np.random.Generator) -> tuple:
    prefix = "maxillary" if jaw == "upper" else "mandibular"
    posterior = (f"{prefix}_premolar", f"{prefix}_molar")
    if kind == "teeth_on_wax":
        pool = [t for t in TOOTH_TYPES if t.startswith(prefix)] + ["third_molar", "deciduous_molar"]
        return tuple(rng.choice(pool, size=int(rng.integers(1, 4))))
    if kind == "bone_block":
        return tuple(rng.choice(posterior, size=int(rng.integers(2, 4))))
    return ARCH_TYPES[jaw]


def generate_population(out_dir, n: int, seed: int = 0, kinds=SPECIMEN_KINDS, spacing=None,
                        enhanced: bool = False, transfer_syntax: str = "explicit_le", pairs: bool = True,
                        progress: bool = True, tooth_types=None, random_scanner=None,
                        **specimen_kwargs) -> Path:
    """Write a population of specimens and its ``manifest.csv``.

    Parameters
    ----------
    out_dir : path
    n : int
        Number of subjects. Subject ``s`` gets kind ``kinds[s % len(kinds)]``, a random jaw, tooth
        types fitting the kind, and ``subject_seed = seed * 100003 + s``.
    seed : int
        Population seed.
    kinds : sequence of str
        Specimen kinds to cycle through.
    spacing : tuple, optional
        Voxel size; default 0.2 mm for teeth on wax and bone blocks, 0.4 mm for jaws and casts
        (full arches).
    enhanced, transfer_syntax
        As for :func:`write_specimen`.
    pairs : bool
        Jaws and casts are written as a pre- and a post-repair series of the same subject.
    progress : bool
        Show a tqdm progress bar.
    tooth_types : sequence of str, optional
        The same teeth for every specimen instead of kind-dependent random ones.
    random_scanner : (min_mm, max_mm), optional
        Each series drawn with its own scanner and specimen options
        (:func:`~dentdb.phantom.specimen.random_acquisition`: gain and offset far from HU, 12/16-bit
        storage, noise 20-150, cupping, metal of several kinds, a field of view that cuts the
        specimen, anisotropic voxels within this range in mm); they override ``spacing`` and
        ``specimen_kwargs``, the population's tooth types are kept.
    **specimen_kwargs
        Passed to :func:`~dentdb.phantom.specimen.make_specimen` (metal, ring, ...). Without
        ``noise_sigma`` each series draws its noise level from U(40, 80).

    Returns
    -------
    Path
        The manifest file.
    """
    from tqdm import tqdm

    if n < 1:
        raise ValueError(f"n must be at least 1, got {n}")
    for kind in kinds:
        if kind not in SPECIMEN_KINDS:
            raise ValueError(f"kind {kind!r} is not one of {', '.join(SPECIMEN_KINDS)}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7003]))
    jobs = []
    for s in range(n):
        kind = kinds[s % len(kinds)]
        jaw = str(rng.choice(["lower", "upper"]))
        teeth = _population_teeth(kind, jaw, rng)
        if tooth_types is not None:
            teeth = tuple(tooth_types)
            jaw = "upper" if any(t.startswith("maxillary") for t in teeth) else "lower"
        subject_seed = seed * 100003 + s
        repairs = ("pre", "post") if pairs and kind in ("jaw", "mold") else (str(rng.choice(["pre", "post"])),)
        for r, repair in enumerate(repairs):
            step = spacing or ((0.4,) * 3 if kind in ("jaw", "mold") else (0.2,) * 3)
            job = dict(kind=kind, tooth_types=tuple(str(t) for t in teeth), jaw=jaw, repair=repair,
                       subject_seed=subject_seed, seed=subject_seed * 2 + r, spacing=step)
            if "noise_sigma" not in specimen_kwargs:
                # scanners and protocols differ: each series gets its own noise level
                job["noise_sigma"] = float(rng.uniform(40.0, 80.0))
            if random_scanner is not None:
                drawn = random_acquisition(np.random.default_rng([seed, 7004, s, r]), kind, tuple(random_scanner))
                job.update({k: v for k, v in drawn.items() if k not in ("tooth_types", "contact")})
            jobs.append(job)
    rows = []
    for job in tqdm(jobs, desc="phantom specimens", unit="series", disable=not progress):
        kwargs = {**specimen_kwargs, **job}
        if job["kind"] == "mold":
            kwargs["metal"] = False  # a stone cast carries no metal
        specimen = make_specimen(**kwargs)
        written = write_specimen(specimen, out_dir, enhanced=enhanced, transfer_syntax=transfer_syntax)
        rows.append(written["row"])
    manifest = out_dir / "manifest.csv"
    rows = _merged_manifest_rows(manifest, rows)
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=MANIFEST_COLUMNS)
    writer.writeheader()
    writer.writerows(rows)
    atomic.write_text(manifest, text.getvalue())
    return manifest


def _merged_manifest_rows(manifest: Path, rows: list[dict]) -> list[dict]:
    """A folder's manifest grows with each population written into it: the earlier rows are
    kept, a row for a folder written again is replaced. A manifest this writer did not make (other
    columns) is refused rather than rewritten."""
    if not manifest.exists():
        return rows
    with open(manifest, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        if reader.fieldnames != list(MANIFEST_COLUMNS):
            raise ValueError(f"{manifest}: exists with other columns than a phantom manifest "
                             f"({', '.join(reader.fieldnames or [])}); write the specimens into "
                             "another folder")
        earlier = list(reader)
    new_folders = {row["folder"] for row in rows}
    return [row for row in earlier if row["folder"] not in new_folders] + rows
