"""Command-line interface: ``ballplate <command>``.

Errors the user can fix print one line on stderr and exit with code 2; runtime
failures exit 1; no traceback reaches the user.
"""

from __future__ import annotations

import sys

import click

from ballplate import __version__
from ballplate.params import ParamsError


class UserError(click.ClickException):
    """A one-line, user-fixable error: exit code 2."""

    exit_code = 2

    def show(self, file=None) -> None:  # noqa: D102 - one line, no "Error:" decoration twice
        click.echo(f"ballplate: error: {self.message}", err=True)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="ballplate")
def main() -> None:
    """Ball-and-plate positioning control with visual feedback.

    \b
    Examples:
      ballplate demo                       # the whole loop on the simulator
      ballplate calibrate data/table1.csv  # DLT calibration from a CSV
    """


def run() -> None:  # pragma: no cover - thin wrapper for python -m
    try:
        main(standalone_mode=True)
    except ParamsError as exc:
        click.echo(f"ballplate: error: {exc}", err=True)
        sys.exit(2)


# ---- commands are added below, one block each --------------------------------
