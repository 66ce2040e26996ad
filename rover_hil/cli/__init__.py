"""The ``rover-hil`` command line (click): the only place that prints.

:func:`entry` is the console script (and ``python -m rover_hil.cli``); the click group itself is
:data:`rover_hil.cli.app.main`.
"""

from __future__ import annotations

import os
import sys

#: 128 + SIGINT (rover_hil.errors.EXIT_INTERRUPTED; repeated here so nothing is imported first)
_EXIT_INTERRUPTED = 130


def entry() -> None:
    """Run the ``rover-hil`` command; a Ctrl-C at any point ends in one line and exit 130.

    Two cases the click group cannot handle itself: Ctrl-C while the command's modules are still
    being imported (before the group exists), and CPython's own exit after an interrupt: a Ctrl-C
    that landed while ``replay`` loaded its log exited by SIGINT (-2) although the boundary had
    handled it and printed its line (CPython sets its unhandled-interrupt flag when the interrupt
    passes through some C-level entry points; which one here was not pinned down). An interrupted
    command therefore ends with ``os._exit(130)`` once its ``finally`` blocks and the ``atexit``
    handlers ran and the streams are flushed.
    """
    try:
        from rover_hil.cli.app import main

        main()
    except KeyboardInterrupt:
        sys.stderr.write("interrupted (SIGINT)\n")
        _exit_interrupted()
    except SystemExit as done:
        if done.code == _EXIT_INTERRUPTED:
            _exit_interrupted()
        raise


def _exit_interrupted() -> None:
    import atexit

    try:  # what a normal exit would still do (e.g. remove replay's temporary model folder)
        atexit._run_exitfuncs()
    except BaseException:  # noqa: BLE001 - a second Ctrl-C, a failing handler: leave all the same
        pass
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing more to say
            pass
    os._exit(_EXIT_INTERRUPTED)


__all__ = ["entry"]
