"""Parameter bounds as the wire carries them (issue 15.5): MAVLink's PARAM_SET is float32, and float32(0.01) < 0.01,
so the documented minimum of TVC_FB_TMO was refused when compared in float64."""

import json
import math
import re

import numpy as np
import pytest

from tvc.config import load_config, setting
from tvc.control.params import PARAMS, wire_float
from tvc.errors import ConfigError
from tvc.io.param_store import ParamStore


def _store(tmp_path=None, tilt_max_deg=20.0):
    cfg = load_config()
    return ParamStore(cfg.control, cfg.mavlink.status_rate_hz, None if tmp_path is None else tmp_path / "p.json", tilt_max_deg)


def test_float32_of_the_feedback_timeout_minimum_is_below_it():
    assert wire_float(0.01) < 0.01  # the premise: a float64 comparison refuses the documented minimum


@pytest.mark.parametrize("tilt_max_deg", [20.0, 17.3])  # 17.3 has no exact float32 either
@pytest.mark.parametrize("p", PARAMS, ids=lambda p: p.name)
def test_every_documented_bound_is_accepted_as_float32_and_stored_as_the_bound(p, tilt_max_deg):
    store = _store(tilt_max_deg=tilt_max_deg)
    lo, hi = store.range(p.name)
    for bound in (lo, hi):
        ok, why = store.set(p.name, wire_float(bound))
        assert ok, (p.name, bound, wire_float(bound), why)
        assert store.get(p.name) == bound  # not the float32 neighbour below the minimum


@pytest.mark.parametrize("p", PARAMS, ids=lambda p: p.name)
def test_the_next_float32_beyond_a_bound_is_still_refused(p):
    store = _store()
    lo, hi = store.range(p.name)
    before = store.get(p.name)
    below = float(np.nextafter(np.float32(lo), np.float32(-np.inf)))
    above = float(np.nextafter(np.float32(hi), np.float32(np.inf)))
    for value in (below, above, math.nan, math.inf, -math.inf):
        ok, why = store.set(p.name, value)
        assert not ok and "out of range" in why
        assert store.get(p.name) == before


def test_a_saved_float32_bound_loads_as_the_bound(tmp_path):
    (tmp_path / "p.json").write_text(json.dumps({"TVC_FB_TMO": wire_float(0.01)}))
    store = _store(tmp_path)
    assert store.load_errors == [] and store.get("TVC_FB_TMO") == 0.01
    assert store.take_control().feedback_timeout_s == 0.01


def test_every_tunable_has_its_config_keys_range_and_default():
    """Issue 24.2: the ranges were written twice and disagreed (TVC_KP 0-20 against control.kp 0-100)."""
    widest = _store(tilt_max_deg=45.0)  # the field's tilt limit is at most the configured one
    defaults = load_config()
    booted = _store(tilt_max_deg=defaults.limits.tilt_max_deg)
    for p in PARAMS:
        s = setting(p.config_key)
        assert widest.range(p.name) == (s.lo, s.hi), p.name
        assert p.default == s.default and booted.get(p.name) == s.default, p.name
        section, _, key = p.config_key.partition(".")
        assert getattr(getattr(defaults, section), key) == s.default, p.name


@pytest.mark.parametrize("p", PARAMS, ids=lambda p: p.name)
def test_a_value_the_file_accepts_can_be_set_back_and_one_it_refuses_cannot(p):
    section, _, key = p.config_key.partition(".")
    for bound in (p.lo, p.hi):
        cfg = load_config(overrides={section: {key: bound}})  # the vehicle boots with it ...
        store = ParamStore(cfg.control, cfg.mavlink.status_rate_hz, None, cfg.limits.tilt_max_deg)
        assert store.get(p.name) == bound
        assert store.set(p.name, wire_float(bound)) == (True, "ok")  # ... and its ground station can set it back
    store = _store(tilt_max_deg=45.0)
    for beyond in (p.lo - 0.001 * (p.hi - p.lo), p.hi + 0.001 * (p.hi - p.lo)):
        with pytest.raises(ConfigError, match=rf"{re.escape(p.config_key)}: .* outside the allowed range \[{p.lo}, {p.hi}\]"):
            load_config(overrides={section: {key: beyond}})
        assert store.set(p.name, beyond)[0] is False
