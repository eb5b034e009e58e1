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


def print_run(results: dict) -> None:
    """The lines `harness run` (and `harness score`) print for one run: status, metrics, stats, files, a table row."""
    from harness.app.tables import markdown_table

    status = results["status"]
    line = f"{results['method']} on {results['dataset']}: {status}, registered {results['n_registered']}/{results['n_images']}"
    if results.get("error"):
        line += f" ({results['error']})"
    click.echo(line)
    metrics = {k: v for k, v in results.get("metrics", {}).items() if v is not None}
    if metrics:
        click.echo("  " + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in metrics.items()))
    stats = {k: v for k, v in results.get("stats", {}).items() if isinstance(v, (int, float))}
    if stats:
        click.echo("  " + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in stats.items()))
    click.echo(f"  time: {results['time_s'].get('total', 0):.1f} s; recording: {results['recording']}; json: {results['_json_path']}")
    if status == "ok" and metrics:
        click.echo(markdown_table([results]))
