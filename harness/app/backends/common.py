"""What both backends share: a planned run, the resources it declares, and how one run executes on a worker.

A planned run (`PlannedRun`) is a checked `runner.RunRequest` with its run key, its labels and the CPUs and GPUs it
declares. `execute_run` is the one function a worker calls, on this machine or on a Ray node: it holds the run's
compute threads to its CPU share, runs it, turns any failure into a row (a bench always ends with one row per
planned run), and adds the run's `bench` record (label, resources, machine, start and end times) to its results
and its JSON, so `harness compare` on the bench folder rebuilds the same table, sharing column included.
"""

from __future__ import annotations

import os
import shutil
import socket
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from harness.app import runner
from harness.core.atomic import atomic_write_json
from harness.core.errors import HarnessError

# The torch methods: the ones that hold a GPU when the device is CUDA (the others run on the CPU whatever --device
# says). A flag on the method class would say this where the method is written; the Method contract has none yet.
GPU_METHODS = frozenset({"barf", "nerfmm", "nerf", "transnet"})

def uses_gpu(method: str) -> bool:
    """Whether runs of `method` hold a GPU when the device is CUDA."""
    return method in GPU_METHODS


# Read by OpenMP (torch, OpenCV's and numpy's BLAS builds), OpenBLAS, MKL and OpenCV when they start their thread
# pools: libraries first loaded inside a run start with the run's share.
# HARNESS_CPUS: the share that "every core" options (colmap num_threads=-1, sfm threads=0) size themselves by
# (harness.core.cpus.available_cpus); on Ray, which does not pin tasks to cores, it is what holds them to the share.
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OPENCV_FOR_THREADS_NUM", "HARNESS_CPUS")


@dataclass
class PlannedRun:
    """One checked run of a bench.

    req:      the request (out_dir: the bench folder; run_id: s<seed>-<key[:10]>)
    run_key:  runner.run_key of the request, as planned
    label:    "<table label> on <dataset> seed <seed>", for messages and the plan listing
    variant:  the table's method column: method, [preset] unless default, and a sweep's option values
    cpus:     CPU cores the run may use (its threads are held to them)
    gpus:     GPUs it holds (1 for a torch method on CUDA, else 0)
    """

    req: runner.RunRequest
    run_key: str
    label: str
    variant: str
    cpus: int
    gpus: int = 0

    @property
    def rel_dir(self) -> Path:
        """The run's folder relative to the bench folder (runner.prepare's layout)."""
        return Path(runner.safe_name(self.req.dataset)) / runner.safe_name(self.req.method)

    def json_path(self, bench_dir: Path) -> Path:
        return Path(bench_dir) / self.rel_dir / f"{self.req.run_id}.json"


def failed_row(run: PlannedRun, error: str, status: str = "failed") -> dict:
    """The row of a run that left no results JSON (bad data found at load time, a lost worker)."""
    req = run.req
    return {"method": req.method, "dataset": req.dataset, "preset": req.preset, "seed": req.seed,
            "status": status, "error": error, "n_images": 0, "n_registered": 0, "metrics": {}, "time_s": {},
            "run_id": req.run_id, "run_key": run.run_key}


def remove_partial_files(run: PlannedRun, bench_dir: Path) -> None:
    """Remove what a run whose process died left in the bench folder (an open .rrd, an .npz before its JSON), so
    no recording stays without its JSON; a retry writes them anew."""
    stem = Path(bench_dir) / run.rel_dir / run.req.run_id
    for ext in ("json", "npz", "rrd"):
        stem.with_name(f"{stem.name}.{ext}").unlink(missing_ok=True)
    shutil.rmtree(stem.with_name(f"{stem.name}.files"), ignore_errors=True)


@contextmanager
def thread_limits(cpus: int):
    """Hold this process's compute threads to `cpus` for the block, restoring the previous limits after.

    Libraries already loaded are limited directly (threadpoolctl for BLAS and OpenMP pools, torch's intra-op
    threads, OpenCV's pool); libraries a method loads during the run read the THREAD_ENV variables when they
    start. Options meaning "every core" (colmap's num_threads=-1, sfm's threads=0) read HARNESS_CPUS, so they
    take the share too.
    """
    from threadpoolctl import threadpool_limits

    cpus = max(1, int(cpus))
    saved_env = {name: os.environ.get(name) for name in THREAD_ENV}
    os.environ.update({name: str(cpus) for name in THREAD_ENV})
    torch = sys.modules.get("torch")
    cv2 = sys.modules.get("cv2")
    torch_before = torch.get_num_threads() if torch is not None else None
    cv2_before = cv2.getNumThreads() if cv2 is not None else None
    try:
        with threadpool_limits(limits=cpus):
            if torch is not None:
                torch.set_num_threads(cpus)
            if cv2 is not None:
                cv2.setNumThreads(cpus)
            yield
    finally:
        for name, value in saved_env.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
        if torch_before is not None:
            torch.set_num_threads(torch_before)
        if cv2_before is not None:
            cv2.setNumThreads(cv2_before)


def execute_run(run: PlannedRun, machine: str | None = None) -> dict:
    """Run one planned run here, within its CPU share; returns its results (a row, whatever happened).

    The run is prepared again here and must resolve to its planned run key (the same data and code as when it was
    planned). A failure before the method starts (a scene that fails to load, a bug) becomes a failed row; an
    interrupt propagates (runner.RunInterrupted). When the run wrote its JSON, the JSON gets the `bench` record too.
    `machine`: what the sharing column counts runs per (default: this host's name; a Ray node id on Ray).
    """
    started = time.time()
    try:
        prepared = runner.prepare(run.req)
        if prepared.run_key != run.run_key:
            raise HarnessError(f"{run.label} resolves to run key {prepared.run_key} here, {run.run_key} when "
                               f"planned: its data or the harness differ between the planning machine and this one")
        with thread_limits(run.cpus):
            result = runner.run(prepared)
    except HarnessError as exc:
        result = failed_row(run, str(exc))
    except runner.RunInterrupted:
        raise
    except Exception as exc:  # noqa: BLE001 - a bench must end with its table
        result = failed_row(run, f"{type(exc).__name__}: {exc}".splitlines()[0])
    result["bench"] = {"label": run.variant, "cpus": run.cpus, "gpus": run.gpus,
                       "machine": machine or socket.gethostname(), "pid": os.getpid(),
                       "started_unix": started, "ended_unix": time.time()}
    json_path = result.get("_json_path")
    if json_path:
        try:
            atomic_write_json(Path(json_path), {k: v for k, v in result.items() if not k.startswith("_")})
        except OSError:
            pass  # the runner's JSON stays, complete: the run's record lacks only its sharing data
    return result
