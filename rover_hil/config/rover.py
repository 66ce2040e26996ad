"""Typed, validated, immutable rover configuration (``configs/*.yaml``).

``load_config(path)`` reads a YAML file into a frozen :class:`RoverConfig`. Every model forbids
unknown keys, so a typo is an error, not a silently ignored setting. A bad value raises
:class:`rover_hil.errors.ConfigError` whose message names the field (dotted path) and the allowed
values; the CLI turns it into exit code 2.

Paths inside the file (``urdf``, ``eds.*``) are resolved relative to the config file's folder.
The exact text of the file is kept in :attr:`RoverConfig.source_yaml` so that every log stores it.

Units are in the key names (``_hz``, ``_n``, ``_nm``, ``_ms``, ``_s``, ``_m``, ``_rad``).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from drivers.spec import MULTICAST_INTERFACES
from rover_hil.errors import ConfigError

N_WHEELS = 4
N_ARM = 6
N_U = N_WHEELS + N_ARM
N_STEER = N_WHEELS  # one steering drive per wheel
WHEEL_KEYS = ("fl", "fr", "rl", "rr")  # paper numbering 1..4: wheels 3 and 4 are the rear ones

PosFloat = Annotated[float, Field(gt=0.0)]
NonNegFloat = Annotated[float, Field(ge=0.0)]


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", validate_default=True)


class BusConfig(_Frozen):
    """One physical CAN bus."""

    interface: Literal["socketcan", "rover_hil_burst", "udp_multicast", "virtual"]
    channel: str = Field(min_length=1, description="can0 / multicast group 239.x.y.z / virtual name")
    port: int | None = Field(default=None, ge=1024, le=65535,
                             description="rover_hil_burst / udp_multicast only (each bus its own)")
    bitrate: int = Field(default=1_000_000, ge=10_000, le=1_000_000)
    load_budget: float = Field(default=0.70, gt=0.0, le=1.0, description="max. wire load share")

    @model_validator(mode="after")
    def _port_for_udp(self) -> BusConfig:
        if self.interface in MULTICAST_INTERFACES and self.port is None:
            raise ValueError(f"{self.interface} needs a 'port' (give each bus its own)")
        return self


class ActuatorConfig(_Frozen):
    """One drive: which URDF joint it moves, on which bus and node, and its conversions."""

    name: str = Field(min_length=1)
    joint: str = Field(min_length=1, description="URDF joint name")
    bus: str
    node: int = Field(ge=1, le=127)
    mode: Literal["cst", "csp"]
    gear_ratio: PosFloat
    counts_per_rev: int = Field(gt=0, description="encoder counts per motor revolution")
    rated_torque_nm: PosFloat = Field(description="motor-side rated torque (0x6076)")
    max_torque_permille: int = Field(default=1000, ge=1, le=32767)
    tpdo2_every: int = Field(default=1, ge=1, le=240, description="TPDO2 on every N-th SYNC")
    position_limits_rad: tuple[float, float] | None = None
    quick_stop_decel_rad_s2: PosFloat = Field(
        default=10.0, description="quick-stop deceleration of the drive at the output (0x6085) [rad/s²]")
    brake_torque_permille: int = Field(
        default=1500, ge=0, le=32767,
        description="holding brake torque, ‰ of rated motor torque (drive object 0x2110): what "
                    "holds the joint whenever the drive is not operation enabled")

    @property
    def rated_joint_torque_nm(self) -> float:
        """Output-side torque of 1000 permille (rated motor torque times gear ratio), Nm."""
        return self.rated_torque_nm * self.gear_ratio


class EdsConfig(_Frozen):
    """Electronic data sheets, one per drive mode."""

    cst: str = "eds/cia402_cst.eds"
    csp: str = "eds/cia402_csp.eds"


class ImpedanceConfig(_Frozen):
    """Cartesian impedance (12) at the TCP. Defaults are the paper's values (Sec. III-B)."""

    stiffness_trans_n_m: PosFloat = 450.0
    stiffness_rot_nm_rad: PosFloat = 12.5
    damping_ratio: NonNegFloat = 0.5
    feedforward: bool = False


class PlatformImpedanceConfig(_Frozen):
    """Planar impedance of the platform for the platform-only problem (26)-(28), base frame."""

    stiffness: tuple[PosFloat, PosFloat, PosFloat] = (1500.0, 1500.0, 300.0)  # N/m, N/m, Nm/rad
    damping: tuple[NonNegFloat, NonNegFloat, NonNegFloat] = (300.0, 300.0, 60.0)  # Ns/m, Ns/m, Nms/rad


class NullspaceConfig(_Frozen):
    """Null-space joint impedance (tau_N,des) and the projector's weighting W of (20)-(21)."""

    stiffness_nm_rad: NonNegFloat = 20.0
    damping_nms_rad: NonNegFloat = 0.0  # the paper adds none: the JACO has large intrinsic damping
    weighting: Literal["dynamic", "identity"] = "dynamic"  # W = M (dynamically consistent) or W = I
    target_rad: tuple[float, float, float, float, float, float] | None = None  # None: initial pose


class AllocationConfig(_Frozen):
    """The QP (15)-(28): weights, solver seam and options."""

    q_u: Literal["force", "power"] = "power"
    power_eps: PosFloat = Field(default=1e-3, description="epsilon added to diag(v_w^2), (m/s)^2")
    arm_reg: NonNegFloat = Field(default=1e-6, description="weight on arm torques in Q_u")
    q_r: tuple[NonNegFloat, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    q_n: tuple[NonNegFloat, ...] = (0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    q_r_platform: tuple[NonNegFloat, NonNegFloat, NonNegFloat] = (1000.0, 1000.0, 1000.0)
    solver: Literal["daqp", "piqp"] = "daqp"
    fallback: Literal["daqp", "piqp", "none"] = "piqp"
    joint_range: bool = False
    joint_range_horizon_s: PosFloat = 0.1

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

    wheel_force_n: PosFloat = 100.0
    arm_torque_nm: tuple[PosFloat, PosFloat, PosFloat, PosFloat, PosFloat, PosFloat] = (
        18.0, 18.0, 18.0, 6.8, 6.8, 6.8)


class ControllerConfig(_Frozen):
    """The controller: mode, TCP frame, fixed steering angles [rad] (fl, fr, rl, rr), its parts."""

    mode: Literal["whole_body", "platform"] = "whole_body"
    tcp_frame: str = "tcp"
    steering_rad: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    impedance: ImpedanceConfig = ImpedanceConfig()
    platform: PlatformImpedanceConfig = PlatformImpedanceConfig()
    nullspace: NullspaceConfig = NullspaceConfig()
    allocation: AllocationConfig = AllocationConfig()
    limits: LimitsConfig = LimitsConfig()


class SafetyConfig(_Frozen):
    """Triggers of the latched ``safe`` state (DESIGN.md section 7)."""

    stale_cycles: int = Field(default=3, ge=1, description="feedback missing this many cycles")
    deadline_miss_limit: int = Field(default=5, ge=1, description="consecutive missed deadlines")
    heartbeat_timeout_ms: int = Field(default=100, ge=10, description="drive feedback older than this is stale")
    master_heartbeat_ms: int = Field(default=50, ge=10, le=65535,
                                     description="drives quick-stop when the master's heartbeat is older (0x1016)")
    setpoint_ttl_max_s: PosFloat = 1.0
    workspace_radius_m: PosFloat = Field(default=1.2, description="TCP setpoints beyond this from the arm base are rejected")
    max_wheel_speed_rad_s: PosFloat = 80.0
    safe_arm_stop_time_s: float = Field(
        default=0.05, gt=0.0, le=5.0, allow_inf_nan=False,
        description="safe with fresh arm feedback: the arm's joint damping is its inertia over this "
                    "time (tau = g - M_arm dq / t), so its motion dies out in a few of it [s]")
    safe_hold_s: float = Field(
        default=0.2, ge=0.0, le=10.0, allow_inf_nan=False,
        description="safe with fresh arm feedback: the arm's gravity hold lasts this long before "
                    "its quick stop (brakes) [s]")
    withheld_cycles_max: int = Field(
        default=3, ge=1, description="running: a drive that did not get the controller's command "
                                     "this many cycles in a row trips command_withheld")


class LoopConfig(_Frozen):
    """The control loop: feedback wait, CPU pinning / SCHED_FIFO, timing window, hang guard."""

    receive_timeout_ms: PosFloat = Field(default=2.0, description="wait for TPDOs after SYNC")
    realtime_feedback: Literal["same_sync", "previous_sync"] = Field(
        default="same_sync",
        description="real-time clock: wait for the answers to this cycle's SYNC (drives answer in "
                    "well under the window) or use those of the previous SYNC without waiting "
                    "(a drive side slower than the window, e.g. the emulator). Lock-step is always same_sync.")
    cpu: int | None = Field(default=None, ge=0)
    sched_fifo: bool = False
    sched_priority: int = Field(default=80, ge=1, le=99)
    timing_window: int = Field(default=1000, ge=10)
    lockstep_hang_guard_s: float = Field(
        default=10.0, gt=0.0, le=3600.0, allow_inf_nan=False,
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
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    decimation: int = Field(default=10, ge=1)
    zenoh_config: str | None = None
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
    chunk_size_bytes: int = Field(default=65536, ge=4096)
    max_chunk_duration_s: float = Field(default=0.5, gt=0.0, le=1.0)
    queue_size: int = Field(default=8192, ge=16)


class RoverConfig(_Frozen):
    """The whole rover. Immutable; :func:`load_config` builds it and records its source text."""

    rover_id: str = Field(default="lru", pattern=r"^[A-Za-z0-9_\-]+$")
    rate_hz: float = Field(default=250.0, gt=0.0, le=2000.0)
    urdf: str = "urdf/lru.urdf"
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

    @model_validator(mode="after")
    def _cross_checks(self) -> RoverConfig:
        names = [a.name for a in self.actuators]
        if len(set(names)) != len(names):
            raise ValueError(f"actuators: duplicate names in {names}")
        seen: set[tuple[str, int]] = set()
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
                         source=f"overrides {dict(overrides)}")


def _format_validation(err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
        msg = e["msg"]
        ctx = e.get("ctx") or {}
        if e["type"] == "literal_error" and "expected" in ctx:
            msg = f"invalid value {e.get('input')!r}; allowed: {ctx['expected']}"
        elif e["type"] == "extra_forbidden":
            msg = "unknown key (check the spelling; see configs/lru.yaml for the valid keys)"
        lines.append(f"{loc}: {msg}")
    return "; ".join(lines)


def _validate(data: Any, *, base_dir: str, source_yaml: str, source: str) -> RoverConfig:
    if not isinstance(data, dict):
        raise ConfigError("the file must hold a mapping of keys", source=source)
    try:
        return RoverConfig.model_validate({**data, "base_dir": base_dir, "source_yaml": source_yaml})
    except ValidationError as err:
        raise ConfigError(_format_validation(err), source=source) from None


def parse_config(text: str, *, base_dir: str | Path = ".", source: str = "<string>") -> RoverConfig:
    """Validate YAML text into a :class:`RoverConfig`."""
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise ConfigError(f"not valid YAML: {err}", source=source) from None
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
    try:
        text = p.read_text()
    except OSError as err:
        raise ConfigError(f"cannot read config: {err.strerror}", source=str(p)) from None
    return parse_config(text, base_dir=p.parent, source=str(p))
