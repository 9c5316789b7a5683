"""The arm model: immutable, loaded once, shared by every node (Pinocchio's Model).

Hot loops never touch this object's arrays for writing; they get a `Workspace`
(Pinocchio's Data) from `ArmModel.workspace()`.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from hil.arm import kernels
from hil.arm.urdf import Body, parse_urdf
from hil.errors import ConfigError, config_error_from_validation

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
DEFAULT_ARM = CONFIGS / "dd_arm2.toml"
GRAVITY = (0.0, 0.0, -9.81)


class DriveConfig(BaseModel):
    """Per-joint data a URDF cannot hold: sensors, actuators, Table 1."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = "arm"
    urdf: str
    encoder_counts_per_rev: list[int] = Field(min_length=1)
    dac_bits: list[int] = Field(min_length=1)
    dac_full_scale_nm: list[float] = Field(min_length=1)
    torque_limit_nm: list[float] = Field(min_length=1)
    J: list[float] = Field(min_length=1)
    kp: list[float] = Field(min_length=1)
    kv: list[float] = Field(min_length=1)
    # Joint position limits (rad); omitted: the URDF's. Inside one encoder revolution.
    joint_lower_rad: list[float] | None = None
    joint_upper_rad: list[float] | None = None
    gravity: tuple[float, float, float] = GRAVITY

    @model_validator(mode="after")
    def _check(self) -> DriveConfig:
        n = len(self.J)
        for key in ("encoder_counts_per_rev", "dac_bits", "dac_full_scale_nm", "torque_limit_nm", "kp", "kv"):
            vals = getattr(self, key)
            if len(vals) != n:
                raise ValueError(f"{key}: has {len(vals)} values, J has {n}")
        for key, lo, hi in (("encoder_counts_per_rev", 2, 1 << 24), ("dac_bits", 2, 24)):
            for v in getattr(self, key):
                if not lo <= v <= hi:
                    raise ValueError(f"{key}: {v} outside [{lo}, {hi}]")
        for key in ("dac_full_scale_nm", "torque_limit_nm", "J"):
            for v in getattr(self, key):
                if not v > 0:
                    raise ValueError(f"{key}: {v} must be > 0")
        for key in ("kp", "kv"):
            for v in getattr(self, key):
                if v < 0:
                    raise ValueError(f"{key}: {v} must be >= 0")
        lo, hi = self.joint_lower_rad, self.joint_upper_rad
        if (lo is None) != (hi is None):
            raise ValueError("joint_upper_rad: give joint_lower_rad and joint_upper_rad together")
        if lo is not None and hi is not None:
            for key, vals in (("joint_lower_rad", lo), ("joint_upper_rad", hi)):
                if len(vals) != n:
                    raise ValueError(f"{key}: has {len(vals)} values, J has {n}")
                for v in vals:
                    if not -math.pi <= v <= math.pi:
                        raise ValueError(f"{key}: {v} outside [-pi, pi]: the encoders read one revolution")
            for j, (a, b) in enumerate(zip(lo, hi, strict=True)):
                if not a < 0.0 < b:
                    raise ValueError(f"joint_upper_rad: joint {j + 1}: [{a}, {b}] must contain home (0)")
        return self


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=float)
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class ArmModel:
    """A serial revolute arm: rigid bodies from the URDF, drives from the TOML."""

    name: str
    joint_names: tuple[str, ...]
    origin_R: np.ndarray  # (n,3,3)
    origin_p: np.ndarray  # (n,3)
    axis: np.ndarray  # (n,3)
    mass: np.ndarray  # (n,)
    com: np.ndarray  # (n,3)
    inertia: np.ndarray  # (n,3,3) about the COM
    gravity: np.ndarray  # (3,)
    q_lower: np.ndarray
    q_upper: np.ndarray
    encoder_counts: np.ndarray  # per revolution
    dac_bits: np.ndarray
    dac_full_scale: np.ndarray  # Nm at the DAC's full-scale code
    torque_limit: np.ndarray  # amplifier saturation, Nm
    J: np.ndarray  # Table 1: identified inertia, the IJC model
    kp: np.ndarray
    kv: np.ndarray
    urdf_path: Path | None = None
    # Packed for the kernels. Left writeable only because numba's dispatch of a
    # read-only array costs a third of a 6-DOF call; nothing writes it.
    P: np.ndarray = field(init=False, repr=False)
    # Scratch of the convenience functions in hil.arm.dynamics; loops bring their own.
    scratch: Workspace = field(init=False, repr=False)
    W: np.ndarray = field(init=False, repr=False)  # scratch.W, one attribute lookup fewer per call
    n: int = field(init=False)  # number of joints; a field, not a property, for the same reason

    def __post_init__(self) -> None:
        P = kernels.pack(self.origin_R, self.origin_p, self.axis, self.mass, self.com, self.inertia, self.gravity)
        object.__setattr__(self, "P", P)
        object.__setattr__(self, "n", len(self.mass))
        object.__setattr__(self, "scratch", Workspace(self.n))
        object.__setattr__(self, "W", self.scratch.W)

    def workspace(self) -> Workspace:
        return Workspace(self.n)

    def replace(self, **changes: object) -> ArmModel:
        """A copy with some fields changed (the plant's true arm, a payload, other gains)."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.init}
        fields.update(changes)
        return ArmModel(**{k: (_ro(v) if isinstance(v, np.ndarray) else v) for k, v in fields.items()})


class Workspace:
    """Preallocated scratch for the kernels: one per node and thread, never shared."""

    def __init__(self, n: int) -> None:
        self.W = np.zeros(kernels.workspace_size(n))
        self.D = np.zeros((n, n))
        self.v1 = np.zeros(n)
        self.v2 = np.zeros(n)
        self.v3 = np.zeros(n)


def _from_bodies(name: str, bodies: list[Body], drive: DriveConfig | None, urdf: Path | None) -> ArmModel:
    n = len(bodies)
    st = lambda attr: np.array([getattr(b, attr) for b in bodies], dtype=float)  # noqa: E731
    if drive is None:
        effort = st("effort")
        effort = np.where(np.isfinite(effort), effort, 100.0)
        drive = _default_drive(name, n, effort)
    elif len(drive.J) != n:
        raise ConfigError("J", f"the drive config has {len(drive.J)} joints, the URDF {urdf} has {n}")
    model = ArmModel(
        name=drive.name if drive.name != "arm" else name,
        joint_names=tuple(b.joint for b in bodies),
        origin_R=_ro(st("origin_R")),
        origin_p=_ro(st("origin_p")),
        axis=_ro(st("axis")),
        mass=_ro(st("mass")),
        com=_ro(st("com")),
        inertia=_ro(st("inertia")),
        gravity=_ro(np.array(drive.gravity)),
        q_lower=_ro(np.array(drive.joint_lower_rad) if drive.joint_lower_rad is not None else st("lower")),
        q_upper=_ro(np.array(drive.joint_upper_rad) if drive.joint_upper_rad is not None else st("upper")),
        encoder_counts=_ro(np.array(drive.encoder_counts_per_rev)),
        dac_bits=_ro(np.array(drive.dac_bits)),
        dac_full_scale=_ro(np.array(drive.dac_full_scale_nm)),
        torque_limit=_ro(np.array(drive.torque_limit_nm)),
        J=_ro(np.array(drive.J)),
        kp=_ro(np.array(drive.kp)),
        kv=_ro(np.array(drive.kv)),
        urdf_path=urdf,
    )
    return model


def _default_drive(name: str, n: int, effort: np.ndarray) -> DriveConfig:
    # Any URDF arm gets a usable drive: 16-bit sensors and DAC, full scale at the URDF
    # effort limit, J from D(0) (filled in by load_arm), and a 10 rad/s critically damped loop.
    return DriveConfig(
        name=name,
        urdf="",
        encoder_counts_per_rev=[65536] * n,
        dac_bits=[16] * n,
        dac_full_scale_nm=list(effort),
        torque_limit_nm=list(effort),
        J=[1.0] * n,
        kp=[100.0] * n,
        kv=[20.0] * n,
    )


def read_drive_config(path: Path) -> DriveConfig:
    try:
        with open(path, "rb") as fh:
            raw = tomllib.load(fh)
    except OSError as exc:
        raise ConfigError(str(path), f"cannot read: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), f"not valid TOML: {exc}") from exc
    try:
        return DriveConfig.model_validate(raw)
    except ValidationError as exc:
        raise config_error_from_validation(exc, prefix=f"{path.name}: ") from exc


def load_arm(path: str | Path | None = None) -> ArmModel:
    """Load an arm. No path: the CMU DD Arm II. A `.toml`: drive data naming its URDF.
    A `.urdf`: any serial revolute arm; a `.toml` of the same stem beside it is used if present."""
    path = Path(path) if path is not None else DEFAULT_ARM
    if path.suffix == ".toml":
        drive = read_drive_config(path)
        urdf = (path.parent / drive.urdf).resolve()
        name, bodies = parse_urdf(urdf)
        return _from_bodies(name, bodies, drive, urdf)
    side = path.with_suffix(".toml")
    drive = read_drive_config(side) if side.exists() else None
    name, bodies = parse_urdf(path)
    model = _from_bodies(name, bodies, drive, path.resolve())
    if drive is None:
        # D(0)'s diagonal, by the kernel behind hil.arm.dynamics.mass_matrix (which imports this module).
        D = np.empty((model.n, model.n))
        kernels.entry(kernels.mass_matrix_py)(model.P, model.scratch.W, np.zeros(model.n), D)
        J = np.diag(D).copy()
        kv = np.full(model.n, 20.0)
        model = model.replace(J=J, kp=kv**2 / 4.0, kv=kv)
    return model
