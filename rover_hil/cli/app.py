"""``rover-hil``: the command group; each subcommand lives in its own module (as cantools does).

=====================  ==========================================
``run``                :mod:`rover_hil.cli.run`
``sim``                :mod:`rover_hil.cli.sim`
``emulator``           :mod:`rover_hil.cli.emulator`
``monitor``            :mod:`rover_hil.cli.monitor`
``check-config``       :mod:`rover_hil.cli.check`
``bench``              :mod:`rover_hil.cli.bench`
``log``                :mod:`rover_hil.cli.log`
``replay``, ``golden`` :mod:`rover_hil.cli.replay`
``plot``, ``experiments``  :mod:`rover_hil.cli.experiments`
=====================  ==========================================

Every subcommand's failures leave through :mod:`rover_hil.cli.boundary` (one line, one exit code).
A subcommand's module is imported only when that command runs (or for ``--help``):
:data:`COMMANDS`.
"""

from __future__ import annotations

import click

from rover_hil import __version__
from rover_hil.cli.boundary import BoundaryGroup, raise_on_sigterm
from rover_hil.cli.common import setup_logging

#: command name -> (module, attribute) of its click command
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("rover_hil.cli.run", "run"),
    "sim": ("rover_hil.cli.sim", "sim"),
    "emulator": ("rover_hil.cli.emulator", "emulator"),
    "monitor": ("rover_hil.cli.monitor", "monitor"),
    "check-config": ("rover_hil.cli.check", "check_config"),
    "bench": ("rover_hil.cli.bench", "bench"),
    "log": ("rover_hil.cli.log", "log_group"),
    "replay": ("rover_hil.cli.replay", "replay"),
    "golden": ("rover_hil.cli.replay", "golden"),
    "plot": ("rover_hil.cli.experiments", "plot_cmd"),
    "experiments": ("rover_hil.cli.experiments", "experiments_cmd"),
}


@click.group(cls=BoundaryGroup, lazy_commands=COMMANDS,
             context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="rover-hil")
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug).")
def main(verbose: int) -> None:
    """rover_hil: whole-body impedance control of a rover with an arm, over CANopen CiA 402.

    Start with `rover-hil sim`: the emulator and the daemon on the embedded default config.

    Exit codes: 0 ok, 1 runtime failure, 2 bad usage or bad config, 3 safety stop, 130 interrupted.
    """
    setup_logging(verbose)
    raise_on_sigterm()


if __name__ == "__main__":
    main()
