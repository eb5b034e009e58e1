"""Running one method on one scene: load, run, score, and write the .rrd / .json / .npz of DESIGN.md.

Everything that can fail because of the user's input (names, options, files) fails before anything is written.
Results are written atomically (temporary file, then rename), so an interrupted run never leaves half a JSON;
a run interrupted with Ctrl-C still writes its JSON with status "interrupted" and a readable .rrd.
"""

from __future__ import annotations

import os
import platform
import random
import re
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass, field
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path

import numpy as np

from harness.app import registry
from harness.core.atomic import atomic_write_json, atomic_write_npz
from harness.app.config import resolve_method_config, split_overrides
from harness.core.errors import HarnessError
from harness.core.method import MethodResult

PROJECT_ROOT = Path(__file__).resolve().parents[2]
_PACKAGES = ["numpy", "scipy", "opencv-python-headless", "torch", "kornia", "pycolmap", "rerun-sdk", "evo"]


@dataclass
class RunRequest:
    """One run: what the CLI's `harness run` options hold."""

    method: str
    dataset: str
    preset: str = "default"
    overrides: dict[str, str] = field(default_factory=dict)
    seed: int = 0
    device: str = "auto"
    out_dir: Path = Path("recordings")
    data_root: str | None = None
    json_path: Path | None = None
    recording_id: str | None = None
    run_id: str | None = None
    overlay: bool = False  # benches: namespace 2D/metric entities by method so runs overlay in one viewer
    debug: bool = False


def resolve_device(device: str) -> str:
    """'auto' -> 'cuda' when torch sees a GPU, else 'cpu'. Does not import torch unless needed."""
    if device not in ("auto", "cpu", "cuda"):
        raise HarnessError(f"--device {device}: expected auto, cpu or cuda")
    if device == "cpu":
        return "cpu"
    import importlib.util

    has_torch = importlib.util.find_spec("torch") is not None
    cuda = False
    if has_torch:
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


def prepare(req: RunRequest):
    """Resolve everything that can fail on user input. Returns (method_cls, config, scene_loader closure)."""
    spec = registry.get_method_spec(req.method)
    method_over, dataset_over = split_overrides(req.overrides)
    resolved = registry.resolve_dataset(req.dataset, req.data_root)  # checks the folder before importing anything
    method_cls = registry.import_target(spec.target)
    config = resolve_method_config(req.method, method_cls.presets, req.preset, method_over)
    return method_cls, config, dataset_over, resolved


def run(req: RunRequest) -> dict:
    """Execute one run and write its files. Returns the results dict (the JSON).

    Raises HarnessError for bad input before writing anything. A failure inside the method is recorded as
    status "failed" with a one-line error; Ctrl-C as status "interrupted" (KeyboardInterrupt is re-raised
    after the files are written).
    """
    t_start = time.perf_counter()
    method_cls, config, dataset_over, _ = prepare(req)
    device = resolve_device(req.device)

    t0 = time.perf_counter()
    scene = registry.load_scene(req.dataset, req.data_root, dataset_over)
    t_load = time.perf_counter() - t0

    from harness.app.recording import Recorder

    run_id = req.run_id or f"{datetime.now(timezone.utc).strftime('%Y%m%d-%H%M%S')}-s{req.seed}-{os.getpid()}"
    run_dir = Path(req.out_dir) / safe_name(req.dataset) / req.method
    run_dir.mkdir(parents=True, exist_ok=True)
    rrd_path = run_dir / f"{run_id}.rrd"
    json_path = run_dir / f"{run_id}.json"
    npz_path = run_dir / f"{run_id}.npz"

    full_config = {"method": config, "dataset": scene.provenance.params, "preset": req.preset,
                   "seed": req.seed, "device": device}
    results: dict = {
        "method": req.method, "preset": req.preset, "dataset": req.dataset, "seed": req.seed,
        "status": "running", "error": None, "n_images": scene.n_images, "n_registered": 0,
        "metrics": {}, "stats": {}, "time_s": {}, "recording": str(rrd_path), "poses": str(npz_path),
        "config": full_config, "versions": versions(), "run_id": run_id, "device": device,
        "reference": {"pose_quality": scene.provenance.pose_quality, "format": scene.provenance.format,
                      "path": scene.provenance.path},
        "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }

    recorder = Recorder(rrd_path, method=req.method, recording_id=req.recording_id, overlay=req.overlay)
    recorder.log_config(full_config)
    recorder.log_scene(scene)

    seed_everything(req.seed)
    method = method_cls(config, device, req.seed)
    result: MethodResult | None = None
    interrupted = False
    t0 = time.perf_counter()
    try:
        result = method.run(scene, recorder)
        results["status"] = "ok"
    except KeyboardInterrupt:
        interrupted = True
        results["status"] = "interrupted"
        results["error"] = "interrupted by the user (Ctrl-C)"
    except HarnessError as exc:
        results["status"] = "failed"
        results["error"] = str(exc)
    except Exception as exc:  # a method bug or numerical failure: keep the run's record, one line
        results["status"] = "failed"
        results["error"] = f"{type(exc).__name__}: {exc}".splitlines()[0]
        if req.debug:
            traceback.print_exc()
    t_method = time.perf_counter() - t0

    if result is None:
        result = MethodResult.empty(scene.n_images)
    results["n_registered"] = int(result.registered.sum())
    results["registered"] = [bool(r) for r in result.registered]
    results["stats"] = {k: (_finite_or_none(v) if isinstance(v, (int, float, np.floating, np.integer)) else v)
                        for k, v in result.stats.items()}
    from harness.core.metrics import evaluate_poses

    # every metric key is present; null where the scene has no reference poses or the run did not finish
    reference = scene.world_from_cam if results["status"] == "ok" else None
    metrics = evaluate_poses(result.world_from_cam, reference, result.registered)
    results["metrics"] = {k: (_finite_or_none(v) if isinstance(v, (int, float, np.floating, np.integer)) or v is None else v)
                          for k, v in metrics.items()}
    if reference is not None:
        _log_aligned(recorder, scene, result, req.method)
    results["time_s"] = {"total": None, "load": t_load, "method": t_method, **result.time_s}

    arrays = {"world_from_cam": result.world_from_cam, "registered": result.registered,
              "K": result.K if result.K is not None else scene.K, "image_names": np.array(scene.image_names)}
    if scene.world_from_cam is not None:
        arrays["ref_world_from_cam"] = scene.world_from_cam
    if result.points is not None:
        arrays["points"] = np.asarray(result.points, dtype=np.float64)
    atomic_write_npz(npz_path, **arrays)

    results["time_s"]["total"] = time.perf_counter() - t_start
    recorder.log_result_summary({"status": results["status"], "n_registered": results["n_registered"],
                                 **{k: v for k, v in results["metrics"].items() if v is not None}})
    recorder.close()
    atomic_write_json(json_path, results)
    if req.json_path:
        atomic_write_json(Path(req.json_path), results)
    results["_json_path"] = str(json_path)
    if interrupted:
        raise KeyboardInterrupt
    return results


def _log_aligned(recorder, scene, result: MethodResult, method: str) -> None:
    """Log the final estimate Sim(3)-aligned to the reference, so it overlays the reference cameras."""
    from harness.core.geometry import apply_sim3_to_poses
    from harness.core.metrics import align_sim3

    if result.registered.sum() < 3:
        return
    R, t, s = align_sim3(result.world_from_cam, scene.world_from_cam, result.registered)
    aligned = apply_sim3_to_poses(result.world_from_cam, R, t, s)
    sizes = [scene.image_size(i) for i in range(scene.n_images)]
    K = result.K if result.K is not None else scene.K
    recorder.log_cameras(aligned, K, sizes, result.registered, name="aligned")
