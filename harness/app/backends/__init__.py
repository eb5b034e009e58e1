"""Where a bench's runs execute: `local` (this machine, the default; no Ray needed) or `ray` (a Ray cluster).

A backend is a context manager (`with backend:` connects, for Ray) and offers:
    cpus_per_run()                   the CPU share each run declares
    plan(plan_fn, **kwargs)          the bench's checked plan (harness.app.bench.plan), made where the data is
    run(runs, bench_dir, on_result)  executes the runs; on_result(run, result) once per run as each ends, with the
                                     run's files already under bench_dir
    describe()                       one line for the progress display
"""

from __future__ import annotations

import importlib.util

from harness.core.errors import HarnessError

BACKENDS = ("local", "ray")


def get_backend(name: str, *, jobs: int = 1, address: str | None = None, cpus_per_run: int | None = None,
                retries: int = 2):
    """The backend `name`: LocalBackend(jobs) or RayBackend(address, cpus_per_run). HarnessError on bad options."""
    if name == "local":
        if address is not None:
            raise HarnessError("--address applies to --backend ray only")
        if cpus_per_run is not None:
            raise HarnessError("--cpus-per-run applies to --backend ray only (locally each run gets cores / --jobs)")
        from harness.app.backends.local import LocalBackend

        return LocalBackend(jobs, retries)
    if name == "ray":
        if jobs != 1:
            raise HarnessError("--jobs applies to --backend local only (on Ray the cluster's CPUs set how many run "
                               "at once; --cpus-per-run sets each run's share)")
        if importlib.util.find_spec("ray") is None:
            raise HarnessError("--backend ray needs Ray: pip install 'pose-harness[ray]'")
        from harness.app.backends.ray import RayBackend

        return RayBackend(address or "auto", cpus_per_run or 1, retries)
    raise HarnessError(f"--backend {name}: expected one of {', '.join(BACKENDS)}")
