"""Scenario files (``configs/scenarios/*.yaml``): terrain, pushes, setpoints, limits and faults.

A scenario is pure configuration, validated like the rover config (pydantic v2, frozen, unknown
keys forbidden). It is shared by the emulator (terrain, initial state, external wrenches, fault
injections) and the daemon (setpoint trajectory, config overrides). Reading the file is the only
I/O here; every helper is a pure function of its arguments.

Frames and units:

* ``initial.base_xytheta``: planar base pose in the world frame W (m, m, rad).
* ``setpoint`` of kind ``tcp``: waypoints of the TCP *displacement* from the initial TCP pose,
  position in W (m) and a rotation-vector offset in W (rad). Kind ``platform``: waypoints of the
  *absolute* planar base pose ``xytheta`` in W (m, m, rad). Piecewise-linear in time, held before
  the first and after the last waypoint.
* ``terrain``: axis-aligned rectangles in W (m) with their own Coulomb friction coefficient.
  pybullet multiplies the coefficients of the two touching bodies; the wheels carry 1.0, so the
  number here is the effective wheel-ground coefficient.
* ``wrenches``: external wrenches in W applied by the emulator (force N at the body origin,
  torque Nm) on the ``tcp`` or the ``base`` during ``t_s = [start, end)``.
* ``faults``: fault injections of the emulator, see :data:`FAULT_KINDS`.

A bad file raises :class:`rover_hil.errors.ConfigError` whose message names the field (dotted
path) and the allowed values.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from rover_hil.config.fields import Ordered, Range, format_validation
from rover_hil.config.rover import JOINT_RAD_MAX, RoverConfig, shipped_configs_dir
from rover_hil.config.yamlio import load_yaml, read_text_file
from rover_hil.errors import ConfigError

__all__ = [
    "DEFAULT_SCENARIO",
    "FAULT_KINDS",
    "Scenario",
    "TerrainSpec",
    "TerrainPatch",
    "WrenchSpec",
    "Initial",
    "Setpoint",
    "Waypoint",
    "scenario_dir",
    "list_scenarios",
    "load_scenario",
    "parse_scenario",
]

DEFAULT_SCENARIO = "tcp-regulation"
FAULT_KINDS = ("node_silent", "drop_frames", "corrupt_frames", "delay_frames", "drive_fault", "bus_off")

#: the longest scenario and the latest time anything in it may happen [s] (about 11 days)
TIME_MAX_S = 1e6
#: the farthest world coordinate a scenario may name [m]
WORLD_MAX_M = 1e4

# --- the ranges of the schema's numbers (fields.Range: finite and within both bounds) ----------
TimeS = Annotated[float, Range(0.0, TIME_MAX_S, "s")]
WorldM = Annotated[float, Range(-WORLD_MAX_M, WORLD_MAX_M, "m")]
AngleRad = Annotated[float, Range(-JOINT_RAD_MAX, JOINT_RAD_MAX, "rad")]
OffsetM = Annotated[float, Range(-100.0, 100.0, "m")]
RotRad = Annotated[float, Range(-10.0, 10.0, "rad")]
SteerRad = Annotated[float, Range(-math.pi, math.pi, "rad")]
ForceN = Annotated[float, Range(-1e5, 1e5, "N")]
TorqueNm = Annotated[float, Range(-1e4, 1e4, "Nm")]
Friction = Annotated[float, Range(0.0, 100.0)]
NodeId = Annotated[int, Range(1, 127)]
Pose = tuple[WorldM, WorldM, AngleRad]  # W: x m, y m, theta rad
Interval = Annotated[tuple[TimeS, TimeS], Ordered("start", "end")]
WorldRange = Annotated[tuple[WorldM, WorldM], Ordered("start", "end")]


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", validate_default=True)


# --- initial state ------------------------------------------------------------------------
class Initial(_Frozen):
    """Initial state of the emulated rover (the daemon reads it back from the drives)."""

    base_xytheta: Pose = (0.0, 0.0, 0.0)  # W: m, m, rad
    q_arm_rad: tuple[AngleRad, AngleRad, AngleRad, AngleRad, AngleRad, AngleRad] = (
        0.0, -0.35, 1.9, 0.0, 1.0, 0.0)
    steering_rad: tuple[SteerRad, SteerRad, SteerRad, SteerRad] = (0.0, 0.0, 0.0, 0.0)


# --- setpoint -----------------------------------------------------------------------------
class Waypoint(_Frozen):
    """One waypoint. ``tcp``: ``pos_m`` (W, m) and ``rot_rad`` (rotation vector, rad) offsets;
    ``platform``: ``xytheta`` absolute planar base pose (W: m, m, rad)."""

    t_s: TimeS
    pos_m: tuple[OffsetM, OffsetM, OffsetM] | None = None
    rot_rad: tuple[RotRad, RotRad, RotRad] | None = None
    xytheta: Pose | None = None


class Setpoint(_Frozen):
    """Setpoint trajectory used by the daemon (the emulator ignores it)."""

    kind: Literal["tcp", "platform"] = "tcp"
    waypoints: tuple[Waypoint, ...] = (Waypoint(t_s=0.0, pos_m=(0.0, 0.0, 0.0)),)

    @model_validator(mode="after")
    def _check(self) -> Setpoint:
        if not self.waypoints:
            raise ValueError("waypoints: needs at least one waypoint")
        ts = [w.t_s for w in self.waypoints]
        if any(b <= a for a, b in zip(ts, ts[1:], strict=False)):
            raise ValueError(f"waypoints: t_s must be strictly increasing, got {ts}")
        for i, w in enumerate(self.waypoints):
            if self.kind == "tcp":
                if w.xytheta is not None:
                    raise ValueError(f"waypoints.{i}.xytheta: only for kind 'platform'; "
                                     "kind 'tcp' takes pos_m and rot_rad")
                if w.pos_m is None and w.rot_rad is None:
                    raise ValueError(f"waypoints.{i}: kind 'tcp' needs pos_m and/or rot_rad")
            else:
                if w.pos_m is not None or w.rot_rad is not None:
                    raise ValueError(f"waypoints.{i}: kind 'platform' takes xytheta, "
                                     "not pos_m/rot_rad")
                if w.xytheta is None:
                    raise ValueError(f"waypoints.{i}.xytheta: required for kind 'platform'")
        return self


# --- terrain ------------------------------------------------------------------------------
class TerrainPatch(_Frozen):
    """Axis-aligned rectangle of the ground in W with its own friction coefficient."""

    x_m: WorldRange
    y_m: WorldRange
    friction: Friction

    def contains(self, x_m: float, y_m: float) -> bool:
        """Whether the world point (x, y) [m] lies in the patch (closed lower, open upper edge)."""
        return self.x_m[0] <= x_m < self.x_m[1] and self.y_m[0] <= y_m < self.y_m[1]


class TerrainSpec(_Frozen):
    """Ground friction: ``default_friction`` everywhere except on the patches (the last listed
    patch containing a point wins); ``slope_rad``: the ground's inclination, downhill towards +x
    of W [rad] (the emulator tilts gravity by it; the controller's model stays planar)."""

    default_friction: Friction = 1.0
    patches: tuple[TerrainPatch, ...] = Field(default=(), max_length=1000)
    slope_rad: Annotated[float, Range(-0.5, 0.5, "rad")] = Field(
        default=0.0, description="ground inclination, downhill towards +x of W [rad]")

    def friction_at(self, x_m: float, y_m: float) -> float:
        """Effective friction coefficient at the world point (x, y) [m]."""
        for p in reversed(self.patches):
            if p.contains(x_m, y_m):
                return p.friction
        return self.default_friction


# --- external wrenches ----------------------------------------------------------------------
class WrenchSpec(_Frozen):
    """An external wrench in W on the TCP or the base origin during ``t_s = [start, end)``.

    ``profile``: ``constant`` (full value), ``ramp`` (0 at start rising linearly to the full value
    at end), ``half_sine`` (``sin(pi (t - start) / (end - start))``, smooth push).
    """

    body: Literal["tcp", "base"]
    t_s: Interval
    force_n: tuple[ForceN, ForceN, ForceN] = (0.0, 0.0, 0.0)
    torque_nm: tuple[TorqueNm, TorqueNm, TorqueNm] = (0.0, 0.0, 0.0)
    profile: Literal["constant", "ramp", "half_sine"] = "constant"

    def scale_at(self, t_s: float) -> float:
        """Profile factor in [0, 1] at time ``t_s`` [s]."""
        a, b = self.t_s
        if not a <= t_s < b:
            return 0.0
        s = (t_s - a) / (b - a)
        if self.profile == "constant":
            return 1.0
        if self.profile == "ramp":
            return s
        return math.sin(math.pi * s)


# --- faults -------------------------------------------------------------------------------
class _FaultBase(_Frozen):
    bus: str = Field(min_length=1)


class NodeSilentFault(_FaultBase):
    """Node ``node`` on ``bus`` sends nothing from ``t_s`` on (and ignores what it hears)."""

    kind: Literal["node_silent"]
    node: NodeId
    t_s: TimeS


class FrameFault(_FaultBase):
    """Frames sent by the emulator on ``bus`` (only by ``node``, or by all nodes if null) during
    ``t_s`` are dropped / corrupted (one byte XOR-ed with a random non-zero mask) / delayed by
    ``delay_ms`` each with ``probability``; the random draws come from ``seed`` alone."""

    kind: Literal["drop_frames", "corrupt_frames", "delay_frames"]
    node: NodeId | None = None
    t_s: Interval
    probability: Annotated[float, Range(0.0, 1.0)] = 1.0
    seed: Annotated[int, Range(0, (1 << 63) - 1)] = 0
    delay_ms: Annotated[float, Range(0.0, 10_000.0, "ms")] = 5.0


class DriveFaultInjection(_FaultBase):
    """Drive ``node`` on ``bus`` faults at ``t_s`` with the CiA 301/402 ``error_code`` (EMCY)."""

    kind: Literal["drive_fault"]
    node: NodeId
    t_s: TimeS
    error_code: Annotated[int, Range(1, 0xFFFF)]


class BusOffFault(_FaultBase):
    """``bus`` goes bus-off at ``t_s``: an error frame, then silence from every node."""

    kind: Literal["bus_off"]
    t_s: TimeS


Fault = Annotated[NodeSilentFault | FrameFault | DriveFaultInjection | BusOffFault,
                  Field(discriminator="kind")]


# --- the scenario -------------------------------------------------------------------------
class Scenario(_Frozen):
    """One scenario file. Immutable; :func:`load_scenario` builds it."""

    name: str = Field(pattern=r"^[a-z0-9][a-z0-9.\-_]*$", max_length=128)
    description: str = ""
    duration_s: Annotated[float, Range(0.0, TIME_MAX_S, "s", lo_open=True)] = 10.0
    config_overrides: dict[str, Any] = Field(default_factory=dict)
    initial: Initial = Initial()
    setpoint: Setpoint = Setpoint()
    terrain: TerrainSpec = TerrainSpec()
    wrenches: tuple[WrenchSpec, ...] = ()
    faults: tuple[Fault, ...] = ()
    source_yaml: str = Field(default="", exclude=True)

    # --- pure helpers (daemon side) ------------------------------------------------------
    def setpoint_offset(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """TCP setpoint displacement from the initial TCP pose at ``t_s`` [s].

        Returns ``(pos_m (3,), rot_rad (3,))``: position offset in W [m] and rotation-vector
        offset in W [rad]. Missing components of a waypoint are zero.
        """
        ts, pos, rot = self._tcp_waypoints("setpoint_offset")
        return _interp(ts, pos, t_s), _interp(ts, rot, t_s)

    def setpoint_rate(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Time derivative of :meth:`setpoint_offset` at ``t_s`` [s]: ``(vel_m_s (3,), rate_rad_s
        (3,))``, the slope of the waypoint segment that holds ``t_s`` (the one starting at a knot
        that ``t_s`` falls on; zero before the first and from the last knot on). The offsets are
        piecewise linear, so this is piecewise constant and the acceleration is zero inside every
        segment (a knot's velocity step is not fed forward)."""
        ts, pos, rot = self._tcp_waypoints("setpoint_rate")
        return _slope(ts, pos, t_s), _slope(ts, rot, t_s)

    def _tcp_waypoints(self, caller: str) -> tuple[list[float], list[Sequence[float]], list[Sequence[float]]]:
        """The TCP waypoints' times [s], position offsets [m] and rotation vectors [rad] (a
        missing component zero); ``caller`` names the method in the error of a platform scenario."""
        if self.setpoint.kind != "tcp":
            raise ConfigError(f"scenario '{self.name}': {caller} needs setpoint.kind 'tcp', "
                              f"it is '{self.setpoint.kind}'; use platform_setpoint")
        wps = self.setpoint.waypoints
        return ([w.t_s for w in wps], [w.pos_m or (0.0, 0.0, 0.0) for w in wps],
                [w.rot_rad or (0.0, 0.0, 0.0) for w in wps])

    def platform_setpoint(self, t_s: float) -> np.ndarray:
        """Absolute planar base setpoint ``(x_m, y_m, theta_rad)`` in W at ``t_s`` [s], shape (3,)."""
        if self.setpoint.kind != "platform":
            raise ConfigError(f"scenario '{self.name}': platform_setpoint needs setpoint.kind "
                              f"'platform', it is '{self.setpoint.kind}'; use setpoint_offset")
        ts = [w.t_s for w in self.setpoint.waypoints]
        xyt = [w.xytheta for w in self.setpoint.waypoints]
        return _interp(ts, xyt, t_s)  # type: ignore[arg-type]

    def apply(self, cfg: RoverConfig) -> RoverConfig:
        """The rover config with this scenario's ``config_overrides`` (dotted keys) applied."""
        if not self.config_overrides:
            return cfg
        try:
            return cfg.with_overrides(self.config_overrides)
        except ConfigError as err:
            raise ConfigError(f"config_overrides: {err}", source=f"scenario '{self.name}'") from None

    # --- pure helpers (emulator side) ----------------------------------------------------
    def wrenches_at(self, t_s: float) -> dict[str, np.ndarray]:
        """Sum of the external wrenches per body at ``t_s`` [s]: ``{"tcp": (6,), "base": (6,)}``,
        each ``(force N x3, torque Nm x3)`` in W."""
        out = {"tcp": np.zeros(6), "base": np.zeros(6)}
        for w in self.wrenches:
            s = w.scale_at(t_s)
            if s != 0.0:
                out[w.body][:3] += s * np.asarray(w.force_n)
                out[w.body][3:] += s * np.asarray(w.torque_nm)
        return out

    def check_against(self, cfg: RoverConfig) -> None:
        """Raise :class:`ConfigError` if a fault names a bus or node the config does not have."""
        for i, f in enumerate(self.faults):
            if f.bus not in cfg.buses:
                raise ConfigError(f"faults.{i}.bus: '{f.bus}' is not a bus; valid: {sorted(cfg.buses)}",
                                  source=f"scenario '{self.name}'")
            node = getattr(f, "node", None)
            if node is not None:
                nodes = sorted(a.node for a in cfg.actuators if a.bus == f.bus)
                if node not in nodes:
                    raise ConfigError(f"faults.{i}.node: {node} is not on bus '{f.bus}'; valid: {nodes}",
                                      source=f"scenario '{self.name}'")


def _interp(ts: Sequence[float], values: Sequence[Sequence[float]], t_s: float) -> np.ndarray:
    """Piecewise-linear interpolation of ``values`` (n, m) over the knots ``ts`` (n,) at ``t_s``,
    held constant outside; per component exactly what ``np.interp`` computes (its arithmetic, in
    plain floats: this runs every control cycle)."""
    j = bisect.bisect_right(ts, t_s) - 1  # the last knot at or before t_s
    if j < 0:
        return np.array(values[0], dtype=float)
    if j >= len(ts) - 1 or ts[j] == t_s:
        return np.array(values[j], dtype=float)
    t0, dt = ts[j], ts[j + 1] - ts[j]
    return np.array([(b - a) / dt * (t_s - t0) + a
                     for a, b in zip(values[j], values[j + 1], strict=True)], dtype=float)


def _slope(ts: Sequence[float], values: Sequence[Sequence[float]], t_s: float) -> np.ndarray:
    """The derivative of :func:`_interp` at ``t_s`` (right-hand at a knot), shape (m,)."""
    j = bisect.bisect_right(ts, t_s) - 1
    if j < 0 or j >= len(ts) - 1:
        return np.zeros(len(values[0]))
    dt = ts[j + 1] - ts[j]
    return np.array([(b - a) / dt for a, b in zip(values[j], values[j + 1], strict=True)], dtype=float)


# --- loading ------------------------------------------------------------------------------
def scenario_dir() -> Path:
    """The shipped scenario folder ``configs/scenarios``."""
    cand = shipped_configs_dir() / "scenarios"
    if not cand.is_dir():
        raise ConfigError(f"shipped scenario folder not found at {cand}")
    return cand


def list_scenarios() -> list[str]:
    """Names of the shipped scenarios (file stems), sorted."""
    return sorted(p.stem for p in scenario_dir().glob("*.yaml"))


def parse_scenario(text: str, *, source: str = "<string>", stem: str | None = None) -> Scenario:
    """Validate YAML text into a :class:`Scenario`; ``stem`` (the file stem) must equal ``name``."""
    data = load_yaml(text, source=source)
    if not isinstance(data, dict):
        raise ConfigError("the file must hold a mapping of keys (name: ..., setpoint: ...; see "
                          "configs/scenarios/)", source=source)
    try:
        sc = Scenario.model_validate({**data, "source_yaml": text})
    except ValidationError as err:
        raise ConfigError(format_validation(err, model=Scenario, skip=FAULT_KINDS),
                          source=source) from None
    if stem is not None and sc.name != stem:
        raise ConfigError(f"name: '{sc.name}' must equal the file stem '{stem}'", source=source)
    return sc


def _is_file_reference(s: str) -> bool:
    return s.endswith((".yaml", ".yml")) or "/" in s


def scenario_reference(name_or_path: str | Path) -> str:
    """What another process (the emulator) loads the same scenario by: a bare name as it is, a
    file by its absolute path (the child may run in another working directory)."""
    s = str(name_or_path)
    return str(Path(s).resolve()) if _is_file_reference(s) else s


def load_scenario(name_or_path: str | Path = DEFAULT_SCENARIO) -> Scenario:
    """Load a scenario by bare name (looked up in ``configs/scenarios/``) or by file path."""
    s = str(name_or_path)
    if _is_file_reference(s):
        p = Path(s)
    else:
        p = scenario_dir() / f"{s}.yaml"
        if not p.exists():
            raise ConfigError(f"unknown scenario '{s}'; valid: {', '.join(list_scenarios())}")
    text = read_text_file(p, "scenario")
    return parse_scenario(text, source=str(p), stem=p.stem)

