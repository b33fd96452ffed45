"""DICOM writer and reader: exact round trips, messy folders, and every rejection case.

Volumes are small (12 x 32 x 36 voxels, 32 pixels a side being the JPEG 2000 encoder's minimum),
anisotropic and obliquely oriented, so any axis swap or PixelSpacing order slip shows up.
"""
from __future__ import annotations

import pickle
import shutil

import numpy as np
import pydicom
import pytest
import SimpleITK as sitk
from pydicom.uid import generate_uid

import dentdb.dicom as dicom_reader
from dentdb.dicom import SeriesRejected, discover_series, read_series, supported_transfer_syntaxes
from dentdb.dicom_write import write_ct_series
from dentdb.volume import Volume

SHAPE = (12, 32, 36)  # (slices, rows, columns)
SPACING = (0.31, 0.27, 0.45)  # (column, row, slice) mm: all different


def rotation(ax: float, ay: float, az: float) -> np.ndarray:
    """Right-handed rotation matrix from angles (radians) about x, y, z."""
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


OBLIQUE = rotation(0.3, -0.2, 0.5)


def make_volume(seed=0, shape=SHAPE, spacing=SPACING, direction=OBLIQUE,
                origin=(-12.3, 45.6, -78.9)) -> Volume:
    """Integer gray values in the CT range, unique per voxel position pattern (seeded)."""
    rng = np.random.default_rng(seed)
    array = rng.integers(-1000, 3000, shape).astype(np.float32)
    return Volume(array, spacing, origin, direction)


def assert_same_grid(volume: Volume, truth: Volume, atol=1e-9):
    np.testing.assert_allclose(volume.origin, truth.origin, rtol=0, atol=atol)
    np.testing.assert_allclose(volume.spacing, truth.spacing, rtol=0, atol=atol)
    np.testing.assert_allclose(volume.direction, truth.direction, rtol=0, atol=atol)


def only_series(root) -> dicom_reader.SeriesRef:
    refs = discover_series(root)
    assert len(refs) == 1, [r.label for r in refs]
    return refs[0]


def edit(path, **keywords):
    """Rewrite one file with some DICOM keywords changed."""
    ds = pydicom.dcmread(path)
    for keyword, value in keywords.items():
        setattr(ds, keyword, value)
    ds.save_as(path)


# ---------------------------------------------------------------------------------------------
# Round trips
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("enhanced", [False, True], ids=["classic", "enhanced"])
@pytest.mark.parametrize("syntax", ["explicit_le", "rle", "jpeg2000"])
def test_round_trip_exact_geometry_and_values(tmp_path, enhanced, syntax):
    truth = make_volume(seed=1)
    paths = write_ct_series(truth, tmp_path, enhanced=enhanced, transfer_syntax=syntax,
                            series_description="round trip")
    assert len(paths) == (1 if enhanced else SHAPE[0])
    ds = pydicom.dcmread(paths[0], stop_before_pixels=True)
    assert ds.preamble is not None and ds.file_meta.TransferSyntaxUID == \
        {"explicit_le": "1.2.840.10008.1.2.1", "rle": "1.2.840.10008.1.2.5",
         "jpeg2000": "1.2.840.10008.1.2.4.90"}[syntax]
    volume = read_series(only_series(tmp_path)).volume
    assert_same_grid(volume, truth)
    assert volume.array.dtype == np.float32
    np.testing.assert_array_equal(volume.array, truth.array)
    assert volume.header["n_slices"] == SHAPE[0]
    assert volume.header["multiframe"] is enhanced
    assert volume.header["TransferSyntax"] == pydicom.uid.UID(ds.file_meta.TransferSyntaxUID).name


@pytest.mark.parametrize("enhanced", [False, True], ids=["classic", "enhanced"])
@pytest.mark.parametrize("syntax", ["explicit_le", "jpeg2000"])
def test_simpleitk_reads_the_same_grid(tmp_path, enhanced, syntax):
    truth = make_volume(seed=2)
    paths = write_ct_series(truth, tmp_path, transfer_syntax=syntax, enhanced=enhanced)
    if enhanced:
        image = sitk.ReadImage(str(paths[0]))
    else:
        reader = sitk.ImageSeriesReader()
        reader.SetFileNames(reader.GetGDCMSeriesFileNames(str(tmp_path)))
        image = reader.Execute()
    ours = read_series(only_series(tmp_path)).volume
    np.testing.assert_allclose(image.GetOrigin(), ours.origin, rtol=0, atol=1e-9)
    np.testing.assert_allclose(image.GetSpacing(), ours.spacing, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.reshape(image.GetDirection(), (3, 3)), ours.direction, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(sitk.GetArrayFromImage(image).astype(np.float32), ours.array)


def test_pixel_spacing_is_written_row_spacing_first(tmp_path):
    truth = make_volume(direction=np.eye(3))
    path = write_ct_series(truth, tmp_path)[3]
    ds = pydicom.dcmread(path, stop_before_pixels=True)
    assert [float(v) for v in ds.PixelSpacing] == [SPACING[1], SPACING[0]]
    assert (ds.Rows, ds.Columns) == SHAPE[1:]
    np.testing.assert_allclose([float(v) for v in ds.ImagePositionPatient],
                               np.add(truth.origin, [0, 0, 3 * SPACING[2]]), atol=1e-12)


def test_rescale_is_applied_per_slice(tmp_path):
    rng = np.random.default_rng(3)
    gray = (rng.normal(500, 400, SHAPE)).astype(np.float32)
    truth = make_volume().with_array(gray)
    paths = write_ct_series(truth, tmp_path, rescale=(0.5, -1000.0))
    expected = np.rint((gray.astype(np.float64) + 1000.0) / 0.5) * 0.5 - 1000.0
    # Slice 5 keeps its gray values under another rescale (slope 0.25: stored values doubled); a
    # reader applying one slice's rescale to all would double that slice.
    ds = pydicom.dcmread(paths[5])
    ds.PixelData = (ds.pixel_array.astype(np.int16) * 2).astype("<i2").tobytes()
    ds.RescaleSlope = "0.25"
    ds.save_as(paths[5])
    volume = read_series(only_series(tmp_path)).volume
    np.testing.assert_allclose(volume.array, expected, rtol=0, atol=1e-3)
    assert np.abs(volume.array - gray).max() <= 0.25 + 1e-3  # rounding to the 0.5 step


@pytest.mark.parametrize("syntax", ["explicit_le", "rle", "jpeg2000"])
def test_values_beyond_int16_are_stored_unsigned(tmp_path, syntax):
    gray = np.random.default_rng(19).integers(0, 65536, SHAPE).astype(np.float32)
    truth = make_volume().with_array(gray)
    paths = write_ct_series(truth, tmp_path, transfer_syntax=syntax, rescale=(1.0, 0.0))
    assert pydicom.dcmread(paths[0], stop_before_pixels=True).PixelRepresentation == 0
    np.testing.assert_array_equal(read_series(only_series(tmp_path)).volume.array, gray)


def test_read_as_stored_is_int16_while_the_values_allow_and_the_same_values_always(tmp_path):
    integral = make_volume(seed=7)  # integers in the CT range, slope 1
    write_ct_series(integral, tmp_path / "integral")
    fractional = make_volume(seed=8).with_array(make_volume(seed=8).array + 0.5)
    write_ct_series(fractional, tmp_path / "fractional", rescale=(0.5, -1024.0))
    # integers until slice 6, whose values pass int16's range (unsigned storage, slope 1)
    late = make_volume(seed=9).array + 1000.0
    late[6:] += 40000.0
    write_ct_series(make_volume(seed=9).with_array(late), tmp_path / "late", rescale=(1.0, 0.0))
    for name, dtype in (("integral", np.int16), ("fractional", np.float32), ("late", np.float32)):
        ref = only_series(tmp_path / name)
        plain, stored = read_series(ref).volume.array, read_series(ref, as_stored=True).volume.array
        assert plain.dtype == np.float32 and stored.dtype == dtype, name
        np.testing.assert_array_equal(stored, plain)


def test_spacing_comes_from_positions_not_slice_thickness(tmp_path):
    truth = make_volume(seed=4)
    write_ct_series(truth, tmp_path, study={"SliceThickness": "2.5", "SpacingBetweenSlices": "2.5"})
    assert_same_grid(read_series(only_series(tmp_path)).volume, truth)


def test_left_handed_direction_reads_back_as_the_same_physical_voxels(tmp_path):
    flip = OBLIQUE.copy()
    flip[:, 2] *= -1  # k = -(i x j)
    truth = make_volume(seed=5, direction=flip)
    write_ct_series(truth, tmp_path)
    volume = read_series(only_series(tmp_path)).volume
    np.testing.assert_allclose(volume.direction[:, 2], -flip[:, 2], atol=1e-9)
    np.testing.assert_array_equal(volume.array, truth.array[::-1])
    corner = (SHAPE[2] - 1, SHAPE[1] - 1, 0)  # voxel (i, j, k=0) of the read volume
    np.testing.assert_allclose(volume.index_to_lps(corner),
                               truth.index_to_lps((corner[0], corner[1], SHAPE[0] - 1)), atol=1e-9)


def test_enhanced_frames_out_of_order_are_sorted_by_position(tmp_path):
    truth = make_volume(seed=6)
    path = write_ct_series(truth, tmp_path, enhanced=True)[0]
    ds = pydicom.dcmread(path)
    permutation = np.random.default_rng(0).permutation(SHAPE[0])
    frames = ds.pixel_array[permutation]
    ds.PerFrameFunctionalGroupsSequence = pydicom.Sequence(
        [ds.PerFrameFunctionalGroupsSequence[p] for p in permutation])
    ds.PixelData = np.ascontiguousarray(frames, dtype="<i2").tobytes()
    ds.save_as(path)
    volume = read_series(only_series(tmp_path)).volume
    assert_same_grid(volume, truth)
    np.testing.assert_array_equal(volume.array, truth.array)


@pytest.mark.parametrize("spacing_element", ["SpacingBetweenSlices", "GridFrameOffsetVector"])
def test_classic_multiframe_file(tmp_path, spacing_element):
    truth = make_volume(seed=7)
    paths = write_ct_series(truth, tmp_path / "slices")
    ds = pydicom.dcmread(paths[0])
    ds.NumberOfFrames = SHAPE[0]
    ds.PixelData = np.stack([pydicom.dcmread(p).pixel_array for p in paths]).astype("<i2").tobytes()
    del ds.SpacingBetweenSlices
    if spacing_element == "SpacingBetweenSlices":
        ds.SpacingBetweenSlices = str(SPACING[2])
    else:
        ds.SliceThickness = "9.9"  # must not be used when frame offsets are given
        ds.GridFrameOffsetVector = [f"{k * SPACING[2]:.4f}" for k in range(SHAPE[0])]
    (tmp_path / "multiframe").mkdir()
    ds.save_as(tmp_path / "multiframe" / "volume.dcm")
    series = read_series(only_series(tmp_path / "multiframe"))
    assert_same_grid(series.volume, truth, atol=1e-9)
    np.testing.assert_array_equal(series.volume.array, truth.array)
    assert series.params["slice_spacing_from"] == [spacing_element]


def test_enhanced_per_frame_rescale(tmp_path):
    path = write_ct_series(make_volume(seed=21), tmp_path, enhanced=True)[0]
    ds = pydicom.dcmread(path)
    stored = ds.pixel_array.astype(np.int32)
    stored -= stored % 2  # even values, so that odd frames can hold them halved with slope 2
    expected = (stored - 1024).astype(np.float32)
    for k, frame in enumerate(ds.PerFrameFunctionalGroupsSequence):
        slope = 2 if k % 2 else 1
        stored[k] //= slope
        item = pydicom.Dataset()
        item.RescaleSlope, item.RescaleIntercept, item.RescaleType = str(slope), "-1024", "HU"
        frame.PixelValueTransformationSequence = pydicom.Sequence([item])
    ds.PixelData = stored.astype("<i2").tobytes()
    ds.save_as(path)
    np.testing.assert_array_equal(read_series(only_series(tmp_path)).volume.array, expected)


# ---------------------------------------------------------------------------------------------
# Discovery in a messy folder
# ---------------------------------------------------------------------------------------------

def test_messy_folder_shuffled_nested_noext_with_scouts(tmp_path):
    truth = make_volume(seed=8)
    study_uid, series_uid = generate_uid(), generate_uid()
    staging = tmp_path / "staging"
    paths = write_ct_series(truth, staging / "main", file_naming="uid", series_uid=series_uid,
                            study_uid=study_uid, series_description="jaw")
    # A localizer series beside it, and an orientation-outlier scout inside the same series.
    scout = make_volume(seed=9, shape=(1, 32, 36), direction=rotation(np.pi / 2, 0, 0))
    paths += write_ct_series(scout, staging / "scout", study_uid=study_uid, series_description="scout",
                             study={"ImageType": ["ORIGINAL", "PRIMARY", "LOCALIZER"]})
    paths += write_ct_series(scout, staging / "outlier", study_uid=study_uid, series_uid=series_uid,
                             series_description="jaw")
    # InstanceNumber must not be used: give the slices a misleading order.
    for n, p in enumerate(paths[:SHAPE[0]]):
        edit(p, InstanceNumber=int((n * 7) % SHAPE[0]) + 1)
    rng = np.random.default_rng(1)
    scan = tmp_path / "scan"
    for n, index in enumerate(rng.permutation(len(paths))):
        target = scan / f"d{n % 3}" / f"e{n % 2}" / f"{rng.integers(1e9):x}{n}"
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(paths[index], target)
    (scan / "notes.txt").write_text("not DICOM")
    (scan / "d0" / "IMG0001.dcm").write_bytes(b"\x00" * 200)  # .dcm name, not DICOM content
    (scan / "d1" / "table.csv").write_text("a,b\n1,2\n")
    shutil.rmtree(staging)

    ticks = []
    refs = discover_series([scan, scan / "d0"], progress=lambda done, total: ticks.append((done, total)))
    assert [r.description for r in refs] == ["jaw"]
    ref = refs[0]
    assert ticks[-1][0] == ticks[-1][1] == len(paths) + 3  # overlapping arguments counted once
    assert len(ref.files) == SHAPE[0] and len(ref.dropped) == 1 and "orientation outlier" in ref.dropped[0]
    volume = read_series(ref).volume
    assert_same_grid(volume, truth)
    np.testing.assert_array_equal(volume.array, truth.array)
    assert volume.header["n_localizers_dropped"] == 1


def test_raw_dataset_without_preamble_is_found_by_content(tmp_path):
    truth = make_volume(seed=17)
    for path in write_ct_series(truth, tmp_path, file_naming="noext"):
        ds = pydicom.dcmread(path)
        del ds.file_meta
        ds.preamble = None
        pydicom.dcmwrite(path, ds, implicit_vr=True, little_endian=True)  # no 'DICM', no meta
    assert path.read_bytes()[128:132] != b"DICM"
    volume = read_series(only_series(tmp_path)).volume
    assert_same_grid(volume, truth)
    np.testing.assert_array_equal(volume.array, truth.array)
    assert volume.header["TransferSyntax"] == "Implicit VR Little Endian"


def test_discovery_reads_headers_only(tmp_path, monkeypatch):
    write_ct_series(make_volume(seed=20), tmp_path / "c")
    write_ct_series(make_volume(seed=20), tmp_path / "e", enhanced=True)
    calls = []
    real_dcmread = pydicom.dcmread

    def header_only_dcmread(path, *args, **kwargs):
        calls.append(kwargs)
        assert kwargs.get("stop_before_pixels") and kwargs.get("specific_tags")
        return real_dcmread(path, *args, **kwargs)

    monkeypatch.setattr(dicom_reader.pydicom, "dcmread", header_only_dcmread)
    monkeypatch.setattr(dicom_reader, "iter_pixels", None)  # any pixel access would fail
    refs = discover_series(tmp_path)
    assert [r.n_frames for r in refs] == [SHAPE[0], SHAPE[0]] and len(calls) == SHAPE[0] + 1


def test_demographics_go_to_subject_tags_only(tmp_path):
    phi = {"PatientName": "Fakename^Alice", "PatientID": "PID-778899", "PatientBirthDate": "19800102",
           "PatientAge": "045Y", "PatientSex": "F", "EthnicGroup": "asian",
           "PatientComments": "post repair", "InstitutionName": "Fake Dental Clinic",
           "OperatorsName": "Op^Bob", "BodyPartExamined": "JAW"}
    write_ct_series(make_volume(seed=10), tmp_path, patient=phi, study={"KVP": "90"})
    series = read_series(only_series(tmp_path))
    for keyword, value in phi.items():
        if keyword != "BodyPartExamined":
            assert series.subject_tags[keyword] == value
    for facts in (series.header, series.volume.header):
        text = repr(facts)
        for keyword in ("PatientName", "PatientID", "PatientBirthDate", "InstitutionName",
                        "OperatorsName"):
            assert phi[keyword] not in text
        assert facts["BodyPartExamined"] == "JAW" and facts["KVP"] == 90.0 and facts["Modality"] == "CT"
    assert series.header["SeriesInstanceUID"] and series.header["StudyInstanceUID"]
    # the volume that every later stage receives carries no instance UID at all
    uids = [v for k, v in series.header.items() if k.endswith("UID") and k != "SOPClassUID"]
    assert uids and not any(uid in repr(series.volume.header) for uid in uids)


# ---------------------------------------------------------------------------------------------
# Rejections: each gives its reason, the other series still read
# ---------------------------------------------------------------------------------------------

def _tilt(orientation, degrees):
    row, col = np.array(orientation[:3], float), np.array(orientation[3:], float)
    r = rotation(0, 0, np.radians(degrees))
    return [f"{v:.10f}" for v in np.concatenate([r @ row, r @ col])]


def test_each_rejection_names_its_series_and_the_others_still_read(tmp_path, monkeypatch):
    truth = make_volume(seed=11)
    write_ct_series(truth, tmp_path / "good", series_description="good")
    write_ct_series(truth, tmp_path / "mr", series_description="mr", study={"Modality": "MR"})

    paths = write_ct_series(truth, tmp_path / "missing", series_description="missing")
    paths[5].unlink()

    paths = write_ct_series(truth, tmp_path / "dup", series_description="dup")
    shutil.copy(paths[4], tmp_path / "dup" / "copy")
    edit(tmp_path / "dup" / "copy", SOPInstanceUID=generate_uid())

    paths = write_ct_series(truth, tmp_path / "spacing", series_description="spacing")
    edit(paths[6], PixelSpacing=["0.4", "0.4"])

    paths = write_ct_series(truth, tmp_path / "tilt", series_description="tilt")
    edit(paths[6], ImageOrientationPatient=_tilt(pydicom.dcmread(paths[6]).ImageOrientationPatient, 2.0))

    paths = write_ct_series(truth, tmp_path / "uneven", series_description="uneven")
    for p in paths[7:]:
        ds = pydicom.dcmread(p)
        shifted = np.array(ds.ImagePositionPatient, float) + 0.1 * SPACING[2] * OBLIQUE[:, 2]
        edit(p, ImagePositionPatient=[f"{v:.10f}" for v in shifted])

    paths = write_ct_series(truth, tmp_path / "truncated", series_description="truncated")
    data = paths[3].read_bytes()
    paths[3].write_bytes(data[: len(data) // 2])

    path = write_ct_series(truth, tmp_path / "huge", series_description="huge", enhanced=True)[0]
    edit(path, NumberOfFrames=100000, Rows=4096, Columns=4096)

    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "x").write_bytes(b"\0" * 128 + b"DICM" + b"\xff" * 64)

    expected = {
        "mr": "modality MR is not CT",
        "missing": "missing slices",
        "dup": "duplicate slices",
        "spacing": "inconsistent pixel size",
        "tilt": "inconsistent orientation",
        "uneven": "non-uniform slice spacing",
        "truncated": "truncated or unreadable file",
        "huge": "too large",
    }
    refs = discover_series(tmp_path)
    by_name = {r.description: r for r in refs if r.series_uid}
    assert sorted(by_name) == sorted([*expected, "good"])
    orphans = [r for r in refs if r.series_uid is None]
    assert len(orphans) == 1 and "unreadable DICOM header" in orphans[0].problems[0]
    with pytest.raises(SeriesRejected, match="unreadable DICOM header"):
        read_series(orphans[0]).volume

    pixel_reads = []
    real_iter_pixels = dicom_reader.iter_pixels

    def recording_iter_pixels(path, *args, **kwargs):
        pixel_reads.append(str(path))
        return real_iter_pixels(path, *args, **kwargs)

    monkeypatch.setattr(dicom_reader, "iter_pixels", recording_iter_pixels)
    for name, reason in expected.items():
        with pytest.raises(SeriesRejected) as excinfo:
            read_series(by_name[name]).volume
        message = str(excinfo.value)
        assert f"'{name}'" in message and reason in message and "\n" not in message, message
        if name == "huge":  # rejected from the headers, before any pixel data is read
            assert not [c for c in pixel_reads if "huge" in c]
    volume = read_series(by_name["good"]).volume
    assert len([c for c in pixel_reads if "good" in c]) == SHAPE[0]
    assert_same_grid(volume, truth)
    np.testing.assert_array_equal(volume.array, truth.array)


def test_stacks_in_two_orientations_under_one_uid_become_two_parts(tmp_path):
    axial = make_volume(seed=14)
    coronal = make_volume(seed=15, shape=(5, 32, 36), direction=rotation(np.pi / 2, 0, 0))
    uid = generate_uid()
    write_ct_series(axial, tmp_path / "a", series_uid=uid, series_description="mpr")
    write_ct_series(coronal, tmp_path / "c", series_uid=uid, series_description="mpr")
    refs = discover_series(tmp_path)
    assert [(r.part, len(r.files)) for r in refs] == [(1, SHAPE[0]), (2, 5)]
    assert len({r.key for r in refs}) == 2
    for ref, truth in zip(refs, (axial, coronal)):
        series = read_series(ref)
        assert_same_grid(series.volume, truth)
        np.testing.assert_array_equal(series.volume.array, truth.array)
        assert series.header["series_key"] == ref.key


def test_transfer_syntax_without_decoder_is_rejected_before_decoding(tmp_path):
    for path in write_ct_series(make_volume(seed=16), tmp_path, series_description="jpegls"):
        ds = pydicom.dcmread(path)
        ds.PixelData = pydicom.encaps.encapsulate([b"\xff\xd8\xff\xf7" + b"\0" * 64])
        ds["PixelData"].VR = "OB"
        ds.file_meta.TransferSyntaxUID = pydicom.uid.JPEGLSLossless
        ds.save_as(path)
    ref = only_series(tmp_path)
    if pydicom.pixels.get_decoder(pydicom.uid.JPEGLSLossless).is_available:
        reason = "truncated or unreadable file"
    else:
        reason = "no installed decoder for transfer syntax JPEG-LS Lossless"
    with pytest.raises(SeriesRejected, match=reason):
        read_series(ref).volume


def test_size_limit_is_configurable(tmp_path):
    write_ct_series(make_volume(seed=12), tmp_path, series_description="small")
    ref = only_series(tmp_path)
    with pytest.raises(SeriesRejected, match="too large: headers declare 13,824 voxels") as excinfo:
        read_series(ref, max_voxels=10_000).volume
    copy = pickle.loads(pickle.dumps(excinfo.value))  # crosses process pools intact
    assert str(copy) == str(excinfo.value) and copy.reason == excinfo.value.reason
    assert read_series(ref, max_voxels=12 * 32 * 36).volume.shape == SHAPE


@pytest.mark.parametrize("cut", [200, 700, 1500])
def test_header_truncated_file_is_reported_not_skipped(tmp_path, cut):
    truth = make_volume(seed=13)
    paths = write_ct_series(truth, tmp_path / "cut", series_description="cut")
    paths[2].write_bytes(paths[2].read_bytes()[:cut])
    write_ct_series(truth, tmp_path / "fine", series_description="fine")
    outcomes = {}
    for ref in discover_series(tmp_path):
        try:
            read_series(ref).volume
            outcomes[ref.description] = "ok"
        except SeriesRejected as exc:
            outcomes[ref.description or "orphan"] = str(exc)
    assert outcomes.pop("fine") == "ok"
    assert outcomes and all(v != "ok" for v in outcomes.values())  # the cut file is never silent
    # a file cut inside its header is no longer DICOM: the series then lacks a slice
    assert any(paths[2].name in v or "missing slices" in v for v in outcomes.values()), outcomes


@pytest.mark.parametrize("enhanced", [False, True], ids=["classic", "enhanced"])
def test_damaged_headers_give_a_volume_or_a_rejection_never_a_crash(tmp_path, enhanced):
    truth = make_volume(seed=18, shape=(4, 32, 36))
    source = write_ct_series(truth, tmp_path / "source", enhanced=enhanced)
    outcomes = {"read": 0, "rejected": 0}
    for seed in range(40):
        rng = np.random.default_rng(seed)
        folder = tmp_path / f"damaged{seed}"
        shutil.copytree(tmp_path / "source", folder)
        victim = folder / source[rng.integers(len(source))].name
        data = bytearray(victim.read_bytes())
        header_end = 2000 if not enhanced else 6000
        for _ in range(rng.integers(1, 6)):
            data[rng.integers(0, header_end)] = rng.integers(0, 256)
        if rng.random() < 0.3:
            data = data[: rng.integers(0, len(data))]
        victim.write_bytes(bytes(data))
        refs = discover_series(folder)
        for ref in refs:
            try:
                volume = read_series(ref).volume
                if volume.shape == truth.shape:
                    # a changed position, spacing or orientation in one file disagrees with the
                    # other slices: a series that reads whole has the true geometry
                    assert_same_grid(volume, truth, atol=1e-6)
                else:  # the damaged file left the series: it is reported on its own, unless
                    # it is no longer recognisable as DICOM at all (cut before its 'DICM' magic)
                    assert len(refs) > 1 or bytes(data[128:132]) != b"DICM", (seed, volume.shape)
                outcomes["read"] += 1
            except SeriesRejected as exc:
                assert "\n" not in str(exc)
                outcomes["rejected"] += 1
        shutil.rmtree(folder)
    assert outcomes["rejected"] >= 10, outcomes


# ---------------------------------------------------------------------------------------------
# Writer input checks
# ---------------------------------------------------------------------------------------------

def test_writer_rejects_bad_input(tmp_path):
    volume = make_volume()
    with pytest.raises(ValueError, match="outside int16 and uint16"):
        write_ct_series(volume.with_array(volume.array * 100), tmp_path)
    with_nan = volume.array.copy()
    with_nan[3, 4, 5] = np.nan
    with pytest.raises(ValueError, match="NaN or infinite"):
        write_ct_series(volume.with_array(with_nan), tmp_path)
    with pytest.raises(ValueError, match="orthonormal"):
        write_ct_series(Volume(volume.array, SPACING, (0, 0, 0), np.diag([1.0, 2.0, 1.0])), tmp_path)
    with pytest.raises(ValueError, match="not a DICOM keyword"):
        write_ct_series(volume, tmp_path, patient={"PatientNickname": "x"})
    with pytest.raises(ValueError, match="at least 32x32"):
        write_ct_series(make_volume(shape=(4, 20, 24)), tmp_path, transfer_syntax="jpeg2000")
    with pytest.raises(ValueError, match="transfer_syntax"):
        write_ct_series(volume, tmp_path, transfer_syntax="jpegls")
    assert not list(tmp_path.iterdir())  # every check runs before the first file is written


def test_supported_transfer_syntaxes_include_rle_and_jpeg2000():
    supported = supported_transfer_syntaxes()
    assert "RLE Lossless" in supported
    assert "JPEG 2000 Image Compression (Lossless Only)" in supported
    assert "Explicit VR Little Endian" in supported


# ---------------------------------------------------------------------------------------------
# Odd files of real archives: one short line each, the full detail kept
# ---------------------------------------------------------------------------------------------

def test_bits_stored_12_with_values_above_4095_is_not_masked(tmp_path):
    """Scanners write BitsStored 12 yet store values above 4095 (bone, enamel, metal): every
    stored value must come back as stored, not masked to 12 bits."""
    gray = np.random.default_rng(4).integers(0, 4869, SHAPE).astype(np.float32)
    gray.flat[0] = 4868.0
    paths = write_ct_series(make_volume().with_array(gray), tmp_path, rescale=(1.0, 0.0))
    for path in paths:
        edit(path, BitsStored=12, HighBit=11)
    assert pydicom.dcmread(paths[0], stop_before_pixels=True).BitsStored == 12
    np.testing.assert_array_equal(read_series(only_series(tmp_path)).volume.array, gray)


def _image_header_only(path, series_uid, **keywords):
    """A CT Image Storage file with a series but no pixel data at all (archives hold such)."""
    ds = pydicom.Dataset()
    ds.SOPClassUID = pydicom.uid.CTImageStorage
    ds.SOPInstanceUID = generate_uid()
    ds.SeriesInstanceUID = series_uid
    ds.StudyInstanceUID = "1.2.3"
    ds.Modality = "CT"
    for keyword, value in keywords.items():
        setattr(ds, keyword, value)
    ds.file_meta = pydicom.dataset.FileMetaDataset()
    ds.file_meta.MediaStorageSOPClassUID = ds.SOPClassUID
    ds.file_meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
    ds.file_meta.TransferSyntaxUID = pydicom.uid.ExplicitVRLittleEndian
    ds.save_as(path, enforce_file_format=True)


def test_series_without_pixel_data_is_one_short_line_with_every_file_in_the_detail(tmp_path):
    uid = generate_uid()
    (tmp_path / "nopixels").mkdir()
    for n in range(50):
        _image_header_only(tmp_path / "nopixels" / f"IM{n:04d}", uid)
    ref = only_series(tmp_path)
    with pytest.raises(SeriesRejected) as caught:
        read_series(ref)
    assert caught.value.reason == "50 files: has no pixel data (no Rows/Columns)"
    assert len(str(caught.value)) <= 200
    assert len(caught.value.detail) == 50 and caught.value.detail[0].startswith("IM0000 has no pixel")


def test_other_modalities_say_so_even_without_ct_geometry(tmp_path):
    """A radiograph (CR) has no ImagePositionPatient: the reason is its modality, not the tag."""
    (tmp_path / "cr").mkdir()
    _image_header_only(tmp_path / "cr" / "6154", generate_uid(), Modality="CR", Rows=4, Columns=4)
    with pytest.raises(SeriesRejected, match="modality CR is not CT"):
        read_series(only_series(tmp_path))


def test_several_series_of_one_folder_are_named_apart_and_logged_in_full(tmp_path):
    from dentdb.pipeline import INGEST_LOG, ingest

    folder = tmp_path / "scans" / "mr"
    for number, description in ((3, "T1 axial"), (4, "T2 axial"), (5, "FLAIR")):
        write_ct_series(make_volume(seed=number), folder / str(number),
                        patient={"Modality": "MR", "SeriesNumber": number},
                        series_description=description)
        for path in (folder / str(number)).iterdir():  # all three series in one folder
            path.rename(folder / f"{number}_{path.name}")
        (folder / str(number)).rmdir()
    uid = generate_uid()
    (tmp_path / "scans" / "broken").mkdir()
    for n in range(30):
        _image_header_only(tmp_path / "scans" / "broken" / f"IM{n:04d}", uid)
    summary = ingest(tmp_path / "scans", tmp_path / "db", segment=False, progress=False)
    names = sorted(s for s, _ in summary.rejected)
    assert names == ["broken", "mr series 3 'T1 axial'", "mr series 4 'T2 axial'",
                     "mr series 5 'FLAIR'"], names
    assert all(len(f"{s}: {r}") <= 200 for s, r in summary.rejected)
    assert dict(summary.rejected)["broken"] == "read failed: 30 files: has no pixel data (no Rows/Columns)"
    assert len(summary.problems["broken"]) == 30
    log = (tmp_path / "db" / INGEST_LOG).read_text()
    assert log.count("has no pixel data") == 31 and "modality MR is not CT" in log
    detail = summary.to_dict()["records"]["rejected"]
    assert [len(r["problems"]) for r in detail if r["series"] == "broken"] == [30]
