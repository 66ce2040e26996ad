"""Error hierarchy of ``rover_hil``: one base, grouped by phase.

Expected run-time failures (an infeasible QP, a stale node) are *values* (status enums in result
objects), never exceptions. Exceptions are for misuse and for phases that cannot continue.
"""

from __future__ import annotations

#: Exit codes of every command (DESIGN.md section 5): ok, runtime failure, bad usage or bad
#: config, safety stop.
EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_SAFE = 0, 1, 2, 3
#: A stop signal (SIGTERM, SIGINT / Ctrl-C) ended a command before its work was done (start-up,
#: a replay, a merge): 128 + SIGINT, as shells report Ctrl-C. A signal *during* a daemon run is
#: its orderly stop instead (exit 0, or 3 when it ended in ``safe``). docs/departures.md.
EXIT_INTERRUPTED = 130


class RoverHilError(Exception):
    """Base of every exception raised by ``rover_hil``."""


class ConfigError(RoverHilError):
    """A config or scenario file is invalid. The message names the field and the valid choices.

    The CLI maps it to exit code 2.
    """

    def __init__(self, message: str, *, source: str | None = None) -> None:
        self.source = source
        super().__init__(f"{source}: {message}" if source else message)


class ModelError(RoverHilError):
    """The robot description cannot be turned into the controller's model (missing joint, frame...)."""


class ControlError(RoverHilError):
    """Misuse of ``rover_hil.control`` or the model (bad shapes, unknown solver, ...)."""


class StartupError(RoverHilError):
    """Bringing the drives up failed (SDO read-back, enable sequence timeout...). Exit code 1."""


class Interrupted(BaseException):
    """A stop signal (SIGTERM) arrived before the command's work was done; exit code
    :data:`EXIT_INTERRUPTED`. Raised from the signal handler at any point, so it is *not* a
    :class:`RoverHilError` (an ``Exception``): like ``KeyboardInterrupt``, no library
    ``except Exception`` may swallow it."""


class StartupInterrupted(StartupError):
    """SIGTERM/SIGINT arrived before the first control cycle: start-up stopped at its next step,
    no cycle ran and every drive was left disabled (exit :data:`EXIT_INTERRUPTED`)."""


class LifecycleError(RoverHilError, RuntimeError):
    """Misuse of the daemon's lifecycle (a transition the state machine does not allow)."""


class ReplayError(RoverHilError):
    """Misuse of replay: the file is missing, is no rover_hil log, or lacks what replay needs."""


class SafetyStop(RoverHilError):
    """The run ended in the latched ``safe`` state. The CLI maps it to exit code 3."""
