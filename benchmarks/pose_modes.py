"""Where a forward-facing run's rotation error lies: BARF's error split into its two weak modes and the rest.

    .venv/bin/python benchmarks/pose_modes.py RUN.json|RUN.npz|FOLDER ...

For each run (the .npz beside a results JSON; a folder is searched for them) prints BARF's rotation / translation
x100, then `harness.core.metrics.barf_rotation_modes`: the rotation every camera shares after BARF's centres-only
alignment (pitch, yaw, roll about the mean camera's x, y, z), the toe gain (each camera turned away from the
others by this much per reference unit of its offset; to first order the same images as every disparity lower by
it in radians), and the mean per-camera remainder. On fern from identity (stop 27) the two modes hold all but
0.08-0.09 deg of each camera's error. The last two columns check BARF's alignment itself
(`harness.core.metrics.barf_orientation_alignment`): the rotation error when the alignment's rotation is fitted
to the orientations instead of the centres, and the centres' RMS residual under BARF's alignment and under that
one (fern s2, stop 33: 0.955 -> 0.487 deg, but 0.0447 -> 0.0581 units: the centres pin the alignment, so the
common rotation is the estimate's, not the metric's). Needs the reference poses the run's .npz carries
(`ref_world_from_cam`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def run_files(paths: list[str]) -> list[tuple[str, Path]]:
    """(label, .npz) of every run named: a .json or .npz itself (labelled by its name), or every .npz under a
    folder (sorted; labelled by its path from the folder's parent, e.g. `f2_lrf6/fern/barf/RUN`)."""
    out: list[tuple[str, Path]] = []
    for p in map(Path, paths):
        if p.is_dir():
            out += [(str(f.relative_to(p.parent).with_suffix("")), f) for f in sorted(p.rglob("*.npz"))]
        else:
            out.append((p.stem, p.with_suffix(".npz")))
    return out


def main(argv: list[str] | None = None) -> int:
    from harness.core.metrics import barf_errors, barf_orientation_alignment, barf_rotation_modes

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="RUN.json, RUN.npz or a folder of runs")
    args = parser.parse_args(argv)
    loaded = []
    for label, npz in run_files(args.runs):  # every file read before anything is printed
        try:
            with np.load(npz) as data:
                loaded.append((label, data["world_from_cam"], data["ref_world_from_cam"],
                               data["registered"].astype(bool)))
        except (OSError, KeyError, ValueError) as exc:
            print(f"{npz}: not a run's poses file with reference poses ({exc})", file=sys.stderr)
            return 2
    print("| run | rotation ° | translation x100 | pitch ° | yaw ° | roll ° | toe °/unit | remainder ° "
          "| rotation °, orientation-aligned | centre rms, BARF -> orientation-aligned |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for label, est, ref, reg in loaded:
        rot, trans = barf_errors(est, ref, reg)
        modes = barf_rotation_modes(est, ref, reg)
        pitch, yaw, roll = modes["common_deg"]
        check = barf_orientation_alignment(est, ref, reg)
        rms_barf, rms_orient = check["centre_rms"]
        print(f"| {label} | {rot.mean():.3f} | {100 * trans.mean():.2f} | {pitch:+.2f} | {yaw:+.2f} | "
              f"{roll:+.2f} | {modes['toe_deg_per_unit']:+.3f} | {modes['remainder_deg'].mean():.2f} | "
              f"{check['rot_deg'].mean():.3f} | {rms_barf:.4f} -> {rms_orient:.4f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
