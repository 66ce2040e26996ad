"""The URDF as start-up reads it: loaded with pinocchio, its joints and frames tabled.

:func:`load_urdf_model` is the one place a URDF becomes a pinocchio model (planar root joint, as
the controller's model builds it); every problem is a :class:`rover_hil.errors.ConfigError`
naming the file: missing, not a regular file, not XML, or refused by pinocchio's URDF parser
(whose own diagnostics, printed by the C++ library to stderr, become the message instead).
:func:`describe_urdf` adds what the config is checked against: each movable joint's kind,
position limits and effort, the frame names and the wheel radius.

The joint names the controller's model drives (:func:`model_joint`) are the names
:class:`rover_hil.model.RoverModel` looks up.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import sys
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from rover_hil.config.rover import N_ARM, WHEEL_KEYS
from rover_hil.errors import ConfigError

__all__ = ["ARM_JOINTS", "MAX_URDF_BYTES", "UrdfDescription", "UrdfJoint", "describe_urdf",
           "load_urdf_model", "model_joint"]

#: the largest URDF read [bytes] (meshes are separate files; the LRU's URDF is ~15 kB)
MAX_URDF_BYTES = 16 << 20
#: the arm joints of the controller's model, in joint order
ARM_JOINTS = tuple(f"arm_joint_{i}" for i in range(1, N_ARM + 1))

JointKind = Literal["revolute", "continuous", "prismatic", "other"]


def model_joint(role: str, key: str | int) -> str:
    """The URDF joint the controller's model drives for an actuator: ``role`` ``"wheel"`` or
    ``"steer"`` with a wheel key (``"fl"`` ...), or ``"arm"`` with the 0-based joint index."""
    if role == "arm":
        return ARM_JOINTS[int(key)]
    return f"{role}_{key}_joint"


@dataclass(frozen=True)
class UrdfJoint:
    """One movable URDF joint: its kind, position limits (rad; None for a continuous joint) and
    effort limit (Nm for a rotational joint)."""

    name: str
    kind: JointKind
    lower: float | None
    upper: float | None
    effort: float


@dataclass(frozen=True)
class UrdfDescription:
    """What a config is checked against: the URDF's movable joints, frames and wheel radius [m]."""

    path: Path
    joints: Mapping[str, UrdfJoint]
    frames: frozenset[str]
    wheel_radius_m: float


@contextlib.contextmanager
def _c_stderr() -> Iterator[list[str]]:
    """Capture what C/C++ code writes to file descriptor 2 while the block runs (urdfdom prints
    its parse errors there); the lines are in the yielded list afterwards. Without a usable
    descriptor 2, nothing is captured."""
    lines: list[str] = []
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):
        yield lines
        return
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield lines
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            lines.extend(tmp.read(1 << 16).decode("utf-8", "replace").splitlines())


def _parser_errors(lines: list[str]) -> str:
    """The diagnostics of urdfdom as one phrase: its ``Error:`` lines, without source locations."""
    errs = [ln.split("Error:", 1)[1].strip() for ln in lines if "Error:" in ln]
    errs = [e for e in errs if e]
    return "; ".join(errs[:2])


def _check_file(p: Path) -> None:
    if not p.exists():
        raise ConfigError("URDF file not found; give the path of the rover's URDF (relative to "
                          "the config's folder)", source=str(p))
    if not p.is_file():
        raise ConfigError("not a regular file; give the path of the rover's URDF", source=str(p))
    if p.stat().st_size > MAX_URDF_BYTES:
        raise ConfigError(f"larger than {MAX_URDF_BYTES >> 20} MiB; not a URDF", source=str(p))
    try:
        root = ET.parse(p).getroot()
    except ET.ParseError as err:
        raise ConfigError(f"not a URDF: not valid XML ({err})", source=str(p)) from None
    except OSError as err:
        raise ConfigError(f"cannot read the URDF: {err.strerror or err}", source=str(p)) from None
    if root.tag != "robot":
        raise ConfigError(f"not a URDF: the top element is <{root.tag}>, valid: <robot>", source=str(p))


def load_urdf_model(path: str | Path) -> Any:
    """The URDF at ``path`` as a pinocchio model with a planar root joint (x, y, θ), as the
    controller's model builds it; :class:`ConfigError` naming the file on any problem."""
    import pinocchio as pin

    p = Path(path)
    _check_file(p)
    model: Any = None
    failure = ""
    with _c_stderr() as lines:
        try:
            model = pin.buildModelFromUrdf(str(p), pin.JointModelPlanar())
        except (ValueError, RuntimeError) as err:
            failure = " ".join(str(err).split())
    if model is None:
        why = _parser_errors(lines) or failure
        raise ConfigError(f"not a URDF pinocchio can load: {why}", source=str(p))
    if lines:  # a model loaded with diagnostics: pass them on, nothing is lost
        with contextlib.suppress(OSError):
            os.write(2, ("\n".join(lines) + "\n").encode())
    return model


def _kind(shortname: str) -> JointKind:
    if shortname.startswith(("JointModelRUB", "JointModelRevoluteUnbounded")):
        return "continuous"
    if shortname.startswith(("JointModelR", "JointModelRevolute")):
        return "revolute"
    if shortname.startswith(("JointModelP", "JointModelPrismatic")) and "Planar" not in shortname:
        return "prismatic"
    return "other"


def wheel_radius_from_urdf(path: str | Path) -> float:
    """Collision-cylinder radius of the four wheel links (all equal in the LRU URDF) [m].

    Read from the URDF text (no model): both the controller's model and the drives' command
    bounds (wheel force times radius) use it."""
    p = Path(path)
    try:
        root = ET.parse(p).getroot()
    except (OSError, ET.ParseError) as err:
        raise ConfigError(f"cannot read the URDF: {err}", source=str(p)) from None
    radii = []
    for key in WHEEL_KEYS:
        link = root.find(f"./link[@name='wheel_{key}']")
        cyl = None if link is None else link.find("./collision/geometry/cylinder")
        if cyl is None:
            raise ConfigError(f"URDF link 'wheel_{key}' needs a collision cylinder (wheel radius)",
                              source=str(p))
        try:
            r = float(cyl.attrib["radius"])
        except (KeyError, ValueError):
            raise ConfigError(f"URDF link 'wheel_{key}': the collision cylinder needs a numeric "
                              f"radius [m], got {cyl.attrib.get('radius')!r}", source=str(p)) from None
        if not (math.isfinite(r) and 0.0 < r <= 10.0):
            raise ConfigError(f"URDF link 'wheel_{key}': cylinder radius {r!r} m; valid: above 0 "
                              "up to 10 m", source=str(p))
        radii.append(r)
    if max(radii) - min(radii) > 1e-9:
        raise ConfigError(f"wheels must have equal radii, got {radii}", source=str(p))
    return radii[0]


def describe_urdf(path: str | Path) -> UrdfDescription:
    """Load the URDF at ``path`` (:func:`load_urdf_model`) and table its movable joints, frames
    and wheel radius; cached per file (path, modification time, size)."""
    p = Path(path).resolve()
    try:
        st = p.stat()
        key = (st.st_mtime_ns, st.st_size)
    except OSError:
        key = (0, 0)
    return _describe(str(p), *key)


@functools.lru_cache(maxsize=8)
def _describe(path: str, _mtime_ns: int, _size: int) -> UrdfDescription:
    model = load_urdf_model(path)
    joints: dict[str, UrdfJoint] = {}
    for jid in range(2, model.njoints):  # 0: universe, 1: the planar root
        j = model.joints[jid]
        kind = _kind(j.shortname())
        lo = up = None
        if kind in ("revolute", "prismatic"):
            lo, up = float(model.lowerPositionLimit[j.idx_q]), float(model.upperPositionLimit[j.idx_q])
            if not (math.isfinite(lo) and math.isfinite(up)):
                lo = up = None
        effort = float(model.effortLimit[j.idx_v]) if j.nv else math.inf
        joints[str(model.names[jid])] = UrdfJoint(str(model.names[jid]), kind, lo, up, effort)
    frames = frozenset(str(f.name) for f in model.frames)
    return UrdfDescription(Path(path), joints, frames, wheel_radius_from_urdf(path))
