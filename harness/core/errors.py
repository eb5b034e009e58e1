"""User-facing errors: one line, no traceback (the CLI prints `error: <message>`)."""

from __future__ import annotations

import difflib


class HarnessError(Exception):
    """An error caused by the user's input (bad name, bad file, bad option).

    The message must be one line that names the file or thing at fault and the problem.
    """


def suggest(name: str, choices: list[str] | tuple[str, ...]) -> str:
    """Return ' (did you mean: a, b?)' for the nearest names in `choices`, or ''."""
    close = difflib.get_close_matches(name, list(choices), n=3, cutoff=0.5)
    return f" (did you mean: {', '.join(close)}?)" if close else ""
