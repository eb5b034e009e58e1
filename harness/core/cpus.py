"""How many CPUs this process may use.

`os.cpu_count()` counts the machine's cores; a process pinned to fewer (taskset, a bench worker held to its share,
a Ray task, a container's cpuset) must size its thread pools by its affinity instead, or N threads share a share of
the cores and the time column is inflated.
"""

from __future__ import annotations

import os


def available_cpus() -> int:
    """CPUs in this process's affinity mask (Linux), else os.cpu_count(); at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)
