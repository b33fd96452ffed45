"""The filter language: semantics against hand-written numpy masks, errors, and that it runs no code."""
import numpy as np
import pandas as pd
import pytest

from dentdb import schemas
from dentdb.query import Field, FilterError, compile_filter, schema_fields

TOOTH_TYPES = schemas.load("subject")["$defs"]["tooth_type"]["enum"]
GENDERS = ["M", "F", "O"]
RACES = schemas.load("subject")["$defs"]["race"]["enum"]


def random_catalog(n, seed=0):
    """A catalog with missing values everywhere a real one has them, plus the numpy columns."""
    rng = np.random.default_rng(seed)
    age = rng.uniform(5, 80, n).round(1)
    age[rng.random(n) < 0.1] = np.nan
    gender = rng.choice(np.array(GENDERS + [""], dtype=object), n)
    gender[gender == ""] = None
    race = rng.choice(np.array(RACES, dtype=object), n)
    repair = rng.choice(np.array(["pre", "post"], dtype=object), n)
    n_teeth = rng.integers(0, 4, n)
    teeth = [list(rng.choice(TOOTH_TYPES, k, replace=False)) for k in n_teeth]
    teeth = [None if rng.random() < 0.05 else t for t in teeth]
    df = pd.DataFrame({"record_id": [f"{i:016x}" for i in range(n)], "age": age, "gender": gender,
                       "race": race, "repair": repair, "n_teeth": n_teeth, "tooth_types": teeth})
    has = {t: np.array([x is not None and t in x for x in teeth]) for t in TOOTH_TYPES}
    known_teeth = np.array([x is not None for x in teeth])
    known_gender = np.array([g is not None for g in gender])
    return df, dict(age=age, gender=gender, race=race, repair=repair, n_teeth=n_teeth, has=has,
                    known_teeth=known_teeth, known_gender=known_gender)


DF, C = random_catalog(3000)
with np.errstate(invalid="ignore"):
    CASES = [
        ('gender == "F" and 18 <= age <= 30 and repair == "pre" and tooth_type == "mandibular_molar"',
         (C["gender"] == "F") & (C["age"] >= 18) & (C["age"] <= 30) & (C["repair"] == "pre")
         & C["has"]["mandibular_molar"]),
        ("age < 30", C["age"] < 30),
        ("30 > age", C["age"] < 30),
        ("age >= 40.5 or n_teeth == 0", (C["age"] >= 40.5) | (C["n_teeth"] == 0)),
        ("age != 33.3", (C["age"] != 33.3) & ~np.isnan(C["age"])),
        ('gender != "F"', (C["gender"] != "F") & C["known_gender"]),
        ('not gender == "F"', ~(C["gender"] == "F")),
        ('not (gender == "F" or race in ["asian", "black"])',
         ~((C["gender"] == "F") | np.isin(C["race"], ["asian", "black"]))),
        ('race not in ["white"] and n_teeth > 1', (C["race"] != "white") & (C["n_teeth"] > 1)),
        ('tooth_types in ["third_molar", "maxillary_canine"]',
         C["has"]["third_molar"] | C["has"]["maxillary_canine"]),
        ('tooth_type != "third_molar"', ~C["has"]["third_molar"] & C["known_teeth"]),
        ("age == null", np.isnan(C["age"])),
        ("tooth_types != null and gender == null", C["known_teeth"] & ~C["known_gender"]),
        ("n_teeth in [1, 3]", np.isin(C["n_teeth"], [1, 3])),
        ('(age < 20 or age > 60) AND NOT repair == "post"',
         ((C["age"] < 20) | (C["age"] > 60)) & ~(C["repair"] == "post")),
        ("", np.ones(len(DF), bool)),
    ]


@pytest.mark.parametrize("text, expected", CASES, ids=[c[0][:50] or "empty" for c in CASES])
def test_filter_matches_hand_written_numpy_mask(text, expected):
    mask = compile_filter(text).mask(DF)
    assert mask.dtype == bool and mask.shape == (len(DF),)
    assert 0 < expected.sum() <= len(DF)  # the case selects something (the test can fail)
    np.testing.assert_array_equal(mask, expected)


def test_other_table_forms_give_the_same_mask():
    text = 'gender == "M" and tooth_type == "mandibular_molar" and age > 20'
    expected = compile_filter(text).mask(DF)
    joined = DF.assign(tooth_types=[None if t is None else ";".join(t) for t in DF.tooth_types])
    np.testing.assert_array_equal(compile_filter(text).mask(joined), expected)
    columns = {k: DF[k].to_numpy() for k in ("age", "gender", "tooth_types")}
    np.testing.assert_array_equal(compile_filter(text).mask(columns), expected)
    shuffled = DF.sample(frac=1, random_state=1)  # a non-default index
    np.testing.assert_array_equal(compile_filter(text).mask(shuffled), expected[shuffled.index])
    structured = np.zeros(4, dtype=[("age", float), ("n_teeth", int)])
    structured["age"] = [10, 20, 30, np.nan]
    np.testing.assert_array_equal(compile_filter("age >= 20").mask(structured), [False, True, True, False])


def test_missing_column_and_empty_catalog():
    f = compile_filter('jaw == "upper" or age < 10')
    np.testing.assert_array_equal(f.mask(pd.DataFrame({"age": [5.0, 50.0]})), [True, False])
    assert f.mask(pd.DataFrame()).shape == (0,)
    assert f.fields_used == ("jaw", "age")


def test_custom_fields_and_booleans():
    fields = {"age": "number", "site": ["leeds", "bern"], "enhanced": "boolean",
              "teeth": Field("teeth", "string", ("a", "b"), is_list=True)}
    table = pd.DataFrame({"age": [1, 2, 3], "site": ["leeds", "bern", None],
                          "enhanced": [True, False, True], "teeth": [["a"], ["a", "b"], []]})
    assert compile_filter("enhanced and site == 'leeds'", fields).mask(table).tolist() == [True, False, False]
    assert compile_filter("enhanced == false", fields).mask(table).tolist() == [False, True, False]
    assert compile_filter("teeth == 'b' or age > 2.5", fields).mask(table).tolist() == [False, True, True]
    assert compile_filter('site == "it\\"s"', {"site": "string"}).mask(
        pd.DataFrame({"site": ['it"s', "x"]})).tolist() == [True, False]


@pytest.mark.parametrize("text, message", [
    ('gendr == "F"', "unknown field 'gendr' (did you mean 'gender'?)"),
    ('gender == "X"', "'X' is not a valid gender value; one of 'M', 'F', 'O'"),
    ('gender == "f"', "(did you mean 'F'?)"),
    ("gender == F", 'text values need quotes: gender == "F"'),
    ('tooth_type == "molar"', "'molar' is not a valid tooth_types value"),
    ('age < "30"', "'age' is a number"),
    ('repair < "pre"', "'repair' is a string field; use ==, != or in"),
    ("age = 30", "syntax error at character 5: use '==' to compare"),
    ("age < 30 &&", "syntax error at character 10: use 'and', 'or', 'not'"),
    ("(age < 30", "syntax error at character 10: expected ')'"),
    ("age <", "syntax error at character 6: expected a field or a value, got end of filter"),
    ("age < 30 age > 3", "syntax error at character 10: expected 'and', 'or' or the end"),
    ("18 <= 30", "a comparison needs a field"),
    ("age < n_teeth", "compare a field with a value, not two fields"),
    ('gender == "F', "syntax error at character 11: unterminated string"),
    ("spacing_mm < 0.3", "'spacing_mm' holds a list of numbers"),
    ("age > null", "null only works with == and !="),
    ("gender", "expected a comparison (==, !=, <, ...) after 'gender'"),
    ("age in [1, age]", "a list after 'in' holds values"),
    ("(" * 200 + "age < 3" + ")" * 200, "nested more than 64 levels deep"),
    ("age < 1 or " * 2000 + "age < 2", "longer than 10000"),
])
def test_bad_filters_are_clear_filter_errors(text, message):
    with pytest.raises(FilterError) as info:
        compile_filter(text)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("text", [
    "__import__('os').system('touch {marker}')",
    "__import__('pathlib').Path('{marker}').touch()",
    "gender == \"F\" or __import__('os').system('touch {marker}') == 0",
    "open('{marker}', 'w').write('x') > 0",
    "().__class__.__bases__[0].__subclasses__()",
    "age < (lambda: 3)()",
    "age < 1; import os",
    "age < 1e999999 or exec('x')",
    "{{'a': 1}}",
    "age.__class__ == 'x'",
])
def test_filters_never_run_code(text, tmp_path):
    marker = tmp_path / "pwned"
    with pytest.raises(FilterError):
        compile_filter(text.format(marker=marker)).mask(DF)
    assert not marker.exists()


def test_schema_fields_follow_the_schema():
    fields = schema_fields()
    assert fields["gender"] == Field("gender", "string", ("M", "F", "O"))
    assert fields["tooth_types"].is_list and fields["tooth_types"].vocabulary == tuple(TOOTH_TYPES)
    assert fields["age"].kind == "number" and fields["n_teeth"].kind == "integer"
