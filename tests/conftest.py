"""Shared fixtures. The vcan harness lives in ``tests/vcan_harness.py``."""

from __future__ import annotations

import pytest

from tvc.config import Config, load_config
from tvc.kinematics import Kinematics
from tvc.workspace import Workspace


@pytest.fixture(scope="session")
def cfg() -> Config:
    return load_config()


@pytest.fixture(scope="session")
def kin(cfg: Config) -> Kinematics:
    return Kinematics(cfg.geometry)


@pytest.fixture(scope="session")
def ws(cfg: Config, kin: Kinematics) -> Workspace:
    return Workspace(kin, cfg.limits)
