"""Property-based fuzzing of the readers: whatever the input, the outcome is a result or one of
dentdb's documented errors with a one-line message, never a traceback of another kind, never a
hang. A short run here (a few dozen examples each, time-boxed); ``scripts/fuzz/run_fuzz.py`` runs
the same properties with many more examples and counts the distinct errors."""
from __future__ import annotations

import io
import json
import os
import random
import re
import xml.etree.ElementTree as ET

import numpy as np
import pydicom
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from dentdb.dicom import SeriesRejected, discover_series, read_series  # noqa: E402
from dentdb.dicom_write import write_ct_series  # noqa: E402
from dentdb.manifest import read_manifest  # noqa: E402
from dentdb.metadata import ManifestError  # noqa: E402
from dentdb.query import FilterError, compile_filter  # noqa: E402
from dentdb.volume import Volume  # noqa: E402

#: Examples per property in the default run (scripts/fuzz/run_fuzz.py raises it and varies the
#: seed); every input tried and every error seen are appended to DENTDB_FUZZ_LOG when it is set.
EXAMPLES = int(os.environ.get("DENTDB_FUZZ_EXAMPLES", "40"))
FUZZ_LOG = os.environ.get("DENTDB_FUZZ_LOG")
FUZZ = settings(max_examples=EXAMPLES, deadline=2000, database=None,
                derandomize=not os.environ.get("DENTDB_FUZZ_SEED"),
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])


def one_line(exc: BaseException | None, reader: str = "") -> bool:
    """Whether a reader's error is one documented line; logs the outcome for the fuzz script."""
    if FUZZ_LOG:
        kind = "ok" if exc is None else type(exc).__name__
        message = "" if exc is None else re.sub(r"\d+", "N", str(exc).split(": ")[-1])[:120]
        with open(FUZZ_LOG, "a", encoding="utf-8") as fh:
            fh.write(json.dumps({"reader": reader, "kind": kind, "message": message}) + "\n")
    if exc is None:
        return True
    text = str(exc)
    return bool(text) and "\n" not in text and len(text) < 2000


# ---- the filter language ------------------------------------------------------------------

FILTER_WORDS = ["age", "gender", "race", "repair", "jaw", "tooth_type", "n_teeth", "qc", "and",
                "or", "not", "in", "==", "!=", "<=", ">=", "<", ">", "(", ")", "[", "]", ",",
                '"F"', '"pre"', "18", "3.5", "-1", '"x', "'", "\\", "true", "null", "nan"]


@FUZZ
@given(st.one_of(st.text(max_size=80),
                 st.lists(st.sampled_from(FILTER_WORDS), max_size=14).map(" ".join)))
def test_filter_language_compiles_or_says_why(text):
    try:
        compile_filter(text)
    except FilterError as exc:
        assert one_line(exc, "filter"), repr(str(exc))
    else:
        one_line(None, "filter")


# ---- the manifest ---------------------------------------------------------------------------

MANIFEST_CELLS = ["", "x", "a/b", "F", "M", "pre", "post", "upper", "lower", "034Y", "-3", "1e9",
                  "nan", "teeth_on_wax", "mandibular_molar", "mandibular_molar;canine", '"', ",",
                  "1.2.840.1", "\u00e9\u00e8", "\x00"]
MANIFEST_COLUMNS = ["folder", "series_uid", "subject", "age", "gender", "race", "repair", "jaw",
                    "specimen_kind", "tooth_types", "agee", ""]


@FUZZ
@given(columns=st.lists(st.sampled_from(MANIFEST_COLUMNS), min_size=0, max_size=6),
       cells=st.lists(st.lists(st.sampled_from(MANIFEST_CELLS), max_size=7), max_size=4),
       as_json=st.booleans(), raw=st.binary(max_size=60))
def test_manifest_reads_or_names_the_row_and_field(tmp_path, columns, cells, as_json, raw):
    if as_json:
        rows = [dict(zip(columns, row)) for row in cells]
        path = tmp_path / "manifest.json"
        path.write_bytes(json.dumps(rows).encode() + raw[:4])
    else:
        path = tmp_path / "manifest.csv"
        text = "\n".join([",".join(columns)] + [",".join(row) for row in cells])
        path.write_bytes(text.encode("utf-8", "surrogatepass") + raw)
    try:
        read_manifest(path)
    except ManifestError as exc:
        assert one_line(exc, "manifest") and "manifest" in str(exc), repr(str(exc))
    else:
        one_line(None, "manifest")


# ---- DICOM: mutated headers and truncated pixel data ------------------------------------------

@pytest.fixture(scope="module")
def series_bytes(tmp_path_factory):
    """A small CT series (4 slices) as bytes per file."""
    folder = tmp_path_factory.mktemp("fuzz_series")
    rng = np.random.default_rng(3)
    volume = Volume(rng.integers(-1000, 2000, (4, 8, 9)).astype(np.float32), (0.3, 0.3, 0.4))
    paths = write_ct_series(volume, folder)
    return [p.read_bytes() for p in paths]


MUTABLE = ["ImagePositionPatient", "ImageOrientationPatient", "PixelSpacing", "Rows", "Columns",
           "BitsAllocated", "BitsStored", "PixelRepresentation", "RescaleSlope", "RescaleIntercept",
           "SamplesPerPixel", "Modality", "SeriesInstanceUID", "NumberOfFrames", "SliceThickness",
           "PhotometricInterpretation"]
VALUES = [None, "", "0", "-1", "1\\0\\0\\0\\1\\0", "abc", "1e308", "nan", "2", "16", "7",
          "0.3\\0.3", "CR", "1.2.3", "65536"]


@settings(parent=FUZZ, deadline=20000)  # a header declaring 65536 frames takes seconds to refuse
@given(edits=st.lists(st.tuples(st.integers(0, 3), st.sampled_from(MUTABLE), st.sampled_from(VALUES)),
                      max_size=4),
       cut=st.one_of(st.none(), st.tuples(st.integers(0, 3), st.floats(0.0, 1.0))))
def test_dicom_reader_gives_a_volume_or_a_rejection(tmp_path, series_bytes, edits, cut):
    files = list(series_bytes)
    for index, keyword, value in edits:
        ds = pydicom.dcmread(io.BytesIO(files[index]), force=True)
        if value is None:
            if keyword in ds:
                delattr(ds, keyword)
        else:
            try:
                setattr(ds, keyword, value)
            except (ValueError, TypeError, OverflowError):
                continue  # pydicom refuses to write such a value: nothing to read back
        out = io.BytesIO()
        try:
            ds.save_as(out)
        except Exception:  # noqa: BLE001 - an unwritable mutation is no reader input
            continue
        files[index] = out.getvalue()
    if cut is not None:
        index, fraction = cut
        files[index] = files[index][:int(len(files[index]) * fraction)]
    folder = tmp_path / "series"
    folder.mkdir(exist_ok=True)
    for old in folder.iterdir():
        old.unlink()
    for n, data in enumerate(files):
        (folder / f"IM{n}").write_bytes(data)
    for ref in discover_series(folder):
        try:
            volume = read_series(ref).volume
        except SeriesRejected as exc:
            assert one_line(exc, "dicom"), repr(str(exc))
            continue
        one_line(None, "dicom")
        assert volume.array.ndim == 3 and np.all(np.isfinite(volume.array))


# ---- FEBio decks ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def feb_text(tmp_path_factory):
    fea_febio = pytest.importorskip("fea.febio")
    from fea.model import FEModel, FixedBC, Material, NodalLoad, Part
    from fea.tetmesh import structured_box

    nodes, tets = structured_box((2.0, 1.0, 1.0), (2, 1, 1))
    model = FEModel(nodes=nodes, materials=[Material("m", 1000.0, 0.3)],
                    parts=[Part("p", "m", "tet4", tets)],
                    node_sets={"base": np.flatnonzero(np.isclose(nodes[:, 0], 0.0)),
                               "tip": np.array([len(nodes) - 1])},
                    fixed=[FixedBC("fix", "base")],
                    nodal_loads=[NodalLoad("poke", "tip", np.array([0.0, 0.0, -0.1]))])
    path = tmp_path_factory.mktemp("fuzz_feb") / "deck.feb"
    fea_febio.write_feb(model, path)
    return path.read_text(encoding="ISO-8859-1")


@FUZZ
@given(seed=st.integers(0, 2**32 - 1), n_edits=st.integers(1, 4))
def test_feb_reader_reads_or_names_the_tag(tmp_path, feb_text, seed, n_edits):
    from fea.febio import FebFormatError, read_feb
    from fea.model import InvalidModel

    rng = random.Random(seed)
    root = ET.fromstring(feb_text)
    elements = list(root.iter())
    for _ in range(n_edits):
        el = rng.choice(elements)
        action = rng.choice(["drop", "rename", "attr", "text", "truncate"])
        parent = next((p for p in root.iter() if el in list(p)), None)
        if action == "drop" and parent is not None:
            parent.remove(el)
        elif action == "rename":
            el.tag = rng.choice(["Nodes", "Elements", "foo", "Material", "node", "elem"])
        elif action == "attr" and el.attrib:
            key = rng.choice(sorted(el.attrib))
            el.set(key, rng.choice(["", "-1", "x", "999999", "1,2"]))
        elif action == "text":
            el.text = rng.choice(["", "nan", "1,2", "a,b,c", "1e400", "-5"])
    text = ET.tostring(root, encoding="unicode")
    if rng.random() < 0.2:
        text = text[:rng.randrange(len(text))]
    path = tmp_path / "mutated.feb"
    path.write_text(text, encoding="ISO-8859-1", errors="replace")
    try:
        read_feb(path)
    except (FebFormatError, InvalidModel) as exc:
        assert one_line(exc, "feb") and "mutated.feb" in str(exc), repr(str(exc))
    else:
        one_line(None, "feb")
