"""The service's settings: embedded defaults, overridden by a TOML file (deploy/cell.example.toml).

Everything has a default, so `cellcal serve` runs with no file at all: a data directory
./cellcal-data holding the SQLite metadata store (cellcal.sqlite3), the campaign directories
(campaigns/) and, when no API key file is configured, a generated one (api-keys.json).
The file names the cell's devices (robot, scanner), the nominal fixture pose and the key file.
Relative paths in a file are taken relative to the file's own directory, so a config can sit
beside its data; relative paths given in code or on the command line are relative to the
working directory.

A bad file raises ConfigError naming the file, the key (dotted, e.g. ``robot.kind``) and why.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from cellcal.fixture import DATASET_SPELLINGS, FixtureKind

if TYPE_CHECKING:
    from cellcal.limits import MotionLimits

__all__ = [
    "ConfigError",
    "ServiceSettings",
    "WorkspaceBox",
    "RobotSettings",
    "ScannerSettings",
    "PoseSettings",
    "FixtureSettings",
    "PlanSettings",
    "ModbusSettings",
    "Settings",
    "limits_from_settings",
    "settings_from_dict",
    "load_settings",
]

DEFAULT_DATA_DIR = Path("cellcal-data")
DATABASE_FILE = "cellcal.sqlite3"
CAMPAIGNS_DIR = "campaigns"
GENERATED_KEY_FILE = "api-keys.json"
# A configured quaternion comes from someone typing a unit one; further from 1 than this it is
# not a rotation (wrong order, degrees typed as numbers), not rounding.
_QUAT_NORM_TOL = 1e-3


class ConfigError(ValueError):
    """The service configuration is unusable; the message names the file, key and reason."""


class _Strict(BaseModel):
    # An unknown key is almost always a typo of a known one: refuse it rather than ignore it.
    model_config = ConfigDict(extra="forbid", frozen=True)


class ServiceSettings(_Strict):
    """Where the service keeps its data, and which cell it is.

    data_dir: holds the store and the campaigns unless those are set on their own.
    database: the SQLite file (default data_dir/cellcal.sqlite3).
    campaigns_dir: where simulated and acquired campaigns are written (default data_dir/campaigns).
    api_key_file: JSON or TOML key file (see api.security); None: a generated admin key in data_dir.
    cell: this cell's name; one calibration is active per cell.
    resume_interrupted: at start, resume a campaign a stopped or killed service left
    interrupted, if the robot is armed (default off: after a power cut the robot should not
    start moving again until someone says so; POST /v1/campaigns/{id}/start does it then).
    """

    data_dir: Path = DEFAULT_DATA_DIR
    database: Path | None = None
    campaigns_dir: Path | None = None
    api_key_file: Path | None = None
    cell: str = Field("default", min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")
    resume_interrupted: bool = False

    @property
    def database_path(self) -> Path:
        return self.database if self.database is not None else self.data_dir / DATABASE_FILE

    @property
    def campaigns_path(self) -> Path:
        return self.campaigns_dir if self.campaigns_dir is not None else self.data_dir / CAMPAIGNS_DIR

    @property
    def generated_key_path(self) -> Path:
        return self.data_dir / GENERATED_KEY_FILE


def _finite3(v: list[float], what: str) -> list[float]:
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{what} must be finite numbers")
    return v


class WorkspaceBox(_Strict):
    """Axis-aligned box in the robot base frame (mm) that every tool target must lie in."""

    min_mm: list[float] = Field(min_length=3, max_length=3)
    max_mm: list[float] = Field(min_length=3, max_length=3)

    @model_validator(mode="after")
    def _ordered(self):
        _finite3(self.min_mm, "min_mm")
        _finite3(self.max_mm, "max_mm")
        if not all(lo < hi for lo, hi in zip(self.min_mm, self.max_mm)):
            raise ValueError(f"min_mm {self.min_mm} must be below max_mm {self.max_mm} on every axis")
        return self


class RobotSettings(_Strict):
    """The robot controller. tool / work_object: the controller's names for the flange (or TCP)
    frame and the base frame the poses are read in (ABB tooldata / wobjdata; UR: informational).
    accel_mm_s2: the TCP acceleration of a MoveL, mm/s^2, for sweeps on an ABB without EGM, whose
    poses come from the planned motion (api/sweeps.py): unset, the ABB fake's 2000 mm/s^2 is
    assumed and the scans in each pass's ramps, where that is a guess, are dropped ("ramp")."""

    kind: Literal["abb", "ur"]
    address: str = Field(min_length=1)
    tool: str = "tool0"
    work_object: str = "wobj0"
    workspace_box_mm: WorkspaceBox
    speed_cap_mm_s: float = Field(gt=0, le=2000)
    max_rotation_deg: float = Field(60.0, gt=0, le=180)
    port: int | None = Field(None, ge=1, le=65535)
    rws_version: Literal[1, 2] = 1
    username: str = "Default User"
    password: str = "robotics"
    egm_port: int | None = Field(None, ge=1, le=65535)
    accel_mm_s2: float | None = Field(None, gt=0, le=100000)
    tcp_offset: PoseSettings | None = None


class ScannerSettings(_Strict):
    """The SICK LMS4121R, reached over CoLa-B TCP."""

    address: str = Field(min_length=1)
    port: int = Field(2112, ge=1, le=65535)


class PoseSettings(_Strict):
    """A pose: position xyz_mm and orientation quat_wxyz (unit quaternion w, x, y, z)."""

    xyz_mm: list[float] = Field(min_length=3, max_length=3)
    quat_wxyz: list[float] = Field(min_length=4, max_length=4)

    @field_validator("xyz_mm")
    @classmethod
    def _finite_xyz(cls, v):
        return _finite3(v, "xyz_mm")

    @field_validator("quat_wxyz")
    @classmethod
    def _unit_quat(cls, v):
        n = float(np.linalg.norm(v))
        if not np.isfinite(n) or abs(n - 1.0) > _QUAT_NORM_TOL:
            raise ValueError(f"must be a unit quaternion (w, x, y, z); its norm is {n:.6g}")
        return v

    def T(self) -> np.ndarray:
        """The pose as a (4, 4) matrix, mm."""
        from cellcal.geometry import T_from_xyz_quat

        return T_from_xyz_quat(self.xyz_mm, np.asarray(self.quat_wxyz) / np.linalg.norm(self.quat_wxyz))


class FixtureSettings(PoseSettings):
    """The nominal fixture pose T_base_corner (base frame, mm) that pose plans start from."""

    kind: Literal[DATASET_SPELLINGS] = FixtureKind.INNER.value
    plate_mm: float = Field(420.0, gt=50, le=5000)


class PlanSettings(_Strict):
    """Defaults for generated pose plans and for the runner.

    reference: the taught reference flange pose (base frame) from which the scanner sees the
    corner; plans vary around it. mount: the nominal (CAD) T_tool_lidar. n_poses, speed_mm_s
    (capped by robot.speed_cap_mm_s), scans_per_pose (combined per sample), settle_s, seed;
    reconnect_s: how long a campaign tries to get a lost device link back (the target is then
    taken again) before it fails (0: fail at once)."""

    reference: PoseSettings | None = None
    mount: PoseSettings | None = None
    n_poses: int = Field(30, ge=3, le=500)
    speed_mm_s: float = Field(250.0, gt=0, le=2000)
    scans_per_pose: int = Field(5, ge=1, le=100)
    settle_s: float = Field(0.05, ge=0, le=10)
    seed: int = 0
    reconnect_s: float = Field(2.0, ge=0, le=600)


class ModbusSettings(_Strict):
    """The Modbus TCP server for PLCs (api.modbus; register map in docs/modbus.md). Modbus has
    no authentication: it binds loopback unless told otherwise, and activation over Modbus is
    off unless allow_activate and an activate_key (a holding-register value) are set."""

    enabled: bool = False
    host: str = "127.0.0.1"
    port: int = Field(5020, ge=1, le=65535)
    unit_id: int = Field(1, ge=0, le=247)
    allow_activate: bool = False
    activate_key: int | None = Field(None, ge=1, le=4294967295)

    @model_validator(mode="after")
    def _key_for_activate(self):
        if self.allow_activate and self.activate_key is None:
            raise ValueError("allow_activate needs an activate_key (the u32 the PLC writes to holding registers 2-3)")
        return self


class Settings(_Strict):
    """All settings. robot, scanner, fixture: None until configured (the service then serves
    stored campaigns and calibrations only, and says so in /v1/ready)."""

    service: ServiceSettings = ServiceSettings()
    robot: RobotSettings | None = None
    scanner: ScannerSettings | None = None
    fixture: FixtureSettings | None = None
    plan: PlanSettings = PlanSettings()
    modbus: ModbusSettings = ModbusSettings()

    def with_data_dir(self, data_dir: Path) -> Settings:
        """The same settings with another data directory (the --data-dir option)."""
        return self.model_copy(update={"service": self.service.model_copy(update={"data_dir": Path(data_dir)})})


def limits_from_settings(settings: Settings) -> MotionLimits:
    """The robot's motion limits, the one conversion of the config into them (the drivers
    enforce them; plans are made and checked with them): the workspace box, speed cap and
    orientation limit of [robot], the orientation limit measured from [plan].reference when
    one is configured (otherwise none). Raises ConfigError without a [robot] table."""
    from cellcal.limits import MotionLimits

    r = settings.robot
    if r is None:
        raise ConfigError("no [robot] is configured: the workspace box and speed cap come from its table")
    ref = settings.plan.reference
    return MotionLimits(np.array(r.workspace_box_mm.min_mm), np.array(r.workspace_box_mm.max_mm), r.speed_cap_mm_s,
                        reference_R=None if ref is None else ref.T()[:3, :3], max_rotation_deg=r.max_rotation_deg)


def _where(loc: tuple) -> str:
    return ".".join(str(p) for p in loc) or "(top level)"


def _describe(err: ValidationError, source: str) -> str:
    first = err.errors()[0]
    more = f" (and {err.error_count() - 1} more)" if err.error_count() > 1 else ""
    msg = first["msg"].removeprefix("Value error, ")
    return f"{source}: key {_where(first['loc'])}: {msg}{more}"


def _resolve_paths(raw: dict, base: Path) -> dict:
    service = raw.get("service")
    if not isinstance(service, dict):
        return raw
    service = dict(service)
    for key in ("data_dir", "database", "campaigns_dir", "api_key_file"):
        value = service.get(key)
        if isinstance(value, str) and not Path(value).is_absolute():
            service[key] = str(base / value)
    return {**raw, "service": service}


def settings_from_dict(raw: dict, source: str = "<settings>", base: Path | None = None) -> Settings:
    """Validate a settings mapping (the TOML file's contents); relative paths against ``base``."""
    if base is not None:
        raw = _resolve_paths(raw, base)
    try:
        return Settings.model_validate(raw)
    except ValidationError as e:
        raise ConfigError(_describe(e, source)) from None


def load_settings(path: str | Path | None = None) -> Settings:
    """The embedded defaults, overridden by the TOML file at ``path`` (None: defaults only)."""
    if path is None:
        return Settings()
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{path}: cannot read the config file: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    return settings_from_dict(raw, str(path), path.parent.resolve())
