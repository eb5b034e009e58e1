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


def _run_job(req: runner.RunRequest) -> dict:
    try:
        return runner.run(req)
    except HarnessError as exc:  # e.g. a scene that failed to load: keep the row, mark it failed
        return {"method": req.method, "dataset": req.dataset, "preset": req.preset, "seed": req.seed,
                "status": "failed", "error": str(exc), "n_images": 0, "n_registered": 0, "metrics": {},
                "time_s": {}}


def bench(methods: list[str], datasets: list[str], seeds: list[int], *, preset: str = "default",
          overrides: dict[str, str] | None = None, jobs: int = 1, out_dir: Path = Path("recordings"),
          data_root: str | None = None, device: str = "auto", progress=None) -> tuple[list[dict], str, Path]:
    """Run every (method, dataset, seed); returns (results, markdown table, bench folder).

    Every combination is validated (names, options, data present) before any run starts.
    """
    recording_id = str(uuid.uuid4())
    # the id's suffix keeps two benches started in the same second apart
    bench_id = datetime.now(timezone.utc).strftime("bench-%Y%m%d-%H%M%S-") + recording_id[:6]
    bench_dir = Path(out_dir) / bench_id
    requests = []
    for dataset in datasets:
        for method in methods:
            for seed in seeds:
                req = runner.RunRequest(method=method, dataset=dataset, preset=preset, overrides=dict(overrides or {}),
                                        seed=seed, device=device, out_dir=bench_dir, data_root=data_root,
                                        recording_id=recording_id, run_id=f"s{seed}", overlay=True)
                runner.prepare(req)  # fail fast on bad names/options before running anything
                requests.append(req)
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
