"""The Ray backend: a bench's runs as Ray tasks on an existing cluster (`--backend ray --address auto|HOST:PORT`).

Imported only for --backend ray (Ray is the optional extra `pose-harness[ray]`). What happens where:
- The plan is checked on a node, as one task: datasets resolve under the nodes' data root (every node has the same
  layout), so the driver needs no data; the driver only checks and writes its bench folder.
- Each run is a task declaring `num_cpus` (its share) and `num_gpus` (1 for a torch method on CUDA); on its node it
  writes into a temporary folder, checks that it resolves to the planned run key (same data, same harness), runs
  within its thread share, and returns its results and every file it wrote (.json, .npz, .rrd, artifacts) as
  bytes. The driver writes them under --out, the JSON last, its paths rebased there: no shared file system.
- A task whose worker or node is lost is retried by Ray (`max_retries`); after the retries it is a failed row with
  the error, so a bench still ends with one row per planned run. A run the method itself fails is not retried.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import socket
import tempfile
from pathlib import Path
from typing import Callable

import ray

from harness.app import runner
from harness.app.backends.common import PlannedRun, execute_run, failed_row, uses_gpu
from harness.core.atomic import atomic_write_bytes, atomic_write_json
from harness.core.errors import HarnessError

CONNECT_TIMEOUT_S = 3.0


@ray.remote(num_cpus=1)
def _plan_on_node(plan_fn: Callable[..., list[PlannedRun]], kwargs: dict) -> tuple[str, object]:
    """The plan checked on a node, into a scratch out_dir (the driver's folder does not exist there)."""
    scratch = tempfile.mkdtemp(prefix="pose-harness-plan-")
    try:
        return "ok", plan_fn(**{**kwargs, "out_dir": Path(scratch)})
    except HarnessError as exc:
        return "error", str(exc)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


@ray.remote
def _run_on_node(run: PlannedRun) -> dict:
    """One run on this node; returns {"result", "files": {relative path: bytes}, "root": the scratch folder}."""
    scratch = Path(tempfile.mkdtemp(prefix="pose-harness-ray-"))
    try:
        here = dataclasses.replace(run, req=dataclasses.replace(run.req, out_dir=scratch))
        try:
            result = execute_run(here, machine=ray.get_runtime_context().get_node_id())
        except runner.RunInterrupted as exc:
            # the node is being stopped (SIGTERM): leave as a lost worker does, so Ray retries the run elsewhere
            shutil.rmtree(scratch, ignore_errors=True)
            os._exit(128 + exc.signum)
        files = {str(p.relative_to(scratch)): p.read_bytes() for p in sorted(scratch.rglob("*")) if p.is_file()}
        return {"result": result, "files": files, "root": str(scratch)}
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _rebase(obj, old_root: str, new_root: Path):
    """`obj` with every string path under `old_root` moved under `new_root` (the run's JSON, recursively)."""
    if isinstance(obj, dict):
        return {k: _rebase(v, old_root, new_root) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_rebase(v, old_root, new_root) for v in obj]
    if isinstance(obj, str) and (obj == old_root or obj.startswith(old_root + os.sep)):
        return str(new_root / os.path.relpath(obj, old_root))
    return obj


def _resolve_address(address: str) -> tuple[str, str, int]:
    """(address for ray.init, host, port); 'auto' is RAY_ADDRESS or the cluster `ray start` left on this machine."""
    target = address
    if address == "auto":
        from ray._private.services import get_ray_address_from_environment

        try:
            target = get_ray_address_from_environment("auto", None)
        except ConnectionError:
            raise HarnessError("--address auto: no running Ray cluster found (start one with `ray start --head`, "
                               "set RAY_ADDRESS, or give --address HOST:PORT)") from None
    host, sep, port = str(target).rpartition(":")
    if not sep or not host or not port.isdigit():
        raise HarnessError(f"--address {address}: expected auto or HOST:PORT")
    return target, host.strip("[]"), int(port)


class RayBackend:
    """Runs as Ray tasks; `cpus_per_run` CPUs each (and a GPU for torch methods on CUDA), `retries` after a loss."""

    name = "ray"

    def __init__(self, address: str = "auto", cpus_per_run: int = 1, retries: int = 2) -> None:
        self.address = address
        self.cpus = max(1, int(cpus_per_run))
        self.retries = max(0, int(retries))
        self._resources: dict = {}

    def describe(self) -> str:
        nodes = sum(1 for n in ray.nodes() if n.get("Alive"))
        cpus = self._resources.get("CPU", 0)
        return f"ray at {self.address}, {nodes} node(s), {cpus:g} CPUs, {self.cpus} per run"

    def cpus_per_run(self) -> int:
        return self.cpus

    def __enter__(self) -> "RayBackend":
        """Connect to the cluster: one line naming the address, within seconds, when nothing answers there."""
        target, host, port = _resolve_address(self.address)
        try:
            socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S).close()
        except OSError as exc:
            reason = exc.strerror or type(exc).__name__
            raise HarnessError(f"--address {self.address}: no Ray cluster answers at {host}:{port} ({reason})") from None
        try:
            ray.init(address=target, log_to_driver=False, logging_level=logging.WARNING)
        except Exception as exc:  # noqa: BLE001 - Ray raises several kinds here (version mismatch, not a GCS)
            message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise HarnessError(f"--address {self.address}: could not join the Ray cluster ({message})") from None
        self._resources = ray.cluster_resources()
        return self

    def __exit__(self, *exc_info) -> None:
        ray.shutdown()

    def gpus_available(self, device: str) -> int:
        gpus = int(self._resources.get("GPU", 0))
        if device == "cuda" and not gpus:
            raise HarnessError("--device cuda: the Ray cluster has no GPU")
        return 0 if device == "cpu" else gpus

    def plan(self, plan_fn: Callable[..., list[PlannedRun]], **kwargs) -> list[PlannedRun]:
        """The plan, checked on a node (HarnessError as there); the runs' out_dir set back to the driver's."""
        bench_dir = kwargs["out_dir"]
        wants_gpu = any(uses_gpu(v.method) for v in kwargs["variants"])
        kwargs = {**kwargs, "cpus": self.cpus, "gpu": wants_gpu and self.gpus_available(kwargs["device"]) > 0}
        status, value = ray.get(_plan_on_node.remote(plan_fn, kwargs))
        if status == "error":
            raise HarnessError(value)
        for run in value:
            run.req.out_dir = Path(bench_dir)
        return value

    def run(self, runs: list[PlannedRun], bench_dir: Path, on_result: Callable[[PlannedRun, dict], None]) -> None:
        """Submit every run; as each ends, write its files under `bench_dir` and call `on_result(run, result)`."""
        pending = {}
        for run in runs:
            ref = _run_on_node.options(num_cpus=run.cpus, num_gpus=run.gpus, max_retries=self.retries,
                                       retry_exceptions=False, name=run.label).remote(run)
            pending[ref] = run
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    run = pending.pop(ref)
                    try:
                        payload = ray.get(ref)
                    except ray.exceptions.RayError as exc:
                        detail = (str(exc).strip().splitlines() or [""])[0]
                        on_result(run, failed_row(run, f"lost: its task failed after {self.retries} retries "
                                                       f"({type(exc).__name__}: {detail})"[:300]))
                        continue
                    on_result(run, self._store(run, payload, Path(bench_dir)))
        except KeyboardInterrupt:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise

    @staticmethod
    def _store(run: PlannedRun, payload: dict, bench_dir: Path) -> dict:
        """Write a run's files under the bench folder (JSONs rebased, the run's own JSON last); a write that
        fails removes what this run wrote and makes it a failed row."""
        root = payload["root"]
        own_json = str(run.rel_dir / f"{run.req.run_id}.json")
        order = sorted(payload["files"], key=lambda rel: (rel == own_json, rel.endswith(".json"), rel))
        written: list[Path] = []
        try:
            for rel in order:
                path = bench_dir / rel
                data = payload["files"][rel]
                if rel.endswith(".json"):
                    atomic_write_json(path, _rebase(json.loads(data), root, bench_dir))
                else:
                    atomic_write_bytes(path, data)
                written.append(path)
        except OSError as exc:
            for path in written:
                path.unlink(missing_ok=True)
            return failed_row(run, f"{bench_dir / rel}: could not be written ({exc.strerror or exc}); this run's "
                                   f"files were removed")
        return _rebase(payload["result"], root, bench_dir)
