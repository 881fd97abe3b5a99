"""Fixtures shared by the integration tests."""

import pytest


@pytest.fixture
def closing():
    """``keep(x)`` returns x and closes it at teardown, also when the test failed (no unclosed-socket warnings
    landing on a later test)."""
    kept = []
    yield lambda x: kept.append(x) or x
    for x in reversed(kept):
        x.close()
