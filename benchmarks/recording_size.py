"""Size of a recording per entity: where the bytes of a .rrd go (issue 11: at most 10 MB for a tiny-preset NeRF run,
5 MB for a 20-view SfM run).

    .venv/bin/python benchmarks/recording_size.py RUN.rrd|RUN.json|FOLDER [--all] [--top N]

Reads each file back with rerun.chunk.RrdReader (like harness.app.recording.read_rrd_rows) and prints, per entity
group, the chunks, rows and Arrow bytes (uncompressed, as loaded); the file size on disk is the compressed total.
Entities that differ only by an index (cam_0, cam_1, ... or images/0, images/1, ...) are one group (`cam_*`,
`images/*`) unless --all.
"""

from __future__ import annotations

import argparse
import re
import sys
import warnings
from pathlib import Path

_INDEX = re.compile(r"(?<=/)(cam_)?\d+(?=/|$)")


def group_of(entity: str) -> str:
    """`world/gt/cam_12` -> `world/gt/cam_*`, `images/3/keypoints` -> `images/*/keypoints`, `matches/0_1` kept."""
    return _INDEX.sub(lambda m: (m.group(1) or "") + "*", "/" + entity)[1:]


def entity_sizes(path: Path) -> dict[str, dict[str, int]]:
    """{entity: {"chunks", "rows", "bytes"}} of one .rrd (Arrow bytes of its chunks; Rerun's own entities left out)."""
    from rerun.chunk import RrdReader

    sizes: dict[str, dict[str, int]] = {}
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*no footer.*")
        for chunk in RrdReader(str(path)).stream():
            entity = chunk.entity_path.lstrip("/")
            if entity.startswith("__"):
                continue
            row = sizes.setdefault(entity, {"chunks": 0, "rows": 0, "bytes": 0})
            row["chunks"] += 1
            row["rows"] += chunk.num_rows
            row["bytes"] += chunk.to_record_batch().nbytes
    return sizes


def report(path: Path, all_entities: bool = False, top: int = 25) -> str:
    sizes = entity_sizes(path)
    groups: dict[str, dict[str, int]] = {}
    for entity, row in sizes.items():
        key = entity if all_entities else group_of(entity)
        g = groups.setdefault(key, {"entities": 0, "chunks": 0, "rows": 0, "bytes": 0})
        g["entities"] += 1
        for k in ("chunks", "rows", "bytes"):
            g[k] += row[k]
    total = sum(g["bytes"] for g in groups.values())
    lines = [f"{path}: {path.stat().st_size / 1e6:.2f} MB on disk, {total / 1e6:.2f} MB of Arrow data, "
             f"{len(sizes)} entities, {sum(g['chunks'] for g in groups.values())} chunks",
             f"  {'entity':<44} {'n':>5} {'chunks':>7} {'rows':>7} {'MB':>8} {'share':>6}"]
    ranked = sorted(groups.items(), key=lambda kv: -kv[1]["bytes"])
    for key, g in ranked[:top]:
        lines.append(f"  {key:<44} {g['entities']:>5} {g['chunks']:>7} {g['rows']:>7} {g['bytes'] / 1e6:>8.3f} "
                     f"{100 * g['bytes'] / max(total, 1):>5.1f}%")
    if len(ranked) > top:
        rest = sum(g["bytes"] for _, g in ranked[top:])
        lines.append(f"  ({len(ranked) - top} more groups: {rest / 1e6:.3f} MB)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("target", type=Path, help="a .rrd, its results .json, or a folder of runs")
    parser.add_argument("--all", action="store_true", help="one line per entity instead of per group")
    parser.add_argument("--top", type=int, default=25, help="lines per file (default 25)")
    args = parser.parse_args(argv)
    target = args.target
    if target.is_dir():
        files = sorted(target.rglob("*.rrd"))
    else:
        files = [target if target.suffix == ".rrd" else target.with_suffix(".rrd")]
    files = [f for f in files if f.is_file()]
    if not files:
        print(f"{target}: no .rrd recording found", file=sys.stderr)
        return 2
    for f in files:
        print(report(f, args.all, args.top))
    return 0


if __name__ == "__main__":
    sys.exit(main())
