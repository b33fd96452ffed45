"""Write a :class:`~dentdb.volume.Volume` as a DICOM CT series (classic or Enhanced multi-frame).

The files are valid DICOM Part 10 files (preamble, file meta information) that pydicom, SimpleITK
and 3D Slicer read back on the same grid. Geometry follows the DICOM patient coordinate system
(LPS, mm), the same convention as :class:`~dentdb.volume.Volume`:

* ImageOrientationPatient = the i direction (along a row) then the j direction (down a column),
  i.e. the first two columns of ``volume.direction``;
* ImagePositionPatient of slice ``k`` = ``origin + direction[:, 2] * spacing[2] * k``;
* PixelSpacing = ``(row spacing, column spacing)`` = ``(spacing[1], spacing[0])`` (DICOM order).

Decimal strings (DS) hold at most 16 characters, so positions and cosines are written with about
13 significant digits; readers recover them to ~1e-12 mm.
"""
from __future__ import annotations

import copy
import datetime as _dt
from pathlib import Path

import numpy as np
from pydicom.datadict import tag_for_keyword
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.sequence import Sequence
from pydicom.uid import (
    PYDICOM_IMPLEMENTATION_UID,
    UID,
    ExplicitVRLittleEndian,
    JPEG2000Lossless,
    RLELossless,
    generate_uid,
)
from pydicom.valuerep import format_number_as_ds

from . import __version__
from .volume import Volume

__all__ = [
    "write_ct_series",
    "CT_IMAGE_STORAGE",
    "ENHANCED_CT_IMAGE_STORAGE",
    "TRANSFER_SYNTAXES",
]

CT_IMAGE_STORAGE = UID("1.2.840.10008.5.1.4.1.1.2")
ENHANCED_CT_IMAGE_STORAGE = UID("1.2.840.10008.5.1.4.1.1.2.1")

#: transfer_syntax argument -> transfer syntax UID written.
TRANSFER_SYNTAXES = {
    "explicit_le": ExplicitVRLittleEndian,
    "rle": RLELossless,
    "jpeg2000": JPEG2000Lossless,
}
FILE_NAMINGS = ("numbered", "uid", "noext")

_J2K_MIN_SIZE = 32
# Enhanced CT Image module / CT Image Frame Type macro values for an original axial volume.
_ENHANCED_FRAME_TYPE = {"FrameType": ("ORIGINAL", "PRIMARY", "AXIAL", "NONE"),
                        "PixelPresentation": "MONOCHROME", "VolumetricProperties": "VOLUME",
                        "VolumeBasedCalculationTechnique": "NONE"}


def _ds(value: float) -> str:
    """A number as a valid DICOM decimal string (<= 16 characters, as many digits as fit)."""
    value = float(value)
    if value == 0.0:  # also maps -0.0, whose "-0.0" would be a pointless sign
        return "0"
    return format_number_as_ds(value)


def _check_direction(direction: np.ndarray) -> np.ndarray:
    direction = np.asarray(direction, dtype=float).reshape(3, 3)
    if not np.allclose(direction.T @ direction, np.eye(3), atol=1e-6):
        raise ValueError(f"volume.direction must be orthonormal, got {direction.tolist()}")
    return direction


def _stored_values(array: np.ndarray, slope: float, intercept: float) -> np.ndarray:
    """Gray values -> stored values ``round((value - intercept) / slope)``: int16, else uint16.

    Converted slice by slice, so a large volume needs no float64 copy.
    """
    if slope == 0 or not np.isfinite(slope) or not np.isfinite(intercept):
        raise ValueError(f"rescale must be finite (slope, intercept) with slope != 0, "
                         f"got {(slope, intercept)}")
    values = np.asarray(array)
    low, high = float(values.min()), float(values.max())  # NaN propagates into both
    if not (np.isfinite(low) and np.isfinite(high)):
        raise ValueError("volume.array holds NaN or infinite values; DICOM CT pixels must be finite")
    # Rounding is monotone, so the extreme gray values give the extreme stored values.
    lo, hi = sorted(np.rint((np.array([low, high]) - intercept) / slope))
    for dtype in (np.int16, np.uint16):
        limits = np.iinfo(dtype)
        if limits.min <= lo and hi <= limits.max:
            stored = np.empty(values.shape, dtype)
            for k, plane in enumerate(values):
                stored[k] = np.rint((plane.astype(np.float64) - intercept) / slope)
            return stored
    raise ValueError(
        f"gray values {low:g}..{high:g} with rescale (slope {slope:g}, intercept {intercept:g}) "
        f"need stored values {lo:g}..{hi:g}, outside int16 and uint16; choose another rescale")


def _check_keywords(values: dict | None, argument: str) -> None:
    """A clear error for a key that is not a DICOM keyword, before any file is written."""
    for keyword in values or {}:
        if tag_for_keyword(keyword) is None:
            raise ValueError(f"{argument}: {keyword!r} is not a DICOM keyword")


def _apply_keywords(ds: Dataset, values: dict | None) -> None:
    for keyword, value in (values or {}).items():
        setattr(ds, keyword, value)


def _common_dataset(sop_class: UID, study_uid: str, series_uid: str, frame_of_reference_uid: str,
                    series_description: str, stored: np.ndarray, rescale: tuple[float, float],
                    now: _dt.datetime) -> Dataset:
    """Patient, study, series, equipment and image-pixel attributes shared by every file."""
    ds = Dataset()
    ds.SOPClassUID = sop_class
    ds.Modality = "CT"
    date, time = now.strftime("%Y%m%d"), now.strftime("%H%M%S")
    ds.StudyDate = ds.SeriesDate = ds.ContentDate = ds.AcquisitionDate = date
    ds.StudyTime = ds.SeriesTime = ds.ContentTime = ds.AcquisitionTime = time
    ds.AccessionNumber = ""
    ds.ReferringPhysicianName = ""
    ds.StudyID = ""
    ds.StudyInstanceUID = study_uid
    ds.SeriesInstanceUID = series_uid
    ds.SeriesNumber = 1
    ds.SeriesDescription = series_description
    ds.FrameOfReferenceUID = frame_of_reference_uid
    ds.PositionReferenceIndicator = ""
    ds.PatientName = ""
    ds.PatientID = ""
    ds.PatientBirthDate = ""
    ds.PatientSex = ""
    ds.Manufacturer = "dentdb"
    ds.ManufacturerModelName = "dentdb.dicom_write"
    ds.SoftwareVersions = __version__
    ds.KVP = ""
    ds.AcquisitionNumber = 1
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.Rows, ds.Columns = stored.shape[1:]
    ds.BitsAllocated = 16
    ds.BitsStored = 16
    ds.HighBit = 15
    ds.PixelRepresentation = 1 if stored.dtype == np.int16 else 0
    slope, intercept = rescale
    ds.RescaleIntercept = _ds(intercept)
    ds.RescaleSlope = _ds(slope)
    ds.RescaleType = "HU"
    return ds


def _file_meta(ds: Dataset, transfer_syntax: UID) -> FileMetaDataset:
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = ds.SOPClassUID
    meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
    meta.TransferSyntaxUID = transfer_syntax
    meta.ImplementationClassUID = PYDICOM_IMPLEMENTATION_UID
    return meta


def _encode(ds: Dataset, pixels: np.ndarray, transfer_syntax: UID) -> None:
    """Attach ``pixels`` ((rows, cols) or (frames, rows, cols), int16/uint16) in ``transfer_syntax``."""
    ds.file_meta = _file_meta(ds, ExplicitVRLittleEndian)
    ds.PixelData = np.ascontiguousarray(pixels, dtype=pixels.dtype.newbyteorder("<")).tobytes()
    if transfer_syntax != ExplicitVRLittleEndian:
        ds.compress(transfer_syntax, generate_instance_uid=False)
    ds.file_meta.TransferSyntaxUID = transfer_syntax


def _file_name(out_dir: Path, naming: str, number: int, sop_instance_uid: str) -> Path:
    if naming == "numbered":
        return out_dir / f"IM{number:05d}.dcm"
    if naming == "noext":
        return out_dir / f"IM{number:05d}"
    return out_dir / f"{sop_instance_uid}.dcm"


def write_ct_series(
    volume: Volume,
    out_dir: str | Path,
    *,
    patient: dict | None = None,
    study: dict | None = None,
    series_description: str = "",
    enhanced: bool = False,
    transfer_syntax: str = "explicit_le",
    file_naming: str = "numbered",
    series_uid: str | None = None,
    study_uid: str | None = None,
    rescale: tuple[float, float] = (1.0, -1024.0),
) -> list[Path]:
    """Write a volume as a DICOM CT series.

    Parameters
    ----------
    volume : Volume
        Gray values (rescaled, e.g. HU) on an orthonormal grid. A right-handed ``direction``
        (k = i x j) round-trips exactly; a left-handed one is written faithfully but readers, which
        stack slices along i x j, return it with the k axis reversed.
    out_dir : str or Path
        Folder for the files (created if missing).
    patient : dict, optional
        DICOM keyword -> value, e.g. PatientName, PatientID, PatientBirthDate, PatientAge
        (``"023Y"``), PatientSex, EthnicGroup, BodyPartExamined, InstitutionName, OperatorsName.
        Applied after the defaults, so any keyword (even ImageType or Modality) can be overridden.
    study : dict, optional
        More DICOM keywords (StudyDescription, StudyDate, Manufacturer, KVP, ...), applied the same
        way before ``patient``.
    series_description : str
        SeriesDescription.
    enhanced : bool
        ``False``: one CT Image Storage file per slice. ``True``: one Enhanced CT Image Storage
        multi-frame file with shared and per-frame functional groups.
    transfer_syntax : {"explicit_le", "rle", "jpeg2000"}
        Explicit VR Little Endian, RLE Lossless or JPEG 2000 Lossless (slices of at least
        32x32 pixels: the openjpeg encoder uses 6 wavelet levels).
    file_naming : {"numbered", "uid", "noext"}
        ``IM00001.dcm``, ``<SOPInstanceUID>.dcm`` or ``IM00001`` (no extension).
    series_uid, study_uid : str, optional
        SeriesInstanceUID / StudyInstanceUID; new UIDs when omitted. SOP instance UIDs and the
        frame of reference UID are derived from them, so the same arguments give the same files.
    rescale : (slope, intercept)
        RescaleSlope and RescaleIntercept; stored value = ``round((gray - intercept) / slope)``
        must fit int16 (written signed) or else uint16 (written unsigned).

    Returns
    -------
    list of Path
        The files written, in slice order (one file when ``enhanced``).

    Raises
    ------
    ValueError
        Unknown transfer syntax or naming, non-orthonormal direction, non-finite values, values
        that fit neither int16 nor uint16 with ``rescale``, or an unknown DICOM keyword in
        ``patient``/``study``.
    """
    if transfer_syntax not in TRANSFER_SYNTAXES:
        raise ValueError(f"transfer_syntax must be one of {sorted(TRANSFER_SYNTAXES)}, "
                         f"got {transfer_syntax!r}")
    if file_naming not in FILE_NAMINGS:
        raise ValueError(f"file_naming must be one of {FILE_NAMINGS}, got {file_naming!r}")
    _check_keywords(study, "study")
    _check_keywords(patient, "patient")
    syntax_uid = TRANSFER_SYNTAXES[transfer_syntax]
    direction = _check_direction(volume.direction)
    slope, intercept = (float(r) for r in rescale)
    stored = _stored_values(volume.array, slope, intercept)
    n_slices, rows, columns = stored.shape
    if transfer_syntax == "jpeg2000" and min(rows, columns) < _J2K_MIN_SIZE:
        # pylibjpeg-openjpeg always uses 6 wavelet resolutions, which need 2**5 pixels a side.
        raise ValueError(f"JPEG 2000 encoding needs at least {_J2K_MIN_SIZE}x{_J2K_MIN_SIZE} pixels per "
                         f"slice, got {rows}x{columns}")
    di, dj, dk = volume.spacing
    origin = np.asarray(volume.origin, dtype=float)
    positions = origin[None, :] + np.arange(n_slices)[:, None] * (dk * direction[:, 2])[None, :]
    orientation = [_ds(v) for v in np.concatenate([direction[:, 0], direction[:, 1]])]
    pixel_spacing = [_ds(dj), _ds(di)]  # DICOM order: row spacing (between rows), column spacing

    study_uid = study_uid or generate_uid()
    series_uid = series_uid or generate_uid()
    frame_of_reference_uid = generate_uid(entropy_srcs=[study_uid, "frame of reference"])
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    now = _dt.datetime.now()
    sop_class = ENHANCED_CT_IMAGE_STORAGE if enhanced else CT_IMAGE_STORAGE
    base = _common_dataset(sop_class, study_uid, series_uid, frame_of_reference_uid,
                           series_description, stored, (slope, intercept), now)

    def save(ds: Dataset, pixels: np.ndarray, index: int) -> Path:
        _apply_keywords(ds, study)
        _apply_keywords(ds, patient)  # last: any keyword of the defaults can be overridden
        _encode(ds, pixels, syntax_uid)
        path = _file_name(out_dir, file_naming, index, ds.SOPInstanceUID)
        ds.save_as(path, enforce_file_format=True)
        return path

    if enhanced:
        ds = _enhanced_dataset(base, positions, orientation, pixel_spacing, dk)
        ds.SOPInstanceUID = generate_uid(entropy_srcs=[series_uid, "enhanced", *orientation,
                                                       *(_ds(v) for v in positions[0])])
        return [save(ds, stored, 1)]
    return [save(_classic_slice(base, k, series_uid, positions[k], orientation, pixel_spacing, dk),
                 stored[k], k + 1) for k in range(n_slices)]


def _classic_slice(base: Dataset, k: int, series_uid: str, position: np.ndarray,
                   orientation: list[str], pixel_spacing: list[str], slice_spacing: float) -> Dataset:
    """The dataset of slice ``k`` of a classic (single-frame) CT series."""
    ds = copy.deepcopy(base)
    ds.ImageType = ["ORIGINAL", "PRIMARY", "AXIAL"]
    # Derived from the geometry too, so slices written into one series by separate calls
    # (e.g. a scout added to a stack) still get distinct instance UIDs.
    ds.SOPInstanceUID = generate_uid(entropy_srcs=[series_uid, str(k), *orientation,
                                                   *(_ds(v) for v in position)])
    ds.InstanceNumber = k + 1
    ds.ImagePositionPatient = [_ds(v) for v in position]
    ds.ImageOrientationPatient = orientation
    ds.PixelSpacing = pixel_spacing
    ds.SliceThickness = _ds(slice_spacing)
    ds.SpacingBetweenSlices = _ds(slice_spacing)
    return ds


def _item(**keywords) -> Dataset:
    item = Dataset()
    for keyword, value in keywords.items():
        setattr(item, keyword, value)
    return item


def _enhanced_dataset(base: Dataset, positions: np.ndarray, orientation: list[str],
                      pixel_spacing: list[str], slice_spacing: float) -> Dataset:
    """Enhanced CT multi-frame attributes: one stack, one frame per slice, in slice order.

    Carries the macros readers rely on (plane position/orientation, pixel measures, pixel value
    transformation, frame content and a stack dimension), not the full conformance set.
    """
    ds = copy.deepcopy(base)
    n_frames = len(positions)
    ds.ImageType = list(_ENHANCED_FRAME_TYPE["FrameType"])
    for keyword in ("PixelPresentation", "VolumetricProperties", "VolumeBasedCalculationTechnique"):
        setattr(ds, keyword, _ENHANCED_FRAME_TYPE[keyword])
    ds.AcquisitionDateTime = ds.AcquisitionDate + ds.AcquisitionTime
    ds.NumberOfFrames = n_frames
    ds.InstanceNumber = 1
    ds.ContentQualification = "PRODUCT"
    ds.BurnedInAnnotation = "NO"
    ds.LossyImageCompression = "00"
    ds.PresentationLUTShape = "IDENTITY"
    # Rescale lives in the functional groups in Enhanced CT, not at the top level.
    for keyword in ("RescaleIntercept", "RescaleSlope", "RescaleType"):
        delattr(ds, keyword)
    dimension_uid = generate_uid(entropy_srcs=[ds.SeriesInstanceUID, "dimension organization"])
    ds.DimensionOrganizationSequence = Sequence([_item(DimensionOrganizationUID=dimension_uid)])
    ds.DimensionIndexSequence = Sequence([
        _item(DimensionOrganizationUID=dimension_uid, DimensionIndexPointer=0x00209056,  # StackID
              FunctionalGroupPointer=0x00209111, DimensionDescriptionLabel="Stack ID"),
        _item(DimensionOrganizationUID=dimension_uid,
              DimensionIndexPointer=0x00209057,  # InStackPositionNumber
              FunctionalGroupPointer=0x00209111, DimensionDescriptionLabel="In-Stack Position Number"),
    ])
    shared = _item(
        PlaneOrientationSequence=Sequence([_item(ImageOrientationPatient=orientation)]),
        PixelMeasuresSequence=Sequence([_item(PixelSpacing=pixel_spacing, SliceThickness=_ds(slice_spacing),
                                              SpacingBetweenSlices=_ds(slice_spacing))]),
        PixelValueTransformationSequence=Sequence([_item(
            RescaleIntercept=base.RescaleIntercept, RescaleSlope=base.RescaleSlope, RescaleType="HU")]),
        CTImageFrameTypeSequence=Sequence([_item(**{**_ENHANCED_FRAME_TYPE,
                                                    "FrameType": list(_ENHANCED_FRAME_TYPE["FrameType"])})]),
    )
    ds.SharedFunctionalGroupsSequence = Sequence([shared])
    ds.PerFrameFunctionalGroupsSequence = Sequence([
        _item(
            PlanePositionSequence=Sequence([_item(ImagePositionPatient=[_ds(v) for v in position])]),
            FrameContentSequence=Sequence([_item(StackID="1", InStackPositionNumber=k + 1,
                                                 DimensionIndexValues=[1, k + 1])]),
        )
        for k, position in enumerate(positions)
    ])
    return ds
