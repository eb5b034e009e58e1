"""The local backend: a bench's runs on this machine, one at a time in this process (jobs=1) or in worker processes.

With jobs > 1 each worker is a fresh interpreter (spawn: no forked torch/pycolmap thread state) pinned to its own
cores (CPU affinity: the machine's cores split evenly between the workers, so a run's threads, also those a
library starts for "every core", share only its cores) and, on CUDA, to one GPU (CUDA_VISIBLE_DEVICES, set before
torch starts); a run that declares a GPU waits for a worker whose GPU is free. The driver hands each idle worker
the next run and waits for any result or any worker's death. A worker that dies (a crash in a native library, the
OOM killer) fails only the run it held: that run goes to a fresh worker up to `retries` more times, then becomes a
failed row naming the exit status. SIGTERM and SIGHUP to the driver end the bench like Ctrl-C (between runs too):
the workers are told, write their runs as interrupted, and the interrupt propagates.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
from collections import Counter, deque
from dataclasses import dataclass, field
from multiprocessing.connection import wait
from pathlib import Path
from typing import Callable

from harness.app import runner
from harness.app.backends.common import (PlannedRun, execute_run, failed_row, remove_partial_files,
                                         uses_gpu)
from harness.core.cpus import available_cpus


def _worker_main(conn, cores: list[int], gpu: int | None) -> None:
    """A worker process: pin itself, then run what the driver sends until it sends None."""
    if cores and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, cores)
    if gpu is not None:
        os.environ["CUDA_VISIBLE_DEVICES"] = str(gpu)
    while True:
        try:
            run = conn.recv()
        except EOFError:  # the driver is gone
            return
        if run is None:
            return
        try:
            conn.send(("result", execute_run(run)))
        except runner.RunInterrupted as exc:
            conn.send(("interrupted", exc.signum))
            return


@dataclass
class _Worker:
    cores: list[int]
    gpu: int | None
    process: mp.process.BaseProcess | None = None
    conn: object = None
    run: PlannedRun | None = None
    attempts: Counter = field(default_factory=Counter)


class LocalBackend:
    """Runs on this machine: `jobs` at a time, each with an even share of the cores (`cpus_per_run`)."""

    name = "local"

    def __init__(self, jobs: int = 1, retries: int = 2) -> None:
        self.jobs = max(1, int(jobs))
        self.retries = max(0, int(retries))

    def __enter__(self) -> "LocalBackend":
        return self

    def __exit__(self, *exc_info) -> None:
        return None

    def describe(self) -> str:
        return f"local, {self.jobs} at a time, {self.cpus_per_run()} of {available_cpus()} cores each"

    def cpus_per_run(self) -> int:
        return max(1, available_cpus() // self.jobs)

    def gpus_available(self, device: str) -> int:
        """GPUs a torch run may hold: the CUDA device count when the device resolves to CUDA, else 0."""
        if runner.resolve_device(device) != "cuda":
            return 0
        import torch

        return int(torch.cuda.device_count())

    def plan(self, plan_fn: Callable[..., list[PlannedRun]], **kwargs) -> list[PlannedRun]:
        """The bench's plan, checked here (datasets resolve under this machine's data root). The device is
        resolved (torch imported) only when a torch method is in the plan."""
        wants_gpu = any(uses_gpu(v.method) for v in kwargs["variants"])
        gpu = wants_gpu and self.gpus_available(kwargs["device"]) > 0
        return plan_fn(cpus=self.cpus_per_run(), gpu=gpu, **kwargs)

    def run(self, runs: list[PlannedRun], bench_dir: Path, on_result: Callable[[PlannedRun, dict], None]) -> None:
        """Run `runs` (their files go to their request's out_dir, the bench folder); `on_result(run, result)` as
        each ends, exactly once per run."""
        with runner.signals_as_interrupts():
            if self.jobs == 1 or len(runs) == 1:
                for run in runs:
                    on_result(run, execute_run(run))
            else:
                self._run_in_workers(runs, on_result)

    def _slots(self, n_workers: int, n_gpus: int) -> list[_Worker]:
        cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
        share = self.cpus_per_run()
        slots = []
        for k in range(n_workers):
            mine = [cores[(k * share + i) % len(cores)] for i in range(share)] if cores else []
            slots.append(_Worker(sorted(set(mine)), k % n_gpus if n_gpus else None))
        return slots

    def _run_in_workers(self, runs: list[PlannedRun], on_result) -> None:
        ctx = mp.get_context("spawn")
        n_gpus = self.gpus_available(runs[0].req.device) if any(r.gpus for r in runs) else 0
        workers = self._slots(min(self.jobs, len(runs)), n_gpus)
        queue: deque[PlannedRun] = deque(runs)
        deaths: Counter = Counter()

        def start(worker: _Worker) -> None:
            parent, child = ctx.Pipe()
            process = ctx.Process(target=_worker_main, args=(child, worker.cores, worker.gpu), daemon=True)
            process.start()
            child.close()
            worker.process, worker.conn, worker.run = process, parent, None

        def next_run_for(worker: _Worker) -> PlannedRun | None:
            busy_gpus = {w.gpu for w in workers if w.run is not None and w.run.gpus}
            for run in queue:
                if not run.gpus or (worker.gpu is not None and worker.gpu not in busy_gpus):
                    queue.remove(run)
                    return run
            return None

        try:
            for worker in workers:
                start(worker)
            while queue or any(w.run is not None for w in workers):
                for worker in workers:
                    if worker.run is None and queue:
                        worker.run = next_run_for(worker)
                        if worker.run is not None:
                            worker.conn.send(worker.run)
                busy = [w for w in workers if w.run is not None]
                ready = wait([w.conn for w in busy] + [w.process.sentinel for w in busy])
                for worker in busy:
                    if worker.conn in ready or worker.conn.poll():
                        try:
                            kind, payload = worker.conn.recv()
                        except (EOFError, OSError):
                            kind, payload = "died", None
                        if kind == "interrupted":
                            raise runner.RunInterrupted(payload)
                        if kind == "result":
                            run, worker.run = worker.run, None
                            on_result(run, payload)
                            continue
                    if worker.run is not None and (worker.process.sentinel in ready or not worker.process.is_alive()):
                        worker.process.join()
                        run, code = worker.run, worker.process.exitcode
                        deaths[run.run_key] += 1
                        remove_partial_files(run, run.req.out_dir)
                        if deaths[run.run_key] > self.retries:
                            on_result(run, failed_row(run, f"its worker process died (exit status {code}) "
                                                           f"{deaths[run.run_key]} times"))
                        else:  # its own files are gone; the retry may write where it wrote
                            queue.appendleft(dataclasses.replace(run, req=dataclasses.replace(run.req, force=True)))
                        start(worker)
        finally:
            self._stop(workers)

    @staticmethod
    def _stop(workers: list[_Worker]) -> None:
        """Stop the workers: idle ones are told to leave; one still running a run (an interrupted bench) gets
        SIGTERM, which the runner turns into an interrupted run with its files written, then SIGKILL if it hangs."""
        for worker in workers:
            if worker.process is None or not worker.process.is_alive():
                continue
            if worker.run is None:
                try:
                    worker.conn.send(None)
                except OSError:
                    pass
            else:
                worker.process.terminate()
        for worker in workers:
            if worker.process is not None:
                worker.process.join(timeout=30)
                if worker.process.is_alive():
                    worker.process.kill()
                    worker.process.join()
