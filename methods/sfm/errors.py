"""Exceptions of the SfM estimators."""

from __future__ import annotations


class DegenerateError(ValueError):
    """The input does not determine the requested quantity (too few points, all points on a plane for
    the 8-point algorithm, pure rotation without baseline, ...). Raised instead of returning an answer
    that only looks right."""
