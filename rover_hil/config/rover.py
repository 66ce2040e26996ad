"""Typed, validated, immutable rover configuration (``configs/*.yaml``).

``load_config(path)`` reads a YAML file (strictly: :mod:`rover_hil.config.yamlio`; a key given
twice is an error) into a frozen :class:`RoverConfig`. Every model forbids unknown keys, so a typo
is an error, not a silently ignored setting. Every number carries a
:class:`rover_hil.config.fields.Range`: finite and within stated bounds. A bad value raises
:class:`rover_hil.errors.ConfigError` whose one-line message names the file, the field (dotted
path, list entries by index: ``actuators.3.position_limits_rad``) and the valid values; the CLI
turns it into exit code 2. What needs the URDF or the EDS files is checked by
:func:`rover_hil.config.preflight.preflight`.

Paths inside the file (``urdf``, ``eds.*``) are resolved relative to the config file's folder.
The exact text of the file is kept in :attr:`RoverConfig.source_yaml` so that every log stores it.

Units are in the key names (``_hz``, ``_n``, ``_nm``, ``_ms``, ``_s``, ``_m``, ``_rad``).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from drivers.spec import MULTICAST_INTERFACES
from rover_hil.config.addresses import check_can_channel, check_zenoh_endpoint
from rover_hil.config.fields import Ordered, Range, format_validation, short
from rover_hil.config.yamlio import load_yaml, read_text_file
from rover_hil.errors import ConfigError

N_WHEELS = 4
N_ARM = 6
N_U = N_WHEELS + N_ARM
N_STEER = N_WHEELS  # one steering drive per wheel
WHEEL_KEYS = ("fl", "fr", "rl", "rr")  # paper numbering 1..4: wheels 3 and 4 are the rear ones

#: the largest |joint angle| anywhere in a config or scenario [rad] (16 turns)
JOINT_RAD_MAX = 100.0
#: the drives' 32-bit position range [counts]
_I32_MAX = (1 << 31) - 1

# --- the ranges of the schema's numbers (fields.Range: finite and within both bounds) ----------
JointRad = Annotated[float, Range(-JOINT_RAD_MAX, JOINT_RAD_MAX, "rad")]
SteerRad = Annotated[float, Range(-math.pi, math.pi, "rad")]
Weight = Annotated[float, Range(0.0, 1e9)]
StiffTrans = Annotated[float, Range(0.0, 1e6, "N/m", lo_open=True)]
StiffRot = Annotated[float, Range(0.0, 1e6, "Nm/rad", lo_open=True)]
DampTrans = Annotated[float, Range(0.0, 1e5, "Ns/m")]
DampRot = Annotated[float, Range(0.0, 1e5, "Nms/rad")]
ArmTorque = Annotated[float, Range(0.0, 1000.0, "Nm", lo_open=True)]
Endpoint = Annotated[str, AfterValidator(check_zenoh_endpoint)]


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", validate_default=True)


class BusConfig(_Frozen):
    """One physical CAN bus."""

    interface: Literal["socketcan", "rover_hil_burst", "udp_multicast", "virtual"]
    channel: str = Field(min_length=1, description="can0 / multicast group 239.x.y.z / virtual name")
    port: Annotated[int, Range(1024, 65535)] | None = Field(
        default=None, description="rover_hil_burst / udp_multicast only (each bus its own)")
    bitrate: Annotated[int, Range(10_000, 1_000_000, "bit/s")] = 1_000_000
    load_budget: Annotated[float, Range(0.0, 1.0, lo_open=True)] = Field(
        default=0.70, description="max. wire load share")

    @field_validator("channel")
    @classmethod
    def _channel_fits_interface(cls, v: str, info: ValidationInfo) -> str:
        interface = info.data.get("interface")
        return v if interface is None else check_can_channel(interface, v)

    @model_validator(mode="after")
    def _port_for_udp(self) -> BusConfig:
        if self.interface in MULTICAST_INTERFACES and self.port is None:
            raise ValueError(f"port: {self.interface} needs a 'port' (give each bus its own); "
                             "valid: 1024 to 65535")
        return self


class ActuatorConfig(_Frozen):
    """One drive: which URDF joint it moves, on which bus and node, and its conversions."""

    name: str = Field(min_length=1, max_length=64)
    joint: str = Field(min_length=1, max_length=128, description="URDF joint name")
    bus: str
    node: Annotated[int, Range(1, 127)]
    mode: Literal["cst", "csp"]
    gear_ratio: Annotated[float, Range(0.1, 10_000.0)] = Field(
        description="motor revolutions per output revolution")
    counts_per_rev: Annotated[int, Range(1, 1 << 26, "counts")] = Field(
        description="encoder counts per motor revolution")
    rated_torque_nm: Annotated[float, Range(0.001, 1000.0, "Nm")] = Field(
        description="motor-side rated torque (0x6076)")
    max_torque_permille: Annotated[int, Range(1, 32767, "‰")] = 1000
    tpdo2_every: Annotated[int, Range(1, 240, "SYNCs")] = Field(
        default=1, description="TPDO2 on every N-th SYNC")
    position_limits_rad: Annotated[tuple[JointRad, JointRad], Ordered()] | None = Field(
        default=None, description="output-side (lower, upper) clamp of CSP targets [rad]")
    quick_stop_decel_rad_s2: Annotated[float, Range(0.001, 1e5, "rad/s²")] = Field(
        default=10.0, description="quick-stop deceleration of the drive at the output (0x6085) [rad/s²]")
    brake_torque_permille: Annotated[int, Range(0, 32767, "‰")] = Field(
        default=1500,
        description="holding brake torque, ‰ of rated motor torque (drive object 0x2110): what "
                    "holds the joint whenever the drive is not operation enabled")

    @model_validator(mode="after")
    def _limits_fit_the_drive(self) -> ActuatorConfig:
        if self.position_limits_rad is not None:
            per_rad = self.gear_ratio * self.counts_per_rev / (2.0 * math.pi)
            top = _I32_MAX / per_rad
            for v in self.position_limits_rad:
                if abs(v) > top:
                    raise ValueError(
                        f"position_limits_rad: {short(v)} rad is beyond the drive's 32-bit position "
                        f"at gear_ratio {short(self.gear_ratio)} and counts_per_rev "
                        f"{self.counts_per_rev}; valid: |limit| up to {top:.4g} rad")
        return self

    @property
    def rated_joint_torque_nm(self) -> float:
        """Output-side torque of 1000 permille (rated motor torque times gear ratio), Nm."""
        return self.rated_torque_nm * self.gear_ratio

    @property
    def max_joint_torque_nm(self) -> float:
        """Output-side torque of the drive's clamp ``max_torque_permille`` (0x6072), Nm."""
        return self.max_torque_permille / 1000.0 * self.rated_joint_torque_nm


class EdsConfig(_Frozen):
    """Electronic data sheets, one per drive mode."""

    cst: str = Field(default="eds/cia402_cst.eds", min_length=1)
    csp: str = Field(default="eds/cia402_csp.eds", min_length=1)


class ImpedanceConfig(_Frozen):
    """Cartesian impedance (12) at the TCP. Defaults are the paper's values (Sec. III-B)."""

    stiffness_trans_n_m: Annotated[float, Range(0.0, 1e5, "N/m", lo_open=True)] = 450.0
    stiffness_rot_nm_rad: Annotated[float, Range(0.0, 1e4, "Nm/rad", lo_open=True)] = 12.5
    damping_ratio: Annotated[float, Range(0.0, 10.0)] = 0.5
    feedforward: bool = False


class PlatformImpedanceConfig(_Frozen):
    """Planar impedance of the platform for the platform-only problem (26)-(28), base frame."""

    stiffness: tuple[StiffTrans, StiffTrans, StiffRot] = (1500.0, 1500.0, 300.0)  # N/m, N/m, Nm/rad
    damping: tuple[DampTrans, DampTrans, DampRot] = (300.0, 300.0, 60.0)  # Ns/m, Ns/m, Nms/rad


class NullspaceConfig(_Frozen):
    """Null-space joint impedance (tau_N,des) and the projector's weighting W of (20)-(21)."""

    stiffness_nm_rad: Annotated[float, Range(0.0, 1e4, "Nm/rad")] = 20.0
    # the paper adds none: the JACO has large intrinsic damping
    damping_nms_rad: Annotated[float, Range(0.0, 1e4, "Nms/rad")] = 0.0
    weighting: Literal["dynamic", "identity"] = "dynamic"  # W = M (dynamically consistent) or W = I
    # arm joint targets [rad]; None: the initial pose
    target_rad: tuple[JointRad, JointRad, JointRad, JointRad, JointRad, JointRad] | None = None


class AllocationConfig(_Frozen):
    """The QP (15)-(28): weights, solver seam and options."""

    q_u: Literal["force", "power"] = "power"
    power_eps: Annotated[float, Range(0.0, 100.0, "(m/s)²", lo_open=True)] = Field(
        default=1e-3, description="epsilon added to diag(v_w^2), (m/s)^2")
    arm_reg: Annotated[float, Range(0.0, 1e6)] = Field(
        default=1e-6, description="weight on arm torques in Q_u")
    q_r: tuple[Weight, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    q_n: tuple[Weight, ...] = (0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    q_r_platform: tuple[Weight, Weight, Weight] = (1000.0, 1000.0, 1000.0)
    solver: Literal["daqp", "piqp"] = "daqp"
    fallback: Literal["daqp", "piqp", "none"] = "piqp"
    joint_range: bool = False
    joint_range_horizon_s: Annotated[float, Range(0.0, 10.0, "s", lo_open=True)] = 0.1

    @field_validator("q_r")
    @classmethod
    def _six(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if len(v) != 6:
            raise ValueError(f"needs 6 entries (one per TCP wrench component), got {len(v)}")
        return v

    @field_validator("q_n")
    @classmethod
    def _seven(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if len(v) != 1 + N_ARM:
            raise ValueError(f"needs {1 + N_ARM} entries (base direction + 6 arm joints), got {len(v)}")
        return v


class LimitsConfig(_Frozen):
    """Bounds u_min <= u <= u_max on the *total* actuator command (25)."""

    wheel_force_n: Annotated[float, Range(0.0, 1e4, "N", lo_open=True)] = 100.0
    arm_torque_nm: tuple[ArmTorque, ArmTorque, ArmTorque, ArmTorque, ArmTorque, ArmTorque] = (
        18.0, 18.0, 18.0, 6.8, 6.8, 6.8)


class ControllerConfig(_Frozen):
    """The controller: mode, TCP frame, fixed steering angles [rad] (fl, fr, rl, rr), its parts."""

    mode: Literal["whole_body", "platform"] = "whole_body"
    tcp_frame: str = Field(default="tcp", min_length=1)
    steering_rad: tuple[SteerRad, SteerRad, SteerRad, SteerRad] = (0.0, 0.0, 0.0, 0.0)
    impedance: ImpedanceConfig = ImpedanceConfig()
    platform: PlatformImpedanceConfig = PlatformImpedanceConfig()
    nullspace: NullspaceConfig = NullspaceConfig()
    allocation: AllocationConfig = AllocationConfig()
    limits: LimitsConfig = LimitsConfig()


class SafetyConfig(_Frozen):
    """Triggers of the latched ``safe`` state (DESIGN.md section 7)."""

    stale_cycles: Annotated[int, Range(1, 10_000_000, "cycles")] = Field(
        default=3, description="feedback missing this many cycles")
    deadline_miss_limit: Annotated[int, Range(1, 10_000_000, "cycles")] = Field(
        default=5, description="consecutive missed deadlines")
    heartbeat_timeout_ms: Annotated[int, Range(10, 3_600_000, "ms")] = Field(
        default=100, description="drive feedback older than this is stale")
    master_heartbeat_ms: Annotated[int, Range(10, 65535, "ms")] = Field(
        default=50, description="drives quick-stop when the master's heartbeat is older (0x1016)")
    setpoint_ttl_max_s: Annotated[float, Range(0.0, 60.0, "s", lo_open=True)] = 1.0
    workspace_radius_m: Annotated[float, Range(0.0, 10.0, "m", lo_open=True)] = Field(
        default=1.2, description="TCP setpoints beyond this from the arm base are rejected")
    max_wheel_speed_rad_s: Annotated[float, Range(0.0, 1e4, "rad/s", lo_open=True)] = 80.0
    safe_arm_stop_time_s: Annotated[float, Range(0.0, 5.0, "s", lo_open=True)] = Field(
        default=0.05,
        description="safe with fresh arm feedback: the arm's joint damping is its inertia over this "
                    "time (tau = g - M_arm dq / t), so its motion dies out in a few of it [s]")
    safe_hold_s: Annotated[float, Range(0.0, 10.0, "s")] = Field(
        default=0.2,
        description="safe with fresh arm feedback: the arm's gravity hold lasts this long before "
                    "its quick stop (brakes) [s]")
    withheld_cycles_max: Annotated[int, Range(1, 100_000, "cycles")] = Field(
        default=3, description="running: a drive that did not get the controller's command "
                               "this many cycles in a row trips command_withheld")


class LoopConfig(_Frozen):
    """The control loop: feedback wait, CPU pinning / SCHED_FIFO, timing window, hang guard."""

    receive_timeout_ms: Annotated[float, Range(0.0, 10_000.0, "ms", lo_open=True)] = Field(
        default=2.0, description="wait for TPDOs after SYNC")
    realtime_feedback: Literal["same_sync", "previous_sync"] = Field(
        default="same_sync",
        description="real-time clock: wait for the answers to this cycle's SYNC (drives answer in "
                    "well under the window) or use those of the previous SYNC without waiting "
                    "(a drive side slower than the window, e.g. the emulator). Lock-step is always same_sync.")
    cpu: Annotated[int, Range(0, 4095)] | None = None
    sched_fifo: bool = False
    sched_priority: Annotated[int, Range(1, 99)] = 80
    timing_window: Annotated[int, Range(10, 1_000_000, "cycles")] = 1000
    lockstep_hang_guard_s: Annotated[float, Range(0.0, 3600.0, "s", lo_open=True)] = Field(
        default=10.0,
        description="lock-step: a SYNC left unanswered this long (wall clock) means the drive "
                    "side is gone; the run ends in safe")


class CommandsConfig(_Frozen):
    """Operator commands over zenoh: whether they are accepted, and how clients authenticate."""

    enabled: bool = False
    auth: Literal["none", "password", "mtls"] = "none"


class TelemetryConfig(_Frozen):
    """zenoh: peer mode, multicast scouting off; the daemon listens, the monitor connects."""

    enabled: bool = True
    mode: Literal["peer", "client"] = "peer"
    listen: tuple[Endpoint, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[Endpoint, ...] = ()
    multicast_scouting: bool = False
    decimation: Annotated[int, Range(1, 100_000, "cycles")] = 10
    zenoh_config: str | None = Field(default=None, min_length=1)
    profile: Literal["development", "production"] = "development"
    commands: CommandsConfig = CommandsConfig()

    @model_validator(mode="after")
    def _authenticated_commands_need_a_secure_session(self) -> TelemetryConfig:
        c = self.commands
        if c.enabled and c.auth != "none" and self.zenoh_config is None:
            raise ValueError(
                f"commands.auth: {c.auth!r} needs telemetry.zenoh_config, a zenoh config with TLS and "
                f"{'user/password authentication' if c.auth == 'password' else 'client certificates'} "
                f"(see configs/zenoh/); without it any client could send commands. Valid: give "
                f"zenoh_config, or commands.auth: none on a trusted network")
        return self


class RecorderConfig(_Frozen):
    """The MCAP recorder: on/off, chunking and the size of its bounded queue."""

    enabled: bool = True
    chunk_size_bytes: Annotated[int, Range(4096, 64 << 20, "bytes")] = 65536
    max_chunk_duration_s: Annotated[float, Range(0.0, 1.0, "s", lo_open=True)] = 0.5
    queue_size: Annotated[int, Range(16, 1_000_000, "messages")] = 8192


class RoverConfig(_Frozen):
    """The whole rover. Immutable; :func:`load_config` builds it and records its source text."""

    rover_id: str = Field(default="lru", pattern=r"^[A-Za-z0-9_\-]+$", max_length=64)
    rate_hz: Annotated[float, Range(1.0, 2000.0, "Hz")] = Field(
        default=250.0, description="control rate: SYNCs and control cycles per second")
    urdf: str = Field(default="urdf/lru.urdf", min_length=1)
    eds: EdsConfig = EdsConfig()
    buses: dict[str, BusConfig]
    actuators: tuple[ActuatorConfig, ...]
    controller: ControllerConfig = ControllerConfig()
    safety: SafetyConfig = SafetyConfig()
    loop: LoopConfig = LoopConfig()
    telemetry: TelemetryConfig = TelemetryConfig()
    recorder: RecorderConfig = RecorderConfig()
    # filled by load_config, not by the file:
    base_dir: str = Field(default=".", exclude=True)
    source_yaml: str = Field(default="", exclude=True)
    source: str = Field(default="", exclude=True, description="the file (or text) it was read from")

    @model_validator(mode="after")
    def _cross_checks(self) -> RoverConfig:
        names = [a.name for a in self.actuators]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"actuators: duplicate names {dup}; each actuator needs its own name")
        seen: set[tuple[str, int]] = set()
        joints: dict[str, str] = {}
        ports: dict[int, str] = {}
        for bus_name, bus in self.buses.items():
            if bus.port is not None:
                if bus.port in ports:
                    raise ValueError(
                        f"buses.{bus_name}.port: {bus.port} is already used by bus "
                        f"'{ports[bus.port]}'; each bus needs its own UDP port")
                ports[bus.port] = bus_name
        for i, a in enumerate(self.actuators):
            if a.bus not in self.buses:
                raise ValueError(f"actuators.{i}.bus: '{a.bus}' is not a bus; valid: {sorted(self.buses)}")
            if (a.bus, a.node) in seen:
                raise ValueError(f"actuators.{i}.node: node {a.node} is used twice on bus '{a.bus}'")
            seen.add((a.bus, a.node))
            if a.joint in joints:
                raise ValueError(f"actuators.{i}.joint: '{a.joint}' is already the joint of "
                                 f"'{joints[a.joint]}'; each drive moves its own joint")
            joints[a.joint] = a.name
        for role, count in (("wheel_", N_WHEELS), ("steer_", N_WHEELS), ("arm_", N_ARM)):
            got = [a for a in self.actuators if a.name.startswith(role)]
            if len(got) != count:
                raise ValueError(f"actuators: need {count} actuators named '{role}*', got {len(got)}")
            if role != "arm_":  # their order is the paper's wheel numbering: the names say it
                names = sorted(a.name for a in got)
                want = sorted(role + k for k in WHEEL_KEYS)
                if names != want:
                    raise ValueError(f"actuators: the '{role}*' actuators must be named {want}, got {names}")
        return self

    # --- derived views -------------------------------------------------------------------
    @property
    def period_s(self) -> float:
        """The control period [s] (1 / ``rate_hz``)."""
        return 1.0 / self.rate_hz

    @property
    def period_ns(self) -> int:
        """The control period [ns], rounded to an integer."""
        return round(1e9 / self.rate_hz)

    def resolve(self, rel: str) -> Path:
        """A path from the file, resolved against the config file's folder."""
        p = Path(rel)
        return p if p.is_absolute() else (Path(self.base_dir) / p).resolve()

    @property
    def urdf_path(self) -> Path:
        """The URDF file, resolved against the config file's folder."""
        return self.resolve(self.urdf)

    def eds_path(self, mode: str) -> Path:
        """The EDS file of drive mode ``mode`` (``"cst"`` or ``"csp"``), resolved."""
        return self.resolve(getattr(self.eds, mode))

    def wheels(self) -> tuple[ActuatorConfig, ...]:
        """Wheel drives in paper order (1 fl, 2 fr, 3 rl, 4 rr)."""
        return tuple(self._by_prefix("wheel_"))

    def steers(self) -> tuple[ActuatorConfig, ...]:
        """Steering drives in paper order (1 fl, 2 fr, 3 rl, 4 rr)."""
        return tuple(self._by_prefix("steer_"))

    def arm(self) -> tuple[ActuatorConfig, ...]:
        """Arm drives in joint order (sorted by name: arm_1 .. arm_6)."""
        return tuple(self._by_prefix("arm_"))

    def _by_prefix(self, prefix: str) -> list[ActuatorConfig]:
        acts = [a for a in self.actuators if a.name.startswith(prefix)]
        if prefix in ("wheel_", "steer_"):
            order = {k: i for i, k in enumerate(WHEEL_KEYS)}
            return sorted(acts, key=lambda a: order.get(a.name[len(prefix):], 99))
        return sorted(acts, key=lambda a: a.name)

    @property
    def config_hash(self) -> str:
        """sha256 (first 16 hex digits) of the *resolved* config -- every field after defaults and
        overrides -- with each model file (URDF, EDS) named by the sha256 of its bytes, not by its
        path: two runs with the same hash ran the same config on the same model files, a
        scenario's override changes it, and a replay (files extracted from the log elsewhere)
        gets the hash of the run it replays."""
        data = self.model_dump(mode="json")
        data["urdf"] = self._file_digest(self.urdf)
        data["eds"] = {k: self._file_digest(v) for k, v in data["eds"].items()}
        text = json.dumps(data, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def _file_digest(self, rel: str) -> str:
        p = self.resolve(rel)
        try:
            return "sha256:" + hashlib.sha256(p.read_bytes()).hexdigest()
        except OSError:
            return rel  # (a missing file: the config names it; loading the model says what is wrong)

    def resolved_json(self) -> str:
        """The resolved config (every field, defaults and overrides applied) as canonical JSON."""
        return json.dumps(self.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))

    def with_overrides(self, overrides: Mapping[str, Any]) -> RoverConfig:
        """A new validated config with dotted-path overrides, e.g. ``{"controller.mode": "platform"}``."""
        data = self.model_dump(mode="python")
        for dotted, value in overrides.items():
            node: Any = data
            parts = dotted.split(".")
            for part in parts[:-1]:
                if not isinstance(node, dict) or part not in node:
                    raise ConfigError(f"override '{dotted}': no such section '{part}'")
                node = node[part]
            if not isinstance(node, dict) or parts[-1] not in node:
                raise ConfigError(f"override '{dotted}': no such key")
            node[parts[-1]] = value
        return _validate(data, base_dir=self.base_dir, source_yaml=self.source_yaml,
                         source=f"overrides {short(dict(overrides))}", origin=self.source)


def _validate(data: Any, *, base_dir: str, source_yaml: str, source: str,
              origin: str | None = None) -> RoverConfig:
    """``data`` validated into a :class:`RoverConfig`; problems are named after ``source``, the
    config remembers ``origin`` (default ``source``) as the file it came from."""
    if not isinstance(data, dict):
        raise ConfigError("the file must hold a mapping of keys (rover_id: ..., buses: ..., "
                          "actuators: ...; see configs/lru.yaml)", source=source)
    try:
        return RoverConfig.model_validate({**data, "base_dir": base_dir, "source_yaml": source_yaml,
                                           "source": source if origin is None else origin})
    except ValidationError as err:
        raise ConfigError(format_validation(err, model=RoverConfig), source=source) from None


def parse_config(text: str, *, base_dir: str | Path = ".", source: str = "<string>") -> RoverConfig:
    """Validate YAML text into a :class:`RoverConfig` (strict YAML: :func:`load_yaml`)."""
    data = load_yaml(text, source=source)
    return _validate(data, base_dir=str(Path(base_dir).resolve()), source_yaml=text, source=source)


def shipped_configs_dir() -> Path:
    """The shipped ``configs/`` folder of the source tree (configs, URDF, EDS, scenarios)."""
    cand = Path(__file__).resolve().parents[2] / "configs"
    if not cand.is_dir():
        raise ConfigError(f"shipped configs folder not found at {cand}")
    return cand


def default_config_path(name: str = "sim.yaml") -> Path:
    """The shipped config ``configs/<name>`` (the embedded default is ``sim.yaml``)."""
    cand = shipped_configs_dir() / name
    if not cand.exists():
        raise ConfigError(f"shipped config '{name}' not found in {cand.parent}")
    return cand


def load_config(path: str | Path) -> RoverConfig:
    """Read and validate a config file. Raises :class:`ConfigError` (exit code 2 in the CLI)."""
    p = Path(path)
    text = read_text_file(p, "config")
    return parse_config(text, base_dir=p.parent, source=str(p))
