"""tvc: the thrust-vector control driver for a 3-RPS vectored thruster.

Packages by layer, each importing only those below it (checked by the import contract in pyproject.toml):
``tools`` (command line, analysis, review, demo) → ``service`` (the loop and the composition root) →
``io`` (the adapters: CAN, MAVLink, Zenoh, MCAP, systemd, logs) → ``control`` (the pure control tick) →
``protocol`` (the CAN codec) → ``mechanism`` (kinematics, workspace, dynamics). ``config``, ``errors``
and ``units`` are shared by all. See docs/architecture.md.
"""

from tvc.config import Config, load_config
from tvc.errors import (
    ConfigError,
    ForwardKinematicsError,
    InputError,
    KinematicsError,
    TvcError,
    WorkspaceError,
)
from tvc.mechanism.kinematics import FKSolution, JointAngles, Kinematics, Pose

__all__ = [
    "Config",
    "ConfigError",
    "FKSolution",
    "ForwardKinematicsError",
    "InputError",
    "JointAngles",
    "Kinematics",
    "KinematicsError",
    "Pose",
    "TvcError",
    "WorkspaceError",
    "load_config",
]
__version__ = "0.1.0"
