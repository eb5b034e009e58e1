"""Speed of barf / nerfmm / nerf presets on lego (this machine): iterations/s, ray-samples/s, and where a step's
time goes.

Usage: .venv/bin/python benchmarks/nerf_speed.py [--steps 20] [--warmup 30] [--presets tiny,medium,paper]
           [--methods barf] [--threads 1] [--set occupancy=true ...] [--profile] [--compile]
One line per (method, preset): it/s and ray-samples/s (rays x samples per ray, n_samples + n_importance: what a
step renders with gradients) over `steps` training steps, after `warmup` steps with every band open (an occupancy
grid needs a field that has seen the images before it can cull anything), and the share of those samples the
field evaluated. --profile adds the share of each labelled phase of a step (methods/nerf/trainer.py: nerf.sample,
importance, encode, decode, composite, backward, optimiser, occupancy) from torch.profiler.

Before/after on a shared CPU: run the baseline's code through this same script in the same shell script, e.g.
`git worktree add /tmp/base <commit>; PYTHONPATH=/tmp/base .venv/bin/python benchmarks/nerf_speed.py ...` right
before or after the current tree, and compare ratios (counters absent from old code are shown as "-").
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

PHASES = ("nerf.sample", "nerf.importance", "nerf.encode", "nerf.decode", "nerf.composite", "nerf.backward",
          "nerf.optimiser", "nerf.occupancy")


def phase_shares(prof, total_s: float) -> str:
    """'phase share%' for the labelled ranges of a profile (their CPU total, nested ranges counted in their own)."""
    totals = {k.key: k.cpu_time_total for k in prof.key_averages() if k.key in PHASES}
    parts = [f"{p.split('.')[1]} {100 * totals[p] / 1e6 / total_s:.0f}%" for p in PHASES if p in totals]
    return ", ".join(parts)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=30)
    ap.add_argument("--presets", default="tiny,medium,paper")
    ap.add_argument("--methods", default="barf,nerfmm,nerf")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="option overrides")
    ap.add_argument("--profile", action="store_true", help="also print the share of each phase of a step")
    ap.add_argument("--compile", action="store_true",
                    help="torch.compile the field's forward (its compile time falls in the warm-up, printed)")
    ap.add_argument("--label", default="", help="a tag printed on each line (e.g. before / after)")
    ap.add_argument("--data", default=os.environ.get("HARNESS_DATA", "../shared/data"))
    args = ap.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    from datasets.blender import load
    from methods.nerf.method import Barf, Nerf, NerfMM, object_frame
    from methods.nerf.trainer import NerfTrainer, Space

    overrides = dict(kv.split("=", 1) for kv in args.set)
    scene = load(os.path.join(args.data, "nerf_synthetic", "lego"))
    inputs, _ = scene.split()
    classes = {"barf": Barf, "nerfmm": NerfMM, "nerf": Nerf}
    for name in args.methods.split(","):
        cls = classes[name]
        for preset in args.presets.split(","):
            m = cls.create(preset, **overrides)
            cfg = m.resolved_config("box")  # the method's own autos too, as its runs use them
            if cls.refine_poses and "pose_warmup" in cfg:
                cfg["pose_warmup"] = 0.0  # time the steady state: poses move
            images, K = m._prepare_images(inputs, scene.K, int(cfg["max_size"]))
            n = len(images)
            fixed = np.zeros(n, bool)
            fixed[0] = True
            # the reference poses in the method's box frame as the starting poses (a benchmark, not a method:
            # it may read them); their values do not change the cost of a step, only what the field learns
            c, s = object_frame(scene.world_from_cam)
            norm_from_world = np.diag([s, s, s, 1.0])
            norm_from_world[:3, 3] = -s * c
            torch.manual_seed(0)
            tr = NerfTrainer(cfg, images, K, norm_from_world @ scene.world_from_cam, np.ones(n, bool), fixed,
                             Space("box", m.options.bound), "cpu", 0, cls.refine_poses, cls.learn_focal,
                             cls.coarse_to_fine)
            tr.it = tr.steps  # all bands open (and any occupancy grid past its start): the steady-state cost
            if args.compile:
                tr.field.forward = torch.compile(tr.field.forward)
            t_warm = time.perf_counter()
            for _ in range(args.warmup):
                tr.step()
            t_warm = time.perf_counter() - t_warm
            drawn0, evald0 = getattr(tr, "samples_drawn", 0), getattr(tr, "samples_evaluated", 0)
            prof = None
            if args.profile:
                from torch.profiler import ProfilerActivity, profile

                prof = profile(activities=[ProfilerActivity.CPU])
                prof.__enter__()
            t0 = time.perf_counter()
            for _ in range(args.steps):
                tr.step()
            dt = time.perf_counter() - t0
            if prof is not None:
                prof.__exit__(None, None, None)
            cfg = tr.cfg  # the rays and samples resolved for the box (trainer.AUTO_BY_SPACE)
            n_fine = int(cfg.get("n_importance") or 0)
            # the samples rendered with gradients (an importance pass's stratified samples are also rendered,
            # without gradients, first)
            ray_samples = args.steps * int(cfg["n_rays"]) * (int(cfg["n_samples"]) + n_fine)
            evaluated = "-"
            if hasattr(tr, "samples_drawn"):
                evaluated = f"{(tr.samples_evaluated - evald0) / max(tr.samples_drawn - drawn0, 1):.2f}"
            line = (f"{args.label + ' ' if args.label else ''}{name:6s} {preset:12s} {images.shape[2]}x{images.shape[1]} "
                    f"rays {cfg['n_rays']} x {cfg['n_samples']}{f'+{n_fine}' if n_fine else ''} {cfg['field']}: "
                    f"{args.steps / dt:6.2f} it/s "
                    f"{ray_samples / dt / 1e3:7.0f} k ray-samples/s, evaluated {evaluated}")
            if prof is not None:
                line += " | " + phase_shares(prof, dt)
            print(line + f" (warm-up {t_warm:.1f} s{', compiled' if args.compile else ''}, threads "
                         f"{torch.get_num_threads()}, load {os.getloadavg()[0]:.1f})", flush=True)


if __name__ == "__main__":
    main()
