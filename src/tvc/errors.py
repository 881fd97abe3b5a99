"""The exceptions tvc raises.

TvcError
 +-- ConfigError            a configuration file or value is invalid (names the key)
 +-- KinematicsError        a pose the mechanism cannot take
 |    +-- WorkspaceError    the pose exists but leaves the stroke, joint or tilt limits
 |    +-- ForwardKinematicsError   no assembly mode on the home branch fits the leg lengths
 +-- InputError             a request (CLI argument, setpoint) is malformed or non-finite
 +-- ZenohUnreachable       no Zenoh session could be opened to the given endpoints
 +-- MissingExtra           an optional dependency (plotting) is not installed
"""

from __future__ import annotations


class TvcError(Exception):
    """Base class of every error tvc raises on purpose."""


class ConfigError(TvcError):
    """A configuration value is missing, of the wrong type or out of range."""

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        super().__init__(f"{key}: {message}")


class InputError(TvcError):
    """A request is malformed: a non-finite number, a wrong count of values."""


class KinematicsError(TvcError):
    """The mechanism cannot take the requested pose."""


class WorkspaceError(KinematicsError):
    """The pose exists geometrically but violates a stroke, joint-angle or tilt limit."""

    def __init__(self, violations: tuple[str, ...]) -> None:
        self.violations = violations
        super().__init__("outside the workspace: " + "; ".join(violations))


class ForwardKinematicsError(KinematicsError):
    """No assembly mode connected to the home pose fits the measured leg lengths."""

    def __init__(self, legs_mm: tuple[float, ...], residual_mm: float, reason: str) -> None:
        self.legs_mm = legs_mm
        self.residual_mm = residual_mm
        super().__init__(
            f"forward kinematics failed for legs {', '.join(f'{x:.7g}' for x in legs_mm)} mm: "
            f"{reason} (residual {residual_mm:.3g} mm)"
        )


class ZenohUnreachable(TvcError):
    """No Zenoh session could be opened to the given endpoints."""


class MissingExtra(TvcError):
    """A command needs an optional dependency that is not installed (``pip install 'tvc[plot]'``)."""
