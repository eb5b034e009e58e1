"""Pose files of other tools, read into the harness's convention and written from its runs (`harness score`,
`harness export`).

One module per format, each documenting its convention and matching rule: tum, kitti, colmap (text and binary
models), nerfstudio (transforms.json), llff (poses_bounds.npy), harness_npz (a run's own .npz / results .json).
Shared types and checks, and the matching rules, are in `common`.

`detect(path)` names the format of a file or folder (module docstring of each reader for what it accepts):
    folder: colmap (cameras/images files, numbered sub-models, or sparse/), llff (poses_bounds.npy),
            nerfstudio (transforms.json); more than one of these is refused as ambiguous
    file:   COLMAP's cameras/images/points3D .txt/.bin -> colmap; .npy -> llff; .npz -> harness;
            .json -> nerfstudio (a `frames` list) or harness (a results JSON); other text: the first data line's
            count of numbers, 8 -> tum, 12 -> kitti
It raises one line saying which formats were tried and why each did not fit.
"""

from __future__ import annotations

import json
from pathlib import Path

from harness.app.formats import colmap, harness_npz, kitti, llff, nerfstudio, tum
from harness.app.formats.common import Estimate, MatchedPoses, PoseFile, first_line_width, match
from harness.core.errors import HarnessError

READERS = {"tum": tum, "kitti": kitti, "colmap": colmap, "nerfstudio": nerfstudio, "llff": llff,
           "harness": harness_npz}
FORMATS = tuple(READERS)  # what `harness score --format` accepts (besides auto)
EXPORT_FORMATS = ("tum", "kitti", "colmap", "nerfstudio", "llff")  # what `harness export --to` writes

__all__ = ["EXPORT_FORMATS", "FORMATS", "Estimate", "MatchedPoses", "PoseFile", "detect", "match", "read", "write"]


def detect(path: Path) -> str:
    """The format name of `path` (module docstring); HarnessError naming what was tried when none fits."""
    path = Path(path)
    if not path.exists():
        raise HarnessError(f"{path}: no such file or folder")
    if path.is_dir():
        return _detect_folder(path)
    if path.stat().st_size == 0:
        raise HarnessError(f"{path}: empty file")
    if path.stem in colmap.FILES and path.suffix in (".txt", ".bin"):
        return "colmap"
    suffix = path.suffix.lower()
    if suffix == ".npy":
        return "llff"
    if suffix == ".npz":
        return "harness"
    if suffix == ".json":
        return _detect_json(path)
    width = first_line_width(path)
    if width == 8:
        return "tum"
    if width == 12:
        return "kitti"
    found = "no data line of numbers" if width is None else f"{width} numbers on its first data line"
    raise HarnessError(f"{path}: cannot tell the format (tried tum: 8 numbers per line, kitti: 12 per line, "
                       f"colmap: cameras/images/points3D .txt/.bin, llff: .npy, harness: .npz or results .json, "
                       f"nerfstudio: .json with frames; found {found}); give --format")


def _detect_folder(path: Path) -> str:
    found = []
    if colmap.model_folders(path):
        found.append("colmap")
    if (path / llff.FILE).is_file():
        found.append("llff")
    if (path / "transforms.json").is_file():
        found.append("nerfstudio")
    if len(found) == 1:
        return found[0]
    if found:
        raise HarnessError(f"{path}: holds poses of several formats ({', '.join(found)}); give --format, or the "
                           f"file itself")
    raise HarnessError(f"{path}: cannot tell the format of this folder (tried colmap: no cameras/images .txt/.bin, "
                       f"numbered sub-models or sparse/; llff: no {llff.FILE}; nerfstudio: no transforms.json); "
                       f"give --format, or the file itself")


def _detect_json(path: Path) -> str:
    try:
        obj = json.loads(path.read_bytes().decode("utf-8-sig", errors="replace"))
    except json.JSONDecodeError as exc:
        raise HarnessError(f"{path}:{exc.lineno}: not valid JSON ({exc.msg}); tried nerfstudio (transforms.json) "
                           f"and harness (results JSON)") from None
    if isinstance(obj, dict) and "frames" in obj:
        return "nerfstudio"
    if isinstance(obj, dict) and "method" in obj and "poses" in obj:
        return "harness"
    raise HarnessError(f"{path}: cannot tell the format (tried nerfstudio: no 'frames' list, harness: no "
                       f"'method' and 'poses' of a results JSON); give --format")


def read(path: Path, fmt: str = "auto", model: int = -1) -> PoseFile:
    """Read `path` in format `fmt` ("auto": `detect`). `model`: the COLMAP sub-model (-1: the largest)."""
    path = Path(path)
    if fmt == "auto":
        fmt = detect(path)
    if fmt not in READERS:
        raise HarnessError(f"--format {fmt}: expected auto or one of {', '.join(FORMATS)}")
    if model >= 0 and fmt != "colmap":
        raise HarnessError(f"model={model}: only COLMAP files have sub-models, {path} is {fmt}")
    if fmt == "colmap":
        return colmap.read(path, model)
    return READERS[fmt].read(path)


def write(fmt: str, path: Path, estimate: Estimate, binary: bool = False) -> list[str]:
    """Write `estimate` to `path` in `fmt` (EXPORT_FORMATS); returns notes for the user. `binary`: COLMAP .bin."""
    if fmt not in EXPORT_FORMATS:
        raise HarnessError(f"--to {fmt}: expected one of {', '.join(EXPORT_FORMATS)}")
    if binary and fmt != "colmap":
        raise HarnessError(f"--binary applies to --to colmap only, not {fmt}")
    if not estimate.registered.any():
        raise HarnessError("no registered image: nothing to export")
    if fmt == "colmap":
        return colmap.write(path, estimate, binary=binary)
    return READERS[fmt].write(path, estimate)
