"""The live view's configuration: off by default, HOST:PORT validated, the backlog bounded."""

import pytest
from hypothesis import given, seed, settings
from hypothesis import strategies as st

from tvc.config import host_port, load_config
from tvc.errors import ConfigError


def test_the_live_view_is_off_by_default(cfg):
    assert cfg.telemetry.foxglove == "" and cfg.telemetry.foxglove_backlog == 256


@pytest.mark.parametrize(
    ("text", "expected"),
    [("127.0.0.1:8765", ("127.0.0.1", 8765)), ("localhost:0", ("localhost", 0)), ("[::1]:9000", ("::1", 9000))],
)
def test_valid_addresses(text, expected):
    assert host_port(text, "k") == expected
    assert load_config(overrides={"telemetry": {"foxglove": text}}).telemetry.foxglove == text


@pytest.mark.parametrize("text", ["8765", ":8765", "127.0.0.1:", "127.0.0.1:http", "127.0.0.1:65536", "127.0.0.1:-1"])
def test_invalid_addresses_name_the_key(text):
    with pytest.raises(ConfigError, match=r"telemetry\.foxglove: .* is not HOST:PORT"):
        load_config(overrides={"telemetry": {"foxglove": text}})


@pytest.mark.parametrize("backlog", [0, 15, 100_001, "many"])
def test_backlog_out_of_range(backlog):
    with pytest.raises(ConfigError, match=r"telemetry\.foxglove_backlog"):
        load_config(overrides={"telemetry": {"foxglove_backlog": backlog}})


@seed(13)
@settings(max_examples=400, deadline=None)
@given(st.text(max_size=40))
def test_any_text_is_an_address_or_a_config_error(text):
    try:
        host, port = host_port(text, "telemetry.foxglove")
    except ConfigError as exc:
        assert str(exc).startswith("telemetry.foxglove: ")
    else:
        assert host and 0 <= port <= 65535 and text.endswith(f":{text.rpartition(':')[2]}")
