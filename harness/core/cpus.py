"""How many CPUs this process may use.

`os.cpu_count()` counts the machine's cores; a process pinned to fewer (taskset, a bench worker held to its share,
a Ray task, a container's cpuset) must size its thread pools by its affinity instead, or N threads share a share of
the cores and the time column is inflated.
"""

from __future__ import annotations

import os


def available_cpus() -> int:
    """CPUs in this process's affinity mask (Linux), else os.cpu_count(), capped by $HARNESS_CPUS when that is a
    positive integer (a bench sets it to the run's share: Ray does not pin its tasks to cores); at least 1."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        n = os.cpu_count() or 1
    share = os.environ.get("HARNESS_CPUS", "").strip()
    if share.isdigit() and int(share) > 0:
        n = min(n, int(share))
    return max(1, n)
