"""Iterations per second of barf / nerfmm / nerf presets on lego (this machine), side by side.

Usage: .venv/bin/python benchmarks/nerf_speed.py [--steps 20] [--presets tiny,medium,paper] [--threads 1]
Prints one line per (method, preset): it/s measured over `steps` training steps after 2 warm-up steps.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--presets", default="tiny,medium,paper")
    ap.add_argument("--methods", default="barf,nerfmm,nerf")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--data", default=os.environ.get("HARNESS_DATA", "../shared/data"))
    args = ap.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    from datasets.blender import load
    from methods.nerf.method import Barf, Nerf, NerfMM
    from methods.nerf.trainer import NerfTrainer, Space

    scene = load(os.path.join(args.data, "nerf_synthetic", "lego"))
    classes = {"barf": Barf, "nerfmm": NerfMM, "nerf": Nerf}
    for name in args.methods.split(","):
        cls = classes[name]
        for preset in args.presets.split(","):
            m = cls.create(preset)
            cfg = m.config
            inputs, _ = scene.split()
            images, K = m._prepare_images(inputs, scene.K)
            n = len(images)
            fixed = np.zeros(n, bool)
            fixed[0] = True
            # the reference poses as the starting poses (a benchmark, not a method: it may read them); their
            # values do not change the cost of a step
            tr = NerfTrainer(cfg, images, K, scene.world_from_cam, np.ones(n, bool), fixed,
                             Space("box", m.options.bound), "cpu", 0, cls.refine_poses, cls.learn_focal,
                             cls.coarse_to_fine)
            tr.it = tr.steps  # all bands open: the steady-state cost
            for _ in range(2):
                tr.step()
            t0 = time.perf_counter()
            for _ in range(args.steps):
                tr.step()
            dt = time.perf_counter() - t0
            print(f"{name:7s} {preset:7s} {images.shape[2]}x{images.shape[1]} rays {cfg['n_rays']} samples "
                  f"{cfg['n_samples']} field {cfg['field']}: {args.steps / dt:.2f} it/s "
                  f"(threads {torch.get_num_threads()}, load avg {os.getloadavg()[0]:.1f})", flush=True)


if __name__ == "__main__":
    main()
