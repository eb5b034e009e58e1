"""Running one method on one scene: check, load, run, score, and write the run's .rrd / .json / .npz.

Order of a run (docs/design.md "A run"):
1. `prepare`: everything that can fail on user input -- names, options (typed, checked by the method's Options),
   the dataset's folder, the first stage of a two-step run, and the output locations (writable, free space, no
   file that would be overwritten without --force). Nothing is written before it passes.
2. The scene loads (loaders reject bad numbers with one line); the method's minimum image count is checked.
3. The first stage, if any (`--set init=<method>` / `init=<results.json>` / `--init-from`), runs as a full run of
   its own with its own files; its poses reach the method as `inputs.initial`.
4. The method runs on `Inputs` with only the reference it declared (`uses_reference` in the JSON); the runner's
   probe scores intermediate results, timed apart from the method.
5. Scoring with the reference, then the .npz, the closed .rrd and last the JSON, each written atomically. A write
   that fails (disk full) removes this run's files, so no .rrd is ever left without its JSON.

Ctrl-C, SIGTERM and SIGHUP end a run the same way: the JSON with status "interrupted" and a closed .rrd, then
`RunInterrupted` (a KeyboardInterrupt) propagates; the CLI exits with 128 + the signal number.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import re
import shutil
import signal
import sys
import threading
import time
import traceback
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from harness.app import registry
from harness.app.config import split_overrides
from harness.core.atomic import atomic_write_json, atomic_write_npz
from harness.core.errors import HarnessError
from harness.core.method import Method, MethodResult
from harness.core.options import Options
from harness.core.scene import InitialEstimate
from harness.core.tempdirs import sweep_stale
from harness.core.versions import versions

# A run refuses to start with less free space than this in its output folder (a 20-view run writes ~5-25 MB).
MIN_FREE_BYTES = int(os.environ.get("HARNESS_MIN_FREE_MB", "64")) * 1024 * 1024


@dataclass
class RunRequest:
    """One run: what the CLI's `harness run` options hold."""

    method: str
    dataset: str
    preset: str = "default"
    overrides: dict[str, Any] = field(default_factory=dict)
    seed: int = 0
    device: str = "auto"
    out_dir: Path = Path("recordings")
    data_root: str | None = None
    json_path: Path | None = None
    recording_id: str | None = None
    run_id: str | None = None
    overlay: bool = False  # benches: namespace 2D/metric entities by method so runs overlay in one viewer
    debug: bool = False
    force: bool = False  # overwrite files that exist (else refused before the run)
    method_class: type | None = None  # a Method class not in the registry (external poses: `harness score`)


class RunInterrupted(KeyboardInterrupt):
    """Ctrl-C, SIGTERM or SIGHUP during a run. `signum`: the signal; `written`: whether the JSON was written."""

    def __init__(self, signum: int = signal.SIGINT, written: bool = False) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)
        self.written = written


@dataclass
class Prepared:
    """A checked run: everything `run` needs, resolved from a RunRequest without writing anything."""

    req: RunRequest
    method_cls: type[Method]
    options: Options
    dataset: registry.ResolvedDataset
    dataset_options: dict
    run_key: str
    run_dir: Path
    run_id: str
    init_stage: "Prepared | None" = None
    init_file: Path | None = None

    @property
    def paths(self) -> dict[str, Path]:
        """The run's files: .rrd, .json, .npz, and the folder of the method's artifacts."""
        out = {ext: self.run_dir / f"{self.run_id}.{ext}" for ext in ("rrd", "json", "npz")}
        out["files"] = self.run_dir / f"{self.run_id}.files"
        return out


def resolve_device(device: str) -> str:
    """'auto' -> 'cuda' when torch sees a GPU, else 'cpu'. Does not import torch unless needed."""
    if device not in ("auto", "cpu", "cuda"):
        raise HarnessError(f"--device {device}: expected auto, cpu or cuda")
    if device == "cpu":
        return "cpu"
    import importlib.util

    cuda = False
    if importlib.util.find_spec("torch") is not None:
        import torch

        cuda = bool(torch.cuda.is_available())
    if device == "cuda" and not cuda:
        raise HarnessError("--device cuda: no CUDA device is available (torch.cuda.is_available() is False)")
    return "cuda" if cuda else "cpu"


def _finite_or_none(x):
    if x is None:
        return None
    x = float(x)
    return x if np.isfinite(x) else None


def safe_name(name: str) -> str:
    """A dataset name usable as a folder name (FORMAT:PATH -> FORMAT_lastfolder)."""
    fmt, sep, rest = name.partition(":")
    if sep:
        name = f"{fmt}_{Path(rest).name or 'scene'}"
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name)


def seed_everything(seed: int) -> None:
    """Seed Python and numpy's legacy global generator (methods also get the seed and use their own generators)."""
    random.seed(seed)
    np.random.seed(seed % (2**32))
    if "torch" in sys.modules:
        sys.modules["torch"].manual_seed(seed)


MAX_SEED = 2**63 - 1  # torch.manual_seed's limit; numpy takes the seed modulo 2**32


def check_seed(seed: Any) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= int(seed) <= MAX_SEED:
        raise HarnessError(f"--seed {seed}: expected an integer from 0 to {MAX_SEED}")
    return int(seed)


def run_key(method: str, preset: str, options: Options, dataset: registry.ResolvedDataset, dataset_options: dict,
            seed: int, init: "Prepared | Path | None" = None) -> str:
    """A digest of everything that makes two runs different: method, preset, every resolved option, the dataset's
    full identity (loader and absolute folder, not just its last name), its loader options, the seed, and the first
    stage. Two requests with the same key are the same run."""
    identity = {
        "method": method, "preset": preset, "options": options.to_dict(), "seed": seed,
        "dataset": {"name": dataset.name, "loader": dataset.loader,
                    "path": None if dataset.path is None else str(Path(dataset.path).resolve()),
                    "options": {**dataset.options, **dataset_options}},
        "init": None if init is None else (init.run_key if isinstance(init, Prepared) else str(Path(init).resolve())),
    }
    blob = json.dumps(identity, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def _check_output_dir(path: Path) -> None:
    """Refuse an output folder that cannot be created or written, or that has too little free space."""
    probe_dir = Path(os.path.abspath(path))
    try:
        while not probe_dir.exists():
            probe_dir = probe_dir.parent
    except OSError as exc:  # a parent that cannot be searched
        raise HarnessError(f"output folder {path}: not accessible ({exc.strerror})") from None
    if not probe_dir.is_dir():
        raise HarnessError(f"output folder {path}: {probe_dir} is not a folder")
    if not os.access(probe_dir, os.W_OK | os.X_OK):
        raise HarnessError(f"output folder {path}: {probe_dir} is not writable")
    free = shutil.disk_usage(probe_dir).free
    if free < MIN_FREE_BYTES:
        raise HarnessError(f"output folder {path}: only {free / 2**20:.0f} MB free on its disk, a run needs "
                           f"{MIN_FREE_BYTES / 2**20:.0f} MB (HARNESS_MIN_FREE_MB)")


def prepare(req: RunRequest, _stage: str = "") -> Prepared:
    """Resolve and check everything that can fail on user input; writes nothing. Raises HarnessError."""
    where = f"{_stage}: " if _stage else ""
    seed = check_seed(req.seed)
    if req.method_class is None:
        registry.get_method_spec(req.method)  # unknown names fail before the dataset is looked for
    method_over, dataset_over, init_over = split_overrides(req.overrides)
    resolved = registry.resolve_dataset(req.dataset, req.data_root)  # checks the folder before importing anything
    method_cls = req.method_class or registry.method_class(req.method)
    try:
        options = method_cls.resolve(req.preset, method_over)
    except HarnessError as exc:
        raise HarnessError(f"{where}{exc}") from None
    loader = registry.import_target(resolved.loader)
    from harness.app.config import resolve_loader_options

    dataset_options = resolve_loader_options(req.dataset, loader, resolved.options, dataset_over)
    init_stage, init_file = _prepare_init(req, method_cls, options, dataset_over, init_over)
    key = run_key(req.method, req.preset, options, resolved, dataset_options, seed, init_stage or init_file)
    run_id = req.run_id or f"{datetime.now(timezone.utc).strftime('%Y%m%d-%H%M%S')}-s{seed}-{key[:8]}"
    run_dir = Path(req.out_dir) / safe_name(req.dataset) / safe_name(req.method)
    prepared = Prepared(req, method_cls, options, resolved, dataset_options, key, run_dir, run_id, init_stage,
                        init_file)
    _check_output_dir(Path(req.out_dir))
    targets = list(prepared.paths.values()) + ([Path(req.json_path)] if req.json_path else [])
    if req.json_path:
        _check_output_dir(Path(req.json_path).parent)
    existing = [p for p in targets if p.exists()]
    if existing and not req.force:
        raise HarnessError(f"{existing[0]} exists; a run never overwrites results unless asked (--force)")
    return prepared


def _prepare_init(req: RunRequest, method_cls: type[Method], options: Options, dataset_over: dict,
                  init_over: dict) -> tuple[Prepared | None, Path | None]:
    """The first stage of a two-step run: a Prepared run (init=<method>), a results JSON (init=<file>.json), or
    neither (the method's own init values, or a method without an init option)."""
    name = method_cls.init_option
    if name is None:
        if init_over:
            raise HarnessError(f"method '{req.method}' has no first stage: init.{next(iter(init_over))} does not apply")
        return None, None
    value = str(getattr(options, name))
    if value in method_cls.init_builtin:
        if init_over:
            raise HarnessError(f"init.{next(iter(init_over))}: {name}={value} has no first stage to configure")
        return None, None
    if value.endswith(".json"):
        path = Path(value).expanduser()
        if not path.is_file():
            raise HarnessError(f"{name}={value}: results file not found")
        if not path.with_suffix(".npz").is_file():
            raise HarnessError(f"{name}={value}: its poses file {path.with_suffix('.npz')} is missing")
        return None, path
    if value in registry.METHODS:
        if value == req.method:
            raise HarnessError(f"{name}={value}: a method cannot be its own first stage")
        stage_over = {k: v for k, v in init_over.items() if k != "preset"}
        stage_over.update({f"dataset.{k}": v for k, v in dataset_over.items()})
        stage_req = RunRequest(method=value, dataset=req.dataset, preset=str(init_over.get("preset", "default")),
                               overrides=stage_over, seed=req.seed, device=req.device, out_dir=req.out_dir,
                               data_root=req.data_root, recording_id=req.recording_id,
                               run_id=None if req.run_id is None else f"{req.run_id}-init-{value}",
                               overlay=req.overlay, debug=req.debug, force=req.force)
        return prepare(stage_req, _stage=f"first stage {value}"), None
    builtin = ", ".join(method_cls.init_builtin)
    raise HarnessError(f"{name}={value}: expected {builtin + ', ' if builtin else ''}a registered method "
                       f"(`harness list`) or a results .json")


@contextmanager
def signals_as_interrupts():
    """SIGTERM and SIGHUP raise RunInterrupted like Ctrl-C does (main thread only; elsewhere a no-op).

    A signal ignored when we got here stays ignored: `nohup harness bench ...` set SIGHUP to SIG_IGN so that the
    bench outlives the terminal, and a non-interactive shell starts background jobs with SIGINT ignored (Python then
    raises no KeyboardInterrupt either); taking those over would undo what the user asked for.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise RunInterrupted(signum)

    previous = {}
    for sig in (signal.SIGTERM, signal.SIGHUP):
        if signal.getsignal(sig) is signal.SIG_IGN:
            continue
        previous[sig] = signal.signal(sig, handler)
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def load_initial(path: Path, scene) -> InitialEstimate:
    """An InitialEstimate from a results JSON's .npz, matched to `scene` by image name."""
    npz = Path(path).with_suffix(".npz")
    try:
        with np.load(npz) as data:
            poses = np.asarray(data["world_from_cam"], np.float64)
            reg = np.asarray(data["registered"], bool)
            K = np.asarray(data["K"], np.float64) if "K" in data else None
            points = np.asarray(data["points"], np.float64).reshape(-1, 3) if "points" in data else None
            names = [str(n) for n in data["image_names"]] if "image_names" in data else None
    except (OSError, ValueError, KeyError) as exc:
        raise HarnessError(f"{npz}: not a readable poses file ({exc})") from None
    n = scene.n_images
    if poses.shape != (n, 4, 4) or reg.shape != (n,):
        raise HarnessError(f"{npz}: poses for {len(reg)} images, scene {scene.name} has {n}")
    if names is not None and names != list(scene.image_names):
        raise HarnessError(f"{npz}: its image names differ from scene {scene.name}'s")
    return InitialEstimate(poses, reg, K, points, source=str(path))


def run(req: RunRequest | Prepared) -> dict:
    """Execute one run and write its files. Returns the results dict (the JSON).

    Raises HarnessError for bad input before writing anything. A failure inside the method is recorded as
    status "failed" with a one-line error; an interrupt as status "interrupted" (RunInterrupted is raised after
    the files are written).
    """
    prepared = req if isinstance(req, Prepared) else prepare(req)
    req = prepared.req
    with signals_as_interrupts():
        try:
            return _run(prepared)
        except KeyboardInterrupt as exc:
            if isinstance(exc, RunInterrupted):
                raise
            raise RunInterrupted(signal.SIGINT, written=False) from None


def _run(prepared: Prepared) -> dict:
    req = prepared.req
    method_cls = prepared.method_cls
    t_start = time.perf_counter()
    device = resolve_device(req.device)
    sweep_stale()

    t0 = time.perf_counter()
    scene = registry.load_scene_resolved(prepared.dataset, prepared.dataset_options)
    t_load = time.perf_counter() - t0
    if scene.n_images < method_cls.min_images:
        raise HarnessError(f"{req.method} needs at least {method_cls.min_images} images; "
                           f"scene {scene.name} has {scene.n_images}")

    initial, init_link = None, None
    if prepared.init_stage is not None:
        stage = run(prepared.init_stage)
        if stage["status"] != "ok":
            raise HarnessError(f"first stage {prepared.init_stage.req.method} {stage['status']}: {stage['error']}")
        initial = load_initial(Path(stage["_json_path"]), scene)
        init_link = {"method": stage["method"], "preset": stage["preset"], "results": stage["_json_path"],
                     "run_id": stage["run_id"], "time_s": stage["time_s"]["total"]}
    elif prepared.init_file is not None:
        initial = load_initial(prepared.init_file, scene)
        init_link = {"results": str(prepared.init_file)}
    declared = method_cls.reference_needs(prepared.options)
    inputs, reference = scene.split(declared, initial)

    from harness.app.evaluation import RunProbe
    from harness.app.recording import Recorder

    paths = prepared.paths
    prepared.run_dir.mkdir(parents=True, exist_ok=True)
    full_config = {"method": prepared.options.to_dict(), "dataset": scene.provenance.params, "preset": req.preset,
                   "seed": req.seed, "device": device}
    results: dict = {
        "method": req.method, "preset": req.preset, "dataset": req.dataset, "seed": req.seed,
        "status": "running", "error": None, "n_images": scene.n_images, "n_registered": 0,
        "metrics": {}, "stats": {}, "evaluation": {}, "time_s": {}, "recording": str(paths["rrd"]),
        "poses": str(paths["npz"]), "config": full_config, "uses_reference": sorted(declared), "init": init_link,
        "versions": versions(), "run_id": prepared.run_id, "run_key": prepared.run_key, "device": device,
        "reference": {"pose_quality": scene.provenance.pose_quality, "format": scene.provenance.format,
                      "path": scene.provenance.path},
        "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }

    recorder = Recorder(paths["rrd"], method=req.method, recording_id=req.recording_id, overlay=req.overlay)
    interrupted: RunInterrupted | None = None
    result: MethodResult | None = None
    try:
        recorder.log_config(full_config)
        recorder.log_scene(scene)
        probe = RunProbe(reference, scene.K, inputs.sizes(), recorder)
        seed_everything(req.seed)
        method = method_cls(prepared.options, device, req.seed)
        t0 = time.perf_counter()
        try:
            result = method.run(inputs, recorder, probe)
            results["status"] = "ok"
        except KeyboardInterrupt as exc:
            interrupted = exc if isinstance(exc, RunInterrupted) else RunInterrupted(signal.SIGINT)
            results["status"] = "interrupted"
            results["error"] = f"interrupted ({signal.Signals(interrupted.signum).name})"
        except HarnessError as exc:
            results["status"] = "failed"
            results["error"] = str(exc)
        except Exception as exc:  # a method bug or numerical failure: keep the run's record, one line
            results["status"] = "failed"
            results["error"] = f"{type(exc).__name__}: {exc}".splitlines()[0]
            if req.debug:
                traceback.print_exc()
        t_method = time.perf_counter() - t0 - probe.time_s

        if result is None:
            result = MethodResult.empty(scene.n_images)
        _score(results, scene, result, recorder, req.method)
        results["evaluation"] = _jsonable(probe.summary())
        results["time_s"] = {"total": None, "load": t_load, "method": t_method, "evaluation": probe.time_s,
                             **({"init_stage": init_link["time_s"]} if init_link and "time_s" in init_link else {}),
                             **result.time_s}
        arrays = {"world_from_cam": result.world_from_cam, "registered": result.registered,
                  "K": result.K if result.K is not None else scene.K, "image_names": np.array(scene.image_names)}
        if scene.world_from_cam is not None:
            arrays["ref_world_from_cam"] = scene.world_from_cam
        if result.points is not None:
            arrays["points"] = np.asarray(result.points, dtype=np.float64)
            if result.point_colors is not None:
                arrays["point_colors"] = np.asarray(result.point_colors, dtype=np.uint8)
        if result.tracks is not None:
            arrays["tracks"] = np.asarray(result.tracks, dtype=np.float64).reshape(-1, 4)
        if result.artifacts:
            results["files"] = str(paths["files"])
        results["time_s"]["total"] = time.perf_counter() - t_start
        recorder.log_result_summary({"status": results["status"], "n_registered": results["n_registered"],
                                     **{k: v for k, v in results["metrics"].items() if v is not None}})
        _write_outputs(prepared, results, arrays, recorder, result.artifacts)
    except KeyboardInterrupt as exc:  # a second signal while scoring or writing: nothing half-written stays
        _close_quietly(recorder)
        _remove_run_files(prepared)
        raise RunInterrupted(getattr(exc, "signum", signal.SIGINT), written=False) from None
    except BaseException:
        _close_quietly(recorder)
        _remove_run_files(prepared)
        raise
    results["_json_path"] = str(paths["json"])
    if interrupted is not None:
        raise RunInterrupted(interrupted.signum, written=True)
    return results


def _score(results: dict, scene, result: MethodResult, recorder, method: str) -> None:
    from harness.core.metrics import evaluate_poses

    results["n_registered"] = int(result.registered.sum())
    results["registered"] = [bool(r) for r in result.registered]
    results["stats"] = _jsonable(result.stats)
    # every metric key is present; null where the scene has no reference poses or the run did not finish
    reference = scene.world_from_cam if results["status"] == "ok" else None
    metrics = evaluate_poses(result.world_from_cam, reference, result.registered)
    results["metrics"] = _jsonable(metrics)
    if results["status"] == "ok":  # also without a reference: the estimate along `frame` in its own frame
        recorder.log_comparison(scene, result)


def _jsonable(obj):
    """Numbers as finite floats or None, numpy scalars and arrays as Python values, recursively."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return _finite_or_none(obj)
    return obj


def _write_outputs(prepared: Prepared, results: dict, arrays: dict, recorder, artifacts: dict[str, bytes]) -> None:
    """Artifacts, the npz, then the closed .rrd, then the JSON (last: a JSON means the run's files are complete).
    A failed write removes this run's files and raises one line naming the file."""
    from harness.core.atomic import atomic_write_bytes

    paths = prepared.paths
    current = paths["files"]
    try:
        for name, data in artifacts.items():
            current = paths["files"] / name
            if Path(name).is_absolute() or ".." in Path(name).parts:
                raise OSError(f"artifact name {name!r} leaves the run folder")
            atomic_write_bytes(current, data)
        current = paths["npz"]
        atomic_write_npz(paths["npz"], **arrays)
        current = paths["rrd"]
        recorder.close()
        if not paths["rrd"].is_file():
            raise OSError("the recording was not written")
        current = paths["json"]
        atomic_write_json(paths["json"], results)
        if prepared.req.json_path:
            current = Path(prepared.req.json_path)
            atomic_write_json(current, results)
    except (OSError, RuntimeError) as exc:  # RuntimeError: Rerun's file sink failed (disk full)
        _close_quietly(recorder)
        _remove_run_files(prepared)
        reason = getattr(exc, "strerror", None) or str(exc).splitlines()[0]
        raise HarnessError(f"{current}: could not be written ({reason}); this run's files were removed") from None


def _close_quietly(recorder) -> None:
    """Close a recorder on an error path: a second failure (the disk is still full) must not hide the first."""
    try:
        recorder.close()
    except (OSError, RuntimeError):
        pass


def _remove_run_files(prepared: Prepared) -> None:
    for path in prepared.paths.values():
        try:
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink()
        except FileNotFoundError:
            pass
        except OSError:
            pass
