"""A methods x datasets x seeds matrix of runs, in parallel, with one comparison table.

All runs of one bench share a recording id (and method-namespaced entities), so opening the bench's .rrd files
together overlays the methods in one viewer.
"""

from __future__ import annotations

import multiprocessing as mp
import uuid
from concurrent.futures import ProcessPoolExecutor
from datetime import datetime, timezone
from pathlib import Path

from harness.app import runner
from harness.core.atomic import atomic_write_bytes, atomic_write_json
from harness.core.errors import HarnessError
from harness.app.tables import markdown_table


def _failed_row(req: runner.RunRequest, error: str, status: str = "failed") -> dict:
    return {"method": req.method, "dataset": req.dataset, "preset": req.preset, "seed": req.seed,
            "status": status, "error": error, "n_images": 0, "n_registered": 0, "metrics": {}, "time_s": {},
            "run_id": req.run_id}


def _run_job(req: runner.RunRequest) -> dict:
    """One bench run; any failure, also one before the method starts (a scene that fails to load, a bug), becomes
    a row with its error, so the bench goes on and its table has one row per planned run."""
    try:
        return runner.run(req)
    except HarnessError as exc:
        return _failed_row(req, str(exc))
    except runner.RunInterrupted:
        raise
    except Exception as exc:  # noqa: BLE001 - a bench must end with its table
        return _failed_row(req, f"{type(exc).__name__}: {exc}".splitlines()[0])


def plan(methods: list[str], datasets: list[str], seeds: list[int], *, preset: str = "default",
         overrides: dict[str, str] | None = None, out_dir: Path, data_root: str | None = None, device: str = "auto",
         recording_id: str | None = None) -> list[runner.RunRequest]:
    """The bench's runs, each checked (names, options, data present) before any run starts; the same run planned
    twice (equal run keys: same method, preset, options, dataset identity and seed) is refused."""
    requests: list[runner.RunRequest] = []
    seen: dict[str, str] = {}
    for dataset in datasets:
        for method in methods:
            for seed in seeds:
                req = runner.RunRequest(method=method, dataset=dataset, preset=preset,
                                        overrides=dict(overrides or {}), seed=seed, device=device, out_dir=out_dir,
                                        data_root=data_root, recording_id=recording_id, overlay=True)
                prepared = runner.prepare(req)  # fail fast on bad names/options before running anything
                label = f"{method} on {dataset} seed {seed}"
                if prepared.run_key in seen:
                    raise HarnessError(f"the bench plans one run twice: {seen[prepared.run_key]} and {label} "
                                       f"are the same run (same data, method, options and seed)")
                seen[prepared.run_key] = label
                # run files keyed by the run key: two datasets with the same folder name never share files
                req.run_id = f"s{seed}-{prepared.run_key[:10]}"
                requests.append(req)
    return requests


def bench(methods: list[str], datasets: list[str], seeds: list[int], *, preset: str = "default",
          overrides: dict[str, str] | None = None, jobs: int = 1, out_dir: Path = Path("recordings"),
          data_root: str | None = None, device: str = "auto", progress=None) -> tuple[list[dict], str, Path]:
    """Run every (method, dataset, seed); returns (results, markdown table, bench folder).

    Every combination is validated (names, options, data present, no run planned twice) before any run starts.
    """
    recording_id = str(uuid.uuid4())
    # the id's suffix keeps two benches started in the same second apart
    bench_id = datetime.now(timezone.utc).strftime("bench-%Y%m%d-%H%M%S-") + recording_id[:6]
    bench_dir = Path(out_dir) / bench_id
    requests = plan(methods, datasets, seeds, preset=preset, overrides=overrides, out_dir=bench_dir,
                    data_root=data_root, device=device, recording_id=recording_id)
    results: list[dict] = []
    if jobs <= 1:
        for req in requests:
            results.append(_run_job(req))
            if progress:
                progress(results[-1])
    else:
        # spawn: each run gets a fresh interpreter (no forked torch/pycolmap thread state)
        with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
            for res in pool.map(_run_job, requests):
                results.append(res)
                if progress:
                    progress(res)
    table = markdown_table(results)
    bench_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(bench_dir / "table.md", (table + "\n").encode())
    atomic_write_json(bench_dir / "results.json", {
        "bench_id": bench_id, "recording_id": recording_id, "methods": methods, "datasets": datasets,
        "seeds": seeds, "preset": preset, "overrides": overrides or {}, "runs": results})
    return results, table, bench_dir
