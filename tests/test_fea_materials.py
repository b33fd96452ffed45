"""Material presets as data, and user overrides from JSON and TOML."""

import json

import pytest

from fea.materials import load_materials, preset_names


def test_dissertation_preset_is_table_9_in_mpa():
    m = load_materials("dissertation-2014")
    assert (m["enamel"].E, m["enamel"].v) == (80000.0, 0.33)
    assert (m["dentine"].E, m["dentine"].v) == (18600.0, 0.31)
    assert (m["pdl"].E, m["pdl"].v) == (68.9, 0.45)
    assert (m["bone"].E, m["bone"].v) == (1370.0, 0.30)


def test_literature_preset_and_pdl_spread():
    lit, diss = load_materials("literature"), load_materials("dissertation-2014")
    assert lit["cortical_bone"].E == 13700.0 and lit["trabecular_bone"].E == 1370.0
    assert 0.5 <= lit["pdl"].E <= 1.0
    assert diss["pdl"].E / lit["pdl"].E > 50  # the published values differ by orders of magnitude
    assert set(preset_names()) >= {"dissertation-2014", "literature"}


def test_overrides_from_json_and_toml(tmp_path):
    j = tmp_path / "m.json"
    j.write_text(json.dumps({"pdl": {"E": 0.5}, "enamel": {"type": "neo-Hookean"}}))
    m = load_materials("dissertation-2014", j)
    assert m["pdl"].E == 0.5 and m["pdl"].v == 0.45 and m["enamel"].type == "neo-Hookean"
    t = tmp_path / "m.toml"
    t.write_text('base = "literature"\n[materials.dentine]\nE = 17000.0\nv = 0.3\n')
    m = load_materials(t)
    assert m["dentine"].E == 17000.0 and m["cortical_bone"].E == 13700.0


@pytest.mark.parametrize(
    "bad, message",
    [({"pdl": {"E": -1}}, "E > 0"), ({"gum": {"E": 1, "v": 0.3}}, "unknown region"), ({"pdl": {"v": 0.5}}, "v < 0.5")],
)
def test_bad_overrides_are_refused(bad, message):
    with pytest.raises(ValueError, match=message):
        load_materials("dissertation-2014", bad)
