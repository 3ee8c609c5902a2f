"""Command-line interface: ``ballplate <command>``.

Errors the user can fix print one line on stderr and exit with code 2; runtime
failures exit 1; no traceback reaches the user.
"""

from __future__ import annotations

import os

import click

from ballplate import __version__
from ballplate.params import ParamsError


class UserError(click.ClickException):
    """A one-line, user-fixable error: exit code 2."""

    exit_code = 2

    def show(self, file=None) -> None:
        click.echo(f"ballplate: error: {self.message}", err=True)


class RuntimeFailure(click.ClickException):
    """A failure at run time (device gone, run aborted): exit code 1, one line."""

    exit_code = 1

    def show(self, file=None) -> None:
        click.echo(f"ballplate: failed: {self.message}", err=True)


def _is_user_error(exc: BaseException) -> bool:
    """Errors of ballplate's own input-checking classes (ValueError subclasses)."""
    cls = type(exc)
    return (
        isinstance(exc, ValueError)
        and cls is not ValueError
        and cls.__module__.startswith("ballplate")
    )


class _Group(click.Group):
    """Turns ballplate's input errors into exit 2 and other failures into exit 1,
    one line each, never a traceback (set BALLPLATE_DEBUG=1 to see it)."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except click.exceptions.Exit:
            raise
        except (click.ClickException, click.Abort, KeyboardInterrupt):
            raise
        except Exception as exc:
            if os.environ.get("BALLPLATE_DEBUG"):
                raise
            if _is_user_error(exc) or isinstance(exc, ParamsError):
                raise UserError(str(exc)) from None
            if isinstance(exc, FileNotFoundError):
                raise UserError(f"{exc.filename}: no such file") from None
            raise RuntimeFailure(f"{type(exc).__name__}: {exc}") from None


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="ballplate")
def main() -> None:
    """Ball-and-plate positioning control with visual feedback.

    \b
    Examples:
      ballplate demo                       # the whole loop on the simulator
      ballplate calibrate data/table1.csv  # DLT calibration from a CSV
    """


# ---- commands are added below, one block each --------------------------------
