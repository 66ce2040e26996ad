"""The CLI's one error path: every failure of every subcommand leaves as one line and an exit code.

The library raises the project's error hierarchy (:mod:`rover_hil.errors`); this boundary turns
each exception into the exit code of DESIGN.md section 5 and one stderr line that names the file,
field or option (the exception's message does). Nothing else in the CLI needs its own
``try/except`` for these.

==============================  ====  =============================================================
raised                          exit  meaning
==============================  ====  =============================================================
:class:`ConfigError`            2     bad config, scenario or option value (the field is named)
:class:`ReplayError`            2     the file given is no log replay can use (misuse)
:class:`SafetyStop`             3     the run ended in the latched ``safe`` state
other :class:`RoverHilError`    1     a phase failed at run time (start-up, telemetry, a damaged log)
:class:`OSError`                1     a file could not be read or written (the file is named)
:class:`Interrupted`,          130   SIGTERM or Ctrl-C before the work was done (a daemon run's
``KeyboardInterrupt``                 signal is its orderly stop instead: 0 or 3)
anything else                   1     a bug: one line, and the traceback with ``-vv``
==============================  ====  =============================================================
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Mapping
from typing import Any

import click

from rover_hil.errors import (
    EXIT_FAILURE,
    EXIT_INTERRUPTED,
    EXIT_SAFE,
    EXIT_USAGE,
    ConfigError,
    Interrupted,
    ReplayError,
    RoverHilError,
    SafetyStop,
    StartupInterrupted,
)

log = logging.getLogger(__name__)


def exit_code_of(err: BaseException) -> int:
    """The exit code :class:`BoundaryGroup` gives ``err`` (the table of the module docstring)."""
    if isinstance(err, (KeyboardInterrupt, Interrupted, StartupInterrupted)):
        return EXIT_INTERRUPTED
    if isinstance(err, (ConfigError, ReplayError)):
        return EXIT_USAGE
    if isinstance(err, SafetyStop):
        return EXIT_SAFE
    return EXIT_FAILURE


def one_line(err: BaseException) -> str:
    """The message of ``err`` as one line (newlines folded), prefixed by what kind of failure."""
    if isinstance(err, KeyboardInterrupt):
        return "interrupted (SIGINT)"
    if isinstance(err, OSError) and not isinstance(err, RoverHilError):
        name = f"{err.filename}: " if err.filename else ""
        text = f"{name}{err.strerror or err}"
    else:
        text = str(err) or type(err).__name__
    text = " ".join(text.split())
    if isinstance(err, ConfigError):
        return f"config error: {text}"
    if isinstance(err, (RoverHilError, OSError, Interrupted)):
        return f"error: {text}"
    return (f"internal error: {type(err).__name__}: {text} "
            "(a bug in rover_hil: run again with -vv for the traceback and report it)")


def raise_on_sigterm() -> None:
    """SIGTERM raises :class:`Interrupted` in the main thread (as SIGINT raises
    ``KeyboardInterrupt``), so a command stopped before or after its run unwinds its ``finally``
    blocks (the emulator child is stopped, temporary files removed) and exits 130. A daemon run
    replaces the handler with its orderly stop for its duration (:class:`StopFlag`)."""
    import signal
    import threading

    def _raise(signum: int, _frame: Any) -> None:
        raise Interrupted(f"interrupted by {signal.Signals(signum).name}")

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise)


class BoundaryGroup(click.Group):
    """A click group whose subcommands' exceptions end as one line and an exit code.

    ``lazy_commands``: command name -> ``(module, attribute)`` of subcommands that are imported
    only when they are looked up (to run one, or for ``--help``): a command does not pay for
    importing every other command's module."""

    def __init__(self, *args: Any, lazy_commands: Mapping[str, tuple[str, str]] | None = None,
                 **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.lazy_commands = dict(lazy_commands or {})

    def list_commands(self, ctx: click.Context) -> list[str]:
        """Every command name, the lazy ones included (sorted, as click lists them)."""
        return sorted({*super().list_commands(ctx), *self.lazy_commands})

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        """The command ``cmd_name``; a lazy one's module is imported the first time."""
        cmd = super().get_command(ctx, cmd_name)
        if cmd is None and cmd_name in self.lazy_commands:
            module, attr = self.lazy_commands[cmd_name]
            cmd = getattr(importlib.import_module(module), attr)
            self.add_command(cmd, cmd_name)
        return cmd

    def invoke(self, ctx: click.Context) -> Any:
        """Run the subcommand; map what it raises (click's own usage errors pass through)."""
        try:
            return super().invoke(ctx)
        except (click.exceptions.ClickException, click.exceptions.Exit, click.exceptions.Abort):
            raise
        except (Exception, KeyboardInterrupt, Interrupted) as err:  # noqa: BLE001 - this is the boundary
            from rich.markup import escape

            from rover_hil.cli.common import err_console

            if not isinstance(err, (RoverHilError, OSError, KeyboardInterrupt, Interrupted)):
                log.debug("traceback of the internal error", exc_info=err)
            err_console.print(f"[bold red]{escape(one_line(err))}[/]")
            ctx.exit(exit_code_of(err))
