"""The commissioned residual map's file (issue 25.3): the load monitor's reference, beside the tuned parameters.

``tvc commission`` flies a sweep of the workspace and records what the load monitor learned of the lateral
residual (``tvc.control.fouling.ResidualMap``) into ``<mavlink.state_dir>/residual_map.json``, the folder of the
parameter store (``params.json``). The file is one typed record (``ResidualMapFile``): its format, the map's
arrays (``ResidualMapState``), how it was made, and the configuration it was made with: every key of the
sections the model reads (``MODEL_SECTIONS``: the mechanism, the platform and its thrust, the actuators' weights,
the duct and the flow) and every field of the detector's settings, each as its JSON text (``ModelField``), with
their hash. At start the service loads it (``load_reference``) if those fields are the configuration's now;
otherwise it says which field differs and runs as without it (the map learned online from empty).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import msgspec

from tvc.config import Config
from tvc.control.fouling import REFERENCE_WEIGHT, DetectorSettings, ResidualMap, ResidualMapState

FORMAT = "tvc.residual_map/1"
FILE_NAME = "residual_map.json"
# the configuration the map depends on: what the load estimator's model reads (tvc.mechanism.dynamics)
MODEL_SECTIONS = ("geometry", "environment", "platform", "actuator", "duct")


class ModelField(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    key: str  # "platform.thrust_n", "detector.window_s"
    value: str  # its value as JSON text (inf as Infinity)


class Commissioning(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """How the map was made."""

    made_utc: str  # ISO 8601
    flight: str  # the sweep flown (``tvc.tools.commission.SweepSource.describe``)
    with_sim: bool
    duration_s: float
    estimates: int  # load estimates the monitor made during the flight
    nodes_learned: int  # nodes with any weight
    nodes_frozen: int  # nodes with at least ``REFERENCE_WEIGHT`` (the reference proper)


class ResidualMapFile(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    format: str
    config_hash: str  # sha256 of ``fields`` (``fields_hash``)
    fields: tuple[ModelField, ...]
    commissioning: Commissioning
    map: ResidualMapState


@dataclass(frozen=True)
class ReferenceReport:
    """What the service made of the file at start (``tvc run --json``'s ``residual_map``, and the log)."""

    path: str
    status: str  # "loaded", "absent", "rejected"
    detail: str  # for "rejected": the field and why
    field: str = ""  # for "rejected": the field named ("platform.thrust_n", "$.map.weight", "file")
    config_hash: str = ""
    nodes_frozen: int = 0
    made_utc: str = ""


class ResidualFileError(ValueError):
    """A file that is not this configuration's reference; ``field`` names what differs or is wrong."""

    def __init__(self, field: str, detail: str) -> None:
        super().__init__(f"{field}: {detail}")
        self.field = field
        self.detail = detail


def reference_path(cfg: Config) -> Path:
    """Where the service keeps the reference: beside its parameters (``mavlink.state_dir``)."""
    return Path(cfg.mavlink.state_dir) / FILE_NAME


def model_fields(cfg: Config, settings: DetectorSettings) -> tuple[ModelField, ...]:
    """The configuration the map depends on, key by key, and the detector's settings."""
    out = []
    for section in MODEL_SECTIONS:
        values = msgspec.to_builtins(getattr(cfg, section))
        out += [ModelField(f"{section}.{k}", json.dumps(v, sort_keys=True)) for k, v in values.items()]
    out += [ModelField(f"detector.{f.name}", json.dumps(getattr(settings, f.name))) for f in dataclasses.fields(settings)]
    return tuple(out)


def fields_hash(fields: tuple[ModelField, ...]) -> str:
    return hashlib.sha256("\n".join(f"{f.key}={f.value}" for f in fields).encode()).hexdigest()


def make(cfg: Config, settings: DetectorSettings, state: ResidualMapState, commissioning: Commissioning) -> ResidualMapFile:
    fields = model_fields(cfg, settings)
    return ResidualMapFile(FORMAT, fields_hash(fields), fields, commissioning, state)


def write(path: Path, record: ResidualMapFile) -> None:
    """Atomically (a temporary file, then a rename), as the parameter store writes."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(msgspec.json.format(msgspec.json.encode(record), indent=1))
    os.replace(tmp, path)


def read(path: Path) -> ResidualMapFile:
    """The file as a record; ResidualFileError naming the field for a file that does not parse or validate."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ResidualFileError("file", f"cannot be read: {exc}") from None
    try:
        return msgspec.json.decode(data, type=ResidualMapFile)
    except msgspec.ValidationError as exc:  # "Expected `str`, got `int` - at `$.fields[0].key`"
        text = str(exc)
        where = text.rpartition(" - at `")[2].rstrip("`") if " - at `" in text else "file"
        raise ResidualFileError(where, text) from None
    except msgspec.DecodeError as exc:
        raise ResidualFileError("file", f"not JSON: {exc}") from None


def check(record: ResidualMapFile, cfg: Config, settings: DetectorSettings) -> int:
    """That the file is this configuration's reference and its map fits the detector's grid: the nodes it freezes.
    ResidualFileError names the first field that differs (the file's value against the configuration's)."""
    if record.format != FORMAT:
        raise ResidualFileError("format", f"{record.format!r} in the file, {FORMAT!r} expected")
    if fields_hash(record.fields) != record.config_hash:
        raise ResidualFileError("config_hash", "does not match the file's own fields (the file was edited or damaged)")
    now = {f.key: f.value for f in model_fields(cfg, settings)}
    was = {f.key: f.value for f in record.fields}
    for key, value in now.items():
        if key not in was:
            raise ResidualFileError(key, f"not in the file (the configuration has {value}): commission again")
        if was[key] != value:
            raise ResidualFileError(key, f"{was[key]} in the file, {value} in the configuration: commission again")
    for key in was:
        if key not in now:
            raise ResidualFileError(key, "in the file, not in this configuration: commission again")
    try:
        return ResidualMap(settings).load(record.map, REFERENCE_WEIGHT)
    except ValueError as exc:
        raise ResidualFileError("map", str(exc)) from None


def load_reference(
    cfg: Config, settings: DetectorSettings, path: Path | None = None
) -> tuple[ResidualMapState | None, ReferenceReport]:
    """The reference for the service's load monitor, or None (absent, or rejected: the report says which field)."""
    path = path or reference_path(cfg)
    if not path.exists():
        return None, ReferenceReport(str(path), "absent", "no commissioned residual map: the map learns online from empty")
    try:
        record = read(path)
        frozen = check(record, cfg, settings)
    except ResidualFileError as exc:
        return None, ReferenceReport(str(path), "rejected", exc.detail, exc.field)
    return record.map, ReferenceReport(str(path), "loaded", "", "", record.config_hash, frozen, record.commissioning.made_utc)
