"""Actuator and bus specifications, with the unit conversions of one actuator.

Conventions: *output side* (joint / wheel / steering axis) angles in rad, torques in Nm;
*motor side* quantities are encoder counts (``counts_per_rev`` per MOTOR revolution) and
CiA 402 torque in per-mille (‰) of the motor's rated torque (object 0x6076).
``gear_ratio`` is motor revolutions per output revolution, so

* ``counts = q_rad / (2 pi) * gear_ratio * counts_per_rev``
* ``tau_joint_nm = permille / 1000 * rated_torque_nm * gear_ratio``

Commands that do not fit are clamped (never wrapped); the ``*_checked`` variants also
return whether a clamp happened so callers can count it.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Literal

from drivers.errors import SpecError

I16_MIN, I16_MAX = -(1 << 15), (1 << 15) - 1
I32_MIN, I32_MAX = -(1 << 31), (1 << 31) - 1

_TWO_PI = 2.0 * math.pi
MODES = ("cst", "csp")
INTERFACES = ("socketcan", "rover_hil_burst", "udp_multicast", "virtual")
MULTICAST_INTERFACES = ("rover_hil_burst", "udp_multicast")  # UDP multicast on the host: need a port


def round_clamp_int(x: float, lo: int, hi: int) -> tuple[int, bool]:
    """Round ``x`` to the nearest int and clamp it to [lo, hi]; NaN maps to 0 (clamped)."""
    if math.isnan(x):
        return 0, True
    if x >= hi:
        return hi, x > hi
    if x <= lo:
        return lo, x < lo
    r = round(x)
    return min(max(r, lo), hi), False


@dataclass(frozen=True)
class ActuatorSpec:
    """One CiA 402 drive on a bus (model constants; no state).

    Attributes:
        name: actuator name, e.g. ``"wheel_fl"``.
        node_id: CANopen node id, 1..127.
        mode: ``"cst"`` (cyclic synchronous torque) or ``"csp"`` (cyclic synchronous position).
        gear_ratio: motor revolutions per output revolution (> 0).
        counts_per_rev: encoder counts per MOTOR revolution (> 0).
        rated_torque_nm: motor-side rated torque, Nm (object 0x6076, > 0).
        max_torque_permille: clamp for the target torque, ‰ of rated (1..32767, object 0x6072).
        position_limits_rad: output-side (lo, hi) clamp of CSP targets, rad, or None.
        tpdo2_every: TPDO2 transmission type N: sent on every N-th SYNC (1..240).
        command_limit_nm: output-side bound of the torque *command* [Nm] (the controller's
            bound), or None: the master's quantisation rounds toward zero at it, so an encoded
            command never leaves it (:meth:`joint_torque_nm_to_permille_checked`).
        quick_stop_decel_rad_s2: the drive's quick-stop deceleration at the output [rad/s²]
            (object 0x6085 in counts/s² at the motor, :meth:`quick_stop_decel_counts_s2`).
        brake_torque_permille: holding brake torque, ‰ of rated motor torque (object 0x2110).
    """

    name: str
    node_id: int
    mode: Literal["cst", "csp"]
    gear_ratio: float
    counts_per_rev: int
    rated_torque_nm: float
    max_torque_permille: int
    position_limits_rad: tuple[float, float] | None = None
    tpdo2_every: int = 1
    command_limit_nm: float | None = None
    quick_stop_decel_rad_s2: float = 10.0
    brake_torque_permille: int = 1500

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise SpecError("ActuatorSpec.name must be a non-empty string")
        if not isinstance(self.node_id, int) or not 1 <= self.node_id <= 127:
            raise SpecError(f"ActuatorSpec.node_id must be an int in 1..127, got {self.node_id!r}")
        if self.mode not in MODES:
            raise SpecError(f"ActuatorSpec.mode must be one of {MODES}, got {self.mode!r}")
        if not (isinstance(self.gear_ratio, (int, float)) and math.isfinite(self.gear_ratio)
                and self.gear_ratio > 0):
            raise SpecError(f"ActuatorSpec.gear_ratio must be finite and > 0, got {self.gear_ratio!r}")
        if not isinstance(self.counts_per_rev, int) or self.counts_per_rev <= 0:
            raise SpecError(
                f"ActuatorSpec.counts_per_rev must be a positive int, got {self.counts_per_rev!r}")
        if not (isinstance(self.rated_torque_nm, (int, float)) and math.isfinite(self.rated_torque_nm)
                and self.rated_torque_nm > 0):
            raise SpecError(
                f"ActuatorSpec.rated_torque_nm must be finite and > 0, got {self.rated_torque_nm!r}")
        if not isinstance(self.max_torque_permille, int) or not 1 <= self.max_torque_permille <= I16_MAX:
            raise SpecError("ActuatorSpec.max_torque_permille must be an int in 1..32767, "
                            f"got {self.max_torque_permille!r}")
        if self.position_limits_rad is not None:
            lim = self.position_limits_rad
            if (len(lim) != 2 or not all(math.isfinite(v) for v in lim) or not lim[0] < lim[1]):
                raise SpecError("ActuatorSpec.position_limits_rad must be None or finite (lo, hi) "
                                f"with lo < hi, got {lim!r}")
        if self.command_limit_nm is not None and not (
                isinstance(self.command_limit_nm, (int, float)) and math.isfinite(self.command_limit_nm)
                and self.command_limit_nm > 0):
            raise SpecError("ActuatorSpec.command_limit_nm must be None or finite and > 0, "
                            f"got {self.command_limit_nm!r}")
        if not (isinstance(self.quick_stop_decel_rad_s2, (int, float)) and math.isfinite(self.quick_stop_decel_rad_s2)
                and self.quick_stop_decel_rad_s2 > 0):
            raise SpecError("ActuatorSpec.quick_stop_decel_rad_s2 must be finite and > 0, "
                            f"got {self.quick_stop_decel_rad_s2!r}")
        if not isinstance(self.brake_torque_permille, int) or not 0 <= self.brake_torque_permille <= I16_MAX:
            raise SpecError("ActuatorSpec.brake_torque_permille must be an int in 0..32767, "
                            f"got {self.brake_torque_permille!r}")
        if not isinstance(self.tpdo2_every, int) or not 1 <= self.tpdo2_every <= 240:
            raise SpecError(
                f"ActuatorSpec.tpdo2_every must be an int in 1..240, got {self.tpdo2_every!r}")

    # --- derived constants -------------------------------------------------------------
    @functools.cached_property
    def counts_per_output_rad(self) -> float:
        """Motor encoder counts per output-side radian."""
        return self.gear_ratio * self.counts_per_rev / _TWO_PI

    @functools.cached_property
    def joint_nm_per_permille(self) -> float:
        """Output-side Nm per ‰ of rated motor torque."""
        return self.rated_torque_nm * self.gear_ratio / 1000.0

    @property
    def quick_stop_decel_counts_s2(self) -> int:
        """0x6085 quick-stop deceleration in motor counts/s² (U32)."""
        return min(0xFFFFFFFF, max(1, round(self.quick_stop_decel_rad_s2 * self.counts_per_output_rad)))

    @property
    def mode_code(self) -> int:
        """CiA 402 modes of operation (0x6060) value: 10 for CST, 8 for CSP."""
        return 10 if self.mode == "cst" else 8

    # --- position ---------------------------------------------------------------------
    def rad_to_counts_checked(self, q_rad: float) -> tuple[int, bool]:
        """Output angle (rad) -> motor counts clamped to I32; returns (counts, clamped)."""
        return round_clamp_int(q_rad * self.counts_per_output_rad, I32_MIN, I32_MAX)

    def rad_to_counts(self, q_rad: float) -> int:
        """Output angle (rad) -> motor counts (I32-clamped, never wrapped)."""
        return self.rad_to_counts_checked(q_rad)[0]

    def counts_to_rad(self, counts: int) -> float:
        """Motor counts -> output angle (rad)."""
        return counts / self.counts_per_output_rad

    def position_command_counts(self, q_rad: float) -> tuple[int, bool]:
        """CSP target: clamp to ``position_limits_rad`` (if set) then to I32.

        Returns (counts, clamped). NaN is clamped to 0 rad (or the nearest limit).
        """
        clamped = False
        if math.isnan(q_rad):
            q_rad, clamped = 0.0, True
        if self.position_limits_rad is not None:
            lo, hi = self.position_limits_rad
            if q_rad < lo:
                q_rad, clamped = lo, True
            elif q_rad > hi:
                q_rad, clamped = hi, True
        counts, c2 = self.rad_to_counts_checked(q_rad)
        return counts, clamped or c2

    # --- velocity ---------------------------------------------------------------------
    def rad_s_to_counts_s(self, v_rad_s: float) -> int:
        """Output velocity (rad/s) -> motor counts/s (I32-clamped)."""
        return round_clamp_int(v_rad_s * self.counts_per_output_rad, I32_MIN, I32_MAX)[0]

    def counts_s_to_rad_s(self, v_counts_s: int) -> float:
        """Motor counts/s -> output velocity (rad/s)."""
        return v_counts_s / self.counts_per_output_rad

    # --- torque -----------------------------------------------------------------------
    @functools.cached_property
    def command_limit_permille(self) -> int:
        """Largest |target torque| ‰ a command may carry: ``max_torque_permille``, and (with
        ``command_limit_nm``) the largest step that stays within that bound (toward zero)."""
        m = self.max_torque_permille
        if self.command_limit_nm is None:
            return m
        return min(m, math.floor(self.command_limit_nm / self.joint_nm_per_permille + 1e-9))

    def joint_torque_nm_to_permille_checked(self, tau_nm: float) -> tuple[int, bool]:
        """Output torque (Nm) -> target torque ‰, nearest step, within ±command_limit_permille.

        A command at (or beyond) the bound is rounded toward zero, so the encoded value never
        leaves the bound (5.0 Nm at 18 mNm/‰ is 277 ‰ = 4.986 Nm, never 278 ‰ = 5.004 Nm).
        Returns (permille, clamped); NaN maps to 0 (counted as clamped); a command within the
        bound that only lost its rounding is not counted.
        """
        m = self.command_limit_permille
        x = tau_nm / self.joint_nm_per_permille
        if self.command_limit_nm is not None and not math.isnan(x):
            lim = self.command_limit_nm / self.joint_nm_per_permille
            if -lim - 1e-9 <= x <= lim + 1e-9:  # within the bound: never counted as clamped
                return min(max(round(x), -m), m), False
        return round_clamp_int(x, -m, m)

    def joint_torque_nm_to_permille(self, tau_nm: float) -> int:
        """Output torque (Nm) -> target torque ‰ (clamped to ±max_torque_permille)."""
        return self.joint_torque_nm_to_permille_checked(tau_nm)[0]

    def joint_torque_nm_to_actual_permille(self, tau_nm: float) -> int:
        """Output torque (Nm) -> *actual* torque ‰ for 0x6077 (clamped to I16 only)."""
        return round_clamp_int(tau_nm / self.joint_nm_per_permille, I16_MIN, I16_MAX)[0]

    def permille_to_joint_torque_nm(self, permille: int) -> float:
        """Torque ‰ of rated motor torque -> output torque (Nm)."""
        return permille * self.joint_nm_per_permille


@dataclass(frozen=True)
class BusSpec:
    """One physical CAN bus.

    Attributes:
        name: bus name, e.g. ``"wheels"`` or ``"arm"``.
        interface: ``"socketcan"``, ``"rover_hil_burst"``, ``"udp_multicast"`` or ``"virtual"``.
        channel: ``"can0"`` / multicast group ``"239.74.163.2"`` / any virtual channel name.
        port: UDP port (the two multicast interfaces only, required there; each bus its own).
        bitrate: nominal bit rate, bit/s (used by the load model; socketcan sets it outside).
        receive_own_messages: python-can ``receive_own_messages`` (must be False on udp_multicast).
    """

    name: str
    interface: Literal["socketcan", "rover_hil_burst", "udp_multicast", "virtual"]
    channel: str
    port: int | None = None
    bitrate: int = 1_000_000
    receive_own_messages: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise SpecError("BusSpec.name must be a non-empty string")
        if self.interface not in INTERFACES:
            raise SpecError(
                f"BusSpec.interface must be one of {INTERFACES}, got {self.interface!r}")
        if not isinstance(self.channel, str) or not self.channel:
            raise SpecError("BusSpec.channel must be a non-empty string")
        if self.interface in MULTICAST_INTERFACES:
            if not isinstance(self.port, int) or not 1 <= self.port <= 65535:
                raise SpecError(f"BusSpec.port must be an int in 1..65535 for {self.interface}, "
                                f"got {self.port!r}")
            if self.receive_own_messages:
                raise SpecError(f"BusSpec.receive_own_messages must be False for {self.interface}")
        elif self.port is not None:
            raise SpecError(f"BusSpec.port is only valid for {MULTICAST_INTERFACES}, got "
                            f"{self.port!r} with interface {self.interface!r}")
        if not isinstance(self.bitrate, int) or not 10_000 <= self.bitrate <= 1_000_000:
            raise SpecError(
                f"BusSpec.bitrate must be an int in 10000..1000000 bit/s, got {self.bitrate!r}")
