"""Everything start-up checks before the first frame is sent, without sending one.

:func:`preflight` is run by ``rover-hil check-config`` and by the daemon's start-up
(:func:`rover_hil.daemon.session.run_daemon`) before any bus is opened, so both know the same:

* the URDF loads with pinocchio (:func:`rover_hil.config.urdf.load_urdf_model`, the model's own
  loader) and has every joint and the TCP frame the controller's model uses;
* every actuator names the URDF joint the model drives for it, of a kind that fits its role;
  its position limits lie within the joint's, its drive's torque clamp (``max_torque_permille``)
  within the joint's effort; the controller's torque bounds within both; the fixed steering
  angles within the steering joints' limits and the null-space target within the arm's;
* the drive and bus specs build (:func:`rover_hil.config.drives.drive_specs`, the same
  conversion the master gets);
* each drive's EDS is the file the config names, parses (:func:`drivers.eds.object_dictionary`,
  the parser start-up uses) and holds every object start-up writes, with values that fit
  (:func:`drivers.master.pdo_configuration`);
* the bus load at ``rate_hz`` (a *finding* when over budget, not an error).

A problem start-up would fail on raises :class:`rover_hil.errors.ConfigError` (the first one
found), naming the config file, the field and what would be valid. Findings (worth refusing in
``check-config``, warned about at start-up) come back in the :class:`PreflightReport`. The zenoh
config and the command channel's security are checked by the telemetry layer
(``rover_hil.telemetry.commands``), which ``check-config`` runs next.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass

from drivers.errors import SpecError
from drivers.spec import ActuatorSpec
from rover_hil.config.drives import bus_spec, drive_specs, eds_folder
from rover_hil.config.fields import short
from rover_hil.config.rover import WHEEL_KEYS, ActuatorConfig, RoverConfig
from rover_hil.config.urdf import UrdfDescription, UrdfJoint, describe_urdf, model_joint
from rover_hil.errors import ConfigError

__all__ = ["BusLoad", "PreflightReport", "preflight"]

_TOL = 1e-9  # relative slack of the limit comparisons (values written with few digits)
#: joint kinds that fit each actuator role
_KINDS = {"wheel": ("continuous", "revolute"), "steer": ("revolute",), "arm": ("revolute",)}


@dataclass(frozen=True)
class BusLoad:
    """The worst-case wire load of one bus at the config's rate (share of the bit rate)."""

    name: str
    bitrate: int
    load: float
    budget: float
    max_rate_hz: float

    @property
    def over_budget(self) -> bool:
        """Whether the load exceeds the bus's ``load_budget``."""
        return self.load > self.budget


@dataclass(frozen=True)
class PreflightReport:
    """What :func:`preflight` found that is not an error: each bus's load and the findings
    (one line each, naming the field and what to change)."""

    bus_loads: tuple[BusLoad, ...]
    findings: tuple[str, ...]


def _above(value: float, bound: float) -> bool:
    return value > bound * (1.0 + _TOL) + _TOL


class _Checker:
    """The checks of one config against its URDF and EDS files; ``fail`` raises the first."""

    def __init__(self, cfg: RoverConfig) -> None:
        self.cfg = cfg
        self.source = cfg.source or None

    def fail(self, message: str) -> ConfigError:
        return ConfigError(message, source=self.source)

    # --- URDF -----------------------------------------------------------------------------
    def urdf(self) -> UrdfDescription:
        try:
            desc = describe_urdf(self.cfg.urdf_path)
        except ConfigError as err:
            raise self.fail(f"urdf: {err}") from None
        required = [model_joint(r, k) for r in ("steer", "wheel") for k in WHEEL_KEYS]
        required += [model_joint("arm", i) for i in range(6)]
        missing = [j for j in required if j not in desc.joints]
        if missing:
            raise self.fail(f"urdf: {self.cfg.urdf} has no joint {missing[0]!r}, which the controller's "
                            f"model needs; its joints: {', '.join(sorted(desc.joints)) or 'none'}")
        if self.cfg.controller.tcp_frame not in desc.frames:
            raise self.fail(f"controller.tcp_frame: {self.cfg.controller.tcp_frame!r} is not a frame "
                            f"of {self.cfg.urdf}; valid: a link or joint name of the URDF, e.g. 'tcp'")
        return desc

    def _index(self, a: ActuatorConfig) -> int:
        return self.cfg.actuators.index(a)

    def actuator_joints(self, desc: UrdfDescription) -> dict[str, UrdfJoint]:
        """Each actuator's URDF joint, by actuator name, after the checks of its mapping."""
        cfg = self.cfg
        roles = [(a, "wheel", model_joint("wheel", k)) for a, k in zip(cfg.wheels(), WHEEL_KEYS, strict=True)]
        roles += [(a, "steer", model_joint("steer", k)) for a, k in zip(cfg.steers(), WHEEL_KEYS, strict=True)]
        roles += [(a, "arm", model_joint("arm", i)) for i, a in enumerate(cfg.arm())]
        out: dict[str, UrdfJoint] = {}
        for a, role, want in roles:
            i = self._index(a)
            if a.joint not in desc.joints:
                raise self.fail(f"actuators.{i}.joint: {short(a.joint)} is not a joint of "
                                f"{cfg.urdf}; valid for {a.name}: {want!r} (the joint the "
                                "controller's model drives)")
            if a.joint != want:
                raise self.fail(f"actuators.{i}.joint: {short(a.joint)}, but the controller's model "
                                f"drives {a.name} as {want!r}; valid: {want!r}")
            j = desc.joints[a.joint]
            if j.kind not in _KINDS[role]:
                raise self.fail(f"actuators.{i}.joint: {a.joint!r} is a {j.kind} joint in "
                                f"{cfg.urdf}; a {role} drive needs a {' or '.join(_KINDS[role])} one")
            out[a.name] = j
        return out

    def limits(self, desc: UrdfDescription, joints: dict[str, UrdfJoint]) -> None:
        cfg = self.cfg
        for i, a in enumerate(cfg.actuators):
            j = joints[a.name]
            if a.position_limits_rad is not None and j.lower is not None and j.upper is not None:
                lo, hi = a.position_limits_rad
                if lo < j.lower - _TOL or _above(hi, j.upper):
                    raise self.fail(f"actuators.{i}.position_limits_rad: [{lo:g}, {hi:g}] rad is beyond "
                                    f"the URDF limits of {j.name} ([{j.lower:g}, {j.upper:g}] rad); "
                                    "valid: within them")
            if _above(a.max_joint_torque_nm, j.effort):
                top = int(j.effort / a.rated_joint_torque_nm * 1000.0 * (1.0 + _TOL))
                raise self.fail(f"actuators.{i}.max_torque_permille: {a.max_torque_permille} ‰ is "
                                f"{a.max_joint_torque_nm:g} Nm at the joint, above the URDF effort of "
                                f"{j.name} ({j.effort:g} Nm); valid: up to {top} ‰")
        lim = cfg.controller.limits
        for k, (a, tau) in enumerate(zip(cfg.arm(), lim.arm_torque_nm, strict=True)):
            j = joints[a.name]
            if _above(tau, j.effort):
                raise self.fail(f"controller.limits.arm_torque_nm.{k}: {tau:g} Nm is above the URDF "
                                f"effort of {j.name} ({j.effort:g} Nm); valid: above 0 up to {j.effort:g} Nm")
            if _above(tau, a.max_joint_torque_nm):
                raise self.fail(f"controller.limits.arm_torque_nm.{k}: {tau:g} Nm is above what "
                                f"{a.name}'s drive gives ({a.max_torque_permille} ‰ = "
                                f"{a.max_joint_torque_nm:g} Nm); valid: up to {a.max_joint_torque_nm:g} Nm")
        r = desc.wheel_radius_m
        for a in cfg.wheels():
            j = joints[a.name]
            wheel_nm = lim.wheel_force_n * r
            cap = min(j.effort, a.max_joint_torque_nm)
            if _above(wheel_nm, cap):
                raise self.fail(f"controller.limits.wheel_force_n: {lim.wheel_force_n:g} N is "
                                f"{wheel_nm:g} Nm at the wheel radius {r:g} m, above {a.name}'s "
                                f"{'URDF effort' if cap == j.effort else 'drive'} ({cap:g} Nm); "
                                f"valid: up to {cap / r:g} N")
        for k, (a, phi) in enumerate(zip(cfg.steers(), cfg.controller.steering_rad, strict=True)):
            j = joints[a.name]
            bounds: list[tuple[float | None, float | None, str]] = [
                (j.lower, j.upper, f"the URDF limits of {j.name}")]
            if a.position_limits_rad is not None:
                bounds.append((*a.position_limits_rad, f"{a.name}'s position_limits_rad"))
            for low, high, what in bounds:
                if low is not None and high is not None and not low - _TOL <= phi <= high + _TOL:
                    raise self.fail(f"controller.steering_rad.{k}: {phi:g} rad is outside {what} "
                                    f"([{low:g}, {high:g}] rad); valid: within them")
        target = cfg.controller.nullspace.target_rad
        if target is not None:
            for k, (a, q) in enumerate(zip(cfg.arm(), target, strict=True)):
                j = joints[a.name]
                if j.lower is not None and j.upper is not None and not j.lower - _TOL <= q <= j.upper + _TOL:
                    raise self.fail(f"controller.nullspace.target_rad.{k}: {q:g} rad is outside the "
                                    f"URDF limits of {j.name} ([{j.lower:g}, {j.upper:g}] rad); "
                                    "valid: within them")

    # --- drives and buses -----------------------------------------------------------------
    def specs(self) -> dict[str, list[ActuatorSpec]]:
        for name, b in self.cfg.buses.items():
            try:
                bus_spec(name, b)
            except SpecError as err:
                raise self.fail(f"buses.{name}: {err}") from None
        try:
            return drive_specs(self.cfg)
        except SpecError as err:  # (the schema's ranges make this unreachable; named anyway)
            raise self.fail(f"actuators: {err}") from None

    def eds(self, specs: dict[str, list[ActuatorSpec]]) -> None:
        from drivers.eds import object_dictionary
        from drivers.master import OPTIONAL_OBJECTS, pdo_configuration

        cfg = self.cfg
        folder = eds_folder(cfg)
        modes = sorted({a.mode for a in cfg.actuators})
        for mode in modes:
            named = cfg.eds_path(mode)
            if not named.is_file():
                raise self.fail(f"eds.{mode}: {named}: EDS file not found; valid: the path of the "
                                f"{mode} drives' electronic data sheet (see configs/eds/)")
        for mode in modes:
            named = cfg.eds_path(mode)
            used = folder / f"cia402_{mode}.eds"
            if named.resolve() != used.resolve():
                raise self.fail(f"eds.{mode}: {named} is not the file start-up reads for {mode} "
                                f"drives ({used}: cia402_<mode>.eds in the folder of eds.cst); "
                                f"valid: {used}")
        for i, a in enumerate(cfg.actuators):
            path = cfg.eds_path(a.mode)
            try:
                od = object_dictionary(path, a.node)
            except Exception as err:  # noqa: BLE001 - canopen raises what its parsers raise
                text = " ".join(str(err).split()) or type(err).__name__
                raise self.fail(f"eds.{a.mode}: {path} is not an EDS canopen can read: "
                                f"{short(text) if len(text) > 200 else text}") from None
            spec = next(s for s in specs[a.bus] if s.name == a.name)
            writes = pdo_configuration(spec, master_heartbeat_consumer_ms=cfg.safety.master_heartbeat_ms)
            for index, sub, value, _ in writes:
                var = od.get_variable(index, sub)
                if var is None:
                    if (index, sub) in OPTIONAL_OBJECTS:
                        continue
                    raise self.fail(f"eds.{a.mode}: {path.name} has no object 0x{index:04X}:{sub}, "
                                    f"which start-up writes to {a.name} (node {a.node}); valid: a "
                                    f"CiA 402 EDS such as configs/eds/cia402_{a.mode}.eds")
                try:
                    var.encode_raw(value)
                except (struct.error, ValueError, TypeError, OverflowError):
                    raise self.fail(f"actuators.{i}: start-up would write 0x{value:X} to "
                                    f"0x{index:04X}:{sub} of {a.name}, which does not fit its EDS "
                                    "data type") from None

    def bus_loads(self, specs: dict[str, list[ActuatorSpec]]) -> tuple[BusLoad, ...]:
        from drivers.load import bus_frame_set, bus_load, max_rate_hz

        out = []
        for name, bus in self.cfg.buses.items():
            fs = bus_frame_set(specs[name])
            out.append(BusLoad(name, bus.bitrate, bus_load(fs, self.cfg.rate_hz, bus.bitrate),
                               bus.load_budget, max_rate_hz(fs, bus.bitrate, bus.load_budget)))
        return tuple(out)


def preflight(cfg: RoverConfig, *, warn: Callable[[str], None] | None = None) -> PreflightReport:
    """Run every start-up check on ``cfg`` that needs no bus (module docstring).

    Raises :class:`ConfigError` on the first problem start-up would fail on. Returns the bus
    loads and the findings; ``warn(line)`` is called with each finding as well (start-up logs
    them).
    """
    c = _Checker(cfg)
    desc = c.urdf()
    joints = c.actuator_joints(desc)
    c.limits(desc, joints)
    specs = c.specs()
    c.eds(specs)
    loads = c.bus_loads(specs)
    findings = tuple(
        f"buses.{b.name}: the load {b.load * 100:.1f} % at rate_hz {cfg.rate_hz:g} exceeds the budget "
        f"(load_budget {b.budget * 100:.0f} %); valid: rate_hz up to {b.max_rate_hz:.0f}, or TPDO2 "
        "sent less often (a larger tpdo2_every)" for b in loads if b.over_budget)
    if warn is not None:
        for f in findings:
            warn(f)
    return PreflightReport(loads, findings)
