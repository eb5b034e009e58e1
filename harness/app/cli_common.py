"""What every `harness` subcommand shares: one-line user errors, exit statuses, the console, common options.

Subcommands live in harness/app/cli.py and in harness/app/commands/<name>.py (added to the group in cli.py); they
import heavy modules only inside their functions, so `harness --help` stays light.
"""

from __future__ import annotations

import functools
import signal
import sys

import click

from harness.core.errors import HarnessError


def console():
    from rich.console import Console

    return Console(stderr=True)


def user_errors(fn):
    """Turn HarnessError (and Ctrl-C) into one line and an exit status, unless --debug."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        ctx = click.get_current_context()
        debug = (ctx.find_root().params or {}).get("debug", False)
        try:
            return fn(*args, **kwargs)
        except HarnessError as exc:
            if debug:
                raise
            click.echo(f"error: {exc}", err=True)
            sys.exit(2)
        except KeyboardInterrupt as exc:
            signum = getattr(exc, "signum", signal.SIGINT)
            if getattr(exc, "written", False):
                click.echo("interrupted: results written with status 'interrupted'", err=True)
            else:
                click.echo("interrupted: nothing was written", err=True)
            sys.exit(128 + int(signum))

    return wrapper


def check_datasets_package() -> None:
    from harness.app.compat import check_datasets_package

    check_datasets_package()


