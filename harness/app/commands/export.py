"""`harness export RUN.json --to tum|kitti|colmap|nerfstudio|llff [-o PATH] [--reference]`: a run's poses (or its
scene's reference poses) in another tool's format (harness.app.formats, whose modules give each convention).

What is written comes from the run's .npz: world_from_cam, registered, K, image_names, and the 3D points, colours
and tracks where the method made them (COLMAP's points3D and its images' POINTS2D). The formats with image sizes
(COLMAP, nerfstudio, LLFF) take them from the run's scene, loaded again from the results JSON's dataset and loader
options; where it cannot be loaded (another machine, no data) the sizes are assumed from the principal points
(2 cx + 1, 2 cy + 1: every harness loader but Strecha's and Middlebury's puts it at the image centre) and a note
says so. `--reference` writes the scene's reference poses with the scene's K (no points).

Default output beside the run: `<run>.<fmt>.txt` (tum, kitti), `<run>.colmap/`, `<run>.nerfstudio/transforms.json`,
`<run>.poses_bounds.npy`, with `.reference` before the format for --reference; `-o` names another file or folder
(for llff and nerfstudio a name without .npy / .json is a folder holding poses_bounds.npy / transforms.json, the
names their tools look for). Files that exist are refused unless
--force (which, for COLMAP, first removes the folder's model files of either kind so no stale .bin shadows a .txt).
Every file is written atomically (harness.core.atomic).
"""

from __future__ import annotations

import inspect
import json
from pathlib import Path

import click
import numpy as np

from harness.app.cli_common import user_errors
from harness.app.formats import EXPORT_FORMATS
from harness.core.errors import HarnessError

DEFAULT_SUFFIX = {"tum": ".tum.txt", "kitti": ".kitti.txt", "colmap": ".colmap", "nerfstudio": ".nerfstudio",
                  "llff": ".poses_bounds.npy"}
SIZED_FORMATS = ("colmap", "nerfstudio", "llff")  # formats that hold intrinsics and image sizes
COLMAP_MODEL_FILES = [f"{stem}.{ext}" for stem in ("cameras", "images", "points3D", "rigs", "frames")
                      for ext in ("txt", "bin")]


def _read_results(path: Path) -> dict:
    try:
        results = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise HarnessError(f"{path}: results file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise HarnessError(f"{path}: not a readable results JSON ({type(exc).__name__})") from None
    if not isinstance(results, dict) or not isinstance(results.get("method"), str) or "dataset" not in results:
        raise HarnessError(f"{path}: not a harness results JSON (no method / dataset)")
    return results


def _scene(results: dict, names: list[str], data_root: str | None):
    """The run's scene loaded again (its dataset and the loader options the run used), or (None, why not)."""
    from harness.app import registry

    dataset = str(results["dataset"])
    try:
        resolved = registry.resolve_dataset(dataset, data_root)
        loader = registry.import_target(resolved.loader)
        accepted = set(inspect.signature(loader).parameters) - set(resolved.options)
        used = (results.get("config") or {}).get("dataset") or {}
        options = {k: v for k, v in used.items() if k in accepted}
        scene = registry.load_scene(dataset, data_root, options)
    except HarnessError as exc:
        return None, str(exc)
    if list(scene.image_names) != names:
        return None, f"scene {dataset} as loaded now has other images than the run's"
    return scene, ""


def _output(run_json: Path, fmt: str, reference: bool, output: str | None) -> tuple[Path, Path]:
    """(the path the user names, the file written: transforms.json / poses_bounds.npy inside a folder named without
    the .json / .npy suffix)."""
    if output:
        target = Path(output).expanduser()
    else:
        target = run_json.with_name(run_json.stem + (".reference" if reference else "") + DEFAULT_SUFFIX[fmt])
    if fmt == "nerfstudio" and target.suffix != ".json":
        return target, target / "transforms.json"
    if fmt == "llff" and target.suffix != ".npy":
        return target, target / "poses_bounds.npy"
    return target, target


def _refuse_overwrite(fmt: str, target: Path, written: Path, force: bool) -> None:
    if fmt == "colmap":
        present = [target / f for f in COLMAP_MODEL_FILES if (target / f).exists()]
        if target.exists() and not target.is_dir():
            raise HarnessError(f"{target}: exists and is not a folder (a COLMAP model is a folder)")
        if present and not force:
            raise HarnessError(f"{present[0]} exists; export never overwrites unless asked (--force)")
        for f in present:  # --force: no stale file of the other kind (or COLMAP 4's rigs/frames) stays beside
            f.unlink()
    elif written.exists() and not force:
        raise HarnessError(f"{written} exists; export never overwrites unless asked (--force)")


@click.command("export")
@click.argument("run_json", type=click.Path(dir_okay=False))
@click.option("--to", "fmt", required=True, type=click.Choice(EXPORT_FORMATS), help="Format to write.")
@click.option("-o", "--output", default=None, type=click.Path(),
              help="File to write (tum, kitti; llff .npy, nerfstudio .json) or folder (colmap; llff, nerfstudio "
                   "without that suffix: the fixed file name inside).")
@click.option("--reference", is_flag=True, help="Write the scene's reference poses instead of the run's estimate.")
@click.option("--binary", is_flag=True, help="COLMAP: write .bin files instead of .txt.")
@click.option("--force", is_flag=True, help="Overwrite files that exist (refused otherwise).")
@click.option("--data-root", default=None, help="Data root to reload the run's scene from (image sizes).")
@user_errors
def export(run_json, fmt, output, reference, binary, force, data_root) -> None:
    """Write a run's poses (or with --reference its scene's) as TUM, KITTI, COLMAP, nerfstudio or LLFF."""
    from harness.app import formats
    from harness.app.formats.harness_npz import npz_of, read_arrays

    run_json = Path(run_json).expanduser()
    results = _read_results(run_json)
    arrays = read_arrays(run_json)
    names = [str(n) for n in arrays["image_names"]]
    n = len(names)
    if reference and "ref_world_from_cam" not in arrays:
        raise HarnessError(f"{npz_of(run_json)}: the run's scene {results['dataset']} has no reference poses")
    target, written = _output(run_json, fmt, reference, output)
    _refuse_overwrite(fmt, target, written, force)

    notes = []
    K = np.asarray(arrays["K"], np.float64)
    sizes = [(int(round(2 * k[0, 2] + 1)), int(round(2 * k[1, 2] + 1))) for k in K]
    if fmt in SIZED_FORMATS:  # TUM and KITTI hold poses only
        scene, why_not = _scene(results, names, data_root)
        if scene is not None:
            sizes = [scene.image_size(i) for i in range(n)]
            K = scene.K if reference else K
        else:
            assumed = "image sizes assumed from the principal points (2 cx + 1, 2 cy + 1)"
            if reference:
                assumed += " and the reference written with the run's K"
            notes.append(f"{assumed}: {why_not}")
    if reference:
        estimate = formats.Estimate(names, np.asarray(arrays["ref_world_from_cam"], np.float64),
                                    np.ones(n, bool), K, sizes)
    else:
        points = arrays.get("points")
        estimate = formats.Estimate(
            names, np.asarray(arrays["world_from_cam"], np.float64), arrays["registered"], K, sizes,
            points=None if points is None else np.asarray(points, np.float64).reshape(-1, 3),
            point_colors=arrays.get("point_colors"),
            tracks=None if arrays.get("tracks") is None else np.asarray(arrays["tracks"], np.float64).reshape(-1, 4))
    try:
        notes += formats.write(fmt, written, estimate, binary=binary)
    except OSError as exc:
        raise HarnessError(f"{written}: could not be written ({exc.strerror or exc})") from None
    for note in notes:
        click.echo(note, err=True)
    what = "reference poses" if reference else f"{int(estimate.registered.sum())}/{n} registered poses"
    click.echo(f"{fmt}: {what} of {results['method']} on {results['dataset']} written to {written}")
