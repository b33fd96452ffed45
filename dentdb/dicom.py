"""Find DICOM CT series in folders and read each into a :class:`~dentdb.volume.Volume`.

Series assembly follows what careful readers (dcm2niix, ITK's GDCM series helper) do:

* files are recognised by content (a Part 10 preamble ``DICM`` or a parseable raw dataset), never
  by file name, and only their headers are read while discovering;
* files are grouped by SeriesInstanceUID and geometry; localizer/scout images (ImageType
  ``LOCALIZER``, or one or two images in an orientation of their own) are dropped;
* slices are sorted by their position projected on the slice normal (row x column direction),
  never by InstanceNumber, and the slice spacing comes from the positions, never SliceThickness;
* gaps, duplicates, non-uniform spacing, sheared stacks and inconsistent orientation or pixel size
  reject the series with a one-line reason (:class:`SeriesRejected`) naming it;
* the voxel count is checked from the headers before any pixel data is read.

Classic single-frame files, Enhanced CT multi-frame files (per-frame functional groups) and classic
multi-frame files (one position plus a frame spacing) are read; compressed pixel data is decoded
by pydicom's plugins (see :func:`supported_transfer_syntaxes`).
"""
from __future__ import annotations

import contextlib
import logging
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, NamedTuple

import numpy as np
import pydicom
from pydicom.dataset import Dataset
from pydicom.multival import MultiValue
from pydicom.pixels import get_decoder, iter_pixels
from pydicom.uid import (
    UID,
    AllTransferSyntaxes,
    ExplicitVRBigEndian,
    ExplicitVRLittleEndian,
    ImplicitVRLittleEndian,
)
from pydicom.uid import MediaStorageDirectoryStorage as MEDIA_STORAGE_DIRECTORY

from .deid import scrub_header
from .volume import Volume

__all__ = [
    "FrameGeometry",
    "FileInfo",
    "SeriesRef",
    "SeriesRejected",
    "SeriesRead",
    "discover_series",
    "read_series",
    "supported_transfer_syntaxes",
    "DEFAULT_MAX_VOXELS",
]

log = logging.getLogger(__name__)

#: Largest series read by default: a guard against mistakes (a stitched scan, a wrong folder), not
#: the memory model; 1024^3 voxels is above any dental CBCT field of view at its finest voxel.
DEFAULT_MAX_VOXELS = 1024 ** 3

#: Cosines closer than this are the same orientation (scanners write 6 to 16 digits).
ORIENTATION_ATOL = 1e-4
#: Orientation differences below this angle inside one series are a defect, not a second stack.
INCONSISTENT_ORIENTATION_DEG = 5.0
#: Pixel spacings within this relative difference are the same.
PIXEL_SPACING_RTOL = 1e-4
#: A same-series cluster of at most this many images in an orientation of its own is a localizer.
MAX_LOCALIZER_IMAGES = 2
#: Default allowed relative deviation of a slice step from the median step.
DEFAULT_SPACING_TOLERANCE = 0.01
#: Allowed in-plane drift of slice positions, as a fraction of the smaller pixel spacing.
IN_PLANE_DRIFT_FRACTION = 0.05

# Tags read while discovering: enough to group, sort and size a series without pixel data.
_DISCOVERY_TAGS = [
    "SOPClassUID", "Modality", "SeriesInstanceUID", "StudyInstanceUID", "SeriesDescription",
    "SeriesNumber",
    "ImageType", "Rows", "Columns", "NumberOfFrames", "SamplesPerPixel", "ImagePositionPatient",
    "ImageOrientationPatient", "PixelSpacing", "SliceThickness", "SpacingBetweenSlices",
    "GridFrameOffsetVector", "RescaleSlope", "RescaleIntercept",
    "SharedFunctionalGroupsSequence", "PerFrameFunctionalGroupsSequence",
]

# Facts about the acquisition (SeriesRead.header); scrubbed of UIDs and free text for Volume.header.
_HEADER_KEYWORDS = [
    "Modality", "SOPClassUID", "Manufacturer", "ManufacturerModelName", "SoftwareVersions",
    "KVP", "XRayTubeCurrent", "ExposureTime", "Exposure", "ConvolutionKernel", "FilterType",
    "SeriesDescription", "BodyPartExamined", "ImageType", "SliceThickness", "BitsStored",
    "PixelRepresentation", "PhotometricInterpretation", "RescaleType", "SeriesInstanceUID",
    "StudyInstanceUID", "FrameOfReferenceUID", "PatientPosition",
]

# Identifying or demographic tags outside the Patient module (group 0x0010, copied whole), handed
# to the metadata stage as SeriesRead.subject_tags to be pseudonymised or dropped there.
_SUBJECT_KEYWORDS = [
    "InstitutionName", "InstitutionAddress", "InstitutionalDepartmentName", "StationName",
    "ReferringPhysicianName", "PerformingPhysicianName", "OperatorsName",
    "PhysiciansOfRecord", "NameOfPhysiciansReadingStudy", "RequestingPhysician",
    "DeviceSerialNumber", "AccessionNumber", "StudyID", "StudyDescription",
    "StudyDate", "StudyTime", "SeriesDate", "SeriesTime", "AcquisitionDate", "AcquisitionTime",
    "ContentDate", "ContentTime", "AcquisitionDateTime", "SOPInstanceUID",
]

_PATIENT_GROUP = 0x0010


class FrameGeometry(NamedTuple):
    """Where one 2-D frame lies and how its stored values map to gray values."""

    position: tuple[float, float, float]
    orientation: tuple[float, ...]  # row direction (3) then column direction (3)
    pixel_spacing: tuple[float, float]  # DICOM order: between rows, between columns
    slope: float
    intercept: float


@dataclass(frozen=True)
class FileInfo:
    """Header facts of one image file, gathered while discovering.

    Attributes
    ----------
    path : Path
    transfer_syntax : str
        Transfer syntax UID.
    rows, columns : int
    n_frames : int
        NumberOfFrames as declared (1 for single-frame files); used for the size check.
    frames : tuple of FrameGeometry
        One entry per frame whose position is known.
    localizer : bool
        ImageType contains LOCALIZER.
    spacing_source : str
        ``"positions"`` or, for classic multi-frame files, the header element the frame
        offsets came from.
    """

    path: Path
    transfer_syntax: str
    rows: int
    columns: int
    n_frames: int
    frames: tuple[FrameGeometry, ...]
    localizer: bool = False
    spacing_source: str = "positions"


@dataclass
class SeriesRef:
    """One series found by :func:`discover_series`, ready for :func:`read_series`.

    Attributes
    ----------
    series_uid : str or None
        SeriesInstanceUID; ``None`` for a file whose series could not be determined.
    unidentified_file : Path or None
        For a ``series_uid=None`` entry: the DICOM file whose series could not be determined.
    part : int
        0 for a whole series; 1, 2, ... when one SeriesInstanceUID holds stacks in several
        orientations, each returned as its own part (use :attr:`key` as the identity).
    study_uid, description, modality : str
    number : str
        SeriesNumber ('' when absent): with the description, tells the series of one folder apart.
    folder : Path
        Deepest folder holding all the files.
    files : list of FileInfo
        Image files of the series (localizers excluded), in path order.
    problems : list of str
        Defects found while discovering (unreadable files, inconsistent geometry, ...); a series
        with problems is rejected by :func:`read_series`.
    dropped : list of str
        Localizer images left out, as ``"path: why"``.
    """

    series_uid: str | None
    study_uid: str = ""
    description: str = ""
    modality: str = ""
    number: str = ""
    folder: Path = Path(".")
    files: list[FileInfo] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    dropped: list[str] = field(default_factory=list)
    part: int = 0
    unidentified_file: Path | None = None

    def __repr__(self) -> str:
        return (f"SeriesRef({self.label!r}, {len(self.files)} files, {len(self.problems)} problems, "
                f"{len(self.dropped)} dropped)")

    @property
    def key(self) -> str:
        """Stable identity: the SeriesInstanceUID, plus ``#part`` for a multi-orientation part."""
        base = self.series_uid or f"file:{self.unidentified_file or self.folder}"
        return f"{base}#{self.part}" if self.part else base

    @property
    def paths(self) -> list[Path]:
        return [f.path for f in self.files]

    @property
    def n_frames(self) -> int:
        return sum(f.n_frames for f in self.files)

    @property
    def declared_voxels(self) -> int:
        """Voxels the headers declare (rows x columns x frames over the files)."""
        return sum(f.rows * f.columns * f.n_frames for f in self.files)

    @property
    def label(self) -> str:
        """Short human name for messages: description, shortened UID and folder."""
        if self.series_uid is None:
            return f"unidentified DICOM file {self.unidentified_file or self.folder}"
        uid = self.series_uid if len(self.series_uid) <= 16 else "..." + self.series_uid[-12:]
        part = f" part {self.part}" if self.part else ""
        description = f"'{self.description}' " if self.description else ""
        return f"series {description}({uid}){part} in {self.folder}"


class SeriesRejected(Exception):
    """A series that cannot become a volume; ``str(exc)`` is one line naming series and problem.

    Parameters
    ----------
    series : SeriesRef or str
        The series (or a label for it).
    reason : str
        What is wrong, one short line.
    detail : list of str, optional
        Every problem found (one per defective file), for logs and ``--json``.
    """

    def __init__(self, series: SeriesRef | str, reason: str, detail: list[str] | None = None):
        self.series = series
        self.reason = reason
        self.detail = list(detail or [])
        label = series.label if isinstance(series, SeriesRef) else str(series)
        super().__init__(f"{label}: {reason}")

    def __reduce__(self):  # picklable across worker processes despite the three-argument init
        return type(self), (self.series, self.reason, self.detail)


#: A one-line reason stays below this many characters; the full list goes to the log.
MAX_REASON_CHARS = 160
_FILE_PREFIX = re.compile(r"^(?P<file>\S+) (?P<problem>(?:has|declares|lacks|is|cannot|truncated|"
                          r"unreadable|[A-Z][A-Za-z]+ ).*)$")


def summarise_problems(problems: list[str]) -> str:
    """The problems of one series as one short line: identical defects of many files counted
    once ("50 files: has no pixel data (no Rows/Columns)"), the first kinds listed, the rest
    counted."""
    if not problems:
        return ""
    kinds: dict[str, list[str]] = {}
    for problem in problems:
        match = _FILE_PREFIX.match(problem)
        kind, where = (match["problem"], match["file"]) if match else (problem, "")
        kinds.setdefault(kind, []).append(where)
    parts = []
    for kind, files in kinds.items():
        named = [f for f in files if f]
        parts.append(f"{len(files)} files: {kind}" if len(files) > 1 else
                     f"{named[0]} {kind}" if named else kind)
    line = parts[0]
    for n, part in enumerate(parts[1:], start=1):
        if len(line) + len(part) + 2 > MAX_REASON_CHARS - 32:  # room for the count below
            line += f" (+{len(parts) - n} more kinds of problem)"
            break
        line += "; " + part
    if len(line) > MAX_REASON_CHARS:
        line = line[:MAX_REASON_CHARS - 3] + "..."
    return line


def supported_transfer_syntaxes() -> dict[str, tuple[str, ...]]:
    """Transfer syntaxes whose pixel data this installation can decode.

    Returns
    -------
    dict
        Transfer syntax name -> decoding plugins available (empty tuple: pydicom's native decoder).
    """
    available = {}
    for uid in AllTransferSyntaxes:
        try:
            decoder = get_decoder(uid)
        except NotImplementedError:
            continue
        if decoder.is_available:
            available[uid.name] = tuple(decoder.available_plugins)
    return available


# --------------------------------------------------------------------------------------------
# Discovery
# --------------------------------------------------------------------------------------------

def _iter_files(paths: str | os.PathLike | Iterable[str | os.PathLike]) -> list[Path]:
    """Every file under ``paths``, once each, as absolute paths through the folders walked.

    Symbolic links to folders are followed (a study folder that links its series from elsewhere),
    each real folder is walked once (a link back up the tree is no endless loop), and a file
    reached twice (two links, or overlapping arguments) is listed once, under the first path
    that reached it: so its series keeps the folder name it has under the ingest root.
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    found: dict[str, Path] = {}  # real path -> path as walked (ordered)
    walked: set[str] = set()
    for p in paths:
        p = Path(os.path.abspath(p))
        if p.is_dir():
            for root, dirs, names in os.walk(p, followlinks=True):
                real = os.path.realpath(root)
                if real in walked:
                    dirs[:] = []
                    continue
                walked.add(real)
                dirs.sort()
                for name in sorted(names):
                    path = Path(root) / name
                    if path.is_file():
                        found.setdefault(os.path.realpath(path), path)
        elif p.is_file():
            found.setdefault(os.path.realpath(p), p)
        else:
            raise FileNotFoundError(f"{p}: no such file or folder")
    return list(found.values())


def _looks_like_dicom(path: Path) -> bool:
    """Part 10 preamble, or a raw dataset starting with a group 0x0002/0x0008 element."""
    with open(path, "rb") as fh:
        head = fh.read(132)
    if len(head) >= 132 and head[128:132] == b"DICM":
        return True
    if len(head) < 8:
        return False
    group = int.from_bytes(head[0:2], "little")
    element = int.from_bytes(head[2:4], "little")
    return group in (0x0002, 0x0008) and element < 0x0100


def _floats(value, n: int, what: str) -> tuple[float, ...]:
    if value is None:
        raise ValueError(f"lacks {what}")
    try:
        values = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"has a malformed {what} {value!r}") from None
    if len(values) != n or not all(np.isfinite(values)):
        raise ValueError(f"has a malformed {what} {value!r}")
    return values


def _first_item(ds: Dataset | None, keyword: str) -> Dataset | None:
    seq = getattr(ds, keyword, None) if ds is not None else None
    return seq[0] if seq else None


def _rescale(source: Dataset | None) -> tuple[float, float] | None:
    """(RescaleSlope, RescaleIntercept) of a dataset or functional group item, None if absent."""
    if source is None or "RescaleSlope" not in source and "RescaleIntercept" not in source:
        return None
    slope, intercept = source.get("RescaleSlope"), source.get("RescaleIntercept")
    slope = 1.0 if slope in (None, "") else float(slope)  # empty type-2 values mean identity
    intercept = 0.0 if intercept in (None, "") else float(intercept)
    if slope == 0 or not np.isfinite(slope) or not np.isfinite(intercept):
        raise ValueError(f"has an invalid rescale (slope {slope}, intercept {intercept})")
    return slope, intercept


def _functional_group_value(frame: Dataset | None, shared: Dataset | None, sequence: str,
                            keyword: str):
    """A value from a per-frame functional group, falling back to the shared one."""
    for group in (frame, shared):
        item = _first_item(group, sequence)
        if item is not None and keyword in item:
            return item[keyword].value
    return None


def _enhanced_frames(ds: Dataset) -> tuple[FrameGeometry, ...]:
    shared = _first_item(ds, "SharedFunctionalGroupsSequence")
    per_frame = ds.PerFrameFunctionalGroupsSequence
    frames = []
    for index, frame in enumerate(per_frame):
        where = f"frame {index + 1}"
        position = _floats(_functional_group_value(frame, None, "PlanePositionSequence",
                                                   "ImagePositionPatient"), 3,
                           f"ImagePositionPatient in {where}")
        orientation = _floats(_functional_group_value(frame, shared, "PlaneOrientationSequence",
                                                      "ImageOrientationPatient")
                              or ds.get("ImageOrientationPatient"), 6,
                              f"ImageOrientationPatient in {where}")
        spacing = _floats(_functional_group_value(frame, shared, "PixelMeasuresSequence",
                                                  "PixelSpacing")
                          or ds.get("PixelSpacing"), 2, f"PixelSpacing in {where}")
        rescale = None
        for group in (frame, shared):
            rescale = _rescale(_first_item(group, "PixelValueTransformationSequence"))
            if rescale:
                break
        slope, intercept = rescale or _rescale(ds) or (1.0, 0.0)
        frames.append(FrameGeometry(position, orientation, spacing, slope, intercept))
    return tuple(frames)


def _classic_multiframe_offsets(ds: Dataset, n_frames: int) -> tuple[np.ndarray, str]:
    """Frame offsets along the normal for a multi-frame file without per-frame positions."""
    grid = ds.get("GridFrameOffsetVector")
    if grid is not None and len(grid) == n_frames:
        offsets = np.array([float(v) for v in grid])
        return offsets - offsets[0], "GridFrameOffsetVector"
    for keyword in ("SpacingBetweenSlices", "SliceThickness"):
        value = ds.get(keyword)
        if value not in (None, "") and float(value) > 0:
            return np.arange(n_frames) * float(value), keyword
    raise ValueError("is a multi-frame file with no per-frame positions, GridFrameOffsetVector, "
                     "SpacingBetweenSlices or SliceThickness")


def _transfer_syntax(ds: Dataset) -> str:
    """The file meta's transfer syntax, or for a raw dataset the encoding pydicom detected."""
    meta = getattr(ds, "file_meta", None)
    if meta is not None and meta.get("TransferSyntaxUID"):
        return str(meta.TransferSyntaxUID)
    implicit, little = ds.original_encoding
    if implicit:
        return ImplicitVRLittleEndian
    return ExplicitVRLittleEndian if little else ExplicitVRBigEndian


def _file_info(path: Path, ds: Dataset) -> FileInfo:
    """Geometry of every frame of one image file (raises ValueError on a defect)."""
    if "Rows" not in ds or "Columns" not in ds:
        raise ValueError("has no pixel data (no Rows/Columns)")
    rows, columns = int(ds.Rows), int(ds.Columns)
    n_frames = int(ds.get("NumberOfFrames", 1) or 1)
    if rows < 1 or columns < 1 or n_frames < 1:
        raise ValueError(f"has an empty image ({rows}x{columns}, {n_frames} frames)")
    if int(ds.get("SamplesPerPixel", 1) or 1) != 1:
        raise ValueError("is not a grayscale image (SamplesPerPixel != 1)")
    image_type = [str(v).upper() for v in (ds.get("ImageType") or [])]
    localizer = "LOCALIZER" in image_type
    syntax = _transfer_syntax(ds)
    source = "positions"
    if "PerFrameFunctionalGroupsSequence" in ds:
        frames = _enhanced_frames(ds)  # a frame count mismatch is reported by the caller
    else:
        position = _floats(ds.get("ImagePositionPatient"), 3, "ImagePositionPatient")
        orientation = _floats(ds.get("ImageOrientationPatient"), 6, "ImageOrientationPatient")
        spacing = _floats(ds.get("PixelSpacing"), 2, "PixelSpacing")
        slope, intercept = _rescale(ds) or (1.0, 0.0)
        if n_frames == 1:
            frames = (FrameGeometry(position, orientation, spacing, slope, intercept),)
        else:
            offsets, source = _classic_multiframe_offsets(ds, n_frames)
            normal = np.cross(orientation[:3], orientation[3:])
            frames = tuple(
                FrameGeometry(tuple(float(v) for v in np.asarray(position) + o * normal),
                              orientation, spacing, slope, intercept)
                for o in offsets)
    return FileInfo(path, syntax, rows, columns, n_frames, frames, localizer, source)


def _examine(path: Path) -> tuple[str | None, dict, str | None]:
    """Classify one file from its header.

    Returns ``(series_uid, info, problem)``: ``(None, {}, None)`` for a file to ignore (not DICOM,
    or not an image), ``(None, {}, problem)`` for DICOM whose series is unknown, and otherwise the
    series UID with ``info = {"meta": series facts, "file": FileInfo or None}`` and the file's
    defect, if any.
    """
    try:
        if not _looks_like_dicom(path):
            return None, {}, None
    except OSError as exc:  # unknown content: say so rather than skip it silently
        return None, {}, f"cannot read file ({exc.strerror or exc})"
    with warnings.catch_warnings(record=True) as caught:  # pydicom warns on damaged files
        warnings.simplefilter("always")
        try:
            ds = pydicom.dcmread(path, stop_before_pixels=True, force=True,
                                 specific_tags=_DISCOVERY_TAGS)
            uid = str(ds.get("SeriesInstanceUID", "") or "")
            is_dicomdir = _is_dicomdir(ds)
        except Exception as exc:  # pydicom raises many kinds of errors on malformed files
            return None, {}, f"unreadable DICOM header ({type(exc).__name__}: {exc})"
    if not uid:
        if "SOPClassUID" not in ds and not is_dicomdir:
            why = f": {caught[0].message}" if caught else " (no SOP Class or Series Instance UID)"
            return None, {}, f"unreadable DICOM header{why}"
        if "Rows" in ds or "Columns" in ds or _is_image_storage(ds):
            return None, {}, "image without SeriesInstanceUID (truncated or incomplete header)"
        return None, {}, None
    if ("Rows" not in ds and "Columns" not in ds and "PixelSpacing" not in ds
            and not _is_image_storage(ds)):
        return None, {}, None  # not an image object (report, presentation state, ...)
    info = {"meta": {}, "file": None}
    try:
        info["meta"] = {"study_uid": str(ds.get("StudyInstanceUID", "") or ""),
                        "description": str(ds.get("SeriesDescription", "") or ""),
                        "modality": str(ds.get("Modality", "") or ""),
                        "number": str(ds.get("SeriesNumber", "") or "")}
        info["file"] = _file_info(path, ds)
    except Exception as exc:  # malformed values surface as assorted errors
        return uid, info, f"{path.name} {exc}"
    declared, found = info["file"].n_frames, len(info["file"].frames)
    if declared != found:
        return uid, info, f"{path.name} declares {declared} frames but has geometry for {found}"
    return uid, info, None


def _is_image_storage(ds: Dataset) -> bool:
    """Whether the SOP class (or the file meta's) is an image storage class: such a file without
    its series tags is a damaged image, not a document to ignore."""
    meta = getattr(ds, "file_meta", None)
    for sop_class in (ds.get("SOPClassUID"), meta.get("MediaStorageSOPClassUID") if meta else None):
        if sop_class and "Image Storage" in pydicom.uid.UID(str(sop_class)).name:
            return True
    return False


def _is_dicomdir(ds: Dataset) -> bool:
    meta = getattr(ds, "file_meta", None)
    return meta is not None and meta.get("MediaStorageSOPClassUID", "") == MEDIA_STORAGE_DIRECTORY


def _orientation_angle_deg(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    """Largest angle between the row directions or between the column directions."""
    angles = []
    for u, v in ((a[:3], b[:3]), (a[3:], b[3:])):
        u, v = np.asarray(u), np.asarray(v)
        cos = np.dot(u, v) / (np.linalg.norm(u) * np.linalg.norm(v))
        angles.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return float(max(angles))


def _same_orientation(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    return bool(np.max(np.abs(np.subtract(a, b))) <= ORIENTATION_ATOL)


def _same_size(a: FileInfo, b: FileInfo) -> bool:
    return (a.rows, a.columns) == (b.rows, b.columns) and np.allclose(
        a.frames[0].pixel_spacing, b.frames[0].pixel_spacing, rtol=PIXEL_SPACING_RTOL, atol=1e-9)


def _describe_size(info: FileInfo) -> str:
    dr, dc = info.frames[0].pixel_spacing
    return f"{info.rows}x{info.columns} pixels of {dr:g}x{dc:g} mm"


def _split_series(infos: list[FileInfo]) -> tuple[list[tuple[list[FileInfo], list[str]]], list[str]]:
    """Split one SeriesInstanceUID's files into stacks by orientation, flagging inconsistencies.

    Returns ``([(files, problems), ...], dropped)``: one entry per stack (the largest first) and
    the localizer images left out.
    """
    dropped = [f"{i.path}: ImageType LOCALIZER" for i in infos if i.localizer]
    infos = [i for i in infos if not i.localizer]
    if not infos:
        return [], dropped
    clusters: list[list[FileInfo]] = []
    for info in infos:
        for cluster in clusters:
            if _same_orientation(info.frames[0].orientation, cluster[0].frames[0].orientation):
                cluster.append(info)
                break
        else:
            clusters.append([info])
    clusters.sort(key=lambda c: -sum(i.n_frames for i in c))
    main, problems = clusters[0], []
    stacks = [(main, problems)]
    for cluster in clusters[1:]:
        angle = _orientation_angle_deg(cluster[0].frames[0].orientation, main[0].frames[0].orientation)
        n_images = sum(i.n_frames for i in cluster)
        if angle < INCONSISTENT_ORIENTATION_DEG:
            names = ", ".join(i.path.name for i in cluster[:3])
            problems.append(f"inconsistent orientation: {len(cluster)} file(s) ({names}) tilted "
                            f"{angle:.2f} deg from the other {len(main)}")
            main.extend(cluster)
        elif n_images <= MAX_LOCALIZER_IMAGES:
            dropped.extend(f"{i.path}: orientation outlier ({angle:.0f} deg from the stack)"
                           for i in cluster)
        else:
            stacks.append((cluster, []))
    for files, stack_problems in stacks:
        odd = [i for i in files if not _same_size(i, files[0])]
        if odd:
            stack_problems.append(
                f"inconsistent pixel size: {_describe_size(files[0])} in {len(files) - len(odd)} "
                f"file(s) but {_describe_size(odd[0])} in {len(odd)} ({odd[0].path.name})")
    return stacks, dropped


@contextlib.contextmanager
def _quiet_header_reading():
    """Skip pydicom's per-value validation and warnings while discovering.

    Discovery judges the values it needs itself (a damaged one becomes a series problem), and
    pydicom's validation costs about a third of the header-reading time. The setting is global
    in pydicom, so it is restored at once.
    """
    settings = pydicom.config.settings
    saved = settings.reading_validation_mode
    settings.reading_validation_mode = pydicom.config.IGNORE
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        settings.reading_validation_mode = saved


def discover_series(paths: str | os.PathLike | Iterable[str | os.PathLike],
                    progress: Callable[[int, int], None] | None = None) -> list[SeriesRef]:
    """Find every DICOM image series under the given files and folders.

    Folders are walked recursively; files are recognised by content, whatever their names.
    Only headers are read (no pixel data).

    Parameters
    ----------
    paths : path or iterable of paths
        Files and/or folders.
    progress : callable(done, total), optional
        Called after each file examined.

    Returns
    -------
    list of SeriesRef
        Sorted by folder, description and UID. Series made only of localizer images are left out
        (logged). A DICOM file whose series cannot be determined (unreadable header, no
        SeriesInstanceUID, no geometry) becomes a SeriesRef with ``series_uid=None`` carrying the
        problem, so that :func:`read_series` rejects it and the caller counts it. Files of a known
        series with a defect are listed in that series' ``problems``. Non-image DICOM objects
        (DICOMDIR, structured reports, ...) and non-DICOM files are ignored.
    """
    files = _iter_files(paths)
    by_series: dict[str, list[FileInfo]] = {}
    members: dict[str, list[Path]] = {}  # every file naming the series, defective ones too
    meta: dict[str, dict] = {}
    problems_by_series: dict[str, list[str]] = {}
    orphans: list[SeriesRef] = []
    for done, path in enumerate(files, 1):
        with _quiet_header_reading():
            uid, info, problem = _examine(path)
        if uid is None and problem:
            orphans.append(SeriesRef(series_uid=None, folder=path.parent, problems=[problem],
                                     unidentified_file=path))
        elif uid is not None:
            members.setdefault(uid, []).append(path)
            if info["meta"]:
                meta.setdefault(uid, info["meta"])
            by_series.setdefault(uid, [])
            series_problems = problems_by_series.setdefault(uid, [])
            if problem:
                series_problems.append(problem)
            if info.get("file") is not None and info["file"].frames:  # geometry to group by
                by_series[uid].append(info["file"])
        if progress is not None:
            progress(done, len(files))

    refs = []
    for uid, infos in by_series.items():
        stacks, dropped = _split_series(infos)
        file_problems = problems_by_series[uid]
        if not stacks:
            if not file_problems:
                log.info("series %s holds only localizer images; skipped", uid)
                continue
            stacks = [([], [])]  # every image file was defective: report it, do not drop it
        folder = Path(os.path.commonpath([str(p.parent) for p in members[uid]]))
        for part, (stack, stack_problems) in enumerate(stacks):
            refs.append(SeriesRef(
                series_uid=uid, part=part + 1 if len(stacks) > 1 else 0, folder=folder,
                files=sorted(stack, key=lambda i: str(i.path)),
                problems=(file_problems if part == 0 else []) + stack_problems,
                dropped=dropped if part == 0 else [], **meta.get(uid, {})))
    refs.sort(key=lambda r: (str(r.folder), r.description, r.series_uid or "", r.part))
    return refs + orphans


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------

def _stack_geometry(ref: SeriesRef, frames: list[FrameGeometry], spacing_tolerance: float):
    """Sort frames along the slice normal and check the stack is a regular grid.

    Returns ``(order, origin, spacing, direction, details)``.
    """
    first = frames[0]
    for frame in frames[1:]:
        if not _same_orientation(frame.orientation, first.orientation):
            angle = _orientation_angle_deg(frame.orientation, first.orientation)
            raise SeriesRejected(ref, f"inconsistent orientation: frames differ by {angle:.3f} deg")
        if not np.allclose(frame.pixel_spacing, first.pixel_spacing, rtol=PIXEL_SPACING_RTOL, atol=1e-9):
            raise SeriesRejected(ref, f"inconsistent pixel size: {first.pixel_spacing} mm and "
                                      f"{frame.pixel_spacing} mm")
    row_dir = np.asarray(first.orientation[:3], dtype=float)
    col_dir = np.asarray(first.orientation[3:], dtype=float)
    if abs(np.linalg.norm(row_dir) - 1) > 1e-3 or abs(np.linalg.norm(col_dir) - 1) > 1e-3 \
            or abs(np.dot(row_dir, col_dir)) > 1e-3:
        raise SeriesRejected(ref, f"ImageOrientationPatient {first.orientation} is not two "
                                  "orthogonal unit vectors")
    row_dir /= np.linalg.norm(row_dir)
    col_dir -= np.dot(col_dir, row_dir) * row_dir
    col_dir /= np.linalg.norm(col_dir)
    normal = np.cross(row_dir, col_dir)
    positions = np.array([f.position for f in frames])
    along = positions @ normal
    order = np.argsort(along, kind="stable")
    along = along[order]
    row_spacing, col_spacing = first.pixel_spacing
    if len(frames) < 2:
        raise SeriesRejected(ref, "only one slice; a volume needs at least two")
    steps = np.diff(along)
    median = float(np.median(steps))
    duplicate_tol = 1e-3 * max(median, 1e-3)
    if np.any(steps <= duplicate_tol):
        k = int(np.argmax(steps <= duplicate_tol))
        raise SeriesRejected(ref, f"duplicate slices: two images at {along[k]:.4f} mm along the "
                                  "slice normal")
    if np.any(steps > 1.5 * median):
        k = int(np.argmax(steps > 1.5 * median))
        missing = int(round(steps[k] / median)) - 1
        raise SeriesRejected(ref, f"missing slices: gap of {steps[k]:.4g} mm after {along[k]:.4f} mm "
                                  f"along the normal (step {median:.4g} mm, about {missing} slice(s) "
                                  "missing)")
    deviation = float(np.max(np.abs(steps - median)) / median)
    if deviation > spacing_tolerance:
        raise SeriesRejected(ref, f"non-uniform slice spacing: steps {steps.min():.4g}..{steps.max():.4g} "
                                  f"mm (over {spacing_tolerance:.0%} from {median:.4g} mm)")
    in_plane = (positions[order] - positions[order[0]]) @ np.stack([row_dir, col_dir], axis=1)
    drift = float(np.max(np.abs(in_plane)))
    if drift > IN_PLANE_DRIFT_FRACTION * min(row_spacing, col_spacing):
        raise SeriesRejected(ref, f"slice positions drift {drift:.4g} mm in-plane (gantry tilt or "
                                  "sheared stack), not a regular grid")
    slice_spacing = (along[-1] - along[0]) / (len(frames) - 1)
    direction = np.stack([row_dir, col_dir, normal], axis=1)
    details = {"max_step_deviation": deviation, "max_in_plane_drift_mm": drift}
    return order, positions[order[0]], (col_spacing, row_spacing, slice_spacing), direction, details


def _plain(value):
    """A DICOM element value as JSON-friendly Python (str, int, float or list)."""
    if isinstance(value, (list, tuple, MultiValue)):
        return [_plain(v) for v in value]
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return int(value) if isinstance(value, int) else float(value)
    if isinstance(value, bytes):
        return value.decode("latin-1", errors="replace")
    return str(value)


def _header_facts(ds: Dataset) -> tuple[dict, dict]:
    header, subject = {}, {}
    for keyword in _HEADER_KEYWORDS:
        value = ds.get(keyword)
        if value not in (None, ""):
            header[keyword] = _plain(value)
    for element in ds:
        if element.tag.group == _PATIENT_GROUP and element.VR != "SQ" and element.keyword:
            if element.value not in (None, ""):
                subject[element.keyword] = _plain(element.value)
    for keyword in _SUBJECT_KEYWORDS:
        value = ds.get(keyword)
        if value not in (None, ""):
            subject[keyword] = _plain(value)
    return header, subject


def _decoder_problem(ref: SeriesRef) -> str | None:
    for syntax in sorted({f.transfer_syntax for f in ref.files}):
        uid = UID(syntax)
        try:
            available = get_decoder(uid).is_available
        except NotImplementedError:
            available = False
        if not available:
            return f"no installed decoder for transfer syntax {uid.name} ({uid})"
    return None


def _fill_frames(ref: SeriesRef, file_index: int, array: np.ndarray, slot: dict) -> np.ndarray:
    """Decode one file frame by frame (one frame in memory) into its slots of ``array``.

    Returns the array filled: an int16 one is replaced by a float32 copy (the frames so far
    converted) at the first rescaled frame whose values are not all integers in int16's range."""
    info = ref.files[file_index]
    n_decoded = 0
    try:
        # correct_unused_bits=False: scanners write BitsStored 12 yet store values above 4095
        # (bone, enamel, metal); the whole stored word is the value, never masked or sign-extended
        frames = iter_pixels(info.path, transfer_syntax_uid=info.transfer_syntax,
                             correct_unused_bits=False)
        for frame_index, pixels in enumerate(frames):
            if frame_index >= len(info.frames) or pixels.shape != (info.rows, info.columns):
                raise ValueError(f"pixel data do not match the {info.rows}x{info.columns}x"
                                 f"{len(info.frames)} header read while discovering")
            geometry = info.frames[frame_index]
            where = slot[(file_index, frame_index)]
            if array.dtype == np.int16:
                values = pixels * geometry.slope + geometry.intercept  # one frame in float64
                if (values.min() >= _INT16.min and values.max() <= _INT16.max
                        and np.array_equal(np.rint(values), values)):
                    array[where] = values
                    n_decoded += 1
                    continue
                array = array.astype(np.float32)  # cast element by element: no float64 temporary
            out = array[where]
            np.multiply(pixels, geometry.slope, out=out, casting="unsafe")
            out += geometry.intercept
            n_decoded += 1
    except Exception as exc:  # any parser or decoder failure means the file is broken
        raise SeriesRejected(ref, f"truncated or unreadable file {info.path.name} "
                                  f"({type(exc).__name__}: {exc})") from None
    if n_decoded != len(info.frames):
        raise SeriesRejected(ref, f"truncated or unreadable file {info.path.name} ({n_decoded} of "
                                  f"{len(info.frames)} frames decoded)")
    return array


_INT16 = np.iinfo(np.int16)


@dataclass
class SeriesRead:
    """What reading one series gives: the volume, and the DICOM facts kept apart from it.

    Attributes
    ----------
    volume : Volume
        ``array[k, j, i]`` sorted along the slice normal; spacing ``(column, row, slice)`` with
        the slice spacing derived from the positions; origin = position of the first slice;
        direction columns = row direction, column direction, slice normal. Its ``header`` holds
        only facts that identify no one (modality, manufacturer, kVp, transfer syntax, counts):
        instance UIDs and free text are left out.
    header : dict
        The series' DICOM facts by keyword (the above plus SeriesInstanceUID, StudyInstanceUID,
        FrameOfReferenceUID, SeriesDescription, ``geometry_checks``): to be scrubbed
        (``dentdb.deid.scrub_header``) before anything of it is stored.
    subject_tags : dict
        The raw demographic and identifying tags (Patient module, institution, operators, dates,
        ...) for the metadata stage, which pseudonymises or drops them; never stored.
    params : dict
        The reading parameters used, defaults included.
    """

    volume: Volume
    header: dict
    subject_tags: dict
    params: dict


def read_series(ref: SeriesRef, max_voxels: int = DEFAULT_MAX_VOXELS, *,
                spacing_tolerance: float = DEFAULT_SPACING_TOLERANCE, as_stored: bool = False) -> SeriesRead:
    """Read one discovered series into a volume of gray values (rescaled; float32, or int16 with
    ``as_stored``).

    Parameters
    ----------
    ref : SeriesRef
        From :func:`discover_series`.
    max_voxels : int
        Largest accepted volume; checked from the headers before any pixel data is read.
    spacing_tolerance : float
        Largest accepted relative deviation of a slice step from the median step.
    as_stored : bool
        Hold the gray values as a record stores them: int16 while every rescaled value is an
        integer in int16's range (a CT with an integer slope and intercept: half the bytes of
        float32, the same values), else float32 (the frames read until one is not converted).

    Returns
    -------
    SeriesRead
        The volume, the series' DICOM facts, the identifying tags (kept out of the volume) and
        the reading parameters.

    Raises
    ------
    SeriesRejected
        Non-CT modality, too large, unreadable/truncated file, missing or duplicate slices,
        non-uniform spacing, inconsistent orientation or pixel size, no decoder installed.
    """
    if max_voxels < 1 or not 0 < spacing_tolerance < 0.5:
        raise ValueError(f"read_series needs max_voxels >= 1 and 0 < spacing_tolerance < 0.5, got "
                         f"{max_voxels} and {spacing_tolerance}")
    if ref.series_uid is not None and ref.modality.upper() != "CT":
        raise SeriesRejected(ref, f"modality {ref.modality or 'missing'} is not CT")
    if ref.series_uid is None or not ref.files:
        raise SeriesRejected(ref, summarise_problems(ref.problems) or "no image files",
                             detail=ref.problems)
    rows, columns = ref.files[0].rows, ref.files[0].columns
    declared = ref.declared_voxels
    if declared > max_voxels:
        raise SeriesRejected(ref, f"too large: headers declare {declared:,} voxels "
                                  f"(limit {max_voxels:,})")
    if ref.problems:
        raise SeriesRejected(ref, summarise_problems(ref.problems), detail=ref.problems)
    problem = _decoder_problem(ref)
    if problem:
        raise SeriesRejected(ref, problem)

    frames = [(file_index, frame_index, geometry)
              for file_index, info in enumerate(ref.files)
              for frame_index, geometry in enumerate(info.frames)]
    order, origin, spacing, direction, details = _stack_geometry(
        ref, [g for _, _, g in frames], spacing_tolerance)
    slot = {(frames[n][0], frames[n][1]): k for k, n in enumerate(order)}
    array = np.empty((len(frames), rows, columns), dtype=np.int16 if as_stored else np.float32)
    for file_index in dict.fromkeys(frames[n][0] for n in order):
        array = _fill_frames(ref, file_index, array, slot)
    first_file = ref.files[frames[order[0]][0]].path
    try:
        header, subject = _header_facts(pydicom.dcmread(first_file, stop_before_pixels=True, force=True))
    except Exception as exc:
        raise SeriesRejected(ref, f"unreadable file {first_file.name} "
                                  f"({type(exc).__name__}: {exc})") from None
    syntaxes = sorted({UID(f.transfer_syntax).name for f in ref.files})
    header.update({
        "TransferSyntax": syntaxes[0] if len(syntaxes) == 1 else syntaxes,
        "n_files": len(ref.files),
        "n_slices": len(frames),
        "multiframe": any(f.n_frames > 1 for f in ref.files),
        "series_key": ref.key,
        "n_localizers_dropped": len(ref.dropped),
        "geometry_checks": details,
    })
    params = {
        "max_voxels": int(max_voxels),
        "spacing_tolerance": float(spacing_tolerance),
        "slice_order": "position on slice normal",
        "slice_spacing_from": sorted({f.spacing_source for f in ref.files}),
        "orientation_atol": ORIENTATION_ATOL,
        "pixel_spacing_rtol": PIXEL_SPACING_RTOL,
    }
    volume = Volume(array, spacing, tuple(origin), direction, scrub_header(header, subject_tags=subject))
    return SeriesRead(volume=volume, header=header, subject_tags=subject, params=params)
