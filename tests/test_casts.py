"""Orthodontic change between a subject's stone casts (dentdb.casts, issue 18) on phantom casts
with exact per-tooth motions, at 0.5 mm voxels.

Tolerances: a moved tooth's motion within 0.1 mm (at its crown centre) and 0.5 deg of the truth,
the other teeth under 0.1 mm. With no motion, on a rescan of the cast on a turned grid (the noise
floor): every tooth under 0.1 mm, its rotation under 3.5 deg (median under 1.5 deg), the surface
change under 0.1 mm (mean).
"""
import json

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from dentdb import labels as L
from dentdb import store
from dentdb.casts import Cast, CastMismatch, compare
from dentdb.casts_cli import casts
from dentdb.phantom import make_specimen
from dentdb.phantom.cast_motion import make_cast_pair, motion_error, phantom_fdi
from dentdb.store import RecordContent

SPACING = 0.5
SUBJECT = 5


@pytest.fixture(scope="module")
def pre_cast():
    return make_specimen(kind="mold", jaw="lower", subject_seed=SUBJECT, seed=2 * SUBJECT, repair="pre",
                         spacing=(SPACING,) * 3)


def _placement(degrees, axis, shift):
    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec(np.radians(degrees) * np.asarray(axis) / np.linalg.norm(axis)).as_matrix()
    m[:3, 3] = shift
    return m


def _write_cast(db, record_id, cast: Cast, subject: str, repair: str, jaw: str):
    lin = cast.affine[:3, :3]
    spacing = np.linalg.norm(lin, axis=0)
    db.write_record(RecordContent(
        record_id=record_id,
        meta={"subject": subject, "jaw": jaw, "repair": repair, "specimen_kind": "mold",
              "tooth_types": list(cast.tooth_types)},
        provenance={"dentdb_version": "0.1.0", "input_hash": "ab" * 32, "parameters": {},
                    "time": "2026-01-01T00:00:00+00:00", "deidentification": {"profile": "PS3.15 Basic"},
                    "series_uid_hash": record_id},
        spacing=tuple(spacing), origin=tuple(cast.affine[:3, 3]), direction=lin / spacing,
        shape=cast.mask.shape, labels=np.where(cast.mask, L.STONE, L.BACKGROUND).astype(np.uint8)))


def test_one_tooth_moved_found_through_the_cli(pre_cast, tmp_path):
    tooth = next(t for t in pre_cast.teeth if phantom_fdi(pre_cast)[t.index] == 36)
    buccal, long_axis = tooth.pose[:3, 1], tooth.pose[:3, 2]
    pair = make_cast_pair(SUBJECT, spacing=SPACING, pre=pre_cast,
                          moves={36: (1.0 * buccal, 5.0 * long_axis)},
                          placement=_placement(12, [1, -2, 3], [4.0, -6.0, 3.0]))
    db = store.open(tmp_path / "db")
    _write_cast(db, "aa00000000000001", pair.pre, "c0ffee0000000001", "pre", "lower")
    _write_cast(db, "aa00000000000002", pair.post, "c0ffee0000000001", "post", "lower")
    out = tmp_path / "out"
    res = CliRunner().invoke(casts, ["compare", "--db", str(tmp_path / "db"), "--pair",
                                     'subject == "c0ffee0000000001"', "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "registered on base" in res.output and "agrees with the manifest (14 teeth)" in res.output
    table = pd.read_csv(out / "c0ffee0000000001-lower.csv").set_index("fdi")
    assert sorted(table.index) == sorted(phantom_fdi(pre_cast).values())
    report = json.loads((out / "c0ffee0000000001-lower.json").read_text())
    assert (out / "c0ffee0000000001-lower.png").stat().st_size > 10_000
    arrays, attrs = store.open(tmp_path / "db").get_result("cast_motion", "c0ffee0000000001-lower")
    assert attrs["reference"] == "base" and list(arrays["fdi"]) == list(table.index)
    # the teeth found on each cast are stored with its record, like other specimens' teeth
    stored = store.open(tmp_path / "db").record("aa00000000000001")
    assert sorted(t["index"] for t in stored.teeth) == sorted(table.index)
    assert {f"tooth/{fdi}/outer" for fdi in table.index} <= set(stored.mesh_names())
    assert stored.meta["n_teeth"] == len(table.index) and stored.teeth[0]["tooth_type"]
    store.check_record_file(stored.path)
    for row in report["teeth"]:
        fdi, estimate = row["fdi"], np.array(row["transform"])
        centre = arrays["centre"][list(arrays["fdi"]).index(fdi)]
        err_mm, err_deg = motion_error(estimate, pair.motions[fdi], centre)
        assert err_mm < 0.1 and err_deg < 0.5, (fdi, err_mm, err_deg)
        if fdi != 36:
            assert np.linalg.norm([row["mesial_mm"], row["buccal_mm"], row["occlusal_mm"]]) < 0.1, row
    # the moved tooth, in the arch frame: 1 mm mostly buccal, 5 deg about its long axis
    moved = table.loc[36]
    shift = moved[["mesial_mm", "buccal_mm", "occlusal_mm"]].to_numpy(float)
    assert np.linalg.norm(shift) == pytest.approx(1.0, abs=0.1)
    assert moved["buccal_mm"] > 0.8
    assert abs(moved["rotation_deg"]) == pytest.approx(5.0, abs=0.5)
    assert moved["surface_mean_mm"] < 0.1


def test_no_motion_is_under_the_noise_floor(pre_cast):
    # the same cast scanned again on a grid turned by ~20 deg and placed elsewhere in the
    # scanner, registered on the teeth that agree: what remains is the noise of finding crowns on
    # 0.5 mm voxels (long-axis turns of the narrow, near-conical incisors and canines the most)
    pair = make_cast_pair(SUBJECT, spacing=SPACING, pre=pre_cast, moves={}, rescan=True,
                          placement=_placement(20, [0.3, 1, -0.5], [-8.0, 5.0, 2.0]))
    result = compare(pair.pre, pair.post, reference="teeth")
    assert result.reference == "teeth"
    assert int(result.reference_detail.split(" of ")[0]) >= 8, result.reference_detail
    assert len(result.motions) == 14 and not result.unmatched["pre"] and not result.unmatched["post"]
    crown = result.pre_teeth.mesh(36)  # what would be stored as tooth/36/outer
    truth = next(t for t in pre_cast.teeth if phantom_fdi(pre_cast)[t.index] == 36)
    assert len(crown.faces) > 500
    assert np.abs(truth.signed_distance("tooth", crown.vertices)).max() < 1.0
    turns = []
    for m in result.motions:
        assert np.linalg.norm(m.translation_mm) < 0.1, m
        assert m.surface_mean_mm < 0.1, m
        turns.append(np.degrees(Rotation.from_matrix(m.transform[:3, :3]).magnitude()))
    assert max(turns) < 3.5 and np.median(turns) < 1.5, np.round(turns, 2)
    # the registration found the placement
    err_mm, err_deg = motion_error(result.registration, pair.placement, result.motions[0].centre)
    assert err_mm < 0.1 and err_deg < 0.2


def test_mismatched_pairs_are_refused_in_one_line(pre_cast, tmp_path):
    cast = Cast(mask=pre_cast.labels == L.STONE, affine=pre_cast.volume.affine, jaw="lower",
                subject="S1", repair="pre", tooth_types=pre_cast.subject["tooth_types"])
    other = Cast(**{**cast.__dict__, "subject": "S2", "repair": "post"})
    with pytest.raises(CastMismatch, match="casts of two subjects") as info:
        compare(cast, other)
    assert "\n" not in str(info.value)
    upper = Cast(**{**cast.__dict__, "jaw": "upper", "repair": "post"})
    with pytest.raises(CastMismatch, match="is a lower cast and .* a upper cast"):
        compare(cast, upper)
    db = store.open(tmp_path / "db")
    _write_cast(db, "bb00000000000001", cast, "c0ffee0000000002", "pre", "lower")
    _write_cast(db, "bb00000000000002", cast, "c0ffee0000000002", "post", "upper")
    _write_cast(db, "bb00000000000003", cast, "c0ffee0000000003", "post", "lower")
    runner = CliRunner()
    for args, reason in ((["bb00000000000001", "bb00000000000002"], "is a lower cast and"),
                         (["bb00000000000001", "bb00000000000003"], "casts of two subjects"),
                         (["--pair", 'subject == "c0ffee0000000002"'], "is a lower cast and"),
                         (["--pair", 'repair == "post"'], "selects 0 pre- and 2 post-repair casts")):
        res = runner.invoke(casts, ["compare", "--db", str(tmp_path / "db"), *args])
        assert res.exit_code == 2 and reason in res.output, (args, res.output)
        assert len(res.output.strip().splitlines()) == 1, res.output
