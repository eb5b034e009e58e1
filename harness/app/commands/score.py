"""`harness score`: score poses from another tool's file exactly as `harness run` scores a method.

The file is read and checked (harness.app.formats), the scene is loaded and the poses are matched to its images,
all before anything is written: bad input is one line naming the file (and line), exit 2, nothing on disk. Then the
normal runner runs an `ExternalPoses` method that returns those poses, so the run writes what `harness run` writes:
results JSON, .npz, .rrd (the file's cameras and points, the aligned cameras over the reference) and a table row,
under the method name `external:<file stem>` (or `--name`). `harness compare` and bench tables mix such rows with
the built-in methods'.

Why the poses reach the method as a class attribute of a class made per call: the runner builds the method as
`cls(options, device, seed)` and gives it only `Inputs`, so the class is the one channel the command controls. The
file is read once and what was checked is exactly what is scored (re-reading a path inside the run could meet a
changed file, and its errors would come after the run's files exist). The file's path, format and COLMAP sub-model
are still options, so they are in the results JSON's config and in the run key.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import ClassVar

import click

from harness.app.cli_common import user_errors
from harness.app.formats import FORMATS
from harness.core.errors import HarnessError
from harness.core.method import Method, MethodResult
from harness.core.options import Options, option

SCORE_FORMATS = ("auto", *FORMATS)


@dataclasses.dataclass(frozen=True)
class ExternalOptions(Options):
    poses: str = option("", "the pose file or folder scored (set by `harness score --poses`)")
    format: str = option("auto", "its format (set by `harness score --format`, detected when auto)",
                         choices=SCORE_FORMATS)
    model: int = option(-1, "COLMAP: the sub-model folder number to take; -1: the one with the most images",
                        minimum=-1)


class ExternalPoses(Method):
    """Returns the poses of a file matched to the scene by `harness score` (`matched`, set on a per-call subclass)."""

    name = "external"
    description = "poses read from another tool's file (harness score)"
    Options = ExternalOptions
    min_images = 1
    matched: ClassVar = None  # harness.app.formats.MatchedPoses

    def run(self, inputs, recorder, probe) -> MethodResult:
        matched = self.matched
        if matched is None:
            raise HarnessError(f"{self.name}: no poses were matched before the run (use `harness score`)")
        if list(matched.image_names) != list(inputs.image_names):
            raise HarnessError(f"{self.name}: the poses were matched to other images than scene {inputs.name}'s")
        K = matched.K if matched.K is not None else inputs.K
        recorder.log_text(f"{self.name}: {int(matched.registered.sum())}/{inputs.n_images} images from "
                          f"{self.options.poses} ({self.options.format}, matched by {matched.stats['match_rule']})")
        recorder.log_cameras(matched.world_from_cam, K, inputs.sizes(), matched.registered)
        if matched.points is not None and len(matched.points):
            recorder.log_points(matched.points, matched.point_colors)
        return MethodResult(matched.world_from_cam.copy(), matched.registered.copy(), K=matched.K,
                            points=matched.points, point_colors=matched.point_colors, tracks=matched.tracks,
                            stats=dict(matched.stats))


def default_name(path: Path) -> str:
    """`external:<file stem>`; a file whose name the format fixes stands for its folder (a COLMAP model's
    images.bin, transforms.json, poses_bounds.npy: external:<folder>)."""
    from harness.app.formats import colmap, llff

    path = Path(path).resolve()
    if path.is_file() and (path.stem in colmap.FILES or path.name in ("transforms.json", llff.FILE)):
        path = path.parent
    return f"external:{path.name if path.is_dir() else path.stem}"


@click.command("score")
@click.option("--dataset", "-d", required=True, help="Dataset name or FORMAT:PATH (the scene the poses are of).")
@click.option("--poses", "poses_path", required=True, type=click.Path(),
              help="Pose file or folder: TUM, KITTI, COLMAP model, transforms.json, poses_bounds.npy, run .npz/.json.")
@click.option("--format", "fmt", default="auto", show_default=True, type=click.Choice(SCORE_FORMATS),
              help="Format of --poses (auto: detected from the file).")
@click.option("--name", default=None, help="Method name in results and tables (default: external:<file stem>).")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
              help="model=N (COLMAP sub-model) or a loader option dataset.KEY=VALUE (repeatable).")
@click.option("--out", "out_dir", default="recordings", show_default=True, type=click.Path(file_okay=False),
              help="Output folder for .rrd/.json/.npz.")
@click.option("--data-root", default=None, help="Data root (default: $HARNESS_DATA, else ./data).")
@click.option("--json", "json_path", default=None, type=click.Path(dir_okay=False),
              help="Also write the results JSON here.")
@click.option("--force", is_flag=True, help="Overwrite result files that exist (refused otherwise).")
@user_errors
def score(dataset, poses_path, fmt, name, sets, out_dir, data_root, json_path, force) -> None:
    """Score poses from another tool's file like a method run: results JSON, .npz, .rrd and a table row."""
    from harness.app import formats, registry, runner
    from harness.app.cli_common import print_run
    from harness.app.config import parse_overrides, split_overrides

    overrides = parse_overrides(sets)
    method_over, _, init_over = split_overrides(overrides)
    if init_over:
        raise HarnessError(f"--set init.{next(iter(init_over))}: harness score has no first stage")
    for key in ("poses", "format"):
        if key in method_over:
            raise HarnessError(f"--set {key}=...: give it as --{key}")
    path = Path(poses_path).expanduser()
    name = name if name is not None else default_name(path)
    if not name.strip() or any(c in name for c in "\n\r\t"):
        raise HarnessError(f"--name {name!r}: expected a one-line, non-empty name")
    if name in registry.METHODS:
        raise HarnessError(f"--name {name}: that is a built-in method's name; tables would mix the two")

    model = ExternalPoses.resolve("default", method_over).model  # typed and range-checked like any option
    pose_file = formats.read(path, fmt, model=model)
    method_cls = type("ExternalPoses", (ExternalPoses,), {"name": name, "matched": None})
    req = runner.RunRequest(
        method=name, dataset=dataset, overrides={**overrides, "poses": str(path.resolve()), "format": pose_file.format},
        out_dir=Path(out_dir), data_root=data_root, json_path=Path(json_path) if json_path else None,
        debug=click.get_current_context().find_root().params.get("debug", False), force=force,
        method_class=method_cls, device="cpu")
    prepared = runner.prepare(req)
    scene = registry.load_scene_resolved(prepared.dataset, prepared.dataset_options)
    sizes = [scene.image_size(i) for i in range(scene.n_images)]
    method_cls.matched = formats.match(pose_file, scene.image_names, sizes, scene.K, scene.name)
    for note in method_cls.matched.notes:
        click.echo(note, err=True)
    results = runner.run(prepared)
    print_run(results)
    if results["status"] != "ok":
        raise SystemExit(1)
