"""The dentdb command line: one exit-status scheme, record prefixes, --out, info's counts, the
render legend and scale bar, and the 3D Slicer colour tables written by export."""
from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk
from click.testing import CliRunner
from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

import dentdb.store as store
from dentdb import labels as L
from dentdb.cli import cli
from dentdb.render import LABEL_COLOURS, record_figure, scale_bar_length

from support import make_content


@pytest.fixture()
def db(tmp_path):
    """Three records: two share the prefix 'ab12', one has nothing to export."""
    db = store.open(tmp_path / "db")
    db.write_record(make_content("ab1200000000000a", seed=1))
    second = make_content("ab1211111111111b", seed=2)
    second.meta["tooth_types"] = ["mandibular_molar"]
    second.teeth = [{"index": 1, "tooth_type": "mandibular_molar"},
                    {"index": 2, "tooth_type": "mandibular_premolar"}]
    db.write_record(second)
    empty = make_content("cd3400000000000c", seed=3)
    empty.volume = empty.labels = empty.instances = None
    empty.meshes = {}
    empty.meta.pop("tooth_types")
    db.write_record(empty)
    return db


def run(*args):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    assert "Traceback" not in result.output, result.output
    return result


def test_one_exit_status_scheme_for_every_command(db, tmp_path):
    scheme = "Exit status: 0 ok, 1 some work failed, 2 bad arguments or input, 3 database busy"
    for command in ([], ["ingest"], ["query"], ["info"], ["export"], ["share"], ["verify"],
                    ["key", "export"], ["key", "import"]):
        assert scheme in " ".join(run(*command, "--help").stdout.split()), command
    missing = tmp_path / "nowhere"
    bad_input = [
        (("query", "--db", db.root, 'gendr == "F"'), "unknown field 'gendr'"),
        (("query", "--db", db.root, "--columns", "nope"), "unknown column"),
        (("info", "--db", missing), "no dentdb database"),
        (("info", "--db", db.root, "zz"), "no record 'zz'"),
        (("info", "--db", db.root, "ab12"), "ambiguous"),
        (("export", "--db", db.root, "zz", "--out", tmp_path / "x"), "no record 'zz'"),
        (("render", "--db", db.root, "cd34", "--out", tmp_path / "x.png"), "has no volume"),
        (("share", "--db", db.root, "--out", tmp_path / "r.zip", "age >"), "filter"),
        (("verify", db.root / "dentdb.json"), "not a dentdb release"),
        (("ingest", tmp_path, "--db", db.root / "dentdb.json"), "is a file"),
        (("key", "export", "--db", missing, "--out", tmp_path / "k"), "no dentdb database"),
    ]
    for args, message in bad_input:
        result = run(*args)
        assert result.exit_code == 2 and message in result.stderr, (args, result.output)
        assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert run("query", "--db", db.root, "--no-such-option").exit_code == 2
    # Some work failed: the record has nothing to export.
    result = run("export", "--db", db.root, "cd34", "--out", tmp_path / "empty")
    assert result.exit_code == 1 and "nothing" not in result.stdout and "no volume" in result.stderr
    # Busy: another process writes.
    with db.lock():
        result = run("key", "export", "--db", db.root, "--out", tmp_path / "k", "--keep")
    assert result.exit_code == 3 and "another process" in result.stderr
    assert not (tmp_path / "k").exists()


def test_record_prefixes_and_query_out(db, tmp_path):
    assert db.record("cd3").record_id == "cd3400000000000c"
    assert db.record("ab1211111111111b").record_id == "ab1211111111111b"
    with pytest.raises(KeyError, match="ambiguous"):
        db.record("ab12")
    with pytest.raises(KeyError, match="no record 'ef'"):
        db.record("ef")
    out = tmp_path / "rows.csv"
    result = run("query", "--db", db.root, "--format", "csv", "--out", out)
    assert result.exit_code == 0 and result.stdout == "" and "3 record(s)" in result.stderr
    assert out.read_text() == run("query", "--db", db.root, "--format", "csv").stdout


def test_info_counts_records_and_teeth_apart(db):
    result = run("info", "--db", db.root)
    assert result.exit_code == 0 and "3 records" in result.stdout
    assert "records by:" in result.stdout and "gender: F 3" in result.stdout
    # Record 1 lists a molar and a premolar, record 2 a molar: 3 teeth in 2 records.
    assert ("teeth by type (3 teeth in 2 records): mandibular_molar 2, mandibular_premolar 1"
            in result.stdout)


def test_render_shows_a_label_legend_and_mm_scale_bars(db):
    rec = db.record("ab1200")
    labels = rec.labels()
    fig = record_figure(rec.volume(), labels, {n: rec.mesh(n) for n in rec.mesh_names()})
    legend = fig.legends[0]
    names = [t.get_text() for t in legend.get_texts()]
    # One entry per tissue shown, in code order, in the overlay's colour; no background.
    codes = [L.CODES[n] for n in names]
    assert codes == sorted(codes) and L.BACKGROUND not in codes
    assert set(codes) <= set(np.unique(labels).tolist()) and len(codes) >= 3
    for code, patch in zip(codes, legend.get_patches()):
        np.testing.assert_allclose(patch.get_facecolor()[:3], LABEL_COLOURS[code][:3])
    bars = [a for ax in fig.axes[:2] for a in ax.artists if isinstance(a, AnchoredSizeBar)]
    assert len(bars) == 2 and all(b.txt_label.get_text().endswith(" mm") for b in bars)
    assert [scale_bar_length(x) for x in (1.0, 9.0, 45.0, 100.0)] == [0.5, 2, 10, 20]


def test_export_writes_slicer_colour_tables_beside_the_label_maps(db, tmp_path):
    result = run("export", "--db", db.root, "ab1211", "--out", tmp_path / "out")
    assert result.exit_code == 0
    out = tmp_path / "out"
    table = {}
    for line in (out / "labels.ctbl").read_text().splitlines():
        if not line.startswith("#"):
            code, name, *rgba = line.split()
            table[int(code)] = (name, [int(c) for c in rgba])
    assert {c: n for c, (n, _) in table.items()} == L.NAMES
    assert table[L.ENAMEL][1] == [round(255 * c) for c in LABEL_COLOURS[L.ENAMEL][:3]] + [255]
    assert table[L.BACKGROUND][1][3] == 0
    stored = np.unique(sitk.GetArrayFromImage(sitk.ReadImage(str(out / "labels.nrrd"))))
    assert set(stored) <= set(table)
    instances = [line.split()[:2] for line in (out / "instances.ctbl").read_text().splitlines()
                 if not line.startswith("#")]
    assert instances == [["0", "background"], ["1", "tooth_1_mandibular_molar"],
                         ["2", "tooth_2_mandibular_premolar"]]
