"""Issue 24.2: the reference in docs/configuration.md, the MAVLink table in docs/mavlink.md and config/tvc.toml
are derived from the declarations in tvc.config, and the declarations are complete."""

import re
import tomllib

import msgspec
import pytest

from tests.support import ROOT
from tvc.config import Config, config_from_dict, sections, settings
from tvc.tools.config_doc import default_toml, generated

# the unit a key's name ends in, and the units its declaration may give for it
_SUFFIX_UNITS = {
    "_mm": {"mm"},
    "_deg": {"deg"},
    "_deg_s": {"deg/s"},
    "_deg_s2": {"deg/s²"},
    "_mm_s": {"mm/s"},
    "_hz": {"Hz"},
    "_s": {"s"},
    "_n": {"N"},
    "_ms": {"ms", "m/s"},  # watchdog_timeout_ms, sensor_latency_ms; flow_speed_ms, speed_ms
    "_ms2": {"m/s²"},
    "_kg": {"kg"},
    "_kgm2": {"kg·m²"},
    "_kg_m3": {"kg/m³"},
    "_m": {"m"},
    "_m2": {"m²"},
    "_mb": {"MB"},
}


@pytest.mark.parametrize("path", ["docs/configuration.md", "docs/mavlink.md", "config/tvc.toml"])
def test_the_generated_files_are_up_to_date(path):
    expected = generated(ROOT)[ROOT / path]
    assert (ROOT / path).read_text() == expected, "run `python -m tvc.tools.config_doc`"


def test_the_toml_file_states_every_declared_key_with_its_default():
    raw = tomllib.loads(default_toml())
    keys = set()

    def walk(table, at):
        for k, v in table.items():
            if isinstance(v, dict):
                walk(v, f"{at}{k}.")
            else:
                keys.add(at + k)

    walk(raw, "")
    assert keys == {s.key for s in settings()}
    assert msgspec.structs.replace(config_from_dict(raw), source="") == msgspec.structs.replace(Config(), source="")


def test_every_key_is_declared_with_a_meaning_and_every_number_with_a_range():
    assert len(settings()) > 130 and [s.key for s in sections()][:2] == ["geometry", "limits"]
    for s in settings():
        assert s.description, s.key
        if "number" in s.type or "integer" in s.type:
            assert s.lo is not None and s.hi is not None and s.lo <= s.hi, s.key
            assert "[" in s.allowed, s.key


def test_the_declared_unit_agrees_with_the_unit_in_the_name():
    checked = 0
    for s in settings():
        name = s.key.rpartition(".")[2]
        if (per := name.rpartition("_per_"))[1]:  # increments_per_mm: a count per unit
            assert any(s.unit.endswith("/" + u) for u in _SUFFIX_UNITS["_" + per[2]]), (s.key, s.unit)
            checked += 1
            continue
        suffix = max((x for x in _SUFFIX_UNITS if name.endswith(x)), key=len, default=None)
        if suffix is None:
            continue
        assert s.unit in _SUFFIX_UNITS[suffix], (s.key, s.unit)
        checked += 1
    assert checked >= 77  # the keys whose names end in a unit


def test_the_reference_quotes_the_error_words_for_each_key():
    text = (ROOT / "docs/configuration.md").read_text()
    for s in settings():
        name = s.key.rpartition(".")[2]
        assert re.search(rf"^\| `{re.escape(name)}` \| .* \| {re.escape(s.allowed)} \|", text, re.M), s.key
