"""Benches on the local backend: plans checked whole, per-method presets and options, --plan, --resume, sweeps,
worker processes held to their CPU share, and a worker that dies (issue 12).

The test method `Shift` is registered by name in this process and, through HARNESS_EXTRA_METHODS, in the worker
processes a `--jobs 2` bench spawns.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from harness.app import bench, registry
from harness.app.backends import get_backend
from harness.app.backends.common import thread_limits
from harness.app.cli import main
from harness.app.tables import load_results, markdown_table, runs_at_once
from harness.core.errors import HarnessError
from harness.core.method import Method, MethodResult
from harness.core.options import Options, option

PROJECT = Path(__file__).resolve().parents[1]

TINY = {"dataset.n_views": "4", "dataset.width": "96", "dataset.height": "72"}
TINY_ARGS = [a for k, v in TINY.items() for a in ("--set", f"{k}={v}")]


@dataclasses.dataclass(frozen=True)
class ShiftOptions(Options):
    offset: float = option(0.0, "added to every camera centre's x", minimum=-100.0, maximum=100.0)
    crash: str = option("none", "kill its own process: never, always, or the first time (marker file)",
                        choices=("none", "always", "once"))
    marker: str = option("", "folder of the crash-once marker")


class Shift(Method):
    """Reference-free poses (identity, centres spread along x, plus `offset`); reports its thread limits."""

    name = "shift"
    description = "test method"
    Options = ShiftOptions
    presets = {"default": {}, "far": {"offset": 5.0}}

    def run(self, inputs, recorder=None, probe=None):
        from threadpoolctl import threadpool_info

        opts = self.options
        if opts.crash == "always" or (opts.crash == "once" and not (Path(opts.marker) / "crashed").exists()):
            if opts.crash == "once":
                (Path(opts.marker) / "crashed").write_text("1")
            os.kill(os.getpid(), signal.SIGKILL)
        n = inputs.n_images
        poses = np.repeat(np.eye(4)[None], n, 0)
        poses[:, 0, 3] = np.arange(n) * (1.0 + 0.1 * self.seed) + opts.offset
        poses[:, 1, 3] = np.arange(n) ** 2 * 0.1
        blas = [p["num_threads"] for p in threadpool_info()]
        stats = {"affinity": len(os.sched_getaffinity(0)), "omp_env": int(os.environ.get("OMP_NUM_THREADS", 0)),
                 "max_pool_threads": max(blas) if blas else 0, "cuda_visible": os.environ.get("CUDA_VISIBLE_DEVICES")}
        return MethodResult(poses, np.ones(n, bool), stats=stats)


@pytest.fixture
def shift(monkeypatch):
    monkeypatch.setenv("HARNESS_EXTRA_METHODS", "shift=tests.test_bench:Shift")
    monkeypatch.setitem(registry.METHODS, "shift", registry.MethodSpec("shift", "tests.test_bench:Shift", "test"))


def invoke(args):
    return CliRunner().invoke(main, args, catch_exceptions=False)


def metric_columns(table: str) -> list[list[str]]:
    """The table without the columns that measure the machine (time, runs at once): equal for equal runs."""
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in table.splitlines()]
    keep = [i for i, h in enumerate(rows[0]) if h not in ("time s", "at once")]
    return [[row[i] for i in keep] for row in rows]


def _files(folder: Path) -> list[Path]:
    return sorted(p for p in Path(folder).rglob("*") if p.is_file()) if Path(folder).exists() else []


# --- plans ---------------------------------------------------------------------------------------------------------

def test_method_specs_and_scoped_options():
    assert bench.parse_methods("sfm, barf[tiny],transnet[seed]") == [("sfm", "default"), ("barf", "tiny"),
                                                                       ("transnet", "seed")]
    with pytest.raises(HarnessError, match=r"'barf\[tiny' is not NAME or NAME\[PRESET\]"):
        bench.parse_methods("barf[tiny")
    shared, scoped = bench.scope_overrides({"barf.steps": "2000", "dataset.n_views": "4", "seed_pairs": "3",
                                            "barf.dataset.n_views": "8"}, ["sfm", "barf"])
    assert shared == {"dataset.n_views": "4", "seed_pairs": "3"}
    assert scoped == {"sfm": {}, "barf": {"steps": "2000", "dataset.n_views": "8"}}
    with pytest.raises(HarnessError, match="'bar' is not a method of this bench.*did you mean: barf"):
        bench.scope_overrides({"bar.steps": "1"}, ["sfm", "barf"])


def test_per_method_presets_and_options_reach_their_runs_only(shift, toy_registered, tmp_path):
    results, table, bench_dir = bench.bench(["shift[far]", "toy"], ["synthetic-forward"], [0],
                                            overrides={**TINY, "shift.offset": "7"}, out_dir=tmp_path, device="cpu")
    by_method = {r["method"]: r for r in results}
    assert by_method["shift"]["preset"] == "far" and by_method["shift"]["config"]["method"]["offset"] == 7.0
    assert "offset" not in by_method["toy"]["config"]["method"]
    assert "| synthetic-forward | shift[far] | 1/1 |" in table and "| synthetic-forward | toy | 1/1 |" in table


@pytest.fixture
def toy_registered(monkeypatch):
    monkeypatch.setitem(registry.METHODS, "toy", registry.MethodSpec("toy", "tests.toy_methods:Toy", "test"))


@pytest.mark.parametrize("args, needles", [
    (["--methods", "shift,toy", "--set", "offset=1"], ["only shift", "has option 'offset'", "shift.offset=1"]),
    (["--methods", "shift", "--set", "offest=1"], ["has no option 'offest'", "did you mean: offset"]),
    (["--methods", "shift[farr]", "--set", "dataset.n_views=4"], ["no preset 'farr'", "did you mean: far"]),
    (["--methods", "shfit"], ["unknown method 'shfit'", "did you mean: shift"]),
    (["--methods", "shift", "--set", "toy.read=poses"], ["'toy' is not a method of this bench"]),
    (["--methods", "shift", "--set", "crash=sometimes"], ["crash", "sometimes"]),
])
def test_a_bad_plan_is_refused_before_any_run_with_one_line(shift, toy_registered, tmp_path, args, needles):
    res = invoke(["bench", *args, "--datasets", "synthetic-forward", "--device", "cpu", "--out", str(tmp_path)])
    assert res.exit_code == 2, res.output
    err = res.stderr.strip()
    assert err.startswith("error: ") and "\n" not in err
    for needle in needles:
        assert needle in err, err
    assert _files(tmp_path) == []


def test_plan_prints_the_runs_and_writes_nothing(shift, tmp_path):
    res = invoke(["bench", "--methods", "shift,shift[far]", "--datasets", "synthetic-forward,synthetic-orbit",
                  "--seeds", "0,1", *TINY_ARGS, "--device", "cpu", "--out", str(tmp_path), "--plan"])
    assert res.exit_code == 0, res.output
    lines = res.stdout.strip().splitlines()
    assert len(lines) == 8 and all(line.startswith("s") and " seed " in line for line in lines)
    assert "shift[far] on synthetic-orbit seed 1" in res.stdout
    assert "8 runs planned" in res.stderr
    assert _files(tmp_path) == []


# --- resume --------------------------------------------------------------------------------------------------------

class _Stop(KeyboardInterrupt):
    pass


def test_resume_runs_only_what_has_no_finished_result(shift, tmp_path):
    args = dict(overrides=dict(TINY), device="cpu")
    methods, datasets, seeds = ["shift", "shift[far]"], ["synthetic-forward", "synthetic-orbit"], [0]
    _, full_table, _ = bench.bench(methods, datasets, seeds, out_dir=tmp_path / "full", **args)

    seen = []

    def stop_after_two(result):
        seen.append(result)
        if len(seen) == 2:
            raise _Stop()  # Ctrl-C between runs

    with pytest.raises(_Stop):
        bench.bench(methods, datasets, seeds, out_dir=tmp_path / "cut", progress=stop_after_two, **args)
    (folder,) = (tmp_path / "cut").iterdir()
    assert len(list(folder.rglob("s0-*.json"))) == 2  # the runs that ended are on disk

    rerun = []
    results, table, bench_dir = bench.bench(methods, datasets, seeds, out_dir=tmp_path / "ignored", resume=folder,
                                            progress=rerun.append, **args)
    assert bench_dir == folder and not (tmp_path / "ignored").exists()
    assert len(rerun) == 2 and len(results) == 4  # two skipped, two run
    assert {r["run_id"] for r in rerun}.isdisjoint({r["run_id"] for r in seen})
    summary = json.loads((folder / "results.json").read_text())
    assert sorted(summary["resumed"]) == sorted(r["run_id"] for r in seen)
    assert metric_columns(table) == metric_columns(full_table)
    assert sorted(markdown_table(load_results([folder])).splitlines()) == sorted(table.splitlines())  # the same

    # a folder of another plan: refused, naming the runs that differ; nothing is written
    before = _files(folder)
    with pytest.raises(HarnessError, match=r"another plan: 4 run\(s\) of this plan are not in it "
                                           r"\(shift on synthetic-forward seed 1; shift\[far\]"):
        bench.bench(methods, datasets, [0, 1], resume=folder, **args)
    with pytest.raises(HarnessError, match="same names, other options"):
        bench.bench(methods, datasets, seeds, resume=folder, overrides={**TINY, "shift.offset": "1"}, device="cpu")
    assert _files(folder) == before


def test_ctrl_c_in_a_bench_says_how_to_go_on(shift, toy_registered, tmp_path):
    res = invoke(["bench", "--methods", "shift,toy", "--datasets", "synthetic-forward", *TINY_ARGS,
                  "--set", "toy.fault=sigint", "--device", "cpu", "--out", str(tmp_path)])
    assert res.exit_code == 130, res.output
    (folder,) = tmp_path.iterdir()
    last = res.stderr.strip().splitlines()[-1]
    assert last == (f"interrupted: 1 of 2 runs have their results in {folder}; go on with the same command and "
                    f"--resume {folder}")
    statuses = sorted(json.loads(p.read_text())["status"] for p in folder.rglob("s0-*.json"))
    assert statuses == ["interrupted", "ok"]


def test_resume_reruns_an_interrupted_run_over_its_files(shift, tmp_path):
    _, _, folder = bench.bench(["shift"], ["synthetic-forward"], [0], overrides=dict(TINY), out_dir=tmp_path,
                               device="cpu")
    (js,) = folder.rglob("s0-*.json")
    record = json.loads(js.read_text())
    js.write_text(json.dumps({**record, "status": "interrupted"}))
    rerun = []
    results, _, _ = bench.bench(["shift"], ["synthetic-forward"], [0], overrides=dict(TINY), resume=folder,
                                device="cpu", progress=rerun.append)
    assert len(rerun) == 1 and results[0]["status"] == "ok"
    assert json.loads(js.read_text())["status"] == "ok"


def test_resume_of_a_folder_without_a_plan(shift, tmp_path):
    with pytest.raises(HarnessError, match="not a bench folder"):
        bench.bench(["shift"], ["synthetic-forward"], [0], resume=tmp_path, device="cpu")


# --- resources -----------------------------------------------------------------------------------------------------

@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="affinity masks are Linux's")
def test_thread_pools_are_sized_by_the_cpus_a_process_may_use():
    """A process pinned to one core (taskset, a worker's share, a Ray task) sizes sfm's and colmap's pools by it."""
    code = ("import os; os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]}); "
            "from methods.sfm.features import _workers; from harness.core.cpus import available_cpus; "
            "print(available_cpus(), _workers(0))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=PROJECT, timeout=120)
    assert out.stdout.split() == ["1", "1"], out.stderr


def test_a_runs_cpu_share_caps_every_core_options():
    """Inside a bench run's thread limits (Ray pins nothing), "every core" means the run's share."""
    from harness.core.cpus import available_cpus

    before = os.environ.get("HARNESS_CPUS")
    with thread_limits(1):
        assert available_cpus() == 1
    assert os.environ.get("HARNESS_CPUS") == before


def test_thread_limits_hold_and_restore():
    from threadpoolctl import threadpool_info

    before = {p["filepath"]: p["num_threads"] for p in threadpool_info()}
    env_before = os.environ.get("OMP_NUM_THREADS")
    with thread_limits(1):
        assert all(p["num_threads"] == 1 for p in threadpool_info())
        assert os.environ["OMP_NUM_THREADS"] == "1"
    assert {p["filepath"]: p["num_threads"] for p in threadpool_info()} == before
    assert os.environ.get("OMP_NUM_THREADS") == env_before


def test_runs_at_once_counts_overlaps_per_machine():
    def run(machine, start, end):
        return {"bench": {"machine": machine, "started_unix": start, "ended_unix": end}}

    results = [run("a", 0, 10), run("a", 1, 3), run("a", 4, 6), run("a", 5, 12), run("b", 0, 10), {}]
    assert runs_at_once(results) == [3, 2, 3, 3, 1, None]


def test_jobs_2_runs_in_two_workers_each_held_to_its_cores(shift, tmp_path):
    cores = len(os.sched_getaffinity(0))
    results, table, _ = bench.bench(["shift", "shift[far]"], ["synthetic-forward", "synthetic-orbit"], [0],
                                    overrides=dict(TINY), jobs=2, out_dir=tmp_path, device="cpu")
    share = max(1, cores // 2)
    assert [r["status"] for r in results] == ["ok"] * 4
    for r in results:
        assert r["bench"]["cpus"] == share and r["stats"]["affinity"] == share and r["stats"]["omp_env"] == share
        assert r["stats"]["max_pool_threads"] <= share
    assert len({r["bench"]["pid"] for r in results}) == 2 and os.getpid() not in {r["bench"]["pid"] for r in results}
    sequential = bench.bench(["shift", "shift[far]"], ["synthetic-forward", "synthetic-orbit"], [0],
                             overrides=dict(TINY), out_dir=tmp_path / "seq", device="cpu")[1]
    assert metric_columns(table) == metric_columns(sequential)
    header = table.splitlines()[0]
    assert header.rstrip(" |").endswith("at once")


def test_runs_that_declare_a_gpu_take_turns_on_it(shift, toy_registered, tmp_path, monkeypatch):
    """One GPU, two workers: the runs that hold it never overlap; the CPU runs go beside them. (No GPU is used:
    the device stays cpu, the backend is told there is one, and `shift` counts as a torch method.)"""
    from harness.app.backends import common

    monkeypatch.setattr(common, "GPU_METHODS", frozenset({"shift"}))
    monkeypatch.setenv("HARNESS_EXTRA_METHODS", "shift=tests.test_bench:Shift,toy=tests.toy_methods:Toy")
    backend = get_backend("local", jobs=2)
    monkeypatch.setattr(backend, "gpus_available", lambda device: 1)
    results, _, _ = bench.bench(["shift", "shift[far]", "toy"], ["synthetic-forward"], [0, 1], backend=backend,
                                overrides=dict(TINY), out_dir=tmp_path, device="cpu")
    assert [r["status"] for r in results] == ["ok"] * 6
    gpu_runs = [r for r in results if r["method"] == "shift"]
    assert all(r["bench"]["gpus"] == 1 and r["stats"]["cuda_visible"] == "0" for r in gpu_runs)
    assert all(r["bench"]["gpus"] == 0 for r in results if r["method"] == "toy")
    spans = sorted((r["bench"]["started_unix"], r["bench"]["ended_unix"]) for r in gpu_runs)
    assert all(end <= next_start for (_, end), (next_start, _) in zip(spans, spans[1:]))


def test_a_worker_that_dies_fails_only_its_run_after_retries(shift, tmp_path):
    marker = tmp_path / "marker"
    marker.mkdir()
    backend = get_backend("local", jobs=2, retries=1)
    results, table, bench_dir = bench.bench(
        ["shift", "shift[far]"], ["synthetic-forward"], [0], backend=backend, out_dir=tmp_path / "out",
        device="cpu", overrides={**TINY, "shift.crash": "always"})
    # both runs of method `shift` crash every time: two failed rows, each tried twice
    assert [r["status"] for r in results] == ["failed", "failed"]
    assert all("worker process died (exit status -9) 2 times" in r["error"] for r in results)
    assert len(table.splitlines()) == 2 + 2
    assert list(bench_dir.rglob("*.rrd")) == []  # what the dead workers had open is gone

    results, _, _ = bench.bench(["shift", "shift[far]"], ["synthetic-forward"], [0], backend=backend,
                                out_dir=tmp_path / "out2", device="cpu",
                                overrides={**TINY, "shift.crash": "once", "shift.marker": str(marker)})
    assert [r["status"] for r in results] == ["ok", "ok"]  # the run that killed its worker ran again


# --- sweeps --------------------------------------------------------------------------------------------------------

def test_sweep_has_a_row_per_option_value(shift, tmp_path):
    res = invoke(["sweep", "--method", "shift", "--dataset", "synthetic-forward", "--grid", "offset=0,2.5",
                  "--grid", "dataset.n_views=4,5", "--seeds", "0,1", "--set", "dataset.width=96",
                  "--set", "dataset.height=72", "--device", "cpu", "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    rows = [line for line in res.stdout.splitlines() if line.startswith("| synthetic-forward")]
    labels = [row.split("|")[2].strip() for row in rows]
    assert labels == ["shift offset=0 dataset.n_views=4", "shift offset=0 dataset.n_views=5",
                      "shift offset=2.5 dataset.n_views=4", "shift offset=2.5 dataset.n_views=5"]
    assert all(row.split("|")[3].strip() == "2/2" for row in rows)
    (folder,) = tmp_path.iterdir()
    assert sorted(markdown_table(load_results([folder])).splitlines()) == sorted(res.stdout.strip().splitlines())


@pytest.mark.parametrize("args, needle", [
    (["--grid", "offset=1,1"], "a value is given twice"),
    (["--grid", "offset=1", "--set", "offset=2"], "--grid offset and --set offset: give it once"),
    (["--grid", "offset"], "expected KEY=V1,V2"),
    (["--grid", "ofset=1,2"], "has no option 'ofset'"),
])
def test_a_bad_sweep_is_refused_with_one_line(shift, tmp_path, args, needle):
    res = invoke(["sweep", "-m", "shift", "-d", "synthetic-forward", *args, "--device", "cpu", "--out", str(tmp_path)])
    assert res.exit_code == 2 and needle in res.stderr, res.output
    assert _files(tmp_path) == []
