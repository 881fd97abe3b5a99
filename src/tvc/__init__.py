"""tvc: the thrust-vector control driver for a 3-RPS vectored thruster.

Layers: pure computation (``kinematics``, ``workspace``, ``dynamics``) with no I/O and no clock;
``config`` loads and validates the one TOML file; ``cli`` and ``analysis`` are the adapters.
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
