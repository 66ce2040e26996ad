"""The ``rover-hil`` command line (click): the only place that prints.

:func:`entry` is the console script (and ``python -m rover_hil.cli``); the click group itself is
:data:`rover_hil.cli.app.main`.
"""

from __future__ import annotations

import os
import sys

#: 128 + SIGINT (rover_hil.errors.EXIT_INTERRUPTED; repeated here so nothing is imported first)
_EXIT_INTERRUPTED = 130
#: set by :func:`skip_teardown_at_exit` (a command asks; :func:`entry` decides)
_skip_teardown = False


def skip_teardown_at_exit() -> None:
    """Let :func:`entry` end this process without the interpreter's teardown once the command
    is done (for a command whose process then only frees memory: ``replay``).

    The teardown frees every object and module one by one (~0.1 s after a replay: the control
    stack's extension modules and the run's data); the operating system takes it all back at
    once. What a normal exit does that matters still happens: every ``atexit`` handler (the
    temporary model folder, logging), stdout and stderr flushed, the same exit code. It only
    applies when the command ends through :func:`entry` (the console script, ``python -m
    rover_hil.cli``; never in-process, e.g. click's test runner), with no thread left that a
    normal exit would wait for, no profiler or tracer (cProfile, coverage) that writes its
    results after the program, an integer exit code and streams that flush."""
    global _skip_teardown
    _skip_teardown = True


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
    global _skip_teardown
    _skip_teardown = False
    try:
        from rover_hil.cli.app import main

        main()
    except KeyboardInterrupt:
        sys.stderr.write("interrupted (SIGINT)\n")
        _exit_interrupted()
    except SystemExit as done:
        if done.code == _EXIT_INTERRUPTED:
            _exit_interrupted()
        code = done.code
        if _skip_teardown and (code is None or isinstance(code, int)) and _teardown_skippable():
            _exit_without_teardown(code or 0)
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


def _teardown_skippable() -> bool:
    """Whether a normal exit (with an integer code: a message is Python's to print) would do
    nothing but run the ``atexit`` handlers, flush the streams and free memory (see
    :func:`skip_teardown_at_exit`)."""
    import threading

    if sys.getprofile() is not None or sys.gettrace() is not None:
        return False
    main = threading.main_thread()
    return all(t is main or t.daemon for t in threading.enumerate())


def _exit_without_teardown(code: int) -> None:
    """Run the ``atexit`` handlers, flush stdout and stderr, and end the process with ``code``;
    returns (and the caller exits normally) if a stream does not flush (a closed pipe: Python's
    own exit reports it)."""
    import atexit

    atexit._run_exitfuncs()  # (a failing handler is reported, as at a normal exit)
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (OSError, ValueError):
        return
    os._exit(code)


__all__ = ["entry"]
