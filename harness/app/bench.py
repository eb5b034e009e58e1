"""Benches and sweeps: a plan of runs, checked whole before any starts, run on a backend, written run by run.

A bench is methods x datasets x seeds; a sweep is one method's option grid x datasets x seeds. Both are a list of
table rows (`Variant`: a method, its preset and its own option values) crossed with datasets and seeds, each
cell a `PlannedRun` with its run key (runner.run_key: method, preset, every resolved option, the dataset's
identity, the seed, the first stage).

- Planning (`plan`) prepares every run (names, presets, options, data present) and refuses a run planned twice;
  nothing is written before it passes. `--methods sfm,barf[tiny]` gives each method its own preset;
  `--set barf.steps=2000` sets an option for one method only (a key without a method prefix goes to every method,
  and is refused when only some of them have it).
- The bench folder holds `results.json` (the plan, written when the runs start; at the end also one row per
  planned run), each run's .json/.npz/.rrd written as the run ends (so `harness compare FOLDER` rebuilds the
  table at any time), and at the end `table.md`. `--resume FOLDER` plans again, refuses a folder whose plan differs (naming the runs that
  differ), and runs only the runs without a finished result (a JSON of status ok or failed under their key).
- All runs of one bench share a recording id (and method-namespaced entities), so opening the bench's .rrd files
  together overlays the methods in one viewer.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import re
import shutil
import uuid
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

from harness.app import registry, runner
from harness.app.backends.common import PlannedRun, uses_gpu
from harness.app.tables import markdown_table
from harness.core.atomic import atomic_write_bytes, atomic_write_json
from harness.core.errors import HarnessError, suggest

BENCH_FILE = "results.json"  # the plan when the runs start; the plan and every run's row at the end
_GLOBAL_PREFIXES = ("dataset", "init")  # --set prefixes that are not a method's name
_METHOD_SPEC = re.compile(r"^(?P<name>[^\[\],\s]+)(?:\[(?P<preset>[^\[\],\s]+)\])?$")


@dataclass(frozen=True)
class Variant:
    """One method row of a bench's table: a method, a preset and the method's own option values (strings)."""

    method: str
    preset: str = "default"
    overrides: dict = field(default_factory=dict)
    label: str = ""

    def __post_init__(self) -> None:
        if not self.label:
            object.__setattr__(self, "label", self.method + ("" if self.preset == "default" else f"[{self.preset}]"))


def parse_methods(text: str | list[str], preset: str = "default") -> list[tuple[str, str]]:
    """'sfm,barf[tiny]' -> [('sfm', preset), ('barf', 'tiny')]; a malformed entry is one HarnessError line."""
    items = text if isinstance(text, list) else [x for x in text.split(",")]
    out = []
    for item in (x.strip() for x in items):
        if not item:
            continue
        match = _METHOD_SPEC.match(item)
        if match is None:
            raise HarnessError(f"--methods: '{item}' is not NAME or NAME[PRESET]")
        out.append((match["name"], match["preset"] or preset))
    if not out:
        raise HarnessError("--methods: no method given")
    return out


def scope_overrides(overrides: dict[str, str], methods: list[str]) -> tuple[dict[str, str], dict[str, dict]]:
    """Split --set keys: (keys for every run, {method: its own keys}). `barf.steps` goes to barf only (prefix
    removed); `dataset.*` and `init.*` keys and keys without a dot go to every run. A prefix that is not one of the
    bench's methods is refused, with the nearest names."""
    shared: dict[str, str] = {}
    scoped: dict[str, dict] = {m: {} for m in methods}
    for key, value in overrides.items():
        head, dot, rest = key.partition(".")
        if not dot or head in _GLOBAL_PREFIXES:
            shared[key] = value
        elif head in scoped:
            if not rest:
                raise HarnessError(f"--set {key}={value}: expected {head}.KEY=VALUE")
            scoped[head][rest] = value
        else:
            raise HarnessError(f"--set {key}={value}: '{head}' is not a method of this bench"
                               f"{suggest(head, methods)}; its methods: {', '.join(methods)}")
    return shared, scoped


def _check_unscoped_keys(shared: dict[str, str], methods: list[str]) -> None:
    """A method option given to every method must exist in each (a typo is left to the method's own message,
    with its nearest names); one that only some have is refused with the scoped spelling."""
    method_keys = [k for k in shared if "." not in k]
    if not method_keys or len(set(methods)) < 2:
        return
    fields = {m: {f.name for f in dataclasses.fields(registry.method_class(m).Options)} for m in dict.fromkeys(methods)}
    for key in method_keys:
        having = [m for m, names in fields.items() if key in names]
        lacking = [m for m in fields if m not in having]
        if having and lacking:
            raise HarnessError(f"--set {key}={shared[key]}: only {', '.join(having)} of this bench's methods "
                               f"{'has' if len(having) == 1 else 'have'} option '{key}' (not {', '.join(lacking)}); "
                               f"give it as {having[0]}.{key}={shared[key]} to set it for one method")


def bench_variants(methods: str | list[str], preset: str = "default",
                   overrides: dict[str, str] | None = None) -> tuple[list[Variant], dict[str, str]]:
    """The rows of a bench from `--methods` and `--set`: (variants, keys for every run)."""
    specs = parse_methods(methods, preset)
    for name, _ in specs:
        registry.get_method_spec(name)  # unknown names fail first, with the nearest names
    names = list(dict.fromkeys(name for name, _ in specs))
    shared, scoped = scope_overrides(dict(overrides or {}), names)
    _check_unscoped_keys(shared, names)
    return [Variant(name, p, dict(scoped[name])) for name, p in specs], shared


def parse_grid(grid: list[str]) -> dict[str, list[str]]:
    """['steps=1000,2000', 'lr=1e-3'] -> {'steps': ['1000', '2000'], 'lr': ['1e-3']}."""
    out: dict[str, list[str]] = {}
    for item in grid:
        key, sep, values = item.partition("=")
        key = key.strip()
        vals = [v.strip() for v in values.split(",") if v.strip()]
        if not sep or not key or not vals:
            raise HarnessError(f"--grid {item}: expected KEY=V1,V2,...")
        if key in out:
            raise HarnessError(f"--grid {key} given twice")
        if len(set(vals)) < len(vals):
            raise HarnessError(f"--grid {item}: a value is given twice")
        out[key] = vals
    if not out:
        raise HarnessError("--grid: no option to sweep")
    return out


def sweep_variants(method: str, grid: dict[str, list[str]], preset: str = "default",
                   overrides: dict[str, str] | None = None) -> tuple[list[Variant], dict[str, str]]:
    """One variant per point of the grid (its values in the row's label: 'barf steps=1000 lr=1e-3')."""
    specs = parse_methods(method, preset)
    if len(specs) != 1:
        raise HarnessError(f"--method {method}: a sweep varies one method")
    (name, preset), = specs
    registry.get_method_spec(name)
    shared, scoped = scope_overrides(dict(overrides or {}), [name])
    own = {**shared, **scoped[name]}
    for key in grid:
        if key in own:
            raise HarnessError(f"--grid {key} and --set {key}: give it once")
    base = Variant(name, preset).label
    variants = []
    for values in itertools.product(*grid.values()):
        point = dict(zip(grid, values))
        label = base + " " + " ".join(f"{k}={v}" for k, v in point.items())
        variants.append(Variant(name, preset, {**scoped[name], **point}, label))
    return variants, shared


def plan(variants: list[Variant], datasets: list[str], seeds: list[int], *, overrides: dict[str, str] | None = None,
         out_dir: Path, data_root: str | None = None, device: str = "auto", recording_id: str | None = None,
         cpus: int = 1, gpu: bool = False, force: bool = False) -> list[PlannedRun]:
    """The bench's runs, each prepared (names, options, data present) before any run starts; the same run planned
    twice (equal run keys: same method, preset, options, dataset identity and seed) is refused.

    Each run declares `cpus` and, when `gpu` (the device is CUDA), one GPU if it is a torch method. `force`: files
    of the planned runs may exist (a resumed bench reruns its unfinished runs over them)."""
    if not datasets:
        raise HarnessError("--datasets: no dataset given")
    if not seeds:
        raise HarnessError("--seeds: no seed given")
    runs: list[PlannedRun] = []
    seen: dict[str, str] = {}
    for dataset in datasets:
        for variant in variants:
            for seed in seeds:
                req = runner.RunRequest(method=variant.method, dataset=dataset, preset=variant.preset,
                                        overrides={**(overrides or {}), **variant.overrides}, seed=seed,
                                        device=device, out_dir=Path(out_dir), data_root=data_root,
                                        recording_id=recording_id, overlay=True, force=force)
                label = f"{variant.label} on {dataset} seed {seed}"
                try:
                    prepared = runner.prepare(req)  # fail fast on bad names/options before running anything
                except HarnessError as exc:
                    raise HarnessError(f"{label}: {exc}") from None
                if prepared.run_key in seen:
                    raise HarnessError(f"the bench plans one run twice: {seen[prepared.run_key]} and {label} "
                                       f"are the same run (same data, method, options and seed)")
                seen[prepared.run_key] = label
                # run files keyed by the run key: two datasets with the same folder name never share files
                req.run_id = f"s{seed}-{prepared.run_key[:10]}"
                runs.append(PlannedRun(req, prepared.run_key, label, variant.label, cpus,
                                       1 if gpu and uses_gpu(variant.method) else 0))
    return runs


@dataclass
class Bench:
    """A checked plan and its folder. `finished`: results already in the folder by run key (a resumed bench)."""

    bench_dir: Path
    bench_id: str
    recording_id: str
    runs: list[PlannedRun]
    spec: dict
    finished: dict[str, dict] = field(default_factory=dict)
    resumed: bool = False

    @property
    def pending(self) -> list[PlannedRun]:
        return [r for r in self.runs if r.run_key not in self.finished]

    def plan_lines(self) -> list[str]:
        """The plan, one line per run: id, label, declared resources, and whether the folder holds its result."""
        lines = []
        for run in self.runs:
            done = f"  [{self.finished[run.run_key]['status']}, skipped]" if run.run_key in self.finished else ""
            lines.append(f"{run.req.run_id}  {run.label}  ({run.cpus} CPU{'s' if run.cpus > 1 else ''}"
                         f"{f', {run.gpus} GPU' if run.gpus else ''}){done}")
        return lines


def _read_plan_file(folder: Path) -> dict:
    path = Path(folder) / BENCH_FILE
    try:
        stored = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(stored.get("plan"), list):
            raise ValueError("no plan")
        return stored
    except FileNotFoundError:
        raise HarnessError(f"--resume {folder}: not a bench folder (no {BENCH_FILE})") from None
    except (OSError, UnicodeDecodeError, ValueError, AttributeError) as exc:
        raise HarnessError(f"--resume {folder}: {path} is not a readable bench plan ({type(exc).__name__})") from None


def _compare_plans(folder: Path, stored: dict, runs: list[PlannedRun]) -> None:
    """Refuse to resume a folder that holds another plan, naming the runs that differ."""
    theirs = {r["run_key"]: r.get("label", r["run_key"]) for r in stored["plan"] if isinstance(r, dict) and "run_key" in r}
    ours = {r.run_key: r.label for r in runs}
    if set(theirs) == set(ours):
        return

    def names(labels: list[str]) -> str:
        return "; ".join(labels[:3]) + (f"; and {len(labels) - 3} more" if len(labels) > 3 else "")

    only_ours = [ours[k] for k in ours if k not in theirs]
    only_theirs = [theirs[k] for k in theirs if k not in ours]
    parts = []
    if only_ours:
        parts.append(f"{len(only_ours)} run(s) of this plan are not in it ({names(only_ours)})")
    if only_theirs:
        parts.append(f"{len(only_theirs)} of its runs are not in this plan ({names(only_theirs)})")
    same_names = sorted(only_ours) == sorted(only_theirs)
    hint = "; same names, other options, data or harness version" if same_names else ""
    raise HarnessError(f"--resume {folder}: the folder holds another plan: {'; '.join(parts)}{hint}")


def _finished_result(run: PlannedRun, bench_dir: Path) -> dict | None:
    """The run's results in the folder when they are a finished run of this key (ok or failed), else None."""
    path = run.json_path(bench_dir)
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    if not isinstance(obj, dict) or obj.get("run_key") != run.run_key or obj.get("status") not in ("ok", "failed"):
        return None
    obj["_json_path"] = str(path)
    return obj


def prepare_bench(variants: list[Variant], datasets: list[str], seeds: list[int], *, backend,
                  overrides: dict[str, str] | None = None, out_dir: Path = Path("recordings"),
                  data_root: str | None = None, device: str = "auto", resume: Path | None = None,
                  spec: dict | None = None) -> Bench:
    """Check the whole plan on `backend` (harness.app.backends; connected) and find what a resumed folder holds.
    Writes nothing."""
    if resume is not None:
        bench_dir = Path(resume)
        stored = _read_plan_file(bench_dir)
        bench_id = str(stored.get("bench_id") or bench_dir.name)
        recording_id = str(stored.get("recording_id") or uuid.uuid4())
    else:
        recording_id = str(uuid.uuid4())
        # the id's suffix keeps two benches started in the same second apart
        bench_id = datetime.now(timezone.utc).strftime("bench-%Y%m%d-%H%M%S-") + recording_id[:6]
        bench_dir = Path(out_dir) / bench_id
    runs = backend.plan(plan, variants=variants, datasets=datasets, seeds=seeds, overrides=overrides,
                        out_dir=bench_dir, data_root=data_root, device=device, recording_id=recording_id,
                        force=resume is not None)
    bench = Bench(bench_dir, bench_id, recording_id, runs, dict(spec or {}), resumed=resume is not None)
    if resume is not None:
        _compare_plans(bench_dir, stored, runs)
        for run in runs:
            found = _finished_result(run, bench_dir)
            if found is not None:
                bench.finished[run.run_key] = found
    return bench


def _bench_record(bench: Bench, backend, results: list[dict] | None) -> dict:
    """results.json: the bench's identity, what was asked, the plan, and (at the end) one row per planned run."""
    return {"bench_id": bench.bench_id, "recording_id": bench.recording_id, "backend": backend.name, **bench.spec,
            "status": "running" if results is None else "finished",
            "resumed": sorted(r.req.run_id for r in bench.runs if r.run_key in bench.finished),
            "plan": [{"run_key": r.run_key, "label": r.label, "variant": r.variant, "method": r.req.method,
                      "preset": r.req.preset, "dataset": r.req.dataset, "seed": r.req.seed,
                      "json": str(r.rel_dir / f"{r.req.run_id}.json"), "cpus": r.cpus, "gpus": r.gpus}
                     for r in bench.runs],
            "runs": results or []}


def _write_plan(bench: Bench, backend) -> None:
    """results.json with the plan, when the runs start (a resumed folder keeps its own, equal by run keys). One
    line if the folder cannot be written; a folder this call made is removed again."""
    if bench.resumed:
        return
    made = not bench.bench_dir.exists()
    try:
        atomic_write_json(bench.bench_dir / BENCH_FILE, _bench_record(bench, backend, None))
    except OSError as exc:
        if made:
            shutil.rmtree(bench.bench_dir, ignore_errors=True)
        raise HarnessError(f"output folder {bench.bench_dir}: could not be written ({exc.strerror or exc})") from None


def run_bench(bench: Bench, backend, progress: Callable[[dict], None] | None = None) -> tuple[list[dict], str]:
    """Run the bench's pending runs on `backend`; returns (results in plan order, markdown table).

    Each run's files are written as it ends; `progress(result)` is called then. At the end the folder gets
    `table.md`, and `results.json` its rows (one per planned run: finished earlier, run now, or failed)."""
    _write_plan(bench, backend)
    done: dict[str, dict] = dict(bench.finished)

    def on_result(run: PlannedRun, result: dict) -> None:
        done[run.run_key] = result
        if progress:
            progress(result)

    backend.run(bench.pending, bench.bench_dir, on_result)
    results = [done[r.run_key] for r in bench.runs]
    table = markdown_table(results)
    atomic_write_bytes(bench.bench_dir / "table.md", (table + "\n").encode())
    atomic_write_json(bench.bench_dir / BENCH_FILE, _bench_record(bench, backend, results))
    return results, table


def bench(methods: list[str], datasets: list[str], seeds: list[int], *, preset: str = "default",
          overrides: dict[str, str] | None = None, jobs: int = 1, out_dir: Path = Path("recordings"),
          data_root: str | None = None, device: str = "auto", progress=None, backend=None,
          resume: Path | None = None) -> tuple[list[dict], str, Path]:
    """Run every (method, dataset, seed); returns (results, markdown table, bench folder).

    `methods` may give presets (`barf[tiny]`), `overrides` method-scoped keys (`barf.steps`). Every combination is
    validated (names, options, data present, no run planned twice) before any run starts. `backend`: a backend
    of harness.app.backends (default: local with `jobs`)."""
    from harness.app.backends import get_backend

    backend = backend or get_backend("local", jobs=jobs)
    variants, shared = bench_variants(methods, preset, overrides)
    spec = {"kind": "bench", "methods": [v.label for v in variants], "datasets": list(datasets),
            "seeds": list(seeds), "preset": preset, "overrides": dict(overrides or {})}
    with backend:
        planned = prepare_bench(variants, list(datasets), list(seeds), backend=backend, overrides=shared,
                                out_dir=out_dir, data_root=data_root, device=device, resume=resume, spec=spec)
        results, table = run_bench(planned, backend, progress)
    return results, table, planned.bench_dir
